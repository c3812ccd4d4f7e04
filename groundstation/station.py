"""The ground station's side of the protocol: start missions, collect decisions, watch the fleet.

It is a Zenoh peer like the agents (its own certificate when the fleet uses mTLS). It decides
nothing: it publishes a goal set and reports what the agents decided.
"""

from __future__ import annotations

import collections
import secrets
import threading
import time

import numpy as np

from agent.config import FleetConfig
from agent.transport import zenoh_config
from fleet import wire
from fleet.errors import FleetError
from fleet.mission import sq_distances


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
        self.joins: dict[str, dict[str, wire.Join]] = collections.defaultdict(dict)
        self.invalid = 0
        self.session = None
        self._decls: list = []

    def __enter__(self) -> GroundStation:
        import zenoh

        self.session = zenoh.open(zenoh_config(self.cfg, self.cfg.ground_station, self._listen))
        try:
            p = wire.prefix(self.cfg.fleet)
            self._decls.append(self.session.declare_subscriber(p + "/mission/*/done/*", self._on_sample))
            self._decls.append(self.session.declare_subscriber(p + "/mission/*/join/*", self._on_sample))
            if self._watch_state:
                self._decls.append(self.session.declare_subscriber(wire.state_key(self.cfg.fleet), self._on_sample))
            self._decls.append(self.session.liveliness().declare_subscriber(
                wire.ready_key(self.cfg.fleet), self._on_live, history=True))
        except BaseException:
            self.session.close()
            raise
        return self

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
            msg = wire.decode(key, sample.payload.to_bytes())
        except wire.WireError:
            with self._cond:
                self.invalid += 1
            return
        with self._cond:
            if isinstance(msg, wire.Done):
                self.done[msg.mission][msg.robot] = msg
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
                self.ready.add(robot)
                self.left.pop(robot, None)
            else:
                self.ready.discard(robot)
                self.left[robot] = time.time()
            self._cond.notify_all()

    def wait(self, pred, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(pred, timeout)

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

        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK,
                         priority=zenoh.Priority.REAL_TIME, express=True)

    def publish_goals(self, ids: list[str], positions: np.ndarray, mission: str | None = None) -> wire.GoalSet:
        positions = np.asarray(positions, dtype=np.float64)
        check_geofence(self.cfg, ids, positions)
        goals = wire.GoalSet(self.cfg.fleet, mission or new_mission_id(), time.time(), tuple(ids), positions)
        self._put(wire.goals_key(self.cfg.fleet), wire.encode(goals))
        return goals

    def collect(self, goals: wire.GoalSet, robots: set[str], timeout: float) -> dict:
        """Wait for the decision of every robot in `robots` (or its departure), then report."""
        mid = goals.mission

        def settled() -> bool:
            done, joins = self.done[mid], self.joins[mid]
            return all(r in done or r not in self.ready or (r in joins and joins[r].sit_out) for r in robots)

        self.wait(settled, timeout)
        with self._cond:
            done = dict(self.done[mid])
            joins = dict(self.joins[mid])
            ready = set(self.ready)
        if len(done) < len(robots):  # our subscription may have missed some: ask the agents
            for robot, entry in self.query_assignment(mid).items():
                if robot not in done and robot in robots:
                    done[robot] = entry
        return report(self.cfg, goals, robots, done, joins, ready, goals.issued_at)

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
        return result

    def query_assignment(self, mission: str | None = None, timeout: float = 1.0) -> dict:
        """{robot: Done-like entry} from the agents' assignment queryables (the last mission)."""
        out: dict = {}
        try:
            replies = self.session.get(wire.assignment_key(self.cfg.fleet), timeout=timeout)
            for reply in replies:
                try:
                    rep = wire.decode_assignment(reply.ok.payload.to_bytes())
                except Exception:
                    continue
                if mission is not None and rep["mission"] != mission:
                    continue
                for robot, entry in rep["table"].items():
                    out.setdefault(robot, entry)
        except Exception:
            pass
        return out

    def send_command(self, command: str, robots: list[str] | None) -> wire.Command:
        cmd = wire.Command(self.cfg.fleet, command, None if robots is None else tuple(robots), time.time(),
                           secrets.token_hex(4))
        self._put(wire.command_key(self.cfg.fleet), wire.encode(cmd))
        return cmd


def report(cfg: FleetConfig, goals: wire.GoalSet, robots: set[str], done: dict, joins: dict, ready: set[str],
           sent: float) -> dict:
    """The assignment table, conflicts, total cost and the gap to the Hungarian optimum."""
    from scipy.optimize import linear_sum_assignment

    rows = []
    decided = {}
    for robot in sorted(robots | set(done), key=lambda r: cfg.index(r) if r in cfg.robot_ids else 1 << 30):
        d = done.get(robot)
        if isinstance(d, wire.Done):
            decided[robot] = d
            rows.append({"robot": robot, "goal": d.goal_id, "goal_index": d.goal,
                         "cost": None if d.goal < 0 else round(d.cost, 4),
                         "dgnn_choice": goals.ids[d.choice], "position": list(d.position),
                         "ms": d.timings.get("total_ms"), "timeouts": d.timings.get("timeouts", 0)})
        elif isinstance(d, dict):  # from the queryable: no position or timings
            rows.append({"robot": robot, "goal": d.get("goal_id"), "goal_index": d.get("goal"),
                         "cost": d.get("cost"), "dgnn_choice": None, "position": None, "ms": None, "timeouts": None})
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
    out = {"mission": goals.mission, "goals": len(goals.ids), "robots": len(robots), "decided": len(done),
           "assignment": rows, "conflicts": conflicts, "missing": missing, "total_cost": round(total, 4)}
    # The optimum over the robots that decided, from the positions they reported.
    if decided:
        ids = list(decided)
        pos = np.array([decided[r].position for r in ids])
        costs = np.stack([sq_distances(p, goals.positions) for p in pos])  # what the agents priced
        r_idx, c_idx = linear_sum_assignment(costs)
        best = float(costs[r_idx, c_idx].sum())
        got = [decided[r].goal for r in ids]
        complete = all(g >= 0 for g in got) and not conflicts
        out["optimal_cost"] = round(best, 4)
        if complete:
            got_cost = float(sum(costs[i, g] for i, g in enumerate(got)))
            out["gap_percent"] = round(100.0 * (got_cost - best) / max(best, 1e-12), 3)
        else:
            out["gap_percent"] = None  # conflicts or unassigned robots: the gap is not a fair number
        arrived = [d.timings.get("arrived") for d in decided.values() if d.timings.get("arrived")]
        dec = [d.timings.get("decided") for d in decided.values() if d.timings.get("decided")]
        if arrived and dec:
            out["assignment_ms"] = round(1000 * (max(dec) - min(arrived)), 3)
        out["round_trip_ms"] = round(1000 * (time.time() - sent), 1)
    return out


def check_enough_goals(goal_count: int, robot_count: int) -> None:
    if goal_count < robot_count:
        raise FleetError(f"fewer goals ({goal_count}) than robots ({robot_count}): not supported "
                         "(every robot needs a goal of its own)")


def check_geofence(cfg: FleetConfig, ids, positions: np.ndarray) -> None:
    """Goals outside the fleet geofence are refused before they are published (the agents refuse them too)."""
    outside = [str(g) for g, p in zip(ids, positions, strict=True) if not cfg.inside_geofence(p)]
    if outside:
        raise FleetError(f"{len(outside)} goal(s) outside the fleet geofence {list(cfg.geofence_min)} .. "
                         f"{list(cfg.geofence_max)}: {', '.join(outside[:5])}")
