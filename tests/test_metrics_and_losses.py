"""F1, E % and the training losses on hand-computed cases; a tiny training run learns."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from fleet.metrics import assignment_cost, complete_on_the_way, f1_score, gap_percent
from fleet.modelconfig import VARIANTS, ModelConfig
from fleet.train import Dataset, TrainConfig, loss_terms, make_datasets, matching_loss, train


def test_f1_hand_case():
    label = np.array([[1, 0], [0, 1]], dtype=bool)
    pred = np.array([[1, 1], [0, 0]], dtype=bool)  # tp 1, fp 1, fn 1
    assert f1_score(pred, label) == pytest.approx(0.5)
    assert f1_score(label, label) == 1.0
    assert f1_score(~label, label) == 0.0


def test_gap_percent_hand_case():
    costs = np.array([[[1.0, 4.0], [4.0, 1.0]]])
    optimal = np.array([[0, 1]])
    assert gap_percent(costs, np.array([[1, 0]]), optimal).tolist() == [300.0]
    assert gap_percent(costs, optimal, optimal).tolist() == [0.0]


def test_gap_never_counts_a_goal_twice():
    """Two robots on one goal: the cheaper keeps it, the other drives to the free goal."""
    costs = np.array([[[1.0, 3.0], [2.0, 10.0]]])
    optimal = np.array([[1, 0]])  # 3 + 2 = 5
    done = complete_on_the_way(np.array([[0, 0]]), costs)
    assert done.tolist() == [[0, 1]]
    assert assignment_cost(costs, done).tolist() == [11.0]
    assert gap_percent(costs, np.array([[0, 0]]), optimal)[0] == pytest.approx(120.0)


def test_matching_loss_hand_cases():
    perm = torch.eye(3)[None]
    assert float(matching_loss(perm, "paper")) == pytest.approx(0.0, abs=1e-5)
    zeros = torch.zeros(1, 3, 3)
    # All four norms are ||1_3|| = sqrt(3): L_m = 0.5 (2 sqrt 3) + 0.5 (2 sqrt 3) = 2 sqrt 3.
    assert float(matching_loss(zeros, "paper")) == pytest.approx(2 * math.sqrt(3), rel=1e-5)
    assert float(matching_loss(zeros, "rms")) == pytest.approx(2.0, rel=1e-5)
    assert float(matching_loss(zeros, "none")) == 0.0


def test_balanced_bce_hand_case():
    cfg = TrainConfig(alpha=0.9, beta=1.0, matching="none")
    logits = torch.tensor([[[0.0, 0.0], [0.0, 0.0]]])
    data = Dataset(torch.ones(1, 2, 2), torch.ones(1, 2, 2, dtype=torch.bool), torch.tensor([[[0, 1], [0, 1]]]),
                   torch.tensor([[[True, False], [False, True]]]))
    # Every score is 0.5: each positive costs 0.9 ln 2, each negative 0.1 ln 2; mean over 4 edges.
    expected = (2 * 0.9 + 2 * 0.1) * math.log(2) / 4
    assert float(loss_terms(logits, data, cfg)["loss"]) == pytest.approx(expected, rel=1e-6)


def test_tiny_training_run_beats_the_cheapest_goal_and_writes_its_files(tmp_path):
    cfg = TrainConfig(robots=(5,), graphs=1000, epochs=8, batch=50, val_graphs=200, cost="sqdist", row_ce=0.5,
                      threads=1)
    # The shipped configuration, smaller (fleet-res, without the claims, reached 0.625: too near the bar).
    model_cfg = ModelConfig(**{**VARIANTS["fleet-claims"].to_dict(), "features": 16, "rounds": 2})
    meta = train(model_cfg, cfg, tmp_path / "m.npz")
    lines = [json.loads(x) for x in (tmp_path / "m.metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == list(range(1, 9))
    assert lines[-1]["loss"] < lines[0]["loss"]
    # The bar is a robot that just takes its cheapest goal, on the same validation set (0.55 here;
    # these two seconds of training reach 0.687): training on wrong labels, or not at all, stays below it.
    val, = make_datasets(cfg, model_cfg.edges_per_robot, cfg.val_graphs, cfg.seed + 1)
    cheapest = float((val.label.float().argmax(-1) == val.costs.argmin(-1)).float().mean())
    assert 0.5 < cheapest < 0.6
    assert lines[-1]["val_acc_n5"] > cheapest + 0.06, (lines[-1]["val_acc_n5"], cheapest)
    assert (tmp_path / "m.npz").exists() and (tmp_path / "m.ckpt").exists()
    assert meta["epochs_done"] == 8


def test_local_labels_are_the_information_limit():
    from fleet.evaluate import information_limit
    from fleet.instances import generate

    inst, _ = generate(6, 8, density=0.3, seed=4)
    data = Dataset.build(inst, 8, local_rounds=2)
    np.testing.assert_array_equal(data.label.numpy().argmax(-1), information_limit(inst, 2))
    assert (data.label.numpy().sum(-1) == 1).all()


def test_training_resumes_from_its_checkpoint(tmp_path):
    model_cfg = ModelConfig(**{**VARIANTS["paper"].to_dict(), "features": 8, "rounds": 1})
    train(model_cfg, TrainConfig(robots=(4,), graphs=100, epochs=2, batch=50, val_graphs=20), tmp_path / "m.npz")
    # Same config with more epochs is a different config: resuming it must be refused...
    from fleet.errors import FleetError

    with pytest.raises(FleetError, match="another configuration"):
        train(model_cfg, TrainConfig(robots=(4,), graphs=100, epochs=3, batch=50, val_graphs=20),
              tmp_path / "m.npz", resume=True)
    # ...while resuming the same one after an interruption continues where it stopped.
    full = TrainConfig(robots=(4,), graphs=100, epochs=3, batch=50, val_graphs=20)

    def interrupt(done, total, info):
        if info["epoch"] == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(model_cfg, full, tmp_path / "r.npz", progress=interrupt)
    meta = train(model_cfg, full, tmp_path / "r.npz", resume=True)
    assert meta["epochs_done"] == 3
    epochs = [json.loads(x)["epoch"] for x in (tmp_path / "r.metrics.jsonl").read_text().splitlines()]
    assert epochs == [1, 2, 3]
