"""health(): the verdict the agent daemon acts on (ok / degraded / lost, with the reason), against the
vehicle simulator (real MAVLink 2 bytes on loopback), and for the kinematic and static autopilots.
Waits poll with deadlines (tests/mavlink_rig.py)."""

from __future__ import annotations

import time

import pytest
from mavlink_rig import fly_to as rig_fly_to
from mavlink_rig import state_is, wait_until

from agent.autopilot import AutopilotConfig, AutopilotError, KinematicAutopilot
from agent.static_link import StaticAutopilot


def fly_to(ap, goal):
    rig_fly_to(ap, goal)
    assert ap.health() == ("ok", None)


def verdict_is(ap, verdict):
    return lambda: ap.health()[0] == verdict


def test_a_link_lost_past_the_grace_hands_the_goal_over_and_the_vehicle_is_held_when_back(rig):
    sim, ap = rig("ardupilot", link={"link_lost_grace_s": 1.0})
    fly_to(ap, [3.0, 0.0, 3.0])
    sim.drop_link(4.5)  # loss declared after link_timeout 1.5 s, lost 1 s later, back at 4.5 s
    wait_until(state_is(ap, "link_lost"), "link_lost", status=ap.status)
    verdict, why = ap.health()
    assert verdict == "degraded" and why.startswith("autopilot link lost: nothing from system 1 for")
    wait_until(verdict_is(ap, "lost"), "lost after the grace", status=ap.status)
    assert "link_lost_grace_s 1 s passed" in ap.health()[1]
    assert ap.status()["health"] == "lost"
    wait_until(lambda: ap.status()["connected"], "the link back", status=ap.status)
    # ArduPilot hovered in GUIDED on its last target meanwhile (the blind failsafe never arrived): the
    # goal was handed over, so the vehicle is held, not flown on, and never left hovering unattended.
    wait_until(lambda: sim.mode == "BRAKE", "the failsafe hold once the link is back", status=ap.status)
    wait_until(verdict_is(ap, "ok"), "ok again", status=ap.status)
    status = ap.status()
    assert status["state"] == "holding" and "handed over, not resumed" in status["reason"]
    assert not [e for e in sim.events("mode") if e.detail["mode"] == "GUIDED" and e.t > sim.first_event("link_down").t]
    # The daemon rejoins it with a goal: flown.
    fly_to(ap, [0.0, 2.0, 3.0])


@pytest.mark.parametrize("autopilot,flight_mode", [("ardupilot", "GUIDED"), ("px4", "OFFBOARD")])
def test_a_goal_after_a_hold_switches_mode_whatever_a_late_heartbeat_said(rig, autopilot, flight_mode):
    """A heartbeat the vehicle sent before it took the hold can arrive after the hold's ACK and leave
    the link's record at the flight mode while the vehicle holds. The next goal is still flown: the
    link asks for its mode whatever the record says (seen in a full test run on ArduPilot: the goal
    never flown, the vehicle then called overridden)."""
    sim, ap = rig(autopilot)
    fly_to(ap, [3.0, 0.0, 3.0])
    ap.hold()
    wait_until(lambda: sim.mode != flight_mode and ap.status()["mode"] == sim.mode, "the hold", status=ap.status)
    sim.mute_heartbeats(5.0)  # nothing corrects the record meanwhile
    ap.telemetry.mode = flight_mode  # what the late heartbeat wrote
    fly_to(ap, [0.0, 2.0, 3.0])
    assert sim.mode == flight_mode and ap.health()[0] == "ok"


def test_a_low_battery_is_lost_sends_the_vehicle_home_and_refuses_goals(rig):
    # ArduPilot: SYS_STATUS comes only when asked, so this also shows the link asks for it.
    sim, ap = rig("ardupilot", sim={"rtl_alt": 4.0}, link={"battery_min_percent": 25.0})
    fly_to(ap, [4.0, 0.0, 3.0])
    wait_until(lambda: ap.status()["battery_percent"] == 100.0, "the battery reported", status=ap.status)
    sim.set_battery(15.0, over=1.0)
    wait_until(verdict_is(ap, "lost"), "lost on a low battery", status=ap.status)
    assert ap.health()[1].startswith("battery at ") and "below battery_min_percent 25 %" in ap.health()[1]
    wait_until(lambda: sim.mode == "RTL", "battery_action rtl on the vehicle", status=ap.status)
    status = ap.status()
    assert status["state"] == "failsafe" and status["failsafe_action"] == "rtl"
    assert "below battery_min_percent" in status["failsafe_reason"]
    with pytest.raises(AutopilotError, match="refused: battery at .* below battery_min_percent"):
        ap.go_to([0.0, 0.0, 3.0])
    sim.set_battery(27.0)  # above the threshold, but within the 5-point hysteresis: still lost
    time.sleep(1.5)
    assert ap.health()[0] == "lost"
    sim.set_battery(100.0)  # a fresh battery
    wait_until(verdict_is(ap, "ok"), "ok with a fresh battery", status=ap.status)


def test_a_failsafe_is_lost_until_the_agent_gives_a_goal_again(rig):
    sim, ap = rig("px4")
    fly_to(ap, [2.0, 2.0, 3.0])
    ap.failsafe("ground station silent for 10 s")
    assert ap.health() == ("lost", "failsafe taken (hold): ground station silent for 10 s")
    wait_until(lambda: sim.mode == "AUTO.LOITER", "the failsafe hold")
    ap.hold()  # an action does not clear it
    time.sleep(0.5)
    assert ap.health()[0] == "lost"
    fly_to(ap, [0.0, 2.0, 3.0])  # a goal does: the agent takes the vehicle back


def test_an_override_is_lost_a_reboot_clears_it_and_the_handed_over_goal_is_not_resumed(rig):
    sim, ap = rig("px4")
    fly_to(ap, [2.0, 0.0, 3.0])
    sim.pilot_mode("POSCTL")
    wait_until(state_is(ap, "overridden"), "overridden", status=ap.status)
    verdict, why = ap.health()  # the daemon hands the goal over
    assert verdict == "lost" and why.startswith("overridden: the vehicle left OFFBOARD for POSCTL")
    sim.reboot(2.5)
    wait_until(lambda: sim.first_event("booted") is not None, "the vehicle to boot again")
    booted = sim.first_event("booted").t
    wait_until(verdict_is(ap, "ok"), "ok after the reboot", status=ap.status)
    time.sleep(1.0)
    assert not [e for e in sim.events("armed") if e.t > booted], "a handed-over goal must not be flown again"
    assert ap.status()["state"] not in ("arming", "takeoff", "flying", "at_goal")


def test_connected_without_a_position_is_degraded(rig):
    sim, ap = rig("ardupilot", start=False)
    sim.ignore_command(511)  # ArduPilot never streams: the position never comes
    assert ap.health() == ("degraded", "the autopilot link is not started")
    ap.start()
    assert ap.status()["connected"] and ap.health() == ("degraded", "no position from system 1 yet")
    ap.close()
    assert ap.health() == ("lost", "the autopilot link is closed")


def test_kinematic_and_static_autopilots_give_a_verdict_too():
    ap = KinematicAutopilot({"kind": "kinematic", "speed_max": 50.0})
    assert ap.health() == ("degraded", "the autopilot is not started")
    ap.start()
    ap.go_to([1.0, 0.0, 2.0])
    assert ap.health() == ("ok", None) and ap.status()["health"] == "ok"
    ap.failsafe("mission silent")
    assert ap.health() == ("lost", "failsafe taken (hold): mission silent")
    ap.go_to([0.0, 1.0, 2.0])
    assert ap.health() == ("ok", None)
    ap.close()
    assert ap.health()[0] == "lost"
    assert StaticAutopilot([1.0, 2.0]).health() == ("ok", None)


@pytest.mark.parametrize("bad, match", [
    ({"battery_min_percent": 100}, "battery_min_percent must be below 100"),
    ({"battery_min_percent": -1}, "battery_min_percent must be >= 0"),
    ({"battery_action": "panic"}, "battery_action must be hold, land or rtl"),
    ({"link_lost_grace_s": -2}, "link_lost_grace_s must be >= 0"),
    ({"link_lost_grace_s": "5"}, "link_lost_grace_s must be a number"),
])
def test_health_config_is_checked(bad, match):
    with pytest.raises(AutopilotError, match=match):
        AutopilotConfig.from_dict({"kind": "kinematic", **bad})
    assert AutopilotConfig.from_dict({"kind": "kinematic"}).link_lost_grace_s == 5.0
