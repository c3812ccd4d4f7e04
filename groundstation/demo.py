"""`fleet demo`: a whole fleet on this machine, from a random goal set to drones at their goals.

One command starts N simulated multicopters (agent.vehicle_sim: real MAVLink 2 on loopback, free
ports), N real agent daemons (what `fleet agent start` runs) whose MavlinkAutopilot links point at them, and a
ground station. It sends a random goal set, shows live who goes where and how far each drone still
has to fly, and ends with the assignment, E % against the optimum (Hungarian on the same costs)
and the time to arrive.

The instance it saves (`--save-instance`) holds the costs the agents computed themselves, from the
positions they joined the mission with, and the communication graph they used, so that
`fleet assign --method M --rounds L --in FILE` (the method the demo ran, dhba unless `--method`; for
dgnn the same model) must give the same assignment.

With --json it prints one object: `assignment` (goal index per robot at decision time, the saved
instance's order), `flown_assignment` and `settled_in_flight` (conflicts left at decision time are
settled when the drones meet on the way), `optimal_cost` (the Hungarian optimum on the same costs),
`gap_percent` (E % of the goals flown, after that settling: None unless every drone flies to a goal
of its own) beside `decision_gap_percent` (E % at decision time, conflicts left settled greedily as
`fleet assign` computes it) and `flown_cost`: the same fields as `fleet goals send --json`;
`round_ms` (each round's duration for the fleet: its slowest robot's), `arrived` and
`arrival_s` per robot (s after the goal set was sent), `seconds` per phase (start, ready, assign,
fly, total, stop), `flight_ideal_s` (the slowest drone's own flight time) and the settings used.

Faults (`--fault`, repeatable), timed from the moment the goal set is sent: `kill:rK@T` (SIGKILL of
rK's agent: a drone lost, its liveliness token gone), `stop:rK@T+D` (SIGSTOP, SIGCONT D s later: a
frozen companion computer), `reboot:rK@T[+D]` (rK's simulated vehicle reboots, silent D s, default
4), `drop:P` (every agent loses that share of its incoming mission messages). The run then ends when
every live robot is at its goal or holds, once each loss has been re-planned (or given up on), and
the JSON adds `faults` (each with when it was applied and when the ground station saw the robot
go), `replans` (the survivors' follow-up missions, from their states' info `replan`),
`reassignments` (which goal went from whom to whom, when, and the latency from the fault and from
its detection), `goals_served` / `goals_unserved` at the end, and `setpoint_gaps` (the longest pause
in the setpoint stream of each robot whose goal a re-plan left alone).

`--goals K` sends K goals to N robots (K < N: the robots left over hold). `--vehicles URL...` flies
external autopilots (PX4 or ArduPilot SITL, real drones) instead of the built-in simulated vehicles:
one URL per robot, or a pattern such as `tcp:127.0.0.1:5760+10i` (ports 5760, 5770, ...); the goals
are then placed around where the vehicles report they are.

Placement follows fleet.instances.generate: robots and goals >= 1 m apart in a square arena of
2 m x 2 m per point (the scale the model was trained on), centred on the fleet origin; robots on
the ground, goals at a flight altitude.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import re
import secrets
import shutil
import signal
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import typer

from fleet.errors import FleetError

AUTOPILOTS = ("px4", "ardupilot")
MAX_ROBOTS = 100
DEFAULT_DENSITY = 0.5  # D_com of the default communication range: a moderately connected graph
ARRIVAL_TOLERANCE = 0.5  # m from the goal (the autopilot's own goal_tolerance)
LEFT_GOAL = 1.5  # m: a robot that arrived and is this far from its goal again (a reboot landed it) is not there
CLIMB_FRACTION = 0.6  # climb speed / horizontal speed (the simulator's 3 of 5 m/s)
FENCE_MARGIN = 5.0  # m around the arena
FENCE_HEADROOM = 10.0  # m above the flight altitude
# Generous: a round that times out on a loaded laptop would go on without a neighbour, and the
# result would no longer be what `fleet assign` computes. Live agents answer long before it.
ROUND_TIMEOUT = 2.0  # s an agent waits for a neighbour's exchange; demo_round_timeout beyond CROWDED_FLEET
BARRIER_TIMEOUT = 3.0
# External vehicles: where they stand is only known once they report, after the fleet config (and
# its geofence) is written; they must be within this many metres of the fleet origin.
EXTERNAL_REACH = 200.0
# ArduPilot SITL's default home (CMAC, Canberra); PX4 SITL's is agent.vehicle_sim.DEFAULT_HOME.
ARDUPILOT_SITL_HOME = (-35.363261, 149.165230, 584.0)
# After a robot is seen lost (its token gone), how long the demo waits for the survivors' re-plan
# before it ends without one; and, when the loss is never seen, how long after the fault.
REPLAN_WAIT = 6.0


def demo_link_timeout(robots: int) -> float:
    """The agents' link_timeout for the built-in vehicles: the autopilot config's default up to
    CROWDED_FLEET robots (groundstation.launch), 10 s beyond.
    The vehicles are threads of one process; at 50 on two cores, with 50 agents beside them, a
    vehicle went silent for 3-7 s now and then (measured while a mission refined, before the agents
    were niced: demo_agent_nice). At 3 s
    its agent called the link lost, withdrew its robot and offered it again when a position came:
    every such flap a re-plan of the whole fleet, which loaded the machine more, until the demo
    ended without a decision. A drone with its own autopilot does not go silent for want of CPU."""
    from agent.autopilot.config import AutopilotConfig
    from groundstation.launch import CROWDED_FLEET

    return AutopilotConfig.link_timeout if robots <= CROWDED_FLEET else 10.0


def reboot_silence(robots: int) -> float:
    """The default silence of a reboot fault: 1 s past the agents' link_timeout, a real loss."""
    return demo_link_timeout(robots) + 1.0


def demo_round_timeout(robots: int) -> float:
    """How long an agent waits for a neighbour's exchange: ROUND_TIMEOUT up to CROWDED_FLEET robots
    (groundstation.launch), 5 s beyond.
    At 50 agents on two cores a DGNN-GA round takes up to 1.5 s, and a resolution exchange waited for
    longer than 2 s now and then: the robot went on without that neighbour and the decision parted
    from the batched one. A robot that is gone costs no wait (its liveliness token goes)."""
    from groundstation.launch import CROWDED_FLEET

    return ROUND_TIMEOUT if robots <= CROWDED_FLEET else 5.0


def demo_state_period(robots: int) -> float:
    """How often each agent publishes its state: the fleet config's default (0.25 s) up to
    CROWDED_FLEET robots (groundstation.launch), 1 s beyond.
    At 50 robots on two cores (when the ground station still shared the demo's process with the
    built-in vehicles), 200 states a second reached it faster than it read them, and the decisions
    queued behind them arrived up to 3 min late (a demo waited 190 s for decisions the agents had logged after 12 s,
    another ended after 555 s without 14 of them). The demo's view needs no more than one a second."""
    from agent.config import FleetConfig
    from groundstation.launch import CROWDED_FLEET

    return FleetConfig.state_period if robots <= CROWDED_FLEET else 1.0


def demo_agent_nice(robots: int) -> int:
    """The agents' niceness: 0 up to CROWDED_FLEET robots (groundstation.launch), 10 beyond.
    The vehicles and the ground station stand for hardware of their own; here they share two cores
    with the agents, and at 50 robots, on an equal footing with 50 busy agent processes, the
    vehicles' process got so little CPU that it went silent past the agents' link timeout (the robot
    sat the mission out, the fleet re-planned) and did not answer the demo for 30 s. Niced agents
    still get every cycle the simulated world leaves."""
    from groundstation.launch import CROWDED_FLEET

    return 0 if robots <= CROWDED_FLEET else 10


def detect_wait(robots: int) -> float:
    """How long after a kill or stop the demo waits to see the robot go: past the agents' Zenoh lease
    (groundstation.launch.loopback_lease_ms: 3 s, 10 s beyond CROWDED_FLEET), with room for a loaded host."""
    from groundstation.launch import loopback_lease_ms

    return loopback_lease_ms(robots) / 1000 + 7.0


FAULT_FORMS = {"kill": "kill:rK@T", "stop": "stop:rK@T+D", "reboot": "reboot:rK@T[+D]", "drop": "drop:P"}


class FleetFailed(FleetError):
    """The fleet did not do it (rc 1, not a user mistake): no decision, an agent that died."""


@dataclasses.dataclass(frozen=True)
class Fault:
    """One --fault: `at` s after the goal set is sent; `duration` of a stop or a reboot; `rate` of a drop."""

    kind: str  # kill, stop, reboot, drop
    robot: str | None
    at: float = 0.0
    duration: float | None = None
    rate: float | None = None
    spec: str = ""

    @property
    def end(self) -> float:
        return self.at + (self.duration or 0.0)

    def as_json(self) -> dict:
        out = {"kind": self.kind, "robot": self.robot, "at_s": self.at}
        if self.duration is not None:
            out["duration_s"] = self.duration
        if self.rate is not None:
            out["rate"] = self.rate
        return out


def _finite(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def parse_fault(spec: str, ids: list[str]) -> Fault:
    """`kill:rK@T`, `stop:rK@T+D`, `reboot:rK@T[+D]` or `drop:P`; a FleetError (one line) otherwise."""
    kind, sep, rest = spec.strip().partition(":")
    if kind not in FAULT_FORMS or not sep:
        raise FleetError(f"--fault {spec!r}: expected one of {', '.join(FAULT_FORMS.values())} "
                         "(e.g. kill:r3@2.0: robot r3's agent killed 2 s after the goals are sent)")
    form = FAULT_FORMS[kind]
    if kind == "drop":
        rate = _finite(rest)
        if rate is None or not 0.0 <= rate < 1.0:
            raise FleetError(f"--fault {spec!r}: expected {form} with P the share of mission messages lost, in [0, 1)")
        return Fault("drop", None, rate=rate, spec=spec)
    robot, at_sep, when = rest.partition("@")
    at_text, plus, dur_text = when.partition("+")
    at = _finite(at_text)
    if not robot or not at_sep or at is None or (plus and _finite(dur_text) is None):
        raise FleetError(f"--fault {spec!r}: expected {form} (T, D in seconds)")
    if robot not in ids:
        raise FleetError(f"--fault {spec!r}: no robot {robot!r} (the demo's robots are {ids[0]}..{ids[-1]})")
    if at < 0:
        raise FleetError(f"--fault {spec!r}: the time must be >= 0 s (after the goal set is sent), got {at:g}")
    duration = _finite(dur_text) if plus else None
    if kind == "kill" and plus:
        raise FleetError(f"--fault {spec!r}: a kill lasts: expected {form}")
    if kind == "stop" and not plus:
        raise FleetError(f"--fault {spec!r}: for how long? expected {form} (e.g. stop:{robot}@{at_text}+3)")
    if kind == "reboot" and not plus:
        duration = reboot_silence(len(ids))
    if duration is not None and not duration > 0:
        raise FleetError(f"--fault {spec!r}: the duration must be > 0 s, got {duration:g}")
    return Fault(kind, robot, at, duration, spec=spec)


def parse_faults(specs, ids: list[str], external: bool = False) -> tuple[Fault, ...]:
    faults = tuple(parse_fault(s, ids) for s in specs)
    if sum(f.kind == "drop" for f in faults) > 1:
        raise FleetError("--fault drop:P given more than once: one loss rate for the whole fleet")
    killed = [f.robot for f in faults if f.kind == "kill"]
    twice = sorted({r for r in killed if killed.count(r) > 1})
    if twice:
        raise FleetError(f"--fault kills {twice[0]} twice")
    if len(set(killed)) >= len(ids):
        raise FleetError("--fault kills every robot: at least one must survive")
    if external and any(f.kind == "reboot" for f in faults):
        raise FleetError("--fault reboot needs the built-in simulated vehicles: an external autopilot given by "
                         "--vehicles is rebooted by its own tools")
    return faults


_PATTERN = re.compile(r"^(?P<head>.+:)(?P<port>\d{1,5})\+(?P<step>\d{1,5})i$")


def vehicle_urls(values, n: int) -> list[tuple[str, int]]:
    """--vehicles: (url, MAVLink system id) per robot. Each value is one URL, several (comma or space
    separated), or a pattern HEAD:PORT+STEPi (robot i at PORT + i*STEP); `#K` after a URL or pattern
    gives the vehicles' system id (default: robot i has i + 1, as multi-vehicle SITL numbers them)."""
    from agent.autopilot.config import AutopilotError, parse_url

    pieces: list[str] = []
    for value in values:
        for piece in re.split(r"[\s,]+", value.strip()):
            if re.fullmatch(r"\d+(#\d*)?", piece) and pieces:  # a serial device's baud rate (/dev/ttyUSB0,57600)
                pieces[-1] += "," + piece
            elif piece:
                pieces.append(piece)
    urls: list[tuple[str, int | None]] = []
    for piece in pieces:
        url, hash_, sysid_text = piece.partition("#")
        if hash_ and not (sysid_text.isdigit() and 1 <= int(sysid_text) <= 254):
            raise FleetError(f"--vehicles {piece!r}: the system id after # must be in 1..254")
        sysid = int(sysid_text) if hash_ else None
        m = _PATTERN.match(url)
        if m:
            base, step = int(m["port"]), int(m["step"])
            if step < 1 or base + step * (n - 1) > 65535:
                raise FleetError(f"--vehicles {piece!r}: ports {base}, {base + step}, ... must stay within 65535 "
                                 f"for {n} robots (step >= 1)")
            urls += [(f"{m['head']}{base + step * i}", sysid) for i in range(n)]
            continue
        try:
            parse_url(url, 57600)
        except AutopilotError as exc:
            raise FleetError(f"--vehicles: {exc}") from None
        urls.append((url, sysid))
    if len(urls) != n:
        raise FleetError(f"--vehicles gives {len(urls)} vehicle URL(s) for {n} robots: one per robot "
                         "(or a pattern such as tcp:127.0.0.1:5760+10i), and --robots to match")
    seen = [u for u, _ in urls]
    dup = next((u for u in seen if seen.count(u) > 1), None)
    if dup is not None:
        raise FleetError(f"--vehicles names {dup} twice: one vehicle per robot")
    return [(u, sysid if sysid is not None else i + 1) for i, (u, sysid) in enumerate(urls)]


@dataclasses.dataclass(frozen=True)
class DemoOptions:
    robots: int = 5
    rounds: int = 5
    seed: int | None = None
    comm_range: float | None = None
    autopilot: str | None = None  # px4 for the built-in vehicles; external ones: from their heartbeat
    speed: float = 5.0
    altitude: float = 5.0
    arena: float | None = None
    checkpoint: Path | None = None
    save_instance: Path | None = None
    workdir: Path | None = None
    method: str = "dhba"  # fleet.methods.DEFAULT_METHOD
    goals: int | None = None  # default: one per robot
    faults: tuple[str, ...] = ()
    vehicles: tuple[str, ...] = ()  # external autopilots' URLs (or patterns); empty: built-in simulators
    origin: tuple[float, float, float] | None = None

    @property
    def goal_count(self) -> int:
        return self.robots if self.goals is None else self.goals

    @property
    def external(self) -> bool:
        return bool(self.vehicles)

    @property
    def ids(self) -> list[str]:
        return [f"r{i}" for i in range(self.robots)]

    def check(self) -> None:
        """A user mistake is one clear line, before anything starts."""
        if not 2 <= self.robots <= MAX_ROBOTS:
            raise FleetError(f"--robots must be in 2..{MAX_ROBOTS}, got {self.robots}")
        if self.goals is not None and not 1 <= self.goals <= MAX_ROBOTS:
            raise FleetError(f"--goals must be in 1..{MAX_ROBOTS}, got {self.goals}")
        if self.rounds < 1:
            raise FleetError(f"--rounds must be at least 1, got {self.rounds}")
        from fleet.methods import ROBOT_REGISTRY

        if self.method not in ROBOT_REGISTRY:
            raise FleetError(f"--method must be one the fleet runs ({', '.join(ROBOT_REGISTRY)}), got {self.method!r}")
        if self.autopilot is not None and self.autopilot not in AUTOPILOTS:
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
        parse_faults(self.faults, self.ids, self.external)
        if self.external:
            vehicle_urls(self.vehicles, self.robots)
        if self.origin is not None:
            from agent.frames import FrameError, GeodeticPoint

            try:
                GeodeticPoint(*self.origin)
            except (FrameError, TypeError) as exc:
                raise FleetError(f"--origin: {exc}") from None

    def fleet_origin(self) -> tuple[float, float, float]:
        """The fleet frame's origin: --origin, else the home of the SITL the vehicles are (built-in: PX4's)."""
        from agent.vehicle_sim import DEFAULT_HOME

        if self.origin is not None:
            return tuple(self.origin)
        return ARDUPILOT_SITL_HOME if self.external and self.autopilot == "ardupilot" else DEFAULT_HOME


@dataclasses.dataclass(frozen=True)
class Plan:
    """Where the robots start and where the goals are, in the fleet frame (ENU m)."""

    seed: int
    side: float  # arena side, m
    robot_pos: np.ndarray | None  # [N, 3], on the ground (z = 0); None: external vehicles, not known yet
    goal_pos: np.ndarray  # [K, 3], at the flight altitude
    comm_range: float | None  # None: everyone hears everyone (external vehicles without --comm-range)
    reach: float  # m from the fleet origin that the geofence allows


def arena_side(opts: DemoOptions) -> float:
    from fleet.instances import AREA_PER_POINT

    return opts.arena if opts.arena is not None else float(math.sqrt(AREA_PER_POINT * (opts.robots + opts.goal_count)))


def plan_instance(opts: DemoOptions, seed: int) -> Plan:
    from fleet.instances import range_for_density, sample_points

    n, k = opts.robots, opts.goal_count
    side = arena_side(opts)
    if opts.external:  # the goals are placed once the vehicles say where they are (plan_goals_around)
        return Plan(seed, side, None, np.zeros((k, 3)), opts.comm_range, EXTERNAL_REACH)
    rng = np.random.default_rng(seed)
    try:
        pts = sample_points(rng, 1, n + k, side, 2, 1.0)[0] - side / 2
    except FleetError:
        raise FleetError(f"cannot place {n} robots and {k} goals 1 m apart in a {side:g} m arena: "
                         "give a larger --arena") from None
    robot_pos = np.c_[pts[:n], np.zeros(n)]
    goal_pos = np.c_[pts[n:], np.full(k, opts.altitude)]
    comm_range = opts.comm_range
    if comm_range is None:
        comm_range = float(range_for_density(pts[None, :n], np.array([DEFAULT_DENSITY]))[0])
    return Plan(seed, side, robot_pos, goal_pos, float(comm_range), side / 2 + FENCE_MARGIN)


def plan_goals_around(plan: Plan, opts: DemoOptions, robot_pos: np.ndarray) -> Plan:
    """External vehicles: K goals in an arena of the usual size centred on the robots, >= 1 m from them
    and from each other, inside the geofence."""
    k = opts.goal_count
    xy = np.asarray(robot_pos, dtype=np.float64)[:, :2]
    far = float(np.abs(xy).max())
    if far + plan.side / 2 > plan.reach:
        raise FleetError(f"a vehicle reports it is {far:.0f} m from the fleet origin: the demo flies within "
                         f"{plan.reach:.0f} m of it (give --origin LAT,LON,ALT near the vehicles)")
    centre = xy.mean(axis=0)
    rng = np.random.default_rng(plan.seed)
    goals: list[np.ndarray] = []
    for _ in range(20_000):
        p = centre + rng.uniform(-plan.side / 2, plan.side / 2, 2)
        if all(np.linalg.norm(p - q) >= 1.0 for q in [*xy, *goals]):
            goals.append(p)
            if len(goals) == k:
                break
    if len(goals) < k:
        raise FleetError(f"cannot place {k} goals 1 m apart from each other and from the vehicles in a "
                         f"{plan.side:g} m arena: give a larger --arena")
    goal_pos = np.c_[np.array(goals), np.full(k, opts.altitude)]
    return dataclasses.replace(plan, robot_pos=np.asarray(robot_pos, dtype=np.float64), goal_pos=goal_pos)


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
    return [-plan.reach, -plan.reach, 0.0], [plan.reach, plan.reach, altitude + FENCE_HEADROOM]


def sim_rates(robots: int) -> dict[str, float]:
    """Physics, telemetry and setpoint rates (Hz) of the built-in vehicles for a fleet of this size.

    Every built-in vehicle is a thread of one process (agent.vehicle_host), so beyond 10 vehicles the
    rates come down to keep that process at what 10 vehicles at the full rates cost it: at 50, 10 Hz
    physics and 4 Hz telemetry and setpoints (PX4 needs >= 2 Hz of setpoints). At the full rates
    50 vehicles starve each other: some never send a position and the demo stops at its start."""
    share = min(1.0, 10.0 / robots)
    return {"physics_hz": max(10.0, 50.0 * share), "telemetry_hz": max(4.0, 20.0 * share),
            "setpoint_hz": max(4.0, 20.0 * share)}


def sim_offboard_loss_timeout(robots: int) -> float:
    """PX4's COM_OF_LOSS_T of the built-in vehicles: its 1 s default up to CROWDED_FLEET robots
    (groundstation.launch), 5 s beyond.
    A real autopilot has a processor of its own; here 50 agents share two cores with the vehicles,
    and an agent's setpoint thread waits its turn for up to seconds (measured: gaps of 1-6 s at 50
    robots, where the stream is 4 Hz; at 3 s one vehicle in about five runs still failsafed), which
    a drone with its own computer does not see."""
    from groundstation.launch import CROWDED_FLEET

    return 1.0 if robots <= CROWDED_FLEET else 5.0


def autopilot_entry(url: str, system_id: int, autopilot: str, opts: DemoOptions, plan: Plan, origin) -> dict:
    """The agent's MavlinkAutopilot config for one vehicle, as a real drone's would be: the fleet
    origin, no home_offset (learnt from the vehicle), a geofence around the arena."""
    lo, hi = fleet_geofence(plan, opts.altitude)
    rate = {} if opts.external else {"setpoint_hz": sim_rates(opts.robots)["setpoint_hz"],
                                     "link_timeout": demo_link_timeout(opts.robots)}
    return {"kind": "mavlink", "url": url, "system_id": system_id, "autopilot": autopilot, **rate,
            "origin": list(origin), "takeoff_alt": opts.altitude, "speed_max": opts.speed,
            "goal_tolerance": ARRIVAL_TOLERANCE,
            # SITL on a loaded host can take a while to say its first word; the built-in ones do not.
            "heartbeat_timeout": 30.0 if opts.external else 15.0,
            "geofence": {"box": {"min": lo[:2], "max": hi[:2]}, "alt_min": 1.0, "alt_max": hi[2]}}


def write_demo_config(workdir: Path, opts: DemoOptions, plan: Plan, links: list[tuple[str, int]], model: Path,
                      origin) -> Path:
    """groundstation.launch's fleet config (ports, Zenoh file, timeouts) with one MAVLink autopilot
    link per vehicle, `links` (url, system id)."""
    from groundstation.launch import write_fleet_config

    lo, hi = fleet_geofence(plan, opts.altitude)
    autopilot = opts.autopilot or ("auto" if opts.external else "px4")
    positions = plan.robot_pos.tolist() if plan.robot_pos is not None else [[0.0, 0.0, 0.0]] * opts.robots
    neighbours = {"mode": "all"} if plan.comm_range is None else {"mode": "range", "range": plan.comm_range}
    return write_fleet_config(workdir, positions, fleet="demo", model=model, neighbours=neighbours,
                              round_timeout=demo_round_timeout(opts.robots), barrier_timeout=BARRIER_TIMEOUT,
                              state_period=demo_state_period(opts.robots),
                              geofence={"min": lo, "max": hi}, rounds=opts.rounds, method=opts.method,
                              autopilot=[autopilot_entry(u, s, autopilot, opts, plan, origin) for u, s in links])


def start_sim_vehicles(opts: DemoOptions, plan: Plan, origin) -> list:
    """One simulated vehicle per robot, its home (EKF origin) where the robot stands, on free ports,
    all in a process of their own (agent.vehicle_host: in the demo's they starved its ground station)."""
    from agent.vehicle_host import VehicleHost
    from agent.vehicle_sim import sim_home

    autopilot = opts.autopilot or "px4"
    scheme = "udpin" if autopilot == "px4" else "tcpin"
    rates = sim_rates(opts.robots)
    configs = [{"autopilot": autopilot, "instance": i, "url": f"{scheme}:127.0.0.1:0", "home": sim_home(origin, pos),
                "speed": opts.speed, "climb_speed": CLIMB_FRACTION * opts.speed, "physics_hz": rates["physics_hz"],
                "telemetry_hz": rates["telemetry_hz"], "offboard_loss_timeout": sim_offboard_loss_timeout(opts.robots)}
               for i, pos in enumerate(plan.robot_pos)]
    return VehicleHost(configs).vehicles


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
        columns = [("robot", "left"), ("goal", "left"), ("state", "left"), ("distance left", "right"),
                   ("arrived", "right")]
        notes = any(r.get("note") for r in rows)
        if notes:  # faults and who took over what: only once there is something to say
            columns.append(("faults and re-assignments", "left"))
        for col, justify in columns:
            table.add_column(col, justify=justify)
        for r in rows:
            dist = r.get("distance")
            arrived = r.get("arrived_s")
            cells = [r["robot"], r.get("goal") or "-", r.get("state") or "-", "-" if dist is None else f"{dist:.1f} m",
                     "" if arrived is None else f"[green]{arrived:.1f} s[/green]"]
            table.add_row(*cells, *([r.get("note") or ""] if notes else []))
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


def _not_ready_why(robot: str, ready: set[str], states: dict) -> str | None:
    """What the ground station has not seen of an agent it waits for; None when it is ready."""
    missing = [what for what, gone in (("no ready token", robot not in ready), ("no state", robot not in states),
                                       ("no position", robot in states and states[robot].position is None)) if gone]
    return ", ".join(missing) or None


def _dead_agents(fl, killed=()) -> str | None:
    """An agent that exited on its own (not one the demo killed): what its log says last."""
    for rid, proc in fl.procs.items():
        # poll() first: the fault thread names a robot killed before it kills it, so one that is dead
        # by our hand is in `killed` by the time poll() sees it (the other order races with it).
        if proc.poll() is not None and rid not in killed:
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


class FaultRunner:
    """Applies the timed faults on a thread of its own, so that a fault at T s falls at T whatever the
    demo is waiting for (collecting the decisions blocks), and notes when the ground station saw a
    killed or stopped robot go (its ready token; it comes back after a stop). Times from `t0`."""

    TICK = 0.02

    def __init__(self, faults, fl, gs, vehicles: list, ids: list[str], t0: float):
        self.faults = [f for f in faults if f.kind != "drop"]
        self.fl, self.gs, self.vehicles, self.t0 = fl, gs, vehicles, t0
        self.index = {r: i for i, r in enumerate(ids)}
        self.detect_wait = detect_wait(len(ids))
        self.records = [f.as_json() for f in self.faults]
        self.killed: set[str] = set()
        self.stopped: set[str] = set()
        actions = [(f.at, k, f.kind) for k, f in enumerate(self.faults)]
        actions += [(f.end, k, "cont") for k, f in enumerate(self.faults) if f.kind == "stop"]
        self.actions = sorted(actions)
        self._done_actions = 0
        self._quit = threading.Event()
        self._thread = threading.Thread(target=self._run, name="demo-faults", daemon=True)

    def start(self) -> FaultRunner:
        self._thread.start()
        return self

    def pending(self) -> bool:
        """Some fault is still to come (or a stopped agent to resume)."""
        return self._done_actions < len(self.actions) and self._thread.is_alive()

    def _watching(self, now: float) -> bool:
        return any(f.kind in ("kill", "stop") and "detected_at" not in rec
                   and ("applied_at" not in rec or time.time() - rec["applied_at"] < self.detect_wait)
                   for f, rec in zip(self.faults, self.records, strict=True))

    def _run(self) -> None:
        while not self._quit.is_set():
            now = time.monotonic()
            while self._done_actions < len(self.actions) and self.t0 + self.actions[self._done_actions][0] <= now:
                _, k, action = self.actions[self._done_actions]
                try:
                    self._apply(self.faults[k], action, self.records[k])
                except Exception as exc:  # e.g. the agent had already exited: say so, go on with the others
                    self.records[k]["error"] = str(exc)[:200]
                self._done_actions += 1
            self._detect()
            if self._done_actions >= len(self.actions) and not self._watching(now):
                return
            self._quit.wait(self.TICK)

    def _detect(self) -> None:
        for f, rec in zip(self.faults, self.records, strict=True):
            if f.kind not in ("kill", "stop") or "applied_at" not in rec or "detected_at" in rec:
                continue
            left = self.gs.left.get(f.robot)
            if left is not None and left >= rec["applied_at"] - 0.05 and f.robot not in self.gs.ready:
                rec["detected_at"], rec["detected_s"] = left, round(left - (rec["applied_at"] - rec["applied_s"]), 3)

    def _apply(self, f: Fault, action: str, rec: dict) -> None:
        rid = f.robot
        t, wall = round(time.monotonic() - self.t0, 3), time.time()  # before: a kill takes effect at once
        if action == "kill":
            self.killed.add(rid)  # first: the demo stops expecting it before the process is gone
            self.fl.kill(rid)
        elif action == "stop":
            self.fl.signal(rid, signal.SIGSTOP)
            self.stopped.add(rid)
        elif action == "cont":
            self.fl.signal(rid, signal.SIGCONT)
            self.stopped.discard(rid)
            rec["resumed_s"] = t
            return
        elif action == "reboot":
            vehicle = self.vehicles[self.index[rid]]
            rec["altitude_m"] = round(float(vehicle.config.start_ned[2] - vehicle.position_ned[2]), 2)  # in flight?
            vehicle.reboot(f.duration)
        rec["applied_s"], rec["applied_at"] = t, wall

    def close(self) -> None:
        """No fault after this; a stopped agent goes on (or it could not be stopped cleanly)."""
        self._quit.set()
        if self._thread.is_alive():
            self._thread.join(10.0)
        for rid in list(self.stopped):
            with contextlib.suppress(Exception):
                self.fl.signal(rid, signal.SIGCONT)
        self.stopped.clear()


BUSY = ("joining", "computing", "resolving", "refining")  # a state in a mission that has not decided yet


class Tracker:
    """Who holds which goal, from the agents' states: the ground station's mission `base` and the
    survivors' re-plans of it (state info `replan`: base, generation, reason, proposed_at, decided_at).
    Goals are followed by id, so a re-plan's own goal order does not matter."""

    def __init__(self, ids: list[str], goal_ids: list[str], base: str, assignment, wall0: float):
        self.ids, self.goal_ids, self.base, self.wall0 = ids, goal_ids, base, wall0
        self.gidx = {g: j for j, g in enumerate(goal_ids)}
        self.goal_of = {i: int(g) for i, g in enumerate(assignment)}  # live robots: goal index, -1 none
        self.lost_goal: dict[str, int] = {}  # a robot lost (killed) -> the goal it held
        self.released: dict[int, str] = {}  # goal -> the robot that last gave it up
        self.replans: dict[str, dict] = {}
        self.reassignments: list[dict] = []
        self.settled: dict[str, dict] = {}  # changes within the base mission: conflicts settled in flight
        self.generation: dict[str, int] = {}  # robot -> the re-plan generation its state shows (0: base)
        self.changed: set[str] = set()  # robots whose goal a re-plan changed

    def lose(self, i: int) -> None:
        if i in self.goal_of:
            self.lost_goal[self.ids[i]] = self.goal_of.pop(i)

    def holder(self, g: int, but: int) -> str | None:
        """Who had goal g before robot `but` took it: a live robot, the last to give it up, a lost one."""
        for j, gj in self.goal_of.items():
            if j != but and gj == g:
                return self.ids[j]
        if self.released.get(g) not in (None, self.ids[but]):  # taking back its own goal: from nobody since
            return self.released[g]
        return next((r for r, gl in self.lost_goal.items() if gl == g), None)

    def update(self, i: int, st, faults: list[dict]) -> None:
        if st is None or i not in self.goal_of:
            return
        rid = self.ids[i]
        info = st.info if isinstance(st.info, dict) else {}
        rp = info.get("replan") if isinstance(info.get("replan"), dict) else None
        if st.mission != self.base and (rp is None or rp.get("base") != self.base):
            return  # an older mission, or another one
        decided_goal = st.goal_id
        if rp is not None:
            # info `replan` is set when the robot decides the re-plan: its goal there ("goal"), even
            # while the state already names a newer mission it is computing.
            self.generation[rid] = int(rp.get("generation") or 0)
            key = (rp.get("generation"), rp.get("proposer"))
            entry = self.replans.setdefault(key, {
                "mission": replan_id(self.base, rp) or st.mission, "generation": rp.get("generation"),
                "proposer": rp.get("proposer"), "reason": rp.get("reason"), "proposed_at": rp.get("proposed_at"),
                "decided_at": rp.get("decided_at"), "robots": {}, "first_seen": time.monotonic()})
            if entry["decided_at"] is None and rp.get("decided_at") is not None:
                entry["decided_at"] = rp["decided_at"]
            decided_goal = rp["goal"] if "goal" in rp else (st.goal_id if st.status not in BUSY else None)
            if "goal" in rp or st.status not in BUSY:
                entry["robots"][rid] = decided_goal
        else:
            self.generation[rid] = 0
        # A claim in flight (cost set), a re-plan's decision or a decision of no goal says where the
        # robot goes now; the base mission's goal stays what it decided until it claims another.
        if st.cost is not None and st.goal_id in self.gidx:
            g = self.gidx[st.goal_id]
        elif rp is not None and st.status in ("flying", "waiting_link") and decided_goal in self.gidx:
            g = self.gidx[decided_goal]
        elif st.status == "no_goal":
            g = -1
        else:
            return
        a = self.goal_of[i]
        if g == a:
            return
        if rp is None:  # the base mission's conflicts settled in flight
            first = self.settled.get(rid, {}).get("from", self.goal_ids[a] if a >= 0 else None)
            self.settled[rid] = {"from": first, "to": self.goal_ids[g] if g >= 0 else None}
        else:
            self.changed.add(rid)
            decided = rp.get("decided_at") or st.time
            rec = {"goal": self.goal_ids[g if g >= 0 else a], "from": self.holder(g, i) if g >= 0 else rid,
                   "to": rid if g >= 0 else None, "previous_goal": self.goal_ids[a] if a >= 0 else None,
                   "at_s": round(decided - self.wall0, 3), "mission": st.mission,
                   "generation": rp.get("generation"), "reason": rp.get("reason")}
            rec.update(fault_latency(rp, decided, faults))
            self.reassignments.append(rec)
        if a >= 0 and self.holder(a, i) is None:
            self.released[a] = rid
        self.goal_of[i] = g


def replan_id(base: str, rp: dict) -> str | None:
    """The re-plan's mission id, as every robot derives it from the proposal (fleet.wire)."""
    from fleet import wire

    maker = getattr(wire, "replan_mission", None)
    if maker is None or rp.get("generation") is None or not rp.get("proposer"):
        return None
    return maker(base, int(rp["generation"]), str(rp["proposer"]))


def fault_latency(rp: dict, decided: float, faults: list[dict]) -> dict:
    """Latency of a re-plan from the fault whose robot its reason names ("lost r3"), and from the
    ground station seeing that robot go (its liveliness token)."""
    reason = str(rp.get("reason") or "")
    for f in faults:
        if f.get("robot") and f.get("applied_at") and re.search(rf"\b{re.escape(f['robot'])}\b", reason):
            out = {"fault": f"{f['kind']}:{f['robot']}", "latency_s": round(decided - f["applied_at"], 3)}
            if f.get("detected_at"):
                out["after_detection_s"] = round(decided - f["detected_at"], 3)
            if rp.get("proposed_at"):
                out["after_proposal_s"] = round(decided - rp["proposed_at"], 3)
            return out
    return {"fault": None, "latency_s": None}


def setpoint_gaps(vehicles: list, ids: list[str], robots: list[int], windows: list[tuple[float, float]]) -> dict:
    """The longest pause in each robot's setpoint stream (as its vehicle received it) within the
    windows (monotonic): the re-plans, for robots whose goal they left alone."""
    out = {}
    for i in robots:
        times = vehicles[i].setpoint_times()
        worst = None
        for w0, w1 in windows:
            inside = [t for t in times if w0 <= t <= w1]
            before = [t for t in times if t < w0]
            seq = before[-1:] + inside
            if len(seq) < 2:
                continue
            # A stream that ended before the window's end pauses until then.
            gap = max(max(np.diff(seq)), w1 - seq[-1]) if seq[-1] < w1 else max(np.diff(seq))
            worst = gap if worst is None else max(worst, gap)
        if worst is not None:
            out[ids[i]] = {"max_gap_s": round(float(worst), 3), "min_hz": round(1.0 / max(float(worst), 1e-3), 1)}
    return out


def run_demo(opts: DemoOptions, view: QuietView) -> dict:
    """Start everything, run one mission, fly it, stop everything; the result (see `demo`)."""
    from agent import config as fleet_config
    from agent.frames import FleetFrame, GeodeticPoint, VehicleFrame
    from groundstation.launch import launch
    from groundstation.station import GroundStation

    opts.check()
    faults = parse_faults(opts.faults, opts.ids, opts.external)
    drop = next((f.rate for f in faults if f.kind == "drop"), 0.0)
    # The model's L is the mission's only for dgnn; dgnn-auction runs the model's own L first.
    model = resolve_model(opts.checkpoint, opts.rounds) if opts.method == "dgnn" else opts.checkpoint
    if opts.save_instance is not None:
        try:
            opts.save_instance.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise FleetError(f"cannot write --save-instance {opts.save_instance}: {exc.strerror or exc}") from None
    seed = opts.seed if opts.seed is not None else secrets.randbelow(2 ** 31)
    plan = plan_instance(opts, seed)
    origin = opts.fleet_origin()
    fleet_frame = FleetFrame(GeodeticPoint(*origin))
    n, k = opts.robots, opts.goal_count
    ids = opts.ids
    goal_ids = [f"g{j}" for j in range(k)]
    seconds: dict[str, float] = {}
    out: dict = {"robots": n, "goals": k, "method": opts.method, "rounds": opts.rounds, "seed": seed,
                 "autopilot": opts.autopilot or ("external" if opts.external else "px4"),
                 "vehicles": "external" if opts.external else "simulated",
                 "speed_m_s": opts.speed, "altitude_m": opts.altitude, "arena_m": round(plan.side, 3),
                 "comm_range": None if plan.comm_range is None else round(plan.comm_range, 4),
                 "checkpoint": None if model is None else str(model), "robot_ids": ids, "goal_ids": goal_ids}
    rows = [{"robot": r} for r in ids]

    workdir = opts.workdir or Path(tempfile.mkdtemp(prefix="fleet-demo-"))
    t0 = time.monotonic()
    vehicles: list = []
    runner: FaultRunner | None = None
    try:
        if opts.external:
            links = vehicle_urls(opts.vehicles, n)
            view.show(f"starting {n} agents for the vehicles at {links[0][0]} ...", rows)
        else:
            view.show(f"starting {n} simulated {opts.autopilot or 'px4'} vehicles and {n} agents", rows)
            vehicles = start_sim_vehicles(opts, plan, origin)
            links = [(v.agent_url, v.system_id) for v in vehicles]
        frames = [VehicleFrame(fleet_frame, GeodeticPoint(*v.config.home)) for v in vehicles]
        config_path = write_demo_config(Path(workdir), opts, plan, links, model, origin)
        cfg = fleet_config.load(config_path)
        with GroundStation(cfg, watch_state=True) as gs, \
                launch(workdir, config=config_path, wait=False, drop_rate=drop, nice=demo_agent_nice(n)) as fl:
            seconds["start"] = time.monotonic() - t0

            # Ready: every agent declared ready and reports a position from its autopilot.
            t_ready = time.monotonic()
            deadline = t_ready + 60.0 + 2.0 * n + (60.0 if opts.external else 0.0)  # SITL's EKF takes its time

            def all_ready() -> bool:
                return all(r in gs.ready and r in gs.states and gs.states[r].position is not None for r in ids)

            next_query = t_ready + 10.0
            while not all_ready():
                if time.monotonic() > next_query:  # a token the subscription missed (see query_ready)
                    next_query = time.monotonic() + 10.0
                    for robot in sorted(gs.query_ready()):
                        typer.echo(f"note: {robot}'s ready token found by a query, not by the subscription",
                                   err=True)
                st, ready = dict(gs.states), set(gs.ready)
                for row in rows:
                    row["state"], _ = _agent_state(st.get(row["robot"]))
                dead = _dead_agents(fl) or _failed_links(fl, st)
                if dead:
                    raise FleetFailed(dead)
                if time.monotonic() > deadline:
                    late = [f"{r} ({why})" for r in ids if (why := _not_ready_why(r, ready, st))]
                    logs = f"logs in {workdir}/logs" if opts.workdir else "--workdir DIR keeps the agents' logs"
                    raise FleetFailed(f"agents not ready with a vehicle position after {deadline - t_ready:.0f} s: "
                                     f"{', '.join(late)} ({logs})")
                view.show(f"waiting for the agents: {len(ready & set(ids))}/{n} ready", rows)
                gs.wait(all_ready, 0.25)
            seconds["ready"] = time.monotonic() - t_ready
            if opts.external:  # the goals go around where the vehicles say they are
                plan = plan_goals_around(plan, opts, np.array([gs.states[r].position for r in ids]))
            time.sleep(0.05)  # as GroundStation.wait_ready: let our subscriptions reach the agents

            # Assign: one goal set, every agent's decision; the faults run from now.
            view.show(f"assigning: {opts.method} rounds and conflict resolution", rows)
            t_assign = time.monotonic()
            goals = gs.publish_goals(goal_ids, plan.goal_pos)
            wall0 = goals.issued_at
            runner = FaultRunner(faults, fl, gs, vehicles, ids, t_assign).start()
            try:
                timeout = cfg.barrier_timeout + (10 + 2 * n) * cfg.round_timeout + 2.0

                def replanned(r: str) -> bool:  # a loss during the assignment: the survivors re-plan at once
                    st = gs.states.get(r)
                    rp = st.info.get("replan") if st is not None and isinstance(st.info, dict) else None
                    return isinstance(rp, dict) and rp.get("base") == goals.mission and st.status not in BUSY

                def undecided() -> list[str]:
                    """Who the assignment still waits for: not a robot a fault hit, gone, or sitting it out."""
                    done_now, joins = gs.done[goals.mission], gs.joins[goals.mission]
                    hit = {rec["robot"] for rec in runner.records if "applied_s" in rec}
                    return [r for r in ids if r not in done_now and not replanned(r) and r not in hit
                            and r in gs.ready and not (r in joins and joins[r].sit_out)]

                for robot in sorted(gs.await_decisions(goals.mission, undecided, timeout)):
                    typer.echo(f"note: {robot}'s decision found by a query, not by the subscription", err=True)
                late = undecided()
                report = gs.collect(goals, set(gs.done[goals.mission]) & set(ids), 0.0)  # the report of those in
                seconds["assign"] = time.monotonic() - t_assign
                done = dict(gs.done[goals.mission])
                if late:
                    dead = _dead_agents(fl, runner.killed)
                    raise FleetFailed(f"no decision from {', '.join(late)} within {timeout:.0f} s"
                                      + (f"; {dead}" if dead else ""))
                # Killed or stopped before they decided, or their decision superseded by a re-plan.
                out["undecided"] = [r for r in ids if r not in done]
                assignment = np.array([done[r].goal if r in done else -1 for r in ids], dtype=np.int64)
                positions = np.array([_last_position(r, i, done, gs.states, plan) for i, r in enumerate(ids)],
                                     dtype=np.float64)
                summary, costs, adjacency = _assignment_summary(ids, goal_ids, done, positions, plan.goal_pos,
                                                                assignment, cfg, report)
                out.update(summary)
                out["robot_pos"] = positions.round(4).tolist()
                if opts.save_instance is not None:
                    _save_instance(opts.save_instance, costs, adjacency, positions, plan.goal_pos, plan.comm_range)
                    out["instance"] = str(opts.save_instance)

                flight = _fly(opts, plan, ids, goal_ids, gs, fl, runner, vehicles, frames, faults, goals, assignment,
                              positions, rows, view, t_assign, wall0)
                seconds["fly"] = flight.pop("fly_s")
                seconds["total"] = time.monotonic() - t0
                out.update(flight)
                _flown_summary(out, costs, assignment, ids, goal_ids)
            finally:  # no fault may fall on a fleet that is stopping
                runner.close()
            t_stop = time.monotonic()
        # Leaving the blocks stopped the agents (SIGTERM) and closed the ground station's session.
    finally:
        if runner is not None:
            runner.close()
        for v in vehicles:
            v.stop()
        if opts.workdir is None:
            shutil.rmtree(workdir, ignore_errors=True)
    seconds["stop"] = time.monotonic() - t_stop
    out["seconds"] = {k: round(v, 3) for k, v in seconds.items()}
    out["overhead_s"] = round(seconds["total"] - out["flight_ideal_s"], 3)
    return out


def _fly(opts, plan, ids, goal_ids, gs, fl, runner, vehicles, frames, faults, goals, assignment, positions, rows,
         view, t_assign, wall0) -> dict:
    """Fly until every live robot is at its goal (the simulators' truth; external vehicles: what the
    agents report) or holds, the faults are over and each loss re-planned (or waited for in vain)."""
    n = len(ids)
    t_fly = time.monotonic()
    mono_to_wall = time.time() - time.monotonic()
    track = Tracker(ids, goal_ids, goals.mission, assignment, wall0)
    ideal = max((ideal_flight_time(positions[i], plan.goal_pos[g], opts.speed) for i, g in enumerate(assignment)
                 if g >= 0), default=0.0)
    losses = [k for k, f in enumerate(runner.faults) if f.kind in ("kill", "stop")]
    reboots = [k for k, f in enumerate(runner.faults) if f.kind == "reboot"]
    last_fault = max((f.end for f in faults), default=0.0)
    fly_deadline = (t_assign + last_fault + 2.0 * ideal + 30.0
                    + (REPLAN_WAIT + runner.detect_wait if losses else 0.0)
                    + (2.0 * ideal + 30.0 if reboots else 0.0))  # a rebooted vehicle takes off again
    arrival: dict[int, float] = {}
    distance: dict[int, float] = {}
    errors: dict[str, str] = {}
    records = runner.records

    def truth(i: int, st) -> np.ndarray | None:
        if vehicles:
            return frames[i].local_ned_to_fleet_enu(vehicles[i].position_ned)
        return None if st is None or st.position is None else np.asarray(st.position, dtype=np.float64)

    def recovered(k: int, now: float) -> bool:
        """A loss (kill, stop) is over: re-planned by every live robot, or waited for long enough."""
        rec, f = records[k], runner.faults[k]
        if "applied_at" not in rec:
            return False
        if f.kind == "stop" and "resumed_s" not in rec:
            return False
        after = [r for r in track.replans.values()
                 if (r["proposed_at"] or r["decided_at"] or 0) >= rec["applied_at"] - 0.1]
        if after:
            last = max(after, key=lambda r: r["generation"] or 0)
            caught_up = all(track.generation.get(ids[i], 0) >= (last["generation"] or 0)
                            for i in track.goal_of if ids[i] not in runner.stopped) and \
                len(last["robots"]) >= sum(1 for i in track.goal_of if ids[i] not in runner.stopped)
            return caught_up or now - last["first_seen"] > 3.0
        if rec.get("detected_at"):
            return time.time() - rec["detected_at"] >= REPLAN_WAIT
        if f.kind == "stop":
            return True  # back before anyone saw it go: nothing to re-plan
        return now - (t_assign + rec["applied_s"]) >= runner.detect_wait

    while True:
        st = dict(gs.states)
        now = time.monotonic()
        for i in range(n):
            if ids[i] in runner.killed:
                track.lose(i)
        for i in track.goal_of:
            before = track.goal_of[i]
            track.update(i, st.get(ids[i]), records)
            if track.goal_of[i] != before:
                arrival.pop(i, None)  # it was at a goal it has given up since
                distance.pop(i, None)
        errors_now: dict[str, str] = {}
        for i, g in track.goal_of.items():
            state, error = _agent_state(st.get(ids[i]))
            if error:
                errors_now[ids[i]] = error
            if g < 0:
                continue
            pos = truth(i, st.get(ids[i]))
            if pos is None:
                continue
            distance[i] = float(np.linalg.norm(pos - plan.goal_pos[g]))
            if i not in arrival and distance[i] <= ARRIVAL_TOLERANCE:
                arrival[i] = now - t_assign
            elif i in arrival and distance[i] > LEFT_GOAL:
                arrival.pop(i)  # a reboot put it on the ground: it must get there again
        for k in reboots:
            _follow_reboot(records[k], vehicles, ids, st, arrival, t_assign, mono_to_wall)
        for i in range(n):  # the rows with this tick's distances
            _show_row(rows[i], i, ids, goal_ids, st, track, runner, records, arrival, distance)
        live_goals = {i: g for i, g in track.goal_of.items() if g >= 0 and ids[i] not in errors_now}
        at_goals = all(i in arrival for i in live_goals)
        distinct = len(set(live_goals.values())) == len(live_goals)
        faults_over = not runner.pending() and all(recovered(k, now) for k in losses) and \
            all(records[k].get("link_back_s") is not None or "error" in records[k] for k in reboots)
        # Nobody still in a mission: a robot a fault hit during the assignment may decide late (a
        # lost join leaves it waiting out round timeouts), and its goal can clash with one flown.
        settled = all(st.get(r) is None or st[r].status not in BUSY for r in ids
                      if r not in runner.killed and r not in runner.stopped)
        if at_goals and distinct and faults_over and settled:
            errors.update(errors_now)
            break
        dead = _dead_agents(fl, runner.killed)
        if dead:
            errors.update(errors_now)
            errors.setdefault("fleet", dead)
            break
        if now > fly_deadline:
            errors.update(errors_now)
            break
        lost = f", {len(runner.killed)} lost" if runner.killed else ""
        view.show(f"flying: {sum(1 for i in live_goals if i in arrival)}/{len(live_goals)} at their goals{lost}",
                  rows)
        time.sleep(0.1)
    now = time.monotonic()
    for i, g in track.goal_of.items():
        if g >= 0 and i not in arrival and ids[i] not in errors:  # the goal it flies to now
            errors[ids[i]] = (f"not at its goal {goal_ids[g]} after {now - t_fly:.0f} s: "
                              f"{distance.get(i, float('nan')):.1f} m left, {rows[i].get('state')}")
    if not runner.pending():
        runner.close()
    served = {g: ids[i] for i, g in track.goal_of.items() if g >= 0 and i in arrival}
    unserved = [goal_ids[g] for g in range(len(goal_ids)) if g not in served]
    spare = [ids[i] for i, g in track.goal_of.items() if g < 0 and ids[i] not in errors]
    by_goal: dict[int, list[str]] = {}
    for i, g in track.goal_of.items():
        if g >= 0:
            by_goal.setdefault(g, []).append(ids[i])
    shared = {goal_ids[g]: rs for g, rs in by_goal.items() if len(rs) > 1}
    if shared:
        errors.setdefault("fleet", "at the end, " + "; ".join(f"{g} is shared by {', '.join(rs)}"
                                                              for g, rs in shared.items())
                          + (f" ({', '.join(unserved)} unserved)" if unserved else ""))
    elif unserved and spare:
        errors.setdefault("fleet", f"{', '.join(unserved)} unserved at the end while "
                                   f"{', '.join(spare)} hold(s) without a goal")
    view.show(f"{len(served)}/{len(goal_ids)} goals served" + (f", {len(runner.killed)} robot(s) lost"
                                                               if runner.killed else ""), rows)
    flown = [track.goal_of.get(i, -1) for i in range(n)]
    windows = [((r["proposed_at"] or r["decided_at"]) - mono_to_wall - 0.5, r["decided_at"] - mono_to_wall + 1.0)
               for r in track.replans.values() if r["decided_at"]]
    faulted = {f.robot for f in runner.faults}
    steady = [i for i in track.goal_of if ids[i] not in track.changed and ids[i] not in faulted
              and track.goal_of[i] >= 0]
    replans = sorted(({k: v for k, v in r.items() if k != "first_seen"} for r in track.replans.values()),
                     key=lambda r: r["generation"] or 0)
    for r in replans:
        for key in ("proposed_at", "decided_at"):
            r[key.replace("_at", "_s")] = None if r[key] is None else round(r[key] - wall0, 3)
        taken = [g for g in r["robots"].values() if g is not None]
        r["conflict_free"] = len(taken) == len(set(taken))
    fault_out = [{"kind": "drop", "robot": None, "at_s": 0.0, "rate": f.rate} for f in faults if f.kind == "drop"]
    fault_out += [{k: v for k, v in rec.items() if k not in ("applied_at", "detected_at", "booted")}
                  for rec in records]
    return {
        "fly_s": time.monotonic() - t_fly,
        "flown_assignment": flown,
        "settled_in_flight": track.settled,
        "arrived": [i in arrival for i in range(n)],
        "arrival_s": [None if i not in arrival else round(arrival[i], 3) for i in range(n)],
        "distance_left_m": [None if i not in distance else round(distance[i], 3) for i in range(n)],
        "errors": errors,
        "flight_ideal_s": round(ideal, 3),
        "lost": sorted(runner.killed, key=ids.index),
        "faults": fault_out,
        "replans": replans,
        "reassignments": track.reassignments,
        "goals_served": {goal_ids[g]: r for g, r in sorted(served.items())},
        "goals_unserved": unserved,
        "setpoint_gaps": setpoint_gaps(vehicles, ids, steady, windows) if vehicles and windows else {},
        "ok": not errors,
    }


def _follow_reboot(rec: dict, vehicles, ids, st, arrival, t_assign: float, mono_to_wall: float) -> None:
    """When the rebooted vehicle speaks again, when its agent has a position of the new boot (its
    autopilot's position_age_s says when that position came), and when it is at its goal again."""
    if "applied_at" not in rec:
        return
    i = ids.index(rec["robot"])
    if rec.get("booted") is None:
        boots = [e.t for e in vehicles[i].events("booted") if e.t >= rec["applied_at"] - mono_to_wall]
        if not boots:
            return
        rec["booted"] = boots[0]
        rec["link_back_s"] = round(boots[0] - t_assign, 3)
    booted_wall = rec["booted"] + mono_to_wall
    s = st.get(rec["robot"])
    if rec.get("position_fresh_s") is None and s is not None and isinstance(s.info, dict):
        age = (s.info.get("autopilot") or {}).get("position_age_s")
        if isinstance(age, int | float) and s.time - age > booted_wall:
            rec["position_fresh_s"] = round(s.time - age - booted_wall, 3)
    if rec.get("at_goal_again_s") is None and i in arrival and arrival[i] + t_assign > rec["booted"]:
        rec["at_goal_again_s"] = round(arrival[i] + t_assign - rec["booted"], 3)


def _show_row(row: dict, i: int, ids, goal_ids, st, track: Tracker, runner: FaultRunner, records, arrival,
              distance) -> None:
    rid = ids[i]
    notes = []
    for rec in records:
        if rec.get("robot") != rid or "applied_s" not in rec:
            continue
        if rec["kind"] == "kill":
            notes.append(f"[red]killed at {rec['applied_s']:.1f} s[/red]"
                         + (f", seen lost at {rec['detected_s']:.1f} s" if "detected_s" in rec else ""))
        elif rec["kind"] == "stop":
            notes.append(f"[yellow]stopped at {rec['applied_s']:.1f} s[/yellow]"
                         + (f", resumed at {rec['resumed_s']:.1f} s" if "resumed_s" in rec else ""))
        elif rec["kind"] == "reboot":
            notes.append(f"[yellow]vehicle rebooted at {rec['applied_s']:.1f} s[/yellow]"
                         + (f", back at {rec['link_back_s']:.1f} s" if rec.get("link_back_s") is not None else ""))
    for r in track.reassignments:
        if r["to"] == rid:
            notes.append(f"[cyan]took {r['goal']} from {r['from'] or 'nobody'} at {r['at_s']:.1f} s[/cyan]")
        elif r["to"] is None and r["from"] == rid:
            notes.append(f"gave up {r['goal']} at {r['at_s']:.1f} s")
    row["note"] = "; ".join(notes)
    if rid in runner.killed:
        g = track.lost_goal.get(rid, -1)
        taker = next((ids[j] for j, gj in track.goal_of.items() if gj == g), None) if g >= 0 else None
        row.update(goal="-" if g < 0 else goal_ids[g] + (f" -> {taker}" if taker else " [red](lost)[/red]"),
                   state="[red]killed[/red]", distance=None, arrived_s=None)
        return
    g = track.goal_of.get(i, -1)
    shared = g >= 0 and sum(1 for gj in track.goal_of.values() if gj == g) > 1
    state, _ = _agent_state(st.get(rid))
    if rid in runner.stopped:
        state = "[yellow]stopped[/yellow]"
    elif any(rec.get("robot") == rid and rec["kind"] == "reboot" and "applied_s" in rec
             and rec.get("link_back_s") is None for rec in records):
        state = "[yellow]vehicle rebooting[/yellow]"
    elif i in arrival:
        state = "at goal"
    row.update(goal="none" if g < 0 else goal_ids[g] + (" [yellow](shared)[/yellow]" if shared else ""),
               state=state if g >= 0 or rid in runner.stopped else (state if state != "no_goal" else "holding"),
               distance=distance.get(i) if g >= 0 else None, arrived_s=arrival.get(i) if g >= 0 else None)


def _flown_summary(out: dict, costs: np.ndarray, assignment, ids, goal_ids) -> None:
    """E % of the goals flown: only for a full fleet that serves every goal it can, each goal once."""
    from groundstation.station import flown_gap

    flown = np.array(out["flown_assignment"], dtype=np.int64)
    optimal = np.array(out["optimal_assignment"])
    n, k = costs.shape
    taken = flown[flown >= 0]
    if out["lost"]:
        gap, note = None, "a robot was lost: the optimum is for the whole fleet"
    elif n == k:
        gap = flown_gap(costs, flown, optimal)
        note = "not every drone flies to a goal of its own"
    elif len(taken) == min(n, k) and len(set(taken.tolist())) == len(taken):
        best = float(sum(costs[i, g] for i, g in enumerate(optimal) if g >= 0))
        got = float(sum(costs[i, g] for i, g in enumerate(flown) if g >= 0))
        gap, note = 100.0 * (got - best) / max(best, 1e-12), None
    else:
        gap, note = None, "not every goal has a drone of its own"
    out["gap_percent"] = None if gap is None else round(gap, 4)
    out["flown_cost"] = None if gap is None else round(float(sum(costs[i, g] for i, g in enumerate(flown)
                                                                 if g >= 0)), 4)
    if gap is None:
        out["gap_note"] = note


def _decision_gap(costs: np.ndarray, assignment: np.ndarray, optimal: np.ndarray) -> float | None:
    """E % at decision time, conflicts left over settled greedily as `fleet assign` does; with fewer
    goals than robots over the robots that took one, None unless every goal ends with a robot of its own."""
    from fleet.metrics import complete_on_the_way, gap_percent

    n, k = costs.shape
    if n == k:
        return float(gap_percent(costs[None], assignment[None], optimal[None])[0])
    try:
        done = complete_on_the_way(assignment[None], costs[None])[0]
    except Exception:  # the resolution's own limits with M != N: E % is not known then
        return None
    taken = done[done >= 0]
    if len(taken) != min(n, k) or len(set(taken.tolist())) != len(taken):
        return None
    best = float(sum(costs[i, g] for i, g in enumerate(optimal) if g >= 0))
    got = float(sum(costs[i, g] for i, g in enumerate(done) if g >= 0))
    return 100.0 * (got - best) / max(best, 1e-12)


def _assignment_summary(ids, goal_ids, done, positions, goal_pos, assignment, cfg, report):
    """The JSON part about the decision, and the costs and graph of the saved instance. A robot
    that did not decide (killed or stopped before) counts as taking no goal."""
    from fleet.instances import hungarian

    reported = [(i, int(done[r].goal), float(done[r].cost)) for i, r in enumerate(ids)
                if r in done and done[r].goal >= 0]
    costs = agent_costs(positions, goal_pos)
    adjacency = adjacency_of(ids, positions, cfg.neighbours)
    optimal = hungarian(costs[None])[0]  # goal per robot, -1 when goals are fewer than robots
    by_goal: dict[int, list[str]] = {}
    for r, g in zip(ids, assignment.tolist(), strict=True):
        if g >= 0:
            by_goal.setdefault(g, []).append(r)
    rounds_by_robot = {r: list(done[r].timings.get("rounds_ms", [])) for r in ids if r in done}
    rounds = max((len(v) for v in rounds_by_robot.values()), default=0)
    # A round is over for the fleet when its slowest robot is done with it.
    round_ms = [max(v[k] for v in rounds_by_robot.values() if len(v) > k) for k in range(rounds)]
    n = len(ids)
    gap = _decision_gap(costs, assignment, optimal)
    summary = {
        "assignment": assignment.tolist(),
        "dgnn_choice": [int(done[r].choice) if r in done else -1 for r in ids],
        "optimal_assignment": optimal.tolist(),
        "total_cost": round(float(sum(costs[i, g] for i, g in enumerate(assignment) if g >= 0)), 4),
        "optimal_cost": round(float(sum(costs[i, g] for i, g in enumerate(optimal) if g >= 0)), 4),
        # E % as `fleet assign` computes it: conflicts left over are settled greedily. The headline
        # `gap_percent` is what was flown (set after the flight).
        "decision_gap_percent": None if gap is None else round(gap, 4),
        "cost_model": "horizontal",
        "costs_match": costs_match(costs, reported),
        "conflicts": {goal_ids[g]: rs for g, rs in by_goal.items() if len(rs) > 1},
        "density": round(float((adjacency.sum() - n) / (n * n - n)), 4),
        "round_ms": round_ms,
        "round_ms_by_robot": rounds_by_robot,
        "round_timeouts": int(sum(d.timings.get("timeouts", 0) for d in done.values())),
        "resent": int(sum(d.timings.get("resent", 0) for d in done.values())),  # repeats while waiting
        "resolve_rounds": max((int(d.timings.get("resolve_rounds", 0)) for d in done.values()), default=0),
        "assignment_ms": report.get("assignment_ms"),
    }
    return summary, costs, adjacency


def _last_position(robot: str, index: int, done: dict, states: dict, plan: Plan) -> list[float]:
    """Where a robot was when it decided; for one without a decision (a fault, a re-plan) where its
    state last put it, or where its vehicle started when no state had a position (a vehicle lost
    during the assignment reports none)."""
    if robot in done:
        return list(done[robot].position)
    state = states.get(robot)
    if state is not None and state.position is not None:
        return list(state.position)
    return [float(v) for v in plan.robot_pos[index]]


def _save_instance(path: Path, costs, adjacency, robot_pos, goal_pos, comm_range: float | None) -> None:
    from fleet.instances import Instances

    extra = {} if comm_range is None else {"comm_range": np.array([comm_range])}  # None: everyone hears everyone
    try:
        Instances(costs[None], adjacency[None], robot_pos[None], goal_pos[None]).save(path, **extra)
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
    autopilot: str | None = typer.Option(
        None, help="px4 (OFFBOARD over UDP, the default) or ardupilot (GUIDED over TCP); with --vehicles: what "
                   "they are (default: from their heartbeat; ardupilot also puts the fleet origin at ArduPilot "
                   "SITL's home)"),
    speed: float = typer.Option(5.0, help="vehicle speed in m/s (climb: 60 % of it)"),
    altitude: float = typer.Option(5.0, help="flight altitude of the goals in m (also the takeoff altitude)"),
    arena: float | None = typer.Option(None, help="side of the square arena in m (default: 2 m x 2 m per robot "
                                                  "and goal, as the training instances)"),
    goals: int | None = typer.Option(None, "--goals", "-k", help="goals in the goal set (default: one per robot; "
                                                                 "fewer: the robots left over hold)"),
    fault: list[str] = typer.Option(
        [], "--fault", help="a fault, T s after the goals are sent (repeatable): kill:rK@T (its agent killed: "
                            "a drone lost), stop:rK@T+D (agent frozen D s), reboot:rK@T[+D] (its vehicle "
                            f"reboots, silent D s, default {reboot_silence(1):g}, {reboot_silence(100):g} beyond 20 "
                            "robots), drop:P (every agent loses that share "
                            "of its mission messages)"),
    vehicles: list[str] = typer.Option(
        [], "--vehicles", help="fly external autopilots (PX4 / ArduPilot SITL, real drones) instead of the "
                               "built-in simulated vehicles: one URL per robot (repeat, or separate by commas), "
                               "or a pattern such as tcp:127.0.0.1:5760+10i (ports 5760, 5770, ...); URL#K: "
                               "MAVLink system id K (default robot i: i + 1)"),
    origin: str | None = typer.Option(None, help="fleet origin LAT,LON,ALT (default: PX4 SITL's home, or "
                                                 "ArduPilot SITL's with --vehicles and --autopilot ardupilot)"),
    checkpoint: Path | None = typer.Option(None, help="model file (default: the shipped model for L rounds)"),
    save_instance: Path | None = typer.Option(
        None, "--save-instance", help="write the instance flown (costs, adjacency, robot_pos, goal_pos) to this .npz"),
    workdir: Path | None = typer.Option(None, help="keep the fleet config and the agents' logs here"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON object instead of the live view"),
) -> None:
    """Simulate a whole fleet here: N MAVLink vehicles, N agents, a ground station, one random goal set.

    Shows who goes where live, then the assignment, E % against the optimum and the time to arrive.
    Check the result with `fleet assign --method M --in FILE` on the --save-instance file (M: the
    method the demo ran, dhba unless --method).
    With --fault, watch the fleet recover: who was lost and who took its goal.
    """
    opts = DemoOptions(robots, rounds, seed, comm_range, autopilot, speed, altitude, arena, checkpoint,
                       save_instance, workdir, method, goals, tuple(fault), tuple(vehicles), _origin(origin))
    opts.check()
    try:
        with _interrupts_stop_cleanly():
            view = QuietView() if as_json else LiveView()
            with view:
                result = run_demo(opts, view)
    except KeyboardInterrupt:
        typer.secho("interrupted: the agents and the simulated vehicles were stopped", err=True)
        raise typer.Exit(130) from None
    except FleetFailed as exc:
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        raise typer.Exit(1) from None
    if as_json:
        typer.echo(json.dumps(result))
    else:
        _print_summary(result)
    if not result["ok"]:
        raise typer.Exit(1)


def _origin(text: str | None) -> tuple[float, float, float] | None:
    if text is None:
        return None
    parts = [_finite(p) for p in text.split(",")]
    if len(parts) != 3 or None in parts:
        raise FleetError(f"--origin must be LAT,LON,ALT (degrees, degrees, metres AMSL), got {text!r}")
    return tuple(parts)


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
    if result.get("decision_gap_percent") is not None:
        console.print(gap_line(result) + f"; {len(result['conflicts'])} conflict(s) left at decision time")
    else:
        console.print(f"E % n/a ({result.get('gap_note') or 'not every goal has a robot of its own'}); "
                      f"optimum {result['optimal_cost']:.2f}; {len(result['conflicts'])} conflict(s) left at "
                      "decision time")
    if result.get("settled_in_flight"):
        console.print("settled in flight: " + ", ".join(f"{r} {m['from']} -> {m['to'] or 'none'}"
                                                        for r, m in result["settled_in_flight"].items()))
    radio = ("everyone hears everyone" if result["comm_range"] is None
             else f"a radio range of {result['comm_range']:.2f} m")
    # dgnn's decode exchanges come after its L rounds: say how many exchanges the times are of.
    extra = len(result["round_ms"]) - result["rounds"]
    exchanges = f" + {extra} decode exchanges" if extra > 0 else ""
    console.print(f"{result['rounds']} rounds{exchanges} over {radio} (density {100 * result['density']:.0f} %): "
                  + ", ".join(f"{ms:.0f}" for ms in result["round_ms"]) + " ms per exchange; whole assignment "
                  + (f"{result['assignment_ms']:.0f} ms" if result.get("assignment_ms") is not None else "n/a"))
    for f in result["faults"]:
        what = f"{f['kind']}:{f['robot']}" if f["robot"] else f"{f['kind']}:{f.get('rate')}"
        when = [f"applied at {f['applied_s']:.1f} s" if "applied_s" in f else "not applied"]
        for key, label in (("detected_s", "seen lost at"), ("resumed_s", "resumed at"), ("link_back_s", "back at")):
            if f.get(key) is not None:
                when.append(f"{label} {f[key]:.1f} s")
        if f.get("position_fresh_s") is not None:
            when.append(f"position fresh {f['position_fresh_s']:.2f} s after")
        if f.get("error"):
            when.append(f"error: {f['error']}")
        console.print(f"fault {what}: " + (", ".join(when) if f["robot"] else "every agent's incoming messages"))
    for r in result["reassignments"]:
        lat = f" ({r['latency_s']:.2f} s after the fault)" if r.get("latency_s") is not None else ""
        console.print(f"re-assigned {r['goal']}: {r['from'] or 'nobody'} -> {r['to'] or 'nobody'} at "
                      f"{r['at_s']:.1f} s{lat}, {r['reason'] or 're-plan'}")
    served = result["goals_served"]
    unserved = result["goals_unserved"]
    console.print(f"goals served at the end: {len(served)}/{len(goals)}"
                  + (f" (unserved: {', '.join(unserved)})" if unserved else "")
                  + (f"; lost: {', '.join(result['lost'])}" if result["lost"] else ""))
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
