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
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from fleet.instances import Instances
from fleet.methods import Choice, Method
from fleet.methods._common import run_until_fixed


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


class DHBAMethod(Method):
    """Every robot floods the cost rows it knows and solves the assignment over them."""

    name = "dhba"
    fixed_point = True

    def choose(self, inst: Instances, rounds: int, rng: np.random.Generator) -> Choice:
        b, n, _ = inst.costs.shape
        adjacency = inst.adjacency
        known = np.broadcast_to(np.eye(n, dtype=bool), (b, n, n))
        rows = np.arange(b, dtype=np.int64)[:, None]

        def one_round(state):
            known_now, index = state
            return merge_knowledge(known_now, adjacency[index[:, 0]]), index

        (known, _), rounds_used, converged = run_until_fixed((known, rows), one_round, rounds)
        return Choice(solve_known(inst.costs, known), rounds_used, converged)
