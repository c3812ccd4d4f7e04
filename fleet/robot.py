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

from fleet.modelconfig import CLAIM_CLIP, COMPARE_CLIP, ModelConfig
from fleet.modelfile import ModelFile, read_model_file


@dataclasses.dataclass(frozen=True)
class RoundMessage:
    """What one robot publishes in one round (validated by the wire layer before it gets here)."""

    goals: np.ndarray  # int [K]: the goal indices this robot kept, in its slot order
    embedding: np.ndarray  # float [K, F]: its H_edges for those goals
    log_costs: np.ndarray  # float [K]: log(c + 1e-6) for those goals (used when compare_costs)


def sigmoid(x: np.ndarray) -> np.ndarray:
    """1 / (1 + e^-x) without exp's overflow at large |x| (what scipy's expit computes; importing
    scipy.special would cost every agent 0.2 s of start-up and its memory)."""
    e = np.exp(-np.abs(x))
    return np.where(np.asarray(x) >= 0, 1 / (1 + e), e / (1 + e))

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
    """A model file's weights arranged for fast numpy evaluation of each phi: the first layer's
    matrix is split once, per input, in the order the model feeds them (see `apply`)."""


    def __init__(self, model: ModelFile):
        cfg = self.config = model.config
        self.meta = model.meta
        self._w = model.weights
        self.enc = self._mlp("enc", (cfg.edge_inputs,))
        self.dec = self._mlp("dec", (cfg.features,))
        f = cfg.features
        # The inputs of each phi, in fleet.model's order: gc reads h^g, then each ACC part.
        acc = ((f,) * (1 if cfg.aggregate == "mean" else 2) + ((cfg.compare_inputs,) if cfg.compare_costs else ())
               + ((cfg.claim_inputs,) if cfg.claims else ()))
        inputs = {"ac1": (f, f), "ac2": (f, f), "ac3": (f, f), "gc": (f, *acc), "eu": (f, f, f)}
        self.layers = [{name: self._mlp(f"layers.{i}.{name}", widths) for name, widths in inputs.items()}
                       for i in range(cfg.rounds)]
        if cfg.aggregate == "meanatt":  # the query matrix, transposed for x @ w
            for i, layer in enumerate(self.layers):
                layer["att"] = np.asarray(self._w[f"layers.{i}.att.weight"]).T.copy()
        if cfg.claims:  # the claim scores: weight [F, heads], bias [heads]
            for i, layer in enumerate(self.layers):
                layer["claim"] = (np.asarray(self._w[f"layers.{i}.claim.weight"], dtype=np.float32).copy(),
                                  np.asarray(self._w[f"layers.{i}.claim.bias"], dtype=np.float32).copy())

    def _mlp(self, prefix: str, widths: tuple[int, ...]):
        w = self._w
        if f"{prefix}.weight" in w:  # one linear layer (ablations)
            layers = [(w[f"{prefix}.weight"].T.copy(), w[f"{prefix}.bias"])]
        else:
            layers = [(w[f"{prefix}.0.weight"].T.copy(), w[f"{prefix}.0.bias"]),
                      (w[f"{prefix}.2.weight"].T.copy(), w[f"{prefix}.2.bias"])]
        w1, b1 = layers[0]
        if w1.shape[0] != sum(widths):
            raise ValueError(f"{prefix}: the model file's input width {w1.shape[0]} is not {sum(widths)}")
        cuts = np.cumsum((0,) + widths)
        return ([w1[a:b] for a, b in zip(cuts[:-1], cuts[1:], strict=True)], b1, layers[1:])

    @classmethod
    def load(cls, path=None) -> Weights:
        return cls(read_model_file(path))


def apply(phi, *inputs: np.ndarray) -> np.ndarray:
    """phi(cat(inputs)) without the concatenation (as fleet.model.phi): each input meets its slice of
    the first weight matrix, so a per-robot vector [F] is multiplied once, not once per goal."""
    w1s, b1, rest = phi
    y = b1
    for x, w1 in zip(inputs, w1s, strict=True):
        y = y + x @ w1
    if rest:
        (w2, b2), = rest
        y = np.maximum(y, 0.0) @ w2 + b2
    return y


def layer_norm(x: np.ndarray) -> np.ndarray:
    """numpy twin of fleet.model.layer_norm (one vector at a time, no shared statistics)."""
    mu = x.mean(-1, keepdims=True)
    c = x - mu
    return c / np.sqrt((c * c).mean(-1, keepdims=True) + 1e-5)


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
        self.he = self._update(0.0, apply(weights.enc, edge_features(kept_costs, cfg)), residual=False)  # [K, F]
        self.hg = np.zeros_like(self.he)
        self.hr = np.zeros(cfg.features)
        self.round = 0
        self._h_edges: np.ndarray | None = None
        self._slot_of = np.full(self.goal_count, -1, dtype=np.int64)  # where each goal sits in our slots
        self._slot_of[self.kept] = np.arange(self.kept.shape[0])
        self._match: _Match | None = None  # last round's neighbours' goals, matched to ours

    def _update(self, old, new: np.ndarray, residual: bool | None = None) -> np.ndarray:
        """fleet.model.update: phi's output, plus the old value with `residual`, then the layer norm."""
        out = old + new if (self.cfg.residual if residual is None else residual) else new
        return layer_norm(out) if self.cfg.norm else out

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

    def _heard(self, received: Sequence[RoundMessage]):
        """What the neighbours said about our kept goals: the match of their goals to ours (`_Match`)
        and the sum of their H for each of our goals [K, F]. Vectorized over neighbours: a round at
        N = 200 hears 100+ of them. A neighbour keeps the same goals and log-costs all mission, so
        the match is computed once and reused while the same goals arrive in the same order."""
        k, f = self.he.shape
        if not received:
            self._heard_entries = (np.zeros(0, dtype=np.int64), np.zeros((0, f)), np.zeros((k, 0)))
            self._match = _Match.none(k)
            return self._match, np.zeros((k, f)), np.zeros((0, f))
        try:
            goal_parts = [m.goals for m in received]
            goals = np.concatenate(goal_parts)
            emb = np.concatenate([m.embedding for m in received])
            lcs = np.concatenate([m.log_costs for m in received])
        except (AttributeError, IndexError):  # not arrays (or 0-d): convert, then check the same way
            received = [RoundMessage(np.atleast_1d(np.asarray(m.goals)), np.asarray(m.embedding),
                                     np.atleast_1d(np.asarray(m.log_costs))) for m in received]
            return self._heard(received)
        except ValueError:
            raise ValueError("a neighbour's message does not fit this model (shapes)") from None
        # Each message's shapes are validated on arrival (fleet.wire); here the totals must agree.
        if (goals.ndim != 1 or lcs.shape != goals.shape or emb.ndim != 2 or emb.shape != (goals.size, f)):
            raise ValueError("a neighbour's message does not fit this model (shapes)")
        sizes = list(map(len, goal_parts))
        match = self._match
        if match is None or not match.same(sizes, goals, lcs):
            match = self._match = self._match_goals(sizes, goals, lcs)
        heard_emb = emb[match.ours]
        self._heard_entries = (match.where, heard_emb, match.pick)  # for the attention (meanatt)
        return match, match.pick @ heard_emb, emb

    def _match_goals(self, sizes: list[int], goals: np.ndarray, lcs: np.ndarray) -> _Match:
        k = self.kept.shape[0]
        d = len(sizes)
        goals = goals.astype(np.int64, copy=False)
        if goals.size and (goals.min() < 0 or goals.max() >= self.goal_count):
            raise ValueError("a neighbour's message names a goal outside this goal set")
        owner = np.repeat(np.arange(d), sizes)
        slot = self._slot_of[goals]
        ours = np.flatnonzero(slot >= 0)
        who, where = owner[ours], slot[ours]
        hears = np.zeros((d, k), dtype=bool)
        hears[who, where] = True
        if np.count_nonzero(hears) != ours.size:
            raise ValueError("a neighbour's message names a goal twice")
        nbr_lc = np.zeros((d, k))
        nbr_lc[who, where] = lcs[ours]
        pick = np.zeros((k, ours.size), dtype=np.float32)  # 0/1: exact in any product; keeps H's float32 sums
        pick[where, np.arange(ours.size)] = 1.0
        compare = comparison_features(self.lc, nbr_lc.T, hears.T, d) if self.cfg.compare_costs else None
        if self.cfg.claims and min(sizes) < 1:
            raise ValueError("a neighbour's message keeps no goal")
        starts = np.cumsum([0] + sizes[:-1])
        # For the claims: our entries slot after slot, where each slot's run starts, which slots have one.
        order = np.argsort(where, kind="stable")
        slots, slot_starts = np.unique(where[order], return_index=True)
        cheaper = (lcs[ours] - self.lc[where]) < 0  # as comparison_features tells a cheaper neighbour
        row_size = sizes[0] if all(size == sizes[0] for size in sizes) else 0
        return _Match(sizes, goals.copy(), lcs.copy(), ours, where, pick, 1.0 + hears.sum(0), compare, starts,
                      owner, row_size, ours[order], slots, slot_starts, cheaper[order].astype(np.float32))

    def _claims(self, claim, match: _Match, emb: np.ndarray, own_h: np.ndarray) -> np.ndarray:
        """claims (fleet.model.claim_features): our claim on each kept goal and our neighbours' (summed,
        summed over the cheaper, the largest), each claim the softmax of a score over its robot's row.
        Heads first and in float32, as the messages (and the batched model) are; the scores clipped
        as the batched model clips them, so that no shift by a row's largest is needed."""
        w, b = claim  # float32 [heads, F], [heads]
        own = softmax(np.clip(w @ own_h.T + b[:, None], -CLAIM_CLIP, CLAIM_CLIP))  # [heads, K]
        heads, k = own.shape
        out = np.zeros((heads, k, 4))
        out[..., 0] = own
        if match.sizes:
            e = np.exp(np.clip(w @ emb.T + b[:, None], -CLAIM_CLIP, CLAIM_CLIP))  # every entry heard [heads, E]
            if match.row_size:  # every message keeps as many goals: a [heads, D, K] block
                total = e.reshape(heads, -1, match.row_size).sum(-1)[:, match.owner]
            else:
                total = np.add.reduceat(e, match.starts, axis=1)[:, match.owner]
            p = (e / total)[:, match.by_slot]  # [heads, E'], the entries for our goals, slot after slot
            slots, seg = match.slots, match.slot_starts
            out[:, slots, 1] = np.add.reduceat(p, seg, axis=1)
            out[:, slots, 2] = np.add.reduceat(p * match.cheaper, seg, axis=1)
            out[:, slots, 3] = np.maximum.reduceat(p, seg, axis=1)
        # [heads, K, 4] -> [K, 4 heads]: head after head, as the batched model concatenates them.
        return out.transpose(1, 0, 2).reshape(k, 4 * heads)

    def _attend(self, query: np.ndarray, own_h: np.ndarray) -> np.ndarray:
        """meanatt: per kept goal, the softmax(q . H / sqrt F)-weighted sum of our H and the H of the
        neighbours that keep it (fleet.model.attend), from the entries `_heard` matched. The softmax
        is shifted by each goal's largest logit, as the batched model does (exp stays <= 1)."""
        where, emb, pick = self._heard_entries
        f = own_h.shape[1]
        own_l = (query * own_h).sum(-1) / np.sqrt(f)  # [K]
        nbr_l = (query[where] * emb).sum(-1) / np.sqrt(f)  # [E]
        top = own_l.copy()
        np.maximum.at(top, where, nbr_l)
        own_w, nbr_w = np.exp(own_l - top), np.exp(nbr_l - top[where])
        total = own_w + pick @ nbr_w
        return (own_w[:, None] * own_h + pick @ (nbr_w[:, None] * emb)) / total[:, None]

    def _neighbour_max(self, received: Sequence[RoundMessage], own_h: np.ndarray) -> np.ndarray:
        """meanmax: per kept goal, the max of our H and of the neighbours that keep it."""
        top = own_h.copy()
        slot_of = {int(g): a for a, g in enumerate(self.kept)}
        for m in received:
            for c, g in enumerate(np.asarray(m.goals).tolist()):
                a = slot_of.get(g)
                if a is not None:
                    top[a] = np.maximum(top[a], m.embedding[c])
        return top

    def step(self, received: Sequence[RoundMessage]) -> None:
        """Finish the round with the neighbours' messages of this round (own message excluded)."""
        if self._h_edges is None:
            self.message()
        cfg = self.cfg
        layer = self.w.layers[self.round]
        own_h = self._h_edges
        match, h_sum, emb = self._heard(received)
        parts = [(own_h + h_sum) / match.count[:, None]]
        if cfg.aggregate == "meanmax":
            parts.append(self._neighbour_max(received, own_h))
        elif cfg.aggregate == "meanatt":
            parts.append(self._attend(self.he @ layer["att"], own_h))
        if cfg.compare_costs:
            parts.append(match.compare)
        if cfg.claims:
            parts.append(self._claims(layer["claim"], match, emb, own_h))
        msg = apply(layer["ac1"], self.hg, self.he)
        hr_new = self._update(self.hr, apply(layer["ac2"], self.hr, msg.mean(0)))
        self.hg = self._update(self.hg, apply(layer["gc"], self.hg, *parts))
        self.hr = hr_new
        self.he = self._update(self.he, apply(layer["eu"], self.he, self.hr, self.hg))
        self.round += 1
        self._h_edges = None

    def logits(self) -> np.ndarray:
        """Decoder logits for the kept goals [K]."""
        return apply(self.w.dec, self.he)[:, 0]

    def scores(self) -> np.ndarray:
        """s_ij over all M goals: sigmoid of the decoder, 0 on goals this robot did not keep."""
        out = np.zeros(self.goal_count)
        out[self.kept] = sigmoid(self.logits())
        return out

    def choice(self) -> int:
        """The robot's own decision: its highest-scoring goal."""
        return int(self.kept[int(np.argmax(self.logits()))])


@dataclasses.dataclass(frozen=True)
class _Match:
    """The neighbours' goals matched to one robot's kept goals, with what follows from them alone."""

    sizes: list[int]  # goals per message, in the order received
    goals: np.ndarray  # int [E]: every goal heard, message after message
    log_costs: np.ndarray  # float [E]: their log-costs
    ours: np.ndarray  # int [E']: the entries that name one of our kept goals
    where: np.ndarray  # int [E']: which of our slots each names
    pick: np.ndarray  # float [K, E']: one-hot, slot <- entry (sums the entries' H per slot)
    count: np.ndarray  # float [K]: 1 + the neighbours keeping each slot's goal (the mean's divisor)
    compare: np.ndarray | None  # float [K, compare_inputs] (compare_costs), else None
    starts: np.ndarray  # int [D]: where each message's entries start
    owner: np.ndarray  # int [E]: which message each entry came from
    row_size: int  # the goals every message keeps when they all keep as many, else 0
    by_slot: np.ndarray  # int [E']: `ours`, ordered by the slot each names
    slots: np.ndarray  # int: the slots some neighbour keeps, increasing
    slot_starts: np.ndarray  # int: where each of those slots' entries start in `by_slot`
    cheaper: np.ndarray  # float [E'] 0/1, in `by_slot` order: the entry's robot is cheaper for the goal

    @classmethod
    def none(cls, k: int) -> _Match:
        empty = np.zeros(0, dtype=np.int64)
        return cls([], empty, np.zeros(0), empty, empty, np.zeros((k, 0)), np.ones(k),
                   comparison_features(np.zeros(k), np.zeros((k, 0)), np.zeros((k, 0), dtype=bool), 0),
                   empty, empty, 0, empty, empty, empty, np.zeros(0))

    def same(self, sizes: list[int], goals: np.ndarray, log_costs: np.ndarray) -> bool:
        return sizes == self.sizes and np.array_equal(goals, self.goals) and np.array_equal(log_costs, self.log_costs)


def softmax(x: np.ndarray) -> np.ndarray:
    """Over the last axis."""
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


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
