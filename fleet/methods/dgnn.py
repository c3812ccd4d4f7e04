"""DGNN-GA as an assignment method: L rounds of the model, then each robot's decision: by default the
matching decode over the robots within `decode_hops` hops in as many more exchanges
(`fleet.match_decode`), or the paper's argmax."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch

from fleet.errors import FleetError
from fleet.instances import Instances
from fleet.match_decode import MatchDecode, decode_room
from fleet.methods import AssignResult, Choice, Method
from fleet.methods._common import check_budget
from fleet.methods.dgnn_robot import DEFAULT_DECODE_HOPS, capped_decode, check_decode, check_round_budget
from fleet.model import from_model_file
from fleet.modelfile import model_for_rounds, read_model_file
from fleet.robot import keep_edges, sigmoid

# Floats one inference chunk may hold in its largest tensor (~0.4 GB in float32).
CHUNK_FLOATS = 1e8


class DGNNMethod(Method):
    name = "dgnn"
    budgeted = True  # the decode's relays are cut to the budget; one below the round message is refused

    def __init__(self, checkpoint: str | Path | None = None, threads: int | None = None, decode: str = "match",
                 decode_hops: int = DEFAULT_DECODE_HOPS, msg_bytes: int | None = None):
        self.checkpoint = None if checkpoint is None else Path(checkpoint)
        self.threads = threads
        self.decode, self.decode_hops = check_decode(decode, decode_hops)
        self.msg_bytes = check_budget(msg_bytes)
        self._models: dict[Path, torch.nn.Module] = {}

    def model_rounds(self) -> int:
        """L of the model this method uses when no rounds are imposed (the checkpoint, or the default)."""
        from fleet.modelfile import default_model_path

        return read_model_file(self.checkpoint or default_model_path()).config.rounds

    def model(self, rounds: int, family: str | None = "sqdist"):
        """The checkpoint, or the shipped model for L = rounds and the instances' cost family."""
        path = self.checkpoint if self.checkpoint is not None else model_for_rounds(rounds, family)
        if path not in self._models:
            self._models[path] = from_model_file(read_model_file(path)).eval()
        model = self._models[path]
        if model.cfg.rounds != rounds:
            raise FleetError(f"{path} is a model for L = {model.cfg.rounds} rounds, not {rounds}")
        return model

    def choose(self, inst: Instances, rounds: int, rng: np.random.Generator) -> Choice:
        model = self.model(rounds, inst.cost_family)
        if self.threads:
            torch.set_num_threads(self.threads)
        cfg = model.cfg
        b, n, m = inst.costs.shape
        kept = keep_edges(inst.costs, cfg.edges_per_robot)
        k = kept.shape[-1]
        check_round_budget(self.msg_bytes, k, cfg.features)
        per_instance = n * m * cfg.features * 4  # the dense [N, M, F] tensors of one round
        chunk = max(1, int(CHUNK_FLOATS // per_instance))
        logits = np.empty((b, n, k), dtype=np.float32)
        costs = torch.from_numpy(inst.costs.astype(np.float32))
        adjacency = torch.from_numpy(inst.adjacency)
        kept_t = torch.from_numpy(kept)
        with torch.no_grad():
            for s in range(0, b, chunk):
                sl = slice(s, s + chunk)
                logits[sl] = model(costs[sl], adjacency[sl], kept_t[sl]).numpy()
        scores = np.zeros((b, n, m), dtype=np.float32)
        np.put_along_axis(scores, kept, sigmoid(logits), axis=2)  # no overflow where holds make logits very negative
        if self.decode == "match":
            room = decode_room(self.msg_bytes, k)
            choice = match_decisions(kept, logits, inst.adjacency, self.decode_hops, room)
        else:
            choice = np.take_along_axis(kept, logits.argmax(-1)[..., None], axis=2)[..., 0]
        return Choice(choice.astype(np.int64), np.full(b, rounds, dtype=np.int64), np.zeros(b, dtype=bool),
                      scores)

    def method_exchanges(self, choice: Choice, rounds: int) -> np.ndarray:
        return np.full_like(choice.rounds_used, rounds + (self.decode_hops if self.decode == "match" else 0))

    def assign(self, inst: Instances, rounds: int, seed: int = 0, resolve_conflicts: bool = True,
               resolution_rounds: int | None = None, exchanges_max: int | None = None,
               refine_rounds: int | str = 0, msg_bytes: int | None = None) -> AssignResult:
        """Method.assign, with the decode cut to what a cap on the exchanges leaves after the L rounds
        (`capped_decode`), as each robot apart cuts it."""
        decode, hops = capped_decode(self.decode, self.decode_hops,
                                     rounds if exchanges_max is None else min(rounds, max(exchanges_max, 0)),
                                     exchanges_max)
        method = self
        if (decode, hops) != (self.decode, self.decode_hops):
            method = copy.copy(self)  # shares the loaded models
            method.decode, method.decode_hops = decode, hops
        return Method.assign(method, inst, rounds, seed, resolve_conflicts, resolution_rounds, exchanges_max,
                             refine_rounds, msg_bytes)


def match_decisions(kept: np.ndarray, logits: np.ndarray, adjacency: np.ndarray, hops: int = 1,
                    room: int | None = None) -> np.ndarray:
    """The matching decode of every robot, int [B, N]: kept [B, N, K], logits [B, N, K] (float32, as
    the decode exchanges carry them), adjacency [B, N, N], `hops` decode exchanges, `room` bytes for
    relayed rows per message. Each robot is a `fleet.match_decode.MatchDecode`, as in the agents;
    robots that know the same rows solve the same problem, once."""
    b, n, _ = kept.shape
    out = np.empty((b, n), dtype=np.int64)
    logits = logits.astype(np.float32)
    for bi in range(b):
        robots = [MatchDecode(i, kept[bi, i], logits[bi, i], room) for i in range(n)]
        heard_by = [np.flatnonzero(adjacency[bi, i] & (np.arange(n) != i)).tolist() for i in range(n)]
        for _ in range(hops):
            sent = [(i, *r.own, *r.relay()) for i, r in enumerate(robots)]
            for i, r in enumerate(robots):
                r.receive([sent[k] for k in heard_by[i]])
        solved: dict = {}
        out[bi] = [r.decision(solved) for r in robots]
    return out
