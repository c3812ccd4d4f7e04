"""Assignment methods behind one interface.

Two forms of each decentralized method: `Method` (this file), batched over instances for
`fleet assign`, `fleet eval` and `fleet sim`; and `RobotMethod` (fleet.methods.per_robot), one
robot's side, which the agents run. ROBOT_REGISTRY names the per-robot classes; tests hold the two
forms equal (`fleet.methods.per_robot.run_robots` runs the per-robot form on a batch).

A method fills in `choose`: what each robot would pick after at most L synchronous rounds of
one-hop communication over the adjacency (a centralized method ignores both). `assign` then runs
the shared greedy conflict resolution (`fleet.resolve`) unless told not to. With fewer goals than
robots `assign` pads the costs with hold columns (fleet.methods.per_robot.pad_holds: a square
problem whose optimum is the rectangular one); `choose` and the resolution see them, and a robot
that ends on one holds (-1). New methods register here by name; modules are imported on first use
so that `fleet assign --method cbaa` never pays for importing torch.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import ClassVar

import numpy as np

from fleet.instances import Instances
from fleet.methods.per_robot import pad_holds, unpad
from fleet.resolve import count_conflicts, resolve, resolve_budgets

# name -> "module:Class"; every entry is a decentralized method unless the class says otherwise.
REGISTRY: dict[str, str] = {
    "dgnn": "fleet.methods.dgnn:DGNNMethod",
    "hungarian": "fleet.methods.basic:HungarianMethod",
    "random": "fleet.methods.basic:RandomMethod",
    "cbaa": "fleet.methods.cbaa:CBAAMethod",
    "dhba": "fleet.methods.dhba:DHBAMethod",
    "lh": "fleet.methods.lh:LocalHungarianMethod",
    "dcapt": "fleet.methods.dcapt:DCAPTMethod",
    "auction": "fleet.methods.auction:AuctionMethod",
    "dgnn-auction": "fleet.methods.auction:DGNNAuctionMethod",
}

# What a fleet flies unless its config says otherwise: the method with the lowest E % at the fleet's
# defaults (L = 5 rounds, 1,400 B per message) on instances no model was trained on, 10 % against
# DGNN-GA's 49 % over N = 10-50 and D = 20-90 % (bench/bench_methods.py; the README has the table).
DEFAULT_METHOD = "dhba"

# name -> "module:Class" of the per-robot form (fleet.methods.per_robot.RobotMethod); none imports torch.
ROBOT_REGISTRY: dict[str, str] = {
    "dgnn": "fleet.methods.dgnn_robot:DGNNRobot",
    "dhba": "fleet.methods.dhba:DHBARobot",
    "cbaa": "fleet.methods.cbaa:CBAARobot",
    "lh": "fleet.methods.lh:LHRobot",
    "dcapt": "fleet.methods.dcapt:DCAPTRobot",
    "auction": "fleet.methods.auction:AuctionRobot",
    "dgnn-auction": "fleet.methods.auction:DGNNAuctionRobot",
}


@dataclasses.dataclass
class Choice:
    """What a method's robots chose after their communication rounds, before resolution."""

    assignment: np.ndarray  # int [B, N], goal per robot, -1 = none
    rounds_used: np.ndarray  # int [B]: communication rounds actually used (<= L)
    converged: np.ndarray  # bool [B]: the method reached its own fixed point within L rounds
    scores: np.ndarray | None = None  # float [B, N, M] where the method has them (dgnn)
    # int [B, N], fixed-point methods: the exchanges each robot knows its method used (see
    # fleet.methods._common.known_exchanges); a robot's resolution budget under a cap counts from it.
    # None: every robot counts the instance's rounds_used.
    robot_exchanges: np.ndarray | None = None


@dataclasses.dataclass
class AssignResult:
    assignment: np.ndarray  # int [B, N] after resolution (or the raw choice with resolve=False)
    choice: Choice  # the method's own output before resolution
    resolution_rounds: np.ndarray  # int [B]
    conflicts: np.ndarray  # int [B]: robots still sharing a goal with another at the end
    method_exchanges: np.ndarray  # int [B]: message exchanges of the method itself
    refine_exchanges: np.ndarray | None = None  # int [B]: the refinement's (fleet.refine), when it ran

    @property
    def exchanges(self) -> np.ndarray:
        """Message exchanges in all: the method's, the resolution's and the refinement's."""
        extra = 0 if self.refine_exchanges is None else self.refine_exchanges
        return self.method_exchanges + self.resolution_rounds + extra

    @property
    def conflict_free(self) -> np.ndarray:
        return self.conflicts == 0


class Method:
    """Base class: fill in `choose`. Options are constructor keyword arguments."""

    name: ClassVar[str] = ""
    decentralized: ClassVar[bool] = True
    exchanges_per_round: ClassVar[int] = 1  # LH, D-CAPT: a request and a reply
    # Deterministic, round-independent steps: the method's exchanges are counted to its fixed point
    # (`Choice.rounds_used`); otherwise every round of the budget counts.
    fixed_point: ClassVar[bool] = False
    # Takes a per-message byte budget (constructor option `msg_bytes`, None = unlimited). The others
    # send nothing (hungarian, random) or a message that fits by design (dgnn: kept goals x width).
    budgeted: ClassVar[bool] = False

    def choose(self, inst: Instances, rounds: int, rng: np.random.Generator) -> Choice:
        raise NotImplementedError

    def method_exchanges(self, choice: Choice, rounds: int) -> np.ndarray:
        if not self.decentralized:
            return np.zeros_like(choice.rounds_used)
        used = choice.rounds_used if self.fixed_point else np.full_like(choice.rounds_used, rounds)
        return used * self.exchanges_per_round

    def assign(self, inst: Instances, rounds: int, seed: int = 0, resolve_conflicts: bool = True,
               resolution_rounds: int | None = None, exchanges_max: int | None = None,
               refine_rounds: int | str = 0, msg_bytes: int | None = None) -> AssignResult:
        """Choose with at most `rounds` rounds, then resolve; `exchanges_max` caps both together
        (the method gets min(rounds, cap // exchanges per round) rounds, the resolution the rest).
        `refine_rounds` not 0: then the refinement (fleet.refine: settle what the resolution left
        between robots that do not hear each other, then that many rounds of neighbour swaps, or
        "auto" by team size, whose
        messages keep to `msg_bytes`), which the cap does not count.
        With M < N goals both run on the costs padded with holds, and a robot on a hold column gets
        -1 (it holds) in the result: the same computation as the robots apart (`run_robots`)."""
        if rounds < 0:
            raise ValueError(f"rounds must be >= 0, got {rounds}")
        if exchanges_max is not None:
            if exchanges_max < 0:
                raise ValueError(f"exchanges_max must be >= 0, got {exchanges_max}")
            rounds = min(rounds, exchanges_max // self.exchanges_per_round)
        m = inst.goals
        padded = with_holds(inst)
        choice = self.choose(padded, rounds, np.random.default_rng(seed))
        used = self.method_exchanges(choice, rounds)
        chosen = choice.assignment
        scores = None if choice.scores is None else choice.scores[..., :m]
        choice = dataclasses.replace(choice, assignment=unpad(chosen, m), scores=scores)
        if resolve_conflicts and self.decentralized:
            if exchanges_max is None:
                res = resolve(chosen, padded.costs, inst.adjacency, max_rounds=resolution_rounds)
            else:  # per robot: what the cap leaves after the method's exchanges it knows of
                own = choice.robot_exchanges if self.fixed_point and choice.robot_exchanges is not None else None
                own = np.broadcast_to(used[:, None], chosen.shape) if own is None else own
                res = resolve_budgets(chosen, padded.costs, inst.adjacency, np.maximum(exchanges_max - own, 0))
            refined = None
            if refine_rounds != 0:
                from fleet.refine import refine

                res.assignment, refined = refine(res.assignment, padded.costs, inst.adjacency, refine_rounds,
                                                 msg_bytes)
            final = unpad(res.assignment, m)
            return AssignResult(final, choice, res.rounds, count_conflicts(final), used, refined)
        zero = np.zeros(inst.batch, dtype=np.int64)
        return AssignResult(choice.assignment.copy(), choice, zero, count_conflicts(choice.assignment), used)


def with_holds(inst: Instances) -> Instances:
    """The instances with M < N goals padded with hold columns (`pad_holds`), as the methods see
    them; the instances themselves when M >= N."""
    if inst.goals >= inst.robots:
        return inst
    return Instances(pad_holds(inst.costs, inst.robots), inst.adjacency, inst.robot_pos, None, inst.cost_family,
                     inst.robots - inst.goals)


class UnknownMethod(ValueError):
    pass


def method_names() -> list[str]:
    return list(REGISTRY)


def robot_method(name: str) -> type:
    """The per-robot class (fleet.methods.per_robot.RobotMethod) of a method the fleet can fly."""
    if name not in ROBOT_REGISTRY:
        raise UnknownMethod(f"method {name!r} has no per-robot form; the fleet flies {', '.join(ROBOT_REGISTRY)}")
    module, cls = ROBOT_REGISTRY[name].split(":")
    return getattr(importlib.import_module(module), cls)


def get_method(name: str, msg_bytes: int | None = None, **options) -> Method:
    """The batched method `name`; `msg_bytes` (per-message byte budget, None = unlimited) goes to
    the methods that take one (`Method.budgeted`), so callers can pass it to every method."""
    if name not in REGISTRY:
        raise UnknownMethod(f"unknown method {name!r}; choose one of {', '.join(REGISTRY)}")
    module, cls_name = REGISTRY[name].split(":")
    cls = getattr(importlib.import_module(module), cls_name)
    if msg_bytes is not None and cls.budgeted:
        options["msg_bytes"] = msg_bytes
    return cls(**options)
