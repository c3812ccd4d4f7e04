"""Assignment methods behind one interface.

A method fills in `choose`: what each robot would pick after at most L synchronous rounds of
one-hop communication over the adjacency (a centralized method ignores both). `assign` then runs
the shared greedy conflict resolution (`fleet.resolve`) unless told not to. New methods register
here by name; modules are imported on first use so that `fleet assign --method cbaa` never pays
for importing torch.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import ClassVar

import numpy as np

from fleet.instances import Instances
from fleet.resolve import count_conflicts, resolve

# name -> "module:Class"; every entry is a decentralized method unless the class says otherwise.
REGISTRY: dict[str, str] = {
    "dgnn": "fleet.methods.dgnn:DGNNMethod",
    "hungarian": "fleet.methods.basic:HungarianMethod",
    "random": "fleet.methods.basic:RandomMethod",
    "cbaa": "fleet.methods.cbaa:CBAAMethod",
    "dhba": "fleet.methods.dhba:DHBAMethod",
    "lh": "fleet.methods.lh:LocalHungarianMethod",
    "dcapt": "fleet.methods.dcapt:DCAPTMethod",
}


@dataclasses.dataclass
class Choice:
    """What a method's robots chose after their communication rounds, before resolution."""

    assignment: np.ndarray  # int [B, N], goal per robot, -1 = none
    rounds_used: np.ndarray  # int [B]: communication rounds actually used (<= L)
    converged: np.ndarray  # bool [B]: the method reached its own fixed point within L rounds
    scores: np.ndarray | None = None  # float [B, N, M] where the method has them (dgnn)


@dataclasses.dataclass
class AssignResult:
    assignment: np.ndarray  # int [B, N] after resolution (or the raw choice with resolve=False)
    choice: Choice  # the method's own output before resolution
    resolution_rounds: np.ndarray  # int [B]
    conflicts: np.ndarray  # int [B]: robots still sharing a goal with another at the end

    @property
    def conflict_free(self) -> np.ndarray:
        return self.conflicts == 0


class Method:
    """Base class: fill in `choose`. Options are constructor keyword arguments."""

    name: ClassVar[str] = ""
    decentralized: ClassVar[bool] = True

    def choose(self, inst: Instances, rounds: int, rng: np.random.Generator) -> Choice:
        raise NotImplementedError

    def assign(self, inst: Instances, rounds: int, seed: int = 0, resolve_conflicts: bool = True,
               resolution_rounds: int | None = None) -> AssignResult:
        if rounds < 0:
            raise ValueError(f"rounds must be >= 0, got {rounds}")
        choice = self.choose(inst, rounds, np.random.default_rng(seed))
        if resolve_conflicts and self.decentralized:
            res = resolve(choice.assignment, inst.costs, inst.adjacency, max_rounds=resolution_rounds)
            return AssignResult(res.assignment, choice, res.rounds, res.conflicts)
        zero = np.zeros(inst.batch, dtype=np.int64)
        return AssignResult(choice.assignment.copy(), choice, zero, count_conflicts(choice.assignment))


class UnknownMethod(ValueError):
    pass


def method_names() -> list[str]:
    return list(REGISTRY)


def get_method(name: str, **options) -> Method:
    if name not in REGISTRY:
        raise UnknownMethod(f"unknown method {name!r}; choose one of {', '.join(REGISTRY)}")
    module, cls = REGISTRY[name].split(":")
    return getattr(importlib.import_module(module), cls)(**options)
