"""Honest exchange accounting and the byte budget in the evaluation tools (fleet sim, fleet eval)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from fleet import sim
from fleet.cli import app
from fleet.errors import FleetError
from fleet.instances import generate
from fleet.methods import get_method
from fleet.resolve import resolve

MOTION = sim.Motion(duration=3.0, dt=0.1)


@pytest.mark.parametrize("method", ["dhba", "cbaa", "random"])
def test_sim_counts_the_start_methods_exchanges_in_all(method):
    inst, comm_range = generate(6, 8, density=0.4, seed=3)
    _, info = sim.run_method(inst, comm_range, method, 2, seed=1, motion=MOTION)
    expected = get_method(method, msg_bytes=None).assign(inst, 2, seed=1).exchanges
    np.testing.assert_array_equal(info["exchanges"], expected)
    if method == "random":  # no rounds of its own: what it exchanges is the resolution's
        assert (info["exchanges"] > 0).all() and (info["rounds_used"] == 0).all()


@pytest.mark.parametrize("method", ["lh", "dcapt"])
def test_sim_counts_two_exchanges_a_step_for_the_moving_methods(method):
    inst, comm_range = generate(6, 6, density=1.0, seed=4)
    outcome, info = sim.run_method(inst, comm_range, method, None, seed=1, motion=MOTION)
    steps = outcome.steps_active
    assert ((steps > 0) & (steps <= MOTION.steps)).all()
    assert (steps < MOTION.steps).any()  # runs that settle stop exchanging
    np.testing.assert_array_equal(info["exchanges"], 2 * steps)


def test_sim_takes_the_byte_budget():
    inst, comm_range = generate(8, 20, density=0.5, seed=5)
    free, _ = sim.run_method(inst, comm_range, "dhba", 3, seed=1, motion=MOTION)
    tight, _ = sim.run_method(inst, comm_range, "dhba", 3, seed=1, motion=MOTION, msg_bytes=380)
    assert (free.gap != tight.gap).any()
    moving_free, _ = sim.run_method(inst, comm_range, "lh", None, seed=1, motion=MOTION)
    moving_tight, _ = sim.run_method(inst, comm_range, "lh", None, seed=1, motion=MOTION, msg_bytes=300)
    assert (moving_free.gap != moving_tight.gap).any()
    with pytest.raises(FleetError, match="msg_bytes"):
        sim.Grid(methods=("dhba",), msg_bytes=-3)


def test_fleet_sim_reports_exchanges_and_its_budget(tmp_path):
    runner = CliRunner()
    args = ["sim", "--methods", "dhba,lh,random", "--robots", "5", "--rounds", "1,3", "--densities", "0.5",
            "--runs", "3", "--workers", "1", "--duration", "2", "--out", str(tmp_path), "--json"]
    run = runner.invoke(app, [*args, "--msg-bytes", "700"])
    assert run.exit_code == 0, run.output
    out = json.loads(run.output.strip().splitlines()[-1])
    assert out["msg_bytes"] == 700
    rows = {(r["method"], r["rounds"]): r for r in out["settings"]}
    assert rows[("dhba", 3)]["exchanges"] >= rows[("dhba", 1)]["exchanges"] > 0
    assert rows[("lh", None)]["exchanges"] > 2  # two a time step
    assert all(r["msg_bytes"] == 700 for r in out["settings"])
    with (tmp_path / "sim.csv").open() as fh:
        table = list(csv.DictReader(fh))
    assert all(float(r["exchanges"]) > 0 for r in table)
    assert (tmp_path / "fig6_exchanges.png").stat().st_size > 1000
    assert " X " in (tmp_path / "report.txt").read_text()
    bad = runner.invoke(app, [*args, "--msg-bytes", "lots"])
    assert bad.exit_code != 0 and isinstance(bad.exception, FleetError)


def test_eval_cells_carry_their_exchanges():
    from fleet.evaluate import TestSet, evaluate_choices
    from fleet.instances import hungarian

    inst, _ = generate(10, 8, density=0.3, seed=6)
    ts = TestSet(8, (0.3, 0.3), inst, hungarian(inst.costs))
    choice = np.zeros((10, 8), dtype=np.int64)  # every robot on goal 0: the resolution has work
    cell = evaluate_choices("x", ts, choice, None, choice, rounds=4)
    res = resolve(choice, inst.costs, inst.adjacency)
    assert cell.exchanges == pytest.approx(4 + res.rounds.mean()) and cell.exchanges > 4
    assert cell.limit_exchanges == pytest.approx(cell.exchanges)


def test_fleet_eval_refuses_a_model_over_the_budget_and_reports_its_message():
    from fleet.commands_learning import dgnn_message_bytes

    runner = CliRunner()
    args = ["eval", "--robots", "5", "--graphs", "4", "--bins", "0.2,1.0", "--cost", "sqdist", "--no-limit", "--json"]
    size = dgnn_message_bytes(None, 5)
    assert 200 < size <= 1400  # the shipped model's message fits one frame
    run = runner.invoke(app, [*args, "--msg-bytes", str(size - 1)])
    assert run.exit_code != 0 and isinstance(run.exception, FleetError) and "msg-bytes" in str(run.exception)
    run = runner.invoke(app, [*args, "--msg-bytes", str(size)])
    assert run.exit_code == 0, run.output
    out = json.loads(run.output)
    assert out["message_bytes"] == {"default": size} and out["msg_bytes"] == size
    assert all(c["exchanges"] >= 5 for c in out["cells"])  # the shipped model's L = 5, plus the resolution
