"""Frames: fleet ENU <-> vehicle LOCAL_NED <-> geodetic, round trips and known directions."""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest

from agent.frames import (
    FleetFrame,
    FrameError,
    GeodeticPoint,
    VehicleFrame,
    enu_to_ned,
    ned_to_enu,
    origin_from_positions,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)
from fleet.errors import FleetError

ORIGIN = GeodeticPoint(47.397742, 8.545594, 488.0)


def test_enu_ned_axis_swap_and_sign():
    assert enu_to_ned([1.0, 2.0, 3.0]).tolist() == [2.0, 1.0, -3.0]  # east 1, north 2, up 3
    assert ned_to_enu([2.0, 1.0, -3.0]).tolist() == [1.0, 2.0, 3.0]
    batch = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_allclose(ned_to_enu(enu_to_ned(batch)), batch)


def test_yaw_conversion():
    assert yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)  # facing east
    assert yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)  # facing north
    for yaw in np.linspace(-3, 3, 13):
        assert yaw_ned_to_enu(yaw_enu_to_ned(yaw)) == pytest.approx(yaw)


def test_fleet_frame_round_trip_and_directions():
    fleet = FleetFrame(ORIGIN)
    rng = np.random.default_rng(1)
    for point in rng.uniform(-2000, 2000, size=(20, 3)):
        back = fleet.geodetic_to_enu(fleet.enu_to_geodetic(point))
        np.testing.assert_allclose(back, point, atol=1e-6)
    east = fleet.enu_to_geodetic([100.0, 0.0, 0.0])
    north = fleet.enu_to_geodetic([0.0, 100.0, 0.0])
    assert east.lon_deg > ORIGIN.lon_deg and east.lat_deg == pytest.approx(ORIGIN.lat_deg, abs=1e-6)
    assert north.lat_deg > ORIGIN.lat_deg and north.lon_deg == pytest.approx(ORIGIN.lon_deg, abs=1e-9)
    assert fleet.enu_to_geodetic([0.0, 0.0, 10.0]).alt_m == pytest.approx(498.0, abs=1e-6)


def test_vehicle_frame_shifts_by_the_home_offset():
    fleet = FleetFrame(ORIGIN)
    vehicle = VehicleFrame.from_home_offset(fleet, [100.0, -50.0, 2.0])
    np.testing.assert_allclose(vehicle.home_offset_enu, [100.0, -50.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(vehicle.fleet_enu_to_local_ned([100.0, -50.0, 2.0]), [0, 0, 0], atol=1e-6)
    # 10 m east and 5 m up of the vehicle's home: NED north 0, east 10, down -5
    np.testing.assert_allclose(vehicle.fleet_enu_to_local_ned([110.0, -50.0, 7.0]), [0, 10, -5], atol=1e-3)
    rng = np.random.default_rng(2)
    for point_enu in rng.uniform(-500, 500, size=(20, 3)):
        ned = vehicle.fleet_enu_to_local_ned(point_enu)
        np.testing.assert_allclose(vehicle.local_ned_to_fleet_enu(ned), point_enu, atol=1e-6)
        geo = vehicle.local_ned_to_geodetic(ned)
        np.testing.assert_allclose(vehicle.geodetic_to_local_ned(geo), ned, atol=1e-6)
        np.testing.assert_allclose(fleet.geodetic_to_enu(geo), point_enu, atol=1e-6)


def test_vehicle_frame_agrees_with_pymap3d_directly():
    fleet = FleetFrame(ORIGIN)
    home = GeodeticPoint(47.3990, 8.5470, 490.0)  # a vehicle a few hundred metres away
    vehicle = VehicleFrame(fleet, home)
    target = GeodeticPoint(47.3985, 8.5480, 500.0)
    expected = pymap3d.geodetic2ned(target.lat_deg, target.lon_deg, target.alt_m, home.lat_deg, home.lon_deg,
                                    home.alt_m)
    point_enu = fleet.geodetic_to_enu(target)
    np.testing.assert_allclose(vehicle.fleet_enu_to_local_ned(point_enu), expected, atol=1e-6)


def test_origin_is_recovered_from_local_and_global_positions():
    vehicle_origin = GeodeticPoint(47.40, 8.55, 480.0)
    frame = VehicleFrame(FleetFrame(ORIGIN), vehicle_origin)
    local_ned = np.array([30.0, -40.0, -12.0])
    global_point = frame.local_ned_to_geodetic(local_ned)
    recovered = origin_from_positions(local_ned, global_point)
    back = FleetFrame(vehicle_origin).geodetic_to_enu(recovered)
    assert float(np.linalg.norm(back)) < 0.01


def test_mavlink_integer_fields_round_trip():
    point = GeodeticPoint(47.3977421, 8.5455941, 488.123)
    back = GeodeticPoint.from_mavlink_int(*point.to_mavlink_int())
    assert back.as_list() == pytest.approx(point.as_list(), abs=1e-9)
    assert point.to_mavlink_int() == (473977421, 85455941, 488123)


@pytest.mark.parametrize("bad", [(91.0, 0.0, 0.0), (0.0, 181.0, 0.0), (float("nan"), 0.0, 0.0), ("47", 8.0, 0.0)])
def test_bad_geodetic_points_are_clear_errors(bad):
    with pytest.raises(FrameError) as info:
        GeodeticPoint(*bad)
    assert isinstance(info.value, FleetError)


def test_bad_vectors_are_clear_errors():
    with pytest.raises(FrameError, match="3 numbers|shape"):
        enu_to_ned([1.0, 2.0])
    with pytest.raises(FrameError, match="finite"):
        FleetFrame(ORIGIN).enu_to_geodetic([0.0, float("inf"), 0.0])


@pytest.mark.parametrize("home", [GeodeticPoint(47.3990, 8.5470, 490.0),  # a few hundred metres away
                                  GeodeticPoint(47.52, 8.71, 420.0),       # 17 km away, 68 m lower
                                  GeodeticPoint(-33.9, 151.2, 30.0)])      # another continent
def test_vehicle_frame_maps_equal_the_geodetic_path(home):
    """The one-rotation maps between LOCAL_NED and the fleet frame agree with going through latitude,
    longitude and altitude (pymap3d), for origins near and far and points kilometres out."""
    fleet = FleetFrame(ORIGIN)
    vehicle = VehicleFrame(fleet, home)
    rng = np.random.default_rng(3)
    for point_ned in rng.uniform(-3000, 3000, size=(20, 3)):
        via_geodetic = fleet.geodetic_to_enu(vehicle.local_ned_to_geodetic(point_ned))
        np.testing.assert_allclose(vehicle.local_ned_to_fleet_enu(point_ned), via_geodetic, atol=1e-6)
        back = vehicle.geodetic_to_local_ned(fleet.enu_to_geodetic(via_geodetic))
        np.testing.assert_allclose(vehicle.fleet_enu_to_local_ned(via_geodetic), back, atol=1e-6)
        np.testing.assert_allclose(back, point_ned, atol=1e-6)
