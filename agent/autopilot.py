"""The autopilot link: from a goal in the fleet frame to a flying drone (PX4 OFFBOARD or ArduPilot GUIDED).

The agent daemon uses only the ``Autopilot`` interface::

    autopilot = make_autopilot(config_dict)   # or MavlinkAutopilot(AutopilotConfig.from_dict(...))
    autopilot.start()                          # connect, wait for the vehicle, request telemetry
    autopilot.go_to(np.array([30.0, 10.0, 8.0]))   # fleet frame, ENU metres; geofence-checked
    autopilot.status()                         # json-able, for `fleet status`
    autopilot.close()

``go_to`` / ``hold`` / ``land`` / ``rtl`` / ``failsafe`` return at once: the MAVLink sequence (mode switch,
arming, takeoff, setpoints) runs on a worker thread, and its progress and any refusal show in
``status()`` (``state``, ``detail``, ``error``) and in the log ``fleet.autopilot``. Only what the agent
itself got wrong raises ``AutopilotError`` (a goal outside the geofence, a malformed goal, a link that
was never opened), so a refusing autopilot never crashes the agent.

Frames (see ``agent.frames``): goals and positions are in the fleet frame (ENU metres from the fleet
origin). Setpoints go out in the vehicle's LOCAL_NED (origin: its EKF origin, given as ``home_offset`` in
the fleet frame or learnt from GPS_GLOBAL_ORIGIN / the vehicle's own positions), or as
SET_POSITION_TARGET_GLOBAL_INT with relative altitude when ``setpoint_frame`` is ``"global_int"``.

Safety: goals outside the geofence are refused before any setpoint; setpoints move toward the goal no
faster than ``speed_max`` (a "carrot" that is also kept close to the vehicle), and ArduPilot also gets
DO_CHANGE_SPEED; when the vehicle's heartbeat stops for ``link_timeout`` seconds, or the agent calls
``failsafe(reason)`` because the mission or ground station went silent, the configured
``failsafe_action`` (hold, land or rtl) is commanded. ``close()`` only stops this link: the vehicle then
applies its own failsafe (PX4: offboard loss; ArduPilot: holds its last position target).

MAVLink numbers used here are the ones checked in ``shared/notes/autopilots.md``.
"""

from __future__ import annotations

import abc
import logging
import math
import os
import queue
import re
import threading
import time
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import numpy as np

from agent.frames import FleetFrame, FrameError, GeodeticPoint, VehicleFrame, origin_from_positions
from fleet.errors import FleetError

log = logging.getLogger("fleet.autopilot")


class AutopilotError(FleetError):
    """A goal or command the autopilot link refuses, or a link that cannot be opened. The message says why."""


# ---------------------------------------------------------------------------- MAVLink numbers

MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER, MAV_TYPE_GIMBAL, MAV_TYPE_ADSB = 6, 18, 26, 27
NOT_A_VEHICLE_TYPES = {MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER, MAV_TYPE_GIMBAL, MAV_TYPE_ADSB}
MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_INVALID, MAV_AUTOPILOT_PX4 = 3, 8, 12
MAV_STATE_ACTIVE = 4
MAV_MODE_FLAG_SAFETY_ARMED = 128
MULTICOPTER_TYPES = {2, 3, 4, 13, 14, 15, 29}  # quad, coaxial, heli, hexa, octo, tri, dodeca

MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512

MAV_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
                    5: "IN_PROGRESS", 6: "CANCELLED"}
MAV_RESULT_ACCEPTED, MAV_RESULT_UNSUPPORTED, MAV_RESULT_IN_PROGRESS = 0, 3, 5

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = 6
TYPE_MASK_POSITION_ONLY = 3576  # 0x0DF8: bits say *ignore*; velocity, acceleration, yaw, yaw rate ignored
MAV_LANDED_STATE_ON_GROUND = 1

MSG_LOCAL_POSITION_NED, MSG_GLOBAL_POSITION_INT, MSG_GPS_GLOBAL_ORIGIN = 32, 33, 49
MSG_EKF_STATUS_REPORT, MSG_EXTENDED_SYS_STATE = 193, 245
# EKF_STATUS_REPORT: horizontal velocity, absolute horizontal position, absolute vertical position ...
EKF_NEEDED_FLAGS = 2 | 16 | 32
EKF_CONST_POS_MODE = 128  # ... and not "constant position mode" (no GPS yet)

# PX4 custom modes (main, sub); in the heartbeat main is bits 16-23, sub bits 24-31. OFFBOARD is 6.
PX4_MODE_NAMES = {
    (1, 0): "MANUAL", (2, 0): "ALTCTL", (3, 0): "POSCTL", (4, 1): "AUTO.READY", (4, 2): "AUTO.TAKEOFF",
    (4, 3): "AUTO.LOITER", (4, 4): "AUTO.MISSION", (4, 5): "AUTO.RTL", (4, 6): "AUTO.LAND", (5, 0): "ACRO",
    (6, 0): "OFFBOARD", (7, 0): "STABILIZED",
}
PX4_OFFBOARD = (6, 0)
PX4_ACTION_MODES = {"hold": (4, 3), "land": (4, 6), "rtl": (4, 5)}
# ArduCopter modes. Hold is BRAKE: it ignores the (absent) RC pilot, where LOITER would read the sticks.
ARDUCOPTER_MODE_NAMES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
                         7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 15: "AUTOTUNE", 16: "POSHOLD",
                         17: "BRAKE", 18: "THROW", 21: "SMART_RTL"}
ARDUCOPTER_GUIDED = 4
ARDUCOPTER_ACTION_MODES = {"hold": 17, "land": 9, "rtl": 6}
_MODE_STATE = {"AUTO.LOITER": "holding", "BRAKE": "holding", "LOITER": "holding", "POSHOLD": "holding",
               "AUTO.LAND": "landing", "LAND": "landing", "AUTO.RTL": "returning", "RTL": "returning",
               "SMART_RTL": "returning"}
ACTION_STATE = {"hold": "holding", "land": "landing", "rtl": "returning"}
ACTIONS = ("hold", "land", "rtl")
FLYING_STATES = ("takeoff", "flying", "at_goal")

# ---------------------------------------------------------------------------- configuration


def _number(value, name: str, *, minimum: float | None = None, positive: bool = False, integer: bool = False):
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise AutopilotError(f"autopilot config: {name} must be a number, got {value!r}")
    if integer:
        if int(value) != value:
            raise AutopilotError(f"autopilot config: {name} must be an integer, got {value!r}")
        value = int(value)
    if positive and not value > 0:
        raise AutopilotError(f"autopilot config: {name} must be > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise AutopilotError(f"autopilot config: {name} must be >= {minimum}, got {value!r}")
    return value


def _vector(value, name: str, length: int) -> tuple[float, ...]:
    if isinstance(value, str | bytes) or not hasattr(value, "__len__") or len(value) != length:
        raise AutopilotError(f"autopilot config: {name} must be a list of {length} numbers, got {value!r}")
    return tuple(float(_number(v, name)) for v in value)


@dataclass(frozen=True)
class Geofence:
    """Where goals may be, in the fleet frame (ENU metres): a box or a polygon in x/y, and z (up) limits.

    Config forms: ``{"box": {"min": [x, y], "max": [x, y]}, "alt_min": 1, "alt_max": 50}``,
    ``{"polygon": [[x, y], [x, y], [x, y], ...], "alt_min": ..., "alt_max": ...}``, or only the altitudes.
    """

    alt_min: float = 1.0  # fleet-frame z, metres above the fleet origin's altitude
    alt_max: float = 120.0
    box_min: tuple[float, float] | None = None
    box_max: tuple[float, float] | None = None
    polygon: tuple[tuple[float, float], ...] | None = None

    def __post_init__(self) -> None:
        if not self.alt_min < self.alt_max:
            raise AutopilotError(f"geofence: alt_min ({self.alt_min}) must be below alt_max ({self.alt_max})")
        if (self.box_min is None) != (self.box_max is None):
            raise AutopilotError("geofence: a box needs both min and max")
        if self.box_min is not None and not all(lo < hi for lo, hi in zip(self.box_min, self.box_max, strict=True)):
            raise AutopilotError(f"geofence: box min {list(self.box_min)} must be below max {list(self.box_max)}")
        if self.polygon is not None and len(self.polygon) < 3:
            raise AutopilotError("geofence: a polygon needs at least 3 vertices")
        if self.polygon is not None and self.box_min is not None:
            raise AutopilotError("geofence: give a box or a polygon, not both")

    @classmethod
    def from_dict(cls, d: Mapping) -> Geofence:
        if not isinstance(d, Mapping):
            raise AutopilotError(f"autopilot config: geofence must be a mapping, got {d!r}")
        unknown = sorted(set(d) - {"box", "polygon", "alt_min", "alt_max"})
        if unknown:
            raise AutopilotError(f"geofence: unknown key(s) {unknown}; known: box, polygon, alt_min, alt_max")
        kwargs = {}
        for key in ("alt_min", "alt_max"):
            if key in d:
                kwargs[key] = float(_number(d[key], f"geofence.{key}"))
        if d.get("box") is not None:
            box = d["box"]
            if not isinstance(box, Mapping) or set(box) != {"min", "max"}:
                raise AutopilotError(f"geofence: box must be {{'min': [x, y], 'max': [x, y]}}, got {box!r}")
            kwargs["box_min"] = _vector(box["min"], "geofence.box.min", 2)
            kwargs["box_max"] = _vector(box["max"], "geofence.box.max", 2)
        if d.get("polygon") is not None:
            poly = d["polygon"]
            if isinstance(poly, str | bytes) or not hasattr(poly, "__iter__"):
                raise AutopilotError(f"geofence: polygon must be a list of [x, y] vertices, got {poly!r}")
            kwargs["polygon"] = tuple(_vector(v, "geofence.polygon vertex", 2) for v in poly)
        return cls(**kwargs)

    def to_dict(self) -> dict:
        d: dict = {"alt_min": self.alt_min, "alt_max": self.alt_max}
        if self.box_min is not None:
            d["box"] = {"min": list(self.box_min), "max": list(self.box_max)}
        if self.polygon is not None:
            d["polygon"] = [list(v) for v in self.polygon]
        return d

    def violation(self, point_enu) -> str | None:
        """Why ``point_enu`` (fleet frame) is outside, or None when it is inside."""
        x, y, z = (float(v) for v in point_enu)
        if z < self.alt_min:
            return f"z={z:g} m is below the geofence alt_min {self.alt_min:g} m"
        if z > self.alt_max:
            return f"z={z:g} m is above the geofence alt_max {self.alt_max:g} m"
        if self.box_min is not None:
            for axis, value, lo, hi in (("x", x, self.box_min[0], self.box_max[0]),
                                        ("y", y, self.box_min[1], self.box_max[1])):
                if not lo <= value <= hi:
                    return f"{axis}={value:g} m is outside the geofence box [{lo:g}, {hi:g}]"
        if self.polygon is not None and not _inside_polygon(x, y, self.polygon):
            return f"(x, y)=({x:g}, {y:g}) m is outside the geofence polygon"
        return None


def _inside_polygon(x: float, y: float, polygon) -> bool:
    """Even-odd ray casting; points on an edge count as inside."""
    inside = False
    n = len(polygon)
    for i in range(n):
        (x1, y1), (x2, y2) = polygon[i], polygon[(i + 1) % n]
        cross = (x2 - x1) * (y - y1) - (y2 - y1) * (x - x1)
        if abs(cross) < 1e-9 and min(x1, x2) - 1e-9 <= x <= max(x1, x2) + 1e-9 and \
                min(y1, y2) - 1e-9 <= y <= max(y1, y2) + 1e-9:
            return True
        if (y1 > y) != (y2 > y) and x < (x2 - x1) * (y - y1) / (y2 - y1) + x1:
            inside = not inside
    return inside


@dataclass
class AutopilotConfig:
    """How one agent reaches and flies its vehicle. All positions in the fleet frame (ENU metres)."""

    kind: str = "mavlink"  # "mavlink" (a real or simulated autopilot) or "kinematic" (in-process point)
    url: str = "udpin:127.0.0.1:14540"  # udp:/udpin:/udpout:/tcp:HOST:PORT, or a serial device [:BAUD]
    baud: int = 57600  # serial links only, when the url does not say
    system_id: int = 1  # the vehicle's MAVLink system id; the agent speaks as (system_id, 191)
    autopilot: str = "auto"  # "auto" (from the heartbeat), "px4" or "ardupilot": a mismatch is an error
    origin: tuple[float, float, float] | None = None  # fleet origin: lat deg, lon deg, alt m AMSL
    home_offset: tuple[float, float, float] | None = None  # vehicle's EKF origin in the fleet frame; None: learn
    takeoff_alt: float = 5.0  # m above the ground where it starts
    arm: bool = True  # arm the vehicle; False: wait for someone else to
    setpoint_hz: float = 20.0
    setpoint_frame: str = "local_ned"  # "local_ned" (SET_POSITION_TARGET_LOCAL_NED) or "global_int"
    speed_max: float = 5.0  # m/s, setpoint motion and ArduPilot DO_CHANGE_SPEED
    geofence: Geofence = field(default_factory=Geofence)
    failsafe_action: str = "hold"  # on link loss or failsafe(reason): "hold", "land" or "rtl"
    link_timeout: float = 3.0  # s without a vehicle heartbeat: link lost
    heartbeat_timeout: float = 30.0  # s that start() waits for the first vehicle heartbeat
    command_timeout: float = 1.5  # s to wait for each COMMAND_ACK
    command_retries: int = 5  # attempts per command before the refusal is final
    retry_interval: float = 1.0  # s between attempts
    ready_timeout: float = 90.0  # s to wait for position, EKF readiness (ArduPilot SITL: ~40 s) or arming
    takeoff_timeout: float = 60.0  # s to reach the takeoff altitude
    offboard_prestream: float = 1.0  # s of setpoints before asking PX4 for OFFBOARD
    goal_tolerance: float = 0.5  # m: at_goal
    telemetry_hz: float = 20.0  # requested LOCAL_POSITION_NED / GLOBAL_POSITION_INT rate
    max_origin_distance: float = 5000.0  # m: a vehicle origin farther from the fleet origin is a config error
    start_position: tuple[float, float, float] | None = None  # kinematic only; default: home_offset or 0

    @classmethod
    def from_dict(cls, d: Mapping) -> AutopilotConfig:
        """Build from a config mapping (YAML/JSON). Unknown keys and bad values raise AutopilotError.

        ``origin`` may be ``[lat, lon, alt]`` or ``{"lat": .., "lon": .., "alt": ..}``, or the flat keys
        ``origin_lat``, ``origin_lon``, ``origin_alt``. ``geofence`` is a mapping (see ``Geofence``).
        """
        if isinstance(d, AutopilotConfig):
            return d
        if not isinstance(d, Mapping):
            raise AutopilotError(f"autopilot config must be a mapping, got {type(d).__name__}")
        d = dict(d)
        flat = {k: d.pop(k) for k in ("origin_lat", "origin_lon", "origin_alt") if k in d}
        if flat:
            if "origin" in d or len(flat) != 3:
                raise AutopilotError("autopilot config: give origin_lat, origin_lon and origin_alt, or origin")
            d["origin"] = [flat["origin_lat"], flat["origin_lon"], flat["origin_alt"]]
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise AutopilotError(f"autopilot config: unknown key(s) {unknown}; known: {sorted(known)}")
        if isinstance(d.get("origin"), Mapping):
            o = d["origin"]
            if set(o) != {"lat", "lon", "alt"}:
                raise AutopilotError(f"autopilot config: origin needs lat, lon and alt, got {sorted(o)}")
            d["origin"] = [o["lat"], o["lon"], o["alt"]]
        if d.get("geofence") is not None and not isinstance(d["geofence"], Geofence):
            d["geofence"] = Geofence.from_dict(d["geofence"])
        elif "geofence" in d and d["geofence"] is None:
            d["geofence"] = Geofence()  # altitude limits always apply
        return cls(**d)

    def __post_init__(self) -> None:
        if self.kind not in ("mavlink", "kinematic"):
            raise AutopilotError(f"autopilot config: kind must be 'mavlink' or 'kinematic', got {self.kind!r}")
        if self.autopilot not in ("auto", "px4", "ardupilot"):
            raise AutopilotError(f"autopilot config: autopilot must be auto, px4 or ardupilot, got {self.autopilot!r}")
        if self.failsafe_action not in ACTIONS:
            raise AutopilotError(f"autopilot config: failsafe_action must be hold, land or rtl, "
                                 f"got {self.failsafe_action!r}")
        if self.setpoint_frame not in ("local_ned", "global_int"):
            raise AutopilotError(f"autopilot config: setpoint_frame must be local_ned or global_int, "
                                 f"got {self.setpoint_frame!r}")
        if not isinstance(self.url, str) or not self.url:
            raise AutopilotError(f"autopilot config: url must be a non-empty string, got {self.url!r}")
        if not isinstance(self.arm, bool):
            raise AutopilotError(f"autopilot config: arm must be true or false, got {self.arm!r}")
        if not isinstance(self.geofence, Geofence):
            raise AutopilotError("autopilot config: geofence must be a Geofence or a mapping")
        self.system_id = _number(self.system_id, "system_id", minimum=1, integer=True)
        if self.system_id > 254:
            raise AutopilotError(f"autopilot config: system_id must be in 1..254, got {self.system_id}")
        self.baud = _number(self.baud, "baud", positive=True, integer=True)
        self.command_retries = _number(self.command_retries, "command_retries", minimum=1, integer=True)
        for name in ("takeoff_alt", "speed_max", "link_timeout", "heartbeat_timeout", "command_timeout",
                     "ready_timeout", "takeoff_timeout", "goal_tolerance", "telemetry_hz", "max_origin_distance"):
            setattr(self, name, float(_number(getattr(self, name), name, positive=True)))
        for name in ("retry_interval", "offboard_prestream"):
            setattr(self, name, float(_number(getattr(self, name), name, minimum=0)))
        self.setpoint_hz = float(_number(self.setpoint_hz, "setpoint_hz", positive=True))
        if not 2.0 <= self.setpoint_hz <= 100.0:
            raise AutopilotError(f"autopilot config: setpoint_hz must be in [2, 100] (PX4 needs >= 2 Hz), "
                                 f"got {self.setpoint_hz}")
        for name in ("origin", "home_offset", "start_position"):
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, _vector(value, name, 3))
        if self.origin is not None:
            try:
                GeodeticPoint(*self.origin)
            except FrameError as exc:
                raise AutopilotError(f"autopilot config: origin: {exc}") from None
        if self.kind == "mavlink":
            if self.origin is None:
                raise AutopilotError("autopilot config: origin [lat, lon, alt] of the fleet frame is required "
                                     "for a MAVLink autopilot (goals are metres from it)")
            _parse_url(self.url, self.baud)

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["geofence"] = self.geofence.to_dict()
        for name in ("origin", "home_offset", "start_position"):
            if d[name] is not None:
                d[name] = list(d[name])
        return d


_NET_URL = re.compile(r"^(udp|udpin|udpout|tcp):([^:\s]+):(\d{1,5})$")
_SERIAL_URL = re.compile(r"^(?:serial:)?(/[^\s,:]+|COM\d+)(?:[:,](\d+))?$", re.IGNORECASE)


def _parse_url(url: str, baud: int) -> tuple[str, int, str]:
    """(pymavlink device string, baud, transport) for a connection URL; AutopilotError when malformed."""
    m = _NET_URL.match(url)
    if m:
        if not 1 <= int(m.group(3)) <= 65535:
            raise AutopilotError(f"autopilot url {url!r}: port must be in 1..65535")
        return url, baud, m.group(1)
    m = _SERIAL_URL.match(url)
    if m:
        return m.group(1), int(m.group(2)) if m.group(2) else baud, "serial"
    raise AutopilotError(f"autopilot url {url!r} not understood: use udpin:HOST:PORT (listen, PX4 SITL 14540+i), "
                         "udpout:HOST:PORT, tcp:HOST:PORT (ArduPilot SITL 5760+10*i), or a serial device such as "
                         "/dev/ttyACM0:57600")


# ---------------------------------------------------------------------------- the interface


class Autopilot(abc.ABC):
    """What the agent daemon needs from its vehicle. Positions and goals are in the fleet frame (ENU m)."""

    config: AutopilotConfig

    @abc.abstractmethod
    def start(self) -> None:
        """Connect, wait for the vehicle heartbeat, detect PX4/ArduPilot, request telemetry."""

    @abc.abstractmethod
    def position_enu(self) -> np.ndarray | None:
        """Current position in the fleet frame (ENU metres, 3 values); None until known."""

    @abc.abstractmethod
    def go_to(self, goal_enu: np.ndarray) -> None:
        """Fly to a goal in the fleet frame. Outside the geofence or malformed: AutopilotError, nothing sent."""

    def hold(self) -> None:
        """Stop and hold position (PX4 AUTO.LOITER, ArduPilot BRAKE)."""
        self._action("hold")

    def land(self) -> None:
        """Land where it is."""
        self._action("land")

    def rtl(self) -> None:
        """Return to the vehicle's home (launch point) and land."""
        self._action("rtl")

    @abc.abstractmethod
    def _action(self, action: str) -> None:
        """Carry out "hold", "land" or "rtl"; refusals go to status(), never raise past the link."""

    @abc.abstractmethod
    def failsafe(self, reason: str) -> None:
        """The mission or ground station went silent: run the configured failsafe action, record the reason."""

    @abc.abstractmethod
    def status(self) -> dict:
        """A json-able snapshot (see the module docstring of agent.autopilot for the keys)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop threads and close the link. The vehicle is left to its own failsafes."""

    def __enter__(self) -> Autopilot:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _accepted_goal(self, goal_enu) -> np.ndarray:
        """_checked_goal, with a refusal recorded in status() and the log before it is raised."""
        try:
            return self._checked_goal(goal_enu)
        except AutopilotError as exc:
            with self._lock:
                self._error = str(exc)
            log.warning("system %d: %s", self.config.system_id, exc)
            raise

    def _checked_goal(self, goal_enu) -> np.ndarray:
        """The goal as a 3-vector (a 2-vector gets z = takeoff_alt), or AutopilotError if malformed or fenced off."""
        try:
            goal = np.asarray(goal_enu, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise AutopilotError(f"goal must be 2 or 3 numbers (fleet ENU metres), got {goal_enu!r}") from None
        if goal.shape == (2,):
            goal = np.array([goal[0], goal[1], self.config.takeoff_alt])
        if goal.shape != (3,) or not np.all(np.isfinite(goal)):
            raise AutopilotError(f"goal must be 2 or 3 finite numbers (fleet ENU metres), got {goal_enu!r}")
        why = self.config.geofence.violation(goal)
        if why is not None:
            raise AutopilotError(f"goal {_rounded(goal)} (fleet ENU m) refused, no setpoint sent: {why}")
        return goal


def make_autopilot(config: AutopilotConfig | Mapping) -> Autopilot:
    """The autopilot a config asks for: ``kind: mavlink`` -> MavlinkAutopilot, ``kind: kinematic`` -> Kinematic."""
    cfg = AutopilotConfig.from_dict(config)
    if cfg.kind == "kinematic":
        return KinematicAutopilot(cfg)
    return MavlinkAutopilot(cfg)


def _rounded(v) -> list[float] | None:
    return None if v is None else [round(float(x), 3) for x in v]


class _Superseded(Exception):
    """A newer request replaced the running sequence (or the link is closing): stop it quietly."""


class _Refused(Exception):
    """The vehicle refused for good (after retries) or never became ready: the message is the user's."""


# ---------------------------------------------------------------------------- MAVLink


class MavlinkAutopilot(Autopilot):
    """A PX4 or ArduPilot vehicle over MAVLink (pymavlink), spoken to as its companion computer."""

    def __init__(self, config: AutopilotConfig | Mapping):
        cfg = AutopilotConfig.from_dict(config)
        if cfg.origin is None:
            raise AutopilotError("MavlinkAutopilot needs origin [lat, lon, alt] in its config")
        self.config = cfg
        self._device, self._baud, self._transport = _parse_url(cfg.url, cfg.baud)
        self._fleet = FleetFrame(GeodeticPoint(*cfg.origin))
        self._configured_frame = (VehicleFrame.from_home_offset(self._fleet, cfg.home_offset)
                                  if cfg.home_offset is not None else None)
        self._lock = threading.RLock()
        self._ack_cond = threading.Condition(self._lock)
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._vehicle_seen = threading.Event()
        self._requests: queue.Queue = queue.Queue()
        self._threads: list[threading.Thread] = []
        self._conn = None
        self._link_broken = False
        self._started = False
        self._closed = False
        # what the vehicle told us
        self._kind: str | None = None
        self._vehicle_type: int | None = None
        self._connected = False
        self._last_heartbeat: float | None = None
        self._link_lost_at: float | None = None
        self._armed = False
        self._armed_at = 0.0
        self._mode = "unknown"
        self._local_ned: np.ndarray | None = None
        self._local_vel = np.zeros(3)
        self._local_boot_ms = 0
        self._global: GeodeticPoint | None = None
        self._global_rel_alt: float | None = None
        self._global_boot_ms = 0
        self._ekf_flags: int | None = None
        self._landed_state: int | None = None
        self._landed_state_t = 0.0
        self._reported_origin: GeodeticPoint | None = None
        self._derived_origin: GeodeticPoint | None = None
        self._ignored = Counter()
        self._statustexts: deque = deque(maxlen=20)
        self._acks: dict[int, tuple[int, float]] = {}
        # what we are doing
        self._state = "idle"
        self._error: str | None = None
        self._detail: str | None = None
        self._goal: np.ndarray | None = None
        self._carrot: np.ndarray | None = None  # the setpoint being streamed (fleet ENU)
        self._carrot_target: np.ndarray | None = None  # where the carrot is heading (None: stay on the vehicle)
        self._takeoff_z: float | None = None
        self._streaming = False
        self._stream_paused = False
        self._sent_times: deque = deque(maxlen=256)
        self._setpoints_sent = 0
        self._generation = 0
        self._expected_mode: str | None = None
        self._expected_since = 0.0
        self._expected_confirmed = False
        self._failsafe: dict | None = None
        self._frame_cache: tuple = (None, None)

    # ------------------------------------------------------------ lifecycle

    def start(self) -> None:
        if self._closed:
            raise AutopilotError("this autopilot link was closed; make a new one")
        if self._started:
            return
        cfg = self.config
        self._state = "connecting"
        deadline = time.monotonic() + cfg.heartbeat_timeout
        self._conn = self._open(deadline)
        self._started = True
        for name, target in (("rx", self._rx_loop), ("tx", self._tx_loop), ("worker", self._worker_loop)):
            thread = threading.Thread(target=target, name=f"autopilot-{cfg.system_id}-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)
        while not self._vehicle_seen.wait(0.1):
            if time.monotonic() > deadline:
                ignored = ", ".join(f"{n} {what}" for what, n in self._ignored.items()) or "none"
                self.close()
                raise AutopilotError(f"no heartbeat from an autopilot with system id {cfg.system_id} on {cfg.url} "
                                     f"within {cfg.heartbeat_timeout:g} s (heartbeats ignored: {ignored})")
        with self._lock:
            kind, vehicle_type = self._kind, self._vehicle_type
        if cfg.autopilot != "auto" and kind != cfg.autopilot:
            self.close()
            raise AutopilotError(f"config says autopilot {cfg.autopilot} but system {cfg.system_id} on {cfg.url} "
                                 f"is {kind} (from its heartbeat)")
        if kind == "ardupilot" and vehicle_type not in MULTICOPTER_TYPES:
            self.close()
            raise AutopilotError(f"system {cfg.system_id} is an ArduPilot vehicle of MAV_TYPE {vehicle_type}, "
                                 "not a multicopter: only ArduCopter mode numbers are supported")
        with self._lock:
            self._state = "idle"
        log.info("autopilot link %s: %s system %d connected", cfg.url, kind, cfg.system_id)
        self._requests.put(("telemetry", None, None))

    def _open(self, deadline: float):
        os.environ.setdefault("MAVLINK20", "1")  # before pymavlink picks its dialect: speak MAVLink 2
        from pymavlink import mavutil

        cfg = self.config
        while True:
            try:
                conn = mavutil.mavlink_connection(
                    self._device, baud=self._baud, source_system=cfg.system_id,
                    source_component=MAV_COMP_ID_ONBOARD_COMPUTER, retries=0,
                    autoreconnect=self._transport == "serial")
                break
            except Exception as exc:  # OSError, serial.SerialException, ValueError: all "cannot open"
                # ArduPilot SITL may not be listening yet: keep trying TCP until the heartbeat deadline.
                if self._transport == "tcp" and isinstance(exc, ConnectionRefusedError) and \
                        time.monotonic() + 0.5 < deadline:
                    time.sleep(0.5)
                    continue
                raise AutopilotError(f"cannot open autopilot link {cfg.url}: {exc}") from None
        if self._transport == "tcp":
            def broken() -> None:
                self._link_broken = True

            # pymavlink would print and keep reading a dead socket; we reconnect ourselves instead.
            conn.handle_eof = broken
            conn.handle_disconnect = broken
        self._link_broken = False
        return conn

    def close(self) -> None:
        """Stop the threads and close the link (idempotent). Nothing is sent to the vehicle."""
        self._stop.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=3.0)
        self._threads.clear()
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:
                pass
        with self._lock:
            self._connected = False
            self._streaming = False
            if self._state not in ("error",):
                self._state = "closed"
        self._started = False
        self._closed = True

    def pause_setpoints(self, paused: bool = True) -> None:
        """Stop (or resume) sending setpoints without telling anyone: simulates a stalled agent in tests."""
        with self._lock:
            self._stream_paused = paused

    # ------------------------------------------------------------ the interface

    def position_enu(self) -> np.ndarray | None:
        with self._lock:
            frame = self._frame()
            if self._local_ned is not None and frame is not None:
                return frame.local_ned_to_fleet_enu(self._local_ned)
            if self._global is not None:
                return self._fleet.geodetic_to_enu(self._global)
            return None

    def go_to(self, goal_enu: np.ndarray) -> None:
        self._require_started()
        goal = self._accepted_goal(goal_enu)
        with self._lock:
            if not self._connected:
                raise AutopilotError(f"system {self.config.system_id}: no link to the autopilot "
                                     f"({self._state}); goal not sent")
            self._goal = goal
            self._error = None
            if self._state in FLYING_STATES:
                if self._takeoff_z is None:
                    self._carrot_target = goal
                if self._state == "at_goal":
                    self._state = "flying"
                return  # the running stream just heads for the new goal
            if self._state == "arming":
                return  # the sequence in progress reads the latest goal
            self._generation += 1
            self._state = "arming"
            self._detail = "starting"
            self._requests.put(("goto", self._generation, None))


    def failsafe(self, reason: str) -> None:
        self._require_started()
        action = self.config.failsafe_action
        with self._lock:
            self._failsafe = {"reason": str(reason), "action": action, "time": time.time(), "sent": True}
        log.warning("system %d: failsafe (%s): %s", self.config.system_id, reason, action)
        self._action(action)

    def status(self) -> dict:
        with self._lock:
            position = self.position_enu()
            frame = self._frame()
            distance = (None if position is None or self._goal is None
                        else round(float(np.linalg.norm(position - self._goal)), 3))
            ekf_ready = None if self._ekf_flags is None else _ekf_ready(self._ekf_flags)
            kind = self._kind or (self.config.autopilot if self.config.autopilot != "auto" else "unknown")
            age = None if self._last_heartbeat is None else round(time.monotonic() - self._last_heartbeat, 3)
            return {
                "autopilot": kind,
                "connected": self._connected,
                "armed": self._armed,
                "mode": self._mode,
                "state": self._state,
                "error": self._error,
                "position": _rounded(position),
                "goal": _rounded(self._goal),
                "setpoint_hz": round(self._measured_setpoint_hz(), 2),
                "system_id": self.config.system_id,
                "url": self.config.url,
                "detail": self._detail,
                "failsafe": None if self._failsafe is None else dict(self._failsafe),
                "distance_to_goal": distance,
                "heartbeat_age_s": age,
                "setpoints_sent": self._setpoints_sent,
                "ekf_ready": ekf_ready,
                "vehicle_origin": None if frame is None else frame.vehicle_origin.as_list(),
                "home_enu": None if frame is None else _rounded(frame.home_offset_enu),
            }

    # ------------------------------------------------------------ helpers

    def _require_started(self) -> None:
        if self._closed:
            raise AutopilotError(f"system {self.config.system_id}: the autopilot link is closed")
        if not self._started:
            raise AutopilotError(f"system {self.config.system_id}: call start() before commanding the autopilot")

    def _who(self) -> str:
        name = {"px4": "PX4", "ardupilot": "ArduPilot"}.get(self._kind or "", "the autopilot")
        return f"{name} (system {self.config.system_id})"

    def _frame(self) -> VehicleFrame | None:
        """The vehicle's LOCAL_NED frame: configured home_offset, else GPS_GLOBAL_ORIGIN, else derived."""
        if self._configured_frame is not None:
            return self._configured_frame
        origin = self._reported_origin or self._derived_origin
        if origin is None:
            return None
        if self._frame_cache[0] != origin:
            self._frame_cache = (origin, VehicleFrame(self._fleet, origin))
        return self._frame_cache[1]

    def _measured_setpoint_hz(self) -> float:
        now = time.monotonic()
        times = [t for t in self._sent_times if now - t <= 2.0]
        if len(times) < 2 or now - times[-1] > max(0.5, 3.0 / self.config.setpoint_hz):
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])

    def _on_ground(self) -> bool:
        if not self._armed:
            return True
        if self._landed_state is not None and time.monotonic() - self._landed_state_t < 3.0:
            return self._landed_state == MAV_LANDED_STATE_ON_GROUND
        if self._global_rel_alt is not None:
            return self._global_rel_alt < 0.5
        return False

    def _recent_statustext(self, since: float) -> str | None:
        texts = [text for t, _, text in self._statustexts if t >= since]
        return texts[-1] if texts else None

    # ------------------------------------------------------------ receiving

    def _rx_loop(self) -> None:
        last_reconnect = 0.0
        while not self._stop.is_set():
            msg = None
            if self._link_broken:
                if time.monotonic() - last_reconnect >= 1.0:
                    last_reconnect = time.monotonic()
                    self._reconnect_tcp()
                else:
                    self._stop.wait(0.1)
            else:
                conn = self._conn
                if conn is None:
                    break
                try:
                    msg = conn.recv_match(blocking=True, timeout=0.1)
                except Exception as exc:  # a dying socket or serial port: the watchdog reports the loss
                    log.debug("system %d: receive error: %s", self.config.system_id, exc)
                    self._stop.wait(0.2)
            if msg is not None:
                try:
                    self._handle(msg)
                except Exception:
                    log.exception("system %d: cannot handle %s", self.config.system_id, msg.get_type())
            self._watchdog()

    def _reconnect_tcp(self) -> None:
        from pymavlink import mavutil

        try:
            conn = mavutil.mavlink_connection(self._device, source_system=self.config.system_id,
                                              source_component=MAV_COMP_ID_ONBOARD_COMPUTER, retries=0)
        except Exception:
            return
        with self._send_lock:
            old, self._conn = self._conn, conn
            conn.handle_eof = conn.handle_disconnect = lambda: setattr(self, "_link_broken", True)
            self._link_broken = False
        if old is not None:
            try:
                old.close()
            except Exception:
                pass
        log.info("system %d: TCP link %s reopened", self.config.system_id, self.config.url)

    def _from_vehicle(self, msg) -> bool:
        return (self._kind is not None and msg.get_srcSystem() == self.config.system_id
                and msg.get_srcComponent() == MAV_COMP_ID_AUTOPILOT1)

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg)
            return
        if kind == "BAD_DATA":
            return
        with self._lock:
            if not self._from_vehicle(msg):
                return
            if kind == "LOCAL_POSITION_NED":
                if not all(math.isfinite(v) for v in (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)):
                    return  # PX4 sends NaN while its estimate is invalid
                self._local_ned = np.array([msg.x, msg.y, msg.z], dtype=float)
                self._local_vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
                self._local_boot_ms = msg.time_boot_ms
                self._maybe_derive_origin()
            elif kind == "GLOBAL_POSITION_INT":
                if msg.lat == 0 and msg.lon == 0:
                    return  # no GPS fix yet: (0, 0) is not a position
                self._global = GeodeticPoint.from_mavlink_int(msg.lat, msg.lon, msg.alt)
                self._global_rel_alt = msg.relative_alt * 1e-3
                self._global_boot_ms = msg.time_boot_ms
                self._maybe_derive_origin()
            elif kind == "GPS_GLOBAL_ORIGIN":
                if msg.latitude == 0 and msg.longitude == 0:
                    return
                origin = GeodeticPoint.from_mavlink_int(msg.latitude, msg.longitude, msg.altitude)
                if origin != self._reported_origin:
                    self._reported_origin = origin
                    self._check_origin_against_config(origin)
            elif kind == "EKF_STATUS_REPORT":
                self._ekf_flags = int(msg.flags)
            elif kind == "EXTENDED_SYS_STATE":
                self._landed_state = int(msg.landed_state)
                self._landed_state_t = time.monotonic()
            elif kind == "COMMAND_ACK":
                target_system = getattr(msg, "target_system", 0)
                target_component = getattr(msg, "target_component", 0)
                if target_system in (0, self.config.system_id) and \
                        target_component in (0, MAV_COMP_ID_ONBOARD_COMPUTER):
                    self._acks[int(msg.command)] = (int(msg.result), time.monotonic())
                    self._ack_cond.notify_all()
            elif kind == "STATUSTEXT":
                text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(errors="replace")
                text = text.rstrip("\x00").strip()
                self._statustexts.append((time.monotonic(), int(msg.severity), text))
                log.info("system %d says: %s", self.config.system_id, text)

    def _on_heartbeat(self, msg) -> None:
        cfg = self.config
        src_system, src_component = msg.get_srcSystem(), msg.get_srcComponent()
        with self._lock:
            if src_component != MAV_COMP_ID_AUTOPILOT1 or msg.type in NOT_A_VEHICLE_TYPES or \
                    msg.autopilot == MAV_AUTOPILOT_INVALID:
                self._ignored[f"from {src_system}/{src_component} (type {msg.type})"] += 1
                return
            if src_system != cfg.system_id:
                self._ignored[f"from other system {src_system}"] += 1
                return
            if msg.autopilot == MAV_AUTOPILOT_PX4:
                kind = "px4"
            elif msg.autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
                kind = "ardupilot"
            else:
                self._ignored[f"unsupported autopilot {msg.autopilot}"] += 1
                return
            now = time.monotonic()
            if self._kind is None:
                self._kind, self._vehicle_type = kind, int(msg.type)
            self._last_heartbeat = now
            armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
            if armed and not self._armed:
                self._armed_at = now
            self._armed = armed
            self._mode = _mode_name(kind, int(msg.custom_mode))
            if not self._connected:
                self._connected = True
                if self._link_lost_at is not None:
                    self._on_link_recovered(now)
        self._vehicle_seen.set()

    def _maybe_derive_origin(self) -> None:
        """Without home_offset or GPS_GLOBAL_ORIGIN, infer the EKF origin from both position messages once."""
        if self._configured_frame is not None or self._reported_origin is not None or self._derived_origin:
            return
        if self._local_ned is None or self._global is None:
            return
        skew_s = (self._global_boot_ms - self._local_boot_ms) * 1e-3
        if abs(skew_s) > 0.5:
            return
        local_then = self._local_ned + self._local_vel * skew_s
        self._derived_origin = origin_from_positions(local_then, self._global)
        log.info("system %d: EKF origin inferred from positions: %s", self.config.system_id, self._derived_origin)

    def _check_origin_against_config(self, origin: GeodeticPoint) -> None:
        if self._configured_frame is None:
            return
        offset = self._fleet.geodetic_to_enu(origin)
        error = float(np.linalg.norm(offset - self._configured_frame.home_offset_enu))
        if error > 5.0:
            log.warning("system %d: vehicle reports its EKF origin %.1f m from the configured home_offset %s; "
                        "using the configured one", self.config.system_id, error, list(self.config.home_offset))

    def _watchdog(self) -> None:
        with self._lock:
            if not self._connected or self._last_heartbeat is None:
                return
            silent = time.monotonic() - self._last_heartbeat
            if silent <= self.config.link_timeout:
                return
            self._connected = False
            self._link_lost_at = time.monotonic()
            action = self.config.failsafe_action
            self._generation += 1  # abort any sequence
            self._streaming = False
            self._state = "link_lost"
            self._error = (f"autopilot link lost: no heartbeat from system {self.config.system_id} "
                           f"for {silent:.1f} s; failsafe action {action}")
            self._detail = None
            was_armed = self._armed
            self._failsafe = {"reason": "autopilot link lost", "action": action, "time": time.time(),
                              "sent": was_armed}
        log.warning("system %d: %s", self.config.system_id, self._error)
        if was_armed:
            # The link may be one-way only: try once, without waiting for an ack that may never come.
            self._send_command(MAV_CMD_DO_SET_MODE, self._action_mode_params(action), 0)

    def _on_link_recovered(self, now: float) -> None:
        lost_for = now - self._link_lost_at
        self._link_lost_at = None
        if self._state == "link_lost":
            self._state = _MODE_STATE.get(self._mode, "overridden") if self._armed else "idle"
            self._detail = f"link recovered after {lost_for:.1f} s; send a goal again to resume"
            self._error = None
        log.warning("system %d: autopilot link recovered after %.1f s", self.config.system_id, lost_for)

    # ------------------------------------------------------------ sending

    def _send(self, build) -> bool:
        """Send one message built by ``build(mav)``; False when the link cannot take it."""
        with self._send_lock:
            conn = self._conn
            if conn is None or self._link_broken:
                return False
            try:
                build(conn.mav)
                return True
            except Exception as exc:
                log.debug("system %d: send failed: %s", self.config.system_id, exc)
                return False

    def _send_command(self, command: int, params, confirmation: int) -> bool:
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        sysid = self.config.system_id
        return self._send(lambda mav: mav.command_long_send(sysid, MAV_COMP_ID_AUTOPILOT1, command, confirmation, *p))

    def _send_heartbeat(self) -> None:
        self._send(lambda mav: mav.heartbeat_send(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0,
                                                  MAV_STATE_ACTIVE))

    def _send_setpoint(self, point_enu: np.ndarray, frame: VehicleFrame) -> bool:
        sysid = self.config.system_id
        boot_ms = int(time.monotonic() * 1000) & 0xFFFFFFFF
        if self.config.setpoint_frame == "global_int":
            geo = self._fleet.enu_to_geodetic(point_enu)
            lat, lon, _ = geo.to_mavlink_int()
            rel_alt = geo.alt_m - frame.vehicle_origin.alt_m  # relative to home: home is the EKF origin here
            return self._send(lambda mav: mav.set_position_target_global_int_send(
                boot_ms, sysid, MAV_COMP_ID_AUTOPILOT1, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, TYPE_MASK_POSITION_ONLY,
                lat, lon, rel_alt, 0, 0, 0, 0, 0, 0, 0, 0))
        n, e, d = frame.fleet_enu_to_local_ned(point_enu)
        return self._send(lambda mav: mav.set_position_target_local_ned_send(
            boot_ms, sysid, MAV_COMP_ID_AUTOPILOT1, MAV_FRAME_LOCAL_NED, TYPE_MASK_POSITION_ONLY,
            n, e, d, 0, 0, 0, 0, 0, 0, 0, 0))

    def _tx_loop(self) -> None:
        period = 1.0 / self.config.setpoint_hz
        now = time.monotonic()
        next_setpoint, next_heartbeat, last_tick = now, now, now
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_heartbeat:
                self._send_heartbeat()
                next_heartbeat = now + 1.0
            if now >= next_setpoint:
                try:
                    self._setpoint_tick(min(now - last_tick, 0.25))
                except Exception:
                    log.exception("system %d: setpoint tick failed", self.config.system_id)
                last_tick = now
                next_setpoint += period
                if next_setpoint < now - period:  # fell behind (loaded machine): no burst to catch up
                    next_setpoint = now + period
            wait = min(next_setpoint, next_heartbeat) - time.monotonic()
            if wait > 0:
                self._stop.wait(wait)

    def _setpoint_tick(self, dt: float) -> None:
        with self._lock:
            self._supervise()
            if not self._streaming or self._stream_paused or not self._connected:
                return
            frame = self._frame()
            position = self.position_enu()
            if frame is None or position is None:
                return
            if self._carrot is None or self._carrot_target is None or self._state == "arming":
                self._carrot = position.copy()  # before takeoff: "stay where you are"
            if self._carrot_target is not None and self._state in FLYING_STATES:
                delta = self._carrot_target - self._carrot
                distance = float(np.linalg.norm(delta))
                step = self.config.speed_max * dt
                if distance <= step:
                    self._carrot = self._carrot_target.copy()
                else:
                    self._carrot = self._carrot + delta * (step / distance)
                # Keep the carrot near the vehicle so that a hold or a slow vehicle does not leave it far ahead.
                lead_max = max(2.0, 1.5 * self.config.speed_max)
                lead = self._carrot - position
                lead_norm = float(np.linalg.norm(lead))
                if lead_norm > lead_max:
                    self._carrot = position + lead * (lead_max / lead_norm)
            setpoint = self._carrot.copy()
        if self._send_setpoint(setpoint, frame):
            with self._lock:
                self._sent_times.append(time.monotonic())
                self._setpoints_sent += 1

    def _supervise(self) -> None:
        """State changes seen from the telemetry: takeoff done, at the goal, mode taken away, landed."""
        now = time.monotonic()
        state = self._state
        if state in FLYING_STATES:
            expected = self._expected_mode
            if expected is not None:
                if self._mode == expected:
                    self._expected_confirmed = True
                elif self._expected_confirmed or now - self._expected_since > 3.0:
                    self._on_mode_taken(expected)
                    return
            if not self._armed and now - self._armed_at > 2.0:
                self._streaming = False
                self._expected_mode = None
                said = self._recent_statustext(now - 5.0)
                self._state = "error"
                self._error = f"{self._who()} disarmed during {state}" + (f" (it says: '{said}')" if said else "")
                log.warning("system %d: %s", self.config.system_id, self._error)
                return
            position = self.position_enu()
            if position is None or self._goal is None:
                return
            if self._takeoff_z is not None and state == "takeoff" and self._kind == "px4":
                if position[2] >= self._takeoff_z - 0.3:
                    self._takeoff_z = None
                    self._carrot_target = self._goal
                    self._state = "flying"
                    self._detail = "took off; heading for the goal"
                return
            distance = float(np.linalg.norm(position - self._goal))
            carrot_at_goal = self._carrot_target is not None and np.allclose(self._carrot_target, self._goal)
            if state == "flying" and carrot_at_goal and distance <= self.config.goal_tolerance:
                self._state = "at_goal"
                self._detail = "at the goal; holding it with setpoints"
            elif state == "at_goal" and distance > 2 * self.config.goal_tolerance:
                self._state = "flying"
        elif state in ("landing", "returning") and not self._armed and now - self._armed_at > 2.0:
            self._state = "idle"
            self._detail = "landed and disarmed"

    def _on_mode_taken(self, expected: str) -> None:
        said = self._recent_statustext(time.monotonic() - 5.0)
        self._streaming = False
        self._expected_mode = None
        self._state = _MODE_STATE.get(self._mode, "overridden")
        self._detail = (f"vehicle left {expected} for {self._mode}" + (f" (it says: '{said}')" if said else "")
                        + "; goal suspended, send a goal again to resume")
        log.warning("system %d: %s", self.config.system_id, self._detail)

    # ------------------------------------------------------------ the worker: command sequences

    def _worker_loop(self) -> None:
        while not self._stop.is_set():
            try:
                job, generation, arg = self._requests.get(timeout=0.2)
            except queue.Empty:
                continue
            if generation is not None and generation != self._generation:
                continue  # superseded before it started
            try:
                if job == "telemetry":
                    self._request_telemetry()
                elif job == "goto":
                    if self._kind == "px4":
                        self._goto_px4(generation)
                    else:
                        self._goto_ardupilot(generation)
                elif job == "action":
                    self._run_action(generation, arg)
            except _Superseded:
                pass
            except _Refused as exc:
                self._fail(generation, str(exc))
            except Exception as exc:  # a bug must not kill the link: report it like a refusal
                log.exception("system %d: %s failed", self.config.system_id, job)
                self._fail(generation, f"internal error during {job}: {exc!r}")

    def _fail(self, generation: int | None, message: str) -> None:
        with self._lock:
            if generation is not None and generation != self._generation:
                return
            self._state = "error"
            self._error = message
            self._detail = None
            self._streaming = False
            self._expected_mode = None
        log.error("system %d: %s", self.config.system_id, message)

    def _check(self, generation: int | None) -> None:
        if self._stop.is_set() or (generation is not None and generation != self._generation):
            raise _Superseded()

    def _sleep(self, seconds: float, generation: int | None) -> None:
        deadline = time.monotonic() + seconds
        while True:
            self._check(generation)
            left = deadline - time.monotonic()
            if left <= 0:
                return
            self._stop.wait(min(left, 0.05))

    def _set_detail(self, generation: int | None, detail: str, state: str | None = None) -> None:
        with self._lock:
            self._check(generation)
            self._detail = detail
            if state is not None:
                self._state = state
        log.info("system %d: %s", self.config.system_id, detail)

    def _command(self, generation: int | None, command: int, name: str, params, *, retries: int | None = None,
                 hint: str = "") -> None:
        """Send a COMMAND_LONG until it is ACCEPTED, with bounded retries; _Refused with the reason otherwise."""
        cfg = self.config
        attempts = cfg.command_retries if retries is None else retries
        reason = "?"
        attempt = 0
        for attempt in range(1, attempts + 1):
            self._check(generation)
            with self._lock:
                self._acks.pop(command, None)
                sent_at = time.monotonic()
            self._send_command(command, params, min(attempt - 1, 255))
            result = self._wait_ack(command, sent_at, generation)
            if result == MAV_RESULT_ACCEPTED:
                return
            with self._lock:
                said = self._recent_statustext(sent_at - 0.2)
            reason = (f"no COMMAND_ACK within {cfg.command_timeout:g} s" if result is None
                      else MAV_RESULT_NAMES.get(result, f"result {result}"))
            if said:
                reason += f" (it says: '{said}')"
            if result == MAV_RESULT_UNSUPPORTED:
                break  # asking again will not help
            if attempt < attempts:
                with self._lock:
                    self._check(generation)
                    self._detail = f"{name} refused: {reason}; retry {attempt}/{attempts - 1}"
                log.warning("system %d: %s", cfg.system_id, self._detail)
                self._sleep(cfg.retry_interval, generation)
        raise _Refused(f"{self._who()} refused {name}: {reason}, after {attempt} attempt(s)"
                       + (f"; {hint}" if hint else ""))

    def _wait_ack(self, command: int, sent_at: float, generation: int | None) -> int | None:
        deadline = sent_at + self.config.command_timeout
        with self._ack_cond:
            while True:
                self._check(generation)
                ack = self._acks.get(command)
                if ack is not None and ack[1] >= sent_at:
                    if ack[0] != MAV_RESULT_IN_PROGRESS:
                        return ack[0]
                    deadline = max(deadline, ack[1] + self.config.command_timeout)  # still working on it
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._ack_cond.wait(min(left, 0.1))

    def _request_telemetry(self) -> None:
        cfg = self.config
        wanted = [(MSG_LOCAL_POSITION_NED, cfg.telemetry_hz), (MSG_GLOBAL_POSITION_INT, cfg.telemetry_hz),
                  (MSG_EXTENDED_SYS_STATE, 2.0)]
        if self._kind == "ardupilot":
            wanted.append((MSG_EKF_STATUS_REPORT, 2.0))
        for msg_id, hz in wanted:
            try:
                self._command(None, MAV_CMD_SET_MESSAGE_INTERVAL, f"SET_MESSAGE_INTERVAL for message {msg_id}",
                              [msg_id, 1e6 / hz], retries=2)
            except _Refused as exc:
                log.warning("system %d: %s", cfg.system_id, exc)  # not fatal: it may stream it anyway
        if self._configured_frame is None:
            try:
                self._command(None, MAV_CMD_REQUEST_MESSAGE, "REQUEST_MESSAGE GPS_GLOBAL_ORIGIN",
                              [MSG_GPS_GLOBAL_ORIGIN], retries=2)
            except _Refused as exc:
                log.info("system %d: %s; the origin will be inferred from positions", cfg.system_id, exc)

    def _wait_position(self, generation: int) -> tuple[np.ndarray, VehicleFrame]:
        deadline = time.monotonic() + self.config.ready_timeout
        self._set_detail(generation, "waiting for the vehicle's position and EKF origin")
        while True:
            with self._lock:
                frame = self._frame()
                position = self.position_enu()
            if frame is not None and position is not None and self._local_ned is not None:
                break
            if time.monotonic() > deadline:
                raise _Refused(f"{self._who()}: no LOCAL_POSITION_NED / GLOBAL_POSITION_INT (or no EKF origin) "
                               f"after {self.config.ready_timeout:g} s; set home_offset or check the GPS")
            self._sleep(0.1, generation)
        offset = frame.home_offset_enu
        if float(np.hypot(offset[0], offset[1])) > self.config.max_origin_distance:
            raise _Refused(f"{self._who()}: its EKF origin is {np.hypot(offset[0], offset[1]):.0f} m from the fleet "
                           f"origin (max_origin_distance {self.config.max_origin_distance:g} m): check origin and "
                           "home_offset in the config")
        return position, frame

    def _expect_mode(self, mode: str) -> None:
        with self._lock:
            self._expected_mode = mode
            self._expected_since = time.monotonic()
            self._expected_confirmed = self._mode == mode

    def _arm(self, generation: int) -> None:
        if self._armed:
            return
        if self.config.arm:
            self._set_detail(generation, "arming")
            self._command(generation, MAV_CMD_COMPONENT_ARM_DISARM, "arming (COMPONENT_ARM_DISARM 400)", [1],
                          hint="check the vehicle's pre-arm checks")
            with self._lock:
                self._armed = True  # the next heartbeat confirms; supervision tolerates 2 s of disagreement
                self._armed_at = time.monotonic()
            return
        self._set_detail(generation, "waiting for the vehicle to be armed (config arm: false)")
        deadline = time.monotonic() + self.config.ready_timeout
        while not self._armed:
            if time.monotonic() > deadline:
                raise _Refused(f"{self._who()} was not armed within {self.config.ready_timeout:g} s "
                               "(config arm: false, so the agent does not arm it)")
            self._sleep(0.1, generation)

    def _goto_px4(self, generation: int) -> None:
        cfg = self.config
        self._wait_position(generation)
        with self._lock:
            self._check(generation)
            self._carrot = None
            self._carrot_target = None
            self._takeoff_z = None
            self._streaming = True
            start_count = self._setpoints_sent
        self._set_detail(generation, "streaming setpoints before OFFBOARD")
        self._sleep(cfg.offboard_prestream, generation)
        deadline = time.monotonic() + 5.0
        while self._setpoints_sent - start_count < 3:  # a loaded machine: make sure the stream really runs
            if time.monotonic() > deadline:
                raise _Refused(f"{self._who()}: the setpoint stream did not start (link down?)")
            self._sleep(0.05, generation)
        if self._mode != "OFFBOARD":
            self._set_detail(generation, "switching to OFFBOARD")
            self._command(generation, MAV_CMD_DO_SET_MODE, "OFFBOARD (DO_SET_MODE 176, main mode 6)",
                          [1, *PX4_OFFBOARD], hint="PX4 needs a running setpoint stream and a position estimate")
        self._expect_mode("OFFBOARD")
        was_on_ground = self._on_ground()
        self._arm(generation)
        with self._lock:
            self._check(generation)
            position = self.position_enu()
            if was_on_ground:
                self._takeoff_z = float(position[2]) + cfg.takeoff_alt
                self._carrot_target = np.array([position[0], position[1], self._takeoff_z])
                self._state = "takeoff"
                self._detail = f"taking off to {cfg.takeoff_alt:g} m"
            else:
                self._carrot_target = self._goal
                self._state = "flying"
                self._detail = "heading for the goal"

    def _goto_ardupilot(self, generation: int) -> None:
        cfg = self.config
        self._wait_position(generation)
        airborne = self._armed and not self._on_ground()
        if self._mode != "GUIDED":
            self._set_detail(generation, "switching to GUIDED")
            self._command(generation, MAV_CMD_DO_SET_MODE, "GUIDED (DO_SET_MODE 176, mode 4)", [1, ARDUCOPTER_GUIDED])
        self._expect_mode("GUIDED")
        if not airborne:
            self._wait_ekf(generation)
            self._arm(generation)
            self._set_detail(generation, f"taking off to {cfg.takeoff_alt:g} m", state="takeoff")
            with self._lock:
                start_z = float(self.position_enu()[2])
                self._takeoff_z = start_z + cfg.takeoff_alt
            self._command(generation, MAV_CMD_NAV_TAKEOFF, "takeoff (NAV_TAKEOFF 22)", [0, 0, 0, 0, 0, 0,
                                                                                        cfg.takeoff_alt],
                          hint="ArduPilot takes off only when armed, in GUIDED, landed, and with a ready EKF")
            deadline = time.monotonic() + cfg.takeoff_timeout
            while True:
                with self._lock:
                    z = float(self.position_enu()[2])
                if z >= self._takeoff_z - max(0.3, 0.05 * cfg.takeoff_alt):
                    break
                if time.monotonic() > deadline:
                    raise _Refused(f"{self._who()} did not reach the takeoff altitude {cfg.takeoff_alt:g} m within "
                                   f"{cfg.takeoff_timeout:g} s (at {z - start_z:.1f} m)")
                self._sleep(0.05, generation)
        try:
            self._command(generation, MAV_CMD_DO_CHANGE_SPEED, "speed cap (DO_CHANGE_SPEED 178)",
                          [1, cfg.speed_max, -1], retries=2)
        except _Refused as exc:
            log.warning("system %d: %s; the setpoint steps still cap the speed", cfg.system_id, exc)
        with self._lock:
            self._check(generation)
            self._takeoff_z = None
            self._carrot = None
            self._carrot_target = self._goal
            self._streaming = True
            self._state = "flying"
            self._detail = "heading for the goal"

    def _wait_ekf(self, generation: int) -> None:
        deadline = time.monotonic() + self.config.ready_timeout
        self._set_detail(generation, "waiting for the EKF (GPS position) before arming")
        while True:
            with self._lock:
                flags = self._ekf_flags
            if flags is not None and _ekf_ready(flags):
                return
            if time.monotonic() > deadline:
                seen = "no EKF_STATUS_REPORT received" if flags is None else f"EKF flags 0x{flags:x}"
                raise _Refused(f"{self._who()}: EKF not ready after {self.config.ready_timeout:g} s ({seen}); "
                               "it needs a GPS position before arming and takeoff")
            self._sleep(0.1, generation)

    def _action_mode_params(self, action: str) -> list[float]:
        if self._kind == "px4":
            return [1, *PX4_ACTION_MODES[action]]
        return [1, ARDUCOPTER_ACTION_MODES[action]]

    def _action(self, action: str) -> None:
        self._require_started()
        with self._lock:
            self._generation += 1
            if self._carrot is not None:
                self._carrot_target = self._carrot.copy()  # freeze the stream until the mode switch lands
                self._takeoff_z = None
            self._state = ACTION_STATE[action]
            self._detail = f"{action} requested"
            self._error = None
            self._requests.put(("action", self._generation, action))

    def _run_action(self, generation: int, action: str) -> None:
        if self._kind == "px4":
            name = {"hold": "AUTO.LOITER", "land": "AUTO.LAND", "rtl": "AUTO.RTL"}[action]
        else:
            name = {"hold": "BRAKE", "land": "LAND", "rtl": "RTL"}[action]
        try:
            self._command(generation, MAV_CMD_DO_SET_MODE, f"{action} ({name}, DO_SET_MODE 176)",
                          self._action_mode_params(action))
        except _Refused as exc:
            with self._lock:
                if action == "hold" and self._streaming and self._mode in ("OFFBOARD", "GUIDED"):
                    # Still ours: hovering on a fixed setpoint is a hold too.
                    self._state = "holding"
                    self._error = f"{exc}; holding on a fixed setpoint in {self._mode} instead"
                    log.warning("system %d: %s", self.config.system_id, self._error)
                    return
            raise
        with self._lock:
            self._check(generation)
            self._streaming = False
            self._expected_mode = None
            self._detail = f"{name} accepted"


def _ekf_ready(flags: int) -> bool:
    return (flags & EKF_NEEDED_FLAGS) == EKF_NEEDED_FLAGS and not flags & EKF_CONST_POS_MODE


def _mode_name(kind: str, custom_mode: int) -> str:
    if kind == "px4":
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        return PX4_MODE_NAMES.get((main, sub if main == 4 else 0), f"PX4 mode {main}/{sub}")
    return ARDUCOPTER_MODE_NAMES.get(custom_mode, f"copter mode {custom_mode}")


# ---------------------------------------------------------------------------- in-process kinematic vehicle


class KinematicAutopilot(Autopilot):
    """A point vehicle in the fleet frame, no MAVLink: for the agent's own tests and fast simulations.

    It starts disarmed on the ground at ``start_position`` (default ``home_offset``, else the origin),
    takes off vertically to ``takeoff_alt``, then flies straight to the goal at ``speed_max``. Motion is
    computed from the clock when asked (no thread), so a fake ``clock`` makes it deterministic.
    """

    VERTICAL_SPEED_FRACTION = 1.0  # climbs and descends at speed_max too: keeps simulations simple

    def __init__(self, config: AutopilotConfig | Mapping | None = None, clock=time.monotonic):
        cfg = AutopilotConfig.from_dict(config if config is not None else {"kind": "kinematic"})
        self.config = cfg
        self._clock = clock
        start = cfg.start_position or cfg.home_offset or (0.0, 0.0, 0.0)
        self._home = np.array(cfg.home_offset or start, dtype=float)
        self._position = np.array(start, dtype=float)
        self._ground_z = float(self._position[2])
        self._lock = threading.RLock()
        self._t = clock()
        self._started = False
        self._closed = False
        self._armed = False
        self._state = "idle"
        self._mode = "IDLE"
        self._goal: np.ndarray | None = None
        self._waypoints: list[np.ndarray] = []  # what remains of the current path
        self._then = "at_goal"  # state when the path is done: at_goal, holding, or "land"
        self._error: str | None = None
        self._failsafe: dict | None = None

    def start(self) -> None:
        if self._closed:
            raise AutopilotError("this autopilot was closed; make a new one")
        with self._lock:
            self._started = True
            self._t = self._clock()

    def close(self) -> None:
        with self._lock:
            self._advance()
            self._started = False
            self._closed = True

    def _require_started(self) -> None:
        if not self._started:
            raise AutopilotError("call start() before commanding the autopilot" if not self._closed
                                 else "the autopilot is closed")

    def _advance(self) -> None:
        now = self._clock()
        budget = max(0.0, now - self._t) * self.config.speed_max  # metres it may move
        self._t = now
        while self._waypoints and budget > 0:
            target = self._waypoints[0]
            delta = target - self._position
            distance = float(np.linalg.norm(delta))
            if distance <= budget:
                self._position = target.copy()
                budget -= distance
                self._waypoints.pop(0)
                if self._state == "takeoff" and self._waypoints:
                    self._state = "flying"
            else:
                self._position = self._position + delta * (budget / distance)
                budget = 0.0
        if not self._waypoints and self._state in ("takeoff", "flying", "landing", "returning"):
            if self._then == "land":
                self._armed = False
                self._state = "idle"
                self._mode = "IDLE"
            else:
                self._state = self._then

    def position_enu(self) -> np.ndarray | None:
        with self._lock:
            self._advance()
            return self._position.copy()

    def go_to(self, goal_enu: np.ndarray) -> None:
        self._require_started()
        goal = self._accepted_goal(goal_enu)
        with self._lock:
            self._advance()
            self._goal = goal
            self._error = None
            self._armed = True
            self._mode = "GOTO"
            self._then = "at_goal"
            if self._position[2] <= self._ground_z + 0.05:
                climb = self._position.copy()
                climb[2] = self._ground_z + self.config.takeoff_alt
                self._waypoints = [climb, goal]
                self._state = "takeoff"
            else:
                self._waypoints = [goal]
                self._state = "flying"
            self._advance()

    def failsafe(self, reason: str) -> None:
        self._require_started()
        with self._lock:
            self._failsafe = {"reason": str(reason), "action": self.config.failsafe_action, "time": time.time(),
                              "sent": True}
        self._action(self.config.failsafe_action)

    def _action(self, action: str) -> None:
        self._require_started()
        with self._lock:
            self._advance()
            self._error = None
            here = self._position.copy()
            on_ground = here[2] <= self._ground_z + 0.05
            if action == "hold" or (on_ground and action == "land"):
                self._waypoints = []
                self._state = "holding" if not on_ground else "idle"
                self._mode = "HOLD"
                if on_ground:
                    self._armed = False
                return
            if action == "land":
                self._waypoints = [np.array([here[0], here[1], self._ground_z])]
                self._state, self._mode = "landing", "LAND"
            else:
                self._waypoints = [np.array([self._home[0], self._home[1], here[2]]),
                                   np.array([self._home[0], self._home[1], self._ground_z])]
                self._state, self._mode = "returning", "RTL"
            self._then = "land"
            self._advance()

    def status(self) -> dict:
        with self._lock:
            self._advance()
            distance = None if self._goal is None else round(float(np.linalg.norm(self._position - self._goal)), 3)
            return {
                "autopilot": "kinematic",
                "connected": self._started,
                "armed": self._armed,
                "mode": self._mode,
                "state": self._state if self._started or not self._closed else "closed",
                "error": self._error,
                "position": _rounded(self._position),
                "goal": _rounded(self._goal),
                "setpoint_hz": 0.0,  # no setpoint stream: the motion is computed
                "system_id": self.config.system_id,
                "detail": None,
                "failsafe": None if self._failsafe is None else dict(self._failsafe),
                "distance_to_goal": distance,
            }
