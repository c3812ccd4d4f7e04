"""The distributed ε-auction: Bertsekas' auction with prices and highest bidders spread by
max-consensus (Zavlanos, Spesivtsev & Pappas, CDC 2008), with ε-scaling, and its DGNN-GA warm start.

State of robot i: a price p_j and a highest bidder b_j for every goal j (its view of the shared
tables), and the goal it holds (the one whose bidder it is). Robots minimise cost plus price.

- **Bid** (local): a robot that holds no goal takes j* = argmin_j c_ij + p_j (ties: lowest goal),
  with second-best w = min_{j != j*} c_ij + p_j, and raises p_j* to w - c_ij* + ε_i: the price at
  which it would be indifferent, plus ε_i. It becomes b_j*. The price is rounded up to float32 (what
  the message carries), so every bid still raises the price by at least ε_i.
- **Exchange** (one message): a robot sends `prices` <f4 [M] and `bidders` <i4 [M] (plus the
  `changed` stamp): 8 M bytes of data, 1,385 B with the 100 B envelope at M = 150 (`auction_bytes`;
  it does not adapt to a smaller byte budget, which is a clear error). It takes goal by goal the
  greatest (price, then lowest bidder id) over itself and the neighbours' messages, all from the
  same snapshot. "No bidder" is N, so it loses every tie. A robot whose goal now has another bidder
  was outbid: it bids again in the same step. So after every exchange every robot holds a goal.
- **ε-scaling**: phases k = 0 .. P-1 with ε_i^k = θ^(P-1-k) ε_i (one phase when M > N, see
  `epsilons`). A phase ends at the method's fixed point, detected with the `changed` stamp of
  `fleet.methods.per_robot` (`settled`): all the robots of a connected part detect it at the same
  exchange (last change + diameter + 1), so they switch together without a message of their own.
  At the switch a robot whose goal is no longer within the new ε_i of its best releases it and bids
  again; prices stay. The last phase's fixed point ends the auction. The switch is part of the
  exchange it is detected in, in both forms.
- **ε from what the robot knows**: ε_i = δ · s_i with s_i = min_j c_ij (its own cheapest cost;
  at least 1e-3 of its median cost, so that a robot sitting on a goal still makes progress), or a
  protocol constant `epsilon` for all robots. Costs keep their units: the auction compares c + p
  across robots, so costs may not be rescaled per robot, but ε may (each robot's slack is its own).

Guarantees (Bertsekas; Zavlanos et al. for the max-consensus form): prices only rise, each bid
leaves its bidder within ε_i of its best, and prices of other goals only rise after that, so at the
fixed point of the last phase on a connected graph every robot holds a distinct goal, every robot is
within ε_i of its best (ε-complementary slackness) and the total cost is within Σ_i ε_i of the
optimum. With relative ε that is δ · Σ_i min_j c_ij <= δ · optimum, i.e. E % <= 100 δ; with an
absolute ε < 1/N on integer costs it is exact. The duals certify it: `AuctionChoice.bound` is the
gap bound Σ_i (c_i,own + p_own - min_j (c_ij + p_j)) + Σ_{goals no robot holds} p_j, measured.
(For M > N the auction has one phase and no warm start, so that every priced goal stays held.)
On a disconnected graph each part converges on its own, conflict-free within the part (not
within ε of anything: a part is a problem with more goals than robots, and the phase switches may
leave priced goals unheld); a robot knows its part is not the whole fleet when fewer than N
distinct robots appear as bidders in its table (`complete()`, `AuctionChoice.complete`), and
`Choice.converged` is then False. The shared resolution cannot settle conflicts between parts.

Warm start (`dgnn-auction`, `DGNNAuctionMethod` / `DGNNAuctionRobot`): the robots first run the L
rounds of DGNN-GA; robot i's decision g_i (its anchor) then sets its first prices so that g_i is its
best: p_j = c_ig_i - c_ij + ε_i on the goals j cheaper to it than g_i (`lifted`), and its first bid
goes to g_i. These are ordinary table entries, spread by the same max-consensus; the auction then
runs as above, so the guarantees hold unchanged (M = N; with M > N, or fewer rounds than L, it is
the cold auction). The learned scores enter only through g_i (an argmax), so the batched (torch)
and per-robot (numpy) forms, whose scores agree to ~1e-6, start from the same prices.
What was measured (N = 20, D = 90 %, hidden-style instances; bench/bench_auction.py for all cells):
the auction converges in long displacement chains (one robot outbid per exchange), so only prices
close to the final ones help: the cold auction's own final prices as a start converge in 6
exchanges (cold: 85), the optimal assignment's prices (8 Bellman-Ford relaxations of p_j >= p_g +
c_ig - c_ij) in 2; DGNN-GA's decisions (77 % right) give prices no better than a cold start, by any
of the variants tried (these one-shot prices, relaxations, lifts during the auction, first bids only).

Round budget: `rounds` is the auction's exchange budget (dgnn-auction: L of DGNN-GA plus the
auction's). The auction needs far more than DGNN-GA's L = 5 (bench/bench_auction.py, hidden-style
instances, connected graphs: median / 90th percentile exchanges over 1,000 per cell and maximum over
100: 38 / 66 / 112 at N = 10, D = 90 %; 85 / 165 / 364 at N = 20; 296 / 580 / 1,229 at N = 50), so
give it e.g. `fleet assign --method auction --rounds 2000` for up to 50 robots; a budget that runs
out leaves the conflicts of the moment to the shared resolution.

The batched form (`AuctionMethod`) runs the same computation for a batch, by flooding: robot i's
table after exchange r is the best of the bids made at exchange t by robots o with
t + hops(o, i) <= r, which is what max-consensus computes (the best over one's neighbours' bests is
the best over what reached them). So it keeps the bids made so far and, each exchange, applies to
every robot the bids whose wave reaches it now: work per exchange ~ bids in flight x N, not N^2 M.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from fleet.instances import Instances, hops
from fleet.methods import Choice, Method
from fleet.methods._common import check_budget, message_bytes
from fleet.methods.per_robot import Field, Message, MessageError, RobotContext, RobotMethod, settled

DELTA = 0.01  # final relative ε: E % <= 100 δ at convergence
# What a hold column (fewer goals than robots, fleet.methods.per_robot.pad_holds) costs in the
# auction. Any constant gives the same optimum; at HOLD_COST (2**20) the prices of the goals must
# climb to about 2**20 in steps of ε before the robots left over settle for holding (no instance of
# 10 robots and 5 goals converged in 5,000 exchanges), at 0 the auction converges as fast as with
# M = N (10 robots, 5 goals: 75 exchanges on average; 20 and 12: 192).
AUCTION_HOLD_COST = 0.0
SCALING = 8.0  # θ, the ratio of ε between phases
PHASES = 3  # ε-scaling phases: δ θ^2, δ θ, δ
FLOOR = 1e-3  # s_i >= FLOOR x the robot's median cost


# ---------------------------------------------------------------------------- shared arithmetic
# Both forms call these on the same values, so they compute bit for bit the same thing.

def auction_costs(costs: np.ndarray, holds: int) -> np.ndarray:
    """The costs the auction bids on: the last `holds` columns (holds) at AUCTION_HOLD_COST."""
    if not holds:
        return costs
    out = np.array(costs, dtype=np.float64)
    out[..., out.shape[-1] - holds:] = AUCTION_HOLD_COST
    return out


def robot_scale(costs: np.ndarray) -> np.ndarray:
    """s_i of each robot from its own costs [..., M] -> [...]: its cheapest cost, floored."""
    s = np.maximum(costs.min(axis=-1), FLOOR * np.median(costs, axis=-1))
    return np.where(s > 0, s, 1.0)  # all costs zero: any positive step will do


def epsilons(costs: np.ndarray, delta: float = DELTA, phases: int = PHASES, scaling: float = SCALING,
             epsilon: float | None = None, robots: int | None = None, holds: int = 0) -> np.ndarray:
    """ε of each robot in each phase, float [..., P], largest first. With more goals than `robots`,
    one phase: a goal released at a phase switch could end unheld at a positive price, and the
    forward auction's bound needs every priced goal held. The scale is the goals' (the last `holds`
    columns are holds)."""
    if robots is not None and robots < costs.shape[-1]:
        phases = 1
    factors = scaling ** np.arange(phases - 1, -1, -1, dtype=np.float64)
    goals = costs[..., :costs.shape[-1] - holds]
    base = np.full(costs.shape[:-1], float(epsilon)) if epsilon is not None else delta * robot_scale(goals)
    return base[..., None] * factors


def round_up32(q: np.ndarray) -> np.ndarray:
    """float64 -> the least float32 >= it (the message carries float32 prices)."""
    q32 = q.astype(np.float32)
    low = q32.astype(np.float64) < q
    q32[low] = np.nextafter(q32[low], np.float32(np.inf))
    return q32


def best_bids(costs: np.ndarray, prices: np.ndarray, eps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each bidder's goal and new price: costs [K, M] float64, prices [K, M] float32, eps [K]."""
    total = costs + prices.astype(np.float64)
    goal = total.argmin(axis=1)
    rows = np.arange(total.shape[0])
    if total.shape[1] > 1:
        other = total.copy()
        other[rows, goal] = np.inf
        second = other.min(axis=1)
    else:
        second = total[rows, goal]
    return goal, round_up32(second - costs[rows, goal] + eps)


def keeps_goal(costs: np.ndarray, prices: np.ndarray, goal: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """ε-complementary slackness of held goals: costs [K, M], prices [K, M], goal [K], eps [K] -> bool [K]."""
    total = costs + prices.astype(np.float64)
    return total[np.arange(total.shape[0]), goal] <= total.min(axis=1) + eps


def lifted(costs: np.ndarray, prices: np.ndarray, goal: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """Prices raised so that each robot prefers its goal (warm start): costs [K, M], prices [K, M]
    float32, goal [K], eps [K] -> float32 [K, M]: p_j >= p_goal + c_goal - c_j + ε on every other goal."""
    rows = np.arange(costs.shape[0])
    base = prices[rows, goal].astype(np.float64) + costs[rows, goal]
    lift = round_up32(base[:, None] - costs + eps[:, None])
    lift[rows, goal] = 0.0
    return np.maximum(prices, lift)


def gap_bound(costs: np.ndarray, prices: np.ndarray, bidders: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The dual certificate per instance: costs [B, N, M], each robot's final tables [B, N, M], its
    goal [B, N]. Valid where the tables agree (converged on a connected graph)."""
    b, n, m = costs.shape
    total = costs + prices.astype(np.float64)
    own = np.take_along_axis(total, goal[:, :, None], axis=2)[:, :, 0]
    slack = own - total.min(axis=2)
    held = np.zeros((b, m), dtype=bool)
    held[np.arange(b)[:, None], goal] = True
    unheld = np.where(held, 0.0, prices[:, 0].astype(np.float64)).sum(axis=1)
    return slack.sum(axis=1) + unheld


def auction_bytes(goals: int, features: int | None = None, kept: int = 0) -> int:
    """Bytes of the auction's message for M goals at most (`message_bytes`, the `changed` stamp at its
    largest); `features`: dgnn-auction's, whose messages also carry the DGNN-GA fields (`kept` goals
    of `features` each in its first stage, empty in the auction stage): the larger of its two stages."""
    changed = 2**31 - 1
    tables = {"prices": np.zeros(goals, dtype=np.float32), "bidders": np.zeros(goals, dtype=np.int32)}
    if features is None:
        return message_bytes({**tables, "changed": changed})
    auction = message_bytes({**_empty_dgnn(features), **tables, "changed": changed})
    first = message_bytes({"goals": np.zeros(kept, dtype=np.int32), "emb": np.zeros((kept, features), dtype=np.float32),
                           "lc": np.zeros(kept, dtype=np.float32), **_EMPTY_AUCTION, "changed": changed})
    return max(auction, first)


def _check_fits(msg_bytes: int | None, need: int, name: str, goals: int) -> None:
    if msg_bytes is not None and need > msg_bytes:
        raise ValueError(f"{name} needs msg_bytes >= {need} for {goals} goals (its price and bidder tables "
                         f"travel whole: max-consensus cannot skip entries), got {msg_bytes}")


def _check_options(delta: float, phases: int, scaling: float, epsilon: float | None) -> None:
    if not (np.isfinite(delta) and delta > 0):
        raise ValueError(f"delta must be > 0, got {delta}")
    if int(phases) != phases or phases < 1:
        raise ValueError(f"phases must be an integer >= 1, got {phases}")
    if not (np.isfinite(scaling) and scaling >= 1):
        raise ValueError(f"scaling must be >= 1, got {scaling}")
    if epsilon is not None and not (np.isfinite(epsilon) and epsilon > 0):
        raise ValueError(f"epsilon must be > 0, got {epsilon}")


# ---------------------------------------------------------------------------- one robot

class AuctionRobot(RobotMethod):
    """One robot's ε-auction: each exchange sends its price and highest-bidder tables, O(M)."""

    name = "auction"
    fields = {"prices": Field("<f4", ("M",)), "bidders": Field("<i4", ("M",))}
    fixed_point = True

    def __init__(self, ctx: RobotContext, costs: np.ndarray, delta: float = DELTA, phases: int = PHASES,
                 scaling: float = SCALING, epsilon: float | None = None, anchor: int | None = None):
        super().__init__(ctx, costs)
        _check_options(delta, phases, scaling, epsilon)
        if anchor is not None and not 0 <= anchor < ctx.goals:
            raise ValueError(f"anchor must be a goal index in [0, {ctx.goals}), got {anchor}")
        _check_fits(check_budget(ctx.msg_bytes), auction_bytes(ctx.goals), "auction", ctx.goals)
        self.costs = auction_costs(self.costs, ctx.holds)
        self.eps = epsilons(self.costs, delta, int(phases), scaling, epsilon, ctx.robots, ctx.holds)
        self.phase = 0
        m = ctx.goals
        self.prices = np.zeros(m, dtype=np.float32)
        self.bidders = np.full(m, ctx.robots, dtype=np.int32)  # N: no bidder
        self.goal = -1
        if anchor is not None:  # the warm start: prices at which the anchor is this robot's best
            self.prices = lifted(self.costs[None], self.prices[None], np.array([anchor]), self.eps[None, 0])[0]
        self._bid()  # before the first exchange: that exchange already carries the bids
    def _bid(self) -> None:
        goal, price = best_bids(self.costs[None], self.prices[None], self.eps[None, self.phase])
        self.goal = int(goal[0])
        self.prices[self.goal] = price[0]
        self.bidders[self.goal] = self.ctx.robot

    def message(self) -> Message:
        return {"prices": self.prices.copy(), "bidders": self.bidders.copy()}

    def check(self, msg: Message) -> None:
        m, n = self.ctx.goals, self.ctx.robots
        prices, bidders = msg["prices"], msg["bidders"]
        if prices.shape != (m,) or bidders.shape != (m,):
            raise MessageError("shape", f"prices and bidders must have one entry per goal ({m})")
        if not np.isfinite(prices).all() or (prices < 0).any():
            raise MessageError("range", "prices must be finite and >= 0")
        if (bidders < 0).any() or (bidders > n).any():
            raise MessageError("range", f"bidders must be robot indices or {n} (none)")

    def update(self, received: Mapping[int, Message]) -> bool:
        prices, bidders = self.prices.copy(), self.bidders.copy()
        for _, msg in sorted(received.items()):
            q, w = msg["prices"], msg["bidders"]
            better = (q > prices) | ((q == prices) & (w < bidders))
            prices = np.where(better, q, prices)
            bidders = np.where(better, w, bidders)
        changed = bool((prices != self.prices).any() or (bidders != self.bidders).any())
        self.prices, self.bidders = prices, bidders
        if self.bidders[self.goal] != self.ctx.robot:  # outbid
            self._bid()
            changed = True
        return changed

    def step(self, received: Mapping[int, Message]) -> None:
        # The base step, with the phase switch at the fixed point instead of stopping there.
        for msg in received.values():
            self.changed = max(self.changed, int(msg.get("changed", -1)))
        if self.update(received):
            self.changed = self.exchange
        if settled(self.exchange, self.ctx.hops, self.changed):
            if self.phase + 1 < self.eps.shape[0]:
                self.phase += 1
                keep = keeps_goal(self.costs[None], self.prices[None], np.array([self.goal]),
                                  self.eps[None, self.phase])
                if not keep[0]:
                    self._bid()
                self.changed = self.exchange
            else:
                self._stopped = True
        self.exchange += 1

    def decision(self) -> int:
        return self.goal

    def complete(self) -> bool:
        """Every robot of the fleet appears in this robot's table: its part of the graph is the whole."""
        return int(np.unique(self.bidders[self.bidders < self.ctx.robots]).size) == self.ctx.robots

    def settled_final(self) -> bool:
        """The last phase reached its fixed point (the auction ended by itself, not by the budget)."""
        return self._stopped


# ---------------------------------------------------------------------------- the batch

@dataclasses.dataclass
class AuctionChoice(Choice):
    bound: np.ndarray | None = None  # float [B]: certified gap bound (cost units), nan unless converged
    complete: np.ndarray | None = None  # bool [B]: every robot saw all N robots bid (one connected part)
    phase: np.ndarray | None = None  # int [B]: the lowest phase reached by a robot


class _Bids:
    """The bids made so far in a batch (and warm-start prices): who made them, when, and on what."""

    def __init__(self) -> None:
        self.b = np.zeros(0, dtype=np.int64)
        self.o = np.zeros(0, dtype=np.int64)
        self.j = np.zeros(0, dtype=np.int64)
        self.q = np.zeros(0, dtype=np.float32)
        self.w = np.zeros(0, dtype=np.int64)  # bidder (N for a warm-start price)
        self.t = np.zeros(0, dtype=np.int64)  # exchange of the update that made it (-1: before the first)

    def add(self, b, o, j, q, w, t: int) -> None:
        self.b = np.concatenate([self.b, b])
        self.o = np.concatenate([self.o, o])
        self.j = np.concatenate([self.j, j])
        self.q = np.concatenate([self.q, q])
        self.w = np.concatenate([self.w, w])
        self.t = np.concatenate([self.t, np.full(b.shape[0], t, dtype=np.int64)])

    def keep(self, alive: np.ndarray) -> None:
        for name in ("b", "o", "j", "q", "w", "t"):
            setattr(self, name, getattr(self, name)[alive])


class AuctionMethod(Method):
    """The ε-auction over max-consensus, batched: the same computation as AuctionRobot."""

    name = "auction"
    fixed_point = True
    # Not `budgeted`: it does not adapt to a byte budget (its tables travel whole); a budget given
    # here, or to the robots (RobotContext.msg_bytes), below its message is a clear error.

    def __init__(self, delta: float = DELTA, phases: int = PHASES, scaling: float = SCALING,
                 epsilon: float | None = None, msg_bytes: int | None = None):
        _check_options(delta, phases, scaling, epsilon)
        self.delta, self.phases, self.scaling, self.epsilon = delta, int(phases), scaling, epsilon
        self.msg_bytes = check_budget(msg_bytes)

    def choose(self, inst: Instances, rounds: int, rng: np.random.Generator) -> AuctionChoice:
        _check_fits(self.msg_bytes, auction_bytes(inst.goals), "auction", inst.goals)
        return self.run(inst.costs, inst.adjacency, rounds, holds=inst.holds)

    def run(self, costs: np.ndarray, adjacency: np.ndarray, rounds: int, anchor: np.ndarray | None = None,
            offset: int = 0, holds: int = 0) -> AuctionChoice:
        """The auction for `rounds` exchanges; `anchor` [B, N]: each robot's warm-start goal (its first
        prices are `lifted` for it); `offset`: exchanges used before (added to rounds_used only);
        `holds`: hold columns at the end of costs (priced at AUCTION_HOLD_COST)."""
        b, n, m = costs.shape
        costs = auction_costs(costs, holds)
        eps = epsilons(costs, self.delta, self.phases, self.scaling, self.epsilon, n, holds)  # [B, N, P]
        phases = eps.shape[2]
        dist = hops(adjacency)  # [B, N, N], N where unreachable
        reach = dist < n
        ecc = np.where(reach, dist, 0).max(axis=2)  # [B, N]
        part_hops = np.where(reach, ecc[:, None, :], 0).max(axis=2)  # diameter of each robot's part
        bi = np.arange(b)[:, None]
        ri = np.arange(n)[None, :]

        table_p = np.zeros((b, n, m), dtype=np.float32)
        table_w = np.full((b, n, m), n, dtype=np.int64)
        log = _Bids()
        goal = np.full((b, n), -1, dtype=np.int64)
        phase = np.zeros((b, n), dtype=np.int64)
        last_change = np.full((b, n), -1, dtype=np.int64)
        stamp = np.full((b, n), -1, dtype=np.int64)
        active = np.ones((b, n), dtype=bool)

        if anchor is not None:
            rows_b, rows_i = np.nonzero(np.ones((b, n), dtype=bool))
            new = lifted(costs[rows_b, rows_i], table_p[rows_b, rows_i], anchor[rows_b, rows_i],
                         eps[rows_b, rows_i, 0]).reshape(b, n, m)
            wb, wo, wj = np.nonzero(new > table_p)
            table_p = new
            log.add(wb, wo, wj, table_p[wb, wo, wj], table_w[wb, wo, wj], -1)

        def bid(mask: np.ndarray, t: int) -> None:
            kb, ki = np.nonzero(mask)
            if kb.size == 0:
                return
            g, q = best_bids(costs[kb, ki], table_p[kb, ki], eps[kb, ki, phase[kb, ki]])
            goal[kb, ki] = g
            table_p[kb, ki, g] = q
            table_w[kb, ki, g] = ki
            log.add(kb, ki, g, q, ki, t)

        bid(np.ones((b, n), dtype=bool), -1)
        for r in range(rounds):
            if not active.any():
                break
            changed = np.zeros((b, n), dtype=bool)
            # Bids whose wave reaches robots at this exchange: made at t, hops(o, i) = r - t.
            ahead = r - log.t
            e, i = np.nonzero(dist[log.b, log.o] == ahead[:, None])
            if e.size:
                eb, ej, q, w = log.b[e], log.j[e], log.q[e], log.w[e]
                flat = (eb * n + i) * m + ej
                order = np.lexsort((-w, q, flat))  # per entry: highest price, then lowest bidder, last
                flat, q, w = flat[order], q[order], w[order]
                last = np.r_[flat[1:] != flat[:-1], True]
                flat, q, w = flat[last], q[last], w[last]
                cur_p, cur_w = table_p.reshape(-1)[flat], table_w.reshape(-1)[flat]
                better = (q > cur_p) | ((q == cur_p) & (w < cur_w))
                flat = flat[better]
                table_p.reshape(-1)[flat] = q[better]
                table_w.reshape(-1)[flat] = w[better]
                changed.reshape(-1)[flat // m] = True
            # Bids that every robot they can reach has heard are spent.
            log.keep(ecc[log.b, log.o] > r - log.t)
            held_by = table_w[bi, ri, np.maximum(goal, 0)]
            outbid = active & (held_by != ri)
            bid(outbid, r)
            changed |= outbid
            last_change[changed] = r
            # The `changed` stamp as each robot holds it (the latest change it knows of), and its
            # `settled` test: the same as the robots run apart.
            heard = np.where(adjacency, stamp[:, None, :], -1).max(axis=2)
            stamp = np.where(active, np.maximum(stamp, heard), stamp)
            stamp[changed] = r
            done = active & (r - part_hops >= 0) & (stamp < r - part_hops)
            switch = done & (phase + 1 < phases)
            if switch.any():
                phase[switch] += 1
                kb, ki = np.nonzero(switch)
                keep = keeps_goal(costs[kb, ki], table_p[kb, ki], goal[kb, ki], eps[kb, ki, phase[kb, ki]])
                release = np.zeros((b, n), dtype=bool)
                release[kb[~keep], ki[~keep]] = True
                bid(release, r)
                last_change[switch] = r
                stamp[switch] = r
            active &= ~(done & ~switch)

        rounds_used = last_change.max(axis=1) + 1 + offset
        seen = np.zeros((b, n, n + 1), dtype=bool)  # robot i's table names robot k as a bidder
        np.put_along_axis(seen, table_w, True, axis=2)
        complete = seen[:, :, :n].all(axis=(1, 2))
        converged = ~active.any(axis=1) & complete
        bound = np.where(converged, gap_bound(costs, table_p, table_w, goal), np.nan)
        out = AuctionChoice(goal.copy(), rounds_used, converged, bound=bound, complete=complete,
                            phase=phase.min(axis=1))
        out.robot_exchanges = stamp + 1 + offset  # what each robot knows it used (Choice.robot_exchanges)
        return out


# ---------------------------------------------------------------------------- warm start from DGNN-GA

def _empty_dgnn(features: int) -> Message:
    return {"goals": np.zeros(0, dtype=np.int32), "emb": np.zeros((0, features), dtype=np.float32),
            "lc": np.zeros(0, dtype=np.float32)}


_EMPTY_AUCTION = {"prices": np.zeros(0, dtype=np.float32), "bidders": np.zeros(0, dtype=np.int32)}


class DGNNAuctionRobot(RobotMethod):
    """DGNN-GA's L exchanges, then the auction from the prices its decision sets (`anchor`).

    Every message has the fields of both stages; the stage not running sends them empty. With a
    round budget below the model's L, or more goals than robots, it is the cold auction."""

    name = "dgnn-auction"
    fields = {"goals": Field("<i4", ("K",)), "emb": Field("<f4", ("K", "F")), "lc": Field("<f4", ("K",)),
              **AuctionRobot.fields}
    fixed_point = True

    def __init__(self, ctx: RobotContext, costs: np.ndarray, weights=None, **options):
        super().__init__(ctx, costs)
        from fleet.methods.dgnn_robot import DGNNRobot
        from fleet.robot import Weights

        self.options = options
        weights = Weights.load() if weights is None else weights
        self.features = weights.config.features
        need = auction_bytes(ctx.goals, self.features, min(weights.config.edges_per_robot, ctx.goals))
        _check_fits(check_budget(ctx.msg_bytes), need, "dgnn-auction", ctx.goals)
        self.model_rounds = weights.config.rounds
        self.dgnn = None
        self.auction = None
        if self.model_rounds <= ctx.rounds and ctx.goals == ctx.robots:
            # Its anchor is the paper's argmax decision (no decode exchange of its own).
            self.dgnn = DGNNRobot(dataclasses.replace(ctx, rounds=self.model_rounds), self.costs, weights,
                                  decode="argmax")
            self.offset = self.model_rounds
        else:
            self.offset = 0
            self._start(None)

    def _start(self, anchor: int | None) -> None:
        ctx = dataclasses.replace(self.ctx, rounds=self.ctx.rounds - self.offset)
        self.auction = AuctionRobot(ctx, self.costs, anchor=anchor, **self.options)

    def message(self) -> Message:
        if self.auction is None:
            out = self.dgnn.message()
            for decode_field in ("score", "relay", "relay_score"):  # the argmax anchor has no decode exchange
                out.pop(decode_field)
            return {**out, **_EMPTY_AUCTION}
        return {**_empty_dgnn(self.features), **self.auction.message()}

    def check(self, msg: Message) -> None:
        if (msg["prices"].size == 0) != (self.auction is None):
            raise MessageError("schema", "a message of the other stage (DGNN-GA rounds or auction)")
        if self.auction is None:
            self.dgnn.check(msg)
        else:
            if msg["goals"].size or msg["emb"].size or msg["lc"].size:
                raise MessageError("schema", "an auction message carries no DGNN-GA fields")
            self.auction.check(msg)

    def update(self, received: Mapping[int, Message]) -> bool:
        raise NotImplementedError("DGNNAuctionRobot steps its stages in step()")

    def step(self, received: Mapping[int, Message]) -> None:
        if self.auction is None:  # a DGNN-GA round: it always changes the state
            self.dgnn.update(received)
            self.changed = self.exchange
            self.exchange += 1
            if self.exchange == self.offset:
                self._start(self.dgnn.decision())
            return
        # The auction counts its exchanges and changes from its own start, as when it runs alone.
        self.auction.step({k: {"prices": m["prices"], "bidders": m["bidders"],
                               "changed": int(m.get("changed", -1)) - self.offset} for k, m in received.items()})
        self.changed = self.offset + self.auction.changed
        self._stopped = self.auction.settled_final()
        self.exchange += 1

    def done(self) -> bool:
        return self.auction is not None and (self.auction.done() or self.exchange >= self.budget)

    def decision(self) -> int:
        return self.auction.decision() if self.auction is not None else self.dgnn.decision()

    def complete(self) -> bool:
        return self.auction is not None and self.auction.complete()

    def settled_final(self) -> bool:
        return self.auction is not None and self.auction.settled_final()


class DGNNAuctionMethod(Method):
    """The auction warm-started by DGNN-GA (batched DGNN-GA in torch, then AuctionMethod)."""

    name = "dgnn-auction"
    fixed_point = True

    def __init__(self, checkpoint=None, threads: int | None = None, msg_bytes: int | None = None, **options):
        self.checkpoint, self.threads = checkpoint, threads
        self.msg_bytes = check_budget(msg_bytes)
        self.auction = AuctionMethod(**options)

    def choose(self, inst: Instances, rounds: int, rng: np.random.Generator) -> AuctionChoice:
        from fleet.methods.dgnn import DGNNMethod  # torch: only when the warm start runs
        from fleet.modelfile import read_model_file

        cfg = read_model_file(self.checkpoint).config
        need = auction_bytes(inst.goals, cfg.features, min(cfg.edges_per_robot, inst.goals))
        _check_fits(self.msg_bytes, need, "dgnn-auction", inst.goals)

        dgnn = DGNNMethod(self.checkpoint, self.threads, decode="argmax")
        model_rounds = dgnn.model_rounds()
        if model_rounds > rounds or inst.goals > inst.robots:
            return self.auction.run(inst.costs, inst.adjacency, rounds, holds=inst.holds)
        warm = dgnn.choose(inst, model_rounds, rng)
        out = self.auction.run(inst.costs, inst.adjacency, rounds - model_rounds, anchor=warm.assignment,
                               offset=model_rounds, holds=inst.holds)
        out.scores = warm.scores
        return out
