"""One robot's side of a round-based assignment method: what the agent on a drone runs.

A `RobotMethod` is pure computation for one robot of one mission. It knows its own cost row, who
its one-hop neighbours are, and what they sent; nothing else. An exchange is:

    msg = robot.message()        # what it sends this exchange (a dict of named fields)
    robot.step(received)         # {neighbour index: that neighbour's message of the same exchange}

`decision()` is its goal (-1: none). A neighbour whose message did not arrive is simply missing
from `received`. A method whose step is deterministic and independent of the exchange index (DHBA,
CBAA, the auction, the resolution) reaches a fixed point; it sets `fixed_point = True`, and each of
its messages carries `changed`, the latest exchange at which its sender knows that some robot of
its part of the graph changed (-1: none). A robot may stop once `done()`: after exchange r no
change happened at exchange r - hops or later, so every later exchange repeats the same state
(see `settled`). A robot that stopped stands by its last message: its neighbours reuse it.

`run_robots` runs every robot of a batch of instances this way, synchronously, on the instance's
adjacency: the reference the agents' runtime must equal, and what tests hold the batched
`fleet.methods.Method` implementations equal to.

Fewer goals than robots (M < N): each robot pads its cost row with N - M hold columns
(`pad_holds`, the context from `padded_context`), so every method solves a square problem; a
decision on a hold column means the robot holds (`unpad`: -1).

Messages are dicts of numpy arrays and Python scalars. Each class lists its fields in `fields`, so
the wire layer can validate any method's messages by the same code (`check_message`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from fleet.resolve import RobotResolver

Message = dict[str, Any]


class MessageError(ValueError):
    """A neighbour's message that does not fit this method or mission; `reason` is a counter name."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


# ---------------------------------------------------------------------------- fewer goals than robots

# What holding (taking no goal) costs a robot, the same for every robot and every hold column. Any
# constant gives the exact methods the right answer (`pad_holds`). To the greedy and learned ones
# (CBAA, the resolution, DGNN-GA) a hold is a goal dearer than any real one, so they take real goals
# while one is free: 2**20 is (1024 m)^2, above the squared distance to any goal of a fleet within a
# kilometre. A power of two, exact in float32 (DHBA's costs4, the batched DGNN-GA's float32 costs),
# so every robot and both forms read the same hold cost. Not larger: DGNN-GA keeps holds among its
# goals when M < K, and 2**24 made it worse there (10 robots, 5 goals: E % 62 / 35 / 17 against
# 44 / 23 / 14 at D = 20 / 50 / 90 %). The auction prices holds its own way (AUCTION_HOLD_COST).
HOLD_COST = float(2**20)


def padded_goals(goals: int, robots: int) -> int:
    """The columns a method sees for M goals and N robots: M, or N when hold columns pad M < N."""
    return max(int(goals), int(robots))


def pad_holds(costs: np.ndarray, robots: int) -> np.ndarray:
    """Costs [..., M] with hold columns appended up to `robots` columns, at HOLD_COST: [..., max(M, N)].

    With M < N goals the N - M robots left over hold. Padding turns that into a square problem every
    method already solves: any one-to-one assignment of the padded matrix uses all N - M hold
    columns, so its total is the cost of the goals served plus (N - M) x HOLD_COST, and its optimum
    is the rectangular one (which M robots serve, at least total cost) whatever the constant.

    Contract (the agents' mission protocol relies on it): a robot pads its own row, costs [M], with
    robots = N, the mission's participants; a batch pads [B, N, M] with robots = N. The goals keep
    their indices 0 .. M-1, the holds follow, and a decision >= M is a hold (`unpad` makes it -1).
    With M >= N the costs are returned as they are (float64). Deterministic: every robot and the
    batched form get the same columns, bit for bit."""
    costs = np.asarray(costs, dtype=np.float64)
    m = costs.shape[-1]
    if m >= robots:
        return costs
    return np.concatenate([costs, np.full(costs.shape[:-1] + (robots - m,), HOLD_COST)], axis=-1)


def unpad(assignment, goals: int):
    """Decisions on a padded matrix -> goal indices of the M `goals`: a hold column (>= M) is -1.
    Takes an int (one robot's decision) or an int array [...]."""
    if np.ndim(assignment) == 0:
        return -1 if int(assignment) >= goals else int(assignment)
    a = np.asarray(assignment)
    return np.where(a >= goals, -1, a)


@dataclasses.dataclass(frozen=True)
class Field:
    """One message field. kind: "int" / "float" scalar, or a tensor dtype ("<f8", "<f4", "<i4").
    shape: per dimension an int, or a bound name: "M" (<= goals), "N" (<= robots), "K" (<= goals),
    any other name stands for a bound of its own the method checks in `check`."""

    kind: str
    shape: tuple[int | str, ...] = ()


@dataclasses.dataclass(frozen=True)
class RobotContext:
    """What a robot knows of the mission besides its costs: all of it local or shared by design."""

    robot: int  # this robot's index among the participants (ids in fleet order); ties go to the lower
    robots: int  # N, participants
    goals: int  # M, the columns of the robot's costs: with fewer goals than robots, holds included
    neighbours: tuple[int, ...]  # one-hop neighbours (indices, increasing), itself excluded
    hops: int  # diameter of the robot's part of the communication graph (from the joins)
    rounds: int  # L: the method's round budget (one round = `exchanges_per_round` exchanges)
    start: np.ndarray | None = None  # shared random one-to-one start [N] (LH, D-CAPT): from the mission seed
    msg_bytes: int | None = None  # cap on one message (None: unlimited)
    # The mission's communication graph [N, N] bool as the joins give it (topology, no costs): LH and
    # D-CAPT read their neighbours' neighbour lists from it (who leads a group, which pairs can swap).
    graph: np.ndarray | None = None
    # Hold columns at the end of the costs (`pad_holds`): N - M when the M < N goals are padded, else
    # 0. The goals proper are columns 0 .. goals - holds - 1.
    holds: int = 0
    exchanges_max: int | None = None  # cap on the mission's exchanges, method and resolution (None: none)


def padded_context(ctx: RobotContext) -> RobotContext:
    """A context made with goals = M, the mission's goal count, as the methods take it: with M < N
    the columns include the N - M holds (`pad_holds`), and `holds` says how many."""
    if ctx.holds or ctx.goals >= ctx.robots:
        return ctx
    return dataclasses.replace(ctx, goals=ctx.robots, holds=ctx.robots - ctx.goals)


def settled(exchange: int, hops: int, changed: int) -> bool:
    """May a robot of a fixed-point method stop after exchange `exchange` (0-based)?

    A change of a robot d hops away at exchange t reaches us at exchange t + d (each message carries
    the latest change its sender knows of). After exchange r we know every change of exchanges
    <= r - hops anywhere in our part of the graph. If none happened at r - hops, that exchange
    changed nothing anywhere, so every later one is the same fixed point.
    """
    return exchange - hops >= 0 and changed < exchange - hops


class RobotMethod:
    """Base class of one robot's side of a method. Subclasses fill in `message`, `update`, `decision`."""

    name: ClassVar[str] = ""
    fields: ClassVar[dict[str, Field]] = {}
    exchanges_per_round: ClassVar[int] = 1
    fixed_point: ClassVar[bool] = False  # deterministic, exchange-independent steps: may stop early
    # Exchange 0's message reads nothing of the context but the costs and the budget: the agents
    # send it with the join, before the mission's graph is known (one exchange of latency less).
    early_message: ClassVar[bool] = False
    needs_start: ClassVar[bool] = False  # reads ctx.start, the shared random start (see `shared_start`)

    def __init__(self, ctx: RobotContext, costs: np.ndarray, **options):
        costs = np.asarray(costs, dtype=np.float64)
        if ctx.holds and costs.shape == (ctx.goals - ctx.holds,):
            costs = pad_holds(costs, ctx.goals)  # the goals' costs: the holds are added here
        if costs.shape != (ctx.goals,) or not np.isfinite(costs).all() or (costs < 0).any():
            raise ValueError(f"a robot's costs must be {ctx.goals - ctx.holds} finite non-negative numbers")
        self.ctx = ctx
        self.costs = costs
        self.exchange = 0  # exchanges completed
        self.changed = -1  # latest exchange at which a change is known (fixed-point methods)
        self._stopped = False

    @property
    def budget(self) -> int:
        """Exchanges this method may use: its round budget times its exchanges per round."""
        return self.ctx.rounds * self.exchanges_per_round

    @classmethod
    def early_message_ignores_holds(cls, costs: np.ndarray, **options) -> bool:
        """For an `early_message` method: is exchange 0's message, made from the goals' costs [M]
        alone, the one the robot sends from its row padded with any number of holds? Only then may
        it ride on the join when M < N is possible (N, hence the holds, is known after the
        barrier); otherwise exchange 0 goes out after the barrier as the later ones do."""
        return False

    # -- what subclasses fill in

    def message(self) -> Message:
        """This exchange's message (its fields as in `fields`; `changed` is added by `outgoing`)."""
        raise NotImplementedError

    def update(self, received: Mapping[int, Message]) -> bool:
        """Apply one exchange; True if this robot's state changed (fixed-point methods)."""
        raise NotImplementedError

    def decision(self) -> int:
        raise NotImplementedError

    def check(self, msg: Message) -> None:
        """Semantic checks of a neighbour's message beyond the field schema (index ranges, ...)."""

    def fixed_now(self, received: Mapping[int, Message]) -> bool:
        """A fixed-point method may know from this exchange's messages alone that nothing changes
        any more (the resolution on a clique): it then stops without the confirming exchanges."""
        return False

    # -- what the runtime calls

    def outgoing(self) -> Message:
        msg = self.message()
        if self.fixed_point:
            msg["changed"] = self.changed
        return msg

    def step(self, received: Mapping[int, Message]) -> None:
        """Finish the current exchange with the neighbours' messages of it (own message excluded)."""
        final = self.fixed_point and self.fixed_now(received)
        if self.fixed_point:
            for msg in received.values():
                self.changed = max(self.changed, int(msg.get("changed", -1)))
        if self.update(received) and self.fixed_point:
            self.changed = self.exchange
        if final or (self.fixed_point and settled(self.exchange, self.ctx.hops, self.changed)):
            self._stopped = True
        self.exchange += 1

    def done(self) -> bool:
        """No further exchange is needed: the budget is spent, or (fixed-point methods) settled."""
        return self._stopped or self.exchange >= self.budget

    def exchanges_used(self) -> int:
        """Exchanges that carried information: to the fixed point for fixed-point methods, else all."""
        return self.changed + 1 if self.fixed_point else self.exchange


# ---------------------------------------------------------------------------- validation

@functools.cache
def _schema(cls: type[RobotMethod]) -> tuple[frozenset, tuple]:
    """A method's fields as checked per message: (names, ((name, kind, dtype or None, shape), ...))."""
    fields = dict(cls.fields)
    if cls.fixed_point:
        fields["changed"] = Field("int")
    rows = tuple((name, f.kind, None if f.kind in ("int", "float") else np.dtype(f.kind), f.shape)
                 for name, f in fields.items())
    return frozenset(fields), rows


def check_message(cls: type[RobotMethod], msg: Any, robots: int, goals: int) -> Message:
    """Validate a decoded message against a method's field schema; raises MessageError."""
    if not isinstance(msg, dict):
        raise MessageError("schema", "a method message is a map")
    names, rows = _schema(cls)
    if msg.keys() - names:
        raise MessageError("schema", f"unknown field(s) {sorted(msg.keys() - names)} for {cls.name}")
    bounds = {"M": goals, "N": robots, "K": goals}
    for name, kind, dtype, shape in rows:
        if name not in msg:
            raise MessageError("schema", f"missing field {name!r} for {cls.name}")
        v = msg[name]
        if kind == "int":
            if not isinstance(v, int | np.integer) or isinstance(v, bool):
                raise MessageError("schema", f"{name} must be an integer")
        elif kind == "float":
            if not isinstance(v, float | int | np.floating) or isinstance(v, bool) or np.isnan(v):
                raise MessageError("schema", f"{name} must be a number")
        else:
            if not isinstance(v, np.ndarray) or v.dtype != dtype or v.ndim != len(shape):
                raise MessageError("shape", f"{name} must be a {len(shape)}-D {kind} tensor")
            for size, want in zip(v.shape, shape, strict=True):
                if isinstance(want, int):
                    if size != want:
                        raise MessageError("shape", f"{name} has size {size}, expected {want}")
                elif want in bounds and size > bounds[want]:
                    raise MessageError("shape", f"{name} has size {size} > {want} = {bounds[want]}")
            if dtype.kind == "f" and np.isnan(v).any():
                raise MessageError("not_finite", f"{name} has NaN")
    return msg


# ---------------------------------------------------------------------------- the synchronous reference

def component_hops(adjacency: np.ndarray) -> np.ndarray:
    """Per robot, the diameter of its connected component (hops), int [N]. adjacency [N, N] bool.

    Reachability by matrix products (R_k = robots within k hops), not a BFS per robot: a mission's
    graph at 50 robots costs a few products, not thousands of Python steps."""
    n = adjacency.shape[0]
    a = (np.asarray(adjacency, dtype=bool) | np.eye(n, dtype=bool)).astype(np.float32)
    reach = np.eye(n, dtype=bool)
    ecc = np.zeros(n, dtype=np.int64)
    for k in range(1, n + 1):
        grown = (reach.astype(np.float32) @ a) > 0
        changed = (grown != reach).any(axis=1)
        if not changed.any():
            break
        ecc[changed] = k
        reach = grown
    return (np.where(reach, ecc[None, :], 0)).max(axis=1)


def contexts(adjacency: np.ndarray, goals: int, rounds: int, start: np.ndarray | None = None,
             msg_bytes: int | None = None, exchanges_max: int | None = None) -> list[RobotContext]:
    """The RobotContext of every robot of one instance (adjacency [N, N] with its diagonal) with M
    = `goals` goals (M < N: padded with holds, `padded_context`)."""
    n = adjacency.shape[0]
    hops = component_hops(adjacency)
    graph = np.asarray(adjacency, dtype=bool)
    start = None if start is None else np.asarray(start, dtype=np.int64)
    return [padded_context(RobotContext(i, n, goals, tuple(int(k) for k in np.flatnonzero(adjacency[i]) if k != i),
                                        int(hops[i]), rounds, start, msg_bytes, graph,
                                        exchanges_max=exchanges_max))
            for i in range(n)]


def shared_start(cls: type[RobotMethod], batch: int, robots: int, goals: int, seed: int) -> np.ndarray | None:
    """The shared random start [B, N] a method needs (None if it needs none), as the batched
    `Method.assign(..., seed=seed)` draws it: callers need not know which methods read it."""
    if not cls.needs_start:
        return None
    from fleet.methods._common import initial_assignment

    # Over the padded columns (M < N: the holds too), as the batched method draws it.
    return initial_assignment(batch, robots, padded_goals(goals, robots), np.random.default_rng(seed))


def check_start(ctx: RobotContext, name: str) -> None:
    """The shared start a method reads (`needs_start`) must be one column of this robot's costs per
    robot, all distinct (drawn by `shared_start` over the padded columns); a clear ValueError if not."""
    start = ctx.start
    if start is None or ctx.graph is None:
        raise ValueError(f"{name} needs the shared random start (ctx.start) and the topology (ctx.graph)")
    if (start.shape != (ctx.robots,) or start.min() < 0 or start.max() >= ctx.goals
            or np.unique(start).size != start.size):
        raise ValueError(f"{name} needs a one-to-one start over its {ctx.goals} columns (shared_start), "
                         f"got {start.tolist()[:8]}")


def options_for(cls: type[RobotMethod], options: Mapping) -> dict:
    """The options a method's constructor takes, of those a fleet has (the dgnn weights, ...)."""
    import inspect

    return {k: v for k, v in options.items() if k in inspect.signature(cls).parameters}


def run_exchanges(robots: Sequence[RobotMethod], max_exchanges: int | None = None,
                  drop: Callable[[int, int, int], bool] | None = None) -> int:
    """Run robots of one instance synchronously until all are done; returns the exchanges run.

    A robot that is done stands by its last message (its neighbours keep receiving it).
    `drop(exchange, sender, receiver)` loses that message (a lost link, a robot gone)."""
    last: dict[int, Message] = {}
    ran = 0
    while not all(r.done() for r in robots) and (max_exchanges is None or ran < max_exchanges):
        for r in robots:
            if not r.done():
                last[r.ctx.robot] = r.outgoing()
        for r in robots:
            if not r.done():
                i = r.ctx.robot
                r.step({k: last[k] for k in r.ctx.neighbours if k in last and not (drop and drop(ran, k, i))})
        ran += 1
    return ran


class ResolutionRobot(RobotMethod):
    """The shared greedy conflict resolution (fleet.resolve) as exchanges of claims (goal, cost)."""

    name = "resolve"
    fields = {"goal": Field("int"), "cost": Field("float")}
    fixed_point = True

    def __init__(self, ctx: RobotContext, costs: np.ndarray, choice: int):
        super().__init__(ctx, costs)
        self.resolver = RobotResolver(ctx.robot, self.costs, choice)

    def message(self) -> Message:
        goal, cost = self.resolver.claim()
        return {"goal": goal, "cost": cost}

    def check(self, msg: Message) -> None:
        goal, cost = int(msg["goal"]), float(msg["cost"])
        if not -1 <= goal < self.ctx.goals or (goal < 0) != bool(np.isinf(cost)) or cost < 0:
            raise MessageError("range", "a claim is a goal of this set at a finite cost >= 0, or -1 at inf")

    def update(self, received: Mapping[int, Message]) -> bool:
        return self.resolver.step({k: (int(m["goal"]), float(m["cost"])) for k, m in received.items()})

    def fixed_now(self, received: Mapping[int, Message]) -> bool:
        # A robot that keeps its goal through an exchange keeps it for good. It loses a goal only to
        # a neighbour that claims it too; a neighbour that changes its claim takes a goal that none
        # of its neighbours claimed in that exchange, so never this one, which it heard claimed. So
        # the robot stops now and its final claim stands (its decision cannot change), instead of
        # confirming the fixed point over the graph's diameter: the resolution's exchanges follow
        # the conflicts, not the graph. Every robot's decision is the one `fleet.resolve.resolve`
        # reaches, and the last robot to change still counts every round (`exchanges_used`).
        goal, cost = self.resolver.claim()
        return goal >= 0 and not any(
            int(m["goal"]) == goal and (float(m["cost"]) < cost or (float(m["cost"]) == cost and k < self.ctx.robot))
            for k, m in received.items())

    def decision(self) -> int:
        return self.resolver.choice


@dataclasses.dataclass
class RobotsResult:
    """What `run_robots` returns, per instance (the batched `AssignResult` has the same fields)."""

    assignment: np.ndarray  # int [B, N] after the resolution (the method's choice without it)
    choice: np.ndarray  # int [B, N]: the method's own decision before resolution
    method_exchanges: np.ndarray  # int [B]: exchanges of the method (to its fixed point where it has one)
    resolution_rounds: np.ndarray  # int [B]
    scores: np.ndarray | None = None  # float [B, N, M] where the method has them (dgnn)
    refine_exchanges: np.ndarray | None = None  # int [B]: the refinement's (fleet.refine), when it ran

    @property
    def exchanges(self) -> np.ndarray:
        extra = 0 if self.refine_exchanges is None else self.refine_exchanges
        return self.method_exchanges + self.resolution_rounds + extra


def effective_rounds(cls: type[RobotMethod], rounds: int, exchanges_max: int | None) -> int:
    """The method's rounds once a cap on the exchanges in all is applied."""
    if exchanges_max is None:
        return rounds
    return max(0, min(rounds, exchanges_max // cls.exchanges_per_round))


def resolution_budget(robots: int, method_exchanges: int, exchanges_max: int | None) -> int:
    """Resolution rounds left: N by default, what the cap leaves after the method otherwise."""
    return robots if exchanges_max is None else max(0, exchanges_max - method_exchanges)


def run_robots(cls: type[RobotMethod], costs: np.ndarray, adjacency: np.ndarray, rounds: int, *,
               start: np.ndarray | None = None, resolve: bool = True, exchanges_max: int | None = None,
               msg_bytes: int | None = None, drop: Callable[[str, int, int, int], bool] | None = None,
               refine_rounds: int | str = 0, **options) -> RobotsResult:
    """Every robot of every instance run apart, one RobotMethod each, synchronously on the adjacency.

    costs [B, N, M], adjacency [B, N, N]; start [B, N] is the shared random start (LH, D-CAPT).
    `drop(phase, exchange, sender, receiver)` loses messages ("round": the method, "resolve",
    "settle", "swap"). With M < N each robot pads its row with holds (`pad_holds`) as the agents
    do; a robot that decides a hold column gets -1. `refine_rounds` not 0: the refinement
    (fleet.refine: settle, then that many swap rounds, "auto": by team size) follows the resolution."""
    b, n, m = costs.shape
    rounds = effective_rounds(cls, rounds, exchanges_max)
    assignment = np.full((b, n), -1, dtype=np.int64)
    choice = np.full((b, n), -1, dtype=np.int64)
    method_ex = np.zeros(b, dtype=np.int64)
    res_rounds = np.zeros(b, dtype=np.int64)
    refine_ex = np.zeros(b, dtype=np.int64) if refine_rounds != 0 else None
    scores = None
    for bi in range(b):
        ctxs = contexts(adjacency[bi], m, rounds, None if start is None else start[bi], msg_bytes, exchanges_max)
        robots = [cls(ctx, costs[bi, i], **options) for i, ctx in enumerate(ctxs)]
        run_exchanges(robots, drop=None if drop is None else lambda e, k, i: drop("round", e, k, i))
        choice[bi] = [r.decision() for r in robots]
        method_ex[bi] = max(r.exchanges_used() for r in robots)
        if hasattr(robots[0], "scores"):
            if scores is None:
                scores = np.zeros((b, n, m))
            scores[bi] = [r.scores()[:m] for r in robots]
        if not resolve:
            assignment[bi] = choice[bi]
            continue
        # Each robot's resolution budget from what it knows: its own count of the method's exchanges.
        res = []
        for i, (ctx, r) in enumerate(zip(ctxs, robots, strict=True)):
            budget = resolution_budget(n, r.exchanges_used(), exchanges_max)
            res.append(ResolutionRobot(dataclasses.replace(ctx, rounds=budget), costs[bi, i], int(choice[bi, i])))
        run_exchanges(res, drop=None if drop is None else lambda e, k, i: drop("resolve", e, k, i))
        assignment[bi] = [r.decision() for r in res]
        res_rounds[bi] = max(r.exchanges_used() for r in res)
        if refine_rounds != 0:
            from fleet.refine import refine_robots

            rows = np.stack([r.costs for r in res])  # the padded rows (holds included)
            assignment[bi], refine_ex[bi] = refine_robots(ctxs, rows, assignment[bi], refine_rounds, drop)
    return RobotsResult(unpad(assignment, m), unpad(choice, m), method_ex, res_rounds, scores, refine_ex)
