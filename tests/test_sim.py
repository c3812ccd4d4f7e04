"""The motion simulation of section V-E: motion, the changing graph, conflicts met on the way, E %."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from fleet import sim
from fleet.errors import FleetError
from fleet.instances import disk_graph
from fleet.resolve import resolve_step

METHODS = list(sim.ALL_METHODS)


def require(method: str) -> int | None:
    """Skip a case while its method's module is not in the tree yet (they are written in parallel);
    a method that is there but crashes, or runs for no L at all, fails. Returns an L the method can
    run with (DGNN-GA needs a model file per L)."""
    if method in sim.MOVING_METHODS:
        pytest.importorskip(sim.MOVING_METHODS[method], reason=f"{method}: its module is not there yet")
        pytest.importorskip(sim.INITIAL_ASSIGNMENT, reason=f"{method}: initial_assignment is not there yet")
        return None
    reasons = []
    for rounds in (2, 5, 3, 1):
        reason = sim.method_unavailable(method, rounds)
        if reason is None:
            return rounds
        if "not there yet" in reason:
            pytest.skip(f"{method}: {reason}")
        if reason.startswith("it fails"):
            pytest.fail(f"{method} crashes with L = {rounds}: {reason}")
        reasons.append(reason)
    pytest.fail(f"{method} runs with no L in (2, 5, 3, 1): {reasons[0]}")


def one(*points) -> np.ndarray:
    return np.array([points], dtype=float)


# ----------------------------------------------------------------------------- motion


def test_robots_reach_their_goals_at_speed():
    # Robot 0 is 10 m from its goal (5 s at 2 m/s), robot 1 is 4 m from its goal (2 s).
    robots, goals = one((0, 0), (0, 3)), one((10, 0), (0, 7))
    out = sim.simulate(robots, goals, np.array([100.0]), np.array([[0, 1]]), sim.Motion(10.0, 0.1, 2.0), record=True)
    assert out.arrival[0] == pytest.approx([5.0, 2.0], abs=0.1 + 1e-9)
    assert out.driven[0] == pytest.approx([10.0, 4.0])
    assert out.left[0] == pytest.approx([0.0, 0.0])
    times, pos = out.trace["times"], out.trace["pos"][0]
    at = {round(t, 6): p for t, p in zip(times, pos, strict=True)}
    assert at[2.5][0] == pytest.approx([5.0, 0.0])  # half way at half time
    assert at[4.9][0] == pytest.approx([9.8, 0.0])
    assert at[5.0][0] == pytest.approx([10.0, 0.0])
    assert at[9.0][0] == pytest.approx([10.0, 0.0])  # and stays there
    assert out.gap[0] == 0.0  # the optimal assignment, driven straight


def test_cost_counts_what_is_left_at_the_end():
    robots, goals = one((0, 0), (0, 3)), one((10, 0), (0, 7))
    out = sim.simulate(robots, goals, np.array([100.0]), np.array([[0, 1]]), sim.Motion(3.0, 0.1, 2.0))
    assert out.driven[0] == pytest.approx([6.0, 4.0])
    assert out.left[0] == pytest.approx([4.0, 0.0])
    assert np.isnan(out.arrival[0, 0]) and out.arrival[0, 1] == pytest.approx(2.0)
    assert out.cost[0] == pytest.approx(10.0**2 + 4.0**2)


def test_communication_graph_changes_as_robots_move():
    # Two robots 20 m apart drive towards each other's side; range 5 m: they hear each other once
    # 20 - 4 t <= 5, i.e. from t = 3.75 s (the graph of step k is taken at t = k dt).
    robots, goals = one((0, 0), (20, 0)), one((10, 0), (11, 0))
    out = sim.simulate(robots, goals, np.array([5.0]), np.array([[0, 1]]), sim.Motion(10.0, 0.1, 2.0), record=True)
    links = out.trace["links"][0]
    assert links[0] == 0 and links.max() == 1
    assert int(np.argmax(links > 0)) == 38


def test_conflict_met_on_the_way_is_resolved():
    # A and B cannot hear each other at the start (17 m apart, range 4 m) and both claim goal 0.
    # They come into range at t = 3.3 s (17 - 4 t <= 4); B is then further from goal 0 and moves
    # on to goal 1. No goal is counted twice; B pays for its detour.
    a, b = (-8.0, 0.0), (9.0, 0.0)
    g0, g1 = (0.0, 0.0), (3.0, 6.0)
    out = sim.simulate(one(a, b), one(g0, g1), np.array([4.0]), np.array([[0, 0]]), sim.Motion(10.0, 0.1, 2.0),
                       record=True)
    assert out.start_conflicts[0] == 2
    assert out.met_switches[0] == 1
    assert out.unmet_at_end[0] == 0
    assert list(out.goal[0]) == [0, 1]
    goals_of_b = out.trace["goal"][0, :, 1]
    switch_step = int(np.argmax(goals_of_b == 1))  # trace index k = state after step k - 1
    assert switch_step == 34  # decided at step 33 (t = 3.3 s), before that step's move
    x_at_switch = b[0] - 2.0 * 3.3
    detour = np.hypot(g1[0] - x_at_switch, g1[1])
    assert out.driven[0, 1] == pytest.approx(b[0] - x_at_switch + detour)
    assert out.cost[0] == pytest.approx(8.0**2 + (b[0] - x_at_switch + detour) ** 2)
    assert out.optimal[0] == pytest.approx(8.0**2 + 6.0**2 + 6.0**2)
    assert out.gap[0] > 0


def test_conflict_never_met_is_settled_at_the_end_without_counting_a_goal_twice():
    # Range 0.1 m and 2 s: they never meet. Both are costed, but on different goals.
    a, b = (-8.0, 0.0), (9.0, 0.0)
    out = sim.simulate(one(a, b), one((0, 0), (3, 6)), np.array([0.1]), np.array([[0, 0]]),
                       sim.Motion(2.0, 0.1, 2.0))
    assert out.met_switches[0] == 0
    assert out.unmet_at_end[0] == 2
    assert sorted(out.goal[0]) == [0, 1]
    assert out.driven[0] == pytest.approx([4.0, 4.0])
    # At T, A is 4 m from goal 0 and B 5 m: B takes goal 1, from where it stands.
    assert list(out.goal[0]) == [0, 1]
    assert out.left[0, 1] == pytest.approx(np.hypot(3.0 - 5.0, 6.0))
    assert out.gap[0] >= 0


def test_robot_without_a_goal_gets_one():
    out = sim.simulate(one((0, 0), (5, 0)), one((1, 0), (6, 0)), np.array([10.0]), np.array([[-1, 1]]),
                       sim.Motion(5.0, 0.1, 2.0))
    assert list(out.goal[0]) == [0, 1]
    assert out.gap[0] == 0.0


@pytest.mark.parametrize("robots,density,seed", [(8, 0.2, 3), (15, 0.5, 4), (6, 1.0, 5)])
def test_fast_path_equals_the_plain_loop(robots, density, seed):
    """The sparse conflict search, the local resolution and the early stop must not change
    anything the robots do."""
    inst, comm_range = sim.make_instances(12, robots, density, seed=seed)
    rng = np.random.default_rng(seed)
    assignment = rng.integers(0, robots, size=(12, robots))  # many conflicts, some unmet
    assignment[rng.random(assignment.shape) < 0.1] = -1
    fast = sim.simulate(inst.robot_pos, inst.goal_pos, comm_range, assignment)
    plain = sim.simulate(inst.robot_pos, inst.goal_pos, comm_range, assignment, reference=True)
    assert fast.met_switches.sum() > 0
    for field in ("cost", "goal", "driven", "left", "met_switches", "unmet_at_end"):
        np.testing.assert_array_equal(getattr(fast, field), getattr(plain, field), err_msg=field)
    np.testing.assert_array_equal(np.isnan(fast.arrival), np.isnan(plain.arrival))


def test_local_resolution_equals_resolve_step_on_the_whole_team():
    rng = np.random.default_rng(0)
    smaller = 0
    for trial in range(40):
        b, n = 6, int(rng.integers(3, 16))
        # Every other trial on a coarse integer grid: equal costs, so the ties by robot id count.
        if trial % 2:
            pos, goal_pos = rng.uniform(0, 10, size=(2, b, n, 2))
        else:
            pos, goal_pos = rng.integers(0, 4, size=(2, b, n, 2)).astype(float)
        ranges = rng.uniform(0.5, 6.0, size=b)
        choice = rng.integers(-1, n, size=(b, n))
        lost = rng.random((b, n, n)) < 0.1
        involved = sim._met_conflicts(pos, choice, ranges) | (choice < 0)
        need = involved.any(axis=1)
        if not need.any():
            continue
        lost_full = lost[need].copy()
        expected, moved_expected = resolve_step(choice[need], sim.squared_distances(pos[need], goal_pos[need]),
                                                disk_graph(pos[need], ranges[need]), lost_full)
        lost_local = lost[need].copy()
        got, moved = sim._resolve_around(pos[need], choice[need], ranges[need], goal_pos[need], lost_local,
                                         involved[need])
        np.testing.assert_array_equal(got, expected, err_msg=f"trial {trial}")
        np.testing.assert_array_equal(moved, moved_expected)
        np.testing.assert_array_equal(lost_local, lost_full)
        smaller += int((involved[need].sum(axis=1) < n).sum())
    assert smaller > 20  # the local problem really was smaller than the team, often


@pytest.mark.parametrize("method", sorted(sim.MOVING_METHODS))
def test_fast_path_equals_the_plain_loop_while_improving(method):
    require(method)
    inst, comm_range = sim.make_instances(8, 8, 0.3, seed=4)
    fast, _ = sim.run_method(inst, comm_range, method, None, seed=1)
    plain, _ = sim.run_method(inst, comm_range, method, None, seed=1, reference=True)
    np.testing.assert_array_equal(fast.cost, plain.cost)
    np.testing.assert_array_equal(fast.goal, plain.goal)


# ----------------------------------------------------------------------------- every method


@pytest.fixture(scope="module")
def batch():
    return sim.make_instances(8, 6, 0.3, seed=11)


@pytest.mark.parametrize("method", METHODS)
def test_gap_is_non_negative_and_goals_one_to_one(method, batch):
    rounds = require(method)
    inst, comm_range = batch
    out, info = sim.run_method(inst, comm_range, method, rounds, seed=5)
    assert (out.gap >= 0).all()
    assert (np.sort(out.goal, axis=1) == np.arange(inst.robots)).all()
    if method == "hungarian":
        assert (out.gap == 0).all()
    if method in sim.MOVING_METHODS:
        assert (out.start_conflicts == 0).all()  # a one-to-one start, kept one-to-one
        assert (out.met_switches == 0).all()


@pytest.mark.parametrize("method", METHODS)
def test_same_seed_same_result(method, batch):
    rounds = require(method)
    inst, comm_range = batch
    first, _ = sim.run_method(inst, comm_range, method, rounds, seed=5)
    again, _ = sim.run_method(inst, comm_range, method, rounds, seed=5)
    np.testing.assert_array_equal(first.cost, again.cost)
    np.testing.assert_array_equal(first.goal, again.goal)


def test_random_is_far_from_optimal(batch):
    inst, comm_range = batch
    out, _ = sim.run_method(inst, comm_range, "random", 1, seed=5)
    assert out.gap.mean() > 20


def test_grid_is_deterministic_under_a_seed():
    grid = sim.Grid(methods=("random", "hungarian"), robots=(5,), rounds=(1,), densities=(0.3, 1.0), runs=4,
                    motion=sim.Motion(4.0, 0.2, 2.0))
    first = sim.run_grid(grid)
    again = sim.run_grid(grid)
    other = sim.run_grid(sim.Grid(**{**grid.__dict__, "seed": 1}))
    assert [r["gaps"].tolist() for r in first] == [r["gaps"].tolist() for r in again]
    assert [r["mean"] for r in first] != [r["mean"] for r in other]
    assert [(r["method"], r["density"]) for r in first] == [
        ("random", 0.3), ("random", 1.0), ("hungarian", 0.3), ("hungarian", 1.0)]


# ----------------------------------------------------------------------------- reports and errors


def _rows():
    rows = []
    for method, q3s in (("cbaa", [100.0, 50.0, 200.0]), ("random", [300.0, 150.0, 120.0])):
        for q3, density in zip(q3s, (0.1, 0.5, 1.0), strict=True):
            rows.append({"method": method, "robots": 5, "rounds": 1, "density": density, "q3": q3, "mean": q3 + 1,
                         "exchanges": 2 + density})
    return rows


def test_table2_takes_min_and_max_of_the_third_quartile():
    t = sim.table2(_rows())
    assert t["cbaa"][5]["min"] == {"q3": 50.0, "rounds": 1, "density": 0.5, "exchanges": 2.5}
    assert t["cbaa"][5]["max"]["q3"] == 200.0 and t["cbaa"][5]["max"]["exchanges"] == 3.0
    text = sim.format_table2(_rows())
    assert "77 / 144" in text and "column 3" in text
    bound = sim.random_bound(_rows())
    assert bound["low"][5] == 301.0 and bound["high"][5] == 121.0


@pytest.mark.parametrize("kwargs", [{"dt": 0.0}, {"duration": -1.0}, {"speed": float("nan")},
                                    {"duration": 1.0, "dt": 2.0}])
def test_bad_motion_is_a_clear_error(kwargs):
    with pytest.raises(FleetError):
        sim.Motion(**kwargs)


def test_bad_assignment_is_a_clear_error():
    with pytest.raises(FleetError, match="assignment"):
        sim.simulate(one((0, 0), (1, 1)), one((2, 2), (3, 3)), np.array([1.0]), np.array([[0, 5]]))


# ----------------------------------------------------------------------------- the command


def _app():
    from fleet.cli import app

    return app


@pytest.mark.parametrize("args,message", [
    (["--robots", "five"], "--robots"),
    (["--rounds", "-1"], "--rounds"),
    (["--densities", "1.5"], "--densities"),
    (["--methods", "magic"], "unknown method"),
    (["--runs", "0"], "--runs"),
    (["--workers", "0"], "--workers"),
    (["--dt", "0"], "dt"),
    (["--checkpoint", "/nonexistent/model.npz"], "no such model file"),
])
def test_bad_options_are_clear_errors(tmp_path, args, message):
    result = CliRunner().invoke(_app(), ["sim", "--quick", "--out", str(tmp_path), "--methods", "random", *args])
    assert isinstance(result.exception, FleetError), result.output
    assert message in str(result.exception)


def test_sim_quick_end_to_end(tmp_path):
    """Through the CLI, on two spawned workers: CSV, PNG and JSON, equal to an in-process run."""
    result = CliRunner().invoke(_app(), ["sim", "--quick", "--methods", "random,hungarian", "--runs", "3",
                                         "--densities", "0.2,1.0", "--out", str(tmp_path), "--json",
                                         "--workers", "2", "--seed", "7"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert (tmp_path / "sim.csv").stat().st_size > 0
    assert (tmp_path / "fig6.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lines = (tmp_path / "sim.csv").read_text().splitlines()
    assert lines[0].startswith("method,schedule,robots,rounds,density")
    assert len(lines) == 1 + 2 * 2 * 2 * 2  # methods x N x L x densities
    assert {s["robots"] for s in data["settings"]} == {5, 10}
    assert all(s["mean"] == 0 for s in data["settings"] if s["method"] == "hungarian")
    local = sim.run_grid(sim.Grid(methods=("random", "hungarian"), robots=(5, 10), rounds=(1, 3),
                                  densities=(0.2, 1.0), runs=3, seed=7))
    assert [s["mean"] for s in data["settings"]] == [r["mean"] for r in local]
    assert "5" in data["table2"]["random"]


def test_sim_runs_every_available_method_by_default(tmp_path):
    result = CliRunner().invoke(_app(), ["sim", "--quick", "--runs", "2", "--robots", "5", "--densities", "0.5",
                                         "--rounds", "1", "--out", str(tmp_path), "--json", "--workers", "1"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    expected = [m for m in sim.ALL_METHODS if sim.method_unavailable(m, 1) is None]
    assert data["methods"] == expected and "random" in expected and "hungarian" in expected
    assert sorted({s["method"] for s in data["settings"]}) == sorted(expected)
    assert all(s["rounds"] is None for s in data["settings"] if s["method"] in sim.MOVING_METHODS)
    assert set(data["unavailable"]) == {f"{m} L=1" if m not in sim.MOVING_METHODS else m
                                        for m in sim.ALL_METHODS if m not in expected}
