"""DGNN-GA as a RobotMethod (numpy, no torch): the model's L rounds, then the robot's decision.

The decision (`decode`):
- "match" (default): one more exchange, the decode exchange, in which every robot sends its kept
  goals and their decoder logits (K x 8 B); each robot then takes its goal in the assignment over
  itself and the neighbours it heard that maximises the summed logits (`fleet.robot.match_decision`).
  Two neighbours that both score one goal highest no longer both take it: the one for whom the rest
  of its row is worse keeps it, as the logits say.
- "argmax": the paper's decision after the L rounds, each robot its highest-scoring goal.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from fleet.methods.per_robot import HOLD_COST, Field, Message, MessageError, RobotContext, RobotMethod
from fleet.robot import RobotDGNN, RoundMessage, Weights, match_decision

DECODES = ("match", "argmax")


def check_decode(decode: str) -> str:
    if decode not in DECODES:
        raise ValueError(f"decode must be one of {', '.join(DECODES)}, got {decode!r}")
    return decode


class DGNNRobot(RobotMethod):
    """One robot's DGNN-GA: each exchange sends H_edges of its kept goals (eq. 7) and their log-costs;
    with the "match" decode, a last exchange sends the kept goals' decoder logits (`score`)."""

    name = "dgnn"
    # `score` is empty in the model's rounds; in the decode exchange `emb` and `lc` are.
    fields = {"goals": Field("<i4", ("K",)), "emb": Field("<f4", ("K", "F")), "lc": Field("<f4", ("K",)),
              "score": Field("<f4", ("K",))}
    early_message = True  # exchange 0 reads only the robot's own costs: it rides on the join

    def __init__(self, ctx: RobotContext, costs: np.ndarray, weights: Weights, decode: str = "match"):
        super().__init__(ctx, costs)
        if weights.config.rounds != ctx.rounds:
            raise ValueError(f"the model is for L = {weights.config.rounds} rounds, the mission has {ctx.rounds}")
        self.decode = check_decode(decode)
        self.model = RobotDGNN(weights, self.costs)
        self._matched: int | None = None

    @property
    def budget(self) -> int:
        return self.ctx.rounds + (self.decode == "match")

    @classmethod
    def early_message_ignores_holds(cls, costs: np.ndarray, weights: Weights | None = None, **options) -> bool:
        # Exchange 0 reads only the costs of the K goals kept (the cheapest, ties to the lower index):
        # no hold is among them when K goals cost at most HOLD_COST (a goal beats a hold it ties).
        k = (weights or Weights.load()).config.edges_per_robot
        return int((np.asarray(costs, dtype=np.float64) <= HOLD_COST).sum()) >= k

    def _logits(self) -> np.ndarray:
        # As sent (float32), so that this robot weighs its own row as its neighbours do.
        return self.model.logits().astype(np.float32)

    def message(self) -> Message:
        if self.model.done:  # the decode exchange
            return {"goals": self.model.kept.astype(np.int32),
                    "emb": np.zeros((0, self.model.cfg.features), np.float32),
                    "lc": np.zeros(0, np.float32), "score": self._logits()}
        out = self.model.message()
        return {"goals": out.goals, "emb": out.embedding, "lc": out.log_costs, "score": np.zeros(0, np.float32)}

    def check(self, msg: Message) -> None:
        cfg = self.model.cfg
        k = msg["goals"].shape[0]
        if k < 1 or k > min(cfg.edges_per_robot, self.ctx.goals):
            raise MessageError("shape", f"{k} kept goals, at most {min(cfg.edges_per_robot, self.ctx.goals)}")
        score = msg.get("score", np.zeros(0, np.float32))
        if self.model.done:
            if score.shape != (k,) or msg["emb"].size or msg["lc"].size:
                raise MessageError("shape", f"a decode message carries {k} scores and no embedding")
        elif msg["emb"].shape != (k, cfg.features) or msg["lc"].shape != (k,) or score.size:
            raise MessageError("shape", f"embedding {msg['emb'].shape}, the model has K x F = {k} x {cfg.features}")
        goals = msg["goals"]
        if goals.min() < 0 or goals.max() >= self.ctx.goals or len(set(goals.tolist())) != k:
            raise MessageError("range", "kept goal indices must be distinct goals of this goal set")
        if not (np.isfinite(msg["emb"]).all() and np.isfinite(msg["lc"]).all() and np.isfinite(score).all()):
            raise MessageError("not_finite", "embedding, log-costs or scores not finite")

    def update(self, received: Mapping[int, Message]) -> bool:
        if self.model.done:
            heard = sorted(received.items())
            self._matched = match_decision(
                self.ctx.robot, [self.ctx.robot] + [k for k, _ in heard],
                [self.model.kept] + [m["goals"] for _, m in heard], [self._logits()] + [m["score"] for _, m in heard])
            return True
        self.model.step([RoundMessage(m["goals"], m["emb"], m["lc"]) for _, m in sorted(received.items())])
        return True

    def decision(self) -> int:
        return self._matched if self._matched is not None else self.model.choice()

    def scores(self) -> np.ndarray:
        return self.model.scores()
