"""One robot's side of one mission, as a pure state machine: messages and clock readings in,
messages to publish and the decision out. No sockets, no threads, no clock of its own.

    protocol = MissionProtocol(me, goals, plan, ready, now)
    out = protocol.start(position, now)      # the join (with exchange 0 when the method allows)
    protocol.receive(msg, now)               # every validated wire message of this mission
    protocol.left(robot) / protocol.joined(robot)   # liveliness of the fleet's ready tokens
    if protocol.can_advance(): out = protocol.poll(now)
    out = protocol.poll(now)                 # also when `deadline()` has passed

The phases: the start barrier (every robot that was ready when the goal set came has joined, sat
out or left), the method's exchanges (any RobotMethod of fleet.methods.ROBOT_REGISTRY), the
shared conflict resolution (fleet.methods.per_robot.ResolutionRobot), when the fleet's plan asks
for it the refinement (fleet.refine: "settle", then "swap"), the decision. Each exchange
waits for the neighbours' messages of that exchange, until a neighbour is known to have stopped
(a `final` message or its decision stands for it), has left (its ready token is gone), or the
round timeout passes; then it goes on without the missing ones, and says so. Late messages (of an
exchange already finished) and duplicates are dropped and counted. The I/O layer (agent/daemon.py)
publishes what `start` and `poll` return and flies the decision.

Every agent computes the mission's communication graph from the same data (the joins), so all
agree on who is whose neighbour without a central step; ids in fleet order index the robots, as
the rows of the instance `fleet assign` would get (`MissionProtocol.instance`).
"""

from __future__ import annotations

import collections
import dataclasses
import zlib
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence

import numpy as np

from fleet import wire
from fleet.methods import robot_method
from fleet.methods.per_robot import (
    MessageError,
    ResolutionRobot,
    RobotContext,
    RobotMethod,
    check_message,
    component_hops,
    effective_rounds,
    options_for,
    padded_context,
    padded_goals,
    resolution_budget,
    shared_start,
    unpad,
)
from fleet.refine import SettleRobot, SwapRobot, phase_contexts
from fleet.resolve import RobotResolver

PHASES = wire.EXCHANGE_PHASES  # round, resolve, settle, swap: the exchange phases, in order

# A kept goal's robot prices every other goal at this many times (1 + its dearest cost) more.
KEEP_FACTOR = 1e3
MAX_CANDIDATES = 4  # messages kept per sender and exchange (duplicates, or forgeries before the real one)
MAX_ANSWERS = 2  # times a robot answers one neighbour's message of an exchange it is past
# A robot still waiting after this share of a phase's timeout repeats what it last sent: one lost
# message then costs a fraction of a timeout instead of the link for that exchange (Plan.resend_share).
RESEND_SHARE = 1 / 3

Link = Callable[[str, str, tuple, tuple], bool]  # (robot a, robot b, position a, position b) -> they hear each other


def sq_distances(position, goal_positions: np.ndarray) -> np.ndarray:
    """The robot's costs: horizontal (ENU x, y) squared distance to every goal, the planar costs the
    model was trained on. Altitude is flown, not priced: goals are at flight altitude and drones
    stand on the ground, and a z term would add the same ~altitude² to every cost."""
    p = np.asarray(position, dtype=np.float64).reshape(-1)
    d = np.asarray(goal_positions, dtype=np.float64)[:, :2] - p[None, :2]
    return (d ** 2).sum(-1)


def link_matrix(participants: Sequence[str], positions: Mapping[str, object], link: Link) -> np.ndarray:
    """Who hears whom among the participants, bool [P, P] with a true diagonal, by the fleet's link
    rule on the joined positions (vectorized when the rule offers `matrix`, as the fleet's does)."""
    ids = list(participants)
    if hasattr(link, "matrix"):
        adjacency = np.asarray(link.matrix(ids, [positions[r] for r in ids]), dtype=bool)
    else:
        adjacency = np.zeros((len(ids), len(ids)), dtype=bool)
        for i, a in enumerate(ids):
            for j in range(i + 1, len(ids)):
                adjacency[i, j] = adjacency[j, i] = link(a, ids[j], positions[a], positions[ids[j]])
    return adjacency | np.eye(len(ids), dtype=bool)


def neighbour_graph(participants: Iterable[str], positions: Mapping[str, object], link: Link) -> dict[str, set[str]]:
    """The same as `link_matrix`, as {robot: its neighbours}."""
    ids = list(participants)
    adjacency = link_matrix(ids, positions, link)
    return {a: {ids[k] for k in np.flatnonzero(adjacency[i]) if k != i} for i, a in enumerate(ids)}


def diameter(graph: Mapping[str, set[str]]) -> int:
    """Largest hop distance between two robots that can reach each other (0 without links)."""
    best = 0
    for start in graph:
        seen = {start: 0}
        todo = deque([start])
        while todo:
            a = todo.popleft()
            for b in graph[a]:
                if b not in seen:
                    seen[b] = seen[a] + 1
                    todo.append(b)
        best = max(best, max(seen.values()))
    return best


def mission_seed(mission: str) -> int:
    """The seed every robot derives from the mission id for a method's shared random start
    (LH, D-CAPT): `fleet assign --seed` with this value reproduces it."""
    return zlib.crc32(mission.encode())


@dataclasses.dataclass(frozen=True)
class Plan:
    """How the fleet runs its missions (from the fleet config): the same for every robot."""

    fleet_ids: tuple[str, ...]  # the fleet's robots, in fleet order
    method: str
    rounds: int  # the method's round budget L
    link: Link
    barrier_timeout: float
    round_timeout: float
    options: Mapping = dataclasses.field(default_factory=dict)  # method options (the dgnn weights)
    exchanges_max: int | None = None
    msg_bytes: int | None = None
    resend_share: float = RESEND_SHARE  # a waiting robot repeats its messages after this share of a timeout; 0: never
    refine_rounds: int | str = 0  # the refinement (fleet.refine) after the resolution: swap rounds or "auto"; 0: off

    def last_phase(self) -> str:
        """The phase whose final message is a robot's decision (a claim: goal and cost)."""
        return "swap" if self.refine_rounds != 0 else "resolve"


@dataclasses.dataclass(frozen=True)
class Note:
    """Something the I/O layer should log."""

    level: str  # "info" or "warning"
    text: str


@dataclasses.dataclass(frozen=True)
class Resend:
    """A message sent again, to the robots `to` only (None: to everyone, as a join always goes).
    Repeats and answers are addressed: on a fleet where robots wait for a slow one (not for a lost
    message), a broadcast repeat would cost every robot a decode per repeat and slow it further."""

    msg: object
    to: tuple[str, ...] | None = None


@dataclasses.dataclass(frozen=True)
class Decided:
    done: wire.Done


class MissionProtocol:
    """One robot's side of one mission (see the module docstring)."""

    def __init__(self, me: str, goals: wire.GoalSet, plan: Plan, ready: Iterable[str], now: float,
                 wall_offset: float = 0.0):
        """`now` is the caller's clock (monotonic); `wall_offset` turns it into unix time for the
        decision's timings (`arrived`, `decided`), which the ground station compares across robots."""
        self.me, self.goals, self.plan = me, goals, plan
        self.wall_offset = wall_offset
        self.fleet = goals.fleet
        self.order = {r: i for i, r in enumerate(plan.fleet_ids)}
        self.cls: type[RobotMethod] = robot_method(plan.method)
        self.options = options_for(self.cls, plan.options)
        self.ready = set(ready) | {me}
        self.expected = set(self.ready)
        self.arrived = now
        self.phase = "new"  # new, join, round, resolve, settle, swap, decided, sat_out
        self.joins: dict[str, wire.Join] = {}
        # phase -> exchange -> sender -> candidate messages, in arrival order: the first that passes
        # the method's checks when the exchange is processed is used (a forged or broken message
        # that came first cannot shut the real one out).
        self.inbox: dict[str, dict[int, dict[str, list[wire.Exchange]]]] = {p: {} for p in PHASES}
        self.final: dict[str, dict[str, wire.Exchange]] = {p: {} for p in PHASES}
        self.done: dict[str, wire.Done] = {}
        self.invalid: collections.Counter = collections.Counter()
        self.dropped: collections.Counter = collections.Counter()
        self.timeouts = 0
        self.resent = 0  # messages repeated while waiting (RESEND_SHARE)
        self._asked = False  # a repeated join named this robot as missing
        self._asked_for: set[tuple[str, str, int]] = set()  # (neighbour, phase, exchange) it is behind at
        self._answered: collections.Counter = collections.Counter()  # answers per such request
        self._seen: set[tuple[str, str, int]] = set()  # (sender, phase, exchange) of the messages filed
        self._history: dict[tuple[str, int], wire.Exchange] = {}  # what this robot sent, by exchange, in order
        self._answered_at = -float("inf")
        self._resend_at: float | None = None
        self._missed: set[tuple[str, int, str]] = set()  # (phase, exchange, neighbour) gone on without
        self._rejected = False
        self.participants: list[str] = []
        self.neighbours: list[str] = []
        self.hear: frozenset[str] | None = None  # neighbours, once the barrier is past
        self.robot: RobotMethod | None = None
        self.resolution: ResolutionRobot | None = None
        self.settling: SettleRobot | None = None  # the refinement's phases (Plan.refine_rounds != 0)
        self.swapping: SwapRobot | None = None
        self.flight: RobotResolver | None = None  # the decision, as the in-flight resolution goes on from it
        self.position: tuple[float, float, float] | None = None
        self.costs: np.ndarray | None = None
        self.exchange = 0
        self.phase_started = now
        self._deadline: float | None = None
        self.rounds_ms: list[float] = []
        self.barrier_ms = 0.0
        self.choice = -1
        self.method_exchanges = 0
        self.result: wire.Done | None = None
        self.refusal: str | None = None  # why this robot took no part, when it could not
        self.current: str | None = None  # the goal it flies to, kept if it hears nobody (`start`)
        self.alone_keeps = False

    # ------------------------------------------------------------------ events in

    def start(self, position, now: float, keep: str | None = None, current: str | None = None) -> list:
        """The robot's position (None: it has none, and sits the mission out) -> the join.

        `keep`: the id of a goal this robot is at and keeps (the fleet's policy for robots already
        at their goals in a re-plan): its own costs make every other goal dearer than any
        assignment, so every method leaves it there unless it must move. `current`: the goal it
        flies to now, kept the same way if it turns out to hear nobody (it cannot learn whether a
        cheaper goal is free, and the one it has was its own in the last plan)."""
        self.phase_started = now
        self.current = current if keep is None else None
        if position is None or not np.isfinite(np.asarray(position, dtype=np.float64)).all():
            self.phase = "sat_out"
            return [wire.Join(self.fleet, self.goals.mission, self.me, None, True),
                    Note("warning", f"sitting out mission {self.goals.mission}: no position")]
        self.position = tuple(float(v) for v in np.asarray(position, dtype=np.float64).reshape(-1)[:3])
        with np.errstate(over="ignore", invalid="ignore"):
            self.costs = sq_distances(self.position, self.goals.positions)
        if not np.isfinite(self.costs).all():  # a coordinate so large that its squared distance is not a number
            self.phase = "sat_out"
            self.refusal = "goal set refused: a goal's cost is not finite (coordinates out of range)"
            return [wire.Join(self.fleet, self.goals.mission, self.me, None, True), Note("warning", self.refusal)]
        self.raw_costs = self.costs.copy()
        if keep is not None and keep in self.goals.ids:
            self._keep(keep)
        round0 = None
        # Exchange 0 rides on the join unless the costs need the joins first: priorities, or fewer
        # goals than the fleet has robots (the hold columns count the participants, and a robot
        # not yet ready may still join).
        if self.cls.early_message and not self._tiered() and len(self.goals.ids) >= len(self.plan.fleet_ids):
            # The method's exchange 0 needs nothing of the graph: it rides on the join.
            try:
                self.robot = self._make_robot(self._context(provisional=True))
            except ValueError as exc:
                self.phase, self.refusal = "sat_out", f"goal set refused by {self.plan.method}: {exc}"
                return [wire.Join(self.fleet, self.goals.mission, self.me, None, True), Note("warning", self.refusal)]
            round0 = self._exchange("round", 0, self.robot.outgoing(), record=False)
        join = wire.Join(self.fleet, self.goals.mission, self.me, self.position, False, round0)
        self.joins[self.me] = join
        self.phase = "join"
        self._deadline = now + self.plan.barrier_timeout
        self._resend_at = self._next_repeat(now)
        return [join]

    def receive(self, msg, now: float) -> None:
        """File one validated wire message of this mission (Join, Exchange or Done). Cheap: the
        work happens in `poll`. Messages that do not fit are dropped and counted by reason."""
        if msg.robot == self.me or msg.mission != self.goals.mission:
            return
        if msg.robot not in self.order:
            self.invalid["unknown_sender"] += 1
            return
        if self.participants and msg.robot not in self.participants and not isinstance(msg, wire.Join):
            self.dropped["not_participant"] += 1
            return
        if isinstance(msg, wire.Join):
            if self.me in msg.missing:  # a robot at the barrier never heard our join: `answers`
                self._asked = True
            if msg.robot in self.joins:
                self.dropped["duplicate"] += 1
                return
            if msg.round0 is not None and not (self._valid(msg.round0) and self._checked(msg.round0)):
                return  # an invalid part invalidates the whole join: its position is not used either
            if self.phase not in ("new", "join"):
                self.dropped["late"] += 1
                return
            self.joins[msg.robot] = msg
            if msg.round0 is not None:
                self.inbox["round"].setdefault(0, {})[msg.robot] = [msg.round0]
        elif isinstance(msg, wire.Exchange):
            if self.hear is not None and msg.robot not in self.hear:
                self.dropped["not_neighbour"] += 1
                return
            key = (msg.robot, msg.phase, msg.round)
            if self._past(msg.phase, msg.round):
                self._note_repeat(key, True)
                if (msg.final and msg.phase == self.phase and msg.robot not in self.final[msg.phase]
                        and self._valid(msg) and self._checked(msg)):
                    # A final message that comes after its exchange still stands for ours and later.
                    self.final[msg.phase][msg.robot] = msg
                    return
                if (msg.phase, msg.round, msg.robot) in self._missed:  # we went on without it: too late
                    self.dropped["late"] += 1
                return
            if not self._valid(msg):
                return
            self._note_repeat(key, (msg.phase, msg.round) in self._history)
            candidates = self.inbox[msg.phase].setdefault(msg.round, {}).setdefault(msg.robot, [])
            if len(candidates) >= MAX_CANDIDATES:
                self.dropped["duplicate"] += 1
                return
            candidates.append(msg)
        elif isinstance(msg, wire.Done):
            if msg.goal >= len(self.goals.ids):
                self.invalid["range"] += 1
                return
            self.done.setdefault(msg.robot, msg)

    def left(self, robot: str) -> None:
        """A robot's ready token is gone: it is not waited for any more."""
        self.ready.discard(robot)

    def joined(self, robot: str) -> None:
        self.ready.add(robot)

    def deadline(self) -> float | None:
        """When `poll` should be called at the latest: the phase's timeout, or the next repeat."""
        if self.phase != "join" and self.phase not in PHASES:
            return None
        return min(t for t in (self._deadline, self._resend_at) if t is not None)

    def can_advance(self) -> bool:
        """Whether `poll` would make progress now (what the I/O layer waits for, under its lock)."""
        wait = self.awaiting()
        return wait is not None and not wait[3]

    def awaiting(self) -> tuple[str, str, int, set[str]] | None:
        """What `poll` waits for, as (phase, mission, exchange, robots whose message is still
        missing), or None: the fields of `wire.peek_key`, so an I/O layer that files messages unread
        can tell from a key alone whether the last one it waits for is in, and only then read them
        all (the set is the caller's to shrink)."""
        mission = self.goals.mission
        if self.phase == "join":
            return "join", mission, 0, {r for r in self.expected if r not in self.joins and r in self.ready}
        if self.phase in PHASES:
            return self.phase, mission, self.exchange, {n for n in self.neighbours
                                                        if not (self._heard(self.phase, n) or self._gone(n))}
        return None

    def poll(self, now: float) -> list:
        """Advance as far as the messages received (and the clock) allow; returns what to publish
        (wire messages), Notes, and at the end one Decided."""
        out: list = self.answers(now)
        while self.phase == "join" or self.phase in PHASES:
            ready = self.can_advance()
            if not ready and (self._deadline is None or now < self._deadline):
                if self._resend_at is not None and now >= self._resend_at:
                    out.extend(self._repeats(now))
                break
            if self.phase == "join":
                self._after_barrier(now, ready, out)
            else:
                self._finish_exchange(now, out)
        return out

    def _note_repeat(self, key: tuple[str, str, int], ours_sent: bool) -> None:
        """A neighbour's message of an exchange seen before is a repeat: it is waiting, perhaps for
        our message of that exchange (or our final one before it), which `answers` sends again. A
        first copy is only a slower neighbour's, as on any lossless run: no answer."""
        if key in self._seen and ours_sent and self._answered[key] < MAX_ANSWERS:
            self._asked_for.add(key)
        self._seen.add(key)

    def _final(self, phase: str) -> wire.Exchange | None:
        """This robot's final message of `phase`, if it sent one (it stands for every later exchange)."""
        return next((m for m in self._history.values() if m.final and m.phase == phase), None)

    def answers(self, now: float) -> list:
        """What robots behind this one still need of it: its join, when a robot still at the
        barrier has said it never heard it (its repeated join's `missing`; at most once per half
        repeat interval, so forged requests cannot make it flood), and its message of the exchange
        a neighbour is still at (its repeats say so), or its final one before it (at most
        MAX_ANSWERS times per neighbour and exchange). Also after the decision: the I/O layer asks
        the mission it flies."""
        if self.plan.resend_share <= 0:
            return []
        out = []
        if self._asked and self.me in self.joins and \
                now - self._answered_at >= 0.5 * self.plan.resend_share * self._repeat_timeout():
            out.append(Resend(self.joins[self.me]))
            self._asked, self._answered_at = False, now
        wanted: dict[int, tuple[wire.Exchange, list[str]]] = {}  # id(message) -> it, the robots that need it
        for key in sorted(self._asked_for):
            self._answered[key] += 1  # bounded: two robots past an exchange never answer each other for ever
            robot, phase, rnd = key
            msg = self._history.get((phase, rnd))
            fin = self._final(phase)
            if msg is None and fin is not None and fin.round <= rnd:
                msg = fin
            if msg is None and (phase, rnd) == ("round", 0) and self.joins.get(self.me) is not None:
                if self.joins[self.me].round0 is not None and not out:  # exchange 0 rode on the join
                    out.append(Resend(self.joins[self.me]))
                continue
            if msg is not None:
                to = wanted.setdefault(id(msg), (msg, []))[1]
                if robot not in to:
                    to.append(robot)
        out += [Resend(msg, tuple(to)) for msg, to in wanted.values()]
        self._asked_for.clear()
        self.resent += len(out)
        return out

    def _repeats(self, now: float) -> list:
        """What a robot still waiting sends again. At the barrier, its join to everyone, naming the
        robots it has not heard (they answer, `answers`). In an exchange, to the neighbours it
        still waits for, its final messages and its last two exchange messages: such a neighbour
        may have lost the one before and be stuck there (or, stuck at the barrier without our
        join, it names us). Receivers drop what they have (`duplicate`, or silently for an
        exchange they finished) and answer what they are past."""
        out: list = []
        wait = self.awaiting()
        if self.phase == "join":  # naming whom it waits for, who answer even if they have decided
            missing = sorted(wait[3])
            out.append(Resend(dataclasses.replace(self.joins[self.me], missing=tuple(missing[:wire.MAX_MISSING]))))
        elif wait is not None and wait[3]:
            # To the neighbours it still waits for only. A final message stands for every later
            # exchange: a neighbour still in that phase may wait for it however far this robot
            # has gone since.
            to = tuple(sorted(wait[3]))
            sent = list(self._history.values())  # the last two: a neighbour may be one exchange behind
            out.extend(Resend(msg, to) for msg in sent[:-2] if msg.final)
            out.extend(Resend(msg, to) for msg in sent[-2:])
        self.resent += len(out)
        self._resend_at = self._next_repeat(now)
        return out

    def _repeat_timeout(self) -> float:
        """The timeout repeats are a share of: the round timeout, also at the barrier (the
        neighbours of a robot stuck there give up on it after one round timeout)."""
        return min(self.plan.round_timeout, self.plan.barrier_timeout)

    def _next_repeat(self, now: float) -> float | None:
        share = self.plan.resend_share
        return now + share * self._repeat_timeout() if share > 0 else None

    # ------------------------------------------------------------------ phases

    def _after_barrier(self, now: float, complete: bool, out: list) -> None:
        if not complete:
            missing = sorted(r for r in self.expected if r not in self.joins)
            out.append(Note("warning", f"mission {self.goals.mission}: start barrier timed out without "
                                       + ", ".join(missing)))
        self.participants = sorted((r for r, j in self.joins.items() if not j.sit_out), key=self.order.__getitem__)
        positions = {r: self.joins[r].position for r in self.participants}
        self.adjacency = link_matrix(self.participants, positions, self.plan.link)
        me = self.participants.index(self.me)
        self.neighbours = [self.participants[k] for k in np.flatnonzero(self.adjacency[me]) if k != me]
        self.hops = int(component_hops(self.adjacency)[me])
        self.hear = frozenset(self.neighbours)
        self.index = {r: i for i, r in enumerate(self.participants)}
        if self._tiered():
            self.costs = self.costs + self._priority_penalty(positions)
        sent = self.robot is not None  # exchange 0 went out with the join
        self.alone_keeps = (not self.neighbours and self.current in self.goals.ids and len(self.participants) > 1)
        if self.alone_keeps:  # alone in the graph: it stays on its goal rather than guess at another
            out.append(Note("info", f"mission {self.goals.mission}: no neighbour heard, keeping goal {self.current}"))
        self.barrier_ms = 1000 * (now - self.phase_started)
        try:
            ctx = self._context()
            if sent:
                self.robot.ctx = ctx  # the provisional context of exchange 0 becomes the mission's
            else:
                self.robot = self._make_robot(ctx)
        except ValueError as exc:  # e.g. a one-to-one start with fewer goals than robots
            self._refuse(now, out, f"{self.plan.method} cannot run this mission: {exc}")
            return
        self._start_phase("round", now, out, first_sent=sent)

    def _start_phase(self, phase: str, now: float, out: list, first_sent: bool = False) -> None:
        self.phase, self.exchange, self.phase_started = phase, 0, now
        robot = self._robot_of(phase)
        if robot.done():  # a budget of 0 exchanges
            self._end_phase(now, out)
            return
        if not first_sent:
            out.append(self._exchange(phase, 0, robot.outgoing()))
        self._exchange_started = now
        self._deadline = now + self.plan.round_timeout
        self._resend_at = self._next_repeat(now)

    def _finish_exchange(self, now: float, out: list) -> None:
        phase, e = self.phase, self.exchange
        robot = self._robot_of(phase)
        received, missing = {}, []
        for n in self.neighbours:
            msg = self._take(phase, n)
            if msg is not None:
                received[self.index[n]] = msg
            elif not self._gone(n) and not self._rejected:
                missing.append(n)
        if missing:
            self.timeouts += len(missing)
            self._missed.update((phase, e, n) for n in missing)
            out.append(Note("warning", f"mission {self.goals.mission} {phase} {e}: went on without "
                                       + ", ".join(missing)))
        try:
            robot.step(received)
        except Exception as exc:  # a message that passed every check and still breaks the method
            self.invalid["method_error"] += 1
            self._refuse(now, out, f"{self.plan.method} failed at {phase} {e}: {type(exc).__name__}: {exc}"[:200])
            return
        if phase == "round":
            self.rounds_ms.append(round(1000 * (now - self._exchange_started), 3))
        if robot.done():
            # It stands by its last message: after a fixed point (its neighbours may not have seen
            # it yet), and after the resolution and the swaps, where its final claim is its decision.
            if phase in ("resolve", "swap") or robot.exchange < robot.budget:
                out.append(self._exchange(phase, e + 1, robot.outgoing(), final=True))
            self._end_phase(now, out)
            return
        self.exchange = e + 1
        out.append(self._exchange(phase, e + 1, robot.outgoing()))
        self._exchange_started = now
        self._deadline = now + self.plan.round_timeout
        self._resend_at = self._next_repeat(now)

    def _end_phase(self, now: float, out: list) -> None:
        if self.phase == "round":
            self.choice = self.goals.ids.index(self.current) if self.alone_keeps else self.robot.decision()
            self.method_exchanges = self.robot.exchanges_used()
            budget = resolution_budget(len(self.participants), self.method_exchanges, self.plan.exchanges_max)
            self.resolution = ResolutionRobot(dataclasses.replace(self._context(), rounds=budget), self.costs,
                                              self.choice)
            self._start_phase("resolve", now, out)
            return
        if self.phase == "resolve" and self.plan.refine_rounds != 0:
            settle_ctx, _ = phase_contexts(self._context(), self.plan.refine_rounds)
            self.settling = SettleRobot(settle_ctx, self.costs, self.resolution.decision())
            self._start_phase("settle", now, out)
            return
        if self.phase == "settle":
            _, swap_ctx = phase_contexts(self._context(), self.plan.refine_rounds)
            self.swapping = SwapRobot(swap_ctx, self.costs, self.settling.decision())
            self._start_phase("swap", now, out)
            return
        self._decide(now, out)

    def _refuse(self, now: float, out: list, reason: str) -> None:
        """This robot cannot take part after all: it decides no goal, says why, and holds. Its
        neighbours stop waiting for it when its round timeout passes."""
        self.refusal = reason
        out.append(Note("warning", f"mission {self.goals.mission}: {reason}"))
        ctx = padded_context(RobotContext(self.index[self.me], len(self.participants), len(self.goals.ids),
                                          tuple(self.index[k] for k in self.neighbours), self.hops, 0))
        self.resolution = ResolutionRobot(ctx, self.costs, -1)
        self.settling = self.swapping = None
        self._decide(now, out)

    def _decide(self, now: float, out: list) -> None:
        self.phase = "decided"
        self._deadline = self._resend_at = None
        m = len(self.goals.ids)
        self.flight = self._flight_resolver()
        goal, _ = self.flight.claim()
        goal, self.choice = unpad(goal, m), unpad(self.choice, m)  # a hold column: this robot holds
        # What the goal costs to fly to (the method may have seen penalties for a kept goal or priorities).
        cost = float(self.raw_costs[goal]) if goal >= 0 else float("inf")
        scores = self.robot.scores()[:m] if hasattr(self.robot, "scores") else np.zeros(0)
        res_rounds = self.resolution.exchanges_used()
        refined = [r for r in (self.settling, self.swapping) if r is not None]
        refine_used = sum(r.exchanges_used() for r in refined)
        timings = {"arrived": self.arrived + self.wall_offset, "decided": now + self.wall_offset,
                   "total_ms": round(1000 * (now - self.arrived), 3), "barrier_ms": round(self.barrier_ms, 3),
                   "rounds_ms": self.rounds_ms[:256], "resolve_rounds": res_rounds,
                   "exchanges_sent": (self.robot.exchange if self.robot else 0) + self.resolution.exchange
                   + sum(r.exchange for r in refined), "refine_exchanges": refine_used,
                   "timeouts": self.timeouts, "resent": self.resent,
                   "neighbours": len(self.neighbours), "participants": len(self.participants)}
        self.result = wire.Done(self.fleet, self.goals.mission, self.me, goal,
                                self.goals.ids[goal] if goal >= 0 else None, cost, self.choice, self.position,
                                np.asarray(scores, dtype=np.float32), tuple(self.participants), timings,
                                self.plan.method, self.method_exchanges + res_rounds + refine_used)
        out.append(self.result)
        out.append(Decided(self.result))

    # ------------------------------------------------------------------ helpers

    def _keep(self, goal_id: str) -> None:
        kept = self.goals.ids.index(goal_id)
        self.costs = self.costs + KEEP_FACTOR * (1.0 + float(self.costs.max()))
        self.costs[kept] = 0.0

    def _tiered(self) -> bool:
        """Goals of several priorities, more than the robots can serve: the method then sees a
        penalty per priority step below the highest (decided at the barrier, so no early exchange)."""
        p = self.goals.priorities
        if p is None or len(np.unique(p)) < 2:
            return False
        n = len(self.participants) if self.participants else len(self.expected)
        return len(self.goals.ids) > n or not self.participants

    def _priority_penalty(self, positions: Mapping[str, object]) -> np.ndarray:
        """Per goal, its priority rank below the highest (0, 1, ...) times a step larger than any
        assignment's total cost, computed from the joined positions (the same at every robot): every
        method that minimizes the total then serves the highest priorities first, lexicographically."""
        goal_xy = self.goals.positions[:, :2]
        worst = max(float(((goal_xy - np.asarray(positions[r], dtype=np.float64)[:2]) ** 2).sum(-1).max())
                    for r in self.participants)
        step = len(self.participants) * (worst + 1.0)
        levels = np.unique(self.goals.priorities)[::-1]  # highest first
        rank = np.searchsorted(-levels, -self.goals.priorities)
        return rank * step

    def _context(self, provisional: bool = False) -> RobotContext:
        m = len(self.goals.ids)
        rounds = effective_rounds(self.cls, self.plan.rounds, self.plan.exchanges_max)
        if provisional:
            return RobotContext(0, len(self.expected), m, (), 0, rounds, None, self.plan.msg_bytes,
                                exchanges_max=self.plan.exchanges_max)
        n = len(self.participants)
        start = shared_start(self.cls, 1, n, m, mission_seed(self.goals.mission))
        # With fewer goals than participants the methods see hold columns after the goals (pad_holds).
        return padded_context(RobotContext(self.index[self.me], n, m, tuple(self.index[k] for k in self.neighbours),
                                           self.hops, rounds, None if start is None else start[0],
                                           self.plan.msg_bytes, self.adjacency,
                                           exchanges_max=self.plan.exchanges_max))

    def _robot_of(self, phase: str) -> RobotMethod | None:
        """The robot of an exchange phase (None before the phase has started)."""
        return {"round": self.robot, "resolve": self.resolution, "settle": self.settling,
                "swap": self.swapping}[phase]

    def _flight_resolver(self) -> RobotResolver:
        """The decision as the in-flight resolution goes on from it: the resolution's resolver, or
        after the refinement one on its goal that remembers the goals lost on the way there."""
        if self.swapping is None:
            return self.resolution.resolver
        resolver = RobotResolver(self.resolution.resolver.robot_id, self.resolution.costs, self.swapping.decision())
        resolver.lost = self.resolution.resolver.lost | self.settling.lost
        if resolver.choice >= 0:
            resolver.lost[resolver.choice] = False
        return resolver

    def _make_robot(self, ctx: RobotContext) -> RobotMethod:
        return self.cls(ctx, self.costs, **self.options)

    def _exchange(self, phase: str, rnd: int, fields: dict, final: bool = False, record: bool = True) -> wire.Exchange:
        method = self._method_of(phase)
        msg = wire.Exchange(self.fleet, self.goals.mission, self.me, phase, rnd, method, fields, final)
        if record:  # kept for repeats and answers (an exchange 0 that rides on the join goes with it)
            self._history[phase, rnd] = msg
        return msg

    def _class_of(self, phase: str) -> type[RobotMethod] | None:
        refine = self.plan.refine_rounds != 0
        return {"round": self.cls, "resolve": ResolutionRobot, "settle": SettleRobot if refine else None,
                "swap": SwapRobot if refine else None}[phase]

    def _method_of(self, phase: str) -> str:
        return self.plan.method if phase == "round" else self._class_of(phase).name

    def _valid(self, msg: wire.Exchange) -> bool:
        """On arrival: the fleet's method, and the method's field schema."""
        cls = self._class_of(msg.phase)
        try:
            if cls is None:
                raise MessageError("phase", f"{msg.robot} sent a {msg.phase} exchange, this fleet does not refine")
            want = self._method_of(msg.phase)
            if msg.method != want:
                raise MessageError("method", f"{msg.robot} runs {msg.method!r}, this fleet {want!r}")
            # Bounds for any participant count (hold columns included); the method checks the rest.
            n = len(self.plan.fleet_ids)
            check_message(cls, msg.fields, n, padded_goals(len(self.goals.ids), n))
        except MessageError as exc:
            self.invalid[exc.reason] += 1
            return False
        return True

    def _checked(self, msg: wire.Exchange) -> bool:
        """When its exchange is processed: the method's own checks, which may depend on the state
        the robot is in at that exchange (a stage of dgnn-auction, the mission's model)."""
        robot = self._robot_of(msg.phase)
        if robot is None:  # a join before our own start, or a phase not started: checked when taken
            return True
        try:
            robot.check(msg.fields)
        except MessageError as exc:
            self.invalid[exc.reason] += 1
            return False
        return True

    def _past(self, phase: str, rnd: int) -> bool:
        """An exchange this robot has finished (neighbours may still be at it: nothing to count)."""
        order = ("new", "join", *PHASES, "decided")
        if self.phase not in order or order.index(self.phase) > order.index(phase):
            return True
        return self.phase == phase and rnd < self.exchange

    def _heard(self, phase: str, robot: str) -> bool:
        """Whether something stands for `robot` at the current exchange (checked when taken)."""
        if self.inbox[phase].get(self.exchange, {}).get(robot):
            return True
        fin = self.final[phase].get(robot)
        return (fin is not None and fin.round <= self.exchange) or (phase == "resolve" and robot in self.done)

    def _take(self, phase: str, robot: str) -> dict | None:
        """The message of `robot` for the current exchange: its first candidate that passes the
        method's checks, else its final message of an earlier exchange (or, resolving, its decision).
        Sets `_rejected` when candidates came but none passed (not a timeout: it spoke)."""
        self._rejected = False
        candidates = self.inbox[phase].get(self.exchange, {}).pop(robot, [])
        for i, msg in enumerate(candidates):
            if self._checked(msg):
                self.dropped["duplicate"] += len(candidates) - i - 1
                if msg.final:
                    self.final[phase][robot] = msg
                return msg.fields
        self._rejected = bool(candidates)
        fin = self.final[phase].get(robot)
        if fin is not None and fin.round <= self.exchange:
            return fin.fields
        if phase == "resolve" and robot in self.done:
            d = self.done[robot]  # finished before us: its decision stands for its claim
            return {"goal": d.goal, "cost": d.cost}
        return None

    def _gone(self, robot: str) -> bool:
        return robot not in self.ready
