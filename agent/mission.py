"""Pure helpers of one mission, shared by the agent and the tests: costs, the communication graph
among the robots that joined, and when conflict resolution may stop.

Every agent computes the graph from the same data (the joins of the mission), so they all agree on
who is whose neighbour without a central step.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Mapping

import numpy as np

from agent.config import Neighbours


def sq_distances(position, goal_positions: np.ndarray) -> np.ndarray:
    """The robot's costs: horizontal (ENU x, y) squared distance to every goal, the planar costs the
    model was trained on. Altitude is flown, not priced: goals are at flight altitude and drones
    stand on the ground, and a z term would add the same ~altitude² to every cost."""
    p = np.asarray(position, dtype=np.float64).reshape(-1)
    d = np.asarray(goal_positions, dtype=np.float64)[:, :2] - p[None, :2]
    return (d ** 2).sum(-1)


def neighbour_graph(participants: Iterable[str], positions: Mapping[str, object],
                    neighbours: Neighbours) -> dict[str, set[str]]:
    """Who hears whom among the participants: everyone, a disk graph over the joined positions
    (distance <= range, as fleet.instances.disk_graph), or the configured links."""
    ids = list(participants)
    graph: dict[str, set[str]] = {r: set() for r in ids}
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            if neighbours.mode == "all":
                linked = True
            elif neighbours.mode == "range":
                pa = np.asarray(positions[a], dtype=np.float64)
                pb = np.asarray(positions[b], dtype=np.float64)
                linked = bool(np.linalg.norm(pa - pb) <= neighbours.range)
            else:
                linked = b in neighbours.links.get(a, ())
            if linked:
                graph[a].add(b)
                graph[b].add(a)
    return graph


def diameter(graph: Mapping[str, set[str]]) -> int:
    """Largest hop distance between two robots that can reach each other (0 without links)."""
    best = 0
    for start in graph:
        seen = {start: 0}
        todo = deque([start])
        while todo:
            a = todo.popleft()
            for b in graph[a]:
                if b not in seen:
                    seen[b] = seen[a] + 1
                    todo.append(b)
        best = max(best, max(seen.values()))
    return best


def resolution_done(rnd: int, hops: int, last_change: int) -> bool:
    """May a robot stop after resolution round `rnd`?

    A change of a robot d hops away in round t reaches us in round t + d (each claim carries the
    latest change its sender knows of). After round `rnd` we therefore know every change of rounds
    <= rnd - hops anywhere in our part of the graph. If none happened in round rnd - hops, that
    round changed nothing anywhere, so every later round is the same fixed point: the batched
    `fleet.resolve.resolve`, which stops at the first round without a change, ends there too.
    """
    return rnd - hops >= 0 and last_change < rnd - hops


def clique_settled(own_goal: int, claims: Mapping[int, tuple[int, float]]) -> bool:
    """When every robot hears its whole part of the graph (diameter <= 1), the round's claims are
    all it takes: if they are distinct goals, nobody loses one, nobody changes in this round, and
    that is the fixed point `fleet.resolve.resolve` stops at. Saves the confirming round."""
    goals = [own_goal] + [g for g, _ in claims.values()]
    return min(goals) >= 0 and len(set(goals)) == len(goals)
