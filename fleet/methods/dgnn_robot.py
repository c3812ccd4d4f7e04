"""DGNN-GA as a RobotMethod (numpy, no torch): the model's L rounds, then the robot's decision.

The decision (`decode`):
- "match" (default): `decode_hops` more exchanges, the decode exchanges, in which every robot sends
  its kept goals and their decoder logits and relays the rows it heard (`fleet.match_decode`); each
  robot then takes its goal in the assignment over the robots within `decode_hops` hops that
  maximises the summed logits. Two neighbours that both score one goal highest no longer both take
  it: the one for whom the rest of its row is worse keeps it, as the logits say.
- "argmax": the paper's decision after the L rounds, each robot its highest-scoring goal.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from fleet.match_decode import MatchDecode, decode_room
from fleet.methods._common import INDEX_LIMIT, check_budget, message_bytes
from fleet.methods.per_robot import HOLD_COST, Field, Message, MessageError, RobotContext, RobotMethod
from fleet.robot import RobotDGNN, RoundMessage, Weights

DECODES = ("match", "argmax")
DEFAULT_DECODE_HOPS = 3
MAX_DECODE_HOPS = 8


def check_decode(decode: str, hops: int = DEFAULT_DECODE_HOPS) -> tuple[str, int]:
    if decode not in DECODES:
        raise ValueError(f"decode must be one of {', '.join(DECODES)}, got {decode!r}")
    if isinstance(hops, bool) or not isinstance(hops, int | np.integer) or not 1 <= hops <= MAX_DECODE_HOPS:
        raise ValueError(f"decode_hops must be a whole number from 1 to {MAX_DECODE_HOPS}, got {hops!r}")
    return decode, int(hops)


def capped_decode(decode: str, hops: int, rounds: int, exchanges_max: int | None) -> tuple[str, int]:
    """The decode a cap on the mission's exchanges leaves room for: the match over as many of `hops`
    hops as fit after the L rounds, the argmax (no exchange) when none does."""
    if decode != "match" or exchanges_max is None:
        return decode, hops
    room = exchanges_max - rounds
    return ("match", min(hops, room)) if room >= 1 else ("argmax", hops)


def round_message(goals: np.ndarray, emb: np.ndarray, lc: np.ndarray) -> Message:
    """A message of the model's rounds (the decode's fields empty)."""
    return {"goals": goals, "emb": emb, "lc": lc, "score": np.zeros(0, np.float32),
            "relay": np.zeros((0, 1), np.uint16), "relay_score": np.zeros((0, 0), np.float32)}


def round_message_bytes(kept: int, features: int) -> int:
    """Bytes of a message of the model's rounds on the wire (fixed by K and F, whatever N and M)."""
    return message_bytes(round_message(np.zeros(kept, np.int32), np.zeros((kept, features), np.float32),
                                       np.zeros(kept, np.float32)))


def check_round_budget(msg_bytes: int | None, kept: int, features: int) -> None:
    """A budget below the model's round message is refused."""
    if msg_bytes is None:
        return
    need = round_message_bytes(kept, features)
    if msg_bytes < need:
        raise ValueError(f"dgnn's round message is {need} B (K x F = {kept} x {features}): msg_bytes must be "
                         f">= {need}, got {msg_bytes}")


class DGNNRobot(RobotMethod):
    """One robot's DGNN-GA: each exchange sends H_edges of its kept goals (eq. 7) and their log-costs;
    with the "match" decode, `decode_hops` last exchanges send the kept goals' decoder logits
    (`score`) and relay rows heard (`relay`: robot id then goals, <u2 [R, T + 1]; `relay_score` [R, T])."""

    name = "dgnn"
    # `score` and the relays are empty in the model's rounds; in the decode exchanges `emb` and `lc` are.
    fields = {"goals": Field("<i4", ("K",)), "emb": Field("<f4", ("K", "F")), "lc": Field("<f4", ("K",)),
              "score": Field("<f4", ("K",)), "relay": Field("<u2", ("N", "T1")),
              "relay_score": Field("<f4", ("N", "K"))}
    early_message = True  # exchange 0 reads only the robot's own costs: it rides on the join

    def __init__(self, ctx: RobotContext, costs: np.ndarray, weights: Weights, decode: str = "match",
                 decode_hops: int = DEFAULT_DECODE_HOPS):
        super().__init__(ctx, costs)
        if weights.config.rounds != ctx.rounds:
            raise ValueError(f"the model is for L = {weights.config.rounds} rounds, the mission has {ctx.rounds}")
        self.decode, self.decode_hops = capped_decode(*check_decode(decode, decode_hops), ctx.rounds,
                                                      ctx.exchanges_max)
        if self.decode == "match" and max(ctx.robots, ctx.goals) >= INDEX_LIMIT:
            raise ValueError(f"dgnn's decode relays index robots and goals with 16 bits: N and M must be "
                             f"< {INDEX_LIMIT}")
        self.model = RobotDGNN(weights, self.costs)
        check_round_budget(check_budget(ctx.msg_bytes), self.model.kept.size, self.model.cfg.features)
        self._decoder: MatchDecode | None = None
        self._sent_logits: np.ndarray | None = None
        self._matched: int | None = None

    @property
    def budget(self) -> int:
        return self.ctx.rounds + (self.decode_hops if self.decode == "match" else 0)

    @classmethod
    def early_message_ignores_holds(cls, costs: np.ndarray, weights: Weights | None = None, **options) -> bool:
        # Exchange 0 reads only the costs of the K goals kept (the cheapest, ties to the lower index):
        # no hold is among them when K goals cost at most HOLD_COST (a goal beats a hold it ties).
        k = (weights or Weights.load()).config.edges_per_robot
        return int((np.asarray(costs, dtype=np.float64) <= HOLD_COST).sum()) >= k

    def _logits(self) -> np.ndarray:
        # As sent (float32), so that this robot weighs its own row as its neighbours do.
        return self.model.logits().astype(np.float32)

    def _decode_state(self) -> MatchDecode:
        if self._decoder is None:
            self._sent_logits = self._logits()  # the decoder once; every decode exchange sends these
            room = decode_room(self.ctx.msg_bytes, self.model.kept.size)
            self._decoder = MatchDecode(self.ctx.robot, self.model.kept, self._sent_logits, room)
        return self._decoder

    def message(self) -> Message:
        if self.model.done:  # a decode exchange
            ids, goals, logits = self._decode_state().relay()
            return {"goals": self.model.kept.astype(np.int32),
                    "emb": np.zeros((0, self.model.cfg.features), np.float32),
                    "lc": np.zeros(0, np.float32), "score": self._sent_logits,
                    "relay": np.concatenate([ids[:, None], goals], 1).astype(np.uint16), "relay_score": logits}
        out = self.model.message()
        return round_message(out.goals, out.embedding, out.log_costs)

    def check(self, msg: Message) -> None:
        cfg = self.model.cfg
        k = msg["goals"].shape[0]
        if k < 1 or k > min(cfg.edges_per_robot, self.ctx.goals):
            raise MessageError("shape", f"{k} kept goals, at most {min(cfg.edges_per_robot, self.ctx.goals)}")
        score = msg.get("score", np.zeros(0, np.float32))
        relay = msg.get("relay", np.zeros((0, 1), np.uint16))
        relay_score = msg.get("relay_score", np.zeros((0, 0), np.float32))
        if self.model.done:
            if score.shape != (k,) or msg["emb"].size or msg["lc"].size:
                raise MessageError("shape", f"a decode message carries {k} scores and no embedding")
        elif msg["emb"].shape != (k, cfg.features) or msg["lc"].shape != (k,) or score.size or relay.shape[0]:
            raise MessageError("shape", f"embedding {msg['emb'].shape}, the model has K x F = {k} x {cfg.features}")
        goals = msg["goals"]
        if goals.min() < 0 or goals.max() >= self.ctx.goals or len(set(goals.tolist())) != k:
            raise MessageError("range", "kept goal indices must be distinct goals of this goal set")
        if not (np.isfinite(msg["emb"]).all() and np.isfinite(msg["lc"]).all() and np.isfinite(score).all()
                and np.isfinite(relay_score).all()):
            raise MessageError("not_finite", "embedding, log-costs or scores not finite")
        if relay.shape[0]:
            t = relay.shape[1] - 1
            if relay_score.shape != (relay.shape[0], t) or not 1 <= t <= k:
                raise MessageError("shape", f"relayed rows {relay.shape} with scores {relay_score.shape}")
            ids, rgoals = relay[:, 0], relay[:, 1:]
            if ids.max() >= self.ctx.robots or len(set(ids.tolist())) != ids.size:
                raise MessageError("range", "relayed rows must be distinct robots of this mission")
            ordered = np.sort(rgoals, axis=1)
            if rgoals.max() >= self.ctx.goals or (ordered[:, 1:] == ordered[:, :-1]).any():
                raise MessageError("range", "a relayed row's goals must be distinct goals of this goal set")
        elif relay_score.size:
            raise MessageError("shape", "relayed scores without relayed rows")

    def update(self, received: Mapping[int, Message]) -> bool:
        if self.model.done:
            decoder = self._decode_state()
            decoder.receive([(k, m["goals"], m["score"], m["relay"][:, 0], m["relay"][:, 1:], m["relay_score"])
                             for k, m in sorted(received.items())])
            if self.exchange + 1 == self.budget:  # the last decode exchange (step counts it after this)
                self._matched = decoder.decision()
            return True
        self.model.step([RoundMessage(m["goals"], m["emb"], m["lc"]) for _, m in sorted(received.items())])
        return True

    def decision(self) -> int:
        return self._matched if self._matched is not None else self.model.choice()

    def scores(self) -> np.ndarray:
        return self.model.scores()
