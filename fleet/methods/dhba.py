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
sends instead, the strongest cheap design we found, rests on two observations:
- *Cheapest entries.* An optimal assignment mostly gives a robot one of its cheapest goals. So a
  robot forwards of each row its cheapest entries first; every row a robot knows is then a
  prefix of that row sorted by cost (ties: lower goal), and knowing row r means knowing its first
  p_r goals and costs.
- *News only.* Knowledge only grows and every message reaches all neighbours, so what a robot
  sent once its neighbours have: each exchange carries only entries it has not sent yet. Over L
  exchanges a robot so forwards L budgets' worth, not the same budget L times.
Each exchange a robot water-fills the budget over its news: every row is brought to the same
prefix length k (a row it knows less of sends all it has), k as large as fits, the bytes left give
one more entry to the rows first heard (its own row first, then one hop away, ...); weighting the
rows by their distance instead was worse in every cell tried. Costs travel as float32 and robot
and goal indices as 16-bit (6 B an entry with its goal, 4 B in a whole row, which goes in goal
order without goal indices, 6 B of header per row): float32 gave half again as many entries as
float64 for a rounding far below any cost difference that matters, 16-bit indices a third more
again; a robot keeps its own row exact, and every robot sorts a row as it travels, so prefixes
agree. The assignment a robot then solves puts its unknown entries of row r at the row's largest known cost
plus the spread of all known costs: a robot the solver sends to a goal outside its known cheapest
ones pays more than anything known, so robots are placed on goals they are known to reach cheaply
(unknown = the row's largest known cost, or twice or four times it, were 2 to 10 times worse in
E %). A robot that still has news to send has not reached the fixed point. The cost: news lost on
a link is not sent again (a neighbour may still get it from another robot).
Measured (E % after the resolution, L = 5, 100 instances a cell, bench/bench_budget.py,
D = 20 / 50 / 90 %): N = 50: unlimited 2.8 / 0.0 / 0.0, under 1,400 B 3.4 / 0.2 / 0.0 (with 32-bit
indices 10.8 / 5.0 / 0.1; news in float64, 50 instances: 29.0 / 18.1 / 0.2); N = 100: unlimited
0.3 / 0.0 / 0.0, under 1,400 B 62.7 / 26.9 / 1.5 (32-bit indices 99.0 / 58.6 / 10.0): at 100 robots
one frame a round is still not enough for DHBA on sparse graphs. N = 20 is unchanged by the
budget. Re-sending the water-filled rows every exchange instead of news was far worse (N = 50,
100 instances: 67.9 / 30.2 / 5.4). Unlimited (None) is the exact full-row method above. The
per-robot form (`DHBARobot`, what the agents run) and the batched one are the same computation;
tests hold them equal.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from fleet.instances import Instances, hops
from fleet.lsap import linear_sum_assignment
from fleet.methods import Choice, Method
from fleet.methods._common import INDEX_LIMIT, check_budget, fields_bound, known_exchanges, run_until_fixed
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

# Bytes of a DHBA message beyond its entries: the fields' headers (rows, start, count, goals, costs, changed).
_BASE = fields_bound({"rows": 0, "start": 0, "count": 0, "goals": 0, "costs": 0, "costs4": 0}, ("changed",))
# Per row sent (id, start, count: <u2 each); per entry of a partial row (goal <u2, cost <f4), of a
# whole row (<f4). Robot and goal indices as 16-bit: at N = 100 the rows' headers alone took 40 %
# of a 1,400 B frame as <i4.
_ROW, _ENTRY, _FULL_ENTRY = 6, 6, 4


def check_indices(robots: int, goals: int) -> None:
    """Both forms refuse what the per-robot messages cannot index."""
    if max(robots, goals) >= INDEX_LIMIT:
        raise ValueError(f"dhba's messages index robots and goals with 16 bits: N and M must be < {INDEX_LIMIT}")


def rounded(costs: np.ndarray) -> np.ndarray:
    """Costs as they travel under a budget: float32 (a robot keeps its own row exact)."""
    return np.asarray(costs, dtype=np.float32).astype(np.float64)


def piece_bytes(sent: np.ndarray, new: np.ndarray, goals: int) -> np.ndarray:
    """Bytes of sending entries [sent, new) of each row, per row (0 when new <= sent)."""
    delta = np.maximum(new - sent, 0)
    whole = (sent == 0) & (new >= goals)  # a whole row: in goal order, no goal indices
    return np.where(delta > 0, _ROW + np.where(whole, _FULL_ENTRY * goals, _ENTRY * delta), 0)


def send_plan(count: np.ndarray, sent: np.ndarray, first: np.ndarray, goals: int, msg_bytes: int) -> np.ndarray:
    """What a robot sends under the budget (the water-filling of the module docstring): the prefix
    length of each row it will have sent after this exchange, [..., N], sent <= new <= count.

    count [..., N]: entries known per row (0: unknown); sent [..., N]: entries of it already sent;
    first [..., N]: exchange at which the row was first heard (own row 0)."""
    count = np.asarray(count, dtype=np.int64)
    sent = np.asarray(sent, dtype=np.int64)
    room = msg_bytes - _BASE
    n = count.shape[-1]

    def total(k):
        return piece_bytes(sent, np.minimum(count, np.maximum(sent, k[..., None])), goals).sum(axis=-1)

    every = piece_bytes(sent, count, goals).sum(axis=-1) <= room
    if every.all():
        return count.copy()
    # The largest uniform target prefix k in [0, goals - 1] that fits (total grows with k there).
    lo = np.zeros(count.shape[:-1], dtype=np.int64)
    hi = np.full(count.shape[:-1], goals - 1, dtype=np.int64)
    while (lo < hi).any():
        mid = (lo + hi + 1) // 2
        ok = total(mid) <= room
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid - 1)
    new = np.minimum(count, np.maximum(sent, lo[..., None]))
    # The bytes left give one more entry to the rows first heard (own row first), in order, while they fit.
    order = np.argsort(first * n + np.arange(n), axis=-1, kind="stable")
    more = np.minimum(count, np.maximum(new, lo[..., None] + 1))
    extra_bytes = piece_bytes(sent, more, goals) - piece_bytes(sent, new, goals)
    grow = np.cumsum(np.take_along_axis(extra_bytes, order, -1), axis=-1) <= (room - total(lo))[..., None]
    extra = np.zeros_like(grow)
    np.put_along_axis(extra, order, grow, axis=-1)
    return np.where(every[..., None], count, np.where(extra, more, new))


def min_msg_bytes(goals: int) -> int:
    """The smallest budget DHBA can work with: one entry of a row."""
    return _BASE + _ROW + (_ENTRY if goals > 1 else _FULL_ENTRY)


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
    """The batched DHBA under a byte budget. Per robot and row: the prefix length it knows (count),
    the exchange it first heard the row, and the prefix length it has sent (news is what is beyond)."""
    b, n, m = costs.shape
    eye = np.eye(n, dtype=bool)
    count = np.where(eye, m, 0)[None].repeat(b, axis=0).astype(np.int64)  # [B, robot, row]
    first = np.where(eye, 0, np.iinfo(np.int32).max)[None].repeat(b, axis=0).astype(np.int64)
    sent = np.zeros((b, n, n), dtype=np.int64)
    changes = np.zeros((b, rounds + 1, n), dtype=bool)
    for l in range(rounds + 1):  # the last step only checks for a fixed point
        plan = send_plan(count, sent, first, m, msg_bytes)
        new = count.copy()
        for k in range(n):  # what neighbour k sent, from the same snapshot
            new = np.maximum(new, np.where(adjacency[:, :, k, None] & (plan[:, k] > sent[:, k])[:, None, :],
                                           plan[:, k, None, :], 0))
        # A robot changed: it learnt something, or it still has news to send.
        changes[:, l] = (new != count).any(axis=2) | (new > plan).any(axis=2)
        if l == rounds:
            break
        first = np.where((count == 0) & (new > 0), l + 1, first)
        count, sent = new, plan
    any_change = changes[:, :rounds].any(axis=2)
    last = np.where(any_change.any(axis=1), rounds - np.argmax(any_change[:, ::-1], axis=1), 0)
    converged = ~changes[:, rounds].any(axis=1)  # no change at one exchange: none ever again
    travelled = rounded(costs)
    order = np.argsort(travelled, axis=2, kind="stable")  # every robot sorts the row as it travels
    rank = np.argsort(order, axis=2, kind="stable")  # rank[b, r, j]: place of goal j in row r's order
    choice = np.full((b, n), -1, dtype=np.int64)
    for bi in range(b):
        for i in range(n):
            members = np.flatnonzero(count[bi, i] > 0)
            known = rank[bi, members] < count[bi, i, members, None]
            values = travelled[bi, members]
            values[members == i] = costs[bi, i]  # its own row exact
            choice[bi, i] = own_goal(values, known, members, i)
    return choice, last, converged, None, known_exchanges(changes[:, :rounds], adjacency)


class DHBAMethod(Method):
    """Every robot floods the cost rows it knows and solves the assignment over them."""

    name = "dhba"
    fixed_point = True
    budgeted = True

    def __init__(self, msg_bytes: int | None = None):
        self.msg_bytes = check_budget(msg_bytes)

    def choose(self, inst: Instances, rounds: int, rng: np.random.Generator) -> Choice:
        b, n, m = inst.costs.shape
        check_indices(n, m)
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
    """One robot's DHBA: sends the rows it knows (under a budget: what it has not sent yet, the
    cheapest entries first), merges its neighbours', and solves the assignment over them.

    Message: `rows` (ids, in the order first heard), `start` and `count` (entries [start, count) of
    each row's cost order are sent), `goals` (goal indices of the entries sent, row after row, except
    for a whole row) and the entries, row after row (a whole row in goal order): in `costs` (<f8)
    unlimited, in `costs4` (<f4, half the bytes) under a budget; the other one is empty.
    """

    name = "dhba"
    fields = {"rows": Field("<u2", ("N",)), "start": Field("<u2", ("N",)), "count": Field("<u2", ("N",)),
              "goals": Field("<u2", ("E",)), "costs": Field("<f8", ("E",)), "costs4": Field("<f4", ("E",))}
    fixed_point = True

    def __init__(self, ctx: RobotContext, costs: np.ndarray):
        super().__init__(ctx, costs)
        n, m = ctx.robots, ctx.goals
        check_indices(n, m)
        self.msg_bytes = check_budget(ctx.msg_bytes)
        if self.msg_bytes is not None and self.msg_bytes < min_msg_bytes(m):
            raise ValueError(f"dhba needs msg_bytes >= {min_msg_bytes(m)} for {m} goals, got {self.msg_bytes}")
        # Per row: its goals cheapest first and their costs; the first count[r] are known.
        self.order = np.zeros((n, m), dtype=np.int64)
        self.value = np.zeros((n, m))
        self.count = np.zeros(n, dtype=np.int64)
        self.sent = np.zeros(n, dtype=np.int64)  # under a budget: prefix of each row already sent
        self.first = np.full(n, np.iinfo(np.int32).max, dtype=np.int64)
        me = ctx.robot
        # Sorted as the row travels (float32 under a budget), so that every robot agrees on its prefixes.
        self.order[me] = np.argsort(self.costs if self.msg_bytes is None else rounded(self.costs), kind="stable")
        self.value[me] = self.costs[self.order[me]]
        self.count[me], self.first[me] = m, 0

    def _plan(self) -> tuple[np.ndarray, np.ndarray]:
        """(start, end) of what each row sends this exchange: all it knows, or the budget's news."""
        if self.msg_bytes is None:
            return np.zeros_like(self.count), self.count.copy()
        return self.sent, send_plan(self.count, self.sent, self.first, self.ctx.goals, self.msg_bytes)

    def message(self) -> Message:
        m = self.ctx.goals
        start, end = self._plan()
        rows = [int(r) for r in np.argsort(self.first * self.ctx.robots + np.arange(self.ctx.robots), kind="stable")
                if end[r] > start[r]]
        goals, costs = [], []
        for r in rows:
            if start[r] == 0 and end[r] >= m:
                row = np.empty(m)
                row[self.order[r]] = self.value[r]
                costs.append(row)
            else:
                goals.append(self.order[r, start[r]:end[r]])
                costs.append(self.value[r, start[r]:end[r]])
        entries = np.concatenate(costs) if costs else np.zeros(0)
        wide = self.msg_bytes is None
        return {"rows": np.asarray(rows, dtype="<u2"), "start": start[rows].astype("<u2"),
                "count": end[rows].astype("<u2"),
                "goals": np.concatenate(goals).astype("<u2") if goals else np.zeros(0, dtype="<u2"),
                "costs": entries.astype("<f8") if wide else np.zeros(0),
                "costs4": np.zeros(0, dtype="<f4") if wide else entries.astype("<f4")}

    def check(self, msg: Message) -> None:
        n, m = self.ctx.robots, self.ctx.goals
        rows, start, count, goals = (msg[k].astype(np.int64) for k in ("rows", "start", "count", "goals"))
        if msg["costs"].size and msg["costs4"].size:
            raise MessageError("shape", "entries go in costs or in costs4, not both")
        costs = msg["costs"] if msg["costs"].size else msg["costs4"]
        if not rows.shape == start.shape == count.shape:
            raise MessageError("shape", "rows, start and count must have one entry per row sent")
        if rows.size and (rows.min() < 0 or rows.max() >= n or np.unique(rows).size != rows.size):
            raise MessageError("range", "rows must be distinct robots of this mission")
        if rows.size and (start.min() < 0 or (count <= start).any() or count.max() > m):
            raise MessageError("range", f"each row sends entries [start, count), 0 <= start < count <= {m}")
        whole = (start == 0) & (count == m)
        if goals.size != int((count - start)[~whole].sum()) or costs.size != int((count - start).sum()):
            raise MessageError("shape", "goals and costs must hold the entries that start and count announce")
        if goals.size and (goals.min() < 0 or goals.max() >= m):
            raise MessageError("range", "goal indices out of range")
        if not np.isfinite(costs).all() or (costs < 0).any():
            raise MessageError("range", "costs must be finite and >= 0")

    def update(self, received: Mapping[int, Message]) -> bool:
        m = self.ctx.goals
        before = self.count.copy()
        _, self.sent = self._plan()
        for _, msg in sorted(received.items()):
            at_goal = at_cost = 0
            entries = msg["costs"] if msg["costs"].size else msg["costs4"].astype(np.float64)
            for r, a, c in zip(msg["rows"].tolist(), msg["start"].tolist(), msg["count"].tolist(), strict=True):
                if a == 0 and c >= m:
                    row = entries[at_cost:at_cost + m]
                    order = np.argsort(row, kind="stable")
                    values = row[order]
                else:
                    order = msg["goals"][at_goal:at_goal + c - a]
                    values = entries[at_cost:at_cost + c - a]
                    at_goal += c - a
                    # Positions a.. of the row's order: usable once the prefix before them is known
                    # (always, on a lossless link: the sender sent them to us before).
                    order = np.concatenate([self.order[r, :a], order]) if a <= self.count[r] else None
                    values = np.concatenate([self.value[r, :a], values]) if order is not None else None
                at_cost += c - a
                if order is not None and c > self.count[r]:
                    self.order[r, :c], self.value[r, :c] = order, values
                    if self.count[r] == 0:
                        self.first[r] = self.exchange + 1
                    self.count[r] = c
        grew = bool((self.count != before).any())
        if self.msg_bytes is None:
            return grew
        return grew or bool((self.count > self.sent).any())  # news still to send: not a fixed point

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
