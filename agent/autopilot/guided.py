"""ArduPilot Copter GUIDED: GUIDED, wait for the EKF, arm, NAV_TAKEOFF, wait for the altitude, then position
targets (with DO_CHANGE_SPEED for the speed cap)."""

from __future__ import annotations

import logging
import time

from agent.autopilot.base import FlightMode, Refused
from agent.autopilot.protocol import (
    ARDUCOPTER_ACTION_MODES,
    ARDUCOPTER_GUIDED,
    ARDUCOPTER_MODE_NAMES,
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_NAV_TAKEOFF,
    mode_name,
)

log = logging.getLogger("fleet.autopilot")


class ArduPilotGuided(FlightMode):
    mode = "GUIDED"
    # Hold is BRAKE: it ignores the (absent) RC pilot, where LOITER would read the sticks.
    action_modes = {action: (ARDUCOPTER_MODE_NAMES[num], (num,)) for action, num in ARDUCOPTER_ACTION_MODES.items()}
    takes_off_by_setpoint = False

    def mode_of(self, params) -> str:
        return mode_name("ardupilot", int(params[1]))

    def go_to(self, generation: int) -> None:
        link = self.link
        cfg = link.config
        link._wait_position(generation)
        airborne = link.telemetry.armed and not link.telemetry.on_ground()
        # Always asked, also when the telemetry says GUIDED: a heartbeat sent before our last mode
        # change (a hold's BRAKE) can arrive after its ACK and make the record say GUIDED while the
        # vehicle brakes (seen under load: the goal never flown, then called an override). In GUIDED
        # already, ArduPilot accepts it and changes nothing.
        link._set_detail(generation, "switching to GUIDED")
        link._command(generation, MAV_CMD_DO_SET_MODE, "GUIDED (DO_SET_MODE 176, mode 4)", [1, ARDUCOPTER_GUIDED])
        link._expect_mode("GUIDED")
        if not airborne:
            self._wait_ekf(generation)
            link._arm(generation)
            link._set_detail(generation, f"taking off to {cfg.takeoff_alt:g} m", state="takeoff")
            start_z = float(link._position_now(generation)[2])
            with link._lock:
                link._takeoff_z = start_z + cfg.takeoff_alt
            link._command(generation, MAV_CMD_NAV_TAKEOFF, "takeoff (NAV_TAKEOFF 22)",
                          [0, 0, 0, 0, 0, 0, cfg.takeoff_alt],
                          hint="ArduPilot takes off only when armed, in GUIDED, landed, and with a ready EKF")
            deadline = time.monotonic() + cfg.takeoff_timeout
            z = start_z
            while True:
                position = link.position_enu()  # None while no position comes: not up yet, as far as we know
                z = z if position is None else float(position[2])
                if z >= link._takeoff_z - max(0.3, 0.05 * cfg.takeoff_alt):
                    break
                if time.monotonic() > deadline:
                    raise Refused(f"{link._who()} did not reach the takeoff altitude {cfg.takeoff_alt:g} m within "
                                  f"{cfg.takeoff_timeout:g} s (at {z - start_z:.1f} m)")
                link._sleep(0.05, generation)
        try:
            link._command(generation, MAV_CMD_DO_CHANGE_SPEED, "speed cap (DO_CHANGE_SPEED 178)",
                          [1, cfg.speed_max, -1], retries=2)
        except Refused as exc:
            log.warning("system %d: %s; the setpoint steps still cap the speed", cfg.system_id, exc)
        with link._lock:
            link._check(generation)
            link._takeoff_z = None
            link._carrot = None
            link._carrot_target = link._goal
            link._streaming = True
            link._state = "flying"
            link._detail = "heading for the goal"

    def _wait_ekf(self, generation: int) -> None:
        link = self.link
        deadline = time.monotonic() + link.config.ready_timeout
        link._set_detail(generation, "waiting for the EKF (GPS position) before arming")
        while True:
            with link._lock:
                flags = link.telemetry.ekf_flags
                ready = link.telemetry.ekf_ready()
            if ready:
                return
            if time.monotonic() > deadline:
                seen = "no EKF_STATUS_REPORT received" if flags is None else f"EKF flags 0x{flags:x}"
                raise Refused(f"{link._who()}: EKF not ready after {link.config.ready_timeout:g} s ({seen}); "
                              "it needs a GPS position before arming and takeoff")
            link._sleep(0.1, generation)
