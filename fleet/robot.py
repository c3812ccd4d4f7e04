"""DGNN-GA for one robot, in numpy: what an agent on a drone runs.

This is the same computation as `fleet.model.DGNNGA`, written for a single robot that only knows
its own costs and what its neighbours published. A round is:

    msg = robot.message()         # publish: goal ids, H_edges [K, F], log-costs [K]
    robot.step(received)          # the neighbours' messages of the same round (not our own)

After `rounds` steps, `robot.scores()` are the decoder's s_ij over all M goals (0 on goals it did
not keep) and `robot.choice()` its best goal. A neighbour whose message did not arrive simply is
not in `received`: the round goes on without it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from fleet.modelconfig import COMPARE_CLIP, ModelConfig
from fleet.modelfile import ModelFile, read_model_file


@dataclasses.dataclass(frozen=True)
class RoundMessage:
    """What one robot publishes in one round (validated by the wire layer before it gets here)."""

    goals: np.ndarray  # int [K]: the goal indices this robot kept, in its slot order
    embedding: np.ndarray  # float [K, F]: its H_edges for those goals
    log_costs: np.ndarray  # float [K]: log(c + 1e-6) for those goals (used when compare_costs)


def keep_edges(costs: np.ndarray, k: int) -> np.ndarray:
    """Each robot's K cheapest goals, cheapest first (ties by goal index): int [..., K]."""
    k = min(k, costs.shape[-1])
    return np.argsort(costs, axis=-1, kind="stable")[..., :k]


def log_costs(costs: np.ndarray) -> np.ndarray:
    """The log-cost a robot publishes; eps is absolute so that two robots' values compare exactly."""
    return np.log(costs + 1e-6)


def edge_features(kept_costs: np.ndarray, cfg: ModelConfig) -> np.ndarray:
    """Encoder inputs from one robot's own sorted kept costs [K] -> [K, edge_inputs] (see fleet.model)."""
    if cfg.edge_features == "cost":
        return (kept_costs / cfg.cost_scale)[:, None]
    k = kept_costs.shape[0]
    lc = log_costs(kept_costs)
    second = lc[1] if k > 1 else lc[0]
    rank = np.arange(k, dtype=np.float64) / max(k - 1, 1)
    return np.stack([lc - lc[0], lc - second, rank, lc - lc.mean(), kept_costs / (kept_costs.mean() + 1e-6)], -1)


class Weights:
    """A model file's weights arranged for fast numpy evaluation of each phi."""

    def __init__(self, model: ModelFile):
        self.config = model.config
        self.meta = model.meta
        self._w = model.weights
        self.enc = self._mlp("enc")
        self.dec = self._mlp("dec")
        self.layers = [{name: self._mlp(f"layers.{i}.{name}") for name in ("ac1", "ac2", "ac3", "gc", "eu")}
                       for i in range(model.config.rounds)]

    def _mlp(self, prefix: str):
        w = self._w
        if f"{prefix}.weight" in w:  # one linear layer (ablations)
            return ((w[f"{prefix}.weight"].T.copy(), w[f"{prefix}.bias"]),)
        return ((w[f"{prefix}.0.weight"].T.copy(), w[f"{prefix}.0.bias"]),
                (w[f"{prefix}.2.weight"].T.copy(), w[f"{prefix}.2.bias"]))

    @classmethod
    def load(cls, path=None) -> Weights:
        return cls(read_model_file(path))


def apply(phi, *inputs: np.ndarray) -> np.ndarray:
    """phi(cat(inputs)) without the concatenation (as fleet.model.phi): each input meets its slice of
    the first weight matrix, so a per-robot vector [F] is multiplied once, not once per goal."""
    (w1, b1), *rest = phi
    y, start = b1, 0
    for x in inputs:
        width = x.shape[-1]
        y = y + x @ w1[start:start + width]
        start += width
    if rest:
        (w2, b2), = rest
        y = np.maximum(y, 0.0) @ w2 + b2
    return y


class RobotDGNN:
    """One robot's side of DGNN-GA for one goal set."""

    def __init__(self, weights: Weights, costs: np.ndarray):
        costs = np.asarray(costs, dtype=np.float64)
        if costs.ndim != 1 or costs.size < 1 or not np.isfinite(costs).all() or (costs < 0).any():
            raise ValueError("a robot's costs must be a non-empty 1-D array of finite non-negative numbers")
        self.w = weights
        cfg = self.cfg = weights.config
        self.goal_count = costs.shape[0]
        self.kept = keep_edges(costs, cfg.edges_per_robot)
        kept_costs = costs[self.kept]
        self.lc = log_costs(kept_costs)
        self.he = apply(weights.enc, edge_features(kept_costs, cfg))  # [K, F]
        self.hg = np.zeros_like(self.he)
        self.hr = np.zeros(cfg.features)
        self.round = 0
        self._h_edges: np.ndarray | None = None

    @property
    def rounds(self) -> int:
        return self.cfg.rounds

    @property
    def done(self) -> bool:
        return self.round >= self.cfg.rounds

    def message(self) -> RoundMessage:
        """This round's message (H_edges of eq. 7 for the kept goals)."""
        if self.done:
            raise RuntimeError("all rounds are done")
        layer = self.w.layers[self.round]
        self._h_edges = apply(layer["ac3"], self.hr, self.he)
        return RoundMessage(self.kept.astype(np.int32), self._h_edges.astype(np.float32),
                            self.lc.astype(np.float32))

    def step(self, received: Sequence[RoundMessage]) -> None:
        """Finish the round with the neighbours' messages of this round (own message excluded)."""
        if self._h_edges is None:
            self.message()
        cfg = self.cfg
        layer = self.w.layers[self.round]
        k, f = self.he.shape
        own_h = self._h_edges
        # f_map: for each of our goals, where a neighbour published it (-1: it does not keep it).
        d = len(received)
        if d:
            goals = [np.asarray(m.goals, dtype=np.int64) for m in received]
            sizes = [g.shape[0] for g in goals]
            for g, m in zip(goals, received, strict=True):
                if g.ndim != 1 or m.embedding.shape != (g.shape[0], f) or m.log_costs.shape != g.shape:
                    raise ValueError("a neighbour's message does not fit this model (shapes)")
            flat_goals = np.concatenate(goals)
            if ((flat_goals < 0) | (flat_goals >= self.goal_count)).any():
                raise ValueError("a neighbour's message names a goal outside this goal set")
            owner = np.repeat(np.arange(d), sizes)
            lookup = np.full((d, self.goal_count), -1, dtype=np.int64)
            lookup[owner, flat_goals] = np.arange(flat_goals.shape[0])
            at = lookup[:, self.kept]  # [D, K]
            hears = at >= 0
            nbr_h = np.concatenate([m.embedding for m in received])[at]  # [D, K, F]; -1 rows masked below
            nbr_h[~hears] = 0.0
            nbr_lc = np.concatenate([m.log_costs for m in received])[at]
        else:
            hears = np.zeros((0, k), dtype=bool)
            nbr_h = np.zeros((0, k, f))
            nbr_lc = np.zeros((0, k))
        parts = [(own_h + nbr_h.sum(0)) / (1.0 + hears.sum(0))[:, None]]
        if cfg.aggregate == "meanmax":
            parts.append(np.maximum(own_h, np.where(hears[..., None], nbr_h, -np.inf).max(0)) if d else own_h)
        if cfg.compare_costs:
            parts.append(comparison_features(self.lc, nbr_lc.T, hears.T, d))
        msg = apply(layer["ac1"], self.hg, self.he)
        hr_new = apply(layer["ac2"], self.hr, msg.mean(0))
        self.hg = apply(layer["gc"], self.hg, *parts)
        self.hr = hr_new
        self.he = apply(layer["eu"], self.he, self.hr, self.hg)
        self.round += 1
        self._h_edges = None

    def logits(self) -> np.ndarray:
        """Decoder logits for the kept goals [K]."""
        return apply(self.w.dec, self.he)[:, 0]

    def scores(self) -> np.ndarray:
        """s_ij over all M goals: sigmoid of the decoder, 0 on goals this robot did not keep."""
        out = np.zeros(self.goal_count)
        out[self.kept] = 1.0 / (1.0 + np.exp(-self.logits()))
        return out

    def choice(self) -> int:
        """The robot's own decision: its highest-scoring goal."""
        return int(self.kept[int(np.argmax(self.logits()))])


def comparison_features(own_lc: np.ndarray, nbr_lc: np.ndarray, others: np.ndarray, degree: int) -> np.ndarray:
    """numpy twin of fleet.model.comparison_features for one robot: own_lc [K], nbr_lc and others [K, D]."""
    cnt = others.sum(-1).astype(np.float64)
    diff = nbr_lc - own_lc[:, None]
    closer = ((diff < 0) & others).sum(-1)
    if others.shape[1]:
        margin = np.clip(np.where(others, diff, COMPARE_CLIP), -COMPARE_CLIP, COMPARE_CLIP).min(-1)
    else:
        margin = np.full(own_lc.shape, COMPARE_CLIP)
    return np.stack([(cnt > 0).astype(np.float64), closer / np.maximum(cnt, 1), margin / COMPARE_CLIP,
                     cnt / max(degree, 1)], -1)
