"""The refinement after the resolution (fleet.refine): settle what the resolution left between robots
that do not hear each other, then swap goals between neighbours. Batched, robot by robot, and in the
mission protocol on a simulated network: the three must agree, and each must do what it is for."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from fleet import wire
from fleet.instances import Instances, generate, generate_varied, hungarian
from fleet.methods import ROBOT_REGISTRY, get_method, robot_method
from fleet.methods.per_robot import MessageError, check_message, contexts, run_robots, shared_start
from fleet.metrics import assignment_cost, gap_percent
from fleet.mission import mission_seed
from fleet.netsim import SimulatedNetwork, instance_plan
from fleet.refine import (
    DEFAULT_REFINE_ROUNDS,
    NO_ROBOT,
    SettleRobot,
    SwapRobot,
    check_refine_rounds,
    parse_refine_rounds,
    settle,
    settle_budget,
    swap_rounds,
)
from fleet.resolve import resolve

NAMES = [n for n in ROBOT_REGISTRY if n != "dgnn-auction"]  # its per-robot form is slow; its resolution is shared


@functools.cache
def weights():
    from fleet.robot import Weights

    return Weights.load()


def robot_options(name):
    return {"weights": weights()} if name.startswith("dgnn") else {}


def budget_for(name):
    return {"dgnn": 1400, "dhba": 380}.get(name, 700)


def reach(adjacency: np.ndarray) -> np.ndarray:
    """Who can reach whom over any number of hops, bool [B, N, N]."""
    r = adjacency | np.eye(adjacency.shape[1], dtype=bool)
    for _ in range(adjacency.shape[1]):
        grown = (r.astype(np.int32) @ r.astype(np.int32)) > 0
        if (grown == r).all():
            break
        r = grown
    return r


def shared_goals(a: np.ndarray, adjacency: np.ndarray) -> int:
    """Ordered pairs of robots that can reach each other and hold the same goal."""
    same = (a[:, :, None] == a[:, None, :]) & (a[:, :, None] >= 0) & reach(adjacency)
    same[:, np.arange(a.shape[1]), np.arange(a.shape[1])] = False
    return int(same.sum())


@functools.cache
def sparse():
    """Teams whose one-hop resolution leaves conflicts (robots that do not hear each other)."""
    return generate_varied(12, 30, density=(0.15, 0.4), seed=31)[0]


def test_the_resolution_leaves_conflicts_that_settle_removes_within_each_component():
    inst = sparse()
    choice = get_method("dhba", msg_bytes=1400).assign(inst, 2, resolve_conflicts=False).assignment
    resolved = resolve(choice, inst.costs, inst.adjacency).assignment
    r = reach(inst.adjacency)

    def shared_in_component(a):
        return shared_goals(a, inst.adjacency)

    assert shared_in_component(resolved) > 0  # the test has something to settle
    settled = settle(resolved, inst.costs, inst.adjacency)
    assert shared_in_component(settled.assignment) == 0
    assert (settled.assignment >= 0).all()  # M = N: everyone still finds a goal
    assert (settled.exchanges > 0).all()
    # A robot that kept its goal through the resolution and is nobody's rival keeps it.
    same = (resolved[:, :, None] == resolved[:, None, :]) & r
    alone = same.sum(axis=2) == 1
    assert (settled.assignment[alone] == resolved[alone]).all()


def test_swaps_never_raise_the_total_and_cut_the_gap_at_fifty_robots():
    # The shipped DGNN-GA model at N = 50, D = 50 %: issue 8's E % target is <= 5 %.
    inst, _ = generate_varied(10, 50, density=0.5, seed=32)
    opt = hungarian(inst.costs)
    method = get_method("dgnn", msg_bytes=1400)
    plain = method.assign(inst, 5)
    refined = method.assign(inst, 5, refine_rounds=DEFAULT_REFINE_ROUNDS, msg_bytes=1400)
    settled = settle(plain.assignment, inst.costs, inst.adjacency).assignment
    assert (assignment_cost(inst.costs, refined.assignment) <= assignment_cost(inst.costs, settled) + 1e-9).all()
    before = gap_percent(inst.costs, plain.assignment, opt).mean()
    after = gap_percent(inst.costs, refined.assignment, opt).mean()
    assert before > 8.0, before  # what the refinement is for
    assert after <= 5.0, after
    assert (refined.conflicts == 0).all()
    assert (refined.exchanges > plain.exchanges).all()
    np.testing.assert_array_equal(refined.refine_exchanges + plain.exchanges, refined.exchanges)


def test_more_swap_rounds_are_never_worse_and_zero_is_off():
    inst = sparse()
    m = get_method("cbaa", msg_bytes=1400)
    base = m.assign(inst, 3)
    off = m.assign(inst, 3, refine_rounds=0)
    np.testing.assert_array_equal(off.assignment, base.assignment)
    assert off.refine_exchanges is None
    costs = [assignment_cost(inst.costs, m.assign(inst, 3, refine_rounds=r).assignment).sum() for r in (1, 2, 4, 8)]
    assert all(a >= b - 1e-6 for a, b in zip(costs, costs[1:], strict=False)), costs
    assert costs[0] > costs[-1]


def disconnected(inst: Instances) -> Instances:
    half = np.arange(inst.robots) < inst.robots // 2
    return Instances(inst.costs, inst.adjacency & (half[:, None] == half[None, :]), inst.robot_pos, inst.goal_pos,
                     inst.cost_family)


@functools.cache
def cases():
    return [generate_varied(3, 12, density=(0.15, 0.5), seed=33)[0],
            disconnected(generate(3, 10, density=0.8, seed=34)[0]),
            generate_varied(3, 10, goals=6, density=(0.15, 0.6), seed=35)[0]]  # fewer goals: holds


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("unlimited", [True, False])
def test_robots_apart_equal_the_batched_refinement(name, unlimited):
    cls = robot_method(name)
    rounds = weights().config.rounds if name == "dgnn" else 3
    msg_bytes = None if unlimited else budget_for(name)
    changed = 0
    for inst in cases():
        batched_method = get_method(name, msg_bytes=msg_bytes)
        batched = batched_method.assign(inst, rounds, seed=5, refine_rounds=3, msg_bytes=msg_bytes)
        start = shared_start(cls, inst.batch, inst.robots, inst.goals, 5)
        robots = run_robots(cls, inst.costs, inst.adjacency, rounds, start=start, msg_bytes=msg_bytes,
                            refine_rounds=3, **robot_options(name))
        np.testing.assert_array_equal(robots.assignment, batched.assignment)
        np.testing.assert_array_equal(robots.refine_exchanges, batched.refine_exchanges)
        np.testing.assert_array_equal(robots.exchanges, batched.exchanges)
        changed += int((batched.assignment != batched_method.assign(inst, rounds, seed=5).assignment).sum())
    assert changed > 0  # the refinement did something on these cases: the equality compares it


def test_a_swap_row_that_does_not_fit_the_budget_is_cut_robots_apart_as_batched():
    from fleet.refine import settle_bytes

    inst = generate_varied(3, 16, goals=40, density=0.6, seed=36)[0]
    budget = settle_bytes(40) + 4  # the settle table fits, a whole swap row (40 x 8 B) does not
    cls = robot_method("cbaa")
    batched = get_method("cbaa", msg_bytes=budget).assign(inst, 3, refine_rounds=3, msg_bytes=budget)
    robots = run_robots(cls, inst.costs, inst.adjacency, 3, msg_bytes=budget, refine_rounds=3)
    np.testing.assert_array_equal(robots.assignment, batched.assignment)
    np.testing.assert_array_equal(robots.refine_exchanges, batched.refine_exchanges)
    assert (batched.refine_exchanges > 2 * 3).all()  # the settle phase ran
    ctx = contexts(inst.adjacency[0], 40, 3, msg_bytes=budget)[0]
    assert 0 < SwapRobot(ctx, inst.costs[0, 0], 0).outgoing()["row"].size < 40


def test_a_settle_table_that_does_not_fit_is_sent_in_parts_and_settles_as_the_whole_one():
    from fleet.methods._common import message_bytes
    from fleet.methods.per_robot import run_exchanges
    from fleet.refine import phase_contexts, settle_bytes, settle_capacity

    assert settle_capacity(50, 1400) is None and settle_capacity(220, None) is None
    assert settle_capacity(220, 1400) == 146 and settle_budget(50, 220, 1400) > 0
    assert settle_budget(50, 220, 231) == 0 and settle_budget(50, 220, None) > 0  # not one claim fits: skipped
    # 40 robots, 40 goals, room for 10 claims a message: robots apart = batched, each message fits.
    inst = generate_varied(3, 40, density=(0.15, 0.3), seed=37)[0]
    budget = 230 + 8 * 10
    assert settle_capacity(40, budget) == 10
    resolved = resolve(get_method("cbaa").assign(inst, 3, resolve_conflicts=False).assignment, inst.costs,
                       inst.adjacency).assignment
    cut = settle(resolved, inst.costs, inst.adjacency, budget)
    whole = settle(resolved, inst.costs, inst.adjacency)
    assert (cut.exchanges > whole.exchanges).any()  # the claims learnt at once wait for room: the cut is used
    for bi in range(inst.batch):
        ctxs = contexts(inst.adjacency[bi], 40, 3, msg_bytes=budget)
        robots = [SettleRobot(phase_contexts(c, 1)[0], inst.costs[bi, i], int(resolved[bi, i]))
                  for i, c in enumerate(ctxs)]
        sizes = []
        for r in robots:
            r.outgoing = (lambda f=r.outgoing, sizes=sizes: sizes.append(message_bytes(f())) or f())
        run_exchanges(robots)
        assert [r.decision() for r in robots] == cut.assignment[bi].tolist()
        assert max(r.exchanges_used() for r in robots) == cut.exchanges[bi]
        assert 0 < max(sizes) <= budget < settle_bytes(40)
    # Every claim learnt is sent on, so the fixed point is the whole table's: no two robots that can
    # reach each other share a goal (after the resolution alone, robots do).
    assert shared_goals(resolved, inst.adjacency) >= 4 and shared_goals(cut.assignment, inst.adjacency) == 0


def test_every_refinement_message_fits_the_budget():
    from fleet.methods._common import message_bytes

    costs = np.random.default_rng(38).uniform(0, 2500, 200)  # one robot's row: 200 goals
    ctx = contexts(np.ones((20, 20), dtype=bool), 200, 3, msg_bytes=1400)[0]
    settle_robot = SettleRobot(ctx, costs, 7)
    swap = SwapRobot(ctx, costs, 7)
    assert message_bytes(settle_robot.outgoing()) <= 1400
    assert message_bytes(swap.outgoing()) <= 1400
    assert swap.outgoing()["row"].size < 200  # the whole row (1,600 B) was cut to fit


def test_a_group_reply_that_does_not_fit_the_budget_moves_fewer_robots_apart_as_batched():
    from fleet.methods._common import message_bytes
    from fleet.methods.lh import move_capacity
    from fleet.methods.per_robot import run_exchanges
    from fleet.refine import refine, swap_base

    n = 60
    rng = np.random.default_rng(39)
    costs = rng.uniform(0, 100, (n, n))
    start = rng.permutation(n)  # far from optimal: one group of all 60 would move nearly everyone
    full = np.ones((n, n), dtype=bool)
    budget = swap_base() + 8 * 20
    assert move_capacity(budget, swap_base()) == 20
    def run(msg_bytes):
        robots = [SwapRobot(c, costs[i], int(start[i]))
                  for i, c in enumerate(contexts(full, n, 2, msg_bytes=msg_bytes))]
        sent = []
        for r in robots:
            r.outgoing = functools.partial(lambda f: sent.append(f()) or sent[-1], r.outgoing)
        run_exchanges(robots)
        return np.array([r.decision() for r in robots]), sent

    assert max(msg["members"].size for msg in run(None)[1]) > 40  # what the budget cuts
    apart, sent = run(budget)
    assert max(message_bytes(msg) for msg in sent) <= budget
    assert 10 < max(msg["members"].size for msg in sent) <= 20  # cut to whole cycles, not dropped
    batched, _ = refine(start[None], costs[None], full[None], 2, msg_bytes=budget)
    np.testing.assert_array_equal(apart, batched[0])
    assert sorted(apart.tolist()) == list(range(n))
    assert costs[np.arange(n), apart].sum() < costs[np.arange(n), start].sum()


def test_group_rounds_undo_the_chains_that_pair_swaps_cannot():
    from fleet.methods import dcapt
    from fleet.refine import refine, swap_base

    # Three robots that hear each other, each on a goal that suits the next: only a rotation helps.
    costs = np.array([[[1.0, 0, 5], [5, 1, 0], [0, 5, 1]]])
    full = ~np.eye(3, dtype=bool)[None]
    start = np.array([[0, 1, 2]])
    assert dcapt.improve_round(start, costs, full, 0).tolist() == [[0, 1, 2]]  # no pair swap helps
    assert refine(start, costs, full, 1)[0].tolist() == [[1, 2, 0]]  # one group of the three rotates
    # 100 robots, D = 50 %: the refinement the fleet runs ends near the optimum, where as many
    # exchanges of pair swaps alone stop at chains of displacements.
    inst = generate_varied(4, 100, density=0.5, seed=41)[0]
    opt = hungarian(inst.costs)
    method = get_method("cbaa", msg_bytes=1400)
    plain = method.assign(inst, 3, refine_rounds=0).assignment
    refined = method.assign(inst, 3, refine_rounds=DEFAULT_REFINE_ROUNDS, msg_bytes=1400).assignment
    pairs = settle(plain, inst.costs, inst.adjacency, 1400).assignment
    for r in range(swap_rounds(DEFAULT_REFINE_ROUNDS, inst.robots)):
        pairs = dcapt.budgeted_round(1400, inst.goals, swap_base())(pairs, inst.costs, inst.adjacency, r)
    assert gap_percent(inst.costs, pairs, opt).mean() > 4.0  # what the group rounds are for
    assert gap_percent(inst.costs, refined, opt).mean() < 1.5


def test_robots_that_sit_a_rounds_groups_out_swap_in_pairs():
    from fleet.methods import lh
    from fleet.refine import swap_round

    inst = generate_varied(6, 40, density=0.2, seed=40)[0]  # sparse: many robots have no leader near
    a = settle(get_method("cbaa", msg_bytes=1400).assign(inst, 3).assignment, inst.costs, inst.adjacency).assignment
    moved_out = 0
    for r in range(4):
        out = lh.leaders(inst.adjacency, r) < 0
        new = swap_round(a, inst.costs, inst.adjacency, r, 1400)
        assert out.mean() > 0.1
        moved_out += int((new != a)[out].sum())
        assert (assignment_cost(inst.costs, new) <= assignment_cost(inst.costs, a) + 1e-9).all()
        np.testing.assert_array_equal(np.sort(new, axis=1), np.sort(a, axis=1))  # held goals traded, none new
        a = new
    assert moved_out > 0


def test_settle_and_swap_messages_are_checked():
    ctx = contexts(np.ones((4, 4), dtype=bool), 5, 3)[0]
    robot = SettleRobot(ctx, np.arange(5.0), 2)
    good = robot.outgoing()
    assert int(good["robot"][2]) == 0 and np.isinf(good["cost"][0]) and good["robot"][0] == NO_ROBOT
    check_message(SettleRobot, good, 4, 5)
    robot.check(good)
    bad = [{**good, "robot": np.full(5, 9, dtype="<u2")},  # a robot not in the mission
           {**good, "cost": np.zeros(5, dtype="<f4")},  # a claim by nobody that costs something
           {**good, "cost": good["cost"][:3], "robot": good["robot"][:3]}]  # too short
    for msg in bad:
        with pytest.raises(MessageError):
            robot.check(msg)
    with pytest.raises(MessageError):
        check_message(SettleRobot, {**good, "robot": good["robot"].astype("<i4")}, 4, 5)
    # A table in parts: a goal, a cost and a robot per claim.
    part = {"goals": np.array([2, 4], dtype="<u2"), "cost": np.array([1.0, 3.0], dtype="<f4"),
            "robot": np.array([0, 1], dtype="<u2")}
    robot.check(part)
    for msg in ({**part, "goals": np.array([2, 5], dtype="<u2")},  # no goal 5 of 5
                {**part, "goals": np.array([2, 2], dtype="<u2")},  # a goal twice
                {**part, "goals": np.array([2], dtype="<u2")}):  # one goal for two claims
        with pytest.raises(MessageError):
            robot.check(msg)
    swap = SwapRobot(dataclass_graph(ctx), np.arange(5.0), 1)
    msg = swap.outgoing()
    swap.check(msg)
    with pytest.raises(MessageError):
        swap.check({**msg, "cost": float("inf")})


def dataclass_graph(ctx):
    import dataclasses

    return dataclasses.replace(ctx, graph=np.ones((4, 4), dtype=bool))


def test_refinement_exchanges_travel_on_the_wire():
    for phase, method in (("settle", "settle"), ("swap", "swap")):
        msg = wire.Exchange("f", "m1", "r0", phase, 3, method, {"goal": 1, "cost": 2.5}, final=True)
        key = wire.message_key(msg)
        assert wire.peek_key(key) == (phase, "m1", 3, "r0")
        back = wire.decode(key, wire.encode(msg))
        assert back.phase == phase and back.fields == {"goal": 1, "cost": 2.5} and back.final
        assert wire.parse_key(wire.message_key(msg, to="r1")).to == "r1"


@pytest.mark.parametrize("method", ["dhba", "dgnn"])
def test_the_mission_protocol_refines_as_the_robots_apart(method):
    inst = generate_varied(3, 14, density=(0.15, 0.45), seed=46)[0]  # the refinement changes two of three
    cls = robot_method(method)
    rounds = weights().config.rounds if method == "dgnn" else 3
    refined_somewhere = False
    for b in range(inst.batch):
        plan = instance_plan(inst, b, method, rounds, options={"weights": weights()}, msg_bytes=1400,
                             refine_rounds=3)
        net = SimulatedNetwork(inst, b, plan).run()
        start = shared_start(cls, 1, inst.robots, inst.goals, mission_seed("m1"))
        ref = run_robots(cls, inst.costs[b:b + 1], inst.adjacency[b:b + 1], rounds, start=start, msg_bytes=1400,
                         refine_rounds=3, **robot_options(method))
        plain = run_robots(cls, inst.costs[b:b + 1], inst.adjacency[b:b + 1], rounds, start=start, msg_bytes=1400,
                           **robot_options(method))
        assert net.assignment().tolist() == ref.assignment[0].tolist()
        assert max(d.exchanges for d in net.decided.values()) == ref.exchanges[0]
        assert not [n for n in net.notes if n.level == "warning"]
        assert all(d.timings["refine_exchanges"] > 0 for d in net.decided.values())
        refined_somewhere |= (ref.assignment != plain.assignment).any()
    assert refined_somewhere


def test_the_mission_protocol_sends_a_cut_settle_table_over_the_wire_as_the_robots_apart():
    from fleet.refine import settle_capacity

    inst = generate_varied(2, 24, density=(0.15, 0.45), seed=46)[0]
    budget = 340  # room for 13 claims of the 24 goals' table
    assert settle_capacity(24, budget) == 13
    cls = robot_method("dcapt")
    for b in range(inst.batch):
        plan = instance_plan(inst, b, "dcapt", 3, msg_bytes=budget, refine_rounds="auto")
        net = SimulatedNetwork(inst, b, plan).run()
        start = shared_start(cls, 1, inst.robots, inst.goals, mission_seed("m1"))
        ref = run_robots(cls, inst.costs[b:b + 1], inst.adjacency[b:b + 1], 3, start=start, msg_bytes=budget,
                         refine_rounds="auto")
        assert net.assignment().tolist() == ref.assignment[0].tolist()
        assert max(d.exchanges for d in net.decided.values()) == ref.exchanges[0]
        assert not [n for n in net.notes if n.level == "warning"]


def test_a_lossy_network_refines_with_repeats_and_ends_without_conflicts():
    inst = cases()[0]
    for b in range(inst.batch):
        plan = instance_plan(inst, b, "dhba", 3, msg_bytes=1400, refine_rounds=3, round_timeout=0.6)
        lossless = SimulatedNetwork(inst, b, plan).run().assignment()
        net = SimulatedNetwork(inst, b, plan, loss=0.1, seed=b).run()
        assert sum(p.resent for p in net.protocols.values()) > 0
        a = net.assignment()
        r = reach(inst.adjacency[b:b + 1])[0]
        same = (a[:, None] == a[None, :]) & (a[:, None] >= 0) & r & ~np.eye(inst.robots, dtype=bool)
        assert not same.any(), a
        assert assignment_cost(inst.costs[b:b + 1], a[None])[0] <= 1.05 * assignment_cost(
            inst.costs[b:b + 1], lossless[None])[0]


def test_a_refining_fleet_refuses_a_robot_that_does_not():
    """A settle message to a fleet that does not refine is a counted invalid message, not a crash."""
    inst = cases()[0]
    plan = instance_plan(inst, 0, "dhba", 3)  # refine_rounds 0
    net = SimulatedNetwork(inst, 0, plan)
    p = net.protocols["r1"]
    fields = SettleRobot(contexts(inst.adjacency[0], inst.goals, 3)[0], inst.costs[0, 0], 0).outgoing()
    p.receive(wire.decode(*_encoded(wire.Exchange("t", "m1", "r0", "settle", 0, "settle", fields))), 0.0)
    assert p.invalid["phase"] == 1


def _encoded(msg):
    return wire.message_key(msg), wire.encode(msg)


def test_the_refinement_rounds_are_checked():
    assert check_refine_rounds(0) == 0 and check_refine_rounds(4) == 4 and check_refine_rounds("auto") == "auto"
    for bad in (-1, 65, 1.5, True, "4", "Auto", None):
        with pytest.raises(ValueError, match="refine must be"):
            check_refine_rounds(bad)
    assert parse_refine_rounds(" 12 ") == 12 and parse_refine_rounds("auto") == "auto"
    for bad in ("-2", "65", "x", "1.5", ""):
        with pytest.raises(ValueError, match="refine must be"):
            parse_refine_rounds(bad)


def test_auto_refinement_rounds_grow_with_the_team():
    assert DEFAULT_REFINE_ROUNDS == "auto"
    assert [swap_rounds("auto", n) for n in (2, 10, 48, 49, 54, 100, 150, 200, 384, 1000)] == [
        8, 8, 8, 9, 9, 17, 25, 34, 64, 64]
    assert swap_rounds(3, 200) == 3 and swap_rounds(0, 200) == 0  # a number is kept as given
    # 150 robots on a sparse graph: 8 rounds stop at chains that the rounds "auto" gives (25) undo.
    inst = generate(1, 150, density=(0.15, 0.25), seed=45)[0]
    opt = hungarian(inst.costs)
    method = get_method("cbaa", msg_bytes=1400)
    gap = {r: float(gap_percent(inst.costs, method.assign(inst, 3, refine_rounds=r, msg_bytes=1400).assignment,
                                opt).mean()) for r in (8, "auto")}
    assert gap["auto"] < 0.5 * gap[8], gap
    auto = method.assign(inst, 3, refine_rounds="auto", msg_bytes=1400)
    fixed = method.assign(inst, 3, refine_rounds=25, msg_bytes=1400)
    np.testing.assert_array_equal(auto.assignment, fixed.assignment)
    np.testing.assert_array_equal(auto.refine_exchanges, fixed.refine_exchanges)


def test_robots_apart_run_the_auto_rounds_of_their_team_size():
    """Each robot takes its mission's team size from its context: 54 robots run 9 rounds, as batched."""
    inst = generate(1, 54, density=0.3, seed=45)[0]
    batched = get_method("dcapt", msg_bytes=700).assign(inst, 3, seed=5, refine_rounds="auto", msg_bytes=700)
    start = shared_start(robot_method("dcapt"), 1, 54, 54, 5)
    robots = run_robots(robot_method("dcapt"), inst.costs, inst.adjacency, 3, start=start, msg_bytes=700,
                        refine_rounds="auto")
    np.testing.assert_array_equal(robots.assignment, batched.assignment)
    np.testing.assert_array_equal(robots.refine_exchanges, batched.refine_exchanges)
    settled = settle(batched.choice.assignment, inst.costs, inst.adjacency, 700)
    assert batched.refine_exchanges.tolist() == (settled.exchanges + 2 * 9).tolist()


def test_the_fleet_config_sets_the_refinement():
    from agent import config as fleet_config
    from agent.daemon import plan_from_config

    base = {"fleet": "f", "robots": ["r0", "r1"], "method": "dhba"}
    assert plan_from_config(fleet_config.from_dict(base)).refine_rounds == DEFAULT_REFINE_ROUNDS
    assert plan_from_config(fleet_config.from_dict({**base, "refine": 0})).refine_rounds == 0
    assert plan_from_config(fleet_config.from_dict({**base, "refine": 0})).last_phase() == "resolve"
    assert plan_from_config(fleet_config.from_dict(base)).last_phase() == "swap"
    for bad in (-1, 100, "yes", True, 2.5):
        with pytest.raises(fleet_config.ConfigError, match="refine must be"):
            fleet_config.from_dict({**base, "refine": bad})


def test_fleet_assign_refines_by_default_and_says_so(tmp_path):
    import json

    from typer.testing import CliRunner

    from fleet.cli import app

    inst, _ = generate_varied(6, 40, density=0.3, seed=39)
    path = tmp_path / "inst.npz"
    inst.save(path)
    runner = CliRunner()
    out = {}
    for name, args in (("default", []), ("off", ["--refine", "0"])):
        res = runner.invoke(app, ["assign", "-m", "cbaa", "--in", str(path), "--out", str(tmp_path / f"{name}.npz"),
                                  "--json", *args])
        assert res.exit_code == 0, res.output
        out[name] = json.loads(res.output)
    assert out["default"]["refine"] == DEFAULT_REFINE_ROUNDS and out["off"]["refine"] == 0
    assert out["default"]["swap_rounds"] == 8 and out["off"]["swap_rounds"] == 0  # 40 robots: auto is 8
    assert out["default"]["gap_percent_mean"] < 0.5 * out["off"]["gap_percent_mean"]
    assert "refine_exchanges" in np.load(tmp_path / "default.npz").files
    assert "refine_exchanges" not in np.load(tmp_path / "off.npz").files
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "fleet.cli", "assign", "-m", "cbaa", "--in", str(path), "--out",
                          str(tmp_path / "a.npz"), "--refine", "-2"], capture_output=True, text=True, timeout=120)
    assert res.returncode != 0 and "refine must be" in res.stderr and "Traceback" not in res.stderr


def test_fleet_sim_flies_the_refined_start_when_asked():
    from fleet import sim

    inst, comm_range = generate(8, 20, density=0.3, seed=40)
    plain, _ = sim.run_method(inst, comm_range, "cbaa", 5, seed=0, msg_bytes=1400)
    refined, info = sim.run_method(inst, comm_range, "cbaa", 5, seed=0, msg_bytes=1400, refine_rounds=4)
    assert refined.gap.mean() < 0.5 * plain.gap.mean()  # paths driven, not the static stand-in
    assert refined.start_conflicts.mean() <= plain.start_conflicts.mean()
