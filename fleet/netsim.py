"""The mission protocol of N robots on one simulated network with a virtual clock: no sockets, no
threads, no waiting. Every message goes through the real wire encoding; every publication reaches
every other robot (as on Zenoh) after a latency, unless it is lost. What tests/test_mission.py
drives to hold the protocol equal to the robots run apart, and bench/bench_loss.py to measure
what message loss costs.

    net = SimulatedNetwork(inst, 0, plan, loss=0.1, seed=3).run()
    net.assignment(), net.now, net.protocols[robot].timeouts
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable, Mapping

import numpy as np

from fleet import wire
from fleet.mission import Decided, MissionProtocol, Note, Plan, Resend

LATENCY = 0.001  # s, one publication to one receiver


def instance_plan(inst, b: int, method: str, rounds: int, *, options: Mapping | None = None,
                  round_timeout: float = 1.0, barrier_timeout: float = 2.0, **fields) -> Plan:
    """A Plan for robots r0..rN-1 whose links are instance b's adjacency."""
    n = inst.costs.shape[1]
    ids = tuple(f"r{i}" for i in range(n))
    index = {r: i for i, r in enumerate(ids)}
    adjacency = inst.adjacency[b]
    return Plan(ids, method, rounds, lambda a, c, pa, pc: bool(adjacency[index[a], index[c]]), barrier_timeout,
                round_timeout, dict(options or {}), **fields)


class SimulatedNetwork:
    """The robots of instance b, one MissionProtocol each, on one network.

    `loss`: the share of (publication, receiver) deliveries lost at random (`seed`); `lose(msg,
    receiver)`: lost when it says so; `duplicate`: everything delivered twice; `shuffle_seed`:
    random latencies up to twice LATENCY (reordering); `dies`: robot -> (phase, exchange), it dies
    right after publishing that, and its ready token goes 10 latencies later; `never_joins`: robots
    that never start."""

    def __init__(self, inst, b: int, plan: Plan, *, loss: float = 0.0, seed: int = 0,
                 lose: Callable | None = None, duplicate: bool = False, shuffle_seed: int | None = None,
                 dies: Mapping | None = None, never_joins=(), mission: str = "m1", priorities=None,
                 keeps: Mapping | None = None, currents: Mapping | None = None):
        m = inst.costs.shape[2]
        self.plan = plan
        self.ids = list(plan.fleet_ids)
        self.goals = wire.GoalSet("t", mission, 1.0, tuple(f"g{j}" for j in range(m)),
                                  np.c_[inst.goal_pos[b], np.full(m, 5.0)],
                                  None if priorities is None else np.asarray(priorities, dtype=np.int64))
        self.keeps = dict(keeps or {})  # robot -> the goal id it is at and keeps
        self.currents = dict(currents or {})  # robot -> the goal id it flies to
        self.positions = {r: (*inst.robot_pos[b, i], 0.0) for i, r in enumerate(self.ids)}
        self.now = 0.0
        self.protocols = {r: MissionProtocol(r, self.goals, plan, self.ids, self.now) for r in self.ids}
        self.queue: list = []
        self.seq = itertools.count()
        self.loss, self.loss_rng = loss, np.random.default_rng(seed)
        self.lose, self.duplicate = lose, duplicate
        self.rng = None if shuffle_seed is None else np.random.default_rng(shuffle_seed)
        self.dies = dict(dies or {})
        self.dead: set[str] = set()
        self.never_joins = set(never_joins)
        self.notes: list[Note] = []
        self.decided: dict[str, wire.Done] = {}
        self.published = 0  # deliveries attempted (publication x receiver)
        self.lost = 0

    def publish(self, sender: str, msg, to=None) -> None:
        """To everyone but the sender, or to the robots `to` only."""
        if sender in self.dead:
            return
        payload = wire.encode(msg)
        for r in self.ids if to is None else to:
            if r == sender or r in self.dead:
                continue
            self.published += 1
            if (self.lose and self.lose(msg, r)) or (self.loss and self.loss_rng.random() < self.loss):
                self.lost += 1
                continue
            for _ in range(2 if self.duplicate else 1):
                delay = LATENCY * (1 + (self.rng.random() if self.rng is not None else 0))
                heapq.heappush(self.queue, (self.now + delay, next(self.seq), r, wire.message_key(msg), payload))
        if isinstance(msg, wire.Exchange) and self.dies.get(sender) == (msg.phase, msg.round):
            self.dead.add(sender)
            for r in self.ids:  # its ready token goes, after its last messages (as a crash's lease ends)
                if r != sender:
                    heapq.heappush(self.queue, (self.now + 10 * LATENCY, next(self.seq), r, "left", sender))

    def handle(self, robot: str, out: list) -> None:
        for item in out:
            if isinstance(item, Note):
                self.notes.append(item)
            elif isinstance(item, Decided):
                self.decided[robot] = item.done
            elif isinstance(item, Resend):
                self.publish(robot, item.msg, item.to if isinstance(item.msg, wire.Exchange) else None)
            else:
                self.publish(robot, item)

    def run(self, limit: float = 120.0) -> SimulatedNetwork:
        """Until every live robot has decided and nothing is in flight; AssertionError past `limit` s."""
        for r, p in self.protocols.items():
            if r not in self.never_joins:
                self.handle(r, p.start(self.positions[r], self.now, self.keeps.get(r), self.currents.get(r)))
        live = [r for r in self.ids if r not in self.never_joins]
        while self.now < limit:
            while self.queue and self.queue[0][0] <= self.now:
                _, _, r, key, payload = heapq.heappop(self.queue)
                if r in self.dead or r in self.never_joins:
                    continue
                if key == "left":
                    self.protocols[r].left(payload)
                else:
                    self.protocols[r].receive(wire.decode(key, payload), self.now)
            for r in live:
                p = self.protocols[r]
                if r not in self.dead:  # a robot that has decided still answers for its join (as agents do)
                    self.handle(r, p.poll(self.now) if p.result is None else p.answers(self.now))
            if all(self.protocols[r].result is not None or r in self.dead for r in live) and not self.queue:
                return self
            deadlines = [p.deadline() for r, p in self.protocols.items() if r in live and r not in self.dead]
            upcoming = [t for t in deadlines if t is not None] + ([self.queue[0][0]] if self.queue else [])
            self.now = max(self.now, min(upcoming, default=self.now))
        raise AssertionError("the mission did not end")

    def assignment(self) -> np.ndarray:
        """Each robot's decided goal; -2 for a robot that decided nothing."""
        return np.array([self.decided[r].goal if r in self.decided else -2 for r in self.ids])
