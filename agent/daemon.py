"""The agent daemon: one per drone. It takes part in every mission the ground station starts.

The mission itself is fleet.mission.MissionProtocol, a pure state machine: this file is the I/O
around it. One thread (the agent thread) runs the missions:

    goal set -> protocol.start -> publish; wait until protocol.can_advance() or its deadline;
    protocol.poll -> publish ... -> Decided -> autopilot

and, while flying, conflicts left over (robots that could not hear each other) are settled on the
state ticks with the robots that come into range (`_settle_in_flight`, the RobotResolver rule).
The method is the fleet config's `method` (any of fleet.methods.ROBOT_REGISTRY).

A newer goal set aborts the running mission wherever it is (`Superseded`), and messages of
missions that are not the current one are dropped (or kept briefly for a goal set not yet here).
Every message is validated by fleet.wire first, then by the protocol against the method's message
schema; an invalid one is dropped and counted by reason.

Threads: the Zenoh callbacks decode what arrives and hand mission messages to the protocol under
`_wake`'s lock (filing only), and wake the agent thread only when the protocol can advance (a
wake-up per message cost a quarter of a bare round's CPU on two cores). Goal sets, commands and
query replies are queued for the agent thread. Callbacks never call Zenoh; the agent thread never
calls Zenoh while holding the lock.

No torch here: DGNN-GA runs through fleet.robot in numpy.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import random
import signal
import threading
import time

import numpy as np

from agent import signing
from agent.config import FleetConfig, coordinates_error
from agent.rejoin import RejoinGate
from fleet import wire
from fleet.methods.per_robot import unpad
from fleet.mission import PHASES, Decided, MissionProtocol, Note, Plan, Resend
from fleet.resolve import RobotResolver

log = logging.getLogger("fleet.agent")

MAX_EARLY = 4096  # messages kept for missions whose goal set has not arrived yet
# s: a mission we hear of but never got the goal set of is sat out after this (50 agents on two
# cores deliver one goal set over several hundred ms: a shorter grace sat robots out of missions
# whose goal set was merely late).
SIT_OUT_GRACE = 1.0


# A robot addresses its exchanges to each neighbour (one put each) when it has fewer than this share
# of the other participants as neighbours, and broadcasts them otherwise (one put). A put reaches
# every robot that subscribes, and a message costs its receiver ~100 µs of CPU even when dropped
# unread, against ~40 µs for one more put: addressing pays below about 70 % (bench_runtime).
ADDRESS_SHARE = 0.7


def addressed(neighbours: int, participants: int) -> bool:
    return neighbours < ADDRESS_SHARE * (participants - 1)


# s between a flying robot's claims in flight. Every agent hears every flying robot's claim, so
# at 50 drones the state rate (4 Hz) would make this the fleet's largest traffic (~10k messages/s);
# robots that meet in flight close a few metres per second, so 1 Hz settles them in time.
FLIGHT_PERIOD = 1.0
MAIL_WAKE = 64  # unread mission messages that wake the agent thread whatever it waits for
MAX_MAIL = 4096  # beyond this, mission messages are dropped unread (a flood)


# s a robot waits per rank (its place among the ready robots, fleet order) before it proposes a
# re-plan itself: the first ready robot proposes after `reassign.delay`, the next only if no
# proposal came from it by then (it may have been lost too), and so on; from RANK_MAX on they all
# wait the same (a fleet of 50 must not wait 15 s), and the newest proposal wins.
RANK_DELAY = 0.3
RANK_MAX = 4


class Superseded(Exception):
    """A newer goal set arrived: the running mission stops where it is."""


class Stopped(Exception):
    """The daemon was asked to stop (SIGTERM, SIGINT)."""


class Counters:
    def __init__(self):
        self.invalid: collections.Counter = collections.Counter()
        self.dropped: collections.Counter = collections.Counter()  # valid but not for us now
        self.timeouts = 0  # neighbour messages that did not arrive before a round's deadline
        self.received: collections.Counter = collections.Counter()  # mission messages delivered here, by kind
        self.missions = 0
        self.settled_in_flight = 0  # goals given up to a robot met on the way
        self._logged: collections.Counter = collections.Counter()

    def reject(self, reason: str, key: str, detail: str) -> None:
        self.invalid[reason] += 1
        n = self._logged[reason] = self._logged[reason] + 1
        if n <= 5 or n % 1000 == 0:  # a flood of bad packets must not flood the log
            log.warning("dropped an invalid message on %s: %s (%d %s so far)", key, detail, n, reason)

    def as_info(self) -> dict:
        return {"invalid": sum(self.invalid.values()), "invalid_by_reason": dict(self.invalid),
                "dropped": dict(self.dropped), "timeouts": self.timeouts, "missions": self.missions,
                "received": dict(self.received),
                "settled_in_flight": self.settled_in_flight}


class Agent:
    def __init__(self, cfg: FleetConfig, robot_id: str, autopilot, plan: Plan,
                 exit_after: tuple[str, int] | None = None, drop_rate: float = 0.0):
        """Fault drills: `exit_after` (phase, exchange), the agent leaves the fleet right after
        publishing that exchange of its next mission, as a drone lost mid-mission would;
        `drop_rate`, the share of incoming mission messages it loses, as a lossy radio would."""
        self.cfg = cfg
        self.exit_after = exit_after
        self.drop_rate = drop_rate
        self._loss = random.Random()
        self.id = robot_id
        self.index = cfg.index(robot_id)
        self.fleet_ids = set(cfg.robot_ids)
        self.autopilot = autopilot
        self.plan = plan
        self.counters = Counters()
        self._inbox: collections.deque = collections.deque()
        self._wake = threading.Condition()
        self._stop = threading.Event()
        self.ready_robots: set[str] = set()  # robots with a ready token (fleet members only)
        self.alive_robots: set[str] = set()
        self.mission: MissionProtocol | None = None
        self._pending: wire.GoalSet | None = None
        self._last_order: tuple = (-math.inf, "", 0, "")  # newest goal set seen (wire.GoalSet.order)
        self._last_mission: str | None = None  # its mission id (a re-plan's own, not its base's)
        self._finished: collections.deque = collections.deque(maxlen=64)  # mission ids no longer current
        self._answering: MissionProtocol | None = None  # the decided mission we fly: answers robots behind in it
        self._answers: list = []  # its answers (Resend), published once the lock is released
        self._early: dict[str, list] = collections.OrderedDict()
        self._early_seen: dict[str, float] = {}
        self._early_count = 0
        self.status = "starting"
        self.goal: int | None = None
        self.goal_id: str | None = None
        self.held_by: str | None = None  # a fleet command (land/hold/rtl) that keeps the vehicle put
        self.refusal: str | None = None  # why the last goal was not flown (state info `error`)
        self.command_ack: dict | None = None  # the last fleet command's outcome (state info `command`)
        self.last_timings: dict = {}
        self.last_assignment: bytes = wire.encode_assignment(cfg.fleet, robot_id, None, {})
        self._assignment_table: dict[str, dict] = {}
        self._table_mission: str | None = None
        self._last_goals: wire.GoalSet | None = None  # goal set of the last mission we decided
        self._hear_last: frozenset[str] = frozenset()  # its neighbours
        self._next_state = 0.0
        self._next_flight = 0.0
        self._mail: collections.deque = collections.deque()  # mission messages not read yet: (key, payload, attachment)
        self._awaiting = None  # (phase, mission, exchange, robots) the agent thread waits for, while it waits
        # The goal being flown: (mission id, goal set, its RobotResolver with what it lost), so that
        # conflicts left after the resolution rounds are settled when the robots meet on the way.
        self._flight: tuple[str, wire.GoalSet, RobotResolver] | None = None
        self._peers: dict[str, tuple[float, wire.State]] = {}  # other robots' latest states (monotonic arrival)
        # The mission being flown, as a proposal record (the ground station's goal set, the re-plan
        # generation, the goals done), its participants, and the causes of a re-plan not yet served:
        # (monotonic time seen, reason).
        self._standing: wire.Replan | None = None
        self._standing_participants: frozenset[str] = frozenset()
        self._replans: dict[str, wire.Replan] = {}  # re-plan mission id -> its proposal (pending or running)
        self._triggers: list[tuple[float, str]] = []
        # Robots whose ready token this agent saw go (and not come back): a robot it never saw ready
        # is not lost (at 50 agents a first view of the fleet can miss a token that others have).
        self._departed: set[str] = set()
        self.replan_info: dict | None = None  # state info `replan`: the re-plan this robot flies
        self.vehicle_lost: str | None = None  # why this robot withdrew from the fleet (its vehicle)
        self._ready_token = None
        self._live = None
        self._alone_since: float | None = None  # monotonic: since when no other robot is alive
        self._rejoin = False  # it sat a mission out for want of a position: offer itself again when it has one
        self._rejoin_gate = RejoinGate(cfg.reassign.rejoin_hold)  # when a returned vehicle is offered again
        self._back_note: str | None = None  # its vehicle is back and the gate holds it: for the state
        self._dones: dict[str, bytes] = {}  # mission -> its Done as published, the last 16 (oldest first)
        self._sat_out: collections.deque = collections.deque(maxlen=64)  # missions it sat out unseen
        self.session = None
        # Who sent what (agent.signing): None when the fleet does not sign (plain loopback).
        self.keys = signing.load(cfg, robot_id)
        self._goal_sigs: collections.OrderedDict[str, bytes] = collections.OrderedDict()  # mission -> gs signature
        self._command_ids: collections.deque = collections.deque(maxlen=256)  # of the commands carried out
        self._command_at = -math.inf  # issued_at of the last command carried out: older ones are replays
        self._peer_time: dict[str, float] = {}  # robot -> `t` of its latest flight state (older: a replay)
        self._refused: tuple[wire.GoalSet, str] | None = None  # a goal set refused whole, and why

    # ------------------------------------------------------------------ plumbing

    def stop(self, *_args) -> None:
        self._stop.set()
        with self._wake:
            self._wake.notify()

    def _push(self, item) -> None:
        """Queue work for the agent thread and wake it (runs on a zenoh thread)."""
        with self._wake:
            self._inbox.append(item)
            self._wake.notify()

    def _on_control(self, sample) -> None:
        """Goal sets and fleet commands: handled by the agent thread."""
        self._push(("msg", str(sample.key_expr), sample.payload.to_bytes(), sample.attachment))

    def _on_mission(self, sample) -> None:
        """Joins, exchanges and claims, on the zenoh thread: filed unread for the agent thread, which
        reads what came in one go (`_read_mail`). It is woken only when, from the key alone, the
        last message it waits for is in: one wake-up per exchange, not one per message."""
        key = str(sample.key_expr)
        if self.drop_rate and self._loss.random() < self.drop_rate:
            self.counters.dropped["drill"] += 1  # the fault drill's lossy radio
            return
        peek = wire.peek_key(key)
        with self._wake:
            m, wait = self.mission, self._awaiting
            if peek is not None:
                phase, mission, exchange, sender = peek
                self.counters.received["claim" if phase == "resolve" else phase] += 1
                if (m is not None and m.hear is not None and phase != "join" and mission == m.goals.mission
                        and sender not in m.hear and sender in self.fleet_ids):
                    # A participant we do not hear in this mission's graph: dropped unread.
                    self.counters.dropped["not_neighbour"] += 1
                    return
            if len(self._mail) >= MAX_MAIL:
                self.counters.dropped["mail_overflow"] += 1
                return
            self._mail.append((key, sample.payload.to_bytes(), sample.attachment))
            if wait is not None and peek is not None and peek[:3] == wait[:3] and peek[3] in wait[3]:
                wait[3].discard(peek[3])
                if not wait[3]:
                    self._wake.notify()
            elif (wait is None and m is None) or len(self._mail) >= MAIL_WAKE:
                self._wake.notify()  # between missions nothing is batched

    def _read_mail(self) -> None:
        """Decode and file the mission messages the zenoh threads left (agent thread). Decoding
        happens outside the lock; the messages are filed under it, in arrival order."""
        with self._wake:
            if not self._mail:
                return
            mail, self._mail = self._mail, collections.deque()
        read, rejected = [], []
        for key, payload, attachment in mail:
            try:
                k = wire.parse_key(key)
                if k.to is not None and k.to != self.id:
                    raise wire.WireError("mismatch", f"addressed to {k.to}")
                if self.keys is not None:  # nothing is decoded before its sender is known
                    self.keys.check(key, payload, attachment, k.robot)
                msg = wire.decode(key, payload, k)
                if not isinstance(msg, wire.Join | wire.Exchange | wire.Done):
                    raise wire.WireError("mismatch", "not a mission message")
            except wire.WireError as exc:
                rejected.append((exc.reason, key, str(exc)))
                continue
            read.append((key, msg))
        with self._wake:
            for reason, key, detail in rejected:
                self.counters.reject(reason, key, detail)
            for key, msg in read:
                self._on_mission_message(key, msg)
            answers, self._answers = self._answers, []
        for item in answers:  # published outside the lock: a put may block
            self._resend(item)

    def _resend(self, item: Resend) -> None:
        """A repeat or an answer: an exchange to the robots it is for, a join to everyone."""
        if isinstance(item.msg, wire.Exchange) and item.to is not None:
            payload = wire.encode(item.msg)
            for n in item.to:
                self._put(wire.message_key(item.msg, to=n), payload)
        else:
            self._publish(wire.message_key(item.msg), item.msg)

    def _on_state(self, sample) -> None:
        """Other robots' claims in flight (flight/*): kept for settling conflicts (read on the state tick)."""
        if self.mission is not None:  # not read during a mission: no decoding on its hot path
            return
        key = str(sample.key_expr)
        try:
            k = wire.parse_key(key)
            payload = sample.payload.to_bytes()
            if self.keys is not None:
                self.keys.check(key, payload, sample.attachment, k.robot)
            msg = wire.decode(key, payload, k)
        except wire.WireError as exc:
            with self._wake:
                self.counters.reject(exc.reason, key, str(exc))
            return
        if not isinstance(msg, wire.State) or msg.robot == self.id:
            return
        with self._wake:
            if msg.robot not in self.fleet_ids or msg.fleet != self.cfg.fleet:
                self.counters.reject("unknown_sender", key, f"robot {msg.robot!r} is not in the fleet")
                return
            # A claim is only as good as it is fresh: one from another clock era or older than the
            # last one heard from that robot is a replay (a recorded "cost 0" would win every goal).
            if abs(msg.time - time.time()) > self.cfg.clock_skew:
                self.counters.reject("clock_skew", key, f"state dated {msg.time - time.time():+.0f} s from now")
                return
            if msg.time <= self._peer_time.get(msg.robot, -math.inf):
                self.counters.dropped["stale_state"] += 1
                return
            self._peer_time[msg.robot] = msg.time
            self._peers[msg.robot] = (time.monotonic(), msg)  # no wake-up: the state tick reads it

    def _on_liveliness(self, sample) -> None:
        import zenoh

        key = str(sample.key_expr)
        robot = key.rsplit("/", 1)[-1]
        if robot not in self.fleet_ids:
            return
        group = self.ready_robots if key.split("/")[-2] == "ready" else self.alive_robots
        with self._wake:
            m = self.mission if group is self.ready_robots else None
            if sample.kind == zenoh.SampleKind.PUT:
                group.add(robot)
                if group is self.ready_robots:
                    self._departed.discard(robot)
                if m is not None:
                    m.joined(robot)
                if (group is self.ready_robots and robot != self.id and self._standing is not None
                        and robot not in self._standing_participants and self.cfg.reassign.on_join):
                    self._triggers.append((time.monotonic(), f"joined {robot}"))
            else:
                group.discard(robot)
                if m is not None:
                    m.left(robot)
                if group is self.ready_robots and robot != self.id:
                    self._departed.add(robot)
                    log.info("robot %s left (liveliness token gone)", robot)
                    if robot in self._standing_participants and self.cfg.reassign.on_loss:
                        self._triggers.append((time.monotonic(), f"lost {robot}"))
            self._wake.notify()

    def _on_query(self, query) -> None:
        # The reply is a snapshot encoded by the agent thread: no state is read half-updated.
        key, payload = wire.assignment_key(self.cfg.fleet, self.id), self.last_assignment
        query.reply(key, payload, attachment=None if self.keys is None else self.keys.sign(key, payload))

    def _already_running(self, session, live) -> bool:
        """Whether an agent with this id runs already. Only a token counts (a query that times out
        under load answers with an error reply). With signing a token proves nothing (any fleet
        certificate may declare one): the running agent must also answer on its assignment key,
        signed with this id's key, which no other node holds."""
        if not any(reply.ok is not None for reply in live.get(wire.alive_key(self.cfg.fleet, self.id), timeout=0.3)):
            return False
        if self.keys is None:
            return True
        import zenoh

        key = wire.assignment_key(self.cfg.fleet, self.id)
        for reply in session.get(key, timeout=1.0, consolidation=zenoh.ConsolidationMode.NONE,
                                 allowed_destination=zenoh.Locality.REMOTE):  # not our own queryable
            ok = reply.ok
            if ok is None:
                continue
            try:
                self.keys.check(str(ok.key_expr), ok.payload.to_bytes(), ok.attachment, self.id)
            except wire.WireError:
                continue
            return True
        log.warning("a liveliness token of %s is on the network but nobody answers for it with its key: "
                    "a forged token, starting", self.id)
        return False

    def _on_done_query(self, query) -> None:
        # A ground station whose subscription missed our decision asks for it again (seen at 50 peers
        # on two cores: 14 decisions never reached the station, each logged by its agent).
        mission = str(query.key_expr).split("/")[-2]
        payload = self._dones.get(mission)
        if payload is not None:
            key = wire.done_key(self.cfg.fleet, mission, self.id)
            query.reply(key, payload, attachment=None if self.keys is None else self.keys.attach(key, payload))

    def _on_current(self, query) -> None:
        standing = self._standing  # replaced whole, never changed in place: a consistent snapshot
        if standing is not None:  # as this robot's answer (the key names the sender)
            key = wire.current_key(self.cfg.fleet, self.id)
            payload = wire.encode(dataclasses.replace(standing, robot=self.id))
            query.reply(key, payload, attachment=None if self.keys is None else self.keys.sign(
                key, payload, self._goal_sigs.get(standing.base.mission)))

    def _on_reply(self, reply) -> None:
        try:
            ok = reply.ok
            self._push(("reply", str(ok.key_expr), ok.payload.to_bytes(), ok.attachment))
        except Exception:  # an error reply: nothing to learn from it
            pass

    def _publish(self, key: str, msg, realtime: bool = True) -> bytes:
        """Publish `msg` on `key`; returns its payload."""
        import zenoh

        payload = wire.encode(msg)
        base_sig = self._goal_sigs.get(msg.base.mission) if isinstance(msg, wire.Replan) else None
        if realtime:
            self._put(key, payload, base_sig)
        elif self._fits(key, payload):  # state: best effort
            self.session.put(key, payload, congestion_control=zenoh.CongestionControl.DROP,
                             priority=zenoh.Priority.DATA_LOW,
                             attachment=None if self.keys is None else self.keys.attach(key, payload))
        return payload

    def _put(self, key: str, payload: bytes, base_sig: bytes | None = None) -> None:
        """Mission traffic: reliable, never dropped on congestion, sent at once; signed when the fleet
        signs (a re-plan carries its base goal set's signature by the ground station)."""
        import zenoh

        if not self._fits(key, payload):
            return
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK,
                         priority=zenoh.Priority.REAL_TIME, express=True,
                         attachment=None if self.keys is None else self.keys.attach(key, payload, base_sig))

    def _fits(self, key: str, payload: bytes) -> bool:
        # Every receiver refuses a message beyond the limit: better said here, once, than sent.
        if len(payload) <= wire.MAX_PAYLOAD:
            return True
        log.error("not sent: %d bytes on %s exceed the %d-byte message limit", len(payload), key, wire.MAX_PAYLOAD)
        return False

    def _pump(self, deadline: float, until=None) -> bool:
        """Handle what arrives until `until()` holds (True) or the monotonic deadline passes (False).

        `until` is evaluated under the lock, after the mission mail is read; while it waits in a
        mission, the zenoh threads wake it when the messages it awaits are in (`_on_mission`).
        Raises Superseded when a newer goal set arrived during a mission, Stopped on stop()."""
        while True:
            self._read_mail()
            while self._inbox:
                self._handle(self._inbox.popleft())
            if self._stop.is_set():
                raise Stopped()
            with self._wake:
                if self.mission is not None and self._pending is not None:
                    raise Superseded()
                if until is not None and until():
                    return True
                now = time.monotonic()
                if now < deadline and now < self._next_state:
                    if not self._inbox and not self._mail:
                        self._awaiting = None if self.mission is None else self.mission.awaiting()
                        try:
                            self._wake.wait(min(deadline, self._next_state) - now)
                        finally:
                            self._awaiting = None
                    continue
            if now >= self._next_state:
                self._check_vehicle()
                self._check_rejoin()
                self._check_silence(now)
                self._check_queue()
                self._settle_in_flight()
                self._publish_state()
                self._check_early(now)
            if now >= deadline:
                return False

    # ------------------------------------------------------------------ incoming

    def _handle(self, item) -> None:
        """Work queued for the agent thread: goal sets, commands, assignment replies."""
        kind, key, payload, attachment = item
        base_sig = None
        try:
            sender = signing.sender_of(self.cfg, key)
            if self.keys is not None:  # nothing is decoded before its sender is known
                base_sig = self.keys.check(key, payload, attachment, sender)
            if kind == "reply":
                self._catch_up(payload, sender)
                return
            msg = wire.decode(key, payload)
            if isinstance(msg, wire.Replan) and self.keys is not None:
                self.keys.check_base(msg.base, base_sig)  # the goals are the ground station's, as it sent them
        except wire.WireError as exc:
            with self._wake:
                self.counters.reject(exc.reason, key, str(exc))
            return
        if isinstance(msg, wire.GoalSet):
            with self._wake:
                if self.keys is not None:  # what its re-plans carry along (verified above)
                    self._keep_signature(msg.mission, signing.Keyring.signature_of(attachment))
                self._on_goals(msg)
            self._refuse_pending()
        elif isinstance(msg, wire.Replan):
            with self._wake:
                if self.keys is not None:
                    self._keep_signature(msg.base.mission, base_sig)
                self._on_replan(msg)
            self._refuse_pending()
        elif isinstance(msg, wire.Command):
            self._on_command(msg)
        else:
            with self._wake:
                self.counters.reject("mismatch", key, "not a goal set or command")

    def _keep_signature(self, mission: str, sig: bytes | None) -> None:
        """The ground station's signature of a goal set, for the re-plans of it (under the lock)."""
        if sig is not None:
            self._goal_sigs[mission] = sig
            self._goal_sigs.move_to_end(mission)
            while len(self._goal_sigs) > 64:
                self._goal_sigs.popitem(last=False)

    def _on_goals(self, goals: wire.GoalSet) -> bool:
        """Take a goal set (under the lock); False when it is refused or not newer."""
        if goals.fleet != self.cfg.fleet:
            self.counters.reject("foreign", "goals", f"fleet {goals.fleet}")
            return False
        if goals.mission in self._sat_out:
            # The others took our sit-out and do not wait for us: running it now would be a mission
            # of our own. The re-plan our rejoin starts takes us in instead.
            self.counters.dropped["sat_out_late"] += 1
            log.info("goal set %s came after this robot sat it out", goals.mission)
            return False
        # A goal set dated ahead of our clock would stay the newest until then and pin the fleet; one
        # dated long ago is a replay. A re-plan keeps its base's date (re-plans are ordered by
        # generation), so only a base dated ahead is refused.
        skew = goals.issued_at - time.time()
        if skew > self.cfg.clock_skew or (goals.base is None and skew < -self.cfg.clock_skew):
            self.counters.reject("clock_skew", "goals", f"goal set {goals.mission} issued {skew:+.1f} s from this "
                                                        f"robot's clock (clock_skew {self.cfg.clock_skew:g} s)")
            log.warning("refused goal set %s: issued %+.1f s from this robot's clock (clock_skew %g s): is a clock "
                        "wrong?", goals.mission, skew, self.cfg.clock_skew)
            return False
        if goals.order <= self._last_order:
            self.counters.dropped["stale_goals"] += 1
            log.info("ignored goal set %s: not newer than %s", goals.mission, self._last_mission)
            return False
        why = coordinates_error(goals.ids, goals.positions)
        if why is not None:  # one bad goal invalidates the set: the robot takes no part and says why
            self._refused = (goals, f"goal set {goals.mission} refused: {why}")  # and it orders nothing
            return False
        self._last_order, self._last_mission = goals.order, goals.mission
        self._pending = goals
        # The mission it starts takes the robots ready now: every cause of a re-plan seen so far is served.
        now = time.monotonic()
        self._triggers = [t for t in self._triggers if t[0] > now]
        return True

    def _refuse_pending(self) -> None:
        """A goal set refused whole (agent thread, not under the lock): hold, and the state says why."""
        refused, self._refused = self._refused, None
        if refused is None:
            return
        log.error("%s", refused[1])
        self.counters.dropped["refused_goals"] += 1
        if self.mission is None:  # a running mission goes on: the set refused does not supersede it
            self.status, self.refusal = "goal_refused", refused[1]
            self._last_mission = refused[0].mission  # the state names the goal set it refused
            self.goal, self.goal_id, self._flight = None, None, None
            self._hold_here()
            self._next_state = 0.0

    def _on_replan(self, replan: wire.Replan) -> None:
        """A robot's proposal to re-assign the standing goals (under the lock)."""
        if replan.fleet != self.cfg.fleet or replan.robot not in self.fleet_ids:
            self.counters.reject("unknown_sender", "replan", f"robot {replan.robot!r} is not in the fleet")
            return
        if replan.generation < 1:
            self.counters.reject("range", "replan", "a proposal's generation is >= 1")
            return
        known = self._standing.base if self._standing is not None else None
        if known is not None and known.mission == replan.base.mission and not (
                known.ids == replan.base.ids and np.array_equal(known.positions, replan.base.positions)):
            # Robots re-assign the ground station's goals; they cannot send the fleet anywhere new.
            self.counters.reject("mismatch", "replan", f"{replan.robot} re-plans goals that differ from "
                                                       f"mission {known.mission}")
            return
        goals = replan.goals()
        if goals.order <= self._last_order:
            self.counters.dropped["stale_replan"] += 1
            return
        log.info("re-plan %s by %s (%s): %d goals", goals.mission, replan.robot, replan.reason, len(goals.ids))
        self._replans[goals.mission] = replan
        while len(self._replans) > 16:
            self._replans.pop(next(iter(self._replans)))
        self._on_goals(goals)
    def _on_command(self, cmd: wire.Command) -> None:
        if cmd.robots is not None and self.id not in cmd.robots:
            return
        skew = cmd.issued_at - time.time()
        with self._wake:
            if abs(skew) > self.cfg.clock_skew:
                self.counters.reject("clock_skew", "command", f"{cmd.command} ({cmd.id}) issued {skew:+.1f} s from "
                                                              f"this robot's clock")
                return
            # A recorded command played again (the same id, or older than the last one carried out)
            # would undo what the ground station asked since.
            if cmd.id in self._command_ids or cmd.issued_at <= self._command_at:
                self.counters.dropped["replayed_command"] += 1
                log.warning("refused fleet command %s (%s): a replay (not newer than the last one)", cmd.command,
                            cmd.id)
                return
            self._command_ids.append(cmd.id)
            self._command_at = cmd.issued_at
        log.info("fleet command %s (%s)", cmd.command, cmd.id)
        try:
            getattr(self.autopilot, cmd.command)()
        except Exception as exc:  # the autopilot link reports its own failures; the agent goes on
            log.error("autopilot refused %s: %s", cmd.command, exc)
            self.command_ack = {"id": cmd.id, "ok": False, "error": str(exc)[:200]}
        else:
            self.held_by = cmd.command
            self.status = {"land": "landing", "hold": "holding", "rtl": "returning"}[cmd.command]
            self.command_ack = {"id": cmd.id, "ok": True}
        self._next_state = 0.0  # the ground station waits for this answer: the next tick says it

    def _on_mission_message(self, key: str, msg) -> None:
        if msg.robot == self.id:
            return  # our own publication, looped back by the session
        if msg.robot not in self.fleet_ids:
            self.counters.reject("unknown_sender", key, f"robot {msg.robot!r} is not in the fleet")
            return
        m = self.mission
        # A neighbour's final claim (of the resolution, or the refinement's swaps after it) is its
        # decision: kept for the assignment queryable.
        last = self.plan.last_phase()
        decision = isinstance(msg, wire.Exchange) and msg.phase == last and msg.final
        if m is not None and msg.mission == m.goals.mission:
            m.receive(msg, time.monotonic())
            if decision and msg.robot in m.final[last]:
                self._record_assignment(msg.mission, msg.robot, msg.fields["goal"], msg.fields["cost"], m.goals)
        elif (answering := self._answering is not None and msg.mission == self._answering.goals.mission) or (
                decision and self._last_goals is not None and msg.mission == self._last_goals.mission):
            # The mission we decided (and fly, when `answering`: its protocol is kept for that).
            if decision and msg.robot in self._hear_last and self._valid_decision(msg, self._last_goals):
                self._record_assignment(msg.mission, msg.robot, msg.fields["goal"], msg.fields["cost"],
                                        self._last_goals)  # a decision that came after ours
            if answering:
                # A robot still at the barrier or behind us repeats while it waits: it may never
                # have heard our join, or our message of its exchange.
                now = time.monotonic()
                self._answering.receive(msg, now)
                self._answers.extend(self._answering.answers(now))
        elif msg.mission in self._finished:
            self.counters.dropped["stale"] += 1
        else:
            # A mission whose goal set we have not seen (yet): keep it for when it comes.
            if self._early_count >= MAX_EARLY:
                self.counters.dropped["early_overflow"] += 1
                return
            if msg.mission not in self._early:
                self._early[msg.mission] = []
                self._early_seen[msg.mission] = time.monotonic()
                while len(self._early) > 4:
                    old, msgs = self._early.popitem(last=False)
                    self._early_seen.pop(old, None)
                    self._early_count -= len(msgs)
            self._early[msg.mission].append((key, msg))
            self._early_count += 1

    def _check_early(self, now: float) -> None:
        """Missions others run whose goal set never reached us: tell them we sit out."""
        sit_out = []
        with self._wake:
            for mission, seen in list(self._early_seen.items()):
                if now - seen < SIT_OUT_GRACE or (self._pending is not None and self._pending.mission == mission):
                    continue
                self._early_seen.pop(mission)
                msgs = self._early.pop(mission, [])
                self._early_count -= len(msgs)
                self._finished.append(mission)
                if any(isinstance(msg, wire.Join) for _, msg in msgs):
                    sit_out.append(mission)
                    self.counters.dropped["sat_out"] += 1
        for mission in sit_out:
            log.info("sitting out mission %s: its goal set did not reach this agent", mission)
            self._sat_out.append(mission)
            self._offer_again_later()  # once the others decided: a re-plan takes it in
            self._publish(wire.join_key(self.cfg.fleet, mission, self.id),
                          wire.Join(self.cfg.fleet, mission, self.id, None, True))

    # ------------------------------------------------------------------ re-plans

    def _rank(self) -> int:
        """This robot's place among the ready robots (fleet order): who proposes a re-plan first."""
        ready = sorted(self.ready_robots | {self.id}, key=self.cfg.index)
        return ready.index(self.id)

    def _replan_due_at(self) -> float | None:
        """When this robot proposes a re-plan for the causes seen (under the lock); None: nothing to do."""
        if not self._triggers or self._standing is None or self.vehicle_lost is not None:
            return None
        return self._triggers[0][0] + self.cfg.reassign.delay + RANK_DELAY * min(self._rank(), RANK_MAX)

    def _replan_due(self) -> bool:
        due = self._replan_due_at()
        return due is not None and time.monotonic() >= due

    def _replan_wait(self) -> float:
        with self._wake:
            due = self._replan_due_at()
        return 1.0 if due is None else min(1.0, max(0.0, due - time.monotonic()))

    def _maybe_replan(self, done: tuple[str, ...] = (), reason: str | None = None) -> None:
        """Propose a re-plan of the standing goals when its time has come (the agent thread, between
        missions): the causes seen (losses, joins) or, with `done`, this robot's goal reached in queue mode."""
        with self._wake:
            standing = self._standing
            if standing is None or self._pending is not None or self.mission is not None:
                return
            if reason is None:
                if not self._replan_due():
                    return
                reason = ", ".join(dict.fromkeys(r for _, r in self._triggers))
            self._triggers = []
            generation = max(standing.generation, self._last_order[2]) + 1
            replan = wire.Replan(self.cfg.fleet, self.id, standing.base, generation, reason[:64],
                                 tuple(dict.fromkeys(standing.done + done)), time.time())
            if len(replan.done) >= len(replan.base.ids):
                return  # every goal is done: nothing left to assign
            log.info("proposing re-plan %d of mission %s: %s", generation, standing.base.mission, reason)
            self._on_replan(replan)
        self._publish(wire.replan_key(self.cfg.fleet, self.id), replan)

    def _arrived(self) -> bool:
        try:
            st = self.autopilot.status() or {}
        except Exception:
            return False
        return bool(st.get("arrived")) or st.get("state") == "at_goal"

    def _check_queue(self) -> None:
        """Queue mode: a robot at its goal, with goals left unserved, counts its goal done and
        proposes a re-plan, in which it takes one of them."""
        if not self.cfg.reassign.queue or self.mission is not None or self._pending is not None:
            return
        standing, goals = self._standing, self._last_goals
        if (standing is None or goals is None or self.goal_id is None or self.goal_id in standing.done
                or len(goals.ids) <= len(self._standing_participants) or not self._arrived()):
            return
        self._maybe_replan(done=(self.goal_id,), reason=f"done {self.goal_id}")

    def _offer_again_later(self) -> None:
        """It sat a mission out: offered again by _check_rejoin once its position has been back for
        the rejoin gate's hold."""
        self._rejoin = True
        self._rejoin_gate.lost(time.monotonic())

    def _check_rejoin(self) -> None:
        """A robot that sat a mission out without a position, and has one now, withdraws and declares
        its ready token again: the others see it join and re-plan with it."""
        if not self._rejoin or self.mission is not None or self._pending is not None or self.vehicle_lost:
            return
        try:
            pos = self.autopilot.position_enu()
        except Exception:
            pos = None
        if pos is None or not np.isfinite(np.asarray(pos, dtype=np.float64)).all():
            self._rejoin_gate.unusable()
            return
        if not self._rejoin_gate.usable(time.monotonic()):
            return
        self._rejoin = False
        log.info("vehicle position back for %.1f s: offering this robot to the fleet again", self._rejoin_gate.current)
        self._set_ready(False)
        self._set_ready(True)

    def _check_silence(self, now: float) -> None:
        """The failsafe of a robot cut off from its fleet: flying, and no other robot alive for
        `silence_failsafe` s. It takes part again in the re-plan that its return starts."""
        limit = self.cfg.silence_failsafe
        with self._wake:
            alone = len(self.fleet_ids) > 1 and not (self.alive_robots - {self.id})
        if limit is None or not alone or self.status not in ("flying", "waiting_link"):
            self._alone_since = None if not alone else self._alone_since
            return
        if self._alone_since is None:
            self._alone_since = now
            return
        if now - self._alone_since < limit:
            return
        reason = f"no other robot of the fleet heard for {now - self._alone_since:.0f} s"
        log.error("failsafe: %s", reason)
        try:
            self.autopilot.failsafe(reason)
        except Exception as exc:
            log.error("autopilot refused the failsafe: %s", exc)
        self.goal, self.goal_id, self._flight = None, None, None
        self.status, self.refusal = "failsafe", reason
        self._alone_since = None

    def _check_vehicle(self) -> None:
        """A robot whose vehicle cannot serve a goal (the autopilot's health verdict) withdraws its
        ready token, so that the others re-assign its goal, and offers itself again once it recovers."""
        health = getattr(self.autopilot, "health", None)
        if health is None or self._live is None or self.status == "starting":
            return
        try:
            verdict, reason = health()
        except Exception as exc:
            verdict, reason = "lost", f"autopilot health unknown: {exc}"
        if verdict == "lost" and self.vehicle_lost is None:
            self.vehicle_lost = reason or "vehicle lost"
            self._rejoin_gate.lost(time.monotonic())
            log.error("vehicle lost (%s): leaving the fleet's missions, its goal goes to the others",
                      self.vehicle_lost)
            self._set_ready(False)
            self.goal, self.goal_id, self._flight = None, None, None
            self.status, self.refusal = "vehicle_lost", self.vehicle_lost
        elif verdict != "ok" and self.vehicle_lost is not None:
            self._rejoin_gate.unusable()
            self._back_note = None
        elif verdict == "ok" and self.vehicle_lost is not None:
            now, gate = time.monotonic(), self._rejoin_gate
            if not gate.usable(now):
                # It stays out (and its state says so) until the hold has passed: a flapping link
                # would otherwise cost the fleet two re-plans a flap.
                if self._back_note is None:
                    log.info("vehicle back: offering this robot again after %.1f s up", gate.current)
                self._back_note = f"back, offered again in {gate.left(now):.1f} s if it stays up"
                return
            log.info("vehicle back for %.1f s (was: %s): ready for missions again", gate.current, self.vehicle_lost)
            self.vehicle_lost, self._back_note = None, None
            self.status, self.refusal = "idle", None
            self._set_ready(True)

    def _set_ready(self, ready: bool) -> None:
        """Declare or withdraw this robot's ready token (agent thread, not under the lock)."""
        token = self._ready_token
        if ready and token is None:
            self._ready_token = self._live.declare_token(wire.ready_key(self.cfg.fleet, self.id))
        elif not ready and token is not None:
            self._ready_token = None
            try:
                token.undeclare()
            except Exception as exc:
                log.error("withdrawing the ready token: %s", exc)

    def _catch_up(self, payload: bytes, replier: str) -> None:
        """A reply of another agent's assignment queryable (`replier`, whom its key names and, when
        the fleet signs, who signed it): adopt our own goal of the last mission."""
        try:
            reply = wire.decode_assignment(payload)
            signing.check_assignment(reply, replier, self.fleet_ids)
        except wire.WireError as exc:
            self.counters.reject(exc.reason, "assignment reply", str(exc))
            return
        entry = reply["table"].get(self.id)
        if entry is None or self.mission is not None or self.goal is not None or self._pending is not None:
            return
        log.info("caught up with mission %s from %s: goal %s", reply["mission"], reply["robot"], entry.get("goal"))
        with self._wake:
            self._table_mission, self._assignment_table = reply["mission"], dict(reply["table"])
            self.last_assignment = wire.encode_assignment(self.cfg.fleet, self.id, reply["mission"],
                                                          self._assignment_table)
        pos = entry.get("goal_pos")
        if entry["goal"] >= 0 and isinstance(pos, list) and len(pos) == 3:
            self.goal, self.goal_id = entry["goal"], entry.get("goal_id")
            self._fly(np.asarray(pos, dtype=np.float64))

    # ------------------------------------------------------------------ outgoing

    def _publish_state(self) -> None:
        self._next_state = time.monotonic() + self.cfg.state_period
        try:
            pos = self.autopilot.position_enu()
            ap_status = {k: v for k, v in (self.autopilot.status() or {}).items()
                         if v is None or isinstance(v, bool | int | float | str)}
        except Exception as exc:
            pos, ap_status = None, {"error": str(exc)[:200]}
        if (self.status == "waiting_link" and ap_status.get("state") not in ("link_lost", "connecting")
                and ap_status.get("health", "ok") != "degraded"):
            self.status = "flying"  # the link is back and flies the goal it kept
        with self._wake:
            info = {"autopilot": ap_status, "counters": self.counters.as_info(), "timings": self.last_timings}
        if self.status in ("goal_refused", "autopilot_error", "failsafe") and self.refusal:
            info["error"] = self.refusal[:256]
        if self.command_ack is not None:
            info["command"] = self.command_ack
        if self.replan_info is not None:
            info["replan"] = self.replan_info
        if self.status == "vehicle_lost" and self.vehicle_lost:
            note = self._back_note
            info["error"] = (self.vehicle_lost if note is None else f"{self.vehicle_lost}; {note}")[:256]
        mission = self.mission.goals.mission if self.mission else self._last_mission
        cost = None  # our claim in flight: only for the goal of the mission the state names
        f = self._flight
        if f is not None and self.mission is None and self.status == "flying" and f[0] == mission:
            goal, c = f[2].claim()
            cost = c if goal >= 0 and goal == self.goal else None
        state = wire.State(self.cfg.fleet, self.id, time.time(), None if pos is None else tuple(map(float, pos)),
                           self.status, mission, self.goal, self.goal_id, info, cost)
        self._publish(wire.state_key(self.cfg.fleet, self.id), state, realtime=False)
        now = time.monotonic()
        if cost is not None and now >= self._next_flight:  # the claim in flight, for the other agents
            self._next_flight = now + FLIGHT_PERIOD
            self._publish(wire.flight_key(self.cfg.fleet, self.id), dataclasses.replace(state, info={}),
                          realtime=False)

    def _valid_decision(self, msg: wire.Exchange, goals: wire.GoalSet) -> bool:
        """A final claim that arrives after our decision, checked as the protocol checks claims."""
        from fleet.methods.per_robot import MessageError, ResolutionRobot, check_message, padded_goals
        from fleet.refine import SwapRobot

        cls = SwapRobot if self.plan.last_phase() == "swap" else ResolutionRobot
        try:
            if msg.method != cls.name:
                raise MessageError("method", msg.method)
            holds = padded_goals(len(goals.ids), len(self.fleet_ids))  # a claim may be a hold column
            check_message(cls, msg.fields, len(self.fleet_ids), holds)
            goal, cost = int(msg.fields["goal"]), float(msg.fields["cost"])
            if not -1 <= goal < holds or (goal < 0) != math.isinf(cost) or cost < 0:
                raise MessageError("range", "claim")
        except MessageError as exc:
            self.counters.reject(exc.reason, "claim", str(exc))
            return False
        return True

    def _record_assignment(self, mission: str, robot: str, goal: int, cost: float, goals: wire.GoalSet) -> None:
        """Keep the decisions of the latest mission (ours and our neighbours') for the assignment
        queryable (under the lock)."""
        if mission != self._table_mission:
            self._table_mission, self._assignment_table = mission, {}
        goal = unpad(goal, len(goals.ids))  # a hold column (fewer goals than robots): it holds
        cost = math.inf if goal < 0 else cost
        pos = [float(v) for v in goals.positions[goal]] if goal >= 0 else None
        self._assignment_table[robot] = {"goal": goal, "goal_id": goals.ids[goal] if goal >= 0 else None,
                                         "cost": cost, "goal_pos": pos}
        self.last_assignment = wire.encode_assignment(self.cfg.fleet, self.id, mission, self._assignment_table)

    def _in_range(self, robot: str, pos: np.ndarray, other) -> bool:
        """The mission's neighbour rule, from current positions."""
        nb = self.cfg.neighbours
        if nb.mode == "all":
            return True
        if nb.mode == "list":
            return robot in nb.links.get(self.id, ())
        return other is not None and bool(np.linalg.norm(pos - np.asarray(other, dtype=np.float64)) <= nb.range)

    def _settle_in_flight(self) -> None:
        """Conflicts met on the way (the paper's rule, as fleet.sim): robots in range that claim the
        same goal apply RobotResolver's greedy rule to their two claims, so both ends decide alike;
        the loser remembers the goal as lost and flies to its cheapest goal nobody in range claims."""
        f = self._flight
        if f is None or self.mission is not None or self._pending is not None or self.status != "flying":
            return
        mission, goals, resolver = f
        goal, cost = resolver.claim()
        if goal < 0 or goal != self.goal:
            return
        try:
            pos = self.autopilot.position_enu()
        except Exception:
            return
        if pos is None:
            return
        pos = np.asarray(pos, dtype=np.float64).reshape(-1)[:3]
        if pos.shape != (3,) or not np.isfinite(pos).all():
            return
        now = time.monotonic()
        fresh = 2.5 * FLIGHT_PERIOD  # an older claim may be of a robot gone out of range
        with self._wake:
            peers = list(self._peers.items())
        claims, names = {}, {}
        for rid, (seen, st) in peers:
            if (now - seen > fresh or st.mission != mission or st.cost is None or st.goal is None
                    or not 0 <= st.goal < len(goals.ids) or not self._in_range(rid, pos, st.position)):
                continue
            k = self.cfg.index(rid)
            claims[k], names[k] = (st.goal, st.cost), rid
            if st.mission == self._table_mission:  # keep the assignment queryable true
                self._update_table(rid, st.goal, st.goal_id, st.cost, goals)
        if not claims or not resolver.step(claims):
            return
        winner = min((k for k, (g, c) in claims.items() if g == goal), key=lambda k: (claims[k][1], k))
        new, new_cost = resolver.claim()
        self.goal, self.goal_id = (new, goals.ids[new]) if new >= 0 else (None, None)
        with self._wake:
            self.counters.settled_in_flight += 1
        log.info("mission %s in flight: %s gave goal %s up to %s (cost %.3f vs %.3f), now %s", mission, self.id,
                 goals.ids[goal], names[winner], cost, claims[winner][1], self.goal_id or "none")
        self._update_table(self.id, new, self.goal_id, new_cost, goals)
        self._fly_or_hold(goals, new)

    def _update_table(self, robot: str, goal: int, goal_id: str | None, cost: float, goals: wire.GoalSet) -> None:
        with self._wake:
            entry = self._assignment_table.get(robot)
            if self._table_mission != goals.mission or (entry is not None and entry["goal"] == goal):
                return
            pos = [float(v) for v in goals.positions[goal]] if goal >= 0 else None
            self._assignment_table[robot] = {"goal": goal, "goal_id": goal_id, "cost": cost, "goal_pos": pos}
            self.last_assignment = wire.encode_assignment(self.cfg.fleet, self.id, self._table_mission,
                                                          self._assignment_table)

    def _fly(self, goal_pos: np.ndarray) -> None:
        if self.held_by is not None:
            log.info("goal kept but not flown: the vehicle is under a %s command", self.held_by)
            self.status = "holding" if self.held_by == "hold" else self.status
            return
        if not self.cfg.inside_geofence(goal_pos):
            # Refused before any setpoint: a clamped goal is a place nobody asked the drone to go.
            self.refusal = (f"goal {self.goal_id} at {[round(float(v), 2) for v in goal_pos]} is outside the fleet "
                            f"geofence {list(self.cfg.geofence_min)} .. {list(self.cfg.geofence_max)}")
            log.error("refused: %s", self.refusal)
            was_flying, self.status = self.status == "flying", "goal_refused"
            if was_flying:  # stop on the way to the previous goal, which may now be someone else's
                try:
                    self.autopilot.hold()
                except Exception as exc:
                    log.error("autopilot refused hold: %s", exc)
            return
        self.refusal = None
        try:
            self.autopilot.go_to(goal_pos)
            # A link that is down or starting keeps the goal and flies it when the vehicle is back.
            health = getattr(self.autopilot, "health", None)
            waiting = ((self.autopilot.status() or {}).get("state") in ("link_lost", "connecting")
                       or (health is not None and health()[0] == "degraded"))
            self.status = "waiting_link" if waiting else "flying"
        except Exception as exc:
            log.error("autopilot refused the goal: %s", exc)
            self.refusal = f"autopilot refused goal {self.goal_id}: {exc}"
            self.status = "autopilot_error"

    # ------------------------------------------------------------------ the mission

    def _start_mission(self) -> None:
        try:
            pos = self.autopilot.position_enu()
        except Exception as exc:
            log.error("no position from the autopilot: %s", exc)
            pos = None
        if self.vehicle_lost is not None:
            pos = None  # it sits out: no vehicle to fly a goal with
        with self._wake:
            goals = self._pending
        keep, current = self._kept_goal(goals)
        with self._wake:
            goals, self._pending = self._pending, None
            now = time.monotonic()
            ready = self.ready_robots & self.fleet_ids
            if goals.proposer in self.fleet_ids:  # its proposer takes part, whatever this robot's view of the fleet
                ready = ready | {goals.proposer}
            m = self.mission = MissionProtocol(self.id, goals, self.plan, ready, now, time.time() - now)
            self.counters.missions += 1
            # The join goes out before anything of this mission is read. Every agent is subscribed
            # since it declared ready, so one still finishing an older mission kept the messages of
            # this one until now (`_early`).
            out = m.start(pos, now, keep, current)
            for _key, msg in self._early.pop(goals.mission, []):
                self._early_count -= 1
                m.receive(msg, now)
            self._early_seen.pop(goals.mission, None)
        if goals.base is None:  # a ground station's goal set is an instruction to fly again; a re-plan is not
            self.held_by = None
        self._flight = None  # the old mission's claim ends with the new goal set
        self.status = "joining"
        try:
            self._emit(m, out)
            self._run(m)
        except Superseded:
            log.info("mission %s superseded by %s", goals.mission, self._pending.mission if self._pending else "?")
            raise
        finally:
            with self._wake:
                self._absorb(m)
                self._finished.append(goals.mission)
                if self.mission is m:
                    self.mission = None
                self._answering = m if m.result is not None else None

    def _kept_goal(self, goals: wire.GoalSet) -> tuple[str | None, str | None]:
        """(kept, current) for a new mission: the goal this robot flies to when the new goal set has
        it (same id, same place), kept under the `arrived: keep` policy once it is there."""
        last = self._last_goals
        if (self.goal is None or last is None or self.goal_id not in goals.ids
                or not np.allclose(goals.positions[goals.ids.index(self.goal_id)], last.positions[self.goal])):
            return None, None
        if self.cfg.reassign.arrived == "keep" and self._arrived():
            return self.goal_id, None
        return None, self.goal_id

    def _run(self, m: MissionProtocol) -> None:
        if m.phase == "sat_out":
            if self.vehicle_lost is not None and not m.refusal:
                self.status = "vehicle_lost"  # it sat out for want of its vehicle: its state says so
                return
            self.status, self.refusal = ("goal_refused", m.refusal) if m.refusal else ("sat_out", None)
            if m.refusal:
                self._hold_here()
            else:
                self._offer_again_later()  # no position yet (a vehicle rebooting): offered again once it has one
            return
        while m.result is None:
            deadline = m.deadline()
            self._pump(math.inf if deadline is None else deadline, m.can_advance)
            if m.phase in PHASES:
                self.status = {"round": "computing", "resolve": "resolving"}.get(m.phase, "refining")
            with self._wake:
                out = m.poll(time.monotonic())
            self._emit(m, out)

    def _emit(self, m: MissionProtocol, out: list) -> None:
        """Publish what the protocol produced, log its notes, act on its decision."""
        for item in out:
            if isinstance(item, Note):
                (log.warning if item.level == "warning" else log.info)("%s", item.text)
            elif isinstance(item, Decided):
                self._decided(m, item.done)
            elif isinstance(item, Resend):
                self._resend(item)
            elif isinstance(item, wire.Exchange) and addressed(len(m.neighbours), len(m.participants)):
                payload = wire.encode(item)  # encoded once, one put per neighbour
                for n in m.neighbours:
                    self._put(wire.message_key(item, to=n), payload)
            else:
                payload = self._publish(wire.message_key(item), item)
                if isinstance(item, wire.Done):  # served again to whoever missed it (_on_done_query)
                    self._dones[item.mission] = payload
                    if len(self._dones) > 16:
                        self._dones.pop(next(iter(self._dones)))
            if isinstance(item, wire.Exchange) and (item.phase, item.round) == self.exit_after:
                log.warning("fault drill: leaving the fleet after %s %d", item.phase, item.round)
                time.sleep(0.3)  # what it sent gets out before its liveliness tokens go
                self._stop.set()
                raise Stopped()

    def _absorb(self, m: MissionProtocol) -> None:
        """The protocol's counters become the agent's (under the lock)."""
        for reason, n in m.invalid.items():
            self.counters.invalid[reason] += n
        for reason, n in m.dropped.items():
            self.counters.dropped[reason] += n
        self.counters.timeouts += m.timeouts
        m.invalid.clear()
        m.dropped.clear()
        m.timeouts = 0

    def _decided(self, m: MissionProtocol, done: wire.Done) -> None:
        t = self.last_timings = dict(done.timings)
        self._rejoin = False
        with self._wake:
            self._last_goals = m.goals
            g = m.goals
            replan = self._replans.get(g.mission) if g.base is not None else None
            self._standing = replan or wire.Replan(g.fleet, self.cfg.ground_station, g, 0, "", ())
            self._standing_participants = frozenset(m.participants)
            self.replan_info = None if replan is None else {
                "base": g.base, "generation": g.generation, "reason": g.reason, "proposer": g.proposer,
                "proposed_at": replan.proposed_at, "decided_at": done.timings.get("decided"),
                "previous_goal": self.goal_id, "goal": done.goal_id}
            # Robots lost while this mission ran: their goals are re-assigned next.
            for r in m.participants:
                if r in self._departed and r != self.id and self.cfg.reassign.on_loss:
                    self._triggers.append((time.monotonic(), f"lost {r}"))
            self._record_assignment(done.mission, self.id, done.goal, done.cost, m.goals)
            for robot, claim in m.final[self.plan.last_phase()].items():  # neighbours that decided before us
                self._record_assignment(done.mission, robot, claim.fields["goal"], claim.fields["cost"], m.goals)
            self._hear_last = m.hear or frozenset()
            self._absorb(m)
        self.goal, self.goal_id = (done.goal, done.goal_id) if done.goal >= 0 else (None, None)
        self._flight = (m.goals.mission, m.goals, m.flight)
        if self.vehicle_lost is not None:  # lost while it ran: its goal is the others' now
            self.goal, self.goal_id, self._flight = None, None, None
            self.status, self.refusal = "vehicle_lost", self.vehicle_lost
            return
        choice = m.goals.ids[done.choice] if done.choice >= 0 else "none"
        log.info("mission %s: goal %s (%s choice %s) after %d exchanges (%d resolution rounds), %.1f ms",
                 m.goals.mission, done.goal_id, m.plan.method, choice, done.exchanges, t["resolve_rounds"],
                 t["total_ms"])
        self._fly_or_hold(m.goals, done.goal)
        if m.refusal:  # it took no part: held, and the state says why
            self.status, self.refusal = "goal_refused", m.refusal

    def _fly_or_hold(self, goals: wire.GoalSet, goal: int) -> None:
        """Fly to the goal decided, or hold where we are when no goal is left for this robot."""
        if goal >= 0:
            self._fly(goals.positions[goal])
            return
        self.status = "no_goal"
        self._hold_here()

    def _hold_here(self) -> None:
        try:
            self.autopilot.hold()
        except Exception as exc:  # a refusing autopilot must not stop the agent
            log.error("autopilot refused hold: %s", exc)

    # ------------------------------------------------------------------ main loop

    def run(self, zenoh_config) -> None:
        import zenoh

        fleet = self.cfg.fleet
        with zenoh.open(zenoh_config) as session:
            self.session = session
            # Listen to every version of our fleet's keys so that a peer speaking another version
            # is counted as such instead of being invisible.
            subs = [session.declare_subscriber(f"fleet/*/{fleet}/gs/*", self._on_control),
                    # Re-plans proposed by other robots (ours are handled at once).
                    session.declare_subscriber(f"fleet/*/{fleet}/replan/*", self._on_control,
                                               allowed_origin=zenoh.Locality.REMOTE),
                    # Our own publications need no decoding: remote ones only.
                    session.declare_subscriber(f"fleet/*/{fleet}/mission/**", self._on_mission,
                                               allowed_origin=zenoh.Locality.REMOTE),
                    # Exchanges addressed to this robot by its neighbours (neighbour-scoped traffic).
                    session.declare_subscriber(f"fleet/*/{fleet}/to/{self.id}/**", self._on_mission,
                                               allowed_origin=zenoh.Locality.REMOTE),
                    session.declare_subscriber(wire.flight_key(fleet), self._on_state,
                                               allowed_origin=zenoh.Locality.REMOTE)]
            live = self._live = session.liveliness()
            live_subs = [live.declare_subscriber(wire.prefix(fleet) + "/ready/*", self._on_liveliness, history=True),
                         live.declare_subscriber(wire.prefix(fleet) + "/alive/*", self._on_liveliness, history=True)]
            queryable = session.declare_queryable(wire.assignment_key(fleet, self.id), self._on_query)
            current = session.declare_queryable(wire.current_key(fleet, self.id), self._on_current)
            dones = session.declare_queryable(wire.done_key(fleet, "*", self.id), self._on_done_query)
            if self._already_running(session, live):
                from fleet.errors import FleetError

                raise FleetError(f"agent {self.id} is already running (its liveliness token is on the network)")
            alive = live.declare_token(wire.alive_key(fleet, self.id))
            ready = None
            try:
                # Two-phase start: declare ready once every robot of the fleet is seen alive (then
                # their subscriptions are known here) or after a grace period for missing ones.
                grace = time.monotonic() + 1.0
                self._pump(grace, lambda: self.fleet_ids <= self.alive_robots)
                if self.vehicle_lost is None:
                    ready = self._ready_token = live.declare_token(wire.ready_key(fleet, self.id))
                if self.status == "starting":
                    self.status = "idle"
                log.info("robot %s ready (fleet %s, %d robots alive)", self.id, fleet, len(self.alive_robots))
                # Every reply, unconsolidated: Zenoh would otherwise keep one per key, and a forged
                # reply on a robot's key could shut out that robot's own.
                session.get(wire.assignment_key(fleet), self._on_reply, timeout=1.0,
                            consolidation=zenoh.ConsolidationMode.NONE)
                while True:
                    if self._pending is not None:
                        try:
                            self._start_mission()
                        except Superseded:
                            continue
                    self._pump(time.monotonic() + self._replan_wait(),
                               lambda: self._pending is not None or self._replan_due())
                    self._maybe_replan()
            except Stopped:
                log.info("robot %s stopping", self.id)
            finally:
                ready = self._ready_token
                for obj in ([ready] if ready else []) + [alive, queryable, current, dones] + live_subs + subs:
                    try:
                        obj.undeclare()
                    except Exception:
                        pass
                self.session = None


DEFAULT_ROUNDS = 5  # L of a method other than dgnn when the fleet config names none


def plan_from_config(cfg: FleetConfig) -> Plan:
    """How this fleet runs its missions: method, rounds, caps and timeouts from the config; the
    DGNN-GA weights when the method uses them (loaded once, before the agent joins the fleet)."""
    from fleet.errors import FleetError
    from fleet.methods import robot_method

    robot_method(cfg.method)  # imported now, not when the first goal set arrives (scipy takes ~1 s)
    options, rounds = {}, cfg.rounds
    if cfg.method in ("dgnn", "dgnn-auction"):
        from fleet.robot import Weights

        weights = options["weights"] = Weights.load(cfg.model)
        if cfg.method == "dgnn":
            options["decode"], options["decode_hops"] = cfg.decode, cfg.decode_hops
            if rounds is not None and rounds != weights.config.rounds:
                raise FleetError(f"the fleet config asks for L = {rounds} rounds but the model "
                                 f"{cfg.model or 'shipped'} has {weights.config.rounds}")
            rounds = weights.config.rounds
            from fleet.methods.dgnn_robot import check_round_budget

            try:  # the largest round message: K = the model's kept goals (fewer only with fewer goals)
                check_round_budget(cfg.msg_bytes, weights.config.edges_per_robot, weights.config.features)
            except ValueError as exc:
                raise FleetError(f"the fleet config's msg_bytes: {exc}") from None
    return Plan(tuple(cfg.robot_ids), cfg.method, DEFAULT_ROUNDS if rounds is None else rounds, cfg.neighbours,
                cfg.barrier_timeout, cfg.round_timeout, options, cfg.exchanges_max, cfg.msg_bytes, cfg.resend_share,
                cfg.refine_rounds)


def serve(cfg: FleetConfig, robot_id: str, zenoh_config, autopilot, plan: Plan,
          exit_after: tuple[str, int] | None = None, drop_rate: float = 0.0) -> None:
    """Run an agent until SIGTERM or SIGINT; the session is always closed on the way out."""
    agent = Agent(cfg, robot_id, autopilot, plan, exit_after, drop_rate)
    previous = {s: signal.signal(s, agent.stop) for s in (signal.SIGTERM, signal.SIGINT)}

    def start_vehicle() -> None:
        # A real vehicle takes seconds to tens of seconds (heartbeat, EKF): the agent is on the
        # network meanwhile and sits missions out until the vehicle reports a position. A link that
        # fails to start is tried again, backing off to 30 s: the vehicle may still be booting.
        wait = 2.0
        while not agent._stop.is_set():
            try:
                autopilot.start()
            except Exception as exc:
                log.error("the autopilot link did not start: %s (trying again in %.0f s)", exc, wait)
                agent.refusal = f"the autopilot link did not start: {exc}"
                agent.status = "autopilot_error"
                if agent._stop.wait(wait):
                    return
                wait = min(30.0, 2 * wait)
                continue
            if agent.status == "autopilot_error":
                agent.status, agent.refusal = "idle", None
            return

    threading.Thread(target=start_vehicle, name="autopilot-start", daemon=True).start()
    try:
        agent.run(zenoh_config)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        try:
            autopilot.close()
        except Exception as exc:
            log.error("closing the autopilot link: %s", exc)
