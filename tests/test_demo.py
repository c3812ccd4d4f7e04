"""`fleet demo` end to end: real vehicles simulators over MAVLink, real agent processes, real Zenoh.

The demo's assignment must be what `fleet assign` computes on the instance it saved (same model),
every drone must reach its goal, and a user mistake must be one line, never a traceback.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fleet.instances import hungarian, load
from fleet.metrics import gap_percent
from groundstation.demo import agent_costs, costs_match
from groundstation.launch import random_model

L = 5
FLEET = [sys.executable, "-m", "fleet.cli"]


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return random_model(tmp_path_factory.mktemp("model") / "model.npz")


def run_demo(*args, timeout=240):
    proc = subprocess.run(FLEET + ["demo", "--json", *args], capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [line for line in proc.stdout.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stdout  # one JSON object, nothing else on stdout
    return json.loads(lines[0])


def agents_running(workdir: Path) -> list[int]:
    """Pids of processes whose command line names this demo's fleet config."""
    needle = str(workdir / "fleet.yaml").encode()
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if needle in (entry / "cmdline").read_bytes():
                    pids.append(int(entry.name))
            except OSError:
                pass
    return pids


def decided(workdir: Path) -> bool:
    """Some agent has decided its goal (the daemon logs "mission ...: goal ... (dgnn choice ...)")."""
    return any(" choice " in log.read_text(errors="replace") for log in (workdir / "logs").glob("*.log"))


def test_demo_equals_fleet_assign_and_every_drone_arrives(tmp_path, model):
    inst_path = tmp_path / "demo.npz"
    result = run_demo("--robots", "5", "--method", "dgnn", "--rounds", str(L), "--seed", "7", "--speed", "10",
                      "--checkpoint", str(model), "--save-instance", str(inst_path))
    n = 5
    assert result["round_timeouts"] == 0, "a round went on without a neighbour: the result is not comparable"
    assert result["costs_match"], "the saved costs are not the ones the agents computed"

    inst = load(inst_path)
    assert inst.costs.shape == (1, n, n) and inst.adjacency.shape == (1, n, n)
    assert inst.robot_pos.shape == (1, n, 3) and inst.goal_pos.shape == (1, n, 3)
    assert np.allclose(inst.robot_pos[0, :, 2], 0.0, atol=0.05)  # on the ground
    assert (inst.goal_pos[0, :, 2] >= 1.0).all()  # at a flight altitude inside the geofence
    pts = np.r_[inst.robot_pos[0, :, :2], inst.goal_pos[0, :, :2]]
    sep = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(2 * n) * 1e9
    assert sep.min() >= 1.0 - 1e-9

    out = tmp_path / "assign.npz"
    subprocess.run(FLEET + ["assign", "--method", "dgnn", "--rounds", str(L), "--in", str(inst_path), "--out", str(out),
                            "--checkpoint", str(model)], check=True, capture_output=True, timeout=120)
    with np.load(out) as batched:
        assert batched["assignment"][0].tolist() == result["assignment"]

    assert result["arrived"] == [True] * n, result["errors"]
    # Conflicts left at decision time were settled on the way: every drone at a goal of its own.
    assert sorted(result["flown_assignment"]) == list(range(n)), result
    assert all(t is not None and t > 0 for t in result["arrival_s"])
    want_gap = gap_percent(inst.costs, np.array([result["assignment"]]), hungarian(inst.costs))[0]
    assert result["decision_gap_percent"] == pytest.approx(want_gap, abs=1e-3)
    # The headline E % is what was flown, after the conflicts were settled in flight.
    costs, rows = inst.costs[0], np.arange(n)
    flown_cost = costs[rows, result["flown_assignment"]].sum()
    best = costs[rows, hungarian(inst.costs)[0]].sum()
    assert result["optimal_cost"] == pytest.approx(best, abs=1e-3)
    assert result["flown_cost"] == pytest.approx(flown_cost, abs=1e-3)
    assert result["gap_percent"] == pytest.approx(100 * (flown_cost - best) / best, abs=1e-3)
    assert result["gap_percent"] >= 0
    assert result["optimal_assignment"] == hungarian(inst.costs)[0].tolist()
    # Exchange 0 rides on the joins, so it can take no time at all once the barrier is past.
    assert len(result["round_ms"]) == L and result["round_ms"][0] >= 0 and all(ms > 0 for ms in result["round_ms"][1:])
    assert set(result["seconds"]) >= {"start", "ready", "assign", "fly", "total"}
    assert result["seconds"]["total"] >= result["seconds"]["fly"]


def test_demo_flies_ardupilot(tmp_path, model):
    result = run_demo("--robots", "3", "--autopilot", "ardupilot", "--seed", "3", "--speed", "10",
                      "--checkpoint", str(model), "--workdir", str(tmp_path / "run"))
    assert result["autopilot"] == "ardupilot"
    assert result["arrived"] == [True] * 3, result["errors"]
    assert "GUIDED" in (tmp_path / "run" / "logs" / "r0.log").read_text()


@pytest.mark.parametrize("args,message", [
    (["--robots", "1"], "--robots"),
    (["--autopilot", "foo"], "--autopilot"),
    (["--save-instance", "out.txt"], ".npz"),
    (["--method", "dgnn", "--rounds", "3"], "L = 5"),
])
def test_bad_option_is_one_clear_line(tmp_path, model, args, message):
    proc = subprocess.run(FLEET + ["demo", "--checkpoint", str(model), *args], capture_output=True, text=True,
                          timeout=60, cwd=tmp_path)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], proc.stderr


def test_sigterm_stops_agents_and_vehicles(tmp_path, model):
    workdir = tmp_path / "run"
    # Slow vehicles: the signal comes while they fly.
    # As the `fleet` console script runs it (`python -m fleet.cli` sometimes ends by SIGINT after
    # printing its rc-130 message: CPython's runpy path, see the closing note of session 2).
    console = [sys.executable, "-c", "import sys; from fleet.cli import main; sys.exit(main())"]
    proc = subprocess.Popen(console + ["demo", "--json", "--robots", "3", "--speed", "0.5", "--checkpoint", str(model),
                                     "--workdir", str(workdir)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.monotonic() + 120
        while not decided(workdir):
            assert proc.poll() is None and time.monotonic() < deadline, "the demo did not get to a decision"
            time.sleep(0.2)
        assert agents_running(workdir)
        os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130
    assert "Traceback" not in err and "stopped" in err
    assert agents_running(workdir) == []
    for log in (workdir / "logs").glob("*.log"):
        assert "stopping" in log.read_text()  # each agent left through its SIGTERM handler


def test_saved_costs_are_horizontal_squared_distances():
    robots = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    goals = np.array([[1.0, 0.0, 5.0], [3.0, 2.0, 5.0]])
    flat = ((goals[None, :, :2] - robots[:, None, :2]) ** 2).sum(-1)  # altitude is flown, not priced
    costs = agent_costs(robots, goals)
    assert np.allclose(costs, flat) and costs[0, 0] == 1.0
    assert costs_match(costs, [(0, 0, 1.0), (1, 1, 4.0)])
    assert not costs_match(costs, [(0, 0, 26.0)])
