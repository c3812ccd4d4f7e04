"""The models that ship in fleet/models/: each one is pinned to what it scores on a fixed small
test set, so that a wrong, stale, swapped or unreadable model file fails here."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from fleet.instances import Instances, generate, hungarian, one_hot
from fleet.methods.dgnn import DGNNMethod
from fleet.methods.dgnn_robot import round_message_bytes
from fleet.metrics import f1_score, gap_percent
from fleet.modelfile import model_family, model_for_rounds, read_model_file, shipped_models
from fleet.robot import RobotDGNN, Weights

# name: (cost family, L, F1 (s_ij > 0.5, all edges), mean E % after the resolution with the
# matching decode over three hops (the default), over one hop, with the paper's argmax) on the test
# set below. Measured when the model was shipped; re-measure (the failure message prints them) only
# when a model or a decode is deliberately replaced, and update fleet/models/README.md with it.
PINNED = {
    "default-L1": ("sqdist", 1, 0.5462, 14.42, 35.32, 55.17),
    "default-L2": ("sqdist", 2, 0.7102, 11.05, 21.62, 29.97),
    "default-L3": ("sqdist", 3, 0.7775, 9.89, 16.10, 21.15),
    "default-L4": ("sqdist", 4, 0.8286, 9.26, 13.85, 16.28),
    "default": ("sqdist", 5, 0.8478, 8.88, 11.44, 13.28),
    "uniform": ("uniform", 5, 0.8087, 8.44, 16.52, 18.85),
}
# The computation is deterministic: the tolerances only absorb float32 summation order (a score at
# the 0.5 threshold, a near tie flipping one robot's choice). A model fine-tuned for 2 epochs from
# another differed from it by 0.0011 in F1 and 0.54 in E % (session 7): it fails on E %.
F1_TOL = 0.0015
GAP_TOL = 0.15  # E % points


def fixed_test_set(family: str) -> Instances:
    """200 instances of 10 robots and 50 of 20, densities 20-100 %: a few seconds for any model."""
    a, _ = generate(200, 10, cost=family, density=(0.2, 1.0), seed=8080)
    b, _ = generate(50, 20, cost=family, density=(0.2, 1.0), seed=8081)
    return a, b


# A decode as pinned: "match" (the default hops), "match1" (one hop), "argmax" (the paper's).
DECODE_OPTIONS = {"match": {}, "match1": {"decode_hops": 1}, "argmax": {"decode": "argmax"}}


def score(path, family: str, rounds: int, decode: str = "match") -> tuple[float, float]:
    method = DGNNMethod(path, **DECODE_OPTIONS[decode])
    preds, labels, gaps = [], [], []
    for inst in fixed_test_set(family):
        result = method.assign(inst, rounds, seed=0)
        optimal = hungarian(inst.costs)
        preds.append((result.choice.scores > 0.5).reshape(-1))
        labels.append(one_hot(optimal, inst.goals).reshape(-1))
        gaps.append(gap_percent(inst.costs, result.assignment, optimal))
    return f1_score(np.concatenate(preds), np.concatenate(labels)), float(np.concatenate(gaps).mean())


def test_every_shipped_model_is_pinned():
    assert set(shipped_models()) == set(PINNED)


@pytest.mark.parametrize("decode", list(DECODE_OPTIONS))
@pytest.mark.parametrize("name", sorted(PINNED))
def test_shipped_model_scores_what_it_scored_when_shipped(name, decode):
    family, rounds, f1, *gaps = PINNED[name]
    gap = dict(zip(DECODE_OPTIONS, gaps, strict=True))[decode]
    path = shipped_models()[name]
    model = read_model_file(path)
    assert (model_family(model), model.config.rounds) == (family, rounds)
    assert round_message_bytes(model.config.edges_per_robot, model.config.features) <= 1400
    got_f1, got_gap = score(path, family, rounds, decode)
    assert abs(got_f1 - f1) <= F1_TOL and abs(got_gap - gap) <= GAP_TOL, (
        f"{name} ({decode}): F1 {got_f1:.4f} (pinned {f1}), E % {got_gap:.2f} (pinned {gap})")


@pytest.mark.parametrize("name", sorted(PINNED))
def test_shipped_model_runs_apart_as_it_runs_batched(name):
    """The numpy robots of the agent compute what the batched torch model computes, with the
    shipped weights (float32 messages)."""
    family, rounds, *_ = PINNED[name]
    path = shipped_models()[name]
    inst, _ = generate(2, 9, cost=family, density=0.4, seed=3)
    batched = DGNNMethod(path).choose(inst, rounds, np.random.default_rng(0)).scores
    weights = Weights.load(path)
    for b in range(inst.batch):
        robots = [RobotDGNN(weights, inst.costs[b, i]) for i in range(inst.robots)]
        for _ in range(rounds):
            sent = [r.message() for r in robots]
            for i, r in enumerate(robots):
                r.step([sent[k] for k in range(inst.robots) if inst.adjacency[b, i, k] and k != i])
        alone = np.stack([r.scores() for r in robots])
        np.testing.assert_allclose(alone, batched[b], atol=2e-4)


@pytest.mark.parametrize("family", ["sqdist", "uniform"])
def test_model_for_rounds_picks_the_family(family):
    for rounds in sorted({r for f, r, *_ in PINNED.values() if f == family}):
        model = read_model_file(model_for_rounds(rounds, family))
        assert (model_family(model), model.config.rounds) == (family, rounds)


def test_every_round_count_has_a_squared_distance_model():
    assert {r for f, r, *_ in PINNED.values() if f == "sqdist"} >= {1, 2, 3, 4, 5}
    assert ("uniform", 5) in {(f, r) for f, r, *_ in PINNED.values()}


def run_assign(tmp_path, inst: Instances, rounds: int) -> tuple[subprocess.CompletedProcess, np.ndarray]:
    inst.save(tmp_path / "x.npz")
    run = subprocess.run([sys.executable, "-m", "fleet.cli", "assign", "--method", "dgnn", "--rounds", str(rounds),
                          "--in", str(tmp_path / "x.npz"), "--out", str(tmp_path / "y.npz"), "--no-resolve"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    with np.load(tmp_path / "y.npz") as out:
        return run, out["scores"]


def expected_scores(inst: Instances, rounds: int, family: str) -> np.ndarray:
    return DGNNMethod(model_for_rounds(rounds, family)).choose(inst, rounds, np.random.default_rng(0)).scores


def test_fleet_assign_uses_the_model_of_the_instances_cost_family(tmp_path):
    inst, _ = generate(4, 8, cost="uniform", density=0.5, seed=12)
    assert inst.cost_family == "uniform"
    run, scores = run_assign(tmp_path, inst, 5)
    np.testing.assert_allclose(scores, expected_scores(inst, 5, "uniform"), atol=1e-6)
    assert "cost_family" not in run.stderr
    assert np.abs(scores - expected_scores(inst, 5, "sqdist")).max() > 1e-3  # the two models differ here


def test_an_unknown_family_falls_back_to_sqdist_with_a_notice(tmp_path):
    inst, _ = generate(4, 8, cost="uniform", density=0.5, seed=12)
    inst.cost_family = "euros"
    run, scores = run_assign(tmp_path, inst, 3)
    np.testing.assert_allclose(scores, expected_scores(inst, 3, "sqdist"), atol=1e-6)
    assert "unknown cost_family 'euros'" in run.stderr and "sqdist" in run.stderr


def test_a_missing_family_falls_back_to_sqdist_with_one_notice(monkeypatch, capsys):
    import fleet.modelfile

    monkeypatch.setattr(fleet.modelfile, "_NOTICED", set())
    inst, _ = generate(3, 6, cost="uniform", density=0.5, seed=13)
    inst.cost_family = None
    method = DGNNMethod()
    scores = method.choose(inst, 4, np.random.default_rng(0)).scores
    again = method.choose(inst, 4, np.random.default_rng(0)).scores
    np.testing.assert_array_equal(scores, expected_scores(inst, 4, "sqdist"))
    np.testing.assert_array_equal(scores, again)
    err = capsys.readouterr().err
    assert err.count("no cost_family") == 1 and "sqdist" in err


def test_fleet_eval_uses_the_model_of_the_test_sets_family():
    from fleet.evaluate import evaluate_models, make_test_sets

    sets = make_test_sets((6,), ((0.4, 0.6),), 20, "uniform", seed=5)
    default, = evaluate_models({"default": None}, sets, with_limit=False)
    uniform, = evaluate_models({"u": shipped_models()["uniform"]}, sets, with_limit=False)
    sqdist, = evaluate_models({"s": shipped_models()["default"]}, sets, with_limit=False)
    assert (default.f1, default.gap_percent) == (uniform.f1, uniform.gap_percent)
    assert (default.f1, default.gap_percent) != (sqdist.f1, sqdist.gap_percent)
