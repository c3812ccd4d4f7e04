"""A fleet that keeps its mission when robots come and go: re-plans over real Zenoh, agents as
real processes (groundstation.launch), the ground station as `fleet goals send` runs it.

A re-plan is a follow-up mission on the ground station's goals among the robots ready now; its
id is derived from the base mission (`wire.replan_mission`), so the tests find it in the
decisions the ground station hears.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from fleet import wire
from fleet.mission import sq_distances
from groundstation.launch import launch


def positions3(p2, z=0.0):
    return np.c_[p2, np.full(len(p2), z)]


def replans_of(gs, base: str) -> dict[str, dict[str, wire.Done]]:
    """The re-plans of `base` the ground station heard decisions of: mission id -> robot -> Done."""
    with gs._cond:
        return {mid: dict(d) for mid, d in gs.done.items() if mid.startswith(base[:44] + "-re") and d}


def latest_replan(gs, base: str, robots: set[str], timeout: float) -> tuple[str, dict[str, wire.Done]]:
    """Wait for a re-plan of `base` that every robot of `robots` decided, and only they took part in."""
    found = {}

    def complete() -> bool:
        newest_first = sorted(replans_of(gs, base).items(), key=lambda kv: -int(kv[0].split("-re")[-1].split("-")[0]))
        for mid, done in newest_first:
            if set(done) == robots and all(set(d.participants) == robots for d in done.values()):
                found["it"] = (mid, done)
                return True
        return False

    assert gs.wait(complete, timeout), f"no re-plan of {base} decided by {sorted(robots)}: {replans_of(gs, base)}"
    return found["it"]


def optimal_cost(robot_pos, goal_pos) -> float:
    costs = np.stack([sq_distances(p, goal_pos) for p in robot_pos])
    r, c = linear_sum_assignment(costs)
    return float(costs[r, c].sum())


def test_a_flapping_vehicle_is_offered_after_a_hold_that_doubles_with_each_flap():
    """agent.rejoin, driven with times: a vehicle back is offered after `hold` s usable; a loss
    within the window of an offer doubles the hold (up to hold_max); a steady minute resets it."""
    from agent.rejoin import RejoinGate

    gate = RejoinGate(hold=2.0, hold_max=8.0, window=60.0)
    gate.lost(0.0)
    assert not gate.usable(10.0) and gate.left(11.0) == pytest.approx(1.0)
    gate.unusable()  # the link went out again before the hold: the streak starts over
    assert not gate.usable(11.5) and not gate.usable(13.0) and gate.usable(13.5)
    holds = []
    for t in (20.0, 40.0, 60.0, 80.0):  # lost each time within a minute of the last offer
        gate.lost(t)
        holds.append(gate.current)
        assert not gate.usable(t + 1.0) and gate.usable(t + 1.0 + gate.current)
    assert holds == [4.0, 8.0, 8.0, 8.0]
    gate.lost(200.0)  # more than a minute after the last offer: the first hold again
    assert gate.current == 2.0 and gate.flaps == 0
    instant = RejoinGate(hold=0.0)
    instant.lost(0.0)
    instant.lost(0.5)
    assert instant.usable(0.6)


def test_the_fleet_config_sets_the_rejoin_hold():
    from agent import config as fleet_config
    from agent.rejoin import DEFAULT_HOLD

    base = {"fleet": "f", "robots": ["r0", "r1"]}
    assert fleet_config.from_dict(base).reassign.rejoin_hold == DEFAULT_HOLD
    assert fleet_config.from_dict({**base, "reassign": {"rejoin_hold": 0}}).reassign.rejoin_hold == 0.0
    for bad in (-1, 1000, "soon", True):
        with pytest.raises(fleet_config.ConfigError, match="rejoin_hold must be"):
            fleet_config.from_dict({**base, "reassign": {"rejoin_hold": bad}})


@pytest.mark.parametrize("method", ["dhba", "dgnn"])
def test_a_lost_robots_goal_is_reassigned_and_a_robot_back_takes_one(tmp_path, method):
    """r1 dies after the decision: the three survivors re-plan the four goals at once (the
    optimum of what they can serve, no goal twice). r1 comes back: a re-plan takes it in and all
    four goals are served again."""
    n = 4
    rng = np.random.default_rng(3)
    robots = positions3(rng.uniform(0, 12, (n, 2)))
    goal_pos = positions3(rng.uniform(0, 12, (n, 2)), 5.0)
    ids = [f"r{i}" for i in range(n)]
    with launch(tmp_path, robots.tolist(), round_timeout=2.0, method=method) as fl:
        with fl.ground_station() as gs:
            gs.wait_ready()
            g = gs.publish_goals([f"g{j}" for j in range(n)], goal_pos)
            rep = gs.collect(g, set(ids), 20)
            assert rep["decided"] == n and not rep["conflicts"]
            t_kill = time.monotonic()
            fl.kill("r1")
            survivors = {"r0", "r2", "r3"}
            mid, done = latest_replan(gs, g.mission, survivors, 15)
            latency = time.monotonic() - t_kill
            goals = [d.goal_id for d in done.values()]
            assert None not in goals and len(set(goals)) == 3, goals
            assert latency < 5.0
            if method == "dhba":  # exact on what the robots know (all hear all): the optimum
                flown = sum(float(sq_distances(robots[int(r[1:])], goal_pos)[d.goal]) for r, d in done.items())
                assert flown == pytest.approx(optimal_cost(robots[[0, 2, 3]], goal_pos), rel=1e-9)
            assert "lost r1" in fl.log("r0") or "lost r1" in fl.log("r2")

            fl.start("r1")
            fl.wait_ready()
            mid2, done2 = latest_replan(gs, g.mission, set(ids), 15)
            assert mid2 != mid
            goals2 = [d.goal_id for d in done2.values()]
            assert sorted(goals2) == [f"g{j}" for j in range(n)], goals2


def fleet_cli(*args, timeout=60):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "fleet.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def test_goals_add_and_remove_change_the_mission_the_fleet_flies(tmp_path):
    """`fleet goals add` puts a goal into the standing mission (the robots re-plan, the goal is
    served); `fleet goals remove` takes one out; mistakes are one line, rc 2, and nothing is sent."""
    import json

    robots = positions3(np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]))
    with launch(tmp_path, robots.tolist(), round_timeout=2.0) as fl:
        fl.wait_ready()
        cfg = fl.config_path
        send = tmp_path / "goals.yaml"
        send.write_text("goals:\n  - {id: a, x: 1, y: 8, z: 5}\n  - {id: b, x: 11, y: 8, z: 5}\n"
                        "  - {id: c, x: 40, y: 8, z: 5}\n")
        r = fleet_cli("goals", "send", send, "--config", cfg, "--json")
        assert r.returncode == 0, r.stderr
        first = json.loads(r.stdout)
        assert {row["goal"] for row in first["assignment"]} == {"a", "b", "c"}

        # The remaining mistakes first: nothing may be sent.
        dup = tmp_path / "dup.yaml"
        dup.write_text("goals:\n  - {id: a, x: 30, y: 30, z: 5}\n")
        r = fleet_cli("goals", "add", dup, "--config", cfg)
        assert r.returncode == 2 and "already in the mission" in r.stderr and "Traceback" not in r.stderr
        r = fleet_cli("goals", "remove", "zz", "--config", cfg)
        assert r.returncode == 2 and "no goal zz" in r.stderr and "Traceback" not in r.stderr

        # A goal next to r2, cheaper for it than c: r2 takes it, c is left over (3 robots, 4 goals).
        extra = tmp_path / "extra.csv"
        extra.write_text("id,x,y,z\nd,21,8,5\n")
        r = fleet_cli("goals", "add", extra, "--config", cfg, "--json")
        assert r.returncode == 0, r.stderr
        added = json.loads(r.stdout)
        got = {row["robot"]: row["goal"] for row in added["assignment"]}
        assert got == {"r0": "a", "r1": "b", "r2": "d"}, got

        r = fleet_cli("goals", "remove", "a", "--config", cfg, "--json")
        assert r.returncode == 0, r.stderr
        removed = json.loads(r.stdout)
        got = {row["robot"]: row["goal"] for row in removed["assignment"]}
        # Every robot re-plans from where it is: the optimum of the squared distances shifts them all.
        assert set(got.values()) == {"b", "c", "d"}, got
        assert removed["gap_percent"] == pytest.approx(0.0, abs=1e-9)


def test_goal_files_carry_priorities_and_refuse_bad_ones(tmp_path):
    from groundstation.goals import GoalFileError, check_goals, parse_goal_file

    f = tmp_path / "g.csv"
    f.write_text("id,x,y,z,priority\na,0,0,5,2\nb,5,0,5,\nc,10,0,5,-1\n")
    g = check_goals(parse_goal_file(f), str(f))
    assert g.priorities.tolist() == [2, 0, -1]
    y = tmp_path / "g.yaml"
    y.write_text("goals:\n  - {id: a, x: 0, y: 0, z: 5}\n")
    assert check_goals(parse_goal_file(y), str(y)).priorities is None
    for bad in ("high", 1.5, 10**6, True):
        y.write_text(f"goals:\n  - {{id: a, x: 0, y: 0, z: 5, priority: {bad}}}\n")
        with pytest.raises(GoalFileError, match="priority must be a whole number"):
            parse_goal_file(y)
    # The priorities travel with the goal set.
    goals = wire.GoalSet("f", "m1", 1.0, ("a", "b", "c"), np.zeros((3, 3)), g.priorities)
    back = wire.decode(wire.goals_key("f"), wire.encode(goals))
    assert back.priorities.tolist() == [2, 0, -1]


def _with_reassign(path, **reassign):
    import yaml

    data = yaml.safe_load(path.read_text())
    data["reassign"] = reassign
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_queue_mode_a_robot_at_its_goal_takes_the_next_unserved_one(tmp_path):
    """reassign.queue: 2 robots, 4 goals. A robot at its goal counts it done and re-plans: in the
    end every goal was reached by some robot, none twice."""
    from groundstation.launch import write_fleet_config

    robots = positions3(np.array([[0.0, 0.0], [30.0, 0.0]]))
    cfg = _with_reassign(write_fleet_config(tmp_path, robots.tolist(), round_timeout=2.0,
                                            autopilot={"kind": "kinematic", "speed_max": 20.0, "takeoff_alt": 2.0}),
                         queue=True)
    goal_pos = positions3(np.array([[0.0, 6.0], [30.0, 6.0], [0.0, 12.0], [30.0, 12.0]]), 2.0)
    with launch(tmp_path, config=cfg) as fl:
        with fl.ground_station(watch_state=True) as gs:
            gs.wait_ready()
            g = gs.publish_goals(["a", "b", "c", "d"], goal_pos)
            reached: dict[str, set[str]] = {"r0": set(), "r1": set()}

            def all_reached() -> bool:
                for rid, st in list(gs.states.items()):
                    ap = st.info.get("autopilot", {})
                    if st.goal_id is not None and ap.get("arrived"):
                        reached[rid].add(st.goal_id)
                return set().union(*reached.values()) == {"a", "b", "c", "d"}

            assert gs.wait(all_reached, 30), reached
    assert not reached["r0"] & reached["r1"], reached
    assert reached == {"r0": {"a", "c"}, "r1": {"b", "d"}}, reached
    assert "done a" in fl.log("r0") and "done b" in fl.log("r1")
    assert g.mission in fl.log("r0")


def test_a_robot_cut_off_from_its_fleet_runs_its_failsafe(tmp_path):
    """silence_failsafe: r0 flies, r1 (the rest of the fleet) is gone; 1.5 s later r0's agent runs
    the autopilot's failsafe and its state says why."""
    import yaml

    from groundstation.launch import write_fleet_config

    robots = positions3(np.array([[0.0, 0.0], [5.0, 0.0]]))
    cfg = write_fleet_config(tmp_path, robots.tolist(), round_timeout=2.0,
                             autopilot={"kind": "kinematic", "speed_max": 1.0, "takeoff_alt": 2.0})
    data = yaml.safe_load(cfg.read_text())
    data["silence_failsafe"] = 1.5
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    with launch(tmp_path, config=cfg) as fl:
        with fl.ground_station(watch_state=True) as gs:
            gs.wait_ready()
            g = gs.publish_goals(["a", "b"], positions3(np.array([[0.0, 40.0], [5.0, 40.0]]), 2.0))
            assert gs.collect(g, {"r0", "r1"}, 20)["decided"] == 2
            fl.kill("r1")
            t0 = time.monotonic()

            def failsafe() -> bool:
                st = gs.states.get("r0")
                return st is not None and st.status == "failsafe"

            assert gs.wait(failsafe, 15), gs.states.get("r0")
            took = time.monotonic() - t0
            st = gs.states["r0"]
    assert "no other robot of the fleet heard" in st.info["error"]
    assert st.info["autopilot"]["failsafe_reason"].startswith("no other robot")
    assert took >= 1.5


def test_fewer_goals_than_robots_a_holding_robot_takes_a_lost_robots_goal(tmp_path):
    """4 robots, 2 goals: two hold. The robot serving a goal dies; a re-plan gives its goal to one
    of the robots that held, and both goals are served again."""
    robots = positions3(np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]]))
    goal_pos = positions3(np.array([[1.0, 1.0], [9.0, 9.0]]), 5.0)
    ids = {"r0", "r1", "r2", "r3"}
    with launch(tmp_path, robots.tolist(), round_timeout=2.0) as fl:
        with fl.ground_station(watch_state=True) as gs:
            gs.wait_ready()
            g = gs.publish_goals(["a", "b"], goal_pos)
            rep = gs.collect(g, ids, 20)
            assert rep["decided"] == 4
            first = {r: d.goal_id for r, d in gs.done[g.mission].items()}
            assert first == {"r0": "a", "r3": "b", "r1": None, "r2": None}, first
            fl.kill("r0")
            mid, done = latest_replan(gs, g.mission, ids - {"r0"}, 15)
            after = {r: d.goal_id for r, d in done.items()}
            # The robots flying the re-plan's goals name it, and claim their goals in flight (what
            # settles a conflict the re-plan left).
            taker = next(r for r, goal in after.items() if goal == "a")

            def claiming() -> bool:
                st = gs.states.get(taker)
                return st is not None and st.mission == mid and st.cost is not None and st.goal_id == "a"

            assert gs.wait(claiming, 5), gs.states.get(taker)
    assert after["r3"] == "b" and sorted(v for v in after.values() if v) == ["a", "b"], after


def test_a_robot_whose_vehicle_is_lost_hands_its_goal_over_and_rejoins_when_it_is_back(tmp_path):
    """Three agents flying simulated PX4s over MAVLink. r1's radio to its vehicle goes silent past
    the autopilot's grace: its agent withdraws (state vehicle_lost with the reason), the others
    re-plan its goal. The link comes back and, within the rejoin hold, goes out once more (a flap):
    r1 is not offered for it. Back for the whole hold, r1 takes part again: one join, not two."""
    from agent.vehicle_sim import DEFAULT_HOME, SimVehicle
    from groundstation.launch import write_fleet_config

    homes = np.array([[0.0, 0.0, 0.0], [8.0, 0.0, 0.0], [16.0, 0.0, 0.0]])
    sims = [SimVehicle(autopilot="px4", url="udpin:127.0.0.1:0", speed=10.0, climb_speed=6.0, heartbeat_hz=5.0,
                       home=_home_at(DEFAULT_HOME, h)).start() for h in homes]
    links = [{"kind": "mavlink", "url": s.agent_url, "system_id": 1, "origin": list(DEFAULT_HOME),
              "offboard_prestream": 0.3, "takeoff_alt": 2.0, "speed_max": 10.0,
              "link_timeout": 1.0, "link_lost_grace_s": 1.0, "goal_tolerance": 0.3} for s in sims]
    ids = {"r0", "r1", "r2"}
    cfg = _with_reassign(write_fleet_config(tmp_path, homes.tolist(), autopilot=links, round_timeout=2.0,
                                            geofence={"min": [-50, -50, 0], "max": [50, 50, 30]}),
                         rejoin_hold=2.0)
    try:
        with launch(tmp_path, config=cfg) as fl:
            with fl.ground_station(watch_state=True) as gs:
                gs.wait_ready()
                assert gs.wait(lambda: all(gs.states.get(r) is not None and gs.states[r].position is not None
                                           for r in ids), 30), "vehicles connected"
                g = gs.publish_goals(["a", "b", "c"], positions3(homes[:, :2] + [0.0, 6.0], 3.0))
                rep = gs.collect(g, ids, 20)
                assert rep["decided"] == 3
                sims[1].drop_link(5.0)
                lost = gs.wait(lambda: gs.states.get("r1") is not None and gs.states["r1"].status == "vehicle_lost",
                               15)
                assert lost, gs.states.get("r1")
                assert "link" in gs.states["r1"].info["error"]
                mid, done = latest_replan(gs, g.mission, {"r0", "r2"}, 15)
                assert len({d.goal_id for d in done.values()}) == 2
                # The radio is back, and r1 waits out the hold (its state says so) ...
                held = gs.wait(lambda: "offered again in" in gs.states["r1"].info.get("error", ""), 15)
                assert held, (gs.states["r1"].status, gs.states["r1"].info.get("error"))
                sims[1].drop_link(2.0)  # ... during which it goes out again: no offer for that
                # Back for good: r1 is re-planned in once the hold has passed.
                mid2, done2 = latest_replan(gs, g.mission, ids, 30)
                assert mid2 != mid
                with_r1 = [m for m, d in replans_of(gs, g.mission).items() if "r1" in d]
                assert with_r1 == [mid2], with_r1
            assert "joined r1" in fl.log("r0") + fl.log("r2")
            log1 = fl.log("r1")
            assert "vehicle lost" in log1 and log1.count("autopilot link recovered") == 2, log1
            # Offered a whole hold after the link's last return, not at the end of the first streak.
            back = [_log_time(line) for line in log1.splitlines() if "autopilot link recovered" in line][-1]
            offered = [_log_time(line) for line in log1.splitlines() if "vehicle back for 2.0 s" in line]
            assert len(offered) == 1 and offered[0] - back >= 1.5, (back, offered)
    finally:
        for s in sims:
            s.stop()


def _log_time(line: str) -> float:
    """The time of an agent's log line (its logging format starts with the local date and time)."""
    import datetime

    return datetime.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()


def _home_at(origin, offset):
    """The geodetic home of a vehicle standing `offset` (ENU m) from the fleet origin."""
    from agent.vehicle_sim import sim_home

    return sim_home(origin, offset)


def test_fleet_status_says_who_took_over_what_and_when():
    from rich.console import Console

    from groundstation.commands import _status_table, status_row

    at = time.time()
    info = {"replan": {"base": "m1", "generation": 2, "reason": "lost r1", "proposer": "r0", "proposed_at": at,
                       "decided_at": at, "previous_goal": "g0", "goal": "g1"}}
    st = wire.State("f", "r2", at, (0.0, 0.0, 5.0), "flying", "m1-re2-0d0e09b1", 1, "g1", info)
    row = status_row("r2", st, True, at, at)
    assert row["replan"]["reason"] == "lost r1"
    console = Console(record=True, width=250)
    console.print(_status_table([row]))
    text = console.export_text()
    assert "r2: re-plan 2 of m1 (lost r1, proposed by r0): took g1 (had g0) at " + time.strftime(
        "%H:%M:%S", time.localtime(at)) in text, text


def test_a_re_plan_cannot_send_the_fleet_anywhere_new(tmp_path):
    """A proposal whose base mission is the standing one but whose goals differ is refused and
    counted; the robots stay on their goals."""
    robots = positions3(np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]))
    goal_pos = positions3(np.array([[0.0, 5.0], [10.0, 5.0], [20.0, 5.0]]), 5.0)
    with launch(tmp_path, robots.tolist(), round_timeout=2.0) as fl:
        with fl.ground_station(watch_state=True) as gs:
            gs.wait_ready()
            g = gs.publish_goals(["a", "b", "c"], goal_pos)
            assert gs.collect(g, {"r0", "r1", "r2"}, 20)["decided"] == 3
            forged_base = wire.GoalSet(g.fleet, g.mission, g.issued_at, g.ids, g.positions + [40.0, 40.0, 0.0])
            forged = wire.Replan(g.fleet, "r0", forged_base, 7, "lost r9", (), time.time())
            gs.session.put(wire.replan_key(g.fleet, "r0"), wire.encode(forged))

            def counted() -> bool:
                st = [gs.states.get(r) for r in ("r0", "r1", "r2")]
                return all(s is not None and s.mission == g.mission and s.info["counters"]["invalid_by_reason"].get(
                    "mismatch", 0) >= 1 for s in st)

            assert gs.wait(counted, 10), {r: s.info["counters"] for r, s in gs.states.items()}
            assert {gs.states[r].goal_id for r in ("r0", "r1", "r2")} == {"a", "b", "c"}
