"""The two reference points: the centralized optimum and the random lower bound."""

from __future__ import annotations

import numpy as np

from fleet.instances import Instances, hungarian
from fleet.methods import Choice, Method


class HungarianMethod(Method):
    """The centralized optimum (scipy's linear_sum_assignment); ignores the communication graph."""

    name = "hungarian"
    decentralized = False

    def choose(self, inst: Instances, rounds: int, rng: np.random.Generator) -> Choice:
        b = inst.batch
        return Choice(hungarian(inst.costs), np.zeros(b, dtype=np.int64), np.ones(b, dtype=bool))


class RandomMethod(Method):
    """Each robot picks a goal at random, then the shared greedy resolution: the paper's lower bound."""

    name = "random"

    def choose(self, inst: Instances, rounds: int, rng: np.random.Generator) -> Choice:
        b, n, m = inst.costs.shape
        pick = rng.integers(0, m, size=(b, n))
        return Choice(pick, np.zeros(b, dtype=np.int64), np.zeros(b, dtype=bool))
