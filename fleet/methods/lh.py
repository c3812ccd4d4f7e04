"""Local Hungarian (LH): improve a one-to-one assignment by solving it exactly in groups of neighbours.

The paper's LH starts from a random one-to-one assignment and, in each communication round, lets
each set of neighbouring robots solve the assignment problem over the goals they currently hold.
Here a group is a leader and the neighbours that join it, and a round is a request/reply exchange:

- Groups. Each round has fresh robot priorities (a hash of round and id that any robot computes).
  A leader is a robot of higher priority than all its neighbours; every other robot joins the
  highest-priority leader among its neighbours, if it has one. Whether a neighbour leads follows
  from that neighbour's neighbour list, topology robots know from their beacons (no costs), so a
  robot knows its group's leader before the round; robots with no leader nearby sit out.
  Leaders are never neighbours, and a robot joins one group only: groups are disjoint.
- Request. Every robot broadcasts its goal, its cost row and the leader it joins.
- Reply. A leader has heard all its members (they are its neighbours): it solves the assignment
  over the goals they hold (the Hungarian algorithm) and, if that lowers the group's cost by more
  than float noise, broadcasts the new goal of each member; members apply it.

So no group's cost ever rises, goals are only exchanged within a group and never duplicated, and
with more goals than robots the goals nobody holds stay unused. On a complete graph the one leader
leads the whole team and one round reaches the optimum. Members need not hear one another (a
clique would, but cliques cover far fewer robots per round); in exchange, a member's new goal
depends on the costs of the other members, up to two hops away: one call of
`improve_round` (the paper's "one communication round" of LH: neighbours exchange their goals,
one of them solves and answers) reaches two hops, l calls 2l hops, and the tests hold it to that.

Under a per-message byte budget (`msg_bytes`) a request whose whole cost row does not fit carries
the cost of the member's own goal and of its cheapest other goals (as D-CAPT's state does); the
leader never gives a member a goal whose cost it does not know, so no group's cost ever rises.
A reply names the members that move and their new goals, 8 B each; when more move than fit
(`move_capacity`), the leader sends whole cycles of its new assignment, largest gain first, as
many as fit (each cycle of an optimum lowers the group's cost or keeps it, so any set of them does).
`LHRobot` is the per-robot form the agents run, tested equal to the batched rounds here.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import numpy as np

from fleet.instances import Instances
from fleet.lsap import linear_sum_assignment
from fleet.methods import Choice, Method
from fleet.methods._common import (
    check_budget,
    cross_costs,
    fields_bound,
    improves,
    known_cross,
    pair_improvable,
    robot_priority,
    row_capacity,
    row_entries,
    run_improvement,
)
from fleet.methods.dcapt import check_row, unpack_row
from fleet.methods.per_robot import Field, Message, MessageError, RobotContext, RobotMethod, check_start

NO_PRIORITY = np.iinfo(np.uint64).max


def leaders(adjacency: np.ndarray, round_index: int) -> np.ndarray:
    """leader[b, i]: the leader of robot i's group (i itself for a leader), -1 when i sits out. int [B, N]."""
    b, n, _ = adjacency.shape
    closed = adjacency | np.eye(n, dtype=bool)
    priority = robot_priority(round_index, n)
    top = np.where(closed, priority[None, None, :], NO_PRIORITY).argmin(axis=2)  # [B, N]
    leads = top == np.arange(n)[None, :]
    # Among the leaders a robot hears, the one of highest priority (a leader hears only itself).
    heard = closed & leads[:, None, :]
    choice = np.where(heard, priority[None, None, :], NO_PRIORITY).argmin(axis=2)
    return np.where(heard.any(axis=2), choice, -1)


def groups(adjacency: np.ndarray, round_index: int) -> np.ndarray:
    """The groups of one round: members[b, g, k] is True when robot k is in the group led by g.

    Groups are disjoint; every member is a neighbour of its leader, which is in its own group.
    """
    b, n, _ = adjacency.shape
    leader = leaders(adjacency, round_index)
    members = np.zeros((b, n, n), dtype=bool)
    bi, ki = np.nonzero(leader >= 0)
    members[bi, leader[bi, ki], ki] = True
    return members


# Bytes of a request without its row (goal, join, row, cols, members, moves); see `row_capacity`.
_BASE = fields_bound({"row": 0, "cols": 0, "members": 0, "moves": 0}, ("goal", "join"))


def move_capacity(msg_bytes: int | None, base: int = _BASE) -> int | None:
    """Members a reply may move under a byte budget (member and goal, <i4 each); None: no cap.
    `base`: the message's bytes without its row, members and moves."""
    return None if msg_bytes is None else max(0, (msg_bytes - base) // 8)


def kept_moves(sub: np.ndarray, cols: np.ndarray, cap: int | None) -> np.ndarray:
    """Which members of a group move, bool [G]: member i takes member cols[i]'s goal in the group's
    optimum (sub [G, G]: i's cost of k's goal). All that move when they fit `cap`; else whole cycles
    of the permutation, largest gain first (ties: the cycle's lowest member), while they fit."""
    moved = cols != np.arange(cols.size)
    if cap is None or moved.sum() <= cap:
        return moved
    seen = ~moved
    cycles = []
    for start in range(cols.size):
        if seen[start]:
            continue
        cycle, k = [], start
        while not seen[k]:
            seen[k] = True
            cycle.append(k)
            k = int(cols[k])
        cycle = np.array(cycle)
        cycles.append((-float((sub[cycle, cycle] - sub[cycle, cols[cycle]]).sum()), start, cycle))
    keep = np.zeros(cols.size, dtype=bool)
    room = cap
    for _, _, cycle in sorted(cycles, key=lambda c: c[:2]):
        if cycle.size <= room:
            keep[cycle] = True
            room -= cycle.size
    return keep


def group_moves(sub: np.ndarray, move_cap: int | None) -> np.ndarray | None:
    """A leader's solve: cols [G] (member i takes member cols[i]'s goal; i itself where it stays)
    when that lowers the group's cost by more than float noise, else None."""
    rows, cols = linear_sum_assignment(sub)
    keep = kept_moves(sub, cols, move_cap)
    cols = np.where(keep, cols, rows)
    if improves(np.trace(sub), sub[rows, cols].sum()):
        return cols
    return None


def improve_round(assignment: np.ndarray, costs: np.ndarray, adjacency: np.ndarray, round_index: int,
                  cap: int | None = None, move_cap: int | None = None) -> np.ndarray:
    """One LH exchange on the given graph. assignment [B, N] (-1 none) -> new [B, N].

    Every group solves the assignment over the goals its members hold and adopts it if it is
    cheaper. The input is not modified. A robot holding no goal takes part with a zero-cost "no goal".
    Under a byte budget (`cap` row entries, see `row_entries`) the leader knows its own row and of
    each member the entries it sent: a member is never given a goal whose cost the leader does not know;
    a reply moves at most `move_cap` members (`kept_moves`).
    """
    assignment = np.asarray(assignment, dtype=np.int64)
    members = groups(adjacency, round_index)
    cross = cross_costs(costs, assignment)  # cross[b, i, k]: i's cost for k's goal
    if cap is not None:
        known = known_cross(costs, assignment, row_entries(costs, assignment, cap))
    new = assignment.copy()
    sizes = members.sum(axis=2)
    for b, g in zip(*np.nonzero(sizes >= 2), strict=True):
        group = np.flatnonzero(members[b, g])
        sub = cross[b][np.ix_(group, group)]
        if cap is not None:
            sub = np.where(known[b][np.ix_(group, group)] | (group == g)[:, None], sub, np.inf)
        cols = group_moves(sub, move_cap)
        if cols is not None:
            new[b, group] = assignment[b, group[cols]]
    return new


def budgeted_round(msg_bytes: int | None, goals: int, base: int = _BASE):
    """`improve_round` under a byte budget: rows cut to fit, replies to the members that fit."""
    cap = row_capacity(msg_bytes, goals, base)
    move_cap = move_capacity(msg_bytes, base)
    if cap is None and move_cap is None:
        return improve_round
    return functools.partial(improve_round, cap=cap, move_cap=move_cap)


def stable(assignment: np.ndarray, costs: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
    """LH's fixed point, per instance: no group LH could ever form can improve the assignment.

    Every closed neighbourhood N[i] is a group when i has the highest priority of the team (all its
    neighbours then join it), every group is part of one, and the restriction of an optimal
    assignment is optimal: it suffices that each N[i] is optimal over the goals it holds.
    Evaluation only.
    """
    n = assignment.shape[1]
    closed = adjacency | np.eye(n, dtype=bool)
    cross = cross_costs(costs, assignment)
    # A neighbouring pair is inside some N[i]: where swapping two neighbours helps, no need to solve.
    result = ~pair_improvable(assignment, costs, adjacency)
    for b in np.flatnonzero(result):
        for i in range(n):
            group = np.flatnonzero(closed[b, i])
            if len(group) < 3:
                continue  # a pair: already checked
            sub = cross[b][np.ix_(group, group)]
            rows, cols = linear_sum_assignment(sub)
            if improves(np.trace(sub), sub[rows, cols].sum()):
                result[b] = False
                break
    return result


class LocalHungarianMethod(Method):
    """Random one-to-one start, then one exact assignment per leader's group and round."""

    name = "lh"
    exchanges_per_round = 2
    budgeted = True

    def __init__(self, msg_bytes: int | None = None):
        self.msg_bytes = check_budget(msg_bytes)

    def choose(self, inst: Instances, rounds: int, rng: np.random.Generator) -> Choice:
        assignment, rounds_used, converged = run_improvement(
            inst.costs, inst.adjacency, rounds, rng, budgeted_round(self.msg_bytes, inst.goals), stable)
        return Choice(assignment, rounds_used, converged)


def robot_leader(graph: np.ndarray, robot: int, round_index: int) -> int:
    """`leaders` for one robot, from the topology (its neighbours' neighbour lists): its group's leader, -1 none."""
    n = graph.shape[0]
    closed = graph | np.eye(n, dtype=bool)
    priority = robot_priority(round_index, n)
    near = np.flatnonzero(closed[robot])
    leading = [k for k in near if priority[closed[k]].min() == priority[k]]
    return int(min(leading, key=lambda k: priority[k])) if leading else -1


class LHRobot(RobotMethod):
    """One robot's Local Hungarian: per round a request (goal, cost row, the leader it joins) and a
    reply (a leader's new goals for its group, when the group's optimum is cheaper).

    Both exchanges send the same fields: `goal`, `join`, `row` and `cols` (the cost row in the
    request as D-CAPT sends it: whole, or under the byte budget its own goal's and cheapest costs;
    empty in the reply), `members` and `moves` (a leader's reply: the members that move and their
    new goals, else empty). The groups follow from the topology (`ctx.graph`) and the round's
    priority hashes.
    """

    name = "lh"
    fields = {"goal": Field("int"), "join": Field("int"), "row": Field("<f8", ("M",)), "cols": Field("<i4", ("M",)),
              "members": Field("<i4", ("N",)), "moves": Field("<i4", ("N",))}
    exchanges_per_round = 2
    needs_start = True

    def __init__(self, ctx: RobotContext, costs: np.ndarray, goal: int | None = None):
        """`goal`: the goal to start from (the refinement's, fleet.refine); None: the shared random
        start's."""
        super().__init__(ctx, costs)
        if goal is None:
            check_start(ctx, "lh")
        elif ctx.graph is None:
            raise ValueError("lh needs the topology (ctx.graph)")
        self.cap = row_capacity(check_budget(ctx.msg_bytes), ctx.goals, _BASE)
        self.move_cap = move_capacity(check_budget(ctx.msg_bytes))
        self.goal = int(ctx.start[ctx.robot]) if goal is None else int(goal)
        self.plan: tuple[np.ndarray, np.ndarray] | None = None  # a leader's (members, new goals)

    def _leader(self) -> int:
        return robot_leader(self.ctx.graph, self.ctx.robot, self.exchange // 2)

    def message(self) -> Message:
        none = np.zeros(0, dtype="<i4")
        msg = {"goal": self.goal, "join": self._leader(), "row": np.zeros(0), "cols": none,
               "members": none, "moves": none}
        if self.exchange % 2 == 0:
            if self.cap is None:
                msg["row"] = self.costs.astype("<f8")
            else:
                cols = np.flatnonzero(row_entries(self.costs, np.array(self.goal), self.cap))
                msg["row"], msg["cols"] = self.costs[cols].astype("<f8"), cols.astype("<i4")
        elif self.plan is not None:
            msg["members"], msg["moves"] = self.plan[0].astype("<i4"), self.plan[1].astype("<i4")
        return msg

    def check(self, msg: Message) -> None:
        n, m = self.ctx.robots, self.ctx.goals
        if not -1 <= int(msg["goal"]) < m or not -1 <= int(msg["join"]) < n:
            raise MessageError("range", "goal and join must be a goal and a robot of this mission, or -1")
        check_row(msg, m)
        members, moves = msg["members"], msg["moves"]
        if members.shape != moves.shape:
            raise MessageError("shape", "members and moves: one entry each")
        if members.size and (members.min() < 0 or members.max() >= n or moves.min() < -1 or moves.max() >= m):
            raise MessageError("range", "members are robots, moves goals (or -1) of this mission")

    def update(self, received: Mapping[int, Message]) -> bool:
        me, m = self.ctx.robot, self.ctx.goals
        if self.exchange % 2 == 0:  # the request: a leader solves its group
            self.plan = None
            if self._leader() != me:
                return False
            heard = {k: msg for k, msg in received.items() if int(msg["join"]) == me and msg["row"].size}
            group = np.array(sorted([me, *heard]), dtype=np.int64)
            if group.size < 2:
                return False
            goal = np.array([self.goal if k == me else int(heard[k]["goal"]) for k in group])
            rows, known = zip(*[(self.costs, np.ones(m, dtype=bool)) if k == me else unpack_row(heard[k], m)
                                for k in group], strict=True)
            rows, known = np.stack(rows), np.stack(known)
            held = np.maximum(goal, 0)
            # The batched cross_costs: i's cost of k's goal, 0 when k holds none; unknown: never given.
            sub = np.where(goal[None, :] >= 0, rows[:, held], 0.0)
            if self.cap is not None:
                sub = np.where(known[:, held] | (goal[None, :] < 0) | (group == me)[:, None], sub, np.inf)
            cols = group_moves(sub, self.move_cap)
            if cols is not None:
                moves = cols != np.arange(group.size)
                self.plan = (group[moves], goal[cols[moves]])
            return False
        old = self.goal
        leader = self._leader()
        plan = self.plan if leader == me else None
        if leader != me and leader in received:
            plan = (received[leader]["members"], received[leader]["moves"])
        if plan is not None:
            hit = np.flatnonzero(plan[0] == me)
            if hit.size:
                self.goal = int(plan[1][hit[0]])
        return self.goal != old

    def decision(self) -> int:
        return self.goal
