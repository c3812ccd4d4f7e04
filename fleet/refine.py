"""Refinement after the conflict resolution: settle what it left, then swap goals between neighbours.

The resolution (fleet.resolve) settles the conflicts of one-hop neighbours only. Two robots that
do not hear each other may keep the same goal, and on the way one of them then crosses the arena
to whatever goal is still free: most of the optimality gap of every method at 50 robots comes
from there, not from wrong choices. The refinement is two more phases of the same mission:

1. **Settle** (`settle`, `SettleRobot`). Every robot relays a table: per goal, the best claim it
   knows, (cost, robot) in lexicographic order (6 B a goal: float32 cost, <u2 robot). A robot
   whose goal has a better claim somewhere in its part of the graph gives it up, remembers it as
   lost, and claims its cheapest goal that nobody it knows of claims and it has not lost (none:
   -1). The best claim on a goal belongs to a robot that still claims it (a robot gives up a goal
   only to a better claim on it), so a goal in a table is taken. At the fixed point every robot's
   goal is its own in every table of its part of the graph: no two robots that can reach each other
   share a goal. The step is deterministic and exchange-independent, so robots stop at the fixed
   point as the resolution does (`fleet.methods.per_robot.settled`). When the whole table does
   not fit `msg_bytes` (above ~195 goals at 1,400 B) a robot sends part of it, 8 B a claim with its
   goal (`sent_claims`): its own claim, the claims it learnt and has not sent yet, then those on
   its cheapest goals. Every claim learnt is sent on, so the fixed point is the same; it takes a
   few more exchanges when many claims are learnt at once.
2. **Swap**: `rounds` rounds from the settled goals (`swap_round`). In each, the round's leaders
   (fleet.methods.lh: fixed by the topology and a hash of the round) solve the assignment over
   the goals their groups hold, exactly, and the robots that no group holds swap goals in pairs
   among themselves (fleet.methods.dcapt: two neighbours swap when that lowers the sum of their
   costs). A group moves goals along chains of three robots or more (a robot sent across the
   arena by the settle comes back one group at a time), which pair swaps cannot; the pairs keep
   the robots of a sparse graph busy, where few have a leader among their neighbours. The total
   never rises and no goal is duplicated.

Measured on `generate` and `generate_varied` instances (bench/bench_refine.py): after the
resolution the gaps at 50 robots are tens of percent for DGNN-GA and CBAA; after the settle and 4
pair-swap rounds (the refinement of sessions 11-13) a few percent, and at 200 robots still 60-180 %
(pair swaps stop at chains); with 8 of these rounds 0.0-0.2 % at D >= 50 % up to 100 robots and
1.4-3.0 % at 200, and with the rounds by team size (`swap_rounds`, "auto") 0.0 % at D >= 50 % and
0.3-1.0 % at D = 20 % at 200 (bench_learning, DGNN-GA, both generators).

Costs inside the refinement are compared as float32 (what the table carries), ties to the lower
robot index, so every robot and the batched form (`refine`) order claims the same way.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from fleet.methods import dcapt, lh
from fleet.methods._common import check_budget, fields_bound, row_capacity
from fleet.methods.dcapt import DCAPTRobot
from fleet.methods.lh import LHRobot
from fleet.methods.per_robot import Field, Message, MessageError, RobotContext, RobotMethod, run_exchanges

# What the fleet and `fleet assign` run unless told otherwise: settle, then swap rounds by team
# size ("auto", `swap_rounds`): 8 up to 48 robots, one per 6 robots beyond. Chains of displacements
# grow with the team: on a sparse graph (D = 20 %, DGNN-GA L = 5, 1,400 B, 20 instances a cell)
# 8 rounds left E % at 1.2 / 19-31 / 33 % at N = 100 / 150 / 200, where 16 / 24 / 32 reach 0.2-0.6
# / 0.3-1.3 / 0.2 %; at D >= 50 % 8-12 rounds are enough at every size (session 15's pilot).
AUTO_REFINE = "auto"
DEFAULT_REFINE_ROUNDS = AUTO_REFINE
MIN_AUTO_ROUNDS = 8
ROBOTS_PER_AUTO_ROUND = 6
MAX_REFINE_ROUNDS = 64

NO_ROBOT = 0xFFFF  # the table's robot for a goal nobody is known to claim (<u2)
_ID_BITS = 16
# float32 bits of a non-negative float order like the floats: (bits << 16) | robot orders claims
# by (cost, robot) as one int64, the order every robot and the batched form use.
_NO_CLAIM = (int(np.float32(np.inf).view(np.int32)) << _ID_BITS) | NO_ROBOT
_F32_MAX = float(np.finfo(np.float32).max)


def claim_keys(costs: np.ndarray, robots: np.ndarray) -> np.ndarray:
    """The order of claims: int64 keys of (float32 cost, robot), smaller is better. costs [...]
    finite >= 0 (above float32's range they saturate), robots int broadcastable to it."""
    c = np.minimum(np.asarray(costs, dtype=np.float64), _F32_MAX).astype(np.float32)
    return (c.view(np.int32).astype(np.int64) << _ID_BITS) | np.asarray(robots, dtype=np.int64)


def key_fields(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Table keys [M] -> the message's (cost <f4 [M], robot <u2 [M]); no claim: (inf, NO_ROBOT)."""
    robot = (keys & NO_ROBOT).astype("<u2")
    cost = (keys >> _ID_BITS).astype(np.int32).view(np.float32).astype("<f4")
    return cost, robot


def fields_keys(cost: np.ndarray, robot: np.ndarray) -> np.ndarray:
    none = robot == NO_ROBOT
    keys = (np.asarray(cost, dtype=np.float32).view(np.int32).astype(np.int64) << _ID_BITS) | robot.astype(np.int64)
    return np.where(none, _NO_CLAIM, keys)


def check_refine_rounds(rounds) -> int | str:
    """A refinement setting as given: a number of swap rounds (0: no refinement) or "auto" (by
    team size, `swap_rounds`); a clear ValueError when it is neither."""
    if rounds == AUTO_REFINE:
        return AUTO_REFINE
    if isinstance(rounds, bool) or not isinstance(rounds, int | np.integer) or not 0 <= rounds <= MAX_REFINE_ROUNDS:
        raise ValueError(f"refine must be a whole number of swap rounds from 0 (off) to {MAX_REFINE_ROUNDS}, "
                         f"or {AUTO_REFINE!r} (by team size), got {rounds!r}")
    return int(rounds)


def parse_refine_rounds(text: str) -> int | str:
    """A refinement setting from the command line ("auto" or a whole number)."""
    text = text.strip()
    return check_refine_rounds(int(text) if text.lstrip("-").isdigit() else text)


def swap_rounds(setting: int | str, robots: int) -> int:
    """The swap rounds a mission of `robots` runs: the setting, or for "auto" one per
    `ROBOTS_PER_AUTO_ROUND` robots, at least `MIN_AUTO_ROUNDS`, at most `MAX_REFINE_ROUNDS`. Every
    robot of a mission knows its team size, so they all run the same number."""
    if setting != AUTO_REFINE:
        return int(setting)
    return min(MAX_REFINE_ROUNDS, max(MIN_AUTO_ROUNDS, -(-robots // ROBOTS_PER_AUTO_ROUND)))


def settle_bytes(goals: int) -> int:
    """An upper bound of one settle message's bytes with the whole table (6 B a goal, the headers,
    the envelope)."""
    return fields_bound({"goals": 0, "cost": 4 * goals, "robot": 2 * goals}, ("changed",))


def settle_capacity(goals: int, msg_bytes: int | None) -> int | None:
    """Claims of its table a robot sends: None when the whole table fits (6 B a goal, in goal
    order); else as many entries (goal <u2, cost <f4, robot <u2: 8 B) as fit, 146 at 1,400 B."""
    if msg_bytes is None or settle_bytes(goals) <= msg_bytes:
        return None
    return max(0, (msg_bytes - fields_bound({"goals": 0, "cost": 0, "robot": 0}, ("changed",))) // 8)


def sent_claims(keys: np.ndarray, pending: np.ndarray, costs: np.ndarray, choice: np.ndarray | int,
                cap: int | None) -> np.ndarray:
    """Which entries of its table each robot sends, bool [..., M]: every claim when the table fits
    (cap None); else, `cap` of them: the claim on its own goal, then the claims it learnt since it
    last sent them (`pending`), then the others, each part cheapest goal to it first (ties: lower
    goal). New claims flood the graph as with the whole table, only over more exchanges when many
    change at once; the cheapest goals' claims are repeated, since a robot's next goal is among
    them. keys, pending, costs [..., M]; choice [...] (-1: none)."""
    claimed = keys != _NO_CLAIM
    if cap is None:
        return claimed
    m = keys.shape[-1]
    own = np.arange(m) == np.expand_dims(np.asarray(choice), -1)
    part = np.where(~claimed, 3, np.where(own, 0, np.where(pending, 1, 2)))
    by_cost = np.argsort(np.asarray(costs, dtype=np.float64), axis=-1, kind="stable")
    order = np.take_along_axis(by_cost, np.argsort(np.take_along_axis(part, by_cost, axis=-1), axis=-1,
                                                   kind="stable"), axis=-1)
    rank = np.empty_like(order)
    np.put_along_axis(rank, order, np.broadcast_to(np.arange(m), order.shape), axis=-1)
    return claimed & (rank < cap)


def settle_budget(robots: int, goals: int, msg_bytes: int | None = None) -> int:
    """Exchanges the settle phase may take: enough for any cascade it can run in practice (each
    exchange of a change reaches one hop further; the fixed point ends it long before). 0 when not
    one claim fits the per-message budget: the swaps then start from the resolution's goals, and
    conflicts left are settled on the way, as without it."""
    if settle_capacity(goals, msg_bytes) == 0:
        return 0
    return 2 * robots + 2


@dataclasses.dataclass
class Settled:
    assignment: np.ndarray  # int [B, N]
    exchanges: np.ndarray  # int [B]: exchanges to the fixed point (the last that changed something, + 1)


def _with_own(table: np.ndarray, own: np.ndarray, choice: np.ndarray) -> np.ndarray:
    """Each robot's table [N, M] with its own claim on its goal (`SettleRobot._keys`, batched)."""
    keys = table.copy()
    ri = np.flatnonzero(choice >= 0)
    keys[ri, choice[ri]] = np.minimum(keys[ri, choice[ri]], own[ri, choice[ri]])
    return keys


def settle(choice: np.ndarray, costs: np.ndarray, adjacency: np.ndarray, msg_bytes: int | None = None) -> Settled:
    """The settle phase on a batch, as the robots run it apart (`SettleRobot`): choice [B, N] (-1
    none), costs [B, N, M] (holds included when M < N), adjacency [B, N, N]."""
    choice = np.asarray(choice, dtype=np.int64)
    b, n, m = costs.shape
    budget = settle_budget(n, m, msg_bytes)
    cap = settle_capacity(m, msg_bytes)
    out = choice.copy()
    used = np.zeros(b, dtype=np.int64)
    ri = np.arange(n)
    for bi in range(b):
        c = choice[bi].copy()
        own = claim_keys(costs[bi], ri[:, None])  # [N, M]: robot i's key on goal j
        table = np.full((n, m), _NO_CLAIM, dtype=np.int64)
        lost = np.zeros((n, m), dtype=bool)
        pending = np.zeros((n, m), dtype=bool)
        for e in range(budget):
            has = c >= 0
            msg = _with_own(table, own, c)
            sent = sent_claims(msg, pending, costs[bi], c, cap)
            heard = np.where(sent, msg, _NO_CLAIM)  # a robot keeps its whole table, sends part of it
            merged = np.minimum(msg, np.where(adjacency[bi][:, :, None], heard[None, :, :], _NO_CLAIM).min(axis=1))
            mine = own[ri, np.maximum(c, 0)]
            loses = has & (merged[ri, np.maximum(c, 0)] != mine)
            lost[ri[loses], c[loses]] = True
            needs = loses | ~has
            masked = np.where(lost | (merged != _NO_CLAIM), np.inf, costs[bi])
            best = masked.argmin(axis=1)
            pick = np.where(np.isfinite(masked[ri, best]), best, -1)
            new = np.where(needs, pick, c)
            left = pending & ~sent
            changed = (new != c).any() or (merged != table).any() or left.any()
            pending = left | (_with_own(merged, own, new) != msg)
            c, table = new, merged
            if not changed:
                break
            used[bi] = e + 1
        out[bi] = c
    return Settled(out, used)


class SettleRobot(RobotMethod):
    """One robot's settle phase: its table of the best claim per goal, relayed each exchange."""

    name = "settle"
    # The whole table in goal order (`goals` empty) when it fits msg_bytes, else the claims
    # `sent_claims` picks, each with its goal.
    fields = {"goals": Field("<u2", ("K",)), "cost": Field("<f4", ("M",)), "robot": Field("<u2", ("M",))}
    fixed_point = True

    def __init__(self, ctx: RobotContext, costs: np.ndarray, choice: int):
        super().__init__(ctx, costs)
        self.choice = int(choice)
        self.own = claim_keys(self.costs, ctx.robot)
        self.table = np.full(ctx.goals, _NO_CLAIM, dtype=np.int64)
        self.lost = np.zeros(ctx.goals, dtype=bool)
        self.pending = np.zeros(ctx.goals, dtype=bool)  # claims learnt and not sent yet (a cut table)
        self.cap = settle_capacity(ctx.goals, check_budget(ctx.msg_bytes))

    def _keys(self) -> np.ndarray:
        keys = self.table.copy()
        if self.choice >= 0:
            keys[self.choice] = min(keys[self.choice], self.own[self.choice])
        return keys

    def _sent(self, keys: np.ndarray) -> np.ndarray:
        return sent_claims(keys, self.pending, self.costs, self.choice, self.cap)

    def message(self) -> Message:
        keys = self._keys()
        if self.cap is None:
            cost, robot = key_fields(keys)
            return {"goals": np.zeros(0, dtype="<u2"), "cost": cost, "robot": robot}
        goals = np.flatnonzero(self._sent(keys))
        cost, robot = key_fields(keys[goals])
        return {"goals": goals.astype("<u2"), "cost": cost, "robot": robot}

    def _whole(self, msg: Message) -> bool:
        """Does the message carry the whole table (in goal order), not claims with their goals?"""
        return msg["goals"].size == 0 and msg["cost"].shape == (self.ctx.goals,)

    def _table(self, msg: Message) -> np.ndarray:
        """A received message as a whole table of keys [M]."""
        if self._whole(msg):
            return fields_keys(msg["cost"], msg["robot"])
        table = np.full(self.ctx.goals, _NO_CLAIM, dtype=np.int64)
        table[msg["goals"].astype(np.int64)] = fields_keys(msg["cost"], msg["robot"])
        return table

    def check(self, msg: Message) -> None:
        goals, cost, robot = msg["goals"], msg["cost"], msg["robot"]
        if self._whole(msg):
            if robot.shape != (self.ctx.goals,):
                raise MessageError("shape", f"a settle table has one entry per goal ({self.ctx.goals})")
        elif not (goals.shape == cost.shape == robot.shape):
            raise MessageError("shape", "a settle table has one entry per goal, or a goal, cost and robot per claim")
        elif (goals >= self.ctx.goals).any() or np.unique(goals).size != goals.size:
            raise MessageError("range", f"a settle claim's goal must be one of the {self.ctx.goals}, each once")
        none = robot == NO_ROBOT
        if (robot[~none] >= self.ctx.robots).any():
            raise MessageError("range", "a claim's robot must be one of this mission")
        if not (np.isinf(cost[none]).all() and np.isfinite(cost[~none]).all() and (cost[~none] >= 0).all()):
            raise MessageError("range", "a claim costs a finite number >= 0, and no claim inf")

    def update(self, received: Mapping[int, Message]) -> bool:
        sent_keys = merged = self._keys()
        left = self.pending & ~self._sent(sent_keys)
        for msg in received.values():
            merged = np.minimum(merged, self._table(msg))
        choice = self.choice
        loses = choice >= 0 and merged[choice] != self.own[choice]
        if loses:
            self.lost[choice] = True
        if loses or choice < 0:
            masked = np.where(self.lost | (merged != _NO_CLAIM), np.inf, self.costs)
            best = int(masked.argmin())
            choice = best if np.isfinite(masked[best]) else -1
        changed = choice != self.choice or bool((merged != self.table).any()) or bool(left.any())
        self.choice, self.table = choice, merged
        self.pending = left | (self._keys() != sent_keys)
        return changed

    def decision(self) -> int:
        return self.choice


def swap_base() -> int:
    """Bytes of a swap message without its row, members and moves: the fields of D-CAPT and LH
    together, plus the cost of the robot's goal (a float scalar and its name)."""
    return fields_bound({"row": 0, "cols": 0, "members": 0, "moves": 0}, ("goal", "proposal", "join", "cost"))


def swap_round(assignment: np.ndarray, costs: np.ndarray, adjacency: np.ndarray, round_index: int,
               msg_bytes: int | None = None) -> np.ndarray:
    """One swap round on a batch: LH's groups of the round (`lh.leaders`) re-assign the goals they
    hold, exactly, and the robots no group holds swap in pairs among themselves (D-CAPT on the
    graph of those robots). The two touch disjoint robots, hence disjoint goals."""
    goals = costs.shape[2]
    out = lh.leaders(adjacency, round_index) < 0
    grouped = lh.budgeted_round(msg_bytes, goals, swap_base())(assignment, costs, adjacency, round_index)
    paired = dcapt.budgeted_round(msg_bytes, goals, swap_base())(
        assignment, costs, adjacency & out[:, :, None] & out[:, None, :], round_index)
    return np.where(out, paired, grouped)


def refine(assignment: np.ndarray, costs: np.ndarray, adjacency: np.ndarray, rounds: int | str,
           msg_bytes: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Settle, then `rounds` swap rounds ("auto": by team size, `swap_rounds`): (assignment [B, N],
    exchanges [B]), as the robots run it apart (`run_robots(..., refine_rounds=rounds)`). costs
    [B, N, M] with holds when M < N."""
    budget = check_budget(msg_bytes)
    rounds = swap_rounds(rounds, costs.shape[1])
    settled = settle(assignment, costs, adjacency, budget)
    a = settled.assignment
    for r in range(rounds):
        a = swap_round(a, costs, adjacency, r, budget)
    return a, settled.exchanges + SwapRobot.exchanges_per_round * rounds


def phase_contexts(ctx: RobotContext, rounds: int | str) -> tuple[RobotContext, RobotContext]:
    """A robot's contexts of the two phases, from its mission context: settle to its fixed point
    (at most `settle_budget` exchanges), then `rounds` swap rounds ("auto": by the mission's team
    size). The refinement is not counted against `exchanges_max` (a cap on the method and the
    resolution)."""
    return (dataclasses.replace(ctx, rounds=settle_budget(ctx.robots, ctx.goals, check_budget(ctx.msg_bytes)),
                                exchanges_max=None),
            dataclasses.replace(ctx, rounds=swap_rounds(rounds, ctx.robots), exchanges_max=None))


def refine_robots(ctxs, costs: np.ndarray, decisions: np.ndarray, rounds: int | str,
                  drop=None) -> tuple[np.ndarray, int]:
    """The refinement of one instance run robot by robot (the reference `refine` equals): ctxs the
    robots' mission contexts, costs [N, M] (holds included), decisions [N] after the resolution.
    `drop(phase, exchange, sender, receiver)` loses messages ("settle", "swap"). Returns the
    decisions [N] and the exchanges that carried information."""
    settling = [SettleRobot(phase_contexts(c, rounds)[0], costs[i], int(decisions[i])) for i, c in enumerate(ctxs)]
    run_exchanges(settling, drop=None if drop is None else lambda e, k, i: drop("settle", e, k, i))
    swapping = [SwapRobot(phase_contexts(c, rounds)[1], costs[i], r.decision())
                for i, (c, r) in enumerate(zip(ctxs, settling, strict=True))]
    run_exchanges(swapping, drop=None if drop is None else lambda e, k, i: drop("swap", e, k, i))
    used = max(r.exchanges_used() for r in settling) + max(r.exchanges_used() for r in swapping)
    return np.array([r.decision() for r in swapping], dtype=np.int64), used


class SwapRobot(RobotMethod):
    """One robot's swap phase from its settled goal (`swap_round`): per round a state and a reply.

    The state is LH's request (`LHRobot`): goal, cost row (cut to the budget), the leader it joins
    (-1: it sits the round's groups out, which every robot knows from the topology). The reply is a
    leader's plan for its group (`members`, `moves`) or, from a robot that sits out, its D-CAPT
    proposal (`DCAPTRobot`) among the neighbours that sit out too. Every message carries the fields
    of both and the cost of the robot's goal (`cost`, inf for none), so that its final message is its
    decision as a claim, as the resolution's is (the agents keep their neighbours' decisions from
    it). Rows and replies are cut to the byte budget with the base of this message (`swap_base`)."""

    name = "swap"
    fields = {**DCAPTRobot.fields, **LHRobot.fields, "cost": Field("float")}
    exchanges_per_round = 2

    def __init__(self, ctx: RobotContext, costs: np.ndarray, goal: int):
        super().__init__(ctx, costs)
        budget = check_budget(ctx.msg_bytes)
        self.goal = int(goal)
        self.group = LHRobot(ctx, self.costs, goal=goal)
        self.pair = DCAPTRobot(ctx, self.costs, goal=goal)
        self.group.cap = self.pair.cap = row_capacity(budget, ctx.goals, swap_base())
        self.group.move_cap = lh.move_capacity(budget, swap_base())

    def _sync(self) -> bool:
        """Both parts at this robot's goal and exchange; True when it sits this round's groups out."""
        for part in (self.group, self.pair):
            part.goal, part.exchange = self.goal, self.exchange
        return self.group._leader() < 0

    def message(self) -> Message:
        out = self._sync()
        msg = self.group.message()
        msg["proposal"] = self.pair.proposal if out and self.exchange % 2 == 1 else -1
        msg["cost"] = float(self.costs[self.goal]) if self.goal >= 0 else float("inf")
        return msg

    def check(self, msg: Message) -> None:
        self.group.check(msg)
        self.pair.check(msg)
        goal, cost = int(msg["goal"]), float(msg["cost"])
        if (goal < 0) != bool(np.isinf(cost)) or cost < 0:
            raise MessageError("range", "a goal's cost is finite and >= 0, none's inf")

    def update(self, received: Mapping[int, Message]) -> bool:
        out = self._sync()
        if self.exchange % 2 == 0:  # the state: leaders solve, robots that sit out choose a partner
            self.group.update(received)
            if out:
                self.pair.update({k: msg for k, msg in received.items() if int(msg["join"]) < 0})
            return False
        part = self.pair if out else self.group
        changed = part.update(received)
        self.goal = part.goal
        return changed

    def decision(self) -> int:
        return self.goal
