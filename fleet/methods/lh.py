"""Local Hungarian (LH): improve a one-to-one assignment by solving it exactly in groups of neighbours.

The paper's LH starts from a random one-to-one assignment and, in each communication round, lets
each set of neighbouring robots solve the assignment problem over the goals they currently hold.
Two things make that honest and conflict-free here:

- A group is a set of robots that all hear one another (a clique). In the round every robot sends
  its current goal and its cost row; each member then hears every other member, solves the same
  problem (members in id order, their goals as columns) and takes its own part. No reply is needed,
  so a robot's goal after l rounds depends only on the costs of robots within l hops.
- Groups never share a robot. Each round has fresh robot priorities (a hash of round and id that
  any robot computes). A robot's leader is the highest-priority robot of its closed neighbourhood; a
  robot that is its own leader leads, and greedily (in priority order) picks, among the robots that
  chose it, a clique containing itself, which it announces in its message. Choosing a leader needs
  only one's own neighbours; picking the clique needs the neighbours' neighbour lists, topology that
  robots know from their beacons (in the simulation: the adjacency of the time step), not costs.

A group only adopts its solution when it lowers the group's cost by more than float noise, so the
total cost never rises and a goal is never duplicated. Only goals the group holds are traded: with
more goals than robots, goals nobody holds stay unused. On a complete graph the one group is the
whole team and one round reaches the optimum.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from fleet.instances import Instances
from fleet.methods import Choice, Method
from fleet.methods._common import cross_costs, improves, pair_improvable, robot_priority, run_improvement

NO_PRIORITY = np.iinfo(np.uint64).max


def groups(adjacency: np.ndarray, round_index: int) -> np.ndarray:
    """The groups of one round: members[b, g, k] is True when robot k is in the group led by g.

    Groups are cliques of the graph and pairwise disjoint; robots in no group of size >= 2 sit out.
    """
    b, n, _ = adjacency.shape
    priority = robot_priority(round_index, n)
    bi = np.arange(b)
    leader = np.where(adjacency, priority[None, None, :], NO_PRIORITY).argmin(axis=2)  # [B, N]
    leads = leader == np.arange(n)[None, :]
    members = np.zeros((b, n, n), dtype=bool)
    members[:, np.arange(n), np.arange(n)] = leads
    # Candidates join their leader's clique in priority order when they hear every member so far.
    for k in np.argsort(priority, kind="stable"):
        g = leader[:, k]
        current = members[bi, g]  # [B, N]
        hears_all = ~(current & ~adjacency[:, k, :]).any(axis=1)
        join = leads[bi, g] & (g != k) & hears_all
        members[bi[join], g[join], k] = True
    return members


def improve_round(assignment: np.ndarray, costs: np.ndarray, adjacency: np.ndarray, round_index: int) -> np.ndarray:
    """One LH communication round on the given graph. assignment [B, N] (-1 none) -> new [B, N].

    Every group solves the assignment over the goals its members hold and adopts it if it is
    cheaper. The input is not modified. A robot holding no goal takes part with a zero-cost "no goal".
    """
    assignment = np.asarray(assignment, dtype=np.int64)
    members = groups(adjacency, round_index)
    cross = cross_costs(costs, assignment)  # cross[b, i, k]: i's cost for k's goal
    new = assignment.copy()
    sizes = members.sum(axis=2)
    for b, g in zip(*np.nonzero(sizes >= 2), strict=True):
        group = np.flatnonzero(members[b, g])  # increasing ids, as every member orders them
        sub = cross[b][np.ix_(group, group)]
        rows, cols = linear_sum_assignment(sub)
        if improves(np.trace(sub), sub[rows, cols].sum()):
            new[b, group[rows]] = assignment[b, group[cols]]
    return new


def maximal_cliques(adjacency: np.ndarray) -> list[list[int]]:
    """All maximal cliques of one graph ([N, N] bool), Bron-Kerbosch with pivoting on int bitsets."""
    n = adjacency.shape[0]
    nbrs = [sum(1 << int(k) for k in np.flatnonzero(adjacency[i]) if k != i) for i in range(n)]
    found: list[list[int]] = []

    def expand(clique: int, candidates: int, excluded: int) -> None:
        if not candidates and not excluded:
            found.append([i for i in range(n) if clique >> i & 1])
            return
        pivot_pool = candidates | excluded
        pivot = max((i for i in range(n) if pivot_pool >> i & 1), key=lambda i: (candidates & nbrs[i]).bit_count())
        rest = candidates & ~nbrs[pivot]
        while rest:
            v = (rest & -rest).bit_length() - 1
            expand(clique | 1 << v, candidates & nbrs[v], excluded & nbrs[v])
            candidates &= ~(1 << v)
            excluded |= 1 << v
            rest &= ~(1 << v)

    expand(0, (1 << n) - 1, 0)
    return found


def stable(assignment: np.ndarray, costs: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
    """LH's fixed point, per instance: no group LH could ever form can improve the assignment.

    Every clique can be a group (for some priorities), and a clique that can improve makes its
    maximal clique improvable, so it suffices to check the maximal cliques. Evaluation only.
    """
    cross = cross_costs(costs, assignment)
    # A pair is a clique: where swapping two neighbours helps, there is no need to enumerate cliques.
    result = ~pair_improvable(assignment, costs, adjacency)
    for b in np.flatnonzero(result):
        for clique in maximal_cliques(adjacency[b]):
            if len(clique) < 2:
                continue
            sub = cross[b][np.ix_(clique, clique)]
            rows, cols = linear_sum_assignment(sub)
            if improves(np.trace(sub), sub[rows, cols].sum()):
                result[b] = False
                break
    return result


class LocalHungarianMethod(Method):
    """Random one-to-one start, then one exact assignment per clique group and round."""

    name = "lh"

    def choose(self, inst: Instances, rounds: int, rng: np.random.Generator) -> Choice:
        assignment, rounds_used, converged = run_improvement(
            inst.costs, inst.adjacency, rounds, rng, improve_round, stable)
        return Choice(assignment, rounds_used, converged)
