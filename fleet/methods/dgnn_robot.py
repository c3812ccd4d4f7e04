"""DGNN-GA as a RobotMethod (numpy, no torch): the model's L rounds, then the robot's best goal."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from fleet.methods.per_robot import HOLD_COST, Field, Message, MessageError, RobotContext, RobotMethod
from fleet.robot import RobotDGNN, RoundMessage, Weights


class DGNNRobot(RobotMethod):
    """One robot's DGNN-GA: each exchange sends H_edges of its kept goals (eq. 7) and their log-costs."""

    name = "dgnn"
    fields = {"goals": Field("<i4", ("K",)), "emb": Field("<f4", ("K", "F")), "lc": Field("<f4", ("K",))}
    early_message = True  # exchange 0 reads only the robot's own costs: it rides on the join

    def __init__(self, ctx: RobotContext, costs: np.ndarray, weights: Weights):
        super().__init__(ctx, costs)
        if weights.config.rounds != ctx.rounds:
            raise ValueError(f"the model is for L = {weights.config.rounds} rounds, the mission has {ctx.rounds}")
        self.model = RobotDGNN(weights, self.costs)

    @classmethod
    def early_message_ignores_holds(cls, costs: np.ndarray, weights: Weights | None = None, **options) -> bool:
        # Exchange 0 reads only the costs of the K goals kept (the cheapest, ties to the lower index):
        # no hold is among them when K goals cost at most HOLD_COST (a goal beats a hold it ties).
        k = (weights or Weights.load()).config.edges_per_robot
        return int((np.asarray(costs, dtype=np.float64) <= HOLD_COST).sum()) >= k

    def message(self) -> Message:
        out = self.model.message()
        return {"goals": out.goals, "emb": out.embedding, "lc": out.log_costs}

    def check(self, msg: Message) -> None:
        cfg = self.model.cfg
        k = msg["goals"].shape[0]
        if k < 1 or k > min(cfg.edges_per_robot, self.ctx.goals):
            raise MessageError("shape", f"{k} kept goals, at most {min(cfg.edges_per_robot, self.ctx.goals)}")
        if msg["emb"].shape != (k, cfg.features) or msg["lc"].shape != (k,):
            raise MessageError("shape", f"embedding {msg['emb'].shape}, the model has K x F = {k} x {cfg.features}")
        goals = msg["goals"]
        if goals.min() < 0 or goals.max() >= self.ctx.goals or len(set(goals.tolist())) != k:
            raise MessageError("range", "kept goal indices must be distinct goals of this goal set")
        if not np.isfinite(msg["emb"]).all() or not np.isfinite(msg["lc"]).all():
            raise MessageError("not_finite", "embedding or log-costs not finite")

    def update(self, received: Mapping[int, Message]) -> bool:
        self.model.step([RoundMessage(m["goals"], m["emb"], m["lc"]) for _, m in sorted(received.items())])
        return True

    def decision(self) -> int:
        return self.model.choice()

    def scores(self) -> np.ndarray:
        return self.model.scores()
