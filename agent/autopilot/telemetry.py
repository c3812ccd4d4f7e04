"""Telemetry: what the vehicle says about itself (armed, mode, positions, EKF, landed state, EKF origin),
the streams to ask for, and the vehicle's LOCAL_NED frame in the fleet frame."""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from agent.autopilot.base import Refused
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
    ekf_ready,
    mode_name,
)
from agent.frames import FleetFrame, GeodeticPoint, VehicleFrame, origin_from_positions

log = logging.getLogger("fleet.autopilot")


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
        self.local_ned: np.ndarray | None = None
        self.local_vel = np.zeros(3)
        self.local_boot_ms = 0
        self.global_pos: GeodeticPoint | None = None
        self.global_rel_alt: float | None = None
        self.global_boot_ms = 0
        self.ekf_flags: int | None = None
        self.landed_state: int | None = None
        self.landed_state_t = 0.0
        self.reported_origin: GeodeticPoint | None = None
        self.derived_origin: GeodeticPoint | None = None
        self._frame_cache: tuple = (None, None)
        connection.on_heartbeat(self._on_heartbeat)
        for msg_type, handler in (("LOCAL_POSITION_NED", self._on_local_position),
                                  ("GLOBAL_POSITION_INT", self._on_global_position),
                                  ("GPS_GLOBAL_ORIGIN", self._on_origin),
                                  ("EKF_STATUS_REPORT", self._on_ekf),
                                  ("EXTENDED_SYS_STATE", self._on_extended_sys_state)):
            connection.subscribe(msg_type, handler)

    # ------------------------------------------------------------ handlers

    def _on_heartbeat(self, msg, kind: str) -> None:
        armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        if armed and not self.armed:
            self.armed_at = time.monotonic()
        self.armed = armed
        self.mode = mode_name(kind, int(msg.custom_mode))

    def _on_local_position(self, msg) -> None:
        if not all(math.isfinite(v) for v in (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)):
            return  # PX4 sends NaN while its estimate is invalid
        self.local_ned = np.array([msg.x, msg.y, msg.z], dtype=float)
        self.local_vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        self.local_boot_ms = msg.time_boot_ms
        self._maybe_derive_origin()

    def _on_global_position(self, msg) -> None:
        if msg.lat == 0 and msg.lon == 0:
            return  # no GPS fix yet: (0, 0) is not a position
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

    def position_enu(self) -> np.ndarray | None:
        frame = self.frame()
        if self.local_ned is not None and frame is not None:
            return frame.local_ned_to_fleet_enu(self.local_ned)
        if self.global_pos is not None:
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

    def request(self, command) -> None:
        """Ask for the streams the link reads; ``command(id, name, params, retries)`` is the connection's."""
        cfg = self.config
        wanted = [(MSG_LOCAL_POSITION_NED, cfg.telemetry_hz), (MSG_GLOBAL_POSITION_INT, cfg.telemetry_hz),
                  (MSG_EXTENDED_SYS_STATE, 2.0)]
        if self.connection.kind == "ardupilot":
            wanted.append((MSG_EKF_STATUS_REPORT, 2.0))
        for msg_id, hz in wanted:
            try:
                command(MAV_CMD_SET_MESSAGE_INTERVAL, f"SET_MESSAGE_INTERVAL for message {msg_id}",
                        [msg_id, 1e6 / hz], retries=2)
            except Refused as exc:
                log.warning("system %d: %s", cfg.system_id, exc)  # not fatal: it may stream it anyway
        if self.configured_frame is None:
            try:
                command(MAV_CMD_REQUEST_MESSAGE, "REQUEST_MESSAGE GPS_GLOBAL_ORIGIN", [MSG_GPS_GLOBAL_ORIGIN],
                        retries=2)
            except Refused as exc:
                log.info("system %d: %s; the origin will be inferred from positions", cfg.system_id, exc)
