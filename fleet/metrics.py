"""Metrics of the paper: binary F1 on assignment edges and the optimality gap E % (eq. 16).

Fewer goals than robots: a robot that holds has goal -1. F1 counts assignment edges, so a robot
that holds where the optimum (`fleet.instances.hungarian`, rectangular) also leaves it holding
adds no error, and one that holds where it should serve (or serves where it should hold) is a
missed (or a wrong) edge. E % compares the cost of the goals served with the rectangular optimum,
after every goal left unserved has been taken on the way (so leaving a goal out never looks cheap).
"""

from __future__ import annotations

import numpy as np

from fleet.resolve import resolve


def f1_score(predicted: np.ndarray, label: np.ndarray) -> float:
    """Binary F1 over all assignment edges (micro over the whole set); 1.0 when both are empty."""
    predicted = np.asarray(predicted, dtype=bool)
    label = np.asarray(label, dtype=bool)
    tp = np.logical_and(predicted, label).sum()
    fp = np.logical_and(predicted, ~label).sum()
    fn = np.logical_and(~predicted, label).sum()
    denom = 2 * tp + fp + fn
    return 1.0 if denom == 0 else float(2 * tp / denom)


def assignment_cost(costs: np.ndarray, assignment: np.ndarray) -> np.ndarray:
    """Sum of the chosen edges per instance; a robot that holds (-1) costs nothing. A goal no robot
    serves costs nothing either: complete the assignment first (`complete_on_the_way`)."""
    assignment = np.asarray(assignment)
    b, n = assignment.shape
    held = costs[np.arange(b)[:, None], np.arange(n)[None, :], np.maximum(assignment, 0)]
    return np.where(assignment >= 0, held, 0.0).sum(axis=1)


def complete_on_the_way(assignment: np.ndarray, costs: np.ndarray) -> np.ndarray:
    """Settle the conflicts that survived decentralized resolution the way robots meet them on the
    way: the same greedy rule, as if every robot eventually hears every other. A robot without a
    goal takes one nobody serves, so min(N, M) goals are served in the end (M < N: N - M hold).

    This is the static stand-in for the motion simulation (which measures the paths driven). It
    never counts a goal twice, so E % stays non-negative.
    """
    full = np.ones((costs.shape[0], costs.shape[1], costs.shape[1]), dtype=bool)
    return resolve(assignment, costs, full, max_rounds=2 * costs.shape[1] + 2).assignment


def gap_percent(costs: np.ndarray, assignment: np.ndarray, optimal: np.ndarray) -> np.ndarray:
    """E % of eq. (16) per instance, after conflicts left over are completed on the way; `optimal`
    [B, N] may leave robots holding (-1), as the rectangular optimum of M < N goals does."""
    done = complete_on_the_way(assignment, costs)
    got = assignment_cost(costs, done)
    best = assignment_cost(costs, optimal)
    return 100.0 * (got - best) / np.maximum(best, 1e-12)
