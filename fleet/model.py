"""DGNN-GA (section IV of the paper), batched over instances but decentralized by construction.

Every robot i keeps its own copy of everything it reasons about: its node embedding h_i^r, its
copy h_ij^g of each goal embedding and its edge embeddings h_ij^e, for the K goals it keeps (its
K cheapest, which it can compute from its own costs). The only operation that reads another
robot's state is the agent communication convolution (ACC), and it reads only what that robot
would publish in the round (its H_edges, and with `compare_costs` its log-costs), and only over
the communication adjacency. `fleet.robot` is the same computation for one robot, in numpy.

Tensor names: B instances, N robots, M goals, K kept goals per robot, F features.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from fleet.modelconfig import CLAIM_CLIP, COMPARE_CLIP, ModelConfig
from fleet.modelfile import ModelFile, read_model_file


def log_costs(costs: torch.Tensor) -> torch.Tensor:
    """torch twin of fleet.robot.log_costs."""
    return torch.log(costs + 1e-6)


def edge_features(kept_costs: torch.Tensor, cfg: ModelConfig) -> torch.Tensor:
    """Encoder inputs from one robot's own kept costs, [..., K] -> [..., K, edge_inputs].

    "cost" is the paper's input, c_ij (over a fleet-wide constant scale). "local" is scale-free and
    computed from the robot's own row: the log-gaps to its best and second-best goal, the rank, the
    log-cost centred on its row and the cost over its row mean (`kept_costs` sorted ascending).
    """
    if cfg.edge_features == "cost":
        return (kept_costs / cfg.cost_scale)[..., None]
    k = kept_costs.shape[-1]
    lc = log_costs(kept_costs)
    second = lc[..., 1:2] if k > 1 else lc[..., :1]
    rank = (torch.arange(k, dtype=lc.dtype, device=lc.device) / max(k - 1, 1)).expand_as(lc)
    mean_c = kept_costs.mean(-1, keepdim=True)
    return torch.stack([lc - lc[..., :1], lc - second, rank, lc - lc.mean(-1, keepdim=True),
                        kept_costs / (mean_c + 1e-6)], -1)


def comparison_features(own_lc: torch.Tensor, nbr_lc: torch.Tensor, others: torch.Tensor,
                        degree: torch.Tensor) -> torch.Tensor:
    """How robot i's cost for each kept goal compares with the neighbours that keep it too.

    own_lc [..., K]; nbr_lc [..., K, D] the neighbours' published log-costs for the same goals;
    others bool [..., K, D] which of them keep it (i itself excluded); degree [...] how many
    neighbours robot i heard. Returns [..., K, 4]: whether any neighbour keeps the goal, the
    fraction of those cheaper than i, the clipped log-margin to the cheapest of them, and the
    fraction of i's neighbours that keep the goal.
    """
    of = others.to(own_lc.dtype)
    cnt = of.sum(-1)
    diff = nbr_lc - own_lc[..., None]  # > 0: the neighbour is dearer
    closer = ((diff < 0) & others).to(own_lc.dtype).sum(-1)
    margin = diff.masked_fill(~others, COMPARE_CLIP).clamp(-COMPARE_CLIP, COMPARE_CLIP).amin(-1)
    return torch.stack([(cnt > 0).to(own_lc.dtype), closer / cnt.clamp(min=1), margin / COMPARE_CLIP,
                        cnt / degree.clamp(min=1)[..., None]], -1)


def at_kept_goals(dense: torch.Tensor, kept: torch.Tensor) -> torch.Tensor:
    """What every robot k has at each of robot i's kept goals: dense [B, N(k), M] -> [B, N(i), K, N(k)]."""
    b, n, k = kept.shape
    m = dense.shape[-1]
    return torch.gather(dense[:, None].expand(b, n, n, m), 3, kept[:, :, None].expand(b, n, n, k)).transpose(2, 3)


def claim_features(score: torch.Tensor, kept: torch.Tensor, others: torch.Tensor, cheaper: torch.Tensor,
                   goals: int) -> torch.Tensor:
    """The claims on each robot's kept goals (ModelConfig.claims), [B, N, K, 4]: its own, and its
    neighbours' summed, summed over the cheaper of them, the largest. score [B, N, K] is each robot's
    score of its goals; its claims are their softmax over its row. others, cheaper bool [B, N(i), K,
    N(k)]: robot k is a neighbour of i that keeps i's goal (and is cheaper for it)."""
    b, n, k = kept.shape
    claim = torch.softmax(score.clamp(-CLAIM_CLIP, CLAIM_CLIP), -1)
    dense = claim.new_zeros(b, n, goals).scatter(2, kept, claim)  # [B, N(k), M]
    nbr = at_kept_goals(dense, kept)  # [B, N(i), K, N(k)]
    of = others.to(claim.dtype)
    return torch.stack([claim, (nbr * of).sum(-1), (nbr * cheaper.to(claim.dtype)).sum(-1),
                        (nbr * of).amax(-1) if n else claim.new_zeros(b, n, k)], -1)


def mlp(inp: int, hidden: int, out: int, linear: bool = False) -> nn.Module:
    """phi_*: Linear-ReLU-Linear, or one Linear for the ablations."""
    if linear:
        return nn.Linear(inp, out)
    return nn.Sequential(nn.Linear(inp, hidden), nn.ReLU(), nn.Linear(hidden, out))


def neighbour_max(dense: torch.Tensor, absent: torch.Tensor) -> torch.Tensor:
    """max over robots k heard by robot i of dense[b, k, j]: [B, N, M, F] with absent [B, N(i), N(k), M, 1].

    Training materializes [B, N, N, M, F] (autograd needs it); inference loops over k so that a
    batch of 50-robot instances fits in memory.
    """
    if torch.is_grad_enabled():
        return dense[:, None].masked_fill(absent, float("-inf")).amax(2)
    top = torch.full_like(dense, float("-inf"))
    for k in range(dense.shape[1]):
        top = torch.maximum(top, dense[:, None, k].masked_fill(absent[:, :, k], float("-inf")))
    return top


def neighbour_slots(kept: torch.Tensor, adjacency: torch.Tensor, goals: int) -> tuple[torch.Tensor, ...]:
    """Who robot i hears about each of its kept goals, as a list of E entries (b, i, a, k, slot):
    robot k is linked to i (i itself included: the adjacency has self-loops), keeps i's a-th goal,
    at position `slot` of its own kept list. Also each entry's segment (b, i, a) as one index."""
    b, n, k = kept.shape
    slots = torch.arange(k, device=kept.device).expand(b, n, k)
    slot_of = torch.full((b, n, goals), k, dtype=torch.long, device=kept.device).scatter_(2, kept, slots)
    idx = torch.gather(slot_of.transpose(1, 2), 1, kept.reshape(b, n * k, 1).expand(b, n * k, n)).reshape(b, n, k, n)
    bb, ii, aa, kk = ((idx < k) & adjacency[:, :, None, :]).nonzero(as_tuple=True)
    return bb, ii, aa, kk, idx[bb, ii, aa, kk], (bb * n + ii) * k + aa


def attend(query: torch.Tensor, h_edges: torch.Tensor, entries: tuple[torch.Tensor, ...]) -> torch.Tensor:
    """Attention over the robots robot i hears about each of its goals: sum_k softmax_k(q_ij . H_kj /
    sqrt F) H_kj over the heard k (`neighbour_slots`), [B, N, K, F]. query [B, N, K, F] is i's own,
    h_edges [B, N, K, F] what each robot published. Sparse: only the entries heard are touched."""
    b, n, k, f = h_edges.shape
    bb, ii, aa, kk, slot, seg = entries
    g = h_edges[bb, kk, slot]  # [E, F]
    logit = (g * query[bb, ii, aa]).sum(-1) / f ** 0.5
    # Softmax per segment; the shift by the segment's max is a constant for autograd's purposes.
    top = logit.new_full((b * n * k,), float("-inf")).scatter_reduce(0, seg, logit.detach(), "amax")
    w = torch.exp(logit - top[seg])
    total = logit.new_zeros(b * n * k).index_add(0, seg, w)  # >= the entry of robot i itself
    out = g.new_zeros(b * n * k, f).index_add(0, seg, w[:, None] * g)
    return (out / total[:, None]).reshape(b, n, k, f)


def layer_norm(x: torch.Tensor) -> torch.Tensor:
    """Parameter-free layer norm of each vector (one robot's own h, over its F features): no
    statistic is shared between robots, edges or instances."""
    mu = x.mean(-1, keepdim=True)
    var = (x - mu).pow(2).mean(-1, keepdim=True)
    return (x - mu) / torch.sqrt(var + 1e-5)


def update(cfg: ModelConfig, old: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    """h <- phi(...), or h + phi(...) with `residual`; then the layer norm with `norm`."""
    out = old + new if cfg.residual else new
    return layer_norm(out) if cfg.norm else out


def phi(module: nn.Module, *inputs: torch.Tensor) -> torch.Tensor:
    """module(cat(inputs, -1)) without building the concatenation: the first linear layer is applied
    to each input with its slice of the weights, so a robot-level input [B, N, 1, F] is multiplied
    once per robot instead of once per edge. Same function, same state_dict."""
    first = module[0] if isinstance(module, nn.Sequential) else module
    out, start = first.bias, 0
    for x in inputs:
        width = x.shape[-1]
        out = out + x @ first.weight[:, start:start + width].T
        start += width
    if isinstance(module, nn.Sequential):
        out = module[2](torch.relu(out))
    return out


class Layer(nn.Module):
    """One communication round: AAC (eqs. 4-7), ACC (8-9), GAC (10), AEU (11)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        f, h = cfg.features, cfg.hidden_width
        ml, ul = cfg.message_linear, cfg.update_linear
        self.ac1 = mlp(2 * f, h, f, ml)
        self.ac2 = mlp(2 * f, h, f, ul)
        self.ac3 = mlp(2 * f, h, f, ml)
        self.gc = mlp(f + cfg.acc_width, h, f, ul)
        self.eu = mlp(3 * f, h, f, ul)
        if cfg.aggregate == "meanatt":
            self.att = nn.Linear(f, f, bias=False)  # robot i's query from its own edge embedding
        if cfg.claims:
            self.claim = nn.Linear(f, cfg.claims)  # a robot's scores of each of its goals, from what it publishes


class DGNNGA(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        f = cfg.features
        self.enc = mlp(cfg.edge_inputs, cfg.hidden_width, f)
        self.layers = nn.ModuleList(Layer(cfg) for _ in range(cfg.rounds))
        self.dec = mlp(f, cfg.hidden_width, 1)

    def forward(self, costs: torch.Tensor, adjacency: torch.Tensor, kept: torch.Tensor) -> torch.Tensor:
        """costs [B, N, M] float, adjacency [B, N, N] bool, kept [B, N, K] long (keep_edges).

        Returns the decoder logits [B, N, K] for each robot's kept edges.
        """
        cfg = self.cfg
        b, n, m = costs.shape
        k = kept.shape[-1]
        dev = costs.device
        kept_costs = torch.gather(costs, 2, kept)  # [B, N, K]
        he = self.enc(edge_features(kept_costs, cfg))  # [B, N, K, F]
        if cfg.norm:
            he = layer_norm(he)
        hg = torch.zeros_like(he)
        hr = torch.zeros(b, n, cfg.features, dtype=he.dtype, device=dev)

        # Who robot i hears about its a-th goal: robot k does when they are linked and k keeps the
        # goal too (k = i included). In dense goal space: present[b, k, j] = k keeps goal j.
        present = torch.zeros(b, n, m, dtype=he.dtype, device=dev).scatter_(2, kept, 1.0)
        link = adjacency.to(he.dtype)
        count = torch.gather(link @ present, 2, kept)[..., None]  # [B, N, K, 1], >= 1
        w = cfg.features
        slot_index = kept[..., None].expand(b, n, k, w)
        if cfg.aggregate == "meanmax":
            # -inf where robot k is not heard or does not keep goal j: [B, N(i), N(k), M, 1].
            absent = (adjacency[:, :, :, None] & (present[:, None] > 0)).logical_not()[..., None]
        if cfg.aggregate == "meanatt":
            entries = neighbour_slots(kept, adjacency, m)
        if cfg.compare_costs:
            compare, others, cheaper = self._compare(kept_costs, kept, adjacency, present)
        for layer in self.layers:
            # Step 1, AAC: robot node update (eqs. 4-6) and the edge messages H_edges (eq. 7).
            msg = phi(layer.ac1, hg, he)
            hr_new = update(cfg, hr, phi(layer.ac2, hr, msg.mean(2)))
            h_edges = phi(layer.ac3, hr[:, :, None], he)
            # Step 2, ACC: f_map puts each robot's H_edges at its goals; robot i averages, over its
            # links, what was published for the goals it keeps.
            dense = h_edges.new_zeros(b, n, m, w).scatter(2, slot_index, h_edges)
            summed = (link @ dense.reshape(b, n, m * w)).reshape(b, n, m, w)
            parts = [torch.gather(summed, 2, slot_index) / count]
            if cfg.aggregate == "meanmax":
                top = neighbour_max(dense, absent)  # [B, N, M, F]
                parts.append(torch.gather(top, 2, slot_index))
            elif cfg.aggregate == "meanatt":
                parts.append(attend(layer.att(he), h_edges, entries))
            if cfg.compare_costs:
                parts.append(compare)
            if cfg.claims:
                scores = layer.claim(h_edges)  # [B, N, K, heads]
                parts += [claim_features(scores[..., h], kept, others, cheaper, m) for h in range(cfg.claims)]
            # Step 3, GAC: robot i's copy of each goal embedding (eq. 10).
            hg = update(cfg, hg, phi(layer.gc, hg, *parts))
            # Step 4, AEU: edge embeddings (eq. 11).
            hr = hr_new
            he = update(cfg, he, phi(layer.eu, he, hr[:, :, None], hg))
        return self.dec(he)[..., 0]

    @staticmethod
    def _compare(kept_costs, kept, adjacency, present) -> torch.Tensor:
        """comparison_features for every robot from its neighbours' published log-costs."""
        b, n, k = kept.shape
        m = present.shape[2]
        lc = log_costs(kept_costs)
        dense_lc = lc.new_zeros(b, n, m).scatter(2, kept, lc)  # [B, N(k), M]
        nbr_lc = at_kept_goals(dense_lc, kept)  # [B, N(i), K, N(k)]
        keeps = at_kept_goals(present, kept) > 0
        eye = torch.eye(n, dtype=torch.bool, device=kept.device)
        others = keeps & (adjacency & ~eye)[:, :, None, :]
        degree = adjacency.sum(-1).to(lc.dtype) - 1
        return comparison_features(lc, nbr_lc, others, degree), others, others & (nbr_lc < lc[..., None])


def to_model_file(model: DGNNGA, meta: dict | None = None) -> ModelFile:
    weights = {k: v.detach().cpu().numpy() for k, v in model.state_dict().items()}
    return ModelFile(model.cfg, weights, dict(meta or {}))


def from_model_file(mf: ModelFile) -> DGNNGA:
    model = DGNNGA(mf.config)
    state = {k: torch.from_numpy(np.asarray(v, dtype=np.float32)) for k, v in mf.weights.items()}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        from fleet.modelfile import ModelFileError

        raise ModelFileError(f"model file does not fit its configuration (missing {missing[:3]}, "
                             f"unexpected {unexpected[:3]})")
    return model


def load_model(path=None) -> DGNNGA:
    """A model from a model file (None: the one shipped with the package), in eval mode."""
    return from_model_file(read_model_file(path)).eval()
