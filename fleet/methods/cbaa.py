"""CBAA, the Consensus-Based Auction Algorithm (Choi, Brunet, How, IEEE T-RO 2009), single assignment.

Each robot i keeps a winning-bid vector y_i (one entry per goal), a winner vector z_i and its own
choice x_i. A round is the paper's two phases:
- auction (local): a robot without a goal bids on its best goal among those where its score beats
  the winning bid it knows (ties: the lower robot id wins), and records itself as the winner;
- consensus (one message): it sends (y_i, z_i) to its neighbours and takes, goal by goal, the best
  (highest bid, then lowest winner id) over itself and its neighbours, all from the same snapshot.
  A robot whose goal now has another winner has been outbid: it releases the goal and bids again in
  the next round's auction.

Scores are s_ij = -c_ij and "no bid" is -inf. This is the same order as the paper's positive
scores c_max - c_ij against a 0 initial bid, for any c_max: every real bid beats "no bid", no robot
needs a common c_max (which would be global knowledge), and no two different costs round to the same
score. "No winner" is N, never a robot id, so it cannot win a tie against robot 0.

How the batch simulation stores the tables: as the list of bids made so far and, per bid, which
robots have heard it; robot i's (y_i, z_i) is the best bid it has heard on each goal. That is the
max-consensus exactly (the max over one's neighbours' maxima is the max over what they heard), and
one exchange of tables is one step of flooding: robot i hears a bid in round l+1 if it or a
neighbour had heard it after round l. Flooding is a boolean matrix product, far cheaper than a
per-goal maximum over every neighbour.

After the last round each robot runs the auction phase once more (no message needed), so a robot
outbid in the last round still names a goal; leftover conflicts go to the shared resolution. With
enough rounds (at most N x diameter) on a connected graph the result is the sequential greedy
assignment, conflict-free.

Under a per-message byte budget (`msg_bytes`), when a robot's table does not fit in one message
(16 B a goal: goal, bid, winner), it sends its *news* first: the entries that changed since it
last sent them, newest first (ties: lower goal), then the most recently changed others up to the
budget. Max-consensus only needs every improvement to cross every link once, so news sent once is
enough on a lossless graph; an entry that did not fit stays news until it is sent. So a fixed
point is reached only once every robot has delivered all its news, and there the tables are the
unbudgeted CBAA's consensus (conflict-free on a connected graph); the budget only delays the
rare rounds with more news than fits (typically a handful of bids change per round, while
73 entries fit in 1,400 B). The fixed point then also counts a change of what is still to send.
Measured (30 instances a cell, N = 20 and 50, D = 20 / 50 / 90 %): at 1,400 B the choices and the
exchanges to the fixed point equal the unlimited ones in every instance (the news always fits);
at 400 B (10 entries) the same fixed point takes 1 to 1.6 exchanges more; at one entry a message
(250 B) still the same fixed point, in 2.5 to 7 times the exchanges.
The batched form under a budget keeps every robot's table explicitly (`choose_tables`); with no
budget it equals the bid log above, and the per-robot form (`CBAARobot`) equals both.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from fleet.instances import Instances
from fleet.methods import Choice, Method
from fleet.methods._common import check_budget, fields_bound, known_exchanges
from fleet.methods.per_robot import Field, Message, MessageError, RobotContext, RobotMethod


class BidLog:
    """The bids made so far in a batch of instances and which robots have heard each one."""

    def __init__(self, batch: int, robots: int) -> None:
        self.robots = robots
        self.goal = np.zeros((batch, 0), dtype=np.int64)  # -1 = padding (no bid in this slot)
        self.score = np.zeros((batch, 0))
        self.bidder = np.zeros((batch, 0), dtype=np.int64)
        self.heard = np.zeros((batch, 0, robots), dtype=bool)  # [B, E, N]

    def add(self, batch_index: np.ndarray, robot: np.ndarray, goal: np.ndarray, score: np.ndarray) -> None:
        """Append bids; the bidder has heard its own bid (it is in its own table before it sends)."""
        if batch_index.size == 0:
            return
        b = self.goal.shape[0]
        per_instance = np.bincount(batch_index, minlength=b)
        width = int(per_instance.max())
        # Slot of each new bid among its instance's new bids (bids arrive sorted by instance).
        first = np.cumsum(per_instance) - per_instance
        slot = np.arange(batch_index.size) - first[batch_index]
        goal_new = np.full((b, width), -1, dtype=np.int64)
        score_new = np.full((b, width), -np.inf)
        bidder_new = np.full((b, width), self.robots, dtype=np.int64)
        heard_new = np.zeros((b, width, self.robots), dtype=bool)
        goal_new[batch_index, slot] = goal
        score_new[batch_index, slot] = score
        bidder_new[batch_index, slot] = robot
        heard_new[batch_index, slot, robot] = True
        self.goal = np.concatenate([self.goal, goal_new], axis=1)
        self.score = np.concatenate([self.score, score_new], axis=1)
        self.bidder = np.concatenate([self.bidder, bidder_new], axis=1)
        self.heard = np.concatenate([self.heard, heard_new], axis=1)
        self.keep(self.goal >= 0)

    def keep(self, slots: np.ndarray) -> None:
        """Keep only the given slots [B, E] (bool), packed to the front so that padding stays small."""
        order = np.argsort(~slots, axis=1, kind="stable")
        width = int(slots.sum(axis=1).max())
        order = order[:, :width]
        kept = np.take_along_axis(slots, order, axis=1)
        self.goal = np.where(kept, np.take_along_axis(self.goal, order, axis=1), -1)
        self.score = np.where(kept, np.take_along_axis(self.score, order, axis=1), -np.inf)
        self.bidder = np.where(kept, np.take_along_axis(self.bidder, order, axis=1), self.robots)
        self.heard = np.take_along_axis(self.heard, order[:, :, None], axis=1) & kept[:, :, None]

    def prune(self, winners: np.ndarray) -> None:
        """Forget the bids that are no robot's winning bid (winners [B, N, M]).

        Such a bid can never become one: everyone who heard it holds a better bid on the same goal,
        and that better bid travels along every path the dominated one would take, as fast.
        """
        bi = np.arange(self.goal.shape[0])
        winners_by_goal = winners.transpose(0, 2, 1)  # [B, M, N]
        alive = np.zeros(self.goal.shape, dtype=bool)
        for slot in range(self.goal.shape[1]):
            goal = self.goal[:, slot]
            shown = winners_by_goal[bi, np.maximum(goal, 0)] == self.bidder[:, slot, None]
            alive[:, slot] = (goal >= 0) & (shown & self.heard[:, slot, :]).any(axis=1)
        self.keep(alive)

    def exchange(self, adjacency: np.ndarray) -> None:
        """One round of messages: i now holds what it or a neighbour held in the previous snapshot."""
        if self.heard.shape[1] == 0:
            return
        # heard[b, e, k] and adjacency[b, k, i]: some k in N[i] had bid e.
        self.heard = (self.heard.astype(np.float32) @ adjacency.astype(np.float32)) > 0

    def tables(self, goals: int) -> tuple[np.ndarray, np.ndarray]:
        """Each robot's winning bids y [B, N, M] and winners z [B, N, M]: the best bid it has heard."""
        b, e, n = self.heard.shape
        # Goal-major [B, M, N] so that one bid touches one contiguous row per instance.
        bids = np.full((b, goals, n), -np.inf)
        winners = np.full((b, goals, n), n, dtype=np.int64)
        bi = np.arange(b)
        for slot in range(e):
            goal = self.goal[:, slot]
            col = np.maximum(goal, 0)
            cur_bid, cur_winner = bids[bi, col], winners[bi, col]
            score, bidder = self.score[:, slot, None], self.bidder[:, slot, None]
            better = (score > cur_bid) | ((score == cur_bid) & (bidder < cur_winner))
            take = self.heard[:, slot, :] & (goal >= 0)[:, None] & better
            bids[bi, col] = np.where(take, score, cur_bid)
            winners[bi, col] = np.where(take, bidder, cur_winner)
        return bids.transpose(0, 2, 1), winners.transpose(0, 2, 1)


def auction(score: np.ndarray, bids: np.ndarray, winners: np.ndarray, choice: np.ndarray,
            ids: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The local phase: which robots without a goal bid, and on what. Returns (batch, robot, goal) indices.
    `ids` [N]: the robots' ids for ties (default 0 .. N-1; one robot alone passes its own)."""
    n = score.shape[1]
    ids = (np.arange(n) if ids is None else np.asarray(ids))[None, :, None]
    # i can win goal j if its score beats the winning bid, or ties it with a lower id than the winner.
    can_win = (score > bids) | ((score == bids) & (ids < winners))
    best = np.where(can_win, score, -np.inf).argmax(axis=2)
    wins_best = np.take_along_axis(can_win, best[:, :, None], axis=2)[:, :, 0]
    bi, ri = np.nonzero((choice < 0) & wins_best)
    return bi, ri, best[bi, ri]


def released(choice: np.ndarray, winners: np.ndarray) -> np.ndarray:
    """The choices after the outbid robots released their goals."""
    held = np.take_along_axis(winners, np.maximum(choice, 0)[:, :, None], axis=2)[:, :, 0]
    outbid = (choice >= 0) & (held != np.arange(choice.shape[1])[None, :])
    return np.where(outbid, -1, choice)


# ---------------------------------------------------------------------------- under a byte budget

_BASE = fields_bound({"goals": 0, "bids": 0, "winners": 0}, ("changed",))
_ENTRY = 16  # goal <i4, bid <f8, winner <i4


def capacity(msg_bytes: int | None) -> int | None:
    """Table entries one message may carry (None: all)."""
    if msg_bytes is None:
        return None
    cap = (msg_bytes - _BASE) // _ENTRY
    if cap < 1:
        raise ValueError(f"cbaa needs msg_bytes >= {_BASE + _ENTRY} (one bid), got {msg_bytes}")
    return cap


def select(winners: np.ndarray, stamp: np.ndarray, pending: np.ndarray, robots: int,
           cap: int | None) -> np.ndarray:
    """The entries [..., M] a robot sends: all it has a winner for, or under the budget its news
    (pending) newest first, then the most recently changed others; ties by the lower goal."""
    has = winners < robots
    if cap is None:
        return has
    m = winners.shape[-1]
    key = ((~pending).astype(np.int64) << 40) + ((1 << 20) - 1 - stamp) * (m + 1) + np.arange(m)
    key = np.where(has, key, np.int64(1) << 62)
    rank = np.argsort(np.argsort(key, axis=-1, kind="stable"), axis=-1, kind="stable")
    return has & (rank < cap)


def choose_tables(score: np.ndarray, adjacency: np.ndarray, rounds: int, cap: int | None):
    """CBAA with every robot's table kept explicitly: (choice, rounds_used, converged)."""
    b, n, m = score.shape
    bids = np.full((b, n, m), -np.inf)
    winners = np.full((b, n, m), n, dtype=np.int64)
    choice = np.full((b, n), -1, dtype=np.int64)
    stamp = np.full((b, n, m), -1, dtype=np.int64)
    pending = np.zeros((b, n, m), dtype=bool)
    rounds_used = np.full(b, rounds, dtype=np.int64)
    fixed = np.zeros(b, dtype=bool)
    changes = np.zeros((b, rounds, n), dtype=bool)
    for l in range(rounds + 1):
        bi, ri, goal = auction(score, bids, winners, choice)
        y, z, x, st, pend = bids.copy(), winners.copy(), choice.copy(), stamp.copy(), pending.copy()
        y[bi, ri, goal], z[bi, ri, goal], x[bi, ri] = score[bi, ri, goal], ri, goal
        st[bi, ri, goal], pend[bi, ri, goal] = l + 1, True
        sent = select(z, st, pend, n, cap)
        new_y, new_z = y.copy(), z.copy()
        for k in range(n):  # what neighbour k sent, from the same snapshot
            yk, zk = y[:, k, None, :], z[:, k, None, :]
            better = (adjacency[:, :, k, None] & sent[:, k, None, :]
                      & ((yk > new_y) | ((yk == new_y) & (zk < new_z))))
            new_y, new_z = np.where(better, yk, new_y), np.where(better, zk, new_z)
        moved = (new_y != y) | (new_z != z)
        st = np.where(moved, l + 1, st)
        pend = (pend & ~sent) | moved
        x = released(x, new_z)
        robot_changed = (x != choice) | (new_y != bids).any(axis=2) | (new_z != winners).any(axis=2)
        if cap is not None:  # news still to send changes what is sent, while the table does not fit
            robot_changed |= ((new_z < n).sum(axis=2) > cap) & (pend != pending).any(axis=2)
        unchanged = ~robot_changed.any(axis=1)
        rounds_used[unchanged & ~fixed] = l
        fixed |= unchanged
        if l == rounds or fixed.all():
            break
        changes[:, l] = robot_changed
        bids, winners, choice, stamp, pending = new_y, new_z, x, st, pend
    bi, ri, goal = auction(score, bids, winners, choice)
    final = choice.copy()
    final[bi, ri] = goal
    return final, rounds_used, fixed, None, known_exchanges(changes, adjacency)


class CBAAMethod(Method):
    """Consensus-Based Auction Algorithm: one auction and one consensus exchange per round."""

    name = "cbaa"
    fixed_point = True
    budgeted = True

    def __init__(self, msg_bytes: int | None = None):
        self.msg_bytes = check_budget(msg_bytes)
        self.cap = capacity(self.msg_bytes)

    def choose(self, inst: Instances, rounds: int, rng: np.random.Generator) -> Choice:
        score = -inst.costs
        b, n, m = score.shape
        if self.cap is not None and self.cap < m:  # a full table may not fit: keep every table
            return Choice(*choose_tables(score, inst.adjacency, rounds, self.cap))
        log = BidLog(b, n)
        choice = np.full((b, n), -1, dtype=np.int64)
        bids, winners = log.tables(m)
        rounds_used = np.full(b, rounds, dtype=np.int64)
        fixed = np.zeros(b, dtype=bool)
        changes = np.zeros((b, rounds, n), dtype=bool)
        # Round l runs on the state after l - 1 rounds; round rounds + 1 only checks for a fixed point.
        for l in range(rounds + 1):
            bi, ri, goal = auction(score, bids, winners, choice)
            log.add(bi, ri, goal, score[bi, ri, goal])
            new_choice = choice.copy()
            new_choice[bi, ri] = goal
            log.exchange(inst.adjacency)
            new_bids, new_winners = log.tables(m)
            log.prune(new_winners)
            new_choice = released(new_choice, new_winners)
            unchanged = ((new_choice == choice).all(axis=1) & (new_bids == bids).all(axis=(1, 2))
                         & (new_winners == winners).all(axis=(1, 2)))
            newly = unchanged & ~fixed
            rounds_used[newly] = l
            fixed |= unchanged
            if l == rounds or fixed.all():
                break
            changes[:, l] = ((new_choice != choice) | (new_bids != bids).any(axis=2)
                             | (new_winners != winners).any(axis=2))
            bids, winners, choice = new_bids, new_winners, new_choice
        bi, ri, goal = auction(score, bids, winners, choice)
        final = choice.copy()
        final[bi, ri] = goal
        return Choice(final, rounds_used, fixed, None, known_exchanges(changes, inst.adjacency))


class CBAARobot(RobotMethod):
    """One robot's CBAA: auction on its table, send the table (its news first under a budget),
    take the best bid per goal over itself and its neighbours, release a goal it was outbid on.

    Message: `goals`, `bids` (the winning bids, -cost) and `winners` of the goals it knows a winner of.
    """

    name = "cbaa"
    fields = {"goals": Field("<i4", ("K",)), "bids": Field("<f8", ("K",)), "winners": Field("<i4", ("K",))}
    fixed_point = True

    def __init__(self, ctx: RobotContext, costs: np.ndarray):
        super().__init__(ctx, costs)
        m = ctx.goals
        self.cap = capacity(check_budget(ctx.msg_bytes))
        if self.cap is not None and self.cap >= m:
            self.cap = None  # a full table always fits
        self.score = -self.costs
        self.bids = np.full(m, -np.inf)
        self.winners = np.full(m, ctx.robots, dtype=np.int64)
        self.choice = -1
        self.stamp = np.full(m, -1, dtype=np.int64)
        self.pending = np.zeros(m, dtype=bool)
        self._bid_at: tuple[int, tuple] | None = None

    def _with_bid(self):
        """The state after this exchange's auction phase: (bids, winners, choice, stamp, pending)."""
        if self._bid_at is not None and self._bid_at[0] == self.exchange:
            return self._bid_at[1]
        y, z, st, pend = self.bids.copy(), self.winners.copy(), self.stamp.copy(), self.pending.copy()
        x = self.choice
        # Its own id breaks ties (equal bids: the hold columns of fewer goals than robots).
        bi, _, goal = auction(self.score[None, None], y[None, None], z[None, None], np.array([[x]]),
                              np.array([self.ctx.robot]))
        if bi.size:
            g = int(goal[0])
            y[g], z[g], x = self.score[g], self.ctx.robot, g
            st[g], pend[g] = self.exchange + 1, True
        self._bid_at = (self.exchange, (y, z, x, st, pend))
        return self._bid_at[1]

    def _sent(self, z, st, pend) -> np.ndarray:
        return select(z, st, pend, self.ctx.robots, self.cap)

    def message(self) -> Message:
        y, z, _, st, pend = self._with_bid()
        goals = np.flatnonzero(self._sent(z, st, pend))
        return {"goals": goals.astype("<i4"), "bids": y[goals].astype("<f8"), "winners": z[goals].astype("<i4")}

    def check(self, msg: Message) -> None:
        goals, bids, winners = msg["goals"], msg["bids"], msg["winners"]
        if not goals.shape == bids.shape == winners.shape:
            raise MessageError("shape", "goals, bids and winners must have one entry per goal sent")
        if goals.size and (goals.min() < 0 or goals.max() >= self.ctx.goals or np.unique(goals).size != goals.size):
            raise MessageError("range", "goals must be distinct goals of this goal set")
        if winners.size and (winners.min() < 0 or winners.max() >= self.ctx.robots):
            raise MessageError("range", "winners must be robots of this mission")
        if not np.isfinite(bids).all() or (bids > 0).any():
            raise MessageError("range", "bids are -cost: finite and <= 0")

    def update(self, received: Mapping[int, Message]) -> bool:
        y, z, x, st, pend = self._with_bid()
        sent = self._sent(z, st, pend)
        new_y, new_z = y.copy(), z.copy()
        for _, msg in sorted(received.items()):
            g = msg["goals"].astype(np.int64)
            yk, zk = msg["bids"].astype(np.float64), msg["winners"].astype(np.int64)
            better = (yk > new_y[g]) | ((yk == new_y[g]) & (zk < new_z[g]))
            new_y[g[better]], new_z[g[better]] = yk[better], zk[better]
        moved = (new_y != y) | (new_z != z)
        st = np.where(moved, self.exchange + 1, st)
        pend = (pend & ~sent) | moved
        if x >= 0 and new_z[x] != self.ctx.robot:
            x = -1  # outbid: release, bid again next exchange
        changed = bool(x != self.choice or (new_y != self.bids).any() or (new_z != self.winners).any())
        if self.cap is not None and (new_z < self.ctx.robots).sum() > self.cap:
            changed |= bool((pend != self.pending).any())
        self.bids, self.winners, self.choice, self.stamp, self.pending = new_y, new_z, x, st, pend
        return changed

    def decision(self) -> int:
        return int(self._with_bid()[2])
