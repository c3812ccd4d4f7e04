"""D-CAPT's pair-wise goal switching (Turpin, Michael, Kumar), on a given communication graph.

From a random one-to-one assignment, two neighbouring robots swap goals when that lowers the sum
of their two costs (the swap gain c_i,gi + c_j,gj - c_i,gj - c_j,gi is positive). Concurrent swaps
must not share a robot (i with j while j with k duplicates a goal), so the swaps of a round form a
matching, found by a propose/accept handshake:

1. State. Every robot broadcasts its goal and its cost row. Robot i now knows the goals and rows
   of its closed neighbourhood N[i], hence the gain of every pair in N[i]; which of those pairs
   are neighbours it knows from the beacons' neighbour lists (topology, as LH uses; no costs).
2. Proposal. Robot i runs the greedy maximum-gain matching on the pairs it can evaluate (the
   neighbouring pairs inside N[i] with a positive gain, heaviest first, ties by the pair's ids) and
   broadcasts the id of its own partner in that matching, or none. Two robots that propose to each
   other swap; everyone else keeps its goal.

Mutual proposals are a matching whatever each robot proposes, so goals are never duplicated, and a
swap happens only when the pair's cost drops by more than float noise, so the total cost never
rises. The heaviest improving pair of the graph is first in the greedy order of both its robots,
so a round swaps at least that pair: while some neighbouring pair can improve, every round lowers
the total. On a complete graph all robots see the same pairs, so a round applies the full greedy
matching at once (a handful of rounds reach a 2-swap-stable assignment instead of dozens).

Communication. One call of `improve_round` is the paper's "one communication round" of D-CAPT, read
as one pairwise exchange with a reply: a state broadcast (goal + M costs) and a proposal (one id).
A robot's goal after the call depends on the costs of robots up to two hops away (its partner's
proposal depends on the partner's neighbours), so l calls reach 2l hops; the tests hold it to that.
Only goals the robots hold are traded, and the round index plays no part (the result is a
deterministic function of the assignment, the costs and the graph).

Under a per-message byte budget (`msg_bytes`) a state whose whole cost row does not fit carries
the cost of the robot's own goal and of its cheapest other goals, as many as fit (12 B each: goal
and cost). A robot evaluates a pair only if it knows all four costs, so swaps still lower the
total; an improving swap to a goal outside both robots' cheapest is missed. `DCAPTRobot` is the
per-robot form the agents run, tested equal to the batched rounds here.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import numpy as np

from fleet.instances import Instances
from fleet.methods import Choice, Method
from fleet.methods._common import (
    check_budget,
    fields_bound,
    improves,
    known_cross,
    pair_improvable,
    row_capacity,
    row_entries,
    run_improvement,
    swap_costs,
)
from fleet.methods.per_robot import Field, Message, MessageError, RobotContext, RobotMethod, check_start

# Bytes of the state message without its row (goal, row, cols, proposal); see `row_capacity`.
_BASE = fields_bound({"row": 0, "cols": 0}, ("goal", "proposal"))


def proposals(assignment: np.ndarray, costs: np.ndarray, adjacency: np.ndarray,
              cap: int | None = None) -> np.ndarray:
    """Each robot's proposal: its partner in the greedy matching of what it sees, -1 = none. int [B, N].

    Under a byte budget (`cap` row entries, see `row_entries`) a robot sees a pair only if it knows
    the four costs: its own row whole, the others' as far as they sent them."""
    assignment = np.asarray(assignment, dtype=np.int64)
    known = None if cap is None else known_cross(costs, assignment, row_entries(costs, assignment, cap))
    b, n = assignment.shape
    eye = np.eye(n, dtype=bool)
    closed = adjacency | eye
    before, after = swap_costs(assignment, costs)
    useful = np.triu(adjacency & ~eye & improves(before, after), 1)
    proposal = np.full((b, n), -1, dtype=np.int64)
    counts = useful.sum(axis=(1, 2))
    if not counts.any():
        return proposal
    # Every instance's improving pairs, heaviest first, ties by (i, j): one global order per instance
    # whose restriction to any robot's view is the order that robot sorts its own pairs in.
    inst, xs, ys = np.nonzero(useful)
    gain = (before - after)[inst, xs, ys]
    order = np.lexsort((ys, xs, -gain, inst))
    inst, xs, ys = inst[order], xs[order], ys[order]
    rank = np.arange(inst.size) - np.repeat(np.cumsum(counts) - counts, counts)
    width = int(counts.max())
    x = np.zeros((b, width), dtype=np.int64)
    y = np.zeros((b, width), dtype=np.int64)
    valid = np.zeros((b, width), dtype=bool)
    x[inst, rank], y[inst, rank], valid[inst, rank] = xs, ys, True
    # Every viewer v runs its own greedy matching; taken[b, v, k]: robot k is matched in v's view.
    bi = np.arange(b)[:, None]
    vi = np.arange(n)[None, :]
    taken = np.zeros((b, n, n), dtype=bool)
    pending = useful.any(axis=2) | useful.any(axis=1)  # viewers with a pair of their own to decide
    for r in range(width):
        if not pending.any():
            break
        xr, yr = x[:, r:r + 1], y[:, r:r + 1]  # [B, 1]
        sees = valid[:, r:r + 1] & pending & closed[bi, xr, vi] & closed[bi, yr, vi]
        if known is not None:  # x's cost of y's goal is known to v (v is x, or x sent it), and y's of x's
            sees &= ((vi == xr) | known[bi, xr, yr]) & ((vi == yr) | known[bi, yr, xr])
        free = sees & ~taken[bi, vi, xr] & ~taken[bi, vi, yr]
        taken[bi, vi, xr] |= free
        taken[bi, vi, yr] |= free
        mine_x = free & (vi == xr)
        mine_y = free & (vi == yr)
        proposal = np.where(mine_x, yr, np.where(mine_y, xr, proposal))
        pending &= ~(mine_x | mine_y)
    return proposal


def partners(assignment: np.ndarray, costs: np.ndarray, adjacency: np.ndarray, cap: int | None = None) -> np.ndarray:
    """The round's swaps: partner[b, i] is i's partner, -1 when i keeps its goal. int [B, N]."""
    proposal = proposals(assignment, costs, adjacency, cap)
    n = proposal.shape[1]
    back = np.take_along_axis(proposal, np.maximum(proposal, 0), axis=1)
    return np.where((proposal >= 0) & (back == np.arange(n)[None, :]), proposal, -1)


def improve_round(assignment: np.ndarray, costs: np.ndarray, adjacency: np.ndarray, round_index: int,
                  cap: int | None = None) -> np.ndarray:
    """One D-CAPT exchange on the given graph. assignment [B, N] (-1 none) -> new [B, N].

    The input is not modified. A robot holding no goal counts as holding a zero-cost "no goal", so
    it takes a neighbour's goal when that goal is cheaper for it. `round_index` is not needed: the
    pairing follows the gains, not a rotating priority.
    """
    assignment = np.asarray(assignment, dtype=np.int64)
    partner = partners(assignment, costs, adjacency, cap)
    mate_goal = np.take_along_axis(assignment, np.maximum(partner, 0), axis=1)
    return np.where(partner >= 0, mate_goal, assignment)


def budgeted_round(msg_bytes: int | None, goals: int, base: int = _BASE):
    """`improve_round` under a byte budget: the cost rows cut to fit."""
    cap = row_capacity(msg_bytes, goals, base)
    return improve_round if cap is None else functools.partial(improve_round, cap=cap)


def stable(assignment: np.ndarray, costs: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
    """D-CAPT's fixed point, per instance: no two neighbours gain by swapping. Evaluation only."""
    return ~pair_improvable(assignment, costs, adjacency)


class DCAPTMethod(Method):
    """Random one-to-one start, then pair-wise goal swaps along mutual greedy proposals."""

    name = "dcapt"
    exchanges_per_round = 2
    budgeted = True

    def __init__(self, msg_bytes: int | None = None):
        self.msg_bytes = check_budget(msg_bytes)

    def choose(self, inst: Instances, rounds: int, rng: np.random.Generator) -> Choice:
        assignment, rounds_used, converged = run_improvement(
            inst.costs, inst.adjacency, rounds, rng, budgeted_round(self.msg_bytes, inst.goals), stable)
        return Choice(assignment, rounds_used, converged)


def robot_proposal(me: int, view: np.ndarray, goal: np.ndarray, rows: np.ndarray, graph: np.ndarray,
                   known: np.ndarray | None = None) -> int:
    """`proposals` for one robot: its partner in the greedy matching of what it sees, -1 none.

    view: the robots of its closed neighbourhood, increasing; goal [V] and rows [V, M] theirs;
    graph: the topology (which of them are neighbours); known [V, M]: the costs it has of each row
    (None: all; its own row is whole)."""
    held = np.maximum(goal, 0)
    own = np.where(goal >= 0, rows[np.arange(view.size), held], 0.0)
    cross = np.where(goal[None, :] >= 0, rows[:, held], 0.0)  # cross[a, b]: a's cost of b's goal
    seen = np.ones(cross.shape, dtype=bool) if known is None else known[:, held] | (goal[None, :] < 0)
    pairs = []
    for a in range(view.size):
        for b in range(a + 1, view.size):
            if not graph[view[a], view[b]] or not (seen[a, b] and seen[b, a]):
                continue
            before, after = own[a] + own[b], cross[a, b] + cross[b, a]
            if improves(before, after):
                pairs.append((-(before - after), int(view[a]), int(view[b])))
    if not any(me in p[1:] for p in pairs):
        return -1
    taken: set[int] = set()
    for _, x, y in sorted(pairs):
        if x in taken or y in taken:
            continue
        if me in (x, y):
            return y if x == me else x
        taken.update((x, y))
    return -1


class DCAPTRobot(RobotMethod):
    """One robot's D-CAPT: per round a state (goal and cost row) and a proposal (its partner in the
    greedy matching it sees, or -1); two robots that propose to each other swap goals.

    Both exchanges send `goal`, `row`, `cols` and `proposal`. The state: `row` is the cost row in
    goal order (`cols` empty) or, when it does not fit the byte budget, the cost of its own goal and
    of its cheapest others, of the goals `cols`; `proposal` -1. The proposal: `row` and `cols`
    empty. Which neighbours are neighbours of each other: `ctx.graph`.
    """

    name = "dcapt"
    fields = {"goal": Field("int"), "row": Field("<f8", ("M",)), "cols": Field("<i4", ("M",)),
              "proposal": Field("int")}
    exchanges_per_round = 2
    needs_start = True

    def __init__(self, ctx: RobotContext, costs: np.ndarray, goal: int | None = None):
        """`goal`: the goal to start from (the refinement's settled one, fleet.refine); None: the
        shared random start's."""
        super().__init__(ctx, costs)
        if goal is None:
            check_start(ctx, "dcapt")
        elif ctx.graph is None:
            raise ValueError("dcapt needs the topology (ctx.graph)")
        self.cap = row_capacity(check_budget(ctx.msg_bytes), ctx.goals, _BASE)
        self.goal = int(ctx.start[ctx.robot]) if goal is None else int(goal)
        self.proposal = -1
        self.goals_heard: dict[int, int] = {}

    def message(self) -> Message:
        none = np.zeros(0, dtype="<i4")
        if self.exchange % 2 == 1:
            return {"goal": self.goal, "row": np.zeros(0), "cols": none, "proposal": self.proposal}
        if self.cap is None:
            return {"goal": self.goal, "row": self.costs.astype("<f8"), "cols": none, "proposal": -1}
        cols = np.flatnonzero(row_entries(self.costs, np.array(self.goal), self.cap))
        return {"goal": self.goal, "row": self.costs[cols].astype("<f8"), "cols": cols.astype("<i4"), "proposal": -1}

    def check(self, msg: Message) -> None:
        n, m = self.ctx.robots, self.ctx.goals
        if not -1 <= int(msg["goal"]) < m or not -1 <= int(msg["proposal"]) < n:
            raise MessageError("range", "goal and proposal must be a goal and a robot of this mission, or -1")
        check_row(msg, m)

    def update(self, received: Mapping[int, Message]) -> bool:
        me, m = self.ctx.robot, self.ctx.goals
        if self.exchange % 2 == 0:  # the state: decide whom to propose to
            heard = {k: msg for k, msg in received.items() if msg["row"].size}
            view = np.array(sorted([me, *heard]), dtype=np.int64)
            goal = np.array([self.goal if k == me else int(heard[k]["goal"]) for k in view], dtype=np.int64)
            rows, known = zip(*[(self.costs, np.ones(m, dtype=bool)) if k == me else unpack_row(heard[k], m)
                                for k in view], strict=True)
            self.goals_heard = {int(k): int(g) for k, g in zip(view, goal, strict=True)}
            self.proposal = robot_proposal(me, view, goal, np.stack(rows), self.ctx.graph, np.stack(known))
            return False
        p, self.proposal = self.proposal, -1
        if p >= 0 and p in received and int(received[p]["proposal"]) == me:
            self.goal = self.goals_heard[p]
            return True
        return False

    def decision(self) -> int:
        return self.goal


def check_row(msg: Message, goals: int) -> None:
    """A row as LH and D-CAPT send it: whole (no cols), or the costs of distinct goals `cols`, or empty."""
    row, cols = msg["row"], msg["cols"]
    if cols.size == 0 and row.size not in (0, goals) or cols.size and row.size != cols.size:
        raise MessageError("shape", f"row has 0 or {goals} costs, or one per goal of cols")
    if cols.size and (cols.min() < 0 or cols.max() >= goals or np.unique(cols).size != cols.size):
        raise MessageError("range", "cols must be distinct goals of this goal set")
    if not np.isfinite(row).all() or (row < 0).any():
        raise MessageError("range", "costs must be finite and >= 0")


def unpack_row(msg: Message, goals: int) -> tuple[np.ndarray, np.ndarray]:
    """(costs [M], known [M]) of a neighbour's row message: whole, or its entries `cols`."""
    if msg["cols"].size == 0:
        return msg["row"], np.ones(goals, dtype=bool)
    row, known = np.zeros(goals), np.zeros(goals, dtype=bool)
    row[msg["cols"]], known[msg["cols"]] = msg["row"], True
    return row, known
