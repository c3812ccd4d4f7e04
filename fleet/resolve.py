"""The paper's greedy conflict resolution, done with local information only.

In each resolution round every robot tells its one-hop neighbours which goal it claims and what
that goal costs it. A robot that sees a neighbour claim its goal at a lower cost (ties: the lower
robot id wins) gives the goal up, remembers it as taken, and claims its cheapest goal that no
neighbour claims and that it has not lost before. Rounds are synchronous: everyone acts on the
same snapshot. Robots that cannot hear each other may keep a conflict; it is reported, never
settled by a global step.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class Resolution:
    assignment: np.ndarray  # int [B, N], -1 = none
    rounds: np.ndarray  # int [B]: resolution rounds in which something changed
    conflicts: np.ndarray  # int [B]: robots sharing a goal with another robot at the end


def count_conflicts(assignment: np.ndarray) -> np.ndarray:
    """Robots whose goal is also claimed by another robot, per instance (evaluation only)."""
    a = assignment
    same = (a[:, :, None] == a[:, None, :]) & (a[:, :, None] >= 0)
    n = a.shape[1]
    same[:, np.arange(n), np.arange(n)] = False
    return same.any(axis=2).sum(axis=1)


def resolve_step(choice: np.ndarray, costs: np.ndarray, adjacency: np.ndarray,
                 lost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One synchronous round. choice [B, N], costs [B, N, M], adjacency [B, N, N], lost bool [B, N, M].

    Returns the new choices and a bool [B, N] of robots that moved. `lost` is updated in place.
    """
    b, n, m = costs.shape
    bi = np.arange(b)[:, None]
    ri = np.arange(n)[None, :]
    valid = choice >= 0
    own_cost = np.where(valid, costs[bi, ri, np.maximum(choice, 0)], np.inf)
    nbr = adjacency & ~np.eye(n, dtype=bool)
    same = nbr & (choice[:, :, None] == choice[:, None, :]) & valid[:, :, None]
    # k beats i on their common goal: cheaper, or as cheap with a lower id.
    ids = np.arange(n)
    better = (own_cost[:, None, :] < own_cost[:, :, None]) | (
        (own_cost[:, None, :] == own_cost[:, :, None]) & (ids[None, None, :] < ids[None, :, None]))
    loses = (same & better).any(axis=2)
    # A robot without a goal keeps looking for one, like a robot that just lost its goal.
    needs = loses | ~valid
    if not needs.any():
        return choice, needs
    lb, li = np.nonzero(loses)
    lost[lb, li, choice[lb, li]] = True
    for_nbr = np.where(valid, choice, m)  # m = a spare column for "no claim"
    onehot = np.zeros((b, n, m + 1), dtype=bool)
    onehot[bi, ri, for_nbr] = True
    # claimed[b, i, j]: a neighbour of i claims goal j in this snapshot.
    claimed = (nbr.astype(np.int32) @ onehot[:, :, :m].astype(np.int32)) > 0
    blocked = lost | claimed
    masked = np.where(blocked, np.inf, costs)
    best = masked.argmin(axis=2)
    free = np.isfinite(masked[bi, ri, best])
    new_choice = choice.copy()
    new_choice[needs] = np.where(free, best, -1)[needs]
    return new_choice, new_choice != choice


def resolve(choice: np.ndarray, costs: np.ndarray, adjacency: np.ndarray,
            max_rounds: int | None = None) -> Resolution:
    """Run resolution rounds until no neighbour conflicts remain (or `max_rounds`, default N)."""
    choice = np.asarray(choice, dtype=np.int64).copy()
    b, n, m = costs.shape
    max_rounds = n if max_rounds is None else max_rounds
    lost = np.zeros((b, n, m), dtype=bool)
    rounds = np.zeros(b, dtype=np.int64)
    for _ in range(max_rounds):
        choice, moved = resolve_step(choice, costs, adjacency, lost)
        changed = moved.any(axis=1)
        if not changed.any():
            break
        rounds += changed
    return Resolution(choice, rounds, count_conflicts(choice))


class RobotResolver:
    """One robot's side of `resolve`, for an agent: the same rule, from its neighbours' claims."""

    def __init__(self, robot_id: int, costs: np.ndarray, choice: int):
        self.robot_id = robot_id
        self.costs = np.asarray(costs, dtype=np.float64)
        self.choice = int(choice)
        self.lost = np.zeros(self.costs.shape[0], dtype=bool)

    def claim(self) -> tuple[int, float]:
        """What this robot tells its neighbours: its goal (-1 none) and what it costs it."""
        return self.choice, float(self.costs[self.choice]) if self.choice >= 0 else float("inf")

    def step(self, claims: dict[int, tuple[int, float]]) -> bool:
        """One round with the neighbours' claims {robot id: (goal, cost)}; True if the choice changed."""
        goal, cost = self.claim()
        loses = goal >= 0 and any(
            g == goal and (c < cost or (c == cost and k < self.robot_id)) for k, (g, c) in claims.items())
        if not loses and goal >= 0:
            return False
        if loses:
            self.lost[goal] = True
        blocked = self.lost.copy()
        for g, _ in claims.values():
            if 0 <= g < blocked.shape[0]:
                blocked[g] = True
        masked = np.where(blocked, np.inf, self.costs)
        best = int(masked.argmin())
        new = best if np.isfinite(masked[best]) else -1
        changed = new != self.choice
        self.choice = new
        return changed


def resolve_budgets(choice: np.ndarray, costs: np.ndarray, adjacency: np.ndarray, budgets: np.ndarray) -> Resolution:
    """`resolve` with a round budget per robot, budgets int [B, N], as the robots run it apart
    (`fleet.methods.per_robot.ResolutionRobot`): a robot takes part in its first budgets[i] rounds;
    after that it stands by the last claim it sent (its neighbours keep hearing it, though its own
    last round may have moved it), and a robot with no round at all is never heard."""
    choice = np.asarray(choice, dtype=np.int64).copy()
    budgets = np.asarray(budgets, dtype=np.int64)
    b, n, m = costs.shape
    bi = np.arange(b)[:, None]
    ri = np.arange(n)[None, :]
    ids = np.arange(n)
    nbr = adjacency & ~np.eye(n, dtype=bool) & (budgets > 0)[:, None, :]  # heard neighbours
    lost = np.zeros((b, n, m), dtype=bool)
    rounds = np.zeros(b, dtype=np.int64)
    claims = choice.copy()
    for r in range(int(budgets.max(initial=0))):
        active = budgets > r
        claims = np.where(active, choice, claims)
        valid, claimed_ok = choice >= 0, claims >= 0
        own_cost = np.where(valid, costs[bi, ri, np.maximum(choice, 0)], np.inf)
        claim_cost = np.where(claimed_ok, costs[bi, ri, np.maximum(claims, 0)], np.inf)
        same = nbr & (claims[:, None, :] == choice[:, :, None]) & valid[:, :, None]
        better = (claim_cost[:, None, :] < own_cost[:, :, None]) | (
            (claim_cost[:, None, :] == own_cost[:, :, None]) & (ids[None, None, :] < ids[None, :, None]))
        loses = (same & better).any(axis=2) & active
        needs = (loses | ~valid) & active
        if not needs.any():
            break
        lb, li = np.nonzero(loses)
        lost[lb, li, choice[lb, li]] = True
        onehot = np.zeros((b, n, m + 1), dtype=bool)
        onehot[bi, ri, np.where(claimed_ok, claims, m)] = True
        claimed = (nbr.astype(np.int32) @ onehot[:, :, :m].astype(np.int32)) > 0
        masked = np.where(lost | claimed, np.inf, costs)
        best = masked.argmin(axis=2)
        free = np.isfinite(masked[bi, ri, best])
        new = np.where(needs, np.where(free, best, -1), choice)
        changed = (new != choice).any(axis=1)
        choice = new
        if not changed.any():
            break
        rounds += changed
    return Resolution(choice, rounds, count_conflicts(choice))
