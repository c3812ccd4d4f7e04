"""The autopilot link against the MAVLink vehicle simulator: real MAVLink 2 bytes (pymavlink) on loopback.

Waits poll with deadlines (tests/mavlink_rig.py). Order of events is asserted from the simulator's side,
from what it received.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest
from mavlink_rig import FAST_SIM, wait_until

from agent.autopilot import (
    AutopilotConfig,
    AutopilotError,
    Geofence,
    KinematicAutopilot,
    MavlinkAutopilot,
    make_autopilot,
)
from agent.vehicle_sim import DEFAULT_HOME, SimVehicle, sim_home
from fleet.errors import FleetError


def state_is(ap, *states):
    """Predicate for wait_until; an unexpected "error" state fails at once, with the error."""
    def check():
        status = ap.status()
        if status["state"] == "error" and "error" not in states:
            pytest.fail(f"autopilot went to error while waiting for {states}: {status['error']}")
        return status["state"] in states
    return check


def first(sim, kind, **match):
    event = sim.first_event(kind, **match)
    assert event is not None, f"the simulator saw no {kind} {match}: {sim.events()}"
    return event


# ---------------------------------------------------------------------------- PX4


def test_px4_streams_setpoints_before_offboard_then_arms_then_reaches_the_goal(rig):
    # extra heartbeats: a GCS, a gimbal and another companion on the same link must be ignored
    sim, ap = rig("px4", sim={"extra_heartbeats": True})
    assert ap.status()["autopilot"] == "px4" and ap.status()["connected"]
    goal = np.array([8.0, 4.0, 3.0])  # fleet ENU: 8 m east, 4 m north, 3 m up
    ap.go_to(goal)
    wait_until(state_is(ap, "at_goal"), "at_goal", status=ap.status)
    at_goal_t = time.monotonic()

    stream = first(sim, "setpoint_first")
    offboard = first(sim, "mode", mode="OFFBOARD")
    armed = first(sim, "armed")
    assert stream.t < offboard.t < armed.t < at_goal_t
    assert not stream.detail["armed"], "the stream must start before arming"
    assert offboard.detail["setpoints_before"] >= 2
    assert not [e for e in sim.events("command") if e.detail["result"] != 0], "nothing should have been refused"
    # the vehicle really is there, in its own NED: north = 4, east = 8, down = -3
    np.testing.assert_allclose(sim.position_ned, [4.0, 8.0, -3.0], atol=0.35)
    assert sim.mode == "OFFBOARD" and sim.armed
    # and the stream goes on at the goal, at the configured rate
    wait_until(lambda: sim.setpoint_rate() >= 10.0, "setpoint stream >= 10 Hz at the goal")
    status = ap.status()
    assert status["armed"] and status["mode"] == "OFFBOARD" and status["setpoint_hz"] >= 10.0
    assert ap.position_enu().tolist() == pytest.approx(goal.tolist(), abs=0.35)
    assert status["arrived"] is True and "arrived" in status["reason"]


def test_px4_offboard_loss_failsafe_when_setpoints_stop(rig):
    sim, ap = rig("px4", sim={"offboard_loss_timeout": 0.5, "offboard_loss_action": "land"})
    ap.go_to([0.0, 0.0, 3.0])
    wait_until(state_is(ap, "at_goal"), "at_goal", status=ap.status)
    stopped_at = time.monotonic()
    ap.pause_setpoints(True)  # the agent stalls: no more setpoints
    wait_until(lambda: sim.mode == "AUTO.LAND", "the simulator's offboard-loss failsafe")
    failsafe = first(sim, "failsafe")
    assert failsafe.detail["action"] == "land" and failsafe.t - stopped_at >= 0.4
    # the agent sees its vehicle leave OFFBOARD and says so instead of streaming on
    wait_until(state_is(ap, "landing", "landed"), "agent state landing", status=ap.status)
    assert "left OFFBOARD for AUTO.LAND" in ap.status()["detail"] or ap.status()["state"] == "landed"
    wait_until(lambda: not sim.armed, "landed and disarmed")
    wait_until(state_is(ap, "landed"), "agent state landed after landing", status=ap.status)
    assert "landed and disarmed" in ap.status()["reason"]


def test_refused_command_is_a_clear_error_and_the_agent_survives(rig):
    sim, ap = rig("px4")
    sim.refuse_command(400, result=4)  # MAV_RESULT_FAILED for every arming attempt
    ap.go_to([5.0, 0.0, 3.0])
    wait_until(state_is(ap, "error"), "the refusal to show in status", status=ap.status)
    status = ap.status()
    assert "refused arming" in status["error"] and "FAILED" in status["error"]
    assert "after 3 attempt(s)" in status["error"]
    assert "it says" in status["error"]  # the vehicle's STATUSTEXT is quoted
    assert len([e for e in sim.events("command") if e.detail["command"] == 400]) == 3
    assert not sim.armed
    wait_until(lambda: ap.status()["setpoint_hz"] == 0.0, "the setpoint stream to stop after the refusal")
    # the link is still alive: once the vehicle accepts, the same agent flies
    sim.accept_command(400)
    ap.go_to([5.0, 0.0, 3.0])
    wait_until(state_is(ap, "at_goal"), "at_goal after the refusal", status=ap.status)
    assert ap.status()["error"] is None


def test_goal_outside_the_geofence_is_refused_before_any_setpoint(rig):
    fence = {"box": {"min": [-20, -20], "max": [20, 20]}, "alt_min": 1.0, "alt_max": 30.0}
    sim, ap = rig("px4", link={"geofence": fence})
    for goal, why in (([50.0, 0.0, 5.0], "x=50"), ([0.0, 0.0, 45.0], "alt_max"), ([0.0, 0.0, 0.2], "alt_min")):
        with pytest.raises(AutopilotError, match=why) as info:
            ap.go_to(goal)
        assert "geofence" in str(info.value) and "no setpoint sent" in str(info.value)
    status = ap.status()
    assert status["state"] == "idle" and "geofence" in status["error"]
    assert status["setpoints_sent"] == 0 and sim.setpoints_received == 0 and not sim.armed
    ap.go_to([10.0, 10.0, 5.0])  # inside: accepted and streamed
    wait_until(lambda: sim.setpoints_received > 0, "setpoints for the goal inside the fence")


@pytest.mark.parametrize("setpoint_frame, home_offset", [("local_ned", [20.0, -10.0, 0.0]), ("global_int", None)])
def test_a_goal_east_of_the_vehicle_makes_it_fly_east(rig, setpoint_frame, home_offset):
    # the vehicle's home is 20 m east, 10 m south of the fleet origin; with home_offset None it is learnt
    home = sim_home(DEFAULT_HOME, (20.0, -10.0, 0.0))
    sim, ap = rig("px4", sim={"home": home},
                  link={"setpoint_frame": setpoint_frame, "home_offset": home_offset})
    wait_until(lambda: ap.position_enu() is not None and ap.vehicle_frame() is not None, "position known")
    np.testing.assert_allclose(ap.position_enu(), [20.0, -10.0, 0.0], atol=0.05)
    ap.go_to([32.0, -10.0, 3.0])  # 12 m east of the vehicle's home
    wait_until(lambda: sim.position_ned[1] > 6.0, "the vehicle's NED east (y) to grow")
    wait_until(state_is(ap, "at_goal"), "at_goal", status=ap.status)
    north, east, down = sim.position_ned
    assert east == pytest.approx(12.0, abs=0.35) and abs(north) < 0.35 and down == pytest.approx(-3.0, abs=0.35)


# ---------------------------------------------------------------------------- ArduPilot


def test_ardupilot_guided_then_arm_then_takeoff_then_position_target(rig):
    sim, ap = rig("ardupilot", sim={"ekf_ready_after": 1.0})
    assert ap.status()["autopilot"] == "ardupilot"
    ap.go_to([-6.0, 5.0, 4.0])  # west and north
    wait_until(state_is(ap, "at_goal"), "at_goal", status=ap.status)
    guided = first(sim, "mode", mode="GUIDED")
    armed = first(sim, "armed")
    takeoff = first(sim, "takeoff")
    target = first(sim, "setpoint_first")
    assert guided.t < armed.t < takeoff.t < target.t
    assert armed.detail["mode"] == "GUIDED" and takeoff.detail["alt"] == pytest.approx(2.0)
    assert armed.t - sim.events()[0].t >= 0.5, "arming must wait for the EKF"
    refused = [e.detail for e in sim.events("command") if e.detail["result"] != 0]
    assert refused == [], "the link waits for EKF readiness instead of being refused"
    assert first(sim, "command", command=178, result=0)  # the speed cap
    assert first(sim, "command", command=511, result=0)  # ArduPilot streams only what it is asked for
    np.testing.assert_allclose(sim.position_ned, [5.0, -6.0, -4.0], atol=0.35)
    assert ap.status()["ekf_ready"] is True and ap.status()["mode"] == "GUIDED"


def test_ardupilot_hold_then_failsafe_rtl_brings_it_home(rig):
    sim, ap = rig("ardupilot", link={"failsafe_action": "rtl"}, sim={"rtl_alt": 4.0})
    ap.go_to([6.0, 0.0, 3.0])
    wait_until(state_is(ap, "at_goal"), "at_goal", status=ap.status)
    ap.hold()
    wait_until(lambda: sim.mode == "BRAKE", "BRAKE on the vehicle")
    wait_until(lambda: ap.status()["detail"] == "BRAKE accepted", "hold acknowledged", status=ap.status)
    assert ap.status()["state"] == "holding"
    wait_until(lambda: ap.status()["setpoint_hz"] == 0.0, "no more setpoints while holding")
    ap.failsafe("ground station silent for 10 s")
    wait_until(lambda: sim.mode == "RTL", "RTL on the vehicle")
    status = ap.status()
    assert status["failsafe_reason"] == "ground station silent for 10 s" and status["failsafe_action"] == "rtl"
    assert status["state"] == "failsafe" and "ground station silent" in status["reason"]
    wait_until(lambda: not sim.armed, "landed at home and disarmed")
    np.testing.assert_allclose(sim.position_ned, [0.0, 0.0, 0.0], atol=0.2)
    wait_until(state_is(ap, "landed"), "agent landed after the return", status=ap.status)


def test_the_simulator_refuses_like_the_real_autopilots(rig):
    """Fidelity of the simulator itself, by a plain pymavlink ground station."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    def ack(conn, command):
        msg = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=5.0,
                              condition=f"COMMAND_ACK.command=={command}")
        assert msg is not None, f"no ack for {command}"
        return msg.result

    px4 = SimVehicle(autopilot="px4", url="udpin:127.0.0.1:0").start()
    ardu = SimVehicle(autopilot="ardupilot", url="tcpin:127.0.0.1:0", ekf_ready_after=30.0).start()
    try:
        conn = mavutil.mavlink_connection(px4.agent_url, source_system=250, source_component=190)
        conn.mav.heartbeat_send(6, 8, 0, 0, 4)
        conn.mav.command_long_send(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)  # OFFBOARD without a stream
        assert ack(conn, 176) == mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        assert px4.mode != "OFFBOARD"
        conn.close()
        conn = mavutil.mavlink_connection(ardu.agent_url, source_system=250, source_component=190, retries=0)
        conn.mav.command_long_send(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0)
        assert ack(conn, 176) == 0
        conn.mav.command_long_send(1, 1, 22, 0, 0, 0, 0, 0, 0, 0, 5.0)  # takeoff while disarmed
        assert ack(conn, 22) == mavutil.mavlink.MAV_RESULT_FAILED
        conn.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)  # arming before the EKF is ready
        assert ack(conn, 400) == mavutil.mavlink.MAV_RESULT_FAILED
        conn.close()
    finally:
        px4.stop()
        ardu.stop()


# ---------------------------------------------------------------------------- link loss


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_lost_autopilot_link_is_reported_and_the_failsafe_recorded(rig, autopilot):
    sim, ap = rig(autopilot, link={"failsafe_action": "land"})
    ap.go_to([0.0, 3.0, 2.5])
    wait_until(state_is(ap, "at_goal"), "at_goal", status=ap.status)
    port = sim.port
    sim.stop()
    wait_until(state_is(ap, "link_lost"), "link_lost", status=ap.status)
    status = ap.status()
    assert status["connected"] is False and status["link_losses"] == 1
    assert "no message from system" in status["error"] and status["reason"] == status["error"]
    assert status["failsafe_reason"] == "autopilot link lost" and status["failsafe_action"] == "land"
    assert status["failsafe_sent"] is True
    wait_until(lambda: ap.status()["setpoint_hz"] == 0.0, "the setpoint stream to stop")
    assert ap.position_enu() is None, "a vehicle not heard for link_timeout is not where it was last heard"
    ap.go_to([1.0, 1.0, 3.0])  # kept, not refused: flown when the link is back
    assert "goal kept" in ap.status()["detail"] and ap.status()["state"] == "link_lost"
    if autopilot == "ardupilot":
        # the same TCP port comes back (SITL restarted, a new vehicle on the ground): the link reconnects,
        # asks for telemetry again (ArduPilot streams nothing on a new link) and flies the kept goal
        again = SimVehicle(autopilot="ardupilot", url=f"tcpin:127.0.0.1:{port}", **FAST_SIM).start()
        try:
            wait_until(lambda: ap.status()["connected"], "the TCP link to reconnect", status=ap.status)
            wait_until(state_is(ap, "at_goal"), "the kept goal flown", status=ap.status)
            np.testing.assert_allclose(again.position_ned, [1.0, 1.0, -3.0], atol=0.35)
        finally:
            again.stop()


# ---------------------------------------------------------------------------- start-up and config


def test_start_ignores_other_systems_and_checks_the_autopilot_hint(rig):
    sim, ap = rig("px4", sim={"system_id": 7}, link={"heartbeat_timeout": 1.5}, start=False)
    config = ap.config.to_dict()
    ap_wrong_id = MavlinkAutopilot({**config, "system_id": 3})
    with pytest.raises(AutopilotError, match="no heartbeat from an autopilot with system id 3.*other system 7"):
        ap_wrong_id.start()
    ap_wrong_kind = MavlinkAutopilot({**config, "system_id": 7, "autopilot": "ardupilot"})
    with pytest.raises(AutopilotError, match="config says autopilot ardupilot .* is px4"):
        ap_wrong_kind.start()
    ap.go_to([1.0, 1.0, 2.0])  # before start(): kept for it, not refused (a goal caught up with early)
    assert "goal kept" in ap.status()["detail"]
    assert ap.health() == ("degraded", "the autopilot link is not started")


def test_config_from_dict_validates_clearly():
    cfg = AutopilotConfig.from_dict({"url": "tcp:127.0.0.1:5770", "system_id": 2, "origin_lat": 47.0,
                                     "origin_lon": 8.0, "origin_alt": 400.0,
                                     "geofence": {"polygon": [[0, 0], [10, 0], [0, 10]], "alt_max": 20}})
    assert cfg.origin == (47.0, 8.0, 400.0) and cfg.geofence.alt_max == 20.0
    assert AutopilotConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.geofence.violation([2.0, 2.0, 5.0]) is None
    assert "polygon" in cfg.geofence.violation([8.0, 8.0, 5.0])
    for bad, match in (({"colour": "red"}, "unknown key"),
                       ({"url": "udpin:127.0.0.1:14540"}, "origin .* is required"),
                       ({"url": "http://x", "origin": [47, 8, 400]}, "not understood"),
                       ({"kind": "kinematic", "setpoint_hz": 1.0}, r"setpoint_hz must be in \[2, 100\]"),
                       ({"kind": "kinematic", "failsafe_action": "panic"}, "failsafe_action"),
                       ({"kind": "kinematic", "origin": [95, 8, 0]}, "latitude"),
                       ({"kind": "kinematic", "geofence": {"box": {"min": [5, 5], "max": [0, 0]}}}, "below max")):
        with pytest.raises(AutopilotError, match=match) as info:
            AutopilotConfig.from_dict(bad)
        assert isinstance(info.value, FleetError)
    assert AutopilotConfig.from_dict({"url": "/dev/ttyACM0:921600", "origin": [47, 8, 400]}).url.endswith("921600")
    assert isinstance(make_autopilot({"kind": "kinematic"}), KinematicAutopilot)
    assert isinstance(make_autopilot({"origin": [47, 8, 400]}), MavlinkAutopilot)
    assert Geofence().violation([1e6, -1e6, 10.0]) is None  # default: altitude limits only


# ---------------------------------------------------------------------------- kinematic


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_kinematic_autopilot_flies_at_the_speed_cap_and_lands():
    clock = FakeClock()
    ap = KinematicAutopilot({"kind": "kinematic", "speed_max": 2.0, "takeoff_alt": 4.0, "home_offset": [10, 0, 0],
                             "geofence": {"box": {"min": [-50, -50], "max": [50, 50]}}}, clock=clock)
    ap.start()
    assert ap.position_enu().tolist() == [10.0, 0.0, 0.0] and ap.status()["state"] == "idle"
    with pytest.raises(AutopilotError, match="geofence"):
        ap.go_to([80.0, 0.0, 5.0])
    ap.go_to([10.0, 20.0])  # a 2-vector gets z = takeoff_alt
    assert ap.status()["state"] == "takeoff" and ap.status()["armed"]
    clock.t += 1.0
    assert ap.position_enu().tolist() == pytest.approx([10.0, 0.0, 2.0])
    clock.t += 2.0  # 4 m climbed, 2 m of the way
    assert ap.status()["state"] == "flying"
    assert ap.position_enu().tolist() == pytest.approx([10.0, 2.0, 4.0])
    clock.t += 9.0
    assert ap.status()["state"] == "at_goal" and ap.position_enu().tolist() == pytest.approx([10.0, 20.0, 4.0])
    ap.rtl()
    clock.t += 100.0
    status = ap.status()
    assert status["state"] == "idle" and not status["armed"] and ap.position_enu().tolist() == [10.0, 0.0, 0.0]
    ap.go_to([0.0, 0.0, 3.0])
    clock.t += 1.0
    ap.failsafe("ground station silent")  # configured action: hold, where it is (2 m up)
    clock.t += 10.0
    status = ap.status()
    assert status["failsafe_reason"] == "ground station silent" and status["failsafe_action"] == "hold"
    assert status["state"] == "holding" and ap.position_enu().tolist() == pytest.approx([10.0, 0.0, 2.0])
    ap.close()
    with pytest.raises(AutopilotError):
        ap.go_to([0.0, 0.0, 3.0])


def test_sim_vehicle_command_prints_the_vehicles_as_json():
    from typer.testing import CliRunner

    from fleet.cli import app

    result = CliRunner().invoke(app, ["sim-vehicle", "--autopilot", "ardupilot", "--instances", "2",
                                      "--base-port", "0", "--duration", "0.5", "--json"])
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in result.output.splitlines() if line.startswith("{")]
    started, final = lines[0]["vehicles"], lines[-1]["vehicles"]
    assert [v["system_id"] for v in started] == [1, 2]
    assert all(v["agent_url"].startswith("tcp:127.0.0.1:") for v in started)
    assert final[0]["mode"] == "STABILIZE" and final[0]["armed"] is False
    bad = CliRunner().invoke(app, ["sim-vehicle", "--autopilot", "betaflight"])
    assert isinstance(bad.exception, FleetError) and "px4 or ardupilot" in str(bad.exception)


def test_sigusr1_reboots_the_vehicles_of_a_sim_vehicle_process():
    """The external trigger `fleet demo --fault reboot:...` uses: a real process, a real signal."""
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "sim-vehicle", "--autopilot", "ardupilot",
                             "--base-port", "0", "--json", "--reboot-downtime", "2.5", "--duration", "60"],
                            stdout=subprocess.PIPE, text=True)
    ap = None
    try:
        started = json.loads(proc.stdout.readline())["vehicles"][0]
        ap = MavlinkAutopilot({"url": started["agent_url"], "system_id": 1, "origin": list(DEFAULT_HOME),
                               "home_offset": [0.0, 0.0, 0.0], "link_timeout": 1.5, "heartbeat_timeout": 20.0})
        ap.start()
        wait_until(lambda: ap.position_enu() is not None, "a position before the reboot", status=ap.status)
        proc.send_signal(signal.SIGUSR1)
        assert json.loads(proc.stdout.readline()) == {"fault": "reboot", "seconds": 2.5, "system_ids": [1]}
        wait_until(lambda: ap.status()["state"] == "link_lost", "the link to drop", status=ap.status)
        # Back on the ground and silent but for heartbeats: the link asks for telemetry again.
        wait_until(lambda: ap.status()["connected"] and ap.position_enu() is not None, "the vehicle back",
                   status=ap.status)
        assert ap.status()["link_losses"] == 1 and ap.health() == ("ok", None)
    finally:
        if ap is not None:
            ap.close()
        proc.terminate()
        proc.wait(timeout=10)
