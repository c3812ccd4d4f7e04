"""Helpers shared by the decentralized baselines (CBAA, DHBA, LH, D-CAPT).

Everything here is either a robot-local computation (the priority hashes any robot can compute from
ids and the round number) or bookkeeping of the batched simulation (running synchronous rounds and
noting when each instance reached its fixed point), never information a robot would not have.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

# Relative margin a reassignment must win by before LH or D-CAPT applies it: float noise must never
# trade two equally good goals back and forth.
IMPROVEMENT_TOLERANCE = 1e-12

# The splitmix64 constants; any robot computes the same priority from (round, id) with no message.
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


def initial_assignment(batch: int, robots: int, goals: int, rng: np.random.Generator) -> np.ndarray:
    """A random one-to-one assignment per instance, int [B, N]: the first N goals of a random permutation.

    LH and D-CAPT assume this start (the paper's "initial random one-to-one assignment"); it is the
    one piece of global knowledge those two methods are given.
    """
    if goals < robots:
        raise ValueError(f"a one-to-one assignment needs goals >= robots, got {goals} < {robots}")
    perm = rng.permuted(np.tile(np.arange(goals, dtype=np.int64), (batch, 1)), axis=1)
    return perm[:, :robots].copy()


def splitmix64(values: np.ndarray | int) -> np.ndarray:
    """A well-mixed 64-bit hash, elementwise, uint64 [...] (at least 1-d).

    The arithmetic is meant to wrap modulo 2**64. It runs on arrays (numpy warns about integer
    overflow only for scalars), under np.errstate in case a caller's settings differ.
    """
    z = np.atleast_1d(np.asarray(values, dtype=np.uint64)).copy()
    with np.errstate(over="ignore"):
        z += _GOLDEN
        z = (z ^ (z >> np.uint64(30))) * _MIX1
        z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


def robot_priority(round_index: int, robots: int) -> np.ndarray:
    """Per-round pseudo-random priority of each robot id, uint64 [N]; lower value = higher priority.

    Rotating the priorities each round gives every robot its turn to lead; the id in the low bits
    keeps them distinct, so ties cannot happen.
    """
    ids = np.arange(robots, dtype=np.uint64)
    mixed = splitmix64(splitmix64(int(round_index)) ^ ids)
    return _with_code(mixed, ids, robots)


def _with_code(mixed: np.ndarray, code: np.ndarray, codes: int) -> np.ndarray:
    """Replace the low bits of a hash by a unique code, so that priorities are distinct."""
    low = np.uint64((1 << max(1, (codes - 1).bit_length())) - 1)
    return (mixed & ~low) | code


def own_costs(costs: np.ndarray, assignment: np.ndarray) -> np.ndarray:
    """Cost of each robot's current goal, float [B, N]; a robot holding no goal (-1) costs 0."""
    b, n = assignment.shape
    held = costs[np.arange(b)[:, None], np.arange(n)[None, :], np.maximum(assignment, 0)]
    return np.where(assignment >= 0, held, 0.0)


def cross_costs(costs: np.ndarray, assignment: np.ndarray) -> np.ndarray:
    """cross[b, i, k] = cost for robot i of robot k's current goal (0 when k holds none), float [B, N, N]."""
    b, n = assignment.shape
    held = np.take_along_axis(costs, np.maximum(assignment, 0)[:, None, :].repeat(n, axis=1), axis=2)
    return np.where(assignment[:, None, :] >= 0, held, 0.0)


def swap_costs(assignment: np.ndarray, costs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(before, after), float [B, N, N]: the two robots' summed cost now, and after swapping goals.

    Both are sums of two numbers, so robots i and j compute the same values bit for bit whichever
    of them adds (IEEE addition commutes): the gain of a pair is the same from both ends.
    """
    own = own_costs(costs, assignment)
    cross = cross_costs(costs, assignment)
    return own[:, :, None] + own[:, None, :], cross + cross.transpose(0, 2, 1)


def pair_improvable(assignment: np.ndarray, costs: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
    """Per instance: some two neighbours would lower their cost by swapping goals (D-CAPT is not done)."""
    before, after = swap_costs(assignment, costs)
    n = assignment.shape[1]
    return (adjacency & ~np.eye(n, dtype=bool) & improves(before, after)).any(axis=(1, 2))


def improves(before: np.ndarray | float, after: np.ndarray | float) -> np.ndarray | bool:
    """A strict improvement by more than float noise."""
    return before - after > IMPROVEMENT_TOLERANCE * np.maximum(np.abs(before), np.abs(after))


def run_until_fixed(state: tuple[np.ndarray, ...], step: Callable[[tuple[np.ndarray, ...]], tuple[np.ndarray, ...]],
                    rounds: int) -> tuple[tuple[np.ndarray, ...], np.ndarray, np.ndarray]:
    """Run up to `rounds` synchronous rounds of a deterministic, round-independent `step`.

    `state` is a tuple of arrays with the batch first. Returns the state after the rounds, the round
    at which each instance reached a fixed point (step(state) == state) or `rounds`, and whether it did.
    An instance that reached its fixed point is left out of later steps (it would not change); one
    extra step after the last round only checks whether the final state is a fixed point.
    """
    batch = state[0].shape[0]
    state = tuple(a.copy() for a in state)
    rounds_used = np.full(batch, rounds, dtype=np.int64)
    fixed = np.zeros(batch, dtype=bool)
    for l in range(rounds + 1):
        active = np.nonzero(~fixed)[0]
        if active.size == 0:
            break
        sub = tuple(a[active] for a in state)
        new = step(sub)
        unchanged = np.ones(active.size, dtype=bool)
        for old_a, new_a in zip(sub, new, strict=True):
            unchanged &= (old_a == new_a).reshape(active.size, -1).all(axis=1)
        fixed[active[unchanged]] = True
        rounds_used[active[unchanged]] = l
        if l == rounds:
            break  # the check step only: its result is not a round the robots ran
        for a, new_a in zip(state, new, strict=True):
            a[active] = new_a
    return state, rounds_used, fixed


def run_improvement(costs: np.ndarray, adjacency: np.ndarray, rounds: int, rng: np.random.Generator,
                    improve_round: Callable[[np.ndarray, np.ndarray, np.ndarray, int], np.ndarray],
                    stable: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]):
    """LH and D-CAPT on a fixed graph: a random one-to-one start, then `rounds` improvement rounds.

    Both only ever apply strict improvements, so a state that no round can improve (`stable`) never
    changes again: an instance whose final state is stable reached its fixed point at the last round
    that changed it. Returns (assignment, rounds_used, converged).
    """
    b, n, m = costs.shape
    assignment = initial_assignment(b, n, m, rng)
    last_change = np.zeros(b, dtype=np.int64)
    for r in range(rounds):
        new = improve_round(assignment, costs, adjacency, r)
        last_change[(new != assignment).any(axis=1)] = r + 1
        assignment = new
    converged = stable(assignment, costs, adjacency)
    return assignment, np.where(converged, last_change, rounds), converged


# ---------------------------------------------------------------------------- message bytes

# What one message costs on the wire beyond its fields: the Zenoh key and the exchange's own map
# (kind, fleet, mission, robot, round, method, final). A fixed allowance, so that a budget means
# the same for every method.
ENVELOPE_BYTES = 100
# The default per-message budget: one Wi-Fi / UDP frame, no fragmentation.
DEFAULT_MSG_BYTES = 1400
# The largest robot or goal index a <u2 carries, plus one (DHBA's rows, DGNN-GA's decode relays).
INDEX_LIMIT = 1 << 16


def packed_fields(msg: dict) -> dict:
    """A method message as the wire packs it: tensors as {dtype, shape, data}, scalars as they are."""
    out = {}
    for name, v in msg.items():
        if isinstance(v, np.ndarray):
            a = np.ascontiguousarray(v)
            out[name] = {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}
        else:
            out[name] = int(v) if isinstance(v, int | np.integer) else float(v)
    return out


def message_bytes(msg: dict) -> int:
    """Bytes one message costs: msgpack of its fields plus the envelope allowance."""
    import msgpack

    return len(msgpack.packb(packed_fields(msg), use_bin_type=True)) + ENVELOPE_BYTES


def fields_bound(tensors: dict[str, int], scalars: tuple[str, ...] = ()) -> int:
    """An upper bound of `message_bytes` for tensors {name: data bytes} (1-D) and int scalars: the
    msgpack headers at their largest (bin 32, int 32), so that a message sized by it always fits."""
    names = list(tensors) + list(scalars)
    size = ENVELOPE_BYTES + (1 if len(names) < 16 else 3) + sum(1 + len(n) for n in names)
    # {dtype: "<f8", shape: [n], data: bin}: map header, 3 keys, dtype string, one-int list, bin header.
    per_tensor = 1 + (1 + 5) + 4 + (1 + 5) + 1 + 5 + (1 + 4) + 5
    return size + sum(per_tensor + nbytes for nbytes in tensors.values()) + 5 * len(scalars)


def check_budget(msg_bytes: int | None) -> int | None:
    """A per-message byte budget as given (None or 0: unlimited); a clear error when it is not one."""
    if msg_bytes is None or msg_bytes == 0:
        return None
    if isinstance(msg_bytes, bool) or not isinstance(msg_bytes, int | np.integer) or msg_bytes < 0:
        raise ValueError(f"msg_bytes must be a positive number of bytes or None (unlimited), got {msg_bytes!r}")
    return int(msg_bytes)


def row_capacity(msg_bytes: int | None, goals: int, base: int) -> int | None:
    """Entries (goal <i4, cost <f8) of its cost row a robot of LH or D-CAPT may send; None: the whole
    row fits (8 B a cost, in goal order). `base`: the message's bytes without its row."""
    if msg_bytes is None or base + 8 * goals <= msg_bytes:
        return None
    cap = (msg_bytes - base) // 12
    if cap < 1:
        raise ValueError(f"msg_bytes = {msg_bytes} leaves no room for one cost (at least {base + 12})")
    return int(cap)


def row_entries(costs: np.ndarray, goal: np.ndarray, cap: int | None) -> np.ndarray:
    """The entries of its row each robot sends under a budget, bool [..., M]: the cost of its own
    goal, then its cheapest others (ties: lower goal) up to `cap`; all of them when cap is None."""
    if cap is None:
        return np.ones(costs.shape, dtype=bool)
    goal = np.asarray(goal)
    own = np.arange(costs.shape[-1]) == goal[..., None]
    order = np.argsort(np.where(own, -np.inf, costs), axis=-1, kind="stable")
    rank = np.argsort(order, axis=-1, kind="stable")
    return rank < cap


def known_cross(costs: np.ndarray, assignment: np.ndarray, sent: np.ndarray) -> np.ndarray:
    """known[b, i, k]: robot i's cost of robot k's goal is in what i sent (always when k holds none)."""
    b, n = assignment.shape
    held = np.take_along_axis(sent, np.maximum(assignment, 0)[:, None, :].repeat(n, axis=1), axis=2)
    return held | (assignment[:, None, :] < 0)


def known_exchanges(changes: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
    """Per robot, the method exchanges it knows were used, int [B, N]: one more than the latest
    exchange at which it knows some robot changed (0: none), as `RobotMethod.exchanges_used`.

    changes [B, T, N] bool: robot k's state changed at exchange t (T: the exchanges run). Every
    message carries the latest change its sender knows of, so robot i knows of a change of robot k
    at exchange t after exchange t + hops(i, k): if that is at most T - 1. Its resolution budget is
    counted from this, as the robots run apart do."""
    from fleet.instances import hops

    b, t_run, n = changes.shape
    out = np.zeros((b, n), dtype=np.int64)
    if t_run == 0 or not changes.any():
        return out
    dist = hops(adjacency)
    for t in range(t_run):
        heard = ((dist <= t_run - 1 - t) & changes[:, t, None, :]).any(axis=2)
        out = np.where(heard, t + 1, out)
    return out


def parse_msg_bytes(text: str | int | None) -> int | None:
    """A command line's --msg-bytes: a number of bytes, or 0 / 'none' / 'unlimited' for no cap."""
    if text is None or isinstance(text, int):
        return check_budget(text)
    if text.strip().lower() in ("0", "none", "unlimited", ""):
        return None
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"--msg-bytes takes a number of bytes or 'none', got {text!r}") from None
    return check_budget(value)
