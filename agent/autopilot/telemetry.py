"""Telemetry: what the vehicle says about itself (armed, mode, positions, EKF, landed state, EKF origin),
the streams to ask for, and the vehicle's LOCAL_NED frame in the fleet frame."""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from agent.autopilot.config import AutopilotConfig
from agent.autopilot.protocol import (
    MAV_CMD_REQUEST_MESSAGE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MAV_LANDED_STATE_ON_GROUND,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MSG_EKF_STATUS_REPORT,
    MSG_EXTENDED_SYS_STATE,
    MSG_GLOBAL_POSITION_INT,
    MSG_GPS_GLOBAL_ORIGIN,
    MSG_LOCAL_POSITION_NED,
    MSG_SYS_STATUS,
    ekf_ready,
    mode_name,
)
from agent.frames import FleetFrame, GeodeticPoint, VehicleFrame, origin_from_positions

log = logging.getLogger("fleet.autopilot")

# A reboot is the boot clock going back by more than BOOT_BACK_MS while messages flow (a MAVLink
# router or two radio paths reorder packets by less), by more than BOOT_BACK_AFTER_SILENCE_MS on the
# first message after BOOT_SILENCE_S without one (a reboot is silent for longer than that).
BOOT_BACK_MS = 1000
BOOT_BACK_AFTER_SILENCE_MS = 250
BOOT_SILENCE_S = 0.5


class Telemetry:
    """The vehicle's state as last heard, fed by the connection's dispatch (all under the link's lock)."""

    def __init__(self, config: AutopilotConfig, connection):
        self.config = config
        self.connection = connection
        self.fleet = FleetFrame(GeodeticPoint(*config.origin))
        self.configured_frame = (VehicleFrame.from_home_offset(self.fleet, config.home_offset)
                                 if config.home_offset is not None else None)
        self.armed = False
        self.armed_at = 0.0
        self.mode = "unknown"
        self.mode_heard_at = 0.0  # when a heartbeat last said the mode (self.mode may be set ahead of it)
        self.local_ned: np.ndarray | None = None
        self.local_vel = np.zeros(3)
        self.local_boot_ms = 0
        self.global_pos: GeodeticPoint | None = None
        self.global_rel_alt: float | None = None
        self.global_boot_ms = 0
        self.ekf_flags: int | None = None
        self.landed_state: int | None = None
        self.landed_state_t = 0.0
        self.battery_percent: float | None = None  # remaining, from SYS_STATUS or BATTERY_STATUS; None: unknown
        self.battery_t = 0.0
        self.boots = 0  # reboots seen: the vehicle's boot clock went back
        self._boot_ms_seen: int | None = None
        self._boot_heard_at = -math.inf  # when a boot clock was last heard (monotonic)
        self.last_boot_heard_before_reboot = -math.inf  # the old boot's last message (monotonic)
        self.reported_origin: GeodeticPoint | None = None
        self.derived_origin: GeodeticPoint | None = None
        self._frame_cache: tuple = (None, None)
        self.lock = connection.lock
        self.requests = 0  # SET_MESSAGE_INTERVAL / REQUEST_MESSAGE sent
        self._epoch = -1
        self._asked_epoch_t = 0.0
        self._next_ask: dict[int, float] = {}
        self._backoff: dict[int, float] = {}
        self._origin_asks = 0
        connection.on_heartbeat(self._on_heartbeat)
        for msg_type, handler in (("LOCAL_POSITION_NED", self._on_local_position),
                                  ("GLOBAL_POSITION_INT", self._on_global_position),
                                  ("GPS_GLOBAL_ORIGIN", self._on_origin),
                                  ("EKF_STATUS_REPORT", self._on_ekf),
                                  ("EXTENDED_SYS_STATE", self._on_extended_sys_state),
                                  ("SYS_STATUS", self._on_sys_status),
                                  ("BATTERY_STATUS", self._on_battery_status)):
            connection.subscribe(msg_type, handler)

    # ------------------------------------------------------------ handlers

    def _on_heartbeat(self, msg, kind: str) -> None:
        armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        if armed and not self.armed:
            self.armed_at = time.monotonic()
        self.armed = armed
        self.mode = mode_name(kind, int(msg.custom_mode))
        self.mode_heard_at = time.monotonic()

    def _on_local_position(self, msg) -> None:
        if not all(math.isfinite(v) for v in (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)):
            return  # PX4 sends NaN while its estimate is invalid
        self._boot_clock(msg.time_boot_ms)
        self.local_ned = np.array([msg.x, msg.y, msg.z], dtype=float)
        self.local_vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        self.local_boot_ms = msg.time_boot_ms
        self._maybe_derive_origin()

    def _on_global_position(self, msg) -> None:
        if msg.lat == 0 and msg.lon == 0:
            return  # no GPS fix yet: (0, 0) is not a position
        self._boot_clock(msg.time_boot_ms)
        self.global_pos = GeodeticPoint.from_mavlink_int(msg.lat, msg.lon, msg.alt)
        self.global_rel_alt = msg.relative_alt * 1e-3
        self.global_boot_ms = msg.time_boot_ms
        self._maybe_derive_origin()

    def _on_origin(self, msg) -> None:
        if msg.latitude == 0 and msg.longitude == 0:
            return
        origin = GeodeticPoint.from_mavlink_int(msg.latitude, msg.longitude, msg.altitude)
        if origin != self.reported_origin:
            self.reported_origin = origin
            self._check_origin_against_config(origin)

    def _on_ekf(self, msg) -> None:
        self.ekf_flags = int(msg.flags)

    def _on_extended_sys_state(self, msg) -> None:
        self.landed_state = int(msg.landed_state)
        self.landed_state_t = time.monotonic()

    def _on_sys_status(self, msg) -> None:
        if msg.battery_remaining >= 0:  # -1: the autopilot does not estimate it
            self.battery_percent = float(msg.battery_remaining)
            self.battery_t = time.monotonic()

    def _on_battery_status(self, msg) -> None:
        if msg.id == 0 and msg.battery_remaining >= 0:  # the main battery only
            self.battery_percent = float(msg.battery_remaining)
            self.battery_t = time.monotonic()

    def _boot_clock(self, boot_ms: int) -> None:
        """A boot clock that goes back is a new boot (a reboot, maybe unseen by the link: a UDP vehicle
        back before link_timeout). Small steps back are reordered packets, not reboots: 1 s of them
        while the messages flow; after a silence (as a reboot makes one) 0.25 s, so that a vehicle
        that reboots after a second or two of being up is seen too."""
        now = time.monotonic()
        seen = self._boot_ms_seen
        after_silence = now - self._boot_heard_at >= BOOT_SILENCE_S
        back = seen is not None and boot_ms < seen - (BOOT_BACK_AFTER_SILENCE_MS if after_silence else BOOT_BACK_MS)
        if back:
            self.last_boot_heard_before_reboot = self._boot_heard_at
            self.boots += 1
            self.battery_percent = None  # a battery swapped meanwhile: wait for the new reading
            log.warning("system %d: the vehicle rebooted (its boot clock went from %.1f s to %.1f s)",
                        self.config.system_id, seen / 1000, boot_ms / 1000)
        self._boot_ms_seen = boot_ms if seen is None or back else max(boot_ms, seen)
        self._boot_heard_at = now

    def _maybe_derive_origin(self) -> None:
        """Without home_offset or GPS_GLOBAL_ORIGIN, infer the EKF origin from both position messages once."""
        if self.configured_frame is not None or self.reported_origin is not None or self.derived_origin:
            return
        if self.local_ned is None or self.global_pos is None:
            return
        skew_s = (self.global_boot_ms - self.local_boot_ms) * 1e-3
        if abs(skew_s) > 0.5:
            return
        local_then = self.local_ned + self.local_vel * skew_s
        self.derived_origin = origin_from_positions(local_then, self.global_pos)
        log.info("system %d: EKF origin inferred from positions: %s", self.config.system_id, self.derived_origin)

    def _check_origin_against_config(self, origin: GeodeticPoint) -> None:
        if self.configured_frame is None:
            return
        offset = self.fleet.geodetic_to_enu(origin)
        error = float(np.linalg.norm(offset - self.configured_frame.home_offset_enu))
        if error > 5.0:
            log.warning("system %d: vehicle reports its EKF origin %.1f m from the configured home_offset %s; "
                        "using the configured one", self.config.system_id, error, list(self.config.home_offset))

    # ------------------------------------------------------------ what the rest reads (under the lock)

    def frame(self) -> VehicleFrame | None:
        """The vehicle's LOCAL_NED frame: configured home_offset, else GPS_GLOBAL_ORIGIN, else derived."""
        if self.configured_frame is not None:
            return self.configured_frame
        origin = self.reported_origin or self.derived_origin
        if origin is None:
            return None
        if self._frame_cache[0] != origin:
            self._frame_cache = (origin, VehicleFrame(self.fleet, origin))
        return self._frame_cache[1]

    def position_enu(self, max_age: float | None = None) -> np.ndarray | None:
        """The last position in the fleet frame: LOCAL_NED when known, else GLOBAL_POSITION_INT. With
        ``max_age``, only a position heard within that many seconds (else None: where it is now is unknown)."""
        now = time.monotonic()
        heard = self.connection.heard

        def fresh(msg_id: int) -> bool:
            return max_age is None or now - heard.get(msg_id, -math.inf) <= max_age

        frame = self.frame()
        if self.local_ned is not None and frame is not None and fresh(MSG_LOCAL_POSITION_NED):
            return frame.local_ned_to_fleet_enu(self.local_ned)
        if self.global_pos is not None and fresh(MSG_GLOBAL_POSITION_INT):
            return self.fleet.geodetic_to_enu(self.global_pos)
        return None

    def on_ground(self) -> bool:
        if not self.armed:
            return True
        if self.landed_state is not None and time.monotonic() - self.landed_state_t < 3.0:
            return self.landed_state == MAV_LANDED_STATE_ON_GROUND
        if self.global_rel_alt is not None:
            return self.global_rel_alt < 0.5
        return False

    def ekf_ready(self) -> bool | None:
        return None if self.ekf_flags is None else ekf_ready(self.ekf_flags)

    # ------------------------------------------------------------ asking for it

    def wanted_streams(self) -> dict[int, float]:
        """The messages the link reads, and their rates (Hz): nothing else is asked for."""
        cfg = self.config
        wanted = {MSG_LOCAL_POSITION_NED: cfg.telemetry_hz, MSG_GLOBAL_POSITION_INT: cfg.telemetry_hz,
                  MSG_EXTENDED_SYS_STATE: 2.0}
        if self.connection.kind == "ardupilot":
            wanted[MSG_EKF_STATUS_REPORT] = 2.0  # readiness to arm and take off; PX4 has no such message
        if cfg.battery_min_percent > 0:
            wanted[MSG_SYS_STATUS] = 1.0  # battery_remaining, for health(); PX4 streams it anyway
        return wanted

    def keep_streams(self, now: float) -> None:
        """Ask (again) for every wanted stream that is not arriving: on every (re)connect, after a reboot
        (ArduPilot streams nothing on a new link), and whenever one goes stale. Sends only, never waits:
        an answer is the stream itself. Called often by the link's sending thread; each stream is asked
        again after 0.5 s, backing off to 5 s while it stays away."""
        conn = self.connection
        with self.lock:
            if not conn.connected or conn.kind is None:
                return
            if conn.reopened != self._epoch:  # a new link, or the vehicle back: ask at once
                self._epoch = conn.reopened
                self._asked_epoch_t = now  # what came on the old link says nothing about this one
                self._next_ask.clear()
                self._backoff.clear()
                self._origin_asks = 0
            due = []
            for msg_id, hz in self.wanted_streams().items():
                heard = conn.heard.get(msg_id)
                if heard is not None and now - heard <= max(1.0, 5.0 / hz) and heard >= self._asked_epoch_t:
                    self._backoff.pop(msg_id, None)
                    continue
                if now < self._next_ask.get(msg_id, 0.0):
                    continue
                backoff = self._backoff.get(msg_id, 0.5)
                self._next_ask[msg_id] = now + backoff
                self._backoff[msg_id] = min(2 * backoff, 5.0)
                due.append((msg_id, hz))
            origin = (self.configured_frame is None and self.reported_origin is None and self._origin_asks < 5
                      and now >= self._next_ask.get(MSG_GPS_GLOBAL_ORIGIN, 0.0))
            if origin:
                self._origin_asks += 1
                self._next_ask[MSG_GPS_GLOBAL_ORIGIN] = now + 1.0
            self.requests += len(due) + origin
        for msg_id, hz in due:
            conn.send_command(MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, 1e6 / hz], 0)
        if origin:
            conn.send_command(MAV_CMD_REQUEST_MESSAGE, [MSG_GPS_GLOBAL_ORIGIN], 0)
        if due:
            log.info("system %d: asked for telemetry %s", self.config.system_id, [m for m, _ in due])

    def position_age(self) -> float | None:
        """Seconds since the last LOCAL_POSITION_NED; None if none came yet."""
        heard = self.connection.heard.get(MSG_LOCAL_POSITION_NED)
        return None if heard is None else time.monotonic() - heard
