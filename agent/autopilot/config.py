"""The autopilot link's configuration (one robot's `autopilot:` entry) and the geofence goals must be in."""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

from agent.autopilot.protocol import ACTIONS
from agent.frames import FrameError, GeodeticPoint
from fleet.errors import FleetError


class AutopilotError(FleetError):
    """A goal or command the autopilot link refuses, or a link that cannot be opened. The message says why."""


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
    link_timeout: float = 3.0  # s without any message from the vehicle: link lost
    resume_timeout: float = 60.0  # s: a link back within this resumes the goal (or the command) that stood
    link_lost_grace_s: float = 5.0  # s after a declared link loss: health() degraded, then lost (goal handed over)
    battery_min_percent: float = 20.0  # below this health() is lost, goals are refused (0: no battery check)
    battery_action: str = "rtl"  # what a vehicle flying a goal does when its battery falls below: hold, land, rtl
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
    signing_key: str | None = None  # MAVLink 2 signing key file (`fleet mavlink-key init`); None: unsigned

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
        if self.battery_action not in ACTIONS:
            raise AutopilotError(f"autopilot config: battery_action must be hold, land or rtl, "
                                 f"got {self.battery_action!r}")
        if self.setpoint_frame not in ("local_ned", "global_int"):
            raise AutopilotError(f"autopilot config: setpoint_frame must be local_ned or global_int, "
                                 f"got {self.setpoint_frame!r}")
        if not isinstance(self.url, str) or not self.url:
            raise AutopilotError(f"autopilot config: url must be a non-empty string, got {self.url!r}")
        if self.signing_key is not None and (not isinstance(self.signing_key, str) or not self.signing_key):
            raise AutopilotError(f"autopilot config: signing_key must be the path of a key file, "
                                 f"got {self.signing_key!r}")
        if not isinstance(self.arm, bool):
            raise AutopilotError(f"autopilot config: arm must be true or false, got {self.arm!r}")
        if not isinstance(self.geofence, Geofence):
            raise AutopilotError("autopilot config: geofence must be a Geofence or a mapping")
        self.system_id = _number(self.system_id, "system_id", minimum=1, integer=True)
        if self.system_id > 254:
            raise AutopilotError(f"autopilot config: system_id must be in 1..254, got {self.system_id}")
        self.baud = _number(self.baud, "baud", positive=True, integer=True)
        self.command_retries = _number(self.command_retries, "command_retries", minimum=1, integer=True)
        for name in ("takeoff_alt", "speed_max", "link_timeout", "resume_timeout", "heartbeat_timeout",
                     "command_timeout", "ready_timeout", "takeoff_timeout", "goal_tolerance", "telemetry_hz",
                     "max_origin_distance"):
            setattr(self, name, float(_number(getattr(self, name), name, positive=True)))
        for name in ("retry_interval", "offboard_prestream", "link_lost_grace_s"):
            setattr(self, name, float(_number(getattr(self, name), name, minimum=0)))
        self.battery_min_percent = float(_number(self.battery_min_percent, "battery_min_percent", minimum=0))
        if self.battery_min_percent >= 100:
            raise AutopilotError(f"autopilot config: battery_min_percent must be below 100 (0 turns the check "
                                 f"off), got {self.battery_min_percent:g}")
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
            parse_url(self.url, self.baud)

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["geofence"] = self.geofence.to_dict()
        for name in ("origin", "home_offset", "start_position"):
            if d[name] is not None:
                d[name] = list(d[name])
        return d


_NET_URL = re.compile(r"^(udp|udpin|udpout|tcp):([^:\s]+):(\d{1,5})$")
_SERIAL_URL = re.compile(r"^(?:serial:)?(/[^\s,:]+|COM\d+)(?:[:,](\d+))?$", re.IGNORECASE)


def parse_url(url: str, baud: int) -> tuple[str, int, str]:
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
