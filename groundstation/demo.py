"""`fleet demo`: a whole fleet on this machine, from a random goal set to drones at their goals.

One command starts N simulated multicopters (agent.vehicle_sim: real MAVLink 2 on loopback, free
ports), N real `fleet agent start` processes whose MavlinkAutopilot links point at them, and a
ground station. It sends a random goal set, shows live who goes where and how far each drone still
has to fly, and ends with the assignment, E % against the optimum (Hungarian on the same costs)
and the time to arrive.

The instance it saves (`--save-instance`) holds the costs the agents computed themselves, from the
positions they joined the mission with, and the communication graph they used, so that
`fleet assign --method dgnn --rounds L --in FILE` (same model) must give the same assignment.

With --json it prints one object: `assignment` (goal index per robot at decision time, the saved
instance's order), `flown_assignment` and `settled_in_flight` (conflicts left at decision time are
settled when the drones meet on the way), `optimal_cost` (the Hungarian optimum on the same costs),
`gap_percent` (E % of the goals flown, after that settling: None unless every drone flies to a goal
of its own) beside `decision_gap_percent` (E % at decision time, conflicts left settled greedily as
`fleet assign` computes it) and `flown_cost`: the same fields as `fleet goals send --json`;
`round_ms` (each round's duration for the fleet: its slowest robot's), `arrived` and
`arrival_s` per robot (s after the goal set was sent), `seconds` per phase (start, ready, assign,
fly, total, stop), `flight_ideal_s` (the slowest drone's own flight time) and the settings used.

Placement follows fleet.instances.generate: robots and goals >= 1 m apart in a square arena of
2 m x 2 m per point (the scale the model was trained on), centred on the fleet origin; robots on
the ground, goals at a flight altitude.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import secrets
import shutil
import signal
import tempfile
import time
from pathlib import Path

import numpy as np
import typer

from fleet.errors import FleetError

AUTOPILOTS = ("px4", "ardupilot")
MAX_ROBOTS = 100
DEFAULT_DENSITY = 0.5  # D_com of the default communication range: a moderately connected graph
ARRIVAL_TOLERANCE = 0.5  # m from the goal (the autopilot's own goal_tolerance)
CLIMB_FRACTION = 0.6  # climb speed / horizontal speed (the simulator's 3 of 5 m/s)
FENCE_MARGIN = 5.0  # m around the arena
FENCE_HEADROOM = 10.0  # m above the flight altitude
# Generous: a round that times out on a loaded laptop would go on without a neighbour, and the
# result would no longer be what `fleet assign` computes. Live agents answer long before it.
ROUND_TIMEOUT = 2.0
BARRIER_TIMEOUT = 3.0


@dataclasses.dataclass(frozen=True)
class DemoOptions:
    robots: int = 5
    rounds: int = 5
    seed: int | None = None
    comm_range: float | None = None
    autopilot: str = "px4"
    speed: float = 5.0
    altitude: float = 5.0
    arena: float | None = None
    checkpoint: Path | None = None
    save_instance: Path | None = None
    workdir: Path | None = None
    method: str = "dhba"  # fleet.methods.DEFAULT_METHOD

    def check(self) -> None:
        """A user mistake is one clear line, before anything starts."""
        if not 2 <= self.robots <= MAX_ROBOTS:
            raise FleetError(f"--robots must be in 2..{MAX_ROBOTS}, got {self.robots}")
        if self.rounds < 1:
            raise FleetError(f"--rounds must be at least 1, got {self.rounds}")
        from fleet.methods import ROBOT_REGISTRY

        if self.method not in ROBOT_REGISTRY:
            raise FleetError(f"--method must be one the fleet runs ({', '.join(ROBOT_REGISTRY)}), got {self.method!r}")
        if self.autopilot not in AUTOPILOTS:
            raise FleetError(f"--autopilot must be px4 or ardupilot, got {self.autopilot!r}")
        for name, value in (("--speed", self.speed), ("--altitude", self.altitude),
                            ("--comm-range", self.comm_range), ("--arena", self.arena)):
            if value is not None and not (math.isfinite(value) and value > 0):
                raise FleetError(f"{name} must be a positive number, got {value}")
        if self.altitude < 1.0:
            raise FleetError(f"--altitude must be at least 1 m (the autopilot geofence's floor), got {self.altitude}")
        if self.seed is not None and self.seed < 0:
            raise FleetError(f"--seed must be >= 0, got {self.seed}")
        if self.save_instance is not None:
            if self.save_instance.suffix != ".npz":
                raise FleetError(f"--save-instance must name a .npz file, got {self.save_instance}")
            if self.save_instance.is_dir():
                raise FleetError(f"--save-instance {self.save_instance} is a directory")


@dataclasses.dataclass(frozen=True)
class Plan:
    """Where the robots start and where the goals are, in the fleet frame (ENU m)."""

    seed: int
    side: float  # arena side, m
    robot_pos: np.ndarray  # [N, 3], on the ground (z = 0)
    goal_pos: np.ndarray  # [N, 3], at the flight altitude
    comm_range: float


def plan_instance(opts: DemoOptions, seed: int) -> Plan:
    from fleet.instances import AREA_PER_POINT, range_for_density, sample_points

    n = opts.robots
    side = opts.arena if opts.arena is not None else float(math.sqrt(AREA_PER_POINT * 2 * n))
    rng = np.random.default_rng(seed)
    try:
        pts = sample_points(rng, 1, 2 * n, side, 2, 1.0)[0] - side / 2
    except FleetError:
        raise FleetError(f"cannot place {n} robots and {n} goals 1 m apart in a {side:g} m arena: "
                         "give a larger --arena") from None
    robot_pos = np.c_[pts[:n], np.zeros(n)]
    goal_pos = np.c_[pts[n:], np.full(n, opts.altitude)]
    comm_range = opts.comm_range
    if comm_range is None:
        comm_range = float(range_for_density(pts[None, :n], np.array([DEFAULT_DENSITY]))[0])
    return Plan(seed, side, robot_pos, goal_pos, float(comm_range))


def resolve_model(checkpoint: Path | None, rounds: int) -> Path:
    """The model file the agents run: --checkpoint, else a shipped model for L = rounds (no torch here)."""
    from fleet.modelfile import model_for_rounds, read_model_file

    if checkpoint is not None:
        model_rounds = read_model_file(checkpoint).config.rounds
        if model_rounds != rounds:
            raise FleetError(f"{checkpoint} is a model for L = {model_rounds} rounds: pass --rounds {model_rounds}")
        return checkpoint.resolve()
    return model_for_rounds(rounds)


def fleet_geofence(plan: Plan, altitude: float) -> tuple[list[float], list[float]]:
    lo, hi = -plan.side / 2 - FENCE_MARGIN, plan.side / 2 + FENCE_MARGIN
    return [lo, lo, 0.0], [hi, hi, altitude + FENCE_HEADROOM]


def autopilot_entry(vehicle, opts: DemoOptions, plan: Plan, origin) -> dict:
    """The agent's MavlinkAutopilot config for one simulated vehicle, as a real drone's would be:
    the fleet origin, no home_offset (learnt from the vehicle), a geofence around the arena."""
    lo, hi = fleet_geofence(plan, opts.altitude)
    return {"kind": "mavlink", "url": vehicle.agent_url, "system_id": vehicle.system_id,
            "autopilot": opts.autopilot, "origin": list(origin), "takeoff_alt": opts.altitude,
            "speed_max": opts.speed, "goal_tolerance": ARRIVAL_TOLERANCE, "heartbeat_timeout": 15.0,
            "geofence": {"box": {"min": lo[:2], "max": hi[:2]}, "alt_min": 1.0, "alt_max": hi[2]}}


def write_demo_config(workdir: Path, opts: DemoOptions, plan: Plan, vehicles, model: Path, origin) -> Path:
    """groundstation.launch's fleet config (ports, Zenoh file, timeouts) with one MAVLink autopilot
    link per simulated vehicle."""
    from groundstation.launch import write_fleet_config

    lo, hi = fleet_geofence(plan, opts.altitude)
    return write_fleet_config(workdir, plan.robot_pos.tolist(), fleet="demo", model=model,
                              neighbours={"mode": "range", "range": plan.comm_range},
                              round_timeout=ROUND_TIMEOUT, barrier_timeout=BARRIER_TIMEOUT,
                              geofence={"min": lo, "max": hi}, rounds=opts.rounds, method=opts.method,
                              autopilot=[autopilot_entry(v, opts, plan, origin) for v in vehicles])


def start_sim_vehicles(opts: DemoOptions, plan: Plan, origin) -> list:
    """One simulated vehicle per robot, its home (EKF origin) where the robot stands, on free ports."""
    from agent.vehicle_sim import SimVehicle, sim_home

    scheme = "udpin" if opts.autopilot == "px4" else "tcpin"
    vehicles = []
    try:
        for i, pos in enumerate(plan.robot_pos):
            vehicles.append(SimVehicle(autopilot=opts.autopilot, instance=i, url=f"{scheme}:127.0.0.1:0",
                                       home=sim_home(origin, pos), speed=opts.speed,
                                       climb_speed=CLIMB_FRACTION * opts.speed).start())
    except BaseException:
        for v in vehicles:
            v.stop()
        raise
    return vehicles


def agent_costs(positions: np.ndarray, goal_pos: np.ndarray) -> np.ndarray:
    """The cost matrix the agents used: horizontal squared distances (fleet.mission.sq_distances)
    from the position each agent joined with. Altitude is flown, not priced."""
    from fleet.mission import sq_distances

    return np.stack([sq_distances(p, goal_pos) for p in positions])


def costs_match(costs: np.ndarray, reported: list[tuple[int, int, float]]) -> bool:
    """Do the saved costs equal what each agent reported for its goal (the instance is what they priced)?"""
    return all(math.isclose(costs[i, g], c, rel_tol=1e-9, abs_tol=1e-9) for i, g, c in reported)


def adjacency_of(ids: list[str], positions: np.ndarray, neighbours) -> np.ndarray:
    """The communication graph as the agents compute it (fleet.mission.neighbour_graph), diagonal true."""
    from fleet.mission import neighbour_graph

    graph = neighbour_graph(ids, dict(zip(ids, positions.tolist(), strict=True)), neighbours)
    index = {r: i for i, r in enumerate(ids)}
    adj = np.eye(len(ids), dtype=bool)
    for a, others in graph.items():
        for b in others:
            adj[index[a], index[b]] = True
    return adj


def ideal_flight_time(start: np.ndarray, goal: np.ndarray, speed: float) -> float:
    """Climb straight up to the goal's altitude, then fly level to it: the vehicle's own time."""
    climb = max(0.0, float(goal[2] - start[2])) / (CLIMB_FRACTION * speed)
    return climb + float(np.hypot(*(goal[:2] - start[:2]))) / speed


# ---------------------------------------------------------------------------- live view


class QuietView:
    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass

    def show(self, phase: str, rows: list[dict]) -> None:
        pass


class LiveView(QuietView):
    """A table redrawn in place: who goes where, its state and the distance left."""

    def __init__(self):
        from rich.console import Console
        from rich.live import Live

        self.console = Console()
        self.live = Live(console=self.console, refresh_per_second=4, transient=False)

    def __enter__(self):
        self.live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.live.__exit__(*exc)

    def show(self, phase: str, rows: list[dict]) -> None:
        from rich.table import Table

        table = Table(title=phase, title_justify="left")
        for col, justify in (("robot", "left"), ("goal", "left"), ("state", "left"), ("distance left", "right"),
                             ("arrived", "right")):
            table.add_column(col, justify=justify)
        for r in rows:
            dist = r.get("distance")
            arrived = r.get("arrived_s")
            table.add_row(r["robot"], r.get("goal") or "-", r.get("state") or "-",
                          "-" if dist is None else f"{dist:.1f} m",
                          "" if arrived is None else f"[green]{arrived:.1f} s[/green]")
        self.live.update(table)


# ---------------------------------------------------------------------------- the run


@contextlib.contextmanager
def _interrupts_stop_cleanly():
    """Ctrl-C and SIGTERM unwind as KeyboardInterrupt, once: a second one during the shutdown is
    ignored, so that it cannot leave agents (in their own sessions) or vehicles running."""
    signals = (signal.SIGINT, signal.SIGTERM)
    interrupted = []

    def interrupt(*_):
        for s in signals:
            signal.signal(s, signal.SIG_IGN)
        interrupted.append(True)
        raise KeyboardInterrupt

    try:
        previous = {s: signal.signal(s, interrupt) for s in signals}
    except ValueError:  # not the main thread: nothing to install
        yield
        return
    try:
        yield
    finally:
        # Once interrupted the process is on its way out: it stays deaf to both signals, or one
        # that comes while the interpreter shuts down would end it by SIGINT instead of rc 130.
        if not interrupted:
            for s, handler in previous.items():
                signal.signal(s, handler)


def _agent_state(st) -> tuple[str, str | None]:
    """(what the robot is doing, its autopilot error) from its last state message."""
    if st is None:
        return "starting", None
    ap = st.info.get("autopilot", {}) if isinstance(st.info, dict) else {}
    state = ap.get("state") or st.status
    error = ap.get("error") if ap.get("state") == "error" else None
    if st.status in ("goal_refused", "autopilot_error"):
        from groundstation.station import refusal_reason

        error = refusal_reason(st)  # the words `fleet goals send` and `fleet status` use
    return (st.status if state == "idle" else state), error


def _dead_agents(fl) -> str | None:
    for rid, proc in fl.procs.items():
        if proc.poll() is not None:
            tail = fl.log(rid).strip().splitlines()[-5:]
            return f"agent {rid} exited with code {proc.returncode}: " + " | ".join(tail)
    return None


def _failed_links(fl, states: dict) -> str | None:
    """An agent whose autopilot link did not start stays on the network without a vehicle: say why."""
    for rid, st in states.items():
        if st.status == "autopilot_error":
            said = [line for line in fl.log(rid).splitlines() if "autopilot" in line and "ERROR" in line]
            return f"agent {rid}: " + (said[-1].split(" ERROR ", 1)[-1] if said else "its autopilot link did not start")
    return None


def run_demo(opts: DemoOptions, view: QuietView) -> dict:
    """Start everything, run one mission, fly it, stop everything; the result (see `demo`)."""
    from agent import config as fleet_config
    from agent.frames import FleetFrame, GeodeticPoint, VehicleFrame
    from agent.vehicle_sim import DEFAULT_HOME
    from groundstation.launch import launch
    from groundstation.station import GroundStation, flown_gap

    opts.check()
    # The model's L is the mission's only for dgnn; dgnn-auction runs the model's own L first.
    model = resolve_model(opts.checkpoint, opts.rounds) if opts.method == "dgnn" else opts.checkpoint
    if opts.save_instance is not None:
        try:
            opts.save_instance.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise FleetError(f"cannot write --save-instance {opts.save_instance}: {exc.strerror or exc}") from None
    seed = opts.seed if opts.seed is not None else secrets.randbelow(2 ** 31)
    plan = plan_instance(opts, seed)
    origin = DEFAULT_HOME
    fleet_frame = FleetFrame(GeodeticPoint(*origin))
    n = opts.robots
    ids = [f"r{i}" for i in range(n)]
    goal_ids = [f"g{j}" for j in range(n)]
    seconds: dict[str, float] = {}
    out: dict = {"robots": n, "method": opts.method, "rounds": opts.rounds, "seed": seed,
                 "autopilot": opts.autopilot, "speed_m_s": opts.speed, "altitude_m": opts.altitude,
                 "arena_m": round(plan.side, 3), "comm_range": round(plan.comm_range, 4),
                 "checkpoint": None if model is None else str(model), "robot_ids": ids, "goal_ids": goal_ids}
    rows = [{"robot": r} for r in ids]

    workdir = opts.workdir or Path(tempfile.mkdtemp(prefix="fleet-demo-"))
    t0 = time.monotonic()
    vehicles: list = []
    try:
        view.show(f"starting {n} simulated {opts.autopilot} vehicles and {n} agents", rows)
        vehicles = start_sim_vehicles(opts, plan, origin)
        frames = [VehicleFrame(fleet_frame, GeodeticPoint(*v.config.home)) for v in vehicles]
        config_path = write_demo_config(Path(workdir), opts, plan, vehicles, model, origin)
        cfg = fleet_config.load(config_path)
        with GroundStation(cfg, watch_state=True) as gs, \
                launch(workdir, config=config_path, wait=False) as fl:
            seconds["start"] = time.monotonic() - t0

            # Ready: every agent declared ready and reports a position from its autopilot.
            t_ready = time.monotonic()
            deadline = t_ready + 60.0 + 2.0 * n

            def all_ready() -> bool:
                return all(r in gs.ready and r in gs.states and gs.states[r].position is not None for r in ids)

            while not all_ready():
                st, ready = dict(gs.states), set(gs.ready)
                for row in rows:
                    row["state"], _ = _agent_state(st.get(row["robot"]))
                dead = _dead_agents(fl) or _failed_links(fl, st)
                if dead:
                    raise FleetError(dead)
                if time.monotonic() > deadline:
                    late = [r for r in ids if r not in ready or r not in st or st[r].position is None]
                    logs = f"logs in {workdir}/logs" if opts.workdir else "--workdir DIR keeps the agents' logs"
                    raise FleetError(f"agents not ready with a vehicle position after {deadline - t_ready:.0f} s: "
                                     f"{', '.join(late)} ({logs})")
                view.show(f"waiting for the agents: {len(ready & set(ids))}/{n} ready", rows)
                gs.wait(all_ready, 0.25)
            seconds["ready"] = time.monotonic() - t_ready
            time.sleep(0.05)  # as GroundStation.wait_ready: let our subscriptions reach the agents

            # Assign: one goal set, every agent's decision.
            view.show("assigning: DGNN-GA rounds and conflict resolution", rows)
            t_assign = time.monotonic()
            goals = gs.publish_goals(goal_ids, plan.goal_pos)
            timeout = cfg.barrier_timeout + (10 + 2 * n) * cfg.round_timeout + 2.0
            report = gs.collect(goals, set(ids), timeout)
            seconds["assign"] = time.monotonic() - t_assign
            done = dict(gs.done[goals.mission])
            missing = [r for r in ids if r not in done]
            if missing:
                dead = _dead_agents(fl)
                raise FleetError(f"no decision from {', '.join(missing)} within {timeout:.0f} s"
                                 + (f"; {dead}" if dead else ""))
            assignment = np.array([done[r].goal for r in ids], dtype=np.int64)
            positions = np.array([done[r].position for r in ids], dtype=np.float64)
            summary, costs, adjacency = _assignment_summary(ids, goal_ids, done, positions, plan.goal_pos,
                                                            assignment, cfg, report)
            out.update(summary)
            out["robot_pos"] = positions.round(4).tolist()
            if opts.save_instance is not None:
                _save_instance(opts.save_instance, costs, adjacency, positions, plan.goal_pos, plan.comm_range)
                out["instance"] = str(opts.save_instance)
            shared = {goal_ids.index(g) for g in out["conflicts"]}
            for i, row in enumerate(rows):
                g = int(assignment[i])
                row["goal"] = "none" if g < 0 else goal_ids[g] + (" [yellow](shared)[/yellow]" if g in shared else "")

            # Fly: until every vehicle with a goal is there (the simulators' truth), or has failed. The
            # goals follow the agents' states: conflicts left at decision time are settled on the way.
            t_fly = time.monotonic()
            current = {i: int(g) for i, g in enumerate(assignment) if g >= 0}
            targets = {i: plan.goal_pos[g] for i, g in current.items()}
            ideal = max((ideal_flight_time(positions[i], goal, opts.speed) for i, goal in targets.items()),
                        default=0.0)
            fly_deadline = t_fly + 2.0 * ideal + 30.0
            arrival: dict[int, float] = {}
            errors: dict[str, str] = {}
            distance: dict[int, float] = {}
            while True:
                st = dict(gs.states)
                now = time.monotonic()
                for i in list(current):
                    s_i = st.get(ids[i])
                    if s_i is None or s_i.mission != goals.mission:
                        continue
                    g = s_i.goal if s_i.cost is not None else (-1 if s_i.status == "no_goal" else current[i])
                    if g is not None and g != current[i]:
                        arrival.pop(i, None)  # it was at a goal it has given up since
                        if g >= 0:
                            current[i], targets[i] = g, plan.goal_pos[g]
                        else:
                            current.pop(i)
                            targets.pop(i)
                            distance.pop(i, None)
                            rows[i].update(goal="none", state="no_goal", distance=None, arrived_s=None)
                shared_now = {g for g in current.values() if list(current.values()).count(g) > 1}
                for i, goal in targets.items():
                    pos = frames[i].local_ned_to_fleet_enu(vehicles[i].position_ned)
                    distance[i] = float(np.linalg.norm(pos - goal))
                    if i not in arrival and distance[i] <= ARRIVAL_TOLERANCE:
                        arrival[i] = now - t_assign
                    state, error = _agent_state(st.get(ids[i]))
                    if error and i not in arrival:
                        errors[ids[i]] = error
                    label = goal_ids[current[i]] + (" [yellow](shared)[/yellow]" if current[i] in shared_now else "")
                    rows[i].update(goal=label, state="at goal" if i in arrival else state,
                                   distance=distance[i], arrived_s=arrival.get(i))
                flying = [current[i] for i in targets if ids[i] not in errors]
                if all(i in arrival or ids[i] in errors for i in targets) and len(set(flying)) == len(flying):
                    break
                dead = _dead_agents(fl)
                if dead:
                    errors.setdefault("fleet", dead)
                    break
                if now > fly_deadline:
                    break
                view.show(f"flying: {len(arrival)}/{len(targets)} at their goals", rows)
                time.sleep(0.1)
            for i in targets:
                if i not in arrival and ids[i] not in errors:  # the goal it flies to now
                    errors[ids[i]] = (f"not at its goal after {now - t_fly:.0f} s: {distance[i]:.1f} m left, "
                                      f"{rows[i].get('state')}")
            seconds["fly"] = time.monotonic() - t_fly
            seconds["total"] = time.monotonic() - t0
            view.show(f"{len(arrival)}/{n} at their goals", rows)
            flown = np.array([current.get(i, -1) for i in range(n)], dtype=np.int64)
            out["flown_assignment"] = flown.tolist()
            out["settled_in_flight"] = {ids[i]: {"from": goal_ids[int(assignment[i])],
                                                 "to": goal_ids[g] if g >= 0 else None}
                                        for i, g in enumerate(flown.tolist()) if g != assignment[i]}
            gap = flown_gap(costs, flown, np.array(out["optimal_assignment"]))
            out["gap_percent"] = None if gap is None else round(gap, 4)
            out["flown_cost"] = None if gap is None else round(float(costs[np.arange(n), flown].sum()), 4)
            if gap is None:
                out["gap_note"] = "not every drone flies to a goal of its own"
            out["arrived"] = [i in arrival for i in range(n)]
            out["arrival_s"] = [None if i not in arrival else round(arrival[i], 3) for i in range(n)]
            out["distance_left_m"] = [None if i not in distance else round(distance[i], 3) for i in range(n)]
            out["errors"] = errors
            out["flight_ideal_s"] = round(ideal, 3)
            out["overhead_s"] = round(seconds["total"] - ideal, 3)
            t_stop = time.monotonic()
        # Leaving the blocks stopped the agents (SIGTERM) and closed the ground station's session.
    finally:
        for v in vehicles:
            v.stop()
        if opts.workdir is None:
            shutil.rmtree(workdir, ignore_errors=True)
    seconds["stop"] = time.monotonic() - t_stop
    out["seconds"] = {k: round(v, 3) for k, v in seconds.items()}
    return out


def _assignment_summary(ids, goal_ids, done, positions, goal_pos, assignment, cfg, report):
    """The JSON part about the decision, and the costs and graph of the saved instance."""
    from fleet.instances import hungarian
    from fleet.metrics import assignment_cost, gap_percent

    reported = [(i, int(done[r].goal), float(done[r].cost)) for i, r in enumerate(ids) if done[r].goal >= 0]
    costs = agent_costs(positions, goal_pos)
    adjacency = adjacency_of(ids, positions, cfg.neighbours)
    optimal = hungarian(costs[None])
    by_goal: dict[int, list[str]] = {}
    for r, g in zip(ids, assignment.tolist(), strict=True):
        if g >= 0:
            by_goal.setdefault(g, []).append(r)
    rounds_by_robot = {r: list(done[r].timings.get("rounds_ms", [])) for r in ids}
    rounds = max((len(v) for v in rounds_by_robot.values()), default=0)
    # A round is over for the fleet when its slowest robot is done with it.
    round_ms = [max(v[k] for v in rounds_by_robot.values() if len(v) > k) for k in range(rounds)]
    n = len(ids)
    summary = {
        "assignment": assignment.tolist(),
        "dgnn_choice": [int(done[r].choice) for r in ids],
        "optimal_assignment": optimal[0].tolist(),
        "total_cost": round(float(sum(costs[i, g] for i, g in enumerate(assignment) if g >= 0)), 4),
        "optimal_cost": round(float(assignment_cost(costs[None], optimal)[0]), 4),
        # E % as `fleet assign` computes it: conflicts left over are settled greedily. The headline
        # `gap_percent` is what was flown (set after the flight).
        "decision_gap_percent": round(float(gap_percent(costs[None], assignment[None], optimal)[0]), 4),
        "cost_model": "horizontal",
        "costs_match": costs_match(costs, reported),
        "conflicts": {goal_ids[g]: rs for g, rs in by_goal.items() if len(rs) > 1},
        "density": round(float((adjacency.sum() - n) / (n * n - n)), 4),
        "round_ms": round_ms,
        "round_ms_by_robot": rounds_by_robot,
        "round_timeouts": int(sum(done[r].timings.get("timeouts", 0) for r in ids)),
        "resolve_rounds": max(int(done[r].timings.get("resolve_rounds", 0)) for r in ids),
        "assignment_ms": report.get("assignment_ms"),
    }
    return summary, costs, adjacency


def _save_instance(path: Path, costs, adjacency, robot_pos, goal_pos, comm_range: float) -> None:
    from fleet.instances import Instances

    try:
        Instances(costs[None], adjacency[None], robot_pos[None], goal_pos[None]).save(
            path, comm_range=np.array([comm_range]))
    except OSError as exc:
        raise FleetError(f"cannot write --save-instance {path}: {exc.strerror or exc}") from None


# ---------------------------------------------------------------------------- the command


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)


def demo(
    robots: int = typer.Option(5, "--robots", "-n", help="drones (simulated vehicles and agents)"),
    rounds: int = typer.Option(5, "--rounds", "-L", help="the method's rounds L (dgnn: the model's)"),
    method: str = typer.Option("dhba", "--method", "-m", help="the assignment method the agents run: the fleet's "
                               "default (see the README), or dgnn, cbaa, lh, dcapt, auction, dgnn-auction"),
    seed: int | None = typer.Option(None, help="seed of the positions and goals (default: random, printed)"),
    comm_range: float | None = typer.Option(
        None, "--comm-range", help=f"radio range in m (default: the range of a graph with {DEFAULT_DENSITY:.0%} "
                                   "of all links)"),
    autopilot: str = typer.Option("px4", help="px4 (OFFBOARD over UDP) or ardupilot (GUIDED over TCP)"),
    speed: float = typer.Option(5.0, help="vehicle speed in m/s (climb: 60 % of it)"),
    altitude: float = typer.Option(5.0, help="flight altitude of the goals in m (also the takeoff altitude)"),
    arena: float | None = typer.Option(None, help="side of the square arena in m (default: 2 m x 2 m per robot "
                                                  "and goal, as the training instances)"),
    checkpoint: Path | None = typer.Option(None, help="model file (default: the shipped model for L rounds)"),
    save_instance: Path | None = typer.Option(
        None, "--save-instance", help="write the instance flown (costs, adjacency, robot_pos, goal_pos) to this .npz"),
    workdir: Path | None = typer.Option(None, help="keep the fleet config and the agents' logs here"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON object instead of the live view"),
) -> None:
    """Simulate a whole fleet here: N MAVLink vehicles, N agents, a ground station, one random goal set.

    Shows who goes where live, then the assignment, E % against the optimum and the time to arrive.
    Check the result with `fleet assign --method dgnn --in FILE` on the --save-instance file.
    """
    opts = DemoOptions(robots, rounds, seed, comm_range, autopilot, speed, altitude, arena, checkpoint,
                       save_instance, workdir, method)
    opts.check()
    try:
        with _interrupts_stop_cleanly():
            view = QuietView() if as_json else LiveView()
            with view:
                result = run_demo(opts, view)
    except KeyboardInterrupt:
        typer.secho("interrupted: the agents and the simulated vehicles were stopped", err=True)
        raise typer.Exit(130) from None
    if as_json:
        typer.echo(json.dumps(result))
    else:
        _print_summary(result)
    if not all(result["arrived"]):
        raise typer.Exit(1)


def _print_summary(result: dict) -> None:
    from rich.console import Console

    from groundstation.station import gap_line

    console = Console()
    console.print()  # the live table may end without a newline when stdout is not a terminal
    s = result["seconds"]
    arrived = sum(result["arrived"])
    goals = result["goal_ids"]
    console.print("assignment: " + ", ".join(
        f"{r} -> {goals[g] if g >= 0 else 'none'}" for r, g in zip(result["robot_ids"], result["assignment"],
                                                                    strict=True)))
    # The same line as `fleet goals send`: E % of what was flown, beside E % at decision time.
    console.print(gap_line(result) + f"; {len(result['conflicts'])} conflict(s) left at decision time")
    if result.get("settled_in_flight"):
        console.print("settled in flight: " + ", ".join(f"{r} {m['from']} -> {m['to'] or 'none'}"
                                                        for r, m in result["settled_in_flight"].items()))
    console.print(f"{result['rounds']} rounds over a radio range of {result['comm_range']:.2f} m "
                  f"(density {100 * result['density']:.0f} %): "
                  + ", ".join(f"{ms:.0f}" for ms in result["round_ms"]) + " ms per round; whole assignment "
                  + (f"{result['assignment_ms']:.0f} ms" if result.get("assignment_ms") is not None else "n/a"))
    last = max((t for t in result["arrival_s"] if t is not None), default=None)
    console.print(f"{arrived}/{result['robots']} arrived" + (f", the last {last:.1f} s after the goals were sent"
                                                             if last is not None else "")
                  + f" (ideal flight {result['flight_ideal_s']:.1f} s)")
    console.print("phases: " + ", ".join(f"{k} {v:.1f} s" for k, v in s.items()) + f"; seed {result['seed']}")
    for robot, why in result["errors"].items():
        console.print(f"[red]{robot}: {why}[/red]")
    if result.get("instance"):
        console.print(f"instance saved to {result['instance']}: check with `fleet assign --method dgnn --rounds "
                      f"{result['rounds']} --in {result['instance']} --out OUT.npz`")
