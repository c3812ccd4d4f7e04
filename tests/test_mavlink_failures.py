"""The autopilot link through reboots, lost links and every way a sequence can fail, against the vehicle
simulator (real MAVLink 2 bytes on loopback). Each failure must end in a safe, commanded state that
status() names with its reason. Waits poll with deadlines (tests/mavlink_rig.py)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from mavlink_rig import FAST_SIM, fly_to, state_is, wait_until

from agent.autopilot import AutopilotError, MavlinkAutopilot
from agent.vehicle_sim import SimVehicle

MSG_LOCAL_POSITION_NED = 32


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_reboot_in_flight_position_fresh_within_2_s_and_the_goal_resumed(rig, autopilot):
    sim, ap = rig(autopilot)
    fly_to(ap, [3.0, 2.0, 3.0])
    sim.reboot(2.5)  # past link_timeout (1.5 s): the loss is declared
    wait_until(state_is(ap, "link_lost"), "link_lost", status=ap.status)
    wait_until(lambda: sim.first_event("booted") is not None, "the vehicle to boot again")
    booted = sim.first_event("booted").t
    # Position fresh again: a LOCAL_POSITION_NED of the new boot (ArduPilot sends none until asked again).
    wait_until(lambda: (ap.connection.heard.get(MSG_LOCAL_POSITION_NED) or 0) > booted, "fresh position",
               status=ap.status)
    latency = ap.connection.heard[MSG_LOCAL_POSITION_NED] - booted
    print(f"\n{autopilot}: position fresh {latency:.2f} s after the vehicle came back")
    assert latency <= 2.0
    wait_until(lambda: [e for e in sim.events("command") if e.detail["command"] == 511 and e.t > booted],
               "telemetry asked for again on the new link (PX4 streams anyway, ArduPilot only when asked)")
    # The rebooted vehicle is disarmed on the ground: the goal that stood is flown again, from arming.
    wait_until(state_is(ap, "at_goal"), "the goal resumed after the reboot", status=ap.status)
    assert "resuming the goal" in (ap.status()["reason"] or "") or ap.status()["arrived"]
    assert [e for e in sim.events("armed") if e.t > booted]
    np.testing.assert_allclose(sim.position_ned, [2.0, 3.0, -3.0], atol=0.35)


def test_a_radio_loss_resumes_the_goal_given_meanwhile(rig):
    sim, ap = rig("px4", sim={"offboard_loss_timeout": 0.5})
    fly_to(ap, [0.0, 3.0, 3.0])
    sim.drop_link(3.0)
    wait_until(state_is(ap, "link_lost"), "link_lost", status=ap.status)
    assert ap.status()["failsafe_reason"] == "autopilot link lost"
    assert ap.health()[0] == "degraded"  # within link_lost_grace_s (5 s): the goal stays
    ap.go_to(np.array([4.0, 3.0, 3.0]))  # the mission goes on: a new goal while the link is down
    assert ap.status()["state"] == "link_lost" and "goal kept" in ap.status()["detail"]
    wait_until(lambda: sim.mode == "AUTO.LOITER", "PX4's own offboard-loss hold meanwhile")
    wait_until(state_is(ap, "at_goal"), "the kept goal flown when the link is back", status=ap.status)
    np.testing.assert_allclose(sim.position_ned, [3.0, 4.0, -3.0], atol=0.35)
    assert sim.mode == "OFFBOARD" and ap.status()["link_losses"] == 1
    assert ap.health() == ("ok", None)


def test_a_simulated_px4_stalled_itself_does_not_blame_the_setpoint_stream(rig):
    """The simulated PX4 shares the CPU with the agents (a real one has its own): its offboard-loss
    failsafe judges the setpoint stream up to the last time it read its socket, so a stall of its own
    thread between reading and its physics step is no loss; a stream that really stops still is."""
    sim, ap = rig("px4", sim={"offboard_loss_timeout": 0.5})
    fly_to(ap, [0.0, 2.0, 3.0])
    assert sim.mode == "OFFBOARD"
    with sim._lock:  # the vehicle's own thread waits here meanwhile
        last = sim._setpoint_times[-1]
        sim._listened_at = last + 0.2  # read up to 0.2 s after the last setpoint, then stalled 3 s
        sim._physics(0.01, last + 3.0)
        assert sim.mode == "OFFBOARD", "its own stall taken for a lost setpoint stream"
        sim._listened_at = last + 0.8  # listened 0.8 s past the last setpoint: the stream stopped
        sim._physics(0.01, last + 3.0)
        assert sim.mode == "AUTO.LOITER"


def test_telemetry_keeps_the_link_alive_without_heartbeats(rig):
    sim, ap = rig("px4")
    fly_to(ap, [2.0, 0.0, 2.5])
    sim.mute_heartbeats(4.0)  # > link_timeout 1.5 s, while positions stream on
    time.sleep(3.0)
    status = ap.status()
    assert status["heartbeat_age_s"] > 1.5, "the heartbeats really stopped"
    assert status["link_losses"] == 0 and status["connected"] and status["state"] == "at_goal"
    assert status["message_age_s"] < 1.0


def test_no_ack_for_takeoff_disarms_on_the_ground(rig):
    sim, ap = rig("ardupilot", link={"command_retries": 2, "command_timeout": 0.6})
    sim.ignore_command(22)  # NAV_TAKEOFF: no COMMAND_ACK ever
    ap.go_to(np.array([2.0, 0.0, 3.0]))
    wait_until(lambda: sim.first_event("disarmed", why="commanded") is not None, "the agent to disarm it",
               status=ap.status)
    status = ap.status()
    assert status["state"] == "error" and "refused takeoff" in status["error"]
    assert "no COMMAND_ACK" in status["error"] and "after 2 attempt(s)" in status["error"]
    assert not sim.armed and sim.landed and len(sim.events("command_ignored")) == 2
    verdict, why = ap.health()
    assert verdict == "lost" and "refused takeoff" in why and "made safe: disarm" in why


def test_an_unsupported_command_is_not_retried(rig):
    sim, ap = rig("px4")
    sim.refuse_command(176, result=3)  # MAV_RESULT_UNSUPPORTED
    ap.go_to(np.array([2.0, 0.0, 3.0]))
    wait_until(state_is(ap, "error"), "the refusal", status=ap.status)
    assert "UNSUPPORTED" in ap.status()["error"] and "after 1 attempt(s)" in ap.status()["error"]
    assert len([e for e in sim.events("command") if e.detail["command"] == 176]) == 1
    assert not sim.armed and ap.health()[0] == "lost"
    wait_until(lambda: ap.status()["setpoint_hz"] == 0.0, "no setpoints to a vehicle left on the ground")


def test_disarm_in_flight_is_reported_with_its_reason(rig):
    sim, ap = rig("px4")
    fly_to(ap, [2.0, 2.0, 3.0])
    sim.force_disarm("kill switch")
    wait_until(state_is(ap, "disarmed"), "state disarmed", status=ap.status)
    status = ap.status()
    assert "disarmed during at_goal" in status["reason"] and "kill switch" in status["reason"]
    wait_until(lambda: ap.status()["setpoint_hz"] == 0.0, "no more setpoints to a disarmed vehicle")
    verdict, why = ap.health()
    assert verdict == "lost" and "disarmed during at_goal" in why


def test_a_pilot_taking_the_mode_is_not_fought(rig):
    sim, ap = rig("ardupilot")
    fly_to(ap, [3.0, 0.0, 3.0])
    sim.pilot_mode("LOITER")
    wait_until(state_is(ap, "holding"), "the agent to see LOITER", status=ap.status)
    assert "left GUIDED for LOITER, not at the agent's request" in ap.status()["reason"]
    wait_until(lambda: ap.status()["setpoint_hz"] == 0.0, "the setpoint stream to stop")
    time.sleep(1.0)
    assert sim.mode == "LOITER" and not [e for e in sim.events("mode") if e.detail["why"] != "pilot"
                                         and e.t > sim.first_event("mode", why="pilot").t]
    verdict, why = ap.health()
    assert verdict == "lost" and why.startswith("overridden: the vehicle left GUIDED for LOITER")
    # The pilot lands it from LOITER: still watched, a landing nobody asked for.
    sim.pilot_mode("LAND")
    wait_until(state_is(ap, "landing", "landed"), "the agent to see LAND", status=ap.status)
    assert ap.health()[0] == "lost" and "LAND" in ap.health()[1]
    wait_until(state_is(ap, "landed"), "landed", status=ap.status)
    assert ap.health()[0] == "lost"
    # A goal given again takes it back (the daemon's deliberate choice): ok, and flown.
    ap.go_to(np.array([0.0, 0.0, 2.0]))
    wait_until(state_is(ap, "at_goal"), "at_goal after the pilot", status=ap.status)
    assert ap.health() == ("ok", None)


def test_takeoff_timeout_lands_instead_of_hovering_in_guided(rig):
    sim, ap = rig("ardupilot", sim={"climb_speed": 0.2},
                  link={"takeoff_timeout": 2.0, "failsafe_action": "land", "takeoff_alt": 3.0})
    ap.go_to(np.array([2.0, 0.0, 3.0]))
    wait_until(lambda: sim.mode == "LAND", "LAND commanded after the takeoff timeout", status=ap.status)
    status = ap.status()
    assert status["state"] == "failsafe" and status["failsafe_action"] == "land"
    assert "did not reach the takeoff altitude" in status["error"] == status["failsafe_reason"]
    wait_until(state_is(ap, "landed"), "landed", status=ap.status)
    assert not sim.armed
    verdict, why = ap.health()
    assert verdict == "lost" and "did not reach the takeoff altitude" in why and "made safe: land" in why


def test_a_takeoff_timeout_with_every_way_down_refused_holds_on_a_fixed_setpoint(rig):
    sim, ap = rig("ardupilot", sim={"climb_speed": 0.2}, link={"takeoff_timeout": 2.0, "takeoff_alt": 3.0})
    sim.refuse_mode("BRAKE")
    sim.refuse_mode("LAND")
    ap.go_to(np.array([2.0, 0.0, 3.0]))
    wait_until(state_is(ap, "holding"), "the last resort", timeout=30.0, status=ap.status)
    status = ap.status()
    assert "did not reach the takeoff altitude" in status["error"]
    assert "holding on a fixed setpoint in GUIDED (nothing else was accepted)" in status["error"]
    refused = [e.detail["why"] for e in sim.events("command") if e.detail["command"] == 176 and e.detail["result"]]
    assert any("BRAKE" in w for w in refused) and any("LAND" in w for w in refused)
    # Never a silent GUIDED hover: the stream goes on, and the vehicle stays where it was stopped.
    wait_until(lambda: sim.setpoint_rate() >= 10.0, "setpoints in GUIDED")
    here = sim.position_ned.copy()
    time.sleep(1.0)
    np.testing.assert_allclose(sim.position_ned, here, atol=0.1)
    assert sim.mode == "GUIDED" and sim.armed and not sim.landed
    assert ap.health()[0] == "lost" and "nothing else was accepted" in ap.health()[1]


def test_a_goal_refused_in_the_air_takes_the_failsafe_action(rig):
    sim, ap = rig("ardupilot")
    fly_to(ap, [3.0, 0.0, 3.0])
    ap.hold()
    wait_until(lambda: ap.status()["detail"] == "BRAKE accepted", "BRAKE", status=ap.status)
    sim.refuse_mode("GUIDED")  # go_to has to switch back to GUIDED: refused
    ap.go_to(np.array([0.0, 3.0, 3.0]))
    wait_until(lambda: ap.status()["state"] == "failsafe" and ap.status()["detail"] == "BRAKE accepted",
               "the failsafe hold after the refusal", status=ap.status)
    status = ap.status()
    assert "refused GUIDED" in status["error"] and status["failsafe_action"] == "hold"
    assert status["failsafe_reason"] == status["error"]
    assert sim.mode == "BRAKE" and sim.armed
    verdict, why = ap.health()
    assert verdict == "lost" and "refused GUIDED" in why and "made safe: hold" in why


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_hold_never_acknowledged_holds_on_a_fixed_setpoint(rig, autopilot):
    sim, ap = rig(autopilot, link={"command_retries": 2, "command_timeout": 0.5})
    fly_to(ap, [2.0, 2.0, 3.0])
    sim.ignore_command(176)  # DO_SET_MODE: no COMMAND_ACK ever
    ap.hold()
    wait_until(lambda: "refused hold" in (ap.status()["error"] or ""), "the hold given up", status=ap.status)
    status = ap.status()
    assert status["state"] == "holding" and "no COMMAND_ACK" in status["error"]
    mode = "OFFBOARD" if autopilot == "px4" else "GUIDED"
    assert f"holding on a fixed setpoint in {mode}" in status["error"]
    wait_until(lambda: sim.setpoint_rate() >= 10.0, "the setpoints to go on")
    here = sim.position_ned.copy()
    time.sleep(1.0)
    np.testing.assert_allclose(sim.position_ned, here, atol=0.2)
    assert sim.mode == mode and len(sim.events("command_ignored")) == 2


def test_a_quick_reboot_unseen_by_the_link_is_seen_by_the_boot_clock(rig):
    sim, ap = rig("px4")  # UDP: back within link_timeout, no loss declared
    fly_to(ap, [2.0, 1.0, 2.5])
    time.sleep(1.0)  # a boot clock well past the 1 s that tells a reboot from reordered packets
    sim.reboot(0.3)
    wait_until(lambda: ap.telemetry.boots == 1, "the reboot seen", status=ap.status)
    booted = sim.first_event("booted").t
    # The link may still say at_goal from before the reboot: wait for the vehicle to be armed anew.
    wait_until(lambda: [e for e in sim.events("armed") if e.t > booted], "armed again after the reboot",
               status=ap.status)
    wait_until(state_is(ap, "at_goal"), "the goal resumed after the reboot", status=ap.status)
    assert ap.status()["link_losses"] == 0 and [e for e in sim.events("armed") if e.t > booted]
    assert ap.health() == ("ok", None)


def test_a_reboot_of_a_vehicle_up_for_under_a_second_is_seen(rig):
    # Its boot clock goes back by less than the 1 s that tells a reboot from reordered packets while
    # they flow; after the reboot's silence a smaller step back is one.
    sim, ap = rig("px4", start=False)
    ap.start()
    wait_until(lambda: ap.telemetry.local_boot_ms > 900, "the boot clock past 0.9 s", status=ap.status)
    sim.reboot(1.0)
    wait_until(lambda: sim.first_event("booted") is not None, "the vehicle to boot again")
    wait_until(lambda: ap.telemetry.boots == 1, "the reboot seen", status=ap.status)


def test_a_tcp_reconnect_asks_for_telemetry_again(rig):
    # A link that streams nothing until asked, every time a client connects (harsher than SITL, whose
    # rates live as long as the vehicle): the agent must ask again on every reconnect, not only on a reboot.
    sim, ap = rig("ardupilot", sim={"new_link_silent": True})
    fly_to(ap, [2.0, 0.0, 2.5])
    sim.disconnect()
    cut = time.monotonic()
    wait_until(lambda: ap.connection.reopened >= 1, "the TCP link reopened", status=ap.status)
    wait_until(lambda: [e for e in sim.events("command") if e.detail["command"] == 511 and e.t > cut],
               "telemetry asked for again on the new link")
    wait_until(lambda: (ap.connection.heard.get(MSG_LOCAL_POSITION_NED) or 0) > cut + 0.2, "fresh position")
    status = ap.status()
    assert status["link_losses"] == 0 and status["state"] == "at_goal" and ap.health() == ("ok", None)


def test_an_ekf_never_ready_is_an_error_with_nothing_armed(rig):
    sim, ap = rig("ardupilot", sim={"ekf_ready_after": 1e6}, link={"ready_timeout": 1.5})
    ap.go_to(np.array([2.0, 0.0, 3.0]))
    wait_until(state_is(ap, "error"), "the EKF timeout", status=ap.status)
    assert "EKF not ready after 1.5 s" in ap.status()["error"]
    assert not sim.armed and not sim.events("armed")
    assert ap.health()[0] == "lost" and "EKF not ready" in ap.health()[1]


def test_a_refused_hold_holds_on_a_fixed_setpoint(rig):
    sim, ap = rig("px4")
    fly_to(ap, [3.0, 3.0, 3.0])
    sim.refuse_command(176, result=4)
    ap.hold()
    wait_until(lambda: "refused hold" in (ap.status()["error"] or ""), "the refused hold", status=ap.status)
    status = ap.status()
    assert status["state"] == "holding" and "holding on a fixed setpoint in OFFBOARD" in status["error"]
    here = sim.position_ned.copy()
    wait_until(lambda: sim.setpoint_rate() >= 10.0, "the setpoints to go on")
    time.sleep(1.0)
    np.testing.assert_allclose(sim.position_ned, here, atol=0.3)
    assert sim.mode == "OFFBOARD" and sim.armed


def test_start_fails_then_a_goal_given_during_the_next_start_is_flown(rig):
    probe = SimVehicle(autopilot="px4", url="udpin:127.0.0.1:0", **FAST_SIM).start()
    port, url = probe.port, probe.agent_url
    probe.stop()  # nobody there yet
    ap = MavlinkAutopilot({"url": url, "system_id": 1, "origin": [47.397742, 8.545594, 488.0],
                           "home_offset": [0.0, 0.0, 0.0], "heartbeat_timeout": 1.5, "offboard_prestream": 0.3,
                           "speed_max": 12.0, "takeoff_alt": 2.0, "goal_tolerance": 0.3})
    sim = None
    try:
        assert ap.health() == ("degraded", "the autopilot link is not started")
        with pytest.raises(AutopilotError, match="no heartbeat"):
            ap.start()
        assert ap.status()["state"] == "error" and "no heartbeat" in ap.status()["reason"]
        verdict, why = ap.health()
        assert verdict == "lost" and why.startswith("the autopilot link did not start: no heartbeat")
        # A goal caught up with between two tries of start() (the daemon retries): kept, not refused.
        ap.go_to(np.array([1.0, 1.0, 2.0]))
        assert "goal kept" in ap.status()["detail"]
        ap.config.heartbeat_timeout = 20.0
        starting = threading.Thread(target=ap.start, daemon=True)
        starting.start()
        wait_until(lambda: ap.status()["state"] == "connecting", "the second start")
        assert ap.health()[0] == "lost" and "trying again" in ap.health()[1]
        ap.go_to(np.array([2.0, 1.0, 2.5]))  # while starting: kept, the latest goal wins
        assert "goal kept" in ap.status()["detail"]
        sim = SimVehicle(autopilot="px4", url=f"udpin:127.0.0.1:{port}", **FAST_SIM).start()
        starting.join(timeout=25.0)
        wait_until(state_is(ap, "at_goal"), "the goal kept during start() flown", status=ap.status)
        np.testing.assert_allclose(sim.position_ned, [1.0, 2.0, -2.5], atol=0.35)
        assert ap.health() == ("ok", None)
    finally:
        ap.close()
        if sim is not None:
            sim.stop()


AGENT_SCRIPT = """
import json, sys, time
from agent.autopilot import MavlinkAutopilot
ap = MavlinkAutopilot(json.loads(sys.argv[1]))
ap.start()
print("started", flush=True)
for line in sys.stdin:
    print(json.dumps(ap.status()), flush=True)
ap.close()
"""


def test_a_frozen_agent_process_reads_its_backlog_instead_of_declaring_the_link_lost(rig):
    """A loaded host stops the agent's threads for longer than link_timeout while the vehicle goes on
    sending: waking up, what waits on the socket proves the link alive. The receive thread reads what
    is waiting before its watchdog looks (and the watchdog reads a backlog it finds first: pymavlink's
    own blocking wait gave up on its timeout before reading it)."""
    import json
    import os
    import signal
    import subprocess
    import sys

    sim, _ = rig("ardupilot", start=False)
    config = {"url": sim.agent_url, "system_id": 1, "origin": [47.397742, 8.545594, 488.0],
              "home_offset": [0.0, 0.0, 0.0], "link_timeout": 1.5, "heartbeat_timeout": 20.0}
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([os.getcwd(), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-c", AGENT_SCRIPT, json.dumps(config)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env=env)

    def status() -> dict:
        proc.stdin.write("?\n")
        proc.stdin.flush()
        return json.loads(proc.stdout.readline())

    try:
        assert proc.stdout.readline().strip() == "started"
        wait_until(lambda: status()["position_age_s"] is not None, "telemetry streaming")
        proc.send_signal(signal.SIGSTOP)
        time.sleep(3.0)  # twice link_timeout; the vehicle streams on, the socket queues it
        proc.send_signal(signal.SIGCONT)
        time.sleep(1.0)
        s = status()
        assert s["link_losses"] == 0 and s["connected"] and s["state"] == "idle", s
    finally:
        proc.send_signal(signal.SIGCONT)
        proc.stdin.close()
        proc.wait(timeout=10)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_position_stale_when_arming_ends_is_waited_for_not_a_crash(rig, autopilot):
    """Seen at 50 robots on two cores: the arming took retries, no position came meanwhile, and the
    link read the missing position as a number (internal error, disarmed, the robot lost). A position
    older than link_timeout when the vehicle is armed is waited for, and the goal flown."""
    sim, ap = rig(autopilot)
    sim.ignore_command(400)  # the first arming attempts go unanswered ...
    muted = threading.Event()

    def stall():
        wait_until(lambda: sim.events("command_ignored"), "the first arming attempt")
        sim.mute_position(3.5)  # ... and no position comes for longer than link_timeout (1.5 s)
        muted.set()
        wait_until(lambda: len(sim.events("command_ignored")) >= 2, "a second arming attempt")
        sim.accept_command(400)

    thread = threading.Thread(target=stall, daemon=True)
    thread.start()
    ap.go_to(np.array([2.0, 1.0, 3.0]))
    thread.join(30)
    assert muted.is_set()
    wait_until(state_is(ap, "at_goal"), "at_goal once the position is back", status=ap.status)
    assert ap.status()["error"] is None
    np.testing.assert_allclose(sim.position_ned, [1.0, 2.0, -3.0], atol=0.35)
