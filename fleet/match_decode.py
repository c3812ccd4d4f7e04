"""DGNN-GA's matching decode: after the model's L rounds, each robot's goal in the best joint choice
of the robots it knows of within `hops` hops, by the model's logits.

Why: neighbours decide at the same time, and two that both score one goal highest both take it; the
conflict resolution then sends the loser to its cheapest free goal, far from the best. Deciding
together on the logits avoids most of those conflicts, and the further a robot sees, the fewer its
decision and its neighbours' disagree (E % after the resolution, `default.npz`, bench_learning's
1,000 instances at N = 50, D = 50 %: argmax 90.5 %, one hop 58.0 %, three hops 21.7 %; docs/model.md).

Protocol, `hops` = r decode exchanges after the model's rounds. A row is one robot's kept goals and
their logits (float32, as sent). In every decode exchange a robot sends its own row; from the second
on it also relays the rows it first heard in the exchange before (news only: what it relayed once its
neighbours have). So after r exchanges a robot knows the rows of the robots within r hops.

Under a byte budget a relayed row carries its best entries by logit only, as many per row as let
every relayed row fit (at least `MIN_RELAY_ENTRIES`; below that the rows least related to the
relaying robot, the fewest goals in common with its own kept goals, are left out). More rows with
fewer entries did better than fewer whole rows (a two-hop prototype, N = 100, D = 50 %: 4 entries
x 42 rows 65.0 % E, 8 x 22 rows 77.9 %, uncut 57.2 %).

Pure computation: `MatchDecode` is one robot's state, the same object in the agents' protocol
(`fleet.methods.dgnn_robot`) and in the batched method (`fleet.methods.dgnn.match_decisions`).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from fleet.methods._common import fields_bound

# What a goal a robot did not keep costs in the neighbourhood matching: it is never chosen while a
# kept goal is free (logits are O(10)), and the solver stays finite.
UNKEPT_COST = 1e6

# A relayed row on the wire: robot id and goals as <u2 ([R, T + 1], column 0 the id), logits <f4 [R, T].
RELAY_ID_BYTES, RELAY_GOAL_BYTES, RELAY_SCORE_BYTES = 2, 2, 4
MIN_RELAY_ENTRIES = 2


def row_bytes(entries: int) -> int:
    return RELAY_ID_BYTES + entries * (RELAY_GOAL_BYTES + RELAY_SCORE_BYTES)


def decode_room(msg_bytes: int | None, kept: int) -> int | None:
    """Bytes left for relayed rows in a decode message of a robot keeping `kept` goals (None: no cap).
    The message: own goals <i4 [K], empty embedding and log-costs, own scores <f4 [K], relays."""
    if msg_bytes is None:
        return None
    base = fields_bound({"goals": 4 * kept, "emb": 0, "lc": 0, "score": 4 * kept, "relay": 0, "relay_score": 0})
    return max(msg_bytes - base, 0)


def relay_plan(count: int, room: int | None, width: int) -> tuple[int, int]:
    """(rows, entries per row) to relay `count` rows of up to `width` entries in `room` bytes."""
    if room is None or count == 0:
        return count, width
    for entries in range(width, MIN_RELAY_ENTRIES - 1, -1):
        if count * row_bytes(entries) <= room:
            return count, entries
    entries = min(width, MIN_RELAY_ENTRIES)
    return min(count, room // row_bytes(entries)), entries


def sorted_row(goals: np.ndarray, logits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A row best first (logit descending, ties: lower goal), so that truncating keeps its best."""
    goals = np.asarray(goals, dtype=np.int64)
    logits = np.asarray(logits, dtype=np.float32)
    order = np.lexsort((goals, -logits))
    return goals[order], logits[order]


def neighbourhood_match(members: Sequence[int], goals: Sequence[np.ndarray],
                        logits: Sequence[np.ndarray]) -> dict[int, int]:
    """The assignment over robots `members` (indices) and their kept goals that maximises the summed
    decoder logits: {robot: goal} for the robots it gives a kept goal. goals[r] int [K_r] and
    logits[r] float [K_r] are what robot members[r] published. The matrix is built in increasing
    robot and goal order whatever the order given, so every robot that knows the same rows, and the
    batched form, solve the same problem."""
    from fleet.lsap import linear_sum_assignment

    members = np.asarray(members, dtype=np.int64)
    order = np.argsort(members, kind="stable")
    rows_goals = [np.asarray(goals[r], dtype=np.int64) for r in order]
    cols, inverse = np.unique(np.concatenate(rows_goals), return_inverse=True)
    weight = np.full((len(order), len(cols)), UNKEPT_COST)
    weight[np.repeat(np.arange(len(order)), [g.size for g in rows_goals]), inverse] = -np.concatenate(
        [np.asarray(logits[r], dtype=np.float64) for r in order])
    rows, assigned = linear_sum_assignment(weight)
    kept = weight[rows, assigned] < UNKEPT_COST
    return dict(zip(members[order][rows[kept]].tolist(), cols[assigned[kept]].tolist(), strict=True))


class MatchDecode:
    """One robot's side of the decode exchanges: the rows it knows, what it relays, its decision.

    me: the robot's index; goals, logits: its kept goals and their logits (float32, as it sends them);
    room: bytes for relayed rows per message (`decode_room`; None: no cap)."""

    def __init__(self, me: int, goals: np.ndarray, logits: np.ndarray, room: int | None = None):
        self.me = int(me)
        self.own = sorted_row(goals, logits)
        self.width = self.own[0].size
        self.room = room
        self.rows: dict[int, tuple[np.ndarray, np.ndarray]] = {self.me: self.own}
        self.news: list[int] = []  # rows first heard in the last exchange: the next relay

    def relay(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rows to relay in the next exchange: ids [R], goals [R, T], logits [R, T]."""
        news = self.news
        if self.room is not None and news:
            mine = set(self.own[0].tolist())
            overlap = np.array([len(mine.intersection(self.rows[r][0].tolist())) for r in news])
            news = [news[i] for i in np.lexsort((np.asarray(news), -overlap))]
        count, entries = relay_plan(len(news), self.room, self.width)
        news = news[:count]
        entries = min([entries] + [self.rows[r][0].size for r in news])
        ids = np.asarray(news, dtype=np.int64)
        goals = np.array([self.rows[r][0][:entries] for r in news], dtype=np.int64).reshape(count, entries)
        logits = np.array([self.rows[r][1][:entries] for r in news], dtype=np.float32).reshape(count, entries)
        return ids, goals, logits

    def receive(self, heard: Iterable[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]) -> None:
        """One exchange: per neighbour heard, (its index, its own goals and logits, the relayed ids,
        goals [R, T] and logits [R, T]). Of a row heard more than once the longest is kept (its
        sender's own row is whole, a relayed one may be cut: every cut is a prefix of the same row)."""
        news: list[int] = []
        for sender, goals, logits, ids, rgoals, rlogits in heard:
            relayed = zip(np.asarray(ids).tolist(), rgoals, rlogits, strict=True)
            for r, g, lg in [(int(sender), goals, logits), *relayed]:
                if r not in self.rows:
                    news.append(r)
                elif self.rows[r][0].size >= len(g):
                    continue
                self.rows[r] = sorted_row(g, lg)
        news.sort()
        self.news = news

    def decision(self, solved: dict | None = None) -> int:
        """This robot's goal in `neighbourhood_match` over the rows it knows; a robot the matching
        leaves without a kept goal (more robots than goals among them) takes its highest logit, as
        the argmax decode does. `solved`: a cache shared by robots of one instance (robots that know
        the same rows solve the same problem)."""
        # A row is a prefix of its robot's sorted row: which rows and how long says all.
        key = tuple((r, self.rows[r][0].size) for r in sorted(self.rows))
        goal_of = None if solved is None else solved.get(key)
        if goal_of is None:
            members = sorted(self.rows)
            goal_of = neighbourhood_match(members, [self.rows[r][0] for r in members],
                                          [self.rows[r][1] for r in members])
            if solved is not None:
                solved[key] = goal_of
        return goal_of.get(self.me, int(self.own[0][0]))
