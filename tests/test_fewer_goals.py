"""Fewer goals than robots (issue 11, item 13): the robots left over hold (goal -1).

Every method pads the costs with hold columns (fleet.methods.per_robot.pad_holds), batched and
robot by robot alike; the optimum is the rectangular one; the metrics, `fleet assign`, `fleet
generate` and the ground station take M < N. Batched == per-robot for M < N is also in
tests/test_per_robot.py (its cases include M < N) and tests/test_auction.py.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from fleet.instances import Instances, generate, generate_varied, hungarian, load, one_hot
from fleet.methods import REGISTRY, get_method, method_names, robot_method
from fleet.methods.per_robot import (
    HOLD_COST,
    contexts,
    pad_holds,
    padded_context,
    run_robots,
    shared_start,
    unpad,
)
from fleet.metrics import assignment_cost, f1_score, gap_percent

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
# Methods that reach the optimum on a complete graph with these rounds (the auction within its ε).
EXACT = {"hungarian": 0, "dhba": 1, "lh": 1, "auction": 3000, "dgnn-auction": 3000}


def rounds_for(name: str) -> int:
    return EXACT.get(name, 5)  # dgnn: the shipped model's L = 5


def rectangular_cost(costs: np.ndarray) -> np.ndarray:
    out = []
    for c in costs:
        r, k = linear_sum_assignment(c)
        out.append(c[r, k].sum())
    return np.array(out)


# ---------------------------------------------------------------------------- the padding


def test_pad_holds_and_unpad_contract():
    row = np.array([3.0, 1.0, 2.0])
    padded = pad_holds(row, 5)
    np.testing.assert_array_equal(padded, [3.0, 1.0, 2.0, HOLD_COST, HOLD_COST])
    assert np.float32(HOLD_COST) == HOLD_COST  # exact in float32 messages
    np.testing.assert_array_equal(pad_holds(row, 3), row)  # M >= N: as it is
    np.testing.assert_array_equal(pad_holds(row, 2), row)
    batch = pad_holds(np.ones((2, 4, 3)), 4)
    assert batch.shape == (2, 4, 4) and (batch[..., 3] == HOLD_COST).all()
    # A robot padding its own row gets the batch's row, bit for bit.
    costs = np.random.default_rng(0).uniform(0, 50, size=(1, 6, 2))
    np.testing.assert_array_equal(pad_holds(costs, 6)[0, 4], pad_holds(costs[0, 4], 6))
    assert unpad(4, 3) == -1 and unpad(2, 3) == 2 and unpad(-1, 3) == -1
    np.testing.assert_array_equal(unpad(np.array([[0, 3, 4, -1, 2]]), 3), [[0, -1, -1, -1, 2]])


def test_a_robot_takes_its_goals_costs_and_pads_them_itself():
    inst, _ = generate(1, 6, goals=2, density=1.0, seed=1)
    ctx = contexts(inst.adjacency[0], inst.goals, 3)[2]
    assert (ctx.goals, ctx.holds) == (6, 4)
    assert padded_context(ctx) is ctx
    cls = robot_method("cbaa")
    a, b = cls(ctx, inst.costs[0, 2]), cls(ctx, pad_holds(inst.costs[0, 2], 6))
    np.testing.assert_array_equal(a.costs, b.costs)
    with pytest.raises(ValueError, match="2 finite"):
        cls(ctx, inst.costs[0, 2, :1])


def test_the_padded_optimum_is_the_rectangular_optimum_whatever_the_constant():
    rng = np.random.default_rng(3)
    costs = rng.uniform(0, 100, size=(20, 7, 3))
    best = rectangular_cost(costs)
    for hold in (0.0, 1.0, 1e4, HOLD_COST):
        padded = np.concatenate([costs, np.full((20, 7, 4), hold)], axis=2)
        assign = hungarian(padded)
        served = np.where(assign < 3, np.take_along_axis(costs, np.minimum(assign, 2)[..., None], 2)[..., 0], 0)
        np.testing.assert_allclose(served.sum(axis=1), best)
    # fleet.instances.hungarian is the rectangular optimum itself: -1 for the robots that hold.
    opt = hungarian(costs)
    assert ((opt == -1).sum(axis=1) == 4).all()
    np.testing.assert_allclose(assignment_cost(costs, opt), best)


# ---------------------------------------------------------------------------- every method


@pytest.fixture(scope="module")
def shapes():
    """(N, M) fewer, as many and more goals than robots, a complete and a sparse graph each."""
    out = {}
    for n, m in ((8, 3), (7, 7), (5, 8), (9, 1)):
        out[(n, m, "complete")] = generate(3, n, goals=m, density=1.0, seed=10 * n + m)[0]
        out[(n, m, "sparse")] = generate_varied(3, n, goals=m, density=(0.2, 0.5), seed=10 * n + m)[0]
    return out


@pytest.mark.parametrize("name", method_names())
def test_every_method_runs_for_fewer_as_many_and_more_goals(name, shapes):
    for (n, m, graph), inst in shapes.items():
        res = get_method(name).assign(inst, rounds_for(name), seed=2)
        a = res.assignment
        assert a.shape == (3, n) and ((a >= -1) & (a < m)).all(), (name, n, m, graph)
        assert ((res.choice.assignment >= -1) & (res.choice.assignment < m)).all()
        for b in range(3):
            taken = a[b][a[b] >= 0]
            assert (len(taken) == len(set(taken.tolist()))) == (res.conflicts[b] == 0)  # holding is no conflict
        if graph == "complete" and res.conflict_free.all():
            # Every goal it can serve is served, the others hold.
            assert ((a >= 0).sum(axis=1) == min(n, m)).all(), (name, n, m)
        if res.choice.scores is not None:
            assert res.choice.scores.shape == (3, n, m)


@pytest.mark.parametrize("name", sorted(EXACT))
def test_exact_methods_reach_the_rectangular_optimum_and_hold_the_right_robots(name, shapes):
    for (n, m, graph), inst in shapes.items():
        if graph != "complete" or (name == "lh" and m > n):  # LH trades held goals only: M > N leaves some out
            continue
        res = get_method(name).assign(inst, rounds_for(name), seed=2)
        opt = hungarian(inst.costs)
        got, best = assignment_cost(inst.costs, res.assignment), assignment_cost(inst.costs, opt)
        if "auction" in name:
            assert res.choice.converged.all() and (got <= best * 1.01 + 1e-9).all(), (name, n, m)
        else:
            np.testing.assert_allclose(got, best, err_msg=f"{name} N={n} M={m}")
            # A robot holds exactly where the optimum leaves it holding: F1 counts that as right.
            np.testing.assert_array_equal(res.assignment < 0, opt < 0)
            assert f1_score(one_hot(res.assignment, m), one_hot(opt, m)) == 1.0


def test_greedy_methods_take_real_goals_before_holding():
    # Everyone in range: CBAA and the resolution give every goal to someone before anyone holds.
    inst, _ = generate(5, 9, goals=4, density=1.0, seed=5)
    for name in ("cbaa", "random"):
        res = get_method(name).assign(inst, 9, seed=1)
        assert res.conflict_free.all() and ((res.assignment >= 0).sum(axis=1) == 4).all(), name


def test_dgnn_auction_warm_start_with_fewer_goals_equals_the_robots_apart():
    from fleet.robot import Weights

    inst, _ = generate(2, 7, goals=4, density=(0.4, 1.0), seed=6)
    res = get_method("dgnn-auction").assign(inst, 400)
    rr = run_robots(robot_method("dgnn-auction"), inst.costs, inst.adjacency, 400, weights=Weights.load())
    assert (res.method_exchanges > 5).all()  # the warm start ran (padded: a square problem)
    np.testing.assert_array_equal(rr.choice, res.choice.assignment)
    np.testing.assert_array_equal(rr.assignment, res.assignment)
    np.testing.assert_array_equal(rr.exchanges, res.exchanges)


def test_cbaa_ties_go_to_the_lower_robot_id_robot_by_robot_too():
    # Equal bids (the hold columns, or integer costs) were broken as if every robot were robot 0.
    rng = np.random.default_rng(1)
    costs = rng.integers(0, 3, size=(6, 7, 7)).astype(float)
    inst = Instances(costs, generate(6, 7, density=0.5, seed=2)[0].adjacency)
    for rounds in (2, 6):
        res = get_method("cbaa").assign(inst, rounds)
        rr = run_robots(robot_method("cbaa"), inst.costs, inst.adjacency, rounds)
        np.testing.assert_array_equal(rr.choice, res.choice.assignment)
        np.testing.assert_array_equal(rr.assignment, res.assignment)


def test_lh_and_dcapt_start_on_the_padded_columns():
    cls = robot_method("lh")
    start = shared_start(cls, 2, 6, 2, seed=4)
    assert start.shape == (2, 6) and all(sorted(s) == list(range(6)) for s in start.tolist())
    inst, _ = generate(2, 6, goals=2, density=1.0, seed=4)
    batched = get_method("lh").assign(inst, 0, seed=4, resolve_conflicts=False)
    np.testing.assert_array_equal(batched.choice.assignment, unpad(start, 2))


# ---------------------------------------------------------------------------- DGNN-GA's exchange 0 in the join


def test_dgnn_exchange_0_rides_on_the_join_only_when_no_hold_is_kept():
    from fleet.robot import Weights

    weights = Weights.load()
    cls = robot_method("dgnn")
    k = weights.config.edges_per_robot
    for m, expect in ((k + 2, True), (k - 3, False)):
        inst, _ = generate(1, k + 5, goals=m, density=1.0, seed=m)
        row = inst.costs[0, 0]
        assert cls.early_message_ignores_holds(row, weights=weights) is expect
        # Before the barrier: the goals' costs alone (M goals, N unknown); after it: padded to N.
        early = cls(contexts(np.ones((1, 1), dtype=bool), m, 5)[0], row, weights=weights).outgoing()
        late = cls(contexts(inst.adjacency[0], m, 5)[0], row, weights=weights).outgoing()
        same = all(np.array_equal(early[f], late[f]) for f in early)
        assert same is expect
    far = np.full(k + 2, 2 * HOLD_COST)  # every goal dearer than holding: holds would be kept
    assert not cls.early_message_ignores_holds(far, weights=weights)
    assert not robot_method("dhba").early_message_ignores_holds(far)


# ---------------------------------------------------------------------------- metrics


def test_metrics_count_holding_right():
    costs = np.array([[[1.0, 9.0], [2.0, 1.0], [5.0, 5.0]]])  # 3 robots, 2 goals
    opt = hungarian(costs)
    np.testing.assert_array_equal(opt, [[0, 1, -1]])
    label = one_hot(opt, 2)
    assert f1_score(one_hot(np.array([[0, 1, -1]]), 2), label) == 1.0  # robot 2 holds, as it should
    assert f1_score(one_hot(np.array([[-1, 1, 0]]), 2), label) == pytest.approx(0.5)
    assert gap_percent(costs, np.array([[0, 1, -1]]), opt)[0] == 0.0
    # Robot 2 serves goal 0 instead of robot 0: 5 + 1 against 1 + 1.
    assert gap_percent(costs, np.array([[-1, 1, 0]]), opt)[0] == pytest.approx(200.0)
    # A goal left unserved while robots hold is taken on the way, never a cheap sum: E % >= 0.
    assert gap_percent(costs, np.array([[-1, 1, -1]]), opt)[0] >= 0.0
    assert gap_percent(costs, np.array([[1, 1, -1]]), opt)[0] >= 0.0


def test_information_limit_and_evaluation_with_fewer_goals():
    from fleet.evaluate import TestSet, evaluate_choices, information_limit

    inst, _ = generate(4, 8, goals=3, density=1.0, seed=9)
    limit = information_limit(inst, 1)  # a complete graph: everyone knows everything
    np.testing.assert_array_equal(limit, hungarian(inst.costs))
    ts = TestSet(8, (0.9, 1.0), inst, hungarian(inst.costs))
    cell = evaluate_choices("x", ts, limit, None, limit, 1)
    assert cell.f1 == 1.0 and cell.gap_percent == 0.0 and cell.conflict_free == 1.0
    assert cell.limit_gap_percent == 0.0


# ---------------------------------------------------------------------------- the command line


def test_fleet_generate_and_assign_take_fewer_goals_than_robots(tmp_path):
    from typer.testing import CliRunner

    from fleet.cli import app

    runner = CliRunner()
    path = tmp_path / "few.npz"
    run = runner.invoke(app, ["generate", "--out", str(path), "--robots", "6", "--goals", "2", "--count", "3"])
    assert run.exit_code == 0, run.output
    inst = load(path)
    assert (inst.robots, inst.goals) == (6, 2)
    for method in REGISTRY:
        rounds = "3000" if "auction" in method else "5"
        out = tmp_path / f"{method}.npz"
        run = runner.invoke(app, ["assign", "-m", method, "-L", rounds, "--in", str(path), "--out", str(out),
                                  "--json"])
        assert run.exit_code == 0, (method, run.output)
        summary = json.loads(run.output.strip().splitlines()[-1])
        assert summary["robots"] == 6 and summary["goals"] == 2 and summary["gap_percent_mean"] >= 0
        with np.load(out) as arrays:
            a = arrays["assignment"]
        assert a.shape == (3, 6) and ((a >= -1) & (a < 2)).all()
        assert summary["holding"] == [np.flatnonzero(row < 0).tolist() for row in a]
        if method == "hungarian":
            np.testing.assert_array_equal(a, hungarian(inst.costs))
            assert summary["gap_percent_mean"] == 0.0
            text = runner.invoke(app, ["assign", "-m", method, "--in", str(path), "--out", str(out)])
            assert "robots that hold (no goal; 2 goals for 6 robots): instance 0: " in text.output
    bad = runner.invoke(app, ["generate", "--out", str(tmp_path / "none.npz"), "--robots", "4", "--goals", "0"])
    assert bad.exit_code != 0 and "at least 1 goal" in str(bad.exception)


# ---------------------------------------------------------------------------- the ground station


def test_ground_station_takes_fewer_goals_and_reports_who_holds(tmp_path):
    import subprocess
    import sys

    from agent.config import load as load_config
    from fleet import wire
    from groundstation.station import check_enough_goals, flown_gap, report

    check_enough_goals(2, 5)  # no longer refused
    with pytest.raises(Exception, match="no goals"):
        check_enough_goals(0, 5)
    few = tmp_path / "few.csv"
    few.write_text("id,x,y\na,1,2\nb,5,5\n")
    out = subprocess.run([sys.executable, "-m", "fleet.cli", "goals", "send", str(few), "--config",
                          str(CONFIGS / "fleet.yaml"), "--dry-run"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "2 valid goals" in out.stdout, out.stderr

    cfg = load_config(CONFIGS / "fleet.yaml")
    robots = cfg.robot_ids[:4]
    goals = wire.GoalSet(cfg.fleet, "m1", 0.0, ("a", "b"), np.array([[0.0, 0, 5], [10, 0, 5]]))
    where = {robots[0]: (0.0, 1.0, 0.0), robots[1]: (9.0, 0.0, 0.0), robots[2]: (30.0, 30.0, 0.0),
             robots[3]: (-20.0, 5.0, 0.0)}
    decided = {robots[0]: 0, robots[1]: 1, robots[2]: -1, robots[3]: -1}

    def done(r, g):
        cost = float("inf") if g < 0 else float(sum((goals.positions[g, :2] - np.array(where[r][:2])) ** 2))
        return wire.Done(cfg.fleet, "m1", r, g, None if g < 0 else goals.ids[g], cost, g, where[r],
                         np.zeros(0, dtype=np.float32), tuple(robots), {}, "dhba", 3)

    result = report(cfg, goals, set(robots), {r: done(r, g) for r, g in decided.items()}, {}, set(robots), 0.0)
    assert result["holding"] == [robots[2], robots[3]]
    assert result["optimal_cost"] == pytest.approx(1.0 + 1.0) and result["decision_gap_percent"] == 0.0
    assert result["gap_percent"] == 0.0 and not result["conflicts"]
    costs = np.array([[1.0, 9.0], [2.0, 1.0], [5.0, 5.0]])
    assert flown_gap(costs, [0, 1, -1], [0, 1, -1]) == 0.0
    assert flown_gap(costs, [-1, 1, 0], [0, 1, -1]) == pytest.approx(200.0)
    assert flown_gap(costs, [-1, 1, -1], [0, 1, -1]) is None  # goal 0 left out while robots hold
    assert flown_gap(costs, [1, 1, -1], [0, 1, -1]) is None  # goal 1 counted twice


# ---------------------------------------------------------------------------- the motion simulation


@pytest.mark.parametrize(("robots", "goals", "density"), [(8, 3, 0.3), (12, 7, 0.6)])
def test_sim_fast_path_equals_the_plain_loop_with_robots_that_hold(robots, goals, density):
    from fleet import sim

    inst, comm_range = generate(10, robots, goals=goals, density=density, seed=robots)
    rng = np.random.default_rng(robots)
    assignment = rng.integers(-1, robots, size=(10, robots))  # goals, holds and -1, many conflicts
    fast = sim.simulate(inst.robot_pos, inst.goal_pos, comm_range, assignment)
    plain = sim.simulate(inst.robot_pos, inst.goal_pos, comm_range, assignment, reference=True)
    assert fast.met_switches.sum() > 0
    for field in ("cost", "goal", "driven", "left", "met_switches", "unmet_at_end"):
        np.testing.assert_array_equal(getattr(fast, field), getattr(plain, field), err_msg=field)
    assert ((fast.goal >= 0).sum(axis=1) == goals).all() and (fast.gap >= 0).all()
    for method in sorted(sim.MOVING_METHODS):
        a, _ = sim.run_method(inst, comm_range, method, None, seed=1)
        b, _ = sim.run_method(inst, comm_range, method, None, seed=1, reference=True)
        np.testing.assert_array_equal(a.cost, b.cost)
        np.testing.assert_array_equal(a.goal, b.goal)


@pytest.mark.parametrize("method", ["hungarian", "dhba", "cbaa", "lh", "dcapt", "random", "dgnn"])
def test_sim_every_method_serves_every_goal_and_the_others_hold_still(method):
    from fleet import sim

    inst, comm_range = generate(6, 7, goals=3, density=0.4, seed=3)
    out, _ = sim.run_method(inst, comm_range, method, 5, seed=2)
    assert ((out.goal >= 0).sum(axis=1) == 3).all() and (out.gap >= 0).all()
    taken = [g[g >= 0] for g in out.goal]
    assert all(np.unique(t).size == t.size for t in taken)
    assert (out.left[out.goal < 0] == 0).all()
    if method == "hungarian":  # nobody meets a conflict: the robots that hold never move
        assert (out.gap == 0).all() and (out.driven[out.goal < 0] == 0).all()
