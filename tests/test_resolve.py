"""The greedy conflict resolution: hand-made cases, locality, and the per-robot twin."""

from __future__ import annotations

import numpy as np

from fleet.instances import generate
from fleet.resolve import RobotResolver, count_conflicts, resolve


def test_further_robot_moves_to_its_next_cheapest_goal():
    costs = np.array([[[1.0, 5.0, 9.0], [2.0, 3.0, 9.0], [9.0, 9.0, 1.0]]])
    full = np.ones((1, 3, 3), dtype=bool)
    res = resolve(np.array([[0, 0, 2]]), costs, full)
    assert res.assignment.tolist() == [[0, 1, 2]]
    assert res.conflicts.tolist() == [0]
    assert res.rounds.tolist() == [1]


def test_tie_goes_to_the_lower_id():
    costs = np.array([[[1.0, 2.0], [1.0, 3.0]]])
    res = resolve(np.array([[0, 0]]), costs, np.ones((1, 2, 2), dtype=bool))
    assert res.assignment.tolist() == [[0, 1]]


def test_robots_that_cannot_hear_each_other_keep_their_conflict_and_it_is_reported():
    costs = np.array([[[1.0, 2.0], [1.5, 3.0]]])
    res = resolve(np.array([[0, 0]]), costs, np.eye(2, dtype=bool)[None])
    assert res.assignment.tolist() == [[0, 0]]
    assert res.conflicts.tolist() == [2]


def test_chain_of_displacements_settles():
    # Robot 2 displaces robot 1 from goal 1, robot 1 then takes goal 2.
    costs = np.array([[[1.0, 2.0, 5.0], [9.0, 2.0, 3.0], [9.0, 1.0, 9.0]]])
    full = np.ones((1, 3, 3), dtype=bool)
    res = resolve(np.array([[0, 1, 1]]), costs, full)
    assert res.assignment.tolist() == [[0, 2, 1]]
    assert count_conflicts(res.assignment).tolist() == [0]


def test_connected_resolution_is_conflict_free():
    inst, _ = generate(50, 10, density=1.0, seed=1)
    res = resolve(np.zeros((50, 10), dtype=np.int64), inst.costs, inst.adjacency)
    assert (res.conflicts == 0).all()
    assert all(len(set(a)) == 10 for a in res.assignment.tolist())


def test_per_robot_resolver_equals_batched():
    inst, _ = generate(20, 8, density=(0.2, 0.8), seed=2)
    rng = np.random.default_rng(0)
    start = rng.integers(0, 8, size=(20, 8))
    batched = resolve(start, inst.costs, inst.adjacency).assignment
    for b in range(20):
        robots = [RobotResolver(i, inst.costs[b, i], start[b, i]) for i in range(8)]
        for _ in range(8):
            claims = [r.claim() for r in robots]
            for i, r in enumerate(robots):
                r.step({k: claims[k] for k in range(8) if k != i and inst.adjacency[b, i, k]})
        assert [r.choice for r in robots] == batched[b].tolist()
