"""The ground station's side of the protocol: start missions, collect decisions, watch the fleet.

It is a Zenoh peer like the agents (its own certificate when the fleet uses mTLS). It decides
nothing: it publishes a goal set and reports what the agents decided.

Any number of ground-station processes run at once (`fleet status --watch` in one window,
`fleet land` in another): the first takes the config's `listen` endpoint, the others a free port
on the same address (they connect to the robots' endpoints, so they need none of their own).

E % (the optimality gap of the paper's eq. 16) is reported twice, the same way by `fleet goals
send` and `fleet demo`: at decision time (conflicts left over settled greedily, as `fleet assign`
computes it) and for the goals actually flown after the robots settled their conflicts in flight.
Both are measured against the optimum: the Hungarian assignment on the same costs.
"""

from __future__ import annotations

import collections
import secrets
import threading
import time

import numpy as np

from agent import signing
from agent.config import FleetConfig, coordinates_error, endpoint_port
from agent.transport import zenoh_config, zenoh_error
from fleet import wire
from fleet.errors import FleetError
from fleet.mission import sq_distances

# What a robot does once it has decided (its state then names the mission): flying, or why not.
AFTER_DECISION = ("flying", "waiting_link", "goal_refused", "autopilot_error", "no_goal", "holding", "landing",
                  "returning")
REFUSED = ("goal_refused", "autopilot_error")
COMMAND_STATUS = {"land": "landing", "hold": "holding", "rtl": "returning"}  # the agent's status once done
RESEND_S = 0.25  # a command not yet confirmed is sent again (a put can be lost; agents treat it as idempotent)
# The robots of one mission decide within a second or two of each other (the same exchanges), so a
# decision still missing this long after the first arrived was most likely lost on the way: the
# station asks that robot's agent for it, and again every QUERY_EVERY_S. Before any decision is in,
# it asks every QUERY_IDLE_S (a subscription that missed them all).
QUERY_AFTER_FIRST_S = 2.0
QUERY_EVERY_S = 3.0
QUERY_IDLE_S = 10.0


def new_mission_id() -> str:
    return f"m{int(time.time() * 1000)}-{secrets.token_hex(3)}"


class GroundStation:
    """A Zenoh session of the ground station; use as a context manager (the session is closed)."""

    def __init__(self, cfg: FleetConfig, listen: tuple[str, ...] | None = None, watch_state: bool = False):
        self.cfg = cfg
        self._listen = listen
        self._watch_state = watch_state
        self._cond = threading.Condition()
        self.ready: set[str] = set()
        self.left: dict[str, float] = {}  # robot -> when its ready token went away
        self.states: dict[str, wire.State] = {}
        self.state_seen: dict[str, float] = {}
        self.done: dict[str, dict[str, wire.Done]] = collections.defaultdict(dict)
        self.first_done: dict[str, float] = {}  # mission -> when its first decision came in (monotonic)
        self.joins: dict[str, dict[str, wire.Join]] = collections.defaultdict(dict)
        self.invalid = 0
        self.invalid_by_reason: collections.Counter = collections.Counter()
        self.session = None
        self._decls: list = []
        self.keys = signing.load(cfg, cfg.ground_station)  # None: the fleet does not sign
        self._members = set(cfg.robot_ids)
        self._issued = 0.0  # issued_at of our last goal set or command: each later one is strictly later

    def __enter__(self) -> GroundStation:
        self.session = self._open()
        try:
            p = wire.prefix(self.cfg.fleet)
            self._decls.append(self.session.declare_subscriber(wire.done_keys(self.cfg.fleet), self._on_sample))
            self._decls.append(self.session.declare_subscriber(p + "/mission/*/join/*", self._on_sample))
            if self._watch_state:
                self._decls.append(self.session.declare_subscriber(wire.state_key(self.cfg.fleet), self._on_sample))
            self._decls.append(self.session.liveliness().declare_subscriber(
                wire.ready_key(self.cfg.fleet), self._on_live, history=True))
        except BaseException:
            self.session.close()
            raise
        return self

    def _open(self):
        """The session; when another ground station holds the config's listen port (or this machine
        does not have its address), a free port on the same address, else no listen endpoint."""
        import zenoh

        listen = self.cfg.ground_station_listen if self._listen is None else self._listen
        tries = [tuple(listen)]
        if listen:
            tries += [tuple(_any_port(e) for e in listen), ()]
        for i, attempt in enumerate(tries):
            try:
                return zenoh.open(zenoh_config(self.cfg, self.cfg.ground_station, attempt))
            except zenoh.ZError as exc:
                if "listener" in str(exc).lower() and i + 1 < len(tries):
                    continue
                raise FleetError(f"cannot open the ground station's Zenoh session: {zenoh_error(exc)}") from None
        raise AssertionError("unreachable")

    def __exit__(self, *exc) -> None:
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:
                pass
        self.session.close()

    # callbacks run on zenoh threads: decode (pure, fast) and notify
    def _on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            k = wire.parse_key(key)
            if k.robot not in self._members:  # decisions of ids outside the fleet are no decisions
                raise wire.WireError("unknown_sender", f"robot {k.robot!r} is not in the fleet")
            payload = sample.payload.to_bytes()
            if self.keys is not None:
                self.keys.check(key, payload, sample.attachment, k.robot)
            msg = wire.decode(key, payload, k)
        except wire.WireError as exc:
            with self._cond:
                self.invalid += 1
                self.invalid_by_reason[exc.reason] += 1
            return
        with self._cond:
            if isinstance(msg, wire.Done):
                self.done[msg.mission][msg.robot] = msg
                self.first_done.setdefault(msg.mission, time.monotonic())
            elif isinstance(msg, wire.Join):
                self.joins[msg.mission][msg.robot] = msg
            elif isinstance(msg, wire.State):
                self.states[msg.robot] = msg
                self.state_seen[msg.robot] = time.time()
            self._cond.notify_all()

    def _on_live(self, sample) -> None:
        import zenoh

        robot = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self._mark_ready({robot})
            else:
                self.ready.discard(robot)
                self.left[robot] = time.time()
            self._cond.notify_all()

    def _mark_ready(self, robots: set[str]) -> None:
        """Robots seen ready (under the lock)."""
        self.ready |= robots
        for robot in robots:
            self.left.pop(robot, None)

    def wait(self, pred, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(pred, timeout)

    def query_ready(self, timeout: float = 1.0) -> set[str]:
        """Ask the network for the ready tokens and add those our subscription has not reported;
        returns the robots added. At 50 peers whose mesh is still forming, the subscription missed
        a token now and then (seen: 3 agents ready in their logs, never ready here for 160 s)."""
        found = set()
        for reply in self.session.liveliness().get(wire.ready_key(self.cfg.fleet), timeout=timeout):
            sample = reply.ok
            if sample is not None:
                found.add(str(sample.key_expr).rsplit("/", 1)[-1])
        with self._cond:
            added = (found & self._members) - self.ready
            if added:
                self._mark_ready(added)
                self._cond.notify_all()
        return added

    def query_done(self, mission: str, robots=None, timeout: float = 2.0) -> set[str]:
        """Ask the agents for their decisions of `mission` and add those our subscription has not
        reported; returns the robots added. `robots`: ask only these robots' agents (one query each,
        all at once), not the whole fleet. The replies are the decisions as published, checked as
        any other (fleet member, signature, schema). At 50 peers on two cores the subscription missed
        14 decisions of one mission that their agents had logged (links dropped and re-made under
        load), and the demo waited for them in vain."""
        import zenoh

        with self._cond:
            before = set(self.done[mission])
        who = ["*"] if robots is None else sorted(set(robots) & self._members - before)
        try:
            pending = [self.session.get(wire.done_key(self.cfg.fleet, mission, r), timeout=timeout,
                                        consolidation=zenoh.ConsolidationMode.NONE) for r in who]
            for replies in pending:
                for reply in replies:
                    if reply.ok is not None:
                        self._on_sample(reply.ok)
        except Exception:  # a session closing under us: nothing found
            pass
        with self._cond:
            return set(self.done[mission]) - before

    def await_decisions(self, mission: str, waiting, timeout: float) -> set[str]:
        """Wait until `waiting()` (the robots whose decision is still out, called under the lock)
        is empty, or `timeout` s. Decisions the subscription missed are asked for: from the robots
        still out QUERY_AFTER_FIRST_S after the mission's first decision came in, then every
        QUERY_EVERY_S; from the whole fleet every QUERY_IDLE_S while none is in; once more at the
        end. Returns the robots whose decision came by a query."""
        start = time.monotonic()
        deadline, last_query, found = start + timeout, start, set()
        while True:
            if self.wait(lambda: not waiting(), max(0.0, min(0.5, deadline - time.monotonic()))):
                return found
            now = time.monotonic()
            with self._cond:
                first = self.first_done.get(mission)
                out = set(waiting())
            if now >= deadline:
                return found | self.query_done(mission, out)
            due = (last_query + QUERY_IDLE_S if first is None
                   else max(first + QUERY_AFTER_FIRST_S, last_query + QUERY_EVERY_S))
            if now >= due:
                found |= self.query_done(mission, None if first is None else out)
                last_query = time.monotonic()

    def wait_ready(self, robots: list[str] | None = None, timeout: float = 10.0) -> set[str]:
        """Wait until `robots` (default: the whole fleet) are ready; returns who is."""
        want = set(robots if robots is not None else self.cfg.robot_ids)
        self.wait(lambda: want <= self.ready, timeout)
        # Seeing their tokens means we know their subscriptions; give ours a moment to reach them.
        time.sleep(0.05)
        with self._cond:
            return set(self.ready)

    # ------------------------------------------------------------------ missions

    def _put(self, key: str, payload: bytes) -> None:
        import zenoh

        if len(payload) > wire.MAX_PAYLOAD:  # every agent would refuse it: say so, send nothing
            raise FleetError(f"the message on {key} is {len(payload)} bytes; agents accept at most "
                             f"{wire.MAX_PAYLOAD} (1 MiB): send fewer goals")
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK,
                         priority=zenoh.Priority.REAL_TIME, express=True,
                         attachment=None if self.keys is None else self.keys.attach(key, payload))

    def _issued_at(self) -> float:
        """Now, and strictly after our last message: the agents refuse a command that is not newer
        than the last they carried out (a replay), and keep the newest goal set."""
        self._issued = max(time.time(), self._issued + 1e-6)
        return self._issued

    def _reply(self, reply):
        """A query reply's sample, or None when it is an error or its sender cannot be verified."""
        ok = reply.ok
        if ok is None:
            return None
        key, payload = str(ok.key_expr), ok.payload.to_bytes()
        try:
            sender = signing.sender_of(self.cfg, key)
            if sender not in self._members:
                raise wire.WireError("unknown_sender", f"{sender!r} is not in the fleet")
            base_sig = None if self.keys is None else self.keys.check(key, payload, ok.attachment, sender)
        except wire.WireError as exc:
            with self._cond:
                self.invalid += 1
                self.invalid_by_reason[exc.reason] += 1
            return None
        return key, payload, sender, base_sig

    def publish_goals(self, ids: list[str], positions: np.ndarray, mission: str | None = None,
                      priorities=None) -> wire.GoalSet:
        positions = np.asarray(positions, dtype=np.float64)
        if len(ids) != len(positions) or positions.ndim != 2 or positions.shape[1] != 3:
            raise FleetError(f"{len(ids)} goal ids for positions of shape {positions.shape}: one [x, y, z] per goal")
        if not 0 < len(ids) <= wire.MAX_GOALS:
            raise FleetError(f"{len(ids)} goals; a goal set has 1 to {wire.MAX_GOALS}")
        why = coordinates_error(ids, positions)
        if why is not None:
            raise FleetError(f"goal set refused: {why}")
        check_geofence(self.cfg, ids, positions)
        from groundstation.goals import check_message_size

        check_message_size(self.cfg.fleet, list(ids), positions)
        goals = wire.GoalSet(self.cfg.fleet, mission or new_mission_id(), self._issued_at(), tuple(ids), positions,
                             None if priorities is None else np.asarray(priorities, dtype=np.int64))
        self._put(wire.goals_key(self.cfg.fleet), wire.encode(goals))
        return goals

    def collect(self, goals: wire.GoalSet, robots: set[str], timeout: float) -> dict:
        """Wait for the decision of every robot in `robots` (or its departure), then report."""
        mid = goals.mission

        def settled_robot(r: str) -> bool:
            done, joins = self.done[mid], self.joins[mid]
            return r in done or r not in self.ready or (r in joins and joins[r].sit_out)

        self.await_decisions(mid, lambda: [r for r in robots if not settled_robot(r)], timeout)
        members = set(self.cfg.robot_ids)  # a robot of another config on the same key is not ours
        with self._cond:
            done = {r: d for r, d in self.done[mid].items() if r in members}
            joins = {r: j for r, j in self.joins[mid].items() if r in members}
            ready = self.ready & members
        if len(done) < len(robots):  # our subscription may have missed some: ask the agents
            for robot, entry in self.query_assignment(mid).items():
                if robot not in done and robot in robots:
                    done[robot] = entry
        return report(self.cfg, goals, robots & members, done, joins, ready, goals.issued_at)

    def outcomes(self, result: dict, goals: wire.GoalSet, timeout: float) -> dict:
        """What each robot that decided did with its goal, from its first state after deciding
        (needs watch_state): adds each row's `status` (and `error`), and `refused` {robot: reason}
        for goals its agent or autopilot refused."""
        mid = goals.mission
        decided = {r["robot"]: r.get("decided_at") for r in result["assignment"] if r.get("goal_index") is not None}

        def after(robot: str):
            st = self.states.get(robot)
            t = decided[robot]
            if st is None or st.mission != mid or st.status not in AFTER_DECISION or (t is not None and st.time < t):
                return None
            return st

        self.wait(lambda: all(after(r) is not None or r not in self.ready for r in decided), timeout)
        refused = {}
        with self._cond:
            for row in result["assignment"]:
                st = after(row["robot"]) if row["robot"] in decided else None
                if st is None:
                    continue
                row["status"] = st.status
                if st.status in REFUSED:
                    row["error"] = refusal_reason(st)
                    refused[row["robot"]] = row["error"]
        result["refused"] = refused
        _flown_gap(result, goals)
        return result

    def follow_conflicts(self, result: dict, goals: wire.GoalSet, timeout: float) -> dict:
        """Conflicts left at decision time are settled in flight when the robots meet (agent
        `_settle_in_flight`): watch the states (needs watch_state) for up to `timeout` s, until no
        two robots fly to the same goal. Adds `settled_in_flight` {robot: {from, to}} and
        `conflicts_now`, and each changed row's `goal_now`; `conflicts` stays what was decided."""
        mid = goals.mission
        decided = {r["robot"]: r["goal"] for r in result["assignment"] if r.get("goal_index") is not None}

        def now() -> dict[str, str | None]:
            cur = dict(decided)
            for robot in decided:
                st = self.states.get(robot)
                # Only a claim in flight (cost set) for this mission says where the robot goes now.
                if st is not None and st.mission == mid and (st.cost is not None or st.status == "no_goal"):
                    cur[robot] = st.goal_id
            return cur

        def clash(cur: dict) -> dict[str, list[str]]:
            by_goal = collections.defaultdict(list)
            for robot, g in cur.items():
                if g is not None:
                    by_goal[g].append(robot)
            return {g: rs for g, rs in by_goal.items() if len(rs) > 1}

        if result["conflicts"] and timeout > 0:
            self.wait(lambda: not clash(now()), timeout)
        with self._cond:
            cur = now()
        result["settled_in_flight"] = {r: {"from": decided[r], "to": g} for r, g in cur.items() if g != decided[r]}
        result["conflicts_now"] = clash(cur)
        for row in result["assignment"]:
            if row["robot"] in result["settled_in_flight"]:
                row["goal_now"] = cur[row["robot"]]
        _flown_gap(result, goals)
        return result

    def query_assignment(self, mission: str | None = None, timeout: float = 1.0) -> dict:
        """{robot: Done-like entry} from the agents' assignment queryables (the last mission)."""
        import zenoh

        out: dict = {}
        try:
            replies = self.session.get(wire.assignment_key(self.cfg.fleet), timeout=timeout,
                                       consolidation=zenoh.ConsolidationMode.NONE)  # a forged reply shuts none out
            for reply in replies:
                got = self._reply(reply)
                if got is None:
                    continue
                try:
                    rep = wire.decode_assignment(got[1])
                    signing.check_assignment(rep, got[2], self._members)
                except Exception as exc:  # a reply that does not parse, or not its sender's: not ours to trust
                    with self._cond:
                        self.invalid += 1
                        self.invalid_by_reason[getattr(exc, "reason", "schema")] += 1
                    continue
                if mission is not None and rep["mission"] != mission:
                    continue
                for robot, entry in rep["table"].items():
                    out.setdefault(robot, entry)
        except Exception:
            pass
        return out

    def query_current(self, timeout: float = 1.0) -> wire.Replan | None:
        """The fleet's standing mission (the newest any agent serves): the ground station's goal set
        it started from, the re-plan generation and the goals done; None when no robot flies one."""
        import zenoh

        best = None
        try:
            for reply in self.session.get(wire.current_key(self.cfg.fleet), timeout=timeout,
                                          consolidation=zenoh.ConsolidationMode.NONE):
                got = self._reply(reply)
                if got is None:  # an error reply, or one whose sender cannot be verified
                    continue
                try:
                    msg = wire.decode(got[0], got[1])
                    if self.keys is not None and isinstance(msg, wire.Replan):
                        self.keys.check_base(msg.base, got[3])  # goals that we signed, as we signed them
                except Exception:  # a reply that does not parse: not ours to trust
                    continue
                if isinstance(msg, wire.Replan) and msg.fleet == self.cfg.fleet and msg.robot in (
                        set(self.cfg.robot_ids) | {self.cfg.ground_station}):
                    order = (msg.base.issued_at, msg.base.mission, msg.generation, msg.robot)
                    if best is None or order > best[0]:
                        best = (order, msg)
        except Exception:
            pass
        return None if best is None else best[1]

    def send_command(self, command: str, robots: list[str] | None) -> wire.Command:
        cmd = wire.Command(self.cfg.fleet, command, None if robots is None else tuple(robots), self._issued_at(),
                           secrets.token_hex(4))
        self._put(wire.command_key(self.cfg.fleet), wire.encode(cmd))
        return cmd

    def deliver_command(self, command: str, robots: list[str] | None, timeout: float) -> dict:
        """Send `command` to `robots` (None: the whole fleet) and see it carried out: an agent has it
        when its state shows the command's status (landing, holding, returning). Sent as soon as a
        target is ready, again every RESEND_S to those that have not confirmed, for at most
        `timeout` s in all (needs watch_state). -> {delivered: {robot: s after the first send},
        missing: {robot: why}, seconds}."""
        want = list(robots) if robots is not None else list(self.cfg.robot_ids)
        status = COMMAND_STATUS[command]
        t0 = time.monotonic()
        deadline = t0 + timeout
        sent: dict[str, float] = {}  # robot -> first send (monotonic)
        last_send = -float("inf")
        delivered: dict[str, float] = {}
        seen_at: dict[str, float] = {}  # the state arrival time that counts must be after our send
        ids: set[str] = set()  # of the commands we sent
        refused: dict[str, str] = {}

        def ack(robot: str) -> dict | None:
            """The agent's word on one of our commands, when its state carries one (info `command`:
            {id, ok, error}); agents that do not publish it are judged by their status alone."""
            st = self.states.get(robot)
            a = st.info.get("command") if st is not None and isinstance(st.info, dict) else None
            return a if isinstance(a, dict) and a.get("id") in ids else None

        def confirmed(robot: str) -> bool:
            st = self.states.get(robot)
            if st is None or robot not in sent or self.state_seen.get(robot, 0.0) < seen_at[robot]:
                return False
            a = ack(robot)
            if a is not None and a.get("ok") is False:
                refused[robot] = str(a.get("error") or "refused")
                return False
            return st.status == status or (a is not None and a.get("ok") is True)

        while True:
            now = time.monotonic()
            with self._cond:
                ready = set(self.ready)
                for r in want:
                    if r not in delivered and confirmed(r):
                        delivered[r] = round(now - sent[r], 3)
            pending = [r for r in want if r not in delivered and r not in refused and r in ready]
            if len(delivered) + len(refused) == len(want) or now >= deadline:
                break
            new = [r for r in pending if r not in sent]
            if pending and (new or now - last_send >= RESEND_S):
                for r in new:
                    sent[r] = now
                    seen_at[r] = time.time()
                ids.add(self.send_command(command, pending if robots is not None or len(pending) < len(want)
                                          else None).id)
                last_send = now
            self.wait(lambda: any(r not in delivered and r in sent and confirmed(r) for r in want)
                      or bool((self.ready & set(want)) - set(sent)), min(RESEND_S, max(0.0, deadline - now)))
        missing = {}
        for r in want:
            if r in delivered:
                continue
            if r in refused:
                missing[r] = f"refused: {refused[r]}"
            elif r not in ready and r not in sent:
                missing[r] = "not running" if r not in self.left else "its agent left"
            else:
                st = self.states.get(r)
                missing[r] = (f"no confirmation (its state says {st.status!r}; its autopilot may have refused: "
                              "see the agent's log)" if st is not None else "no state seen")
        return {"command": command, "robots": want, "delivered": delivered, "missing": missing,
                "seconds": round(time.monotonic() - t0, 3)}


def report(cfg: FleetConfig, goals: wire.GoalSet, robots: set[str], done: dict, joins: dict, ready: set[str],
           sent: float) -> dict:
    """The assignment table, conflicts, total cost, the optimum and E % (see the module docstring)."""
    rows = []
    decided = {}
    for robot in sorted(robots | set(done), key=lambda r: cfg.index(r) if r in cfg.robot_ids else 1 << 30):
        d = done.get(robot)
        if isinstance(d, wire.Done):
            decided[robot] = d
            rows.append({"robot": robot, "goal": d.goal_id, "goal_index": d.goal,
                         "cost": None if d.goal < 0 else round(d.cost, 4),
                         "dgnn_choice": goals.ids[d.choice] if d.choice >= 0 else None, "position": list(d.position),
                         "method": d.method, "exchanges": d.exchanges,
                         "ms": d.timings.get("total_ms"), "timeouts": d.timings.get("timeouts", 0),
                         "decided_at": d.timings.get("decided")})
        elif isinstance(d, dict):  # from the queryable: no position or timings
            rows.append({"robot": robot, "goal": d.get("goal_id"), "goal_index": d.get("goal"),
                         "cost": d.get("cost"), "dgnn_choice": None, "position": None, "ms": None, "timeouts": None,
                         "decided_at": None})
        else:
            j = joins.get(robot)
            why = "sat out" if j is not None and j.sit_out else ("lost" if robot not in ready else "no answer")
            rows.append({"robot": robot, "goal": None, "goal_index": None, "missing": why})
    missing = {r["robot"]: r["missing"] for r in rows if "missing" in r}
    by_goal = collections.defaultdict(list)
    for r in rows:
        if r.get("goal_index") is not None and r["goal_index"] >= 0:
            by_goal[r["goal"]].append(r["robot"])
    conflicts = {g: rs for g, rs in by_goal.items() if len(rs) > 1}
    total = float(sum(r["cost"] for r in rows if r.get("cost") is not None))
    methods = {d.method for d in decided.values()}
    out = {"mission": goals.mission, "goals": len(goals.ids), "robots": len(robots), "decided": len(done),
           # The method's exchanges and the resolution's together, the most any robot used.
           "method": methods.pop() if len(methods) == 1 else sorted(methods) or None,
           "exchanges": max((d.exchanges for d in decided.values()), default=None),
           "assignment": rows, "conflicts": conflicts, "missing": missing, "total_cost": round(total, 4),
           # Robots that decided no goal and hold where they are (fewer goals than robots: those left over).
           "holding": [r["robot"] for r in rows if r.get("goal_index") is not None and r["goal_index"] < 0],
           "optimal_cost": None, "decision_gap_percent": None, "gap_percent": None}
    # The optimum over the robots that decided, from the positions they reported.
    if decided:
        from fleet.metrics import gap_percent

        ids = list(decided)
        costs, optimal = _costs_and_optimum(np.array([decided[r].position for r in ids]), goals.positions)
        got = np.array([[decided[r].goal for r in ids]])
        out["optimal_cost"] = round(float(_served_cost(costs, optimal)), 4)
        out["decision_gap_percent"] = round(float(gap_percent(costs[None], got, optimal[None])[0]), 3)
        arrived = [d.timings.get("arrived") for d in decided.values() if d.timings.get("arrived")]
        dec = [d.timings.get("decided") for d in decided.values() if d.timings.get("decided")]
        if arrived and dec:
            out["assignment_ms"] = round(1000 * (max(dec) - min(arrived)), 3)
        out["round_trip_ms"] = round(1000 * (time.time() - sent), 1)
        _flown_gap(out, goals)
    return out


def _costs_and_optimum(positions: np.ndarray, goal_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What the agents priced (fleet.mission.sq_distances) and the Hungarian optimum, goal per robot
    (-1 for the robots it leaves holding when they outnumber the goals)."""
    from fleet.instances import hungarian

    costs = np.stack([sq_distances(p, goal_pos) for p in positions])
    return costs, hungarian(costs[None])[0]


def _served_cost(costs: np.ndarray, goals) -> float:
    """The cost of the goals served (one per robot, -1: it holds and costs nothing)."""
    goals = np.asarray(goals, dtype=np.int64)
    return float(np.where(goals >= 0, costs[np.arange(len(goals)), np.maximum(goals, 0)], 0.0).sum())


def flown_gap(costs: np.ndarray, flown, optimal) -> float | None:
    """E % of the goals flown (one per robot, -1 none) against the optimum; None unless every goal
    is flown by one robot of its own, or, with fewer goals than robots, every goal is and the others
    hold (a shared goal counts one goal twice, a goal left out while a robot holds looks cheap)."""
    flown = [int(g) for g in flown]
    served = [g for g in flown if g >= 0]
    if len(set(served)) != len(served) or len(served) < min(len(flown), costs.shape[1]):
        return None
    best = _served_cost(costs, optimal)
    return 100.0 * (_served_cost(costs, flown) - best) / max(best, 1e-12)


def _flown_gap(result: dict, goals: wire.GoalSet) -> None:
    """`gap_percent` of `result`: E % of the goals flown now (after in-flight settling, `goal_now`),
    by the robots that decided; None with `gap_note` saying why when it is not a fair number."""
    rows = [r for r in result["assignment"] if r.get("goal_index") is not None and r.get("position") is not None]
    result["gap_percent"], result["flown_cost"] = None, None
    if not rows:
        result["gap_note"] = "no robot decided"
        return
    index = {g: j for j, g in enumerate(goals.ids)}
    flown = [index.get(r.get("goal_now", r["goal"]), -1) if r.get("goal_now", r["goal"]) is not None else -1
             for r in rows]
    refused = [r["robot"] for r in rows if r.get("status") in REFUSED]
    costs, optimal = _costs_and_optimum(np.array([r["position"] for r in rows]), goals.positions)
    gap = None if refused else flown_gap(costs, flown, optimal)
    if gap is not None:
        result["gap_percent"] = round(gap, 3)
        result["flown_cost"] = round(_served_cost(costs, flown), 4)
        result.pop("gap_note", None)
    elif refused:
        result["gap_note"] = f"not flown: {', '.join(refused)} refused its goal"
    elif len({g for g in flown if g >= 0}) == len([g for g in flown if g >= 0]):  # no goal shared: one left out
        result["gap_note"] = ("a robot has no goal" if len(flown) <= len(goals.ids)
                              else "a goal is left unserved while robots hold")
    else:
        result["gap_note"] = "goals still shared (they are settled in flight when the robots meet; --follow S)"


def refusal_reason(st: wire.State) -> str:
    """Why a robot does not fly its goal, from its state (the agent's own words when it gives them)."""
    info = st.info if isinstance(st.info, dict) else {}
    ap = info.get("autopilot") if isinstance(info.get("autopilot"), dict) else {}
    why = info.get("error") or ap.get("error")
    if why:
        return str(why)
    if st.status == "autopilot_error":
        return "its autopilot refused the goal (the agent gives no reason: see its log)"
    return "the agent refused the goal (see its log)"


def _any_port(endpoint: str) -> str:
    """The same endpoint on a port the OS picks (port 0)."""
    hp = endpoint_port(endpoint)
    if hp is None:
        return endpoint
    head, _, tail = endpoint.partition("/")
    addr, sep, meta = tail.partition("#") if "#" in tail else tail.partition("?")
    host = addr.rpartition(":")[0]
    return f"{head}/{host}:0{sep}{meta}"


def check_enough_goals(goal_count: int, robot_count: int) -> None:
    """A goal set needs a goal; with fewer goals than robots the robots left over hold."""
    if goal_count < 1:
        raise FleetError(f"no goals for the {robot_count} robots")


def check_geofence(cfg: FleetConfig, ids, positions: np.ndarray) -> None:
    """Goals outside the fleet geofence are refused before they are published (the agents refuse them too)."""
    outside = [str(g) for g, p in zip(ids, positions, strict=True) if not cfg.inside_geofence(p)]
    if outside:
        raise FleetError(f"{len(outside)} goal(s) outside the fleet geofence {list(cfg.geofence_min)} .. "
                         f"{list(cfg.geofence_max)}: {', '.join(outside[:5])}")


def gap_line(result: dict) -> str:
    """The one line `fleet goals send` and `fleet demo` both print about cost: E % of the goals
    flown, E % at decision time, the optimum they are measured against."""
    opt = result.get("optimal_cost")
    if opt is None:
        return "E % n/a: no robot decided"
    gap, dec = result.get("gap_percent"), result.get("decision_gap_percent")
    flown = (f"E = {gap:.2f} % for the goals flown (cost {result['flown_cost']:.2f})" if gap is not None
             else f"E n/a for the goals flown ({result.get('gap_note', 'not known')})")
    return (f"{flown}; E = {dec:.2f} % at decision time (conflicts left settled greedily, as `fleet assign`); "
            f"optimum {opt:.2f} (Hungarian on the same costs)")
