"""The learning side of the command line, end to end as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from fleet.evaluate import information_limit
from fleet.instances import Instances, hungarian


def fleet(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fleet.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_every_command_has_help():
    from typer.testing import CliRunner

    from fleet.cli import app

    top = fleet("--help")  # the installed command itself
    assert top.returncode == 0
    runner = CliRunner()
    for cmd in ("assign", "generate", "train", "eval", "sim", "demo", "agent", "goals", "status"):
        assert cmd in top.stdout, cmd
        run = runner.invoke(app, [cmd, "--help"], terminal_width=200)  # in-process: the same app
        assert run.exit_code == 0 and "Usage" in run.output, (cmd, run.output)


def test_train_then_eval_then_assign(tmp_path):
    model = tmp_path / "m.npz"
    run = fleet("train", "--variant", "fleet", "--robots", "5", "--rounds", "2", "--graphs", "300", "--epochs", "2",
                "--batch", "50", "--features", "8", "--out", str(model), "--json")
    assert run.returncode == 0, run.stderr
    meta = json.loads(run.stdout.strip().splitlines()[-1])
    assert meta["epochs_done"] == 2 and meta["command"].startswith("fleet train")
    assert (tmp_path / "m.metrics.jsonl").read_text().count("\n") == 2
    run = fleet("eval", "--checkpoint", str(model), "--robots", "5,8", "--graphs", "20", "--bins", "0.2,0.6,1.0",
                "--out", str(tmp_path / "ev"), "--json")
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert len(out["cells"]) == 4
    assert all(0 <= c["f1"] <= 1 and c["limit_f1"] >= 0.5 for c in out["cells"])
    assert (tmp_path / "ev" / "f1_uniform.png").stat().st_size > 1000
    gen = fleet("generate", "--out", str(tmp_path / "x.npz"), "--robots", "5", "--count", "10")
    assert gen.returncode == 0, gen.stderr
    run = fleet("assign", "--method", "dgnn", "--rounds", "2", "--checkpoint", str(model), "--in",
                str(tmp_path / "x.npz"), "--out", str(tmp_path / "y.npz"), "--json")
    assert run.returncode == 0, run.stderr


@pytest.mark.parametrize("args,needle", [
    (("train", "--variant", "nope", "--out", "x.npz"), "unknown variant"),
    (("train", "--robots", "ten", "--out", "x.npz"), "team sizes"),
    (("train", "--cost", "euros", "--out", "x.npz"), "--cost"),
    (("eval", "--bins", "0.5,0.2"), "increase"),
    (("eval", "--checkpoint", "missing.npz"), "no such model file"),
    (("assign", "--method", "dgnn", "--in", "missing.npz", "--out", "y.npz"), "no such instance"),
])
def test_user_mistakes_are_one_clear_line(args, needle, tmp_path):
    run = subprocess.run([sys.executable, "-m", "fleet.cli", *args], capture_output=True, text=True, timeout=120,
                         cwd=tmp_path)
    assert run.returncode == 2, (run.stdout, run.stderr)
    assert needle in run.stderr and "Traceback" not in run.stderr


def test_assign_names_its_mistakes_and_the_file_it_writes(tmp_path):
    """Issue 11 item 12: a non-npz file is named as such (never numpy's hint to unpickle it), a
    missing output folder is an error, and the path printed is the path written."""
    (tmp_path / "notes.npz").write_text("hello")
    run = fleet("assign", "--method", "dhba", "--in", str(tmp_path / "notes.npz"), "--out", str(tmp_path / "y.npz"))
    assert run.returncode == 2 and "not an .npz instance file" in run.stderr and "pickle" not in run.stderr
    assert fleet("generate", "--out", str(tmp_path / "x.npz"), "--robots", "4", "--count", "2").returncode == 0
    run = fleet("assign", "--method", "dhba", "--in", str(tmp_path / "x.npz"), "--out", str(tmp_path / "no" / "y"))
    assert run.returncode == 2 and "no folder" in run.stderr and not (tmp_path / "no").exists()
    run = fleet("assign", "--method", "dhba", "--in", str(tmp_path / "x.npz"), "--out", str(tmp_path / "y"), "--json")
    written = json.loads(run.stdout)["out"]
    assert written == str(tmp_path / "y.npz") and (tmp_path / "y.npz").is_file()


def test_information_limit_is_exact_with_full_communication_and_local_without():
    rng = np.random.default_rng(0)
    costs = rng.uniform(size=(3, 6, 6))
    full = Instances(costs, np.ones((3, 6, 6), dtype=bool))
    np.testing.assert_array_equal(information_limit(full, 1), hungarian(costs))
    alone = Instances(costs, np.repeat(np.eye(6, dtype=bool)[None], 3, 0))
    # However many rounds: robots that cannot reach each other never learn anything of each other.
    for rounds in (1, 5, 6, 50):
        np.testing.assert_array_equal(information_limit(alone, rounds), costs.argmin(-1))


def test_generate_writes_the_cost_family_and_load_checks_it(tmp_path):
    from fleet.instances import load

    for cost in ("uniform", "sqdist"):
        run = fleet("generate", "--out", str(tmp_path / f"{cost}.npz"), "--robots", "4", "--count", "3", "--cost", cost)
        assert run.returncode == 0, run.stderr
        assert load(tmp_path / f"{cost}.npz").cost_family == cost
    inst = load(tmp_path / "sqdist.npz")
    np.savez(tmp_path / "bad.npz", costs=inst.costs, adjacency=inst.adjacency, cost_family=np.arange(3))
    run = fleet("assign", "--method", "hungarian", "--in", str(tmp_path / "bad.npz"), "--out", str(tmp_path / "y.npz"))
    assert run.returncode == 2 and "cost_family must be a string" in run.stderr and "Traceback" not in run.stderr
    np.savez(tmp_path / "plain.npz", costs=inst.costs, adjacency=inst.adjacency)
    assert load(tmp_path / "plain.npz").cost_family is None  # files without it stay valid


def test_information_limit_knows_exactly_the_robots_within_l_hops():
    """On a path 0 - 1 - 2, robot 0 alone with robot 1 takes goal 0; once it knows robot 2 (2 hops),
    which needs goal 0 more, the joint optimum sends robot 0 to goal 1."""
    costs = np.array([[[0.0, 1.0, 9.0], [9.0, 9.0, 0.0], [0.0, 9.0, 9.0]]])
    path = np.array([[[1, 1, 0], [1, 1, 1], [0, 1, 1]]], dtype=bool)
    inst = Instances(costs, path)
    assert information_limit(inst, 1)[0, 0] == 0
    assert information_limit(inst, 2)[0, 0] == 1
    # And on random sparse graphs, against each robot's own breadth-first neighbourhood.
    from scipy.optimize import linear_sum_assignment

    from fleet.instances import generate

    inst, _ = generate(8, 9, density=(0.15, 0.4), seed=21)
    for rounds in (1, 2, 3):
        got = information_limit(inst, rounds)
        for b in range(inst.batch):
            for i in range(inst.robots):
                known = {i}
                for _ in range(rounds):
                    known |= {k for j in known for k in np.flatnonzero(inst.adjacency[b, j])}
                members = np.array(sorted(known))
                rows, cols = linear_sum_assignment(inst.costs[b, members])
                assert got[b, i] == cols[list(members[rows]).index(i)], (rounds, b, i)


def test_the_core_never_imports_agent_or_groundstation():
    import ast
    from pathlib import Path

    core = Path(__file__).resolve().parents[1] / "fleet"
    for path in core.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            for name in names:
                assert name.split(".")[0] not in ("agent", "groundstation"), f"{path.name} imports {name}"
