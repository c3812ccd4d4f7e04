"""PX4 OFFBOARD: stream setpoints first, switch to OFFBOARD, arm, and take off by a setpoint above."""

from __future__ import annotations

import time

import numpy as np

from agent.autopilot.base import FlightMode, Refused
from agent.autopilot.protocol import MAV_CMD_DO_SET_MODE, PX4_ACTION_MODES, PX4_MODE_NAMES, PX4_OFFBOARD, mode_name


class Px4Offboard(FlightMode):
    mode = "OFFBOARD"
    action_modes = {action: (PX4_MODE_NAMES[main_sub], main_sub) for action, main_sub in PX4_ACTION_MODES.items()}
    takes_off_by_setpoint = True

    def mode_of(self, params) -> str:
        main, sub = int(params[1]), int(params[2]) if len(params) > 2 else 0
        return mode_name("px4", (main << 16) | (sub << 24))

    def go_to(self, generation: int) -> None:
        link = self.link
        cfg = link.config
        link._wait_position(generation)
        with link._lock:
            link._check(generation)
            link._carrot = None
            link._carrot_target = None
            link._takeoff_z = None
            link._streaming = True
            start_count = link._setpoints_sent
        link._set_detail(generation, "streaming setpoints before OFFBOARD")
        link._sleep(cfg.offboard_prestream, generation)
        deadline = time.monotonic() + 5.0
        while link._setpoints_sent - start_count < 3:  # a loaded machine: make sure the stream really runs
            if time.monotonic() > deadline:
                raise Refused(f"{link._who()}: the setpoint stream did not start (link down?)")
            link._sleep(0.05, generation)
        # Always asked, also when the telemetry says OFFBOARD: a heartbeat sent before our last mode
        # change (a hold) can arrive after its ACK and leave the record at OFFBOARD while the vehicle
        # loiters (agent/autopilot/guided.py). In OFFBOARD already, PX4 accepts it and changes nothing.
        link._set_detail(generation, "switching to OFFBOARD")
        link._command(generation, MAV_CMD_DO_SET_MODE, "OFFBOARD (DO_SET_MODE 176, main mode 6)",
                      [1, *PX4_OFFBOARD], hint="PX4 needs a running setpoint stream and a position estimate")
        link._expect_mode("OFFBOARD")
        was_on_ground = link.telemetry.on_ground()
        link._arm(generation)
        position = link._position_now(generation)
        with link._lock:
            link._check(generation)
            if was_on_ground:
                link._takeoff_z = float(position[2]) + cfg.takeoff_alt
                link._carrot_target = np.array([position[0], position[1], link._takeoff_z])
                link._state = "takeoff"
                link._detail = f"taking off to {cfg.takeoff_alt:g} m"
            else:
                link._carrot_target = link._goal
                link._state = "flying"
                link._detail = "heading for the goal"
