"""Training DGNN-GA by imitating the Hungarian assignment (section V-A), with the losses of eqs. 13-15.

The matching loss L_m of eq. (14) sums vector norms, so at the paper's weight (1 - beta = 0.2) it
grows with sqrt(N) and pulls every score towards 1/N: all scores stay below 0.5 and F1 sits at
0 for many epochs. `matching="rms"` (the default) uses root-mean-square norms instead, which keeps
L_m the same size as the edge loss at any N; `matching="paper"` is eq. (14) exactly.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as tf

from fleet.errors import FleetError
from fleet.instances import Instances, generate, hungarian, one_hot
from fleet.metrics import f1_score
from fleet.model import DGNNGA, to_model_file
from fleet.modelconfig import ModelConfig
from fleet.robot import keep_edges
from fleet.trainconfig import TrainConfig


@dataclasses.dataclass
class Dataset:
    """One team size: tensors ready for the model."""

    costs: torch.Tensor  # [G, N, N]
    adjacency: torch.Tensor  # [G, N, N] bool
    kept: torch.Tensor  # [G, N, K]
    label: torch.Tensor  # [G, N, M] bool, the Hungarian assignment (or the L-hop optimum)

    @classmethod
    def build(cls, inst: Instances, k: int, local_rounds: int | None = None) -> Dataset:
        """Labels: the Hungarian assignment, or with `local_rounds` = L the information limit (each
        robot's goal in the exact assignment over the robots within L hops; fleet.evaluate)."""
        if local_rounds is None:
            label = one_hot(hungarian(inst.costs), inst.goals)
        else:
            from fleet.evaluate import information_limit

            label = one_hot(information_limit(inst, local_rounds), inst.goals)
        return cls(torch.from_numpy(inst.costs.astype(np.float32)), torch.from_numpy(inst.adjacency),
                   torch.from_numpy(keep_edges(inst.costs, k)), torch.from_numpy(label))

    def __len__(self) -> int:
        return self.costs.shape[0]

    def slice(self, index) -> Dataset:
        return Dataset(self.costs[index], self.adjacency[index], self.kept[index], self.label[index])


def make_datasets(cfg: TrainConfig, k: int, count: int, seed: int, local_rounds: int | None = None) -> list[Dataset]:
    per_size = max(1, count // len(cfg.robots))
    return [Dataset.build(generate(per_size, n, cost=cfg.cost, density=cfg.density, seed=seed + 7919 * n)[0], k,
                          local_rounds) for n in cfg.robots]


def dense_scores(scores: torch.Tensor, kept: torch.Tensor, goals: int) -> torch.Tensor:
    """[B, N, K] scores on kept edges -> [B, N, M] with 0 on pruned edges."""
    out = scores.new_zeros(scores.shape[:2] + (goals,))
    return out.scatter(2, kept, scores)


def matching_loss(s: torch.Tensor, kind: str) -> torch.Tensor:
    """Eq. (14) on dense scores [B, N, M]: rows and columns should sum to 1 and have norm 1."""
    if kind == "none":
        return s.new_zeros(())

    def norm(x: torch.Tensor) -> torch.Tensor:  # per graph, over the last axis
        n = x.pow(2).sum(-1).add(1e-12).sqrt()
        return n if kind == "paper" else n / math.sqrt(x.shape[-1])

    col_sums, row_sums = s.sum(1), s.sum(2)
    col_norms, row_norms = s.pow(2).sum(1).add(1e-12).sqrt(), s.pow(2).sum(2).add(1e-12).sqrt()
    lm = 0.5 * (norm(1 - col_sums) + norm(1 - row_sums)) + 0.5 * (norm(1 - row_norms) + norm(1 - col_norms))
    return lm.mean()


def loss_terms(logits: torch.Tensor, data: Dataset, cfg: TrainConfig) -> dict[str, torch.Tensor]:
    y = torch.gather(data.label, 2, data.kept).to(logits.dtype)  # [B, N, K]
    # Balanced cross-entropy of eq. (13) on the logits (log-sigmoid is the stable form).
    bce = -(cfg.alpha * y * tf.logsigmoid(logits) + (1 - cfg.alpha) * (1 - y) * tf.logsigmoid(-logits)).mean()
    s = dense_scores(torch.sigmoid(logits), data.kept, data.label.shape[2])
    lm = matching_loss(s, cfg.matching)
    total = cfg.beta * bce + (1 - cfg.beta) * lm
    terms = {"bce": bce, "matching": lm}
    if cfg.row_ce > 0:
        has = y.sum(-1) > 0  # the optimal goal is among the robot's kept goals
        if has.any():
            ce = tf.cross_entropy(logits[has], y[has].argmax(-1))
            total = total + cfg.row_ce * ce
            terms["row_ce"] = ce
    terms["loss"] = total
    return terms


@torch.no_grad()
def predict(model: DGNNGA, data: Dataset, chunk: int = 500) -> torch.Tensor:
    """Decoder logits [G, N, K] in chunks (memory stays bounded at N = 50)."""
    model.eval()
    outs = [model(d.costs, d.adjacency, d.kept) for d in (data.slice(slice(i, i + chunk))
                                                          for i in range(0, len(data), chunk))]
    return torch.cat(outs)


def edge_f1(logits: torch.Tensor, data: Dataset) -> float:
    """The paper's metric: binary F1 of (s_ij > 0.5) against the Hungarian labels, all edges."""
    pred = dense_scores((logits > 0).to(torch.float32), data.kept, data.label.shape[2]) > 0
    return f1_score(pred.numpy(), data.label.numpy())


def decoded_accuracy(logits: torch.Tensor, data: Dataset) -> float:
    """Fraction of robots whose best goal is their optimal goal (before any resolution)."""
    choice = torch.gather(data.kept, 2, logits.argmax(-1, keepdim=True))[..., 0]
    return float((data.label.gather(2, choice[..., None])[..., 0]).float().mean())


def train(model_cfg: ModelConfig, cfg: TrainConfig, out: Path, resume: bool = False,
          progress: Callable[[int, int, dict], None] | None = None, note: dict | None = None) -> dict:
    """Train and write the model file `out`, `out`.metrics.jsonl and the checkpoint `out`.ckpt."""
    torch.set_num_threads(cfg.threads)
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FleetError(f"cannot write the model to {out}: {exc}") from None
    ckpt_path = out.with_suffix(".ckpt")
    metrics_path = out.with_suffix(".metrics.jsonl")
    torch.manual_seed(cfg.seed)
    t_data = time.perf_counter()
    train_sets = make_datasets(cfg, model_cfg.edges_per_robot, cfg.graphs, cfg.seed,
                               model_cfg.rounds if cfg.labels == "local" else None)
    val_sets = make_datasets(cfg, model_cfg.edges_per_robot, cfg.val_graphs * len(cfg.robots), cfg.seed + 1)
    if model_cfg.edge_features == "cost" and model_cfg.cost_scale == 1.0 and cfg.cost != "uniform":
        # A fleet-wide constant that every robot knows (it ships in the model file), not per instance.
        scale = float(np.mean([d.costs.mean().item() for d in train_sets]))
        model_cfg = dataclasses.replace(model_cfg, cost_scale=round(scale, 3))
    data_seconds = time.perf_counter() - t_data
    model = DGNNGA(model_cfg)
    init_note = {}
    if cfg.init is not None:
        init_note = {"init": init_weights(model, cfg.init)}
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    batches_per_epoch = sum(math.ceil(len(d) / cfg.batch) for d in train_sets)
    total_steps = max(1, batches_per_epoch * cfg.epochs)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda step: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(step, total_steps) / total_steps)))
    start_epoch, history, train_seconds = 0, [], 0.0
    if resume and ckpt_path.exists():
        state = torch.load(ckpt_path, weights_only=True)
        if state["model_config"] != model_cfg.to_dict() or state["train_config"] != json.loads(
                json.dumps(cfg.to_dict())):
            raise FleetError(f"{ckpt_path} was made with another configuration; remove it or drop --resume")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optim"])
        sched.load_state_dict(state["sched"])
        start_epoch, history, train_seconds = state["epoch"], state["history"], state["train_seconds"]
    elif not resume and metrics_path.exists():
        metrics_path.unlink()
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.perf_counter()
        model.train()
        gen = torch.Generator().manual_seed(cfg.seed * 1000 + epoch)  # per epoch: resumable shuffles
        order = [(si, idx) for si, d in enumerate(train_sets)
                 for idx in torch.randperm(len(d), generator=gen).split(cfg.batch)]
        perm = torch.randperm(len(order), generator=gen).tolist()
        sums: dict[str, float] = {}
        for step, oi in enumerate(perm):
            si, idx = order[oi]
            batch = train_sets[si].slice(idx)
            terms = loss_terms(model(batch.costs, batch.adjacency, batch.kept), batch, cfg)
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            opt.step()
            sched.step()
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            if progress:
                progress(epoch * len(perm) + step + 1, cfg.epochs * len(perm), {"epoch": epoch + 1})
        train_seconds += time.perf_counter() - t0
        record = {"epoch": epoch + 1, "seconds": round(train_seconds, 2),
                  **{k: round(v / len(perm), 5) for k, v in sums.items()}}
        # Validation against the Hungarian assignment (the paper's F1), whatever the training labels.
        for n, vd in zip(cfg.robots, val_sets, strict=True):
            logits = predict(model, vd)
            record[f"val_f1_n{n}"] = round(edge_f1(logits, vd), 4)
            record[f"val_acc_n{n}"] = round(decoded_accuracy(logits, vd), 4)
        history.append(record)
        with open(metrics_path, "a") as fh:
            fh.write(json.dumps(record) + "\n")
        torch.save({"model": model.state_dict(), "optim": opt.state_dict(), "sched": sched.state_dict(),
                    "epoch": epoch + 1, "history": history, "train_seconds": train_seconds,
                    "model_config": model_cfg.to_dict(), "train_config": json.loads(json.dumps(cfg.to_dict()))},
                   ckpt_path)
    # Training F1 on (a slice of) the training set, as the paper reports.
    train_f1 = {f"train_f1_n{n}": round(edge_f1(predict(model, d.slice(slice(0, 2000))), d.slice(slice(0, 2000))), 4)
                for n, d in zip(cfg.robots, train_sets, strict=True)}
    meta = {"train_config": cfg.to_dict(), "epochs_done": len(history), "train_seconds": round(train_seconds, 1),
            "data_seconds": round(data_seconds, 1), "final": history[-1] if history else {}, **train_f1,
            **init_note, **(note or {})}
    to_model_file(model, meta).save(out)
    return meta


def total_training_seconds(meta: dict) -> float:
    """Data + training time of a model file, plus that of the model it was warm-started from."""
    own = float(meta.get("train_seconds", 0)) + float(meta.get("data_seconds", 0))
    return own + float(meta.get("init", {}).get("total_seconds", 0))


def init_weights(model: DGNNGA, path: str | Path) -> dict:
    """Warm start: copy every parameter of a model file whose name and shape match (a model for
    L + 1 rounds gives all but its last layer); the encoder and decoder must match. Returns what
    the model file's meta records of it (its command and total training time)."""
    from fleet.modelfile import read_model_file

    state = model.state_dict()
    source = read_model_file(path)
    given = dict(source.weights)
    f = model.cfg.features
    if source.config.aggregate == "mean" and model.cfg.aggregate != "mean" and source.config.features == f:
        # From a mean model to meanmax / meanatt: phi_gc reads [h^g, mean, extra, compare]; the new
        # part's input columns start at zero, so the warm start computes what the source model did.
        for key in [k for k in given if k.endswith(("gc.0.weight", "gc.weight"))]:
            w = np.asarray(given[key])
            given[key] = np.concatenate([w[:, :2 * f], np.zeros((w.shape[0], f), w.dtype), w[:, 2 * f:]], 1)
    taken = {k: torch.from_numpy(np.asarray(v, dtype=np.float32)) for k, v in given.items()
             if k in state and tuple(state[k].shape) == v.shape}
    if not any(k.startswith("enc.") for k in taken) or not any(k.startswith("dec.") for k in taken):
        raise FleetError(f"{path} does not fit this model configuration (encoder or decoder shapes differ)")
    state.update(taken)
    model.load_state_dict(state)
    return {"path": str(path), "command": source.meta.get("command"),
            "total_seconds": round(total_training_seconds(source.meta), 1)}
