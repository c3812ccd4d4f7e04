"""Coordinate frames between the fleet and each vehicle's autopilot.

Three frames, always named in variables and functions:

- **fleet ENU** (``*_enu``): east, north, up metres from the *fleet origin*, a geodetic point given in
  the fleet configuration. Goals arrive in this frame and ``Autopilot.position_enu()`` answers in it.
- **vehicle LOCAL_NED** (``*_ned``): north, east, down metres from *that vehicle's* EKF origin (its
  home), which is what MAVLink's ``MAV_FRAME_LOCAL_NED`` means. Every vehicle has its own origin, so a
  fleet goal must be shifted per vehicle; sending fleet ENU as NED mirrors the goal and flies into the
  ground.
- **geodetic** (``GeodeticPoint``): WGS-84 latitude/longitude in degrees and altitude in metres. The
  altitude is what MAVLink reports (AMSL in ``GLOBAL_POSITION_INT.alt`` and ``GPS_GLOBAL_ORIGIN``);
  pymap3d treats it as an ellipsoid height. That is harmless as long as every origin uses the same
  kind of altitude: only differences of altitude enter the local frames.

Both local frames are rigid frames of Earth-centred Cartesian coordinates (ECEF), so a point goes from
one to the other by one rotation and one shift, built once per vehicle origin from pymap3d's ECEF
origins: the tangent planes of origins kilometres apart are handled exactly instead of by a flat
shift, and without the iterative geodetic solution a detour through latitude and longitude costs
(about 0.1 ms a point, several times a tick on the agent's telemetry and setpoint paths).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d

from fleet.errors import FleetError


class FrameError(FleetError):
    """A coordinate or origin that cannot be used (out of range, not finite, wrong shape)."""


def _as_vec3(value, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise FrameError(f"{what} must be 3 numbers, got {value!r}") from None
    if arr.shape[-1:] != (3,) or arr.ndim not in (1, 2):
        raise FrameError(f"{what} must have shape (3,) or (N, 3), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise FrameError(f"{what} must be finite, got {arr.tolist()}")
    return arr


def enu_to_ned(vec_enu) -> np.ndarray:
    """(east, north, up) -> (north, east, down), same origin. Works on (3,) or (N, 3)."""
    v = _as_vec3(vec_enu, "ENU vector")
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def ned_to_enu(vec_ned) -> np.ndarray:
    """(north, east, down) -> (east, north, up), same origin. Works on (3,) or (N, 3)."""
    v = _as_vec3(vec_ned, "NED vector")
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """ENU yaw (counter-clockwise from east) -> NED yaw (clockwise from north), in (-pi, pi]."""
    return _wrap_pi(math.pi / 2 - yaw_enu_rad)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """NED yaw (clockwise from north) -> ENU yaw (counter-clockwise from east), in (-pi, pi]."""
    return _wrap_pi(math.pi / 2 - yaw_ned_rad)


def _wrap_pi(angle: float) -> float:
    wrapped = math.fmod(angle + math.pi, 2 * math.pi)
    if wrapped <= 0:
        wrapped += 2 * math.pi
    return wrapped - math.pi


@dataclass(frozen=True)
class GeodeticPoint:
    """WGS-84 latitude/longitude (degrees) and altitude (metres, AMSL as MAVLink reports it)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise FrameError(f"geodetic {name} must be a finite number, got {value!r}")
        if not -90.0 <= self.lat_deg <= 90.0:
            raise FrameError(f"latitude must be in [-90, 90] degrees, got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise FrameError(f"longitude must be in [-180, 180] degrees, got {self.lon_deg}")

    @classmethod
    def from_mavlink_int(cls, lat_e7: int, lon_e7: int, alt_mm: int) -> GeodeticPoint:
        """From MAVLink's integer fields (degrees * 1e7, millimetres)."""
        return cls(lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3)

    def to_mavlink_int(self) -> tuple[int, int, int]:
        """(lat * 1e7, lon * 1e7, alt in mm) as MAVLink's integer fields."""
        return round(self.lat_deg * 1e7), round(self.lon_deg * 1e7), round(self.alt_m * 1e3)

    def as_list(self) -> list[float]:
        return [self.lat_deg, self.lon_deg, self.alt_m]


class FleetFrame:
    """The fleet frame: ENU metres from the fleet origin (a geodetic point)."""

    def __init__(self, origin: GeodeticPoint):
        self.origin = origin

    def enu_to_geodetic(self, point_enu) -> GeodeticPoint:
        """A point in the fleet frame -> geodetic."""
        e, n, u = _as_vec3(point_enu, "fleet ENU point").reshape(3)
        o = self.origin
        lat, lon, alt = pymap3d.enu2geodetic(e, n, u, o.lat_deg, o.lon_deg, o.alt_m)
        return GeodeticPoint(float(lat), float(lon), float(alt))

    def geodetic_to_enu(self, point: GeodeticPoint) -> np.ndarray:
        """A geodetic point -> fleet frame ENU metres."""
        o = self.origin
        e, n, u = pymap3d.geodetic2enu(point.lat_deg, point.lon_deg, point.alt_m, o.lat_deg, o.lon_deg, o.alt_m)
        return np.array([float(e), float(n), float(u)])

    def __repr__(self) -> str:
        return f"FleetFrame(origin={self.origin})"


class VehicleFrame:
    """One vehicle's MAV_FRAME_LOCAL_NED (north/east/down from its EKF origin) tied to the fleet frame."""

    def __init__(self, fleet: FleetFrame, vehicle_origin: GeodeticPoint):
        self.fleet = fleet
        self.vehicle_origin = vehicle_origin
        # fleet ENU = rotation @ local NED + shift (ECEF: x = R_ned v + o_vehicle = R_enu u + o_fleet).
        r_ned, o_vehicle = _ecef_axes(vehicle_origin, "ned")
        r_enu, o_fleet = _ecef_axes(fleet.origin, "enu")
        self._ned_to_enu = r_enu.T @ r_ned
        self._ned_to_enu_shift = r_enu.T @ (o_vehicle - o_fleet)

    @classmethod
    def from_home_offset(cls, fleet: FleetFrame, home_offset_enu) -> VehicleFrame:
        """The vehicle's EKF origin given as a point of the fleet frame (ENU metres from the fleet origin)."""
        return cls(fleet, fleet.enu_to_geodetic(home_offset_enu))

    @property
    def home_offset_enu(self) -> np.ndarray:
        """The vehicle's EKF origin expressed in the fleet frame."""
        return self.fleet.geodetic_to_enu(self.vehicle_origin)

    def geodetic_to_local_ned(self, point: GeodeticPoint) -> np.ndarray:
        o = self.vehicle_origin
        n, e, d = pymap3d.geodetic2ned(point.lat_deg, point.lon_deg, point.alt_m, o.lat_deg, o.lon_deg, o.alt_m)
        return np.array([float(n), float(e), float(d)])

    def local_ned_to_geodetic(self, point_ned) -> GeodeticPoint:
        n, e, d = _as_vec3(point_ned, "vehicle LOCAL_NED point").reshape(3)
        o = self.vehicle_origin
        lat, lon, alt = pymap3d.ned2geodetic(n, e, d, o.lat_deg, o.lon_deg, o.alt_m)
        return GeodeticPoint(float(lat), float(lon), float(alt))

    def fleet_enu_to_local_ned(self, point_enu) -> np.ndarray:
        """A point of the fleet frame -> this vehicle's LOCAL_NED (what SET_POSITION_TARGET_LOCAL_NED wants)."""
        u = _as_vec3(point_enu, "fleet ENU point").reshape(3)
        return self._ned_to_enu.T @ (u - self._ned_to_enu_shift)

    def local_ned_to_fleet_enu(self, point_ned) -> np.ndarray:
        """A point of this vehicle's LOCAL_NED (what LOCAL_POSITION_NED reports) -> the fleet frame."""
        v = _as_vec3(point_ned, "vehicle LOCAL_NED point").reshape(3)
        return self._ned_to_enu @ v + self._ned_to_enu_shift

    def __repr__(self) -> str:
        return f"VehicleFrame(fleet={self.fleet!r}, vehicle_origin={self.vehicle_origin})"


def _ecef_axes(origin: GeodeticPoint, axes: str) -> tuple[np.ndarray, np.ndarray]:
    """The local frame at `origin` as ECEF: (3x3 matrix whose columns are its axes, the origin's ECEF
    point), for axes "enu" (east, north, up) or "ned" (north, east, down)."""
    east, north, up = (np.array([float(c) for c in pymap3d.enu2uvw(*unit, origin.lat_deg, origin.lon_deg)])
                       for unit in np.eye(3))
    columns = (east, north, up) if axes == "enu" else (north, east, -up)
    point = np.array([float(c) for c in pymap3d.geodetic2ecef(origin.lat_deg, origin.lon_deg, origin.alt_m)])
    return np.stack(columns, axis=1), point


def origin_from_positions(local_ned, global_point: GeodeticPoint) -> GeodeticPoint:
    """The EKF origin implied by the same instant's LOCAL_POSITION_NED and GLOBAL_POSITION_INT.

    Used when the vehicle does not send GPS_GLOBAL_ORIGIN: the origin is the global position moved
    back by the local position vector.
    """
    n, e, d = _as_vec3(local_ned, "LOCAL_NED position").reshape(3)
    g = global_point
    lat, lon, alt = pymap3d.ned2geodetic(-n, -e, -d, g.lat_deg, g.lon_deg, g.alt_m)
    return GeodeticPoint(float(lat), float(lon), float(alt))
