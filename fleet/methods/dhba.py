"""DHBA, the decentralized Hungarian-based algorithm, as the paper (section V-E) describes it.

Each robot keeps an estimate of the cost matrix: the rows it knows, at first only its own. In each
round it sends what it knows to its neighbours and merges what they sent (from the same snapshot),
so after l rounds it knows exactly the rows of the robots within l hops. It then solves the
assignment problem on what it knows (those robots x all goals, scipy's linear_sum_assignment) and
keeps its own goal. Knowledge stops growing after (eccentricity) rounds; with at least the diameter
on a connected graph every robot solves the full problem and the result is the Hungarian optimum.

Chopra et al. (IEEE T-RO 2017) exchange a leaner message (an edge set, dual labels, a counter);
the full-row message here is honest about what a robot can know after l rounds, which is what the
comparison needs.

Under a per-message byte budget (`msg_bytes`) a robot cannot send every row it knows. What it
sends instead, the strongest cheap design we found: of each row, its *cheapest entries*. Every
row a robot knows is a prefix of that row sorted by cost (ties: lower goal), because every robot
forwards the cheapest entries it has; knowing row r means knowing its first p_r goals and costs.
Each exchange a robot water-fills the budget: every known row gets the same number k of its
cheapest entries (a row it knows less of sends all it has), k as large as fits, the bytes left
over give one more entry to the rows first heard (its own row first, then one hop away, ...),
and if not even one entry per row fits, the rows heard last are left out. A full row goes in goal
order without goal indices (8 B an entry instead of 12). The assignment a robot then solves puts
its unknown entries of row r at the row's largest known cost plus the spread of all known costs:
a robot the solver sends to a goal outside its known cheapest ones pays more than anything known,
so the robots are placed on goals they are known to reach cheaply. Unlimited (None) is the exact
full-row method above. The per-robot form (`DHBARobot`, what the agents run) and the batched one
are the same computation; tests hold them equal.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from scipy.optimize import linear_sum_assignment

from fleet.instances import Instances, hops
from fleet.methods import Choice, Method
from fleet.methods._common import check_budget, fields_bound, known_exchanges, run_until_fixed
from fleet.methods.per_robot import Field, Message, MessageError, RobotContext, RobotMethod


def merge_knowledge(known: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
    """One round: robot i now knows every row that it or a neighbour knew. known [B, N, N] bool."""
    # known[b, i, r]: robot i knows row r; adjacency includes the diagonal, so nothing is forgotten.
    return (adjacency.astype(np.float32) @ known.astype(np.float32)) > 0


def solve_known(costs: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Each robot's own goal in the optimum of the rows it knows. costs [B, N, M], known [B, N, N] -> [B, N]."""
    b, n, _ = costs.shape
    choice = np.full((b, n), -1, dtype=np.int64)
    for bi in range(b):
        # Robots that know the same rows solve the same problem: solve it once for all of them.
        rows_known, robot_view = np.unique(known[bi], axis=0, return_inverse=True)
        for view, rows in enumerate(rows_known):
            members = np.flatnonzero(rows)  # increasing ids: the same problem gives the same answer
            rows_solved, goals = linear_sum_assignment(costs[bi, members])
            goal_of = np.full(n, -1, dtype=np.int64)
            goal_of[members[rows_solved]] = goals
            robots = np.flatnonzero(robot_view.reshape(-1) == view)
            choice[bi, robots] = goal_of[robots]
    return choice


# ---------------------------------------------------------------------------- under a byte budget

# Bytes of a DHBA message beyond its entries: the fields' headers (rows, count, goals, costs, changed).
_BASE = fields_bound({"rows": 0, "count": 0, "goals": 0, "costs": 0}, ("changed",))
_ROW, _ENTRY, _FULL_ENTRY = 8, 12, 8  # per row sent (its id and count); per entry of a partial / full row


def entry_bytes(sent: np.ndarray, goals: int) -> np.ndarray:
    """Bytes of rows sent with `sent` entries each (0: not sent), summed over the last axis."""
    per_row = np.where(sent >= goals, _FULL_ENTRY * goals, _ENTRY * sent) + np.where(sent > 0, _ROW, 0)
    return per_row.sum(axis=-1)


def send_lengths(count: np.ndarray, first: np.ndarray, goals: int, msg_bytes: int | None) -> np.ndarray:
    """How many of its cheapest entries of each row a robot sends (the water-filling of the module
    docstring). count [..., N]: entries known per row (0 = unknown); first [..., N]: exchange at which
    the row was first heard (own row 0); returns sent [..., N] <= count."""
    count = np.asarray(count, dtype=np.int64)
    if msg_bytes is None:
        return count.copy()
    room = msg_bytes - _BASE
    n = count.shape[-1]
    fits_all = entry_bytes(count, goals) <= room
    if fits_all.all():
        return count.copy()

    def total(k):
        return entry_bytes(np.minimum(count, k[..., None]), goals)

    # Largest uniform k in [0, goals - 1] that fits (total(k) grows with k below a full row).
    lo = np.zeros(count.shape[:-1], dtype=np.int64)
    hi = np.full(count.shape[:-1], goals - 1, dtype=np.int64)
    while (lo < hi).any():
        mid = (lo + hi + 1) // 2
        ok = total(mid) <= room
        lo = np.where(ok, mid, lo)
        hi = np.where(ok, hi, mid - 1)
    sent = np.minimum(count, lo[..., None])
    # The bytes left give one more entry to the rows first heard, in order, while they fit.
    order = np.argsort(first * n + np.arange(n), axis=-1, kind="stable")
    more = np.minimum(count, lo[..., None] + 1)
    delta = np.take_along_axis(entry_bytes(more[..., None], goals) - entry_bytes(sent[..., None], goals), order, -1)
    left = room - total(lo)
    grow = np.cumsum(delta, axis=-1) <= left[..., None]
    extra = np.zeros_like(grow)
    np.put_along_axis(extra, order, grow, axis=-1)
    sent = np.where(extra, more, sent)
    return np.where(fits_all[..., None], count, sent)


def min_msg_bytes(goals: int) -> int:
    """The smallest budget DHBA can work with: its own row's cheapest entry."""
    return _BASE + _ROW + _ENTRY if goals > 1 else _BASE + _ROW + _FULL_ENTRY


def known_matrix(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """The cost matrix a robot solves: known entries as they are, each unknown entry of a row at the
    row's largest known cost plus the spread of all known costs (see the module docstring).
    values [R, M] (anything where unknown), known [R, M] bool, every row with a known entry."""
    if known.all():
        return values
    top = np.where(known, values, -np.inf).max(axis=1)
    spread = top.max() - np.where(known, values, np.inf).min()
    return np.where(known, values, (top + spread + 1.0)[:, None])


def own_goal(values: np.ndarray, known: np.ndarray, rows: np.ndarray, robot: int) -> int:
    """Robot `robot`'s goal in the optimum over the rows it knows (rows increasing, `robot` among them)."""
    r, c = linear_sum_assignment(known_matrix(values, known))
    hit = np.flatnonzero(rows[r] == robot)
    return int(c[hit[0]]) if hit.size else -1


def choose_budgeted(costs: np.ndarray, adjacency: np.ndarray, rounds: int, msg_bytes: int):
    """The batched DHBA under a byte budget: per robot, how many cheapest entries of each row it knows."""
    b, n, m = costs.shape
    eye = np.eye(n, dtype=bool)
    count = np.where(eye, m, 0)[None].repeat(b, axis=0).astype(np.int64)  # [B, viewer, row]
    first = np.where(eye, 0, np.iinfo(np.int32).max)[None].repeat(b, axis=0).astype(np.int64)
    rows = np.arange(b, dtype=np.int64)[:, None]
    exchange = [0]  # run_until_fixed calls one_round once per round, in order
    changes = np.zeros((b, rounds, n), dtype=bool)

    def one_round(state):
        cnt, fst, index = state
        adj = adjacency[index[:, 0]]
        sent = send_lengths(cnt, fst, m, msg_bytes)
        new = cnt.copy()
        for k in range(n):  # the best each robot heard from its neighbours, from the same snapshot
            new = np.maximum(new, np.where(adj[:, :, k, None], sent[:, k, None, :], 0))
        fst = np.where((cnt == 0) & (new > 0), exchange[0] + 1, fst)
        if exchange[0] < rounds:  # not the check step
            changes[index[:, 0], exchange[0]] = (new != cnt).any(axis=2)
        exchange[0] += 1
        return new, fst, index

    (count, first, _), rounds_used, converged = run_until_fixed((count, first, rows), one_round, rounds)
    order = np.argsort(costs, axis=2, kind="stable")
    rank = np.argsort(order, axis=2, kind="stable")  # rank[b, r, j]: place of goal j in row r's order
    choice = np.full((b, n), -1, dtype=np.int64)
    for bi in range(b):
        for i in range(n):
            members = np.flatnonzero(count[bi, i] > 0)
            known = rank[bi, members] < count[bi, i, members, None]
            choice[bi, i] = own_goal(costs[bi, members], known, members, i)
    return choice, rounds_used, converged, None, known_exchanges(changes, adjacency)


class DHBAMethod(Method):
    """Every robot floods the cost rows it knows and solves the assignment over them."""

    name = "dhba"
    fixed_point = True
    budgeted = True

    def __init__(self, msg_bytes: int | None = None):
        self.msg_bytes = check_budget(msg_bytes)

    def choose(self, inst: Instances, rounds: int, rng: np.random.Generator) -> Choice:
        b, n, m = inst.costs.shape
        if self.msg_bytes is not None:
            if self.msg_bytes < min_msg_bytes(m):
                raise ValueError(f"dhba needs msg_bytes >= {min_msg_bytes(m)} for {m} goals, got {self.msg_bytes}")
            return Choice(*choose_budgeted(inst.costs, inst.adjacency, rounds, self.msg_bytes))
        adjacency = inst.adjacency
        known = np.broadcast_to(np.eye(n, dtype=bool), (b, n, n))
        rows = np.arange(b, dtype=np.int64)[:, None]

        def one_round(state):
            known_now, index = state
            return merge_knowledge(known_now, adjacency[index[:, 0]]), index

        (known, _), rounds_used, converged = run_until_fixed((known, rows), one_round, rounds)
        # Robot k's knowledge grows at exchange t while robots t + 1 hops away exist.
        dist = hops(adjacency)
        ecc = np.where(dist < n, dist, 0).max(axis=2)  # [B, N]
        changes = np.arange(rounds)[None, :, None] + 1 <= ecc[:, None, :]
        return Choice(solve_known(inst.costs, known), rounds_used, converged, None,
                      known_exchanges(changes, adjacency))


class DHBARobot(RobotMethod):
    """One robot's DHBA: sends the rows it knows (their cheapest entries under a budget), merges its
    neighbours', and solves the assignment over them.

    Message: `rows` (ids, in the order first heard), `count` (entries sent of each), `goals` (goal
    indices of the rows sent partially, cheapest first, row after row) and `costs` (all entries sent,
    row after row: a full row in goal order, a partial one in the order of `goals`).
    """

    name = "dhba"
    fields = {"rows": Field("<i4", ("N",)), "count": Field("<i4", ("N",)),
              "goals": Field("<i4", ("E",)), "costs": Field("<f8", ("E",))}
    fixed_point = True

    def __init__(self, ctx: RobotContext, costs: np.ndarray):
        super().__init__(ctx, costs)
        n, m = ctx.robots, ctx.goals
        self.msg_bytes = check_budget(ctx.msg_bytes)
        if self.msg_bytes is not None and self.msg_bytes < min_msg_bytes(m):
            raise ValueError(f"dhba needs msg_bytes >= {min_msg_bytes(m)} for {m} goals, got {self.msg_bytes}")
        # Per row: its goals cheapest first and their costs; the first count[r] are known.
        self.order = np.zeros((n, m), dtype=np.int64)
        self.value = np.zeros((n, m))
        self.count = np.zeros(n, dtype=np.int64)
        self.first = np.full(n, np.iinfo(np.int32).max, dtype=np.int64)
        me = ctx.robot
        self.order[me] = np.argsort(self.costs, kind="stable")
        self.value[me] = self.costs[self.order[me]]
        self.count[me], self.first[me] = m, 0

    def message(self) -> Message:
        m = self.ctx.goals
        sent = send_lengths(self.count, self.first, m, self.msg_bytes)
        rows = [int(r) for r in np.argsort(self.first * self.ctx.robots + np.arange(self.ctx.robots), kind="stable")
                if sent[r] > 0]
        goals, costs = [], []
        for r in rows:
            if sent[r] >= m:
                row = np.empty(m)
                row[self.order[r]] = self.value[r]
                costs.append(row)
            else:
                goals.append(self.order[r, :sent[r]])
                costs.append(self.value[r, :sent[r]])
        return {"rows": np.asarray(rows, dtype="<i4"), "count": sent[rows].astype("<i4"),
                "goals": np.concatenate(goals).astype("<i4") if goals else np.zeros(0, dtype="<i4"),
                "costs": np.concatenate(costs).astype("<f8") if costs else np.zeros(0)}

    def check(self, msg: Message) -> None:
        n, m = self.ctx.robots, self.ctx.goals
        rows, count, goals, costs = msg["rows"], msg["count"], msg["goals"], msg["costs"]
        if rows.shape != count.shape or rows.size < 1:
            raise MessageError("shape", "rows and count must have one entry per row sent, at least one")
        if rows.min() < 0 or rows.max() >= n or np.unique(rows).size != rows.size:
            raise MessageError("range", "rows must be distinct robots of this mission")
        if count.min() < 1 or count.max() > m:
            raise MessageError("range", f"each row sends 1 to {m} entries")
        partial = count[count < m]
        if goals.size != int(partial.sum()) or costs.size != int(count.sum()):
            raise MessageError("shape", "goals and costs must hold the entries that count announces")
        if goals.size and (goals.min() < 0 or goals.max() >= m):
            raise MessageError("range", "goal indices out of range")
        if not np.isfinite(costs).all() or (costs < 0).any():
            raise MessageError("range", "costs must be finite and >= 0")

    def update(self, received: Mapping[int, Message]) -> bool:
        m = self.ctx.goals
        grew = False
        for _, msg in sorted(received.items()):
            at_goal = at_cost = 0
            for r, c in zip(msg["rows"].tolist(), msg["count"].tolist(), strict=True):
                if c >= m:
                    row = msg["costs"][at_cost:at_cost + m]
                    order = np.argsort(row, kind="stable")
                    values = row[order]
                else:
                    order = msg["goals"][at_goal:at_goal + c]
                    values = msg["costs"][at_cost:at_cost + c]
                    at_goal += c
                at_cost += c
                if c > self.count[r]:
                    self.order[r, :c], self.value[r, :c] = order, values
                    if self.count[r] == 0:
                        self.first[r] = self.exchange + 1
                    self.count[r] = c
                    grew = True
        return grew

    def decision(self) -> int:
        members = np.flatnonzero(self.count > 0)
        m = self.ctx.goals
        values = np.zeros((members.size, m))
        known = np.zeros((members.size, m), dtype=bool)
        for a, r in enumerate(members):
            c = self.count[r]
            values[a, self.order[r, :c]] = self.value[r, :c]
            known[a, self.order[r, :c]] = True
        return own_goal(values, known, members, self.ctx.robot)
