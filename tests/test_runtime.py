"""The agents as real processes over real Zenoh on loopback (2 cores, other work alongside).

Every test starts agent daemons (what `fleet agent start` executes) through groundstation.launch and talks to them
as the ground station does. Timeouts are generous and every wait polls against a deadline; a
test that checks the outcome of a fault-free mission gives rounds 2 s, so that a loaded machine
cannot turn a slow neighbour into a dropped one.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
import zenoh

from fleet import wire
from fleet.instances import Instances, disk_graph, generate
from fleet.methods import ROBOT_REGISTRY, get_method, robot_method
from fleet.methods._common import DEFAULT_MSG_BYTES
from fleet.methods.dgnn_robot import DEFAULT_DECODE_HOPS
from fleet.methods.per_robot import options_for, run_robots, shared_start
from fleet.mission import mission_seed
from fleet.refine import DEFAULT_REFINE_ROUNDS
from fleet.robot import Weights
from groundstation.launch import launch, random_model

L = 5


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return random_model(tmp_path_factory.mktemp("model") / "model.npz")


def goal_ids(m):
    return [f"g{j}" for j in range(m)]


def positions3(p2):
    return np.c_[p2, np.zeros(len(p2))]


def run_mission(gs, goals_pos, robots, timeout=20.0):
    g = gs.publish_goals(goal_ids(len(goals_pos)), goals_pos)
    return g, gs.collect(g, set(robots), timeout)


def wait_until(pred, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def states(fl, seconds=0.8):
    """The agents' latest state messages (counters, status, goal)."""
    with fl.ground_station(watch_state=True, listen=()) as gs:
        want = set(fl.cfg.robot_ids) & {r for r, p in fl.procs.items() if p.poll() is None}
        gs.wait(lambda: want <= set(gs.states), 5.0)
        time.sleep(seconds)
        return dict(gs.states)


# Round budgets of methods that need more exchanges than DGNN-GA's L (the fleet config's `rounds`).
ROUNDS = {"auction": 60, "dgnn-auction": 40}


def flown_instance(tmp_path, n, seed):
    inst, comm_range = generate(1, n, density=0.5, seed=seed)
    path = tmp_path / "instance.npz"
    Instances(inst.costs, inst.adjacency, inst.robot_pos, inst.goal_pos).save(path)
    return inst, float(comm_range[0]), path


def fleet_assign(tmp_path, path, method, rounds, seed):
    """`fleet assign`'s own command, run in this process (a subprocess would import torch again per case)."""
    from fleet.cli import app

    out = tmp_path / f"batched-{method}.npz"
    app(["assign", "--method", method, "--rounds", str(rounds), "--seed", str(seed), "--in", str(path),
         "--out", str(out)], standalone_mode=False)
    with np.load(out) as batched:
        return {k: batched[k][0] for k in batched.files}


# Every method on 10 robots; the learned one and the default on a second, smaller team too.
PARITY_CASES = [(10, 12, m) for m in ROBOT_REGISTRY] + [(5, 11, "dgnn"), (5, 11, "dhba")]


@pytest.mark.parametrize("n,seed,method", PARITY_CASES)
def test_agents_equal_fleet_assign_for_every_method(tmp_path, method, n, seed):
    """Every method the fleet runs, on the shipped model: agents as processes over Zenoh decide
    what `fleet assign` computes on the instance flown (LH and D-CAPT: with the mission's seed)."""
    rounds = ROUNDS.get(method, L)
    inst, comm_range, path = flown_instance(tmp_path, n, seed)
    with launch(tmp_path / "fleet", positions3(inst.robot_pos[0]).tolist(), round_timeout=2.0, method=method,
                rounds=rounds, neighbours={"mode": "range", "range": comm_range}) as fl:
        with fl.ground_station() as gs:
            gs.wait_ready()
            g, rep = run_mission(gs, positions3(inst.goal_pos[0]), fl.cfg.robot_ids)
            done = gs.done[g.mission]
    assert rep["decided"] == n, rep
    want = fleet_assign(tmp_path, path, method, rounds, mission_seed(g.mission))
    assert [done[f"r{i}"].goal for i in range(n)] == want["assignment"].tolist()
    assert [done[f"r{i}"].choice for i in range(n)] == want["choice"].tolist()
    assert max(d.exchanges for d in done.values()) == want["exchanges"]
    assert (rep["method"], rep["exchanges"]) == (method, want["exchanges"])  # the ground station reports them
    for i in range(n):
        d = done[f"r{i}"]
        assert d.method == method and d.timings["timeouts"] == 0
        assert d.participants == tuple(f"r{k}" for k in range(n))
        if hasattr(robot_method(method), "scores"):  # the decoder's s_ij travel with the decision
            np.testing.assert_allclose(d.scores, want["scores"][i], atol=1e-5)


def test_agents_refine_as_fleet_assign_does(tmp_path):
    """The refinement over Zenoh: on a sparse team whose resolution leaves two robots that do not hear
    each other on one goal, the agents settle it and swap before take-off, as `fleet assign` does
    by default, and differently from the resolution alone (`--refine 0`)."""
    n = 10
    inst, comm_range = generate(1, n, density=0.35, seed=53)
    path = tmp_path / "instance.npz"
    Instances(inst.costs, inst.adjacency, inst.robot_pos, inst.goal_pos).save(path)
    with launch(tmp_path / "fleet", positions3(inst.robot_pos[0]).tolist(), round_timeout=2.0, method="dgnn",
                neighbours={"mode": "range", "range": float(comm_range[0])}) as fl:
        with fl.ground_station() as gs:
            gs.wait_ready()
            g, rep = run_mission(gs, positions3(inst.goal_pos[0]), fl.cfg.robot_ids)
            done = gs.done[g.mission]
    assert rep["decided"] == n, rep
    want = fleet_assign(tmp_path, path, "dgnn", L, mission_seed(g.mission))
    plain = get_method("dgnn", msg_bytes=DEFAULT_MSG_BYTES).assign(inst, L)
    assert [done[f"r{i}"].goal for i in range(n)] == want["assignment"].tolist()
    assert want["assignment"].tolist() != plain.assignment[0].tolist()
    assert plain.conflicts[0] > 0 and len(set(want["assignment"].tolist())) == n
    assert max(d.exchanges for d in done.values()) == want["exchanges"]
    assert all(d.timings["refine_exchanges"] > 0 and d.timings["timeouts"] == 0 for d in done.values())


@pytest.mark.parametrize("phase,exchange,method", [("round", 1, "dgnn"), ("round", 1, "dhba"), ("round", 1, "auction"),
                                                   ("resolve", 0, "dgnn")])
def test_a_participant_that_dies_mid_mission(tmp_path, method, phase, exchange):
    """A robot leaves the fleet right after its exchange `exchange` of `phase` (a fault drill of the
    agent): the others decide what the robots run apart decide with its later messages lost, and
    the ground station reports it lost."""
    n, victim = 6, 2
    rounds = ROUNDS.get(method, L)
    inst, comm_range, _ = flown_instance(tmp_path, n, 31)
    comm_range *= 1.5  # a well-connected victim
    adjacency = disk_graph(inst.robot_pos, np.array([comm_range]))
    with launch(tmp_path / "fleet", positions3(inst.robot_pos[0]).tolist(), round_timeout=2.0, method=method,
                rounds=rounds, neighbours={"mode": "range", "range": comm_range},
                exit_after={f"r{victim}": f"{phase}:{exchange}"}) as fl:
        with fl.ground_station() as gs:
            gs.wait_ready()
            g, rep = run_mission(gs, positions3(inst.goal_pos[0]), fl.cfg.robot_ids)
            done = gs.done[g.mission]
            fl.procs[f"r{victim}"].wait(10)
    assert rep["missing"] == {f"r{victim}": "lost"}, rep
    assert fl.procs[f"r{victim}"].returncode == 0  # it left cleanly, as drilled
    assert "fault drill" in fl.log(f"r{victim}")

    def drop(ph, e, k, i):
        return k == victim and (ph in ("settle", "swap") or (ph == "resolve" and (phase == "round" or e > exchange))
                                or (ph == "round" and phase == "round" and e > exchange))

    cls = robot_method(method)
    ref = run_robots(cls, inst.costs, adjacency, rounds, drop=drop,
                     start=shared_start(cls, 1, n, n, mission_seed(g.mission)), refine_rounds=DEFAULT_REFINE_ROUNDS,
                     msg_bytes=DEFAULT_MSG_BYTES, **options_for(cls, {"weights": Weights.load()}))
    for i in range(n):
        if i != victim:
            assert done[f"r{i}"].goal == ref.assignment[0, i], i
            assert done[f"r{i}"].timings["timeouts"] == 0  # nobody waited for the dead robot


def test_an_agent_receives_its_neighbours_exchanges_not_the_fleets(tmp_path):
    """Neighbour-scoped traffic, seen from the agents' own receive counters: on a ring of 10 each
    agent gets its 2 neighbours' exchanges (addressed to it), not the other 7 robots'."""
    n = 10
    ids = [f"r{i}" for i in range(n)]
    links = {ids[i]: [ids[(i + 1) % n]] for i in range(n)}  # both ways: a ring, degree 2
    rng = np.random.default_rng(5)
    with launch(tmp_path, positions3(rng.uniform(0, 10, (n, 2))).tolist(), round_timeout=2.0, method="dgnn",
                neighbours={"mode": "list", "links": links}) as fl:
        with fl.ground_station() as gs:
            gs.wait_ready()
            g, rep = run_mission(gs, positions3(rng.uniform(0, 10, (n, 2))), ids)
        st = states(fl)
    assert rep["decided"] == n
    for rid in ids:
        received = st[rid].info["counters"]["received"]
        res_rounds = gs.done[g.mission][rid].timings["resolve_rounds"]
        # Exchange 0 travels in the joins (one from every robot); exchanges 1 .. L + hops - 1 from 2
        # neighbours (the last `hops`, from L on, are the matching decode's).
        assert received["join"] == n - 1, (rid, received)
        assert received["round"] == 2 * (L + DEFAULT_DECODE_HOPS - 1), (rid, received)
        assert received.get("claim", 0) <= 2 * (n + 1) and received.get("done", 0) == 0, (rid, received, res_rounds)


def test_an_exchange_goes_on_as_soon_as_its_last_message_is_in(tmp_path):
    """The agent files mission messages unread and is woken when, from their keys, the last one it
    waits for is in. With no state tick to fall back on (state_period 30 s) and a 5 s round
    timeout, a missed wake-up would make every exchange last 5 s; each lasts milliseconds."""
    n = 5
    ids = [f"r{i}" for i in range(n)]
    rng = np.random.default_rng(8)
    with launch(tmp_path, positions3(rng.uniform(0, 10, (n, 2))).tolist(), round_timeout=5.0, method="dhba",
                state_period=30.0) as fl:
        with fl.ground_station() as gs:
            gs.wait_ready()
            for _ in range(2):
                g, rep = run_mission(gs, positions3(rng.uniform(0, 10, (n, 2))), ids)
                assert rep["decided"] == n
                for rid in ids:
                    t = gs.done[g.mission][rid].timings
                    assert t["timeouts"] == 0 and t["barrier_ms"] < 1000, (rid, t)
                    assert max(t["rounds_ms"]) < 1000 and t["total_ms"] < 3000, (rid, t)


def test_a_second_agent_with_a_running_id_refuses_to_start(tmp_path):
    """A second `fleet agent start --id r0`: its listen port is taken (one line), and without a
    listen port of its own (it connects out to r1) the running agent's liveliness token says it."""
    import yaml

    with launch(tmp_path, [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]], round_timeout=2.0) as fl:
        runs = []
        for drop_listen in (False, True):
            data = yaml.safe_load(fl.config_path.read_text())
            if drop_listen:
                data["robots"][0].pop("listen")
            second = tmp_path / f"second-{drop_listen}.yaml"
            second.write_text(yaml.safe_dump(data))
            runs.append(subprocess.run([sys.executable, "-m", "fleet.cli", "agent", "start", "--config", str(second),
                                        "--id", "r0"], capture_output=True, text=True, timeout=60))
        assert fl.procs["r0"].poll() is None  # the running one is untouched
    for proc, want in zip(runs, ("is in use", "agent r0 is already running"), strict=True):
        assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
        assert want in proc.stderr, proc.stderr


@pytest.mark.parametrize("method", ["dhba", "dgnn"])
def test_a_goal_set_no_robot_can_price_kills_nobody(tmp_path, method):
    """Issue 10: a goal at x = 1e155 passes the wire's checks (it is finite) but its squared
    distance is not. Sent straight onto the fleet's key (past the ground station's checks), every
    agent refuses it with the reason and lives on; the next goal set is flown as usual."""
    n = 3
    with launch(tmp_path, [[0, 0, 0], [4, 0, 0], [8, 0, 0]], round_timeout=2.0, method=method) as fl:
        with fl.ground_station() as gs:
            gs.wait_ready()
            bad = wire.GoalSet(fl.cfg.fleet, "mbad", time.time(), ("a", "b", "c"),
                               np.array([[1.0, 1.0, 5.0], [1e155, 0.0, 5.0], [3.0, 3.0, 5.0]]))
            gs.session.put(wire.goals_key(fl.cfg.fleet), wire.encode(bad))
            seen = {}

            def refused() -> bool:
                seen.update(states(fl, 0.3))
                return all(s.status == "goal_refused" and s.mission == "mbad" for s in seen.values())

            wait_until(refused, 20, "every agent refusing the goal set")
            assert all("beyond 1e+06 m of the fleet origin or not finite: b" in s.info.get("error", "")
                       for s in seen.values()), seen
            g, rep = run_mission(gs, positions3(np.array([[1.0, 1.0], [5.0, 1.0], [9.0, 1.0]])), fl.cfg.robot_ids)
    assert rep["decided"] == n and not rep["conflicts"]
    assert all(p.poll() is None or p.returncode == 0 for p in fl.procs.values())


def test_killed_agent_others_finish_and_the_ground_station_reports_it(tmp_path, model):
    n, round_timeout = 5, 1.0
    rng = np.random.default_rng(1)
    with launch(tmp_path, positions3(rng.uniform(0, 10, (n, 2))).tolist(), model=model,
                round_timeout=round_timeout, barrier_timeout=10.0) as fl:
        with fl.ground_station() as gs:
            gs.wait_ready()
            # r2 hangs, so the others wait for it inside the mission; then it dies there.
            fl.signal("r2", signal.SIGSTOP)
            g = gs.publish_goals(goal_ids(n), positions3(rng.uniform(0, 10, (n, 2))))
            gs.wait(lambda: len(gs.joins[g.mission]) == n - 1, 10)
            time.sleep(0.2)
            assert not gs.done[g.mission], "the mission should be waiting for r2"
            t_kill = time.monotonic()
            fl.kill("r2")
            rep = gs.collect(g, set(fl.cfg.robot_ids), timeout=L * round_timeout + 10)
            elapsed = time.monotonic() - t_kill
    assert rep["missing"] == {"r2": "lost"}
    assert rep["decided"] == n - 1
    assert elapsed < L * round_timeout + 2.0
    for rid, d in gs.done[g.mission].items():
        assert "r2" not in d.participants, rid


def muting_zenoh(tmp_path):
    """A Zenoh file whose node drops its own DGNN round messages on the way out (a dead uplink)."""
    acl = {"enabled": True, "default_permission": "allow",
           "rules": [{"id": "mute", "permission": "deny", "flows": ["egress"], "messages": ["put"],
                      "key_exprs": ["fleet/v2/*/mission/*/round/**", "fleet/v2/*/to/*/mission/*/round/**"]}],
           "subjects": [{"id": "anyone"}], "policies": [{"rules": ["mute"], "subjects": ["anyone"]}]}
    conf = {"mode": "peer", "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}, "delay": 100},
            "connect": {"retry": {"period_init_ms": 100, "period_max_ms": 400, "period_increase_factor": 2}},
            "transport": {"shared_memory": {"enabled": False}}, "access_control": acl}
    path = tmp_path / "zenoh-muted.json5"
    path.write_text(json.dumps(conf))
    return path


def test_blocked_neighbour_rounds_time_out_and_go_on(tmp_path, model):
    n, round_timeout = 4, 0.3
    rng = np.random.default_rng(2)
    with launch(tmp_path, positions3(rng.uniform(0, 10, (n, 2))).tolist(), model=model, method="dgnn",
                round_timeout=round_timeout, robot_zenoh={"r1": muting_zenoh(tmp_path)}) as fl:
        with fl.ground_station() as gs:
            gs.wait_ready()
            t0 = time.monotonic()
            g, rep = run_mission(gs, positions3(rng.uniform(0, 10, (n, 2))), fl.cfg.robot_ids)
            elapsed = time.monotonic() - t0
        log = fl.log("r0")
    assert rep["decided"] == n and not rep["missing"]
    done = gs.done[g.mission]
    # r1 hears everyone, but they send each round only after giving up on r1's: r1 may time out too.
    for rid in ("r0", "r2", "r3"):
        # Round 0 travels in the join, which gets through; every later round misses r1's message.
        assert done[rid].timings["timeouts"] >= L - 1, rid
        assert all(ms >= 1000 * round_timeout * 0.9 for ms in done[rid].timings["rounds_ms"][1:]), rid
    assert "went on without r1" in log
    assert elapsed < 2.0 + (L + n) * round_timeout + 5


def test_malformed_and_foreign_messages_are_rejected_and_counted(tmp_path, model):
    n = 3
    rng = np.random.default_rng(3)
    with launch(tmp_path, positions3(rng.uniform(0, 10, (n, 2))).tolist(), model=model, round_timeout=2.0) as fl:
        with fl.ground_station() as gs:
            gs.wait_ready()
            g, rep = run_mission(gs, positions3(rng.uniform(0, 10, (n, 2))), fl.cfg.robot_ids)
            assert rep["decided"] == n
            fleet, m = fl.cfg.fleet, g.mission
            fields = {"goals": np.arange(3, dtype=np.int32), "emb": np.zeros((3, 32), np.float32),
                      "lc": np.zeros(3, np.float32)}
            good = wire.Exchange(fleet, m, "r1", "round", 0, "dgnn", fields)
            bad = {
                wire.round_key(fleet, m, 0, "r1"): b"\x00 not msgpack",
                wire.round_key(fleet, m, 1, "r1"): wire.encode(good)[:-5],
                wire.round_key(fleet, m, 0, "intruder"): wire.encode(
                    wire.Exchange(fleet, m, "intruder", "round", 0, "dgnn", fields)),
                wire.claim_key(fleet, m, 0, "r1"): wire.encode(
                    wire.Exchange(fleet, m, "r2", "resolve", 0, "resolve", {"goal": 1, "cost": 1.0})),
                f"fleet/v9/{fleet}/mission/{m}/round/0/r1": wire.encode(good),
                wire.goals_key(fleet): b"\xa5hello",
                # A claim in flight with a negative cost: refused, never settles anything.
                wire.flight_key(fleet, "r1"): msgpack.packb(msgpack.unpackb(wire.encode(wire.State(
                    fleet, "r1", 1.0, (0.0, 0.0, 0.0), "flying", m, 0, "g0", {}, 1.0))) | {"cost": -1.0}),
            }
            bad[wire.round_key(fleet, "mx", 2, "r1")] = wire.encode(wire.Exchange(
                fleet, "mx", "r1", "round", 2, "dgnn", fields | {"emb": np.full((3, 32), np.nan, np.float32)}))
            for key, payload in bad.items():
                gs.session.put(key, payload)
            time.sleep(0.5)
            # The fleet still works, and agrees with itself.
            g2, rep2 = run_mission(gs, positions3(rng.uniform(0, 10, (n, 2))), fl.cfg.robot_ids)
        st = states(fl)
    assert rep2["decided"] == n and not rep2["conflicts"]
    for rid in ("r0", "r2"):  # r1 ignores messages that claim to be its own
        reasons = st[rid].info["counters"]["invalid_by_reason"]
        for reason in ("not_msgpack", "unknown_sender", "mismatch", "version", "not_finite", "range"):
            assert reasons.get(reason, 0) >= 1, (rid, reason, reasons)
    assert sum(st["r1"].info["counters"]["invalid_by_reason"].values()) >= 4
    for p in fl.procs.values():
        assert p.returncode == 0  # SIGTERM: a clean exit, sessions closed


def test_second_goal_set_supersedes_the_first(tmp_path, model):
    n = 4
    rng = np.random.default_rng(4)
    with launch(tmp_path, positions3(rng.uniform(0, 10, (n, 2))).tolist(), model=model,
                barrier_timeout=10.0, round_timeout=2.0) as fl:
        with fl.ground_station() as gs:
            gs.wait_ready()
            # r3 hangs, so the first mission is held in its start barrier when the second comes.
            fl.signal("r3", signal.SIGSTOP)
            first = gs.publish_goals(goal_ids(n), positions3(rng.uniform(0, 10, (n, 2))))
            gs.wait(lambda: len(gs.joins[first.mission]) == n - 1, 10)
            second_pos = positions3(rng.uniform(0, 10, (n, 2)))
            second = gs.publish_goals(goal_ids(n), second_pos)
            gs.wait(lambda: len(gs.joins[second.mission]) == n - 1, 10)
            fl.signal("r3", signal.SIGCONT)
            rep = gs.collect(second, set(fl.cfg.robot_ids), 20)
            time.sleep(0.3)
            first_done = dict(gs.done[first.mission])
            first_joins = dict(gs.joins[first.mission])
    assert rep["decided"] == n and not rep["conflicts"], rep
    assert not first_done  # nobody finished the superseded mission
    assert set(first_joins) >= {"r0", "r1", "r2"}  # the first mission had started
    assert {d.participants for d in gs.done[second.mission].values()} == {tuple(fl.cfg.robot_ids)}


def test_late_agent_joins_the_next_mission_and_a_restarted_one_is_re_planned_in(tmp_path, model):
    n = 4
    rng = np.random.default_rng(5)
    ids = [f"r{i}" for i in range(n)]
    with launch(tmp_path, positions3(rng.uniform(0, 10, (n, 2))).tolist(), model=model, start=ids[:-1],
                round_timeout=2.0) as fl:
        with fl.ground_station() as gs:
            gs.wait_ready(ids[:-1])
            g1, rep1 = run_mission(gs, positions3(rng.uniform(0, 10, (n, 2))), ids[:-1])
            assert rep1["decided"] == n - 1
            fl.start("r3")
            fl.wait_ready()
            gs.wait(lambda: "r3" in gs.ready, 10)
            g2, rep2 = run_mission(gs, positions3(rng.uniform(0, 10, (n, 2))), ids)
            assert rep2["decided"] == n and not rep2["conflicts"]
            assert all(d.participants == tuple(ids) for d in gs.done[g2.mission].values())
            # r0 restarts: the others re-plan without it, then with it again (same places, same goals).
            goal_before = gs.done[g2.mission]["r0"].goal_id
            fl.kill("r0")
            gs.wait(lambda: "r0" not in gs.ready, 10)
            fl.start("r0")
            fl.wait_ready()
        wait_until(lambda: states(fl, 0.3)["r0"].goal_id == goal_before, 10, "r0 to take its goal again")
        assert "(joined r0)" in fl.log("r0")


def test_a_station_that_missed_the_decisions_gets_them_from_the_agents(tmp_path):
    """A ground station that was not listening when the robots decided (here: started after the
    mission; at 50 peers a subscription missed some) asks the agents: each serves its decision as
    published, checked like any other; nothing for a mission it does not know."""
    positions = [[0, 0, 0], [3, 0, 0], [0, 3, 0]]
    with launch(tmp_path, positions, round_timeout=2.0, method="dhba") as fl:
        with fl.ground_station() as gs:
            gs.wait_ready()
            g, rep = run_mission(gs, positions3(np.array([[1.0, 1.0], [4.0, 1.0], [1.0, 4.0]])), fl.cfg.robot_ids)
            heard = {r: wire.encode(d) for r, d in gs.done[g.mission].items()}
        assert rep["decided"] == 3
        with fl.ground_station(listen=()) as late:
            late.wait_ready()
            assert not late.done[g.mission]
            assert late.query_done(g.mission) == {"r0", "r1", "r2"}
            assert {r: wire.encode(d) for r, d in late.done[g.mission].items()} == heard and late.invalid == 0
            assert late.query_done("m0-nothing") == set()
            rep_late = late.collect(g, {"r0", "r1", "r2"}, 0.0)  # what `fleet goals send` reports
        assert rep_late["decided"] == 3 and rep_late["assignment"] == rep["assignment"]
        with fl.ground_station(listen=()) as late:
            # Asked robot by robot; then, once one decision is in, the others still out are asked for
            # within seconds, not at the end of the wait (at 50 robots that end was a minute away).
            late.wait_ready()
            ids = ("r0", "r1", "r2")
            assert late.query_done(g.mission, {"r1"}) == {"r1"}
            t0 = time.monotonic()
            found = late.await_decisions(g.mission, lambda: sorted(set(ids) - set(late.done[g.mission])), 60.0)
            assert found == {"r0", "r2"} and time.monotonic() - t0 < 15
            assert {r: wire.encode(d) for r, d in late.done[g.mission].items()} == heard and late.invalid == 0


def test_agent_exits_cleanly_on_sigterm_and_footprint(tmp_path, model):
    with launch(tmp_path, [[0, 0, 0], [3, 0, 0]], model=model) as fl:
        pid = fl.procs["r0"].pid
        rss = int(next(line for line in open(f"/proc/{pid}/status") if line.startswith("VmRSS")).split()[1])
        # Issue 13's budget per agent: the daemon runs without the command line's imports (typer's
        # pydantic) and without scipy.optimize (fleet.lsap); either would take it past 80 MB.
        assert rss / 1024 < 80
        # Nor scipy.special (the decoder's sigmoid is numpy's): 0.2 s more start-up for every agent.
        maps = open(f"/proc/{pid}/maps").read()
        assert "/scipy/special/" not in maps and "/scipy/linalg/" not in maps
        codes = fl.stop()
    assert codes == {"r0": 0, "r1": 0}


def test_a_mission_whose_goal_set_never_came_is_sat_out(tmp_path, model):
    """Round messages of a mission whose goal set never came are kept briefly, then sat out."""
    with launch(tmp_path, [[0, 0, 0], [3, 0, 0]], model=model) as fl:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps(fl.cfg.endpoints()))
        seen = []
        with zenoh.open(conf) as s:
            sub = s.declare_subscriber(wire.prefix(fl.cfg.fleet) + "/mission/ghost/join/*",
                                       lambda smp: seen.append(str(smp.key_expr)))
            time.sleep(0.5)
            s.put(wire.join_key(fl.cfg.fleet, "ghost", "r1"),
                  wire.encode(wire.Join(fl.cfg.fleet, "ghost", "r1", (0.0, 0.0, 0.0), False)))
            wait_until(lambda: any(k.endswith("/r0") for k in seen), 5, "r0 to sit the ghost mission out")
            sub.undeclare()
        st = states(fl)
    assert st["r0"].status == "idle" and st["r0"].info["counters"]["dropped"].get("sat_out") == 1
    assert math.isfinite(st["r0"].time)


def test_goal_outside_the_geofence_is_refused_not_clamped(tmp_path, model):
    """The ground station refuses such goals in one line; a goal set that gets through anyway (here
    published around its check) is refused by the agents before any setpoint."""
    from fleet.errors import FleetError

    fence = {"min": [-10, -10, 0], "max": [10, 10, 20]}
    with launch(tmp_path, [[0, 0, 0], [3, 0, 0]], model=model, geofence=fence, round_timeout=2.0) as fl:
        outside = np.array([[50.0, 0, 5], [0, 60.0, 5]])
        with fl.ground_station() as gs:
            gs.wait_ready()
            with pytest.raises(FleetError, match=r"2 goal\(s\) outside the fleet geofence .*: g0, g1"):
                gs.publish_goals(goal_ids(2), outside)
            g = wire.GoalSet(fl.cfg.fleet, "mfence", time.time(), tuple(goal_ids(2)), outside)
            gs._put(wire.goals_key(fl.cfg.fleet), wire.encode(g))
            rep = gs.collect(g, set(fl.cfg.robot_ids), 20.0)
        assert rep["decided"] == 2
        st = states(fl)
        out = subprocess.run([sys.executable, "-m", "fleet.cli", "status", "--config", str(fl.config_path)],
                             capture_output=True, text=True, timeout=60)
    for r in ("r0", "r1"):
        assert st[r].status == "goal_refused", st[r]
        assert "outside the fleet geofence" in st[r].info["error"]
        assert st[r].info["autopilot"]["mode"] == "idle"  # no setpoint was sent
        assert "refused: goal" in fl.log(r)
    assert out.returncode == 0 and "r0: goal g" in out.stdout
    assert "outside the fleet geofence" in " ".join(out.stdout.split())  # rich wraps at 80 columns
