"""D-CAPT's pair-wise goal switching (Turpin, Michael, Kumar), on a given communication graph.

From a random one-to-one assignment, two neighbouring robots swap goals when that lowers the sum
of their two costs. Concurrent swaps must not share a robot (i with j while j with k duplicates a
goal), so each round pairs robots by a matching that each robot finds alone: every pair {i, j}
gets a per-round priority (a hash of round and ids), a robot prefers its neighbour of highest pair
priority and names it in its message, and two robots that prefer each other form a pair. In the
same message each robot sends its goal and cost row, so both members of a pair compute the same
swap decision from the same numbers and no reply is needed: one round per swap.

A swap happens only when it lowers the pair's cost by more than float noise, so the total cost never
rises and goals are only ever exchanged, never duplicated. Only goals the robots hold are traded.
"""

from __future__ import annotations

import numpy as np

from fleet.instances import Instances
from fleet.methods import Choice, Method
from fleet.methods._common import edge_priority, improves, own_costs, pair_improvable, run_improvement

NO_PRIORITY = np.iinfo(np.uint64).max


def partners(adjacency: np.ndarray, round_index: int) -> np.ndarray:
    """The round's matching: partner[b, i] is i's partner, -1 when i is unpaired. int [B, N]."""
    b, n, _ = adjacency.shape
    others = adjacency & ~np.eye(n, dtype=bool)
    priority = edge_priority(round_index, n)
    preferred = np.where(others, priority[None], NO_PRIORITY).argmin(axis=2)
    has_neighbour = others.any(axis=2)
    mutual = np.take_along_axis(preferred, preferred, axis=1) == np.arange(n)[None, :]
    return np.where(has_neighbour & mutual, preferred, -1)


def improve_round(assignment: np.ndarray, costs: np.ndarray, adjacency: np.ndarray, round_index: int) -> np.ndarray:
    """One D-CAPT communication round on the given graph. assignment [B, N] (-1 none) -> new [B, N].

    The input is not modified. A robot holding no goal counts as holding a zero-cost "no goal", so
    it takes a neighbour's goal when that goal is cheaper for it.
    """
    assignment = np.asarray(assignment, dtype=np.int64)
    b, n = assignment.shape
    partner = partners(adjacency, round_index)
    paired = partner >= 0
    mate = np.maximum(partner, 0)
    bi = np.arange(b)[:, None]
    ri = np.arange(n)[None, :]
    own = own_costs(costs, assignment)
    mate_goal = assignment[bi, mate]
    mine_for_mate = np.where(assignment >= 0, costs[bi, mate, np.maximum(assignment, 0)], 0.0)
    mates_for_me = np.where(mate_goal >= 0, costs[bi, ri, np.maximum(mate_goal, 0)], 0.0)
    # Both robots add the same two numbers (IEEE addition commutes): they agree bit for bit.
    before = own + own[bi, mate]
    after = mates_for_me + mine_for_mate
    swap = paired & improves(before, after)
    return np.where(swap, mate_goal, assignment)


def stable(assignment: np.ndarray, costs: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
    """D-CAPT's fixed point, per instance: no two neighbours gain by swapping. Evaluation only."""
    return ~pair_improvable(assignment, costs, adjacency)


class DCAPTMethod(Method):
    """Random one-to-one start, then pair-wise goal swaps along a per-round matching."""

    name = "dcapt"

    def choose(self, inst: Instances, rounds: int, rng: np.random.Generator) -> Choice:
        assignment, rounds_used, converged = run_improvement(
            inst.costs, inst.adjacency, rounds, rng, improve_round, stable)
        return Choice(assignment, rounds_used, converged)
