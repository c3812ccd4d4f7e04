"""The decentralization contract: the batched model is exactly what robots compute apart."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from fleet.instances import generate, hops
from fleet.model import DGNNGA, from_model_file, to_model_file
from fleet.modelconfig import VARIANTS, ModelConfig
from fleet.robot import RobotDGNN, Weights, keep_edges

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs" / "model"

# Options no named variant uses, each run apart against batched too.
OPTION_SETS = {
    "fleet-res-norm": ModelConfig(**{**VARIANTS["fleet-res"].to_dict(), "norm": True}),
    "paper-norm": ModelConfig(norm=True),
    "meanmax-res-norm": ModelConfig(**{**VARIANTS["fleet-res"].to_dict(), "aggregate": "meanmax", "norm": True}),
    "claims-res-att": ModelConfig(**{**VARIANTS["fleet-res-att"].to_dict(), "claims": 1}),
    "claims-wide": ModelConfig(**{**VARIANTS["fleet-claims"].to_dict(), "hidden": 48}),
}
ALL_CONFIGS = {**VARIANTS, **OPTION_SETS}


def make_model(cfg: ModelConfig, seed: int = 0) -> DGNNGA:
    torch.manual_seed(seed)
    model = DGNNGA(cfg).double().eval()
    # Random init leaves many units dead at zero inputs; a wider spread exercises every path.
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))
            p.copy_(p.float().double())  # model files store float32: make the weights exactly that
    return model


def batched_logits(model: DGNNGA, inst) -> np.ndarray:
    kept = torch.from_numpy(keep_edges(inst.costs, model.cfg.edges_per_robot))
    with torch.no_grad():
        return model(torch.from_numpy(inst.costs), torch.from_numpy(inst.adjacency), kept).numpy()


def per_robot_logits(weights: Weights, costs: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
    """Each robot runs alone and only reads the messages of its neighbours, round by round."""
    n = costs.shape[0]
    robots = [RobotDGNN(weights, costs[i]) for i in range(n)]
    for _ in range(weights.config.rounds):
        published = [r.message() for r in robots]
        for i, r in enumerate(robots):
            r.step([published[k] for k in range(n) if adjacency[i, k] and k != i])
    return np.stack([r.logits() for r in robots])


@pytest.mark.parametrize("variant", sorted(ALL_CONFIGS))
@pytest.mark.parametrize("robots,goals,k", [(6, 6, 10), (8, 11, 5)])
def test_batched_equals_per_robot(variant, robots, goals, k):
    for cost, scale in (("sqdist", 50.0), ("uniform", 1.0)):
        # Messages travel as float32 (the wire format): keep activations O(1) like a trained model's.
        cfg = ModelConfig(**{**ALL_CONFIGS[variant].to_dict(), "edges_per_robot": k, "rounds": 3, "cost_scale": scale})
        model = make_model(cfg)
        weights = Weights(to_model_file(model))
        inst, _ = generate(3, robots, goals, cost=cost, density=(0.2, 0.7), seed=3)
        batched = batched_logits(model, inst)
        for b in range(inst.batch):
            alone = per_robot_logits(weights, inst.costs[b], inst.adjacency[b])
            np.testing.assert_allclose(batched[b], alone, atol=1e-5, rtol=0)


@pytest.mark.parametrize("variant", ["fleet", "fleet-res-norm", "fleet-claims3"])
def test_locality_far_robots_do_not_matter_but_neighbours_do(variant):
    cfg = ModelConfig(**{**ALL_CONFIGS[variant].to_dict(), "rounds": 2})
    model = make_model(cfg, seed=1)
    # A path graph 0-1-2-3-4-5: robot 0 is 3+ hops from robots 3, 4, 5.
    n = 6
    adj = np.eye(n, dtype=bool)
    for i in range(n - 1):
        adj[i, i + 1] = adj[i + 1, i] = True
    rng = np.random.default_rng(0)
    costs = rng.uniform(1, 10, size=(1, n, n))
    from fleet.instances import Instances

    base = batched_logits(model, Instances(costs, adj[None]))[0, 0]
    far = costs.copy()
    far[0, 3:] = rng.uniform(1, 10, size=(3, n))
    assert hops(adj[None])[0, 0, 3] > cfg.rounds
    np.testing.assert_allclose(batched_logits(model, Instances(far, adj[None]))[0, 0], base, atol=1e-12)
    near = costs.copy()
    near[0, 1] = rng.uniform(1, 10, size=n)
    assert np.abs(batched_logits(model, Instances(near, adj[None]))[0, 0] - base).max() > 1e-6


@pytest.mark.parametrize("variant", ["paper", "fleet", "fleet-res", "fleet-res-norm", "fleet-claims3"])
def test_permutation_equivariance(variant):
    cfg = ALL_CONFIGS[variant]
    model = make_model(cfg, seed=2)
    inst, _ = generate(2, 7, cost="uniform", density=0.5, seed=5)
    kept = keep_edges(inst.costs, cfg.edges_per_robot)
    logits = batched_logits(model, inst)
    dense = np.full(inst.costs.shape, np.nan)
    np.put_along_axis(dense, kept, logits, axis=2)
    rng = np.random.default_rng(1)
    pr, pg = rng.permutation(7), rng.permutation(7)
    from fleet.instances import Instances

    perm = Instances(inst.costs[:, pr][:, :, pg], inst.adjacency[:, pr][:, :, pr])
    logits_p = batched_logits(model, perm)
    dense_p = np.full(perm.costs.shape, np.nan)
    np.put_along_axis(dense_p, keep_edges(perm.costs, cfg.edges_per_robot), logits_p, axis=2)
    np.testing.assert_allclose(dense_p, dense[:, pr][:, :, pg], atol=1e-9)


@pytest.mark.parametrize("shape", [(1, 5, 5), (4, 10, 10), (3, 12, 20)])
def test_shapes_hold_for_several_batch_shapes(shape):
    b, n, m = shape
    for cfg in VARIANTS.values():
        model = DGNNGA(cfg)
        costs = torch.rand(b, n, m)
        adj = torch.ones(b, n, n, dtype=torch.bool)
        kept = torch.from_numpy(keep_edges(costs.numpy(), cfg.edges_per_robot))
        assert model(costs, adj, kept).shape == (b, n, min(m, cfg.edges_per_robot))


def test_dropped_link_is_a_smaller_neighbourhood():
    """A round where a neighbour's message is missing equals the batched model on a graph without
    that link, for that robot in that round (here: a single-round model)."""
    cfg = ModelConfig(**{**VARIANTS["fleet"].to_dict(), "rounds": 1})
    model = make_model(cfg, seed=4)
    weights = Weights(to_model_file(model))
    inst, _ = generate(1, 5, density=1.0, seed=9)
    robot = RobotDGNN(weights, inst.costs[0, 0])
    others = [RobotDGNN(weights, inst.costs[0, i]) for i in range(1, 5)]
    robot.message()
    robot.step([o.message() for o in others[1:]])  # robot 1's message was lost
    adj = inst.adjacency.copy()
    adj[0, 0, 1] = adj[0, 1, 0] = False
    from fleet.instances import Instances

    expected = batched_logits(model, Instances(inst.costs, adj))[0, 0]
    np.testing.assert_allclose(robot.logits(), expected, atol=1e-9)


def test_model_file_round_trip(tmp_path):
    model = make_model(VARIANTS["fleet"], seed=3).float()
    to_model_file(model, {"note": "x"}).save(tmp_path / "m.npz")
    from fleet.modelfile import read_model_file

    again = from_model_file(read_model_file(tmp_path / "m.npz"))
    for (k, a), (_, b) in zip(model.state_dict().items(), again.state_dict().items(), strict=True):
        assert torch.equal(a, b), k


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_config_files_mirror_the_dataclass(name):
    data = json.loads((CONFIG_DIR / f"{name}.json").read_text())
    assert data == VARIANTS[name].to_dict()  # every field written out: the file is the whole configuration


def test_unknown_config_key_is_rejected():
    with pytest.raises(ValueError, match="unknown"):
        ModelConfig.from_dict({"features": 8, "colour": "red"})


@pytest.mark.parametrize("variant", ["fleet", "meanmax-res-norm", "fleet-att"])
def test_training_and_inference_paths_agree(variant):
    """neighbour_max has a memory-lean inference path; both must compute the same thing."""
    model = make_model(ALL_CONFIGS[variant], seed=5)
    inst, _ = generate(3, 9, cost="uniform", density=0.4, seed=2)
    kept = torch.from_numpy(keep_edges(inst.costs, model.cfg.edges_per_robot))
    args = (torch.from_numpy(inst.costs), torch.from_numpy(inst.adjacency), kept)
    with torch.no_grad():
        lean = model(*args)
    full = model(*args)
    assert full.requires_grad
    np.testing.assert_allclose(full.detach().numpy(), lean.numpy(), atol=1e-10)


def test_residual_and_norm_change_the_computation():
    """The options are live in both implementations (a flag that did nothing would pass the
    equivalence test above)."""
    inst, _ = generate(1, 6, density=0.5, seed=1)
    base = ModelConfig(**{**VARIANTS["fleet"].to_dict(), "rounds": 2})
    outs = {}
    for name, extra in (("plain", {}), ("residual", {"residual": True}), ("norm", {"norm": True})):
        model = make_model(ModelConfig(**{**base.to_dict(), **extra}), seed=7)
        outs[name] = per_robot_logits(Weights(to_model_file(model)), inst.costs[0], inst.adjacency[0])
    assert np.abs(outs["plain"] - outs["residual"]).max() > 1e-3
    assert np.abs(outs["plain"] - outs["norm"]).max() > 1e-3


def test_a_wider_hidden_layer_widens_every_phi_but_not_the_message():
    cfg = ModelConfig(**{**VARIANTS["fleet-claims"].to_dict(), "rounds": 2, "hidden": 48})
    model = make_model(cfg)
    hidden = {name: mod[0].out_features for name, mod in model.named_modules()
              if isinstance(mod, torch.nn.Sequential)}
    assert hidden and set(hidden.values()) == {48}, hidden
    inst, _ = generate(1, 6, density=0.5, seed=1)
    costs = inst.costs[0]
    wide = RobotDGNN(Weights(to_model_file(model)), costs[0])
    narrow = RobotDGNN(Weights(to_model_file(make_model(VARIANTS["fleet-claims"]))), costs[0])
    # What goes on the wire is F wide per kept goal (K = 8 of the 6 goals) whatever the hidden width.
    assert wide.message().embedding.shape == narrow.message().embedding.shape == (6, cfg.features)


def test_a_neighbour_message_that_does_not_fit_is_refused():
    from fleet.robot import RoundMessage

    model = make_model(VARIANTS["fleet-res"], seed=1)
    weights = Weights(to_model_file(model))
    inst, _ = generate(1, 10, density=1.0, seed=2)
    robots = [RobotDGNN(weights, inst.costs[0, i]) for i in range(3)]
    good = robots[1].message()
    robots[0].message()
    k = good.goals.shape[0]
    bad = [RoundMessage(good.goals, good.embedding[:, :5], good.log_costs),  # wrong F
           RoundMessage(good.goals[:-1], good.embedding, good.log_costs),  # K disagree
           RoundMessage(np.full(k, 10, dtype=np.int32), good.embedding, good.log_costs),  # goal outside
           RoundMessage(np.zeros(k, dtype=np.int32), good.embedding, good.log_costs)]  # a goal twice
    for msg in bad:
        with pytest.raises(ValueError):
            robots[0].step([robots[2].message(), msg])


@pytest.mark.parametrize("aggregate", ["meanmax", "meanatt"])
def test_warm_start_from_a_mean_model_computes_the_same(aggregate, tmp_path):
    """--init from a mean model to meanmax / meanatt: the new ACC part starts with zero weight in
    phi_gc, so the widened model computes the source's logits (and then learns to use the part)."""
    import dataclasses

    from fleet.train import init_weights

    base = ModelConfig(**{**VARIANTS["fleet"].to_dict(), "rounds": 2})
    source = make_model(base, seed=4).float()
    to_model_file(source).save(tmp_path / "src.npz")
    widened = DGNNGA(dataclasses.replace(base, aggregate=aggregate)).eval()
    init_weights(widened, tmp_path / "src.npz")
    inst, _ = generate(2, 7, cost="sqdist", density=0.5, seed=6)
    np.testing.assert_allclose(batched_logits(widened.double(), inst), batched_logits(source.double(), inst),
                               atol=1e-6)
