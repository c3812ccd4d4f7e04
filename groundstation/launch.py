"""Start a fleet of agent processes on this machine: for tests, benches and `fleet demo`.

    with launch(workdir, positions=[[0, 0, 0], [5, 0, 0], ...]) as fl:
        with fl.ground_station() as gs:
            gs.wait_ready()
            goals = gs.publish_goals(ids, goal_positions)
            result = gs.collect(goals, gs.ready, timeout=10)

Each agent is a real daemon process, what `fleet agent start` executes once its options are
checked (`agent.run`; never a fork: a process forked after zenoh.open hangs), with its own loopback
port; the fleet config, Zenoh file and logs are written in `workdir`. Leaving the block stops every
agent with SIGTERM (SIGKILL after a grace period).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import random
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import yaml

from agent import config as fleet_config
from agent.run import daemon_command
from fleet.errors import FleetError

REPO_CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _ephemeral_range() -> tuple[int, int]:
    """The ports the OS hands out for outgoing connections (Linux's default where it does not say)."""
    try:
        low, high = map(int, Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
        return low, high
    except (OSError, ValueError):
        return 32768, 60999


def _bindable(port: int) -> bool:
    """Nobody holds `port` on loopback, in TCP or UDP (a fleet listens in TCP; a MAVLink link in UDP)."""
    for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return False
    return True


def _safe_range() -> tuple[int, int]:
    """[first, last) of the ports `free_ports` draws from: below the OS's ephemeral range. A port the
    OS picked itself (bind to 0) is an ephemeral one: between its check and the agent's bind, another
    agent's outgoing Zenoh connection could be given it as its local port (CI once saw "tcp/...: is in
    use" so). Below the range only another listener can take it, which `_bindable` sees."""
    low, _ = _ephemeral_range()
    return (10_000 if low > 12_000 else 1024), low


def free_ports(count: int, step: int | None = None) -> list[int]:
    """`count` distinct ports nobody listens on now, below the ephemeral range; with `step`, a series
    base, base + step, ... (simulators listening at such a series, as SITL instances do)."""
    first, last = _safe_range()
    span = 0 if step is None else step * (count - 1)
    rng = random.SystemRandom()
    ports: list[int] = []
    for _ in range(100 * count):
        if step is None:
            port = rng.randrange(first, last)
            if port not in ports and _bindable(port):
                ports.append(port)
        else:
            base = rng.randrange(first, last - span)
            series = [base + step * i for i in range(count)]
            if all(map(_bindable, series)):
                ports = series
        if len(ports) == count:
            return ports
    raise FleetError(f"no {count} free loopback ports between {first} and {last}")


# Beyond this many robots on one machine, the fleet's timings are relaxed (the Zenoh lease here; the
# demo's round and offboard-loss timeouts): every agent and vehicle shares the same few cores.
CROWDED_FLEET = 20


def loopback_lease_ms(robots: int) -> int:
    """The Zenoh link lease of a fleet on one machine: configs/zenoh-loopback.json5's 3 s up to
    CROWDED_FLEET robots (a stopped agent is seen lost soon), 10 s (Zenoh's default) beyond. Every node
    keeps a link to every other, with a keep-alive each quarter lease: at 50 robots the 3 s lease cost
    each agent ~7 ms/s of CPU (Zenoh idle 13.8 -> 6.6 ms/s with 10 s), a third of a core of this machine."""
    return 3000 if robots <= CROWDED_FLEET else 10_000


def _loopback_zenoh(workdir: Path, lease_ms: int) -> Path:
    """configs/zenoh-loopback.json5 in `workdir`, with its link lease set to `lease_ms`."""
    src = REPO_CONFIGS / "zenoh-loopback.json5"
    dst = workdir / "zenoh-loopback.json5"
    if not src.exists():  # an installed package without the repository's configs/
        dst.write_text('{mode: "peer", scouting: {multicast: {enabled: false}, gossip: {enabled: true}, '
                       'delay: 100}, connect: {retry: {period_init_ms: 100, period_max_ms: 400, '
                       f'period_increase_factor: 2}}, transport: {{shared_memory: {{enabled: false}}, '
                       f'link: {{tx: {{lease: {lease_ms}}}}}}}}}\n')
        return dst
    text, found = re.subn(r"\blease:\s*\d+", f"lease: {lease_ms}", src.read_text())
    if found != 1:
        raise FleetError(f"{src}: expected one transport lease to set, found {found}")
    dst.write_text(text)
    return dst


def write_fleet_config(workdir: str | Path, positions, *, fleet: str = "test", ids: list[str] | None = None,
                       neighbours: dict | None = None, round_timeout: float = 0.5, barrier_timeout: float = 2.0,
                       model: str | Path | None = None, secure: bool = False, state_period: float = 0.25,
                       rounds: int | None = None, method: str | None = None, exchanges_max: int | None = None,
                       msg_bytes: int | None = None,
                       zenoh: str | Path | None = None, geofence: dict | None = None,
                       robot_zenoh: dict[str, str | Path] | None = None,
                       autopilot: str | dict | list[str | dict] = "static") -> Path:
    """A fleet config for robots at fixed `positions` (static autopilot links) on free loopback ports.
    `robot_zenoh` gives some robots their own Zenoh file. `autopilot`: "static" (the vehicle stays
    put), "kinematic" (agent.autopilot.KinematicAutopilot starting there), a dict of agent.autopilot
    options used for every robot (a kinematic one gets its start_position filled in), or a list of
    those, one per robot (e.g. each its own MAVLink link). Without `zenoh`, the loopback file is
    written beside it with the lease for the fleet's size (loopback_lease_ms)."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    n = len(positions)
    ids = ids or [f"r{i}" for i in range(n)]
    if len(ids) != n:
        raise FleetError("one id per position")
    if isinstance(autopilot, list | tuple):
        if len(autopilot) != n:
            raise FleetError(f"autopilot: one entry per robot ({n}), got {len(autopilot)}")
        autopilots = list(autopilot)
    else:
        autopilots = [autopilot] * n
    ports = free_ports(n + 1)
    proto = "tls" if secure else "tcp"
    data = {
        "fleet": fleet,
        "robots": [{"id": rid, "listen": f"{proto}/127.0.0.1:{port}", "autopilot": _autopilot(kind, pos)}
                   for rid, pos, port, kind in zip(ids, positions, ports[1:], autopilots, strict=True)],
        "ground_station": {"id": "ground-station", "listen": f"{proto}/127.0.0.1:{ports[0]}"},
        "neighbours": neighbours or {"mode": "all"},
        "round_timeout": round_timeout, "barrier_timeout": barrier_timeout, "state_period": state_period,
        "zenoh": str(zenoh or _loopback_zenoh(workdir, loopback_lease_ms(n))),
    }
    for entry in data["robots"]:
        if robot_zenoh and entry["id"] in robot_zenoh:
            entry["zenoh"] = str(robot_zenoh[entry["id"]])
    if model is not None:
        data["model"] = str(model)
    if geofence is not None:
        data["geofence"] = geofence
    if secure:
        data["certs"] = str(workdir / "certs")
    if rounds is not None:
        data["rounds"] = rounds  # the agents then refuse a model of another L
    for key, value in (("method", method), ("exchanges_max", exchanges_max), ("msg_bytes", msg_bytes)):
        if value is not None:
            data[key] = value
    path = workdir / "fleet.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    if secure:
        from agent import certs

        certs.init(workdir / "certs", fleet, ids, "ground-station")
    return path


def _autopilot(kind: str | dict, pos) -> dict:
    pos = [float(v) for v in pos]
    if kind == "static":
        return {"kind": "static", "position": pos}
    if kind == "kinematic":
        kind = {"kind": "kinematic"}
    if not isinstance(kind, dict):
        raise FleetError(f"autopilot must be 'static', 'kinematic' or a mapping of options, got {kind!r}")
    options = dict(kind)
    if options.get("kind") == "kinematic":  # the point vehicle starts where the robot stands
        options.setdefault("start_position", pos + [0.0] * (3 - len(pos)))
    return options


def random_model(path: str | Path, seed: int = 0, variant: str = "fleet") -> Path:
    """A model file with random weights of the shipped shapes (tests and benches without training).
    torch runs in a child process, so the caller needs none."""
    code = ("import sys, torch; from fleet.model import DGNNGA, to_model_file; from fleet.modelconfig import VARIANTS; "
            "torch.manual_seed(int(sys.argv[2])); to_model_file(DGNNGA(VARIANTS[sys.argv[3]])).save(sys.argv[1])")
    subprocess.run([sys.executable, "-c", code, str(path), str(seed), variant], check=True)
    return Path(path)


def agent_env() -> dict:
    env = dict(os.environ)
    # Ten agents share two cores: one BLAS thread each, or numpy's thread pools fight for them.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = "1"
    return env


def lower_priority(pid: int, nice: int) -> None:
    """Give process `pid` (an agent, just started) the niceness `nice`, best effort. Each agent runs in
    a session of its own, and where Linux groups the scheduling by session (autogroup, the default
    on desktops and on this machine) a process's own niceness only orders it within its session:
    every agent's session would weigh as much as the whole demo's, so the session's is set too."""
    with contextlib.suppress(OSError):  # lowering one's own child's priority is allowed
        os.setpriority(os.PRIO_PROCESS, pid, nice)
    with contextlib.suppress(OSError):  # no autogroup here: nothing to do
        with open(f"/proc/{pid}/autogroup", "w") as fh:
            fh.write(str(nice))


@dataclasses.dataclass
class Fleet:
    config_path: Path
    cfg: fleet_config.FleetConfig
    workdir: Path
    procs: dict[str, subprocess.Popen] = dataclasses.field(default_factory=dict)
    started: dict[str, float] = dataclasses.field(default_factory=dict)
    log_level: str = "info"
    exit_after: dict[str, str] = dataclasses.field(default_factory=dict)  # fault drill per robot (PHASE:K)
    drop_rate: float = 0.0  # fault drill: every agent loses this share of its incoming mission messages
    nice: int = 0  # the agents' niceness (the demo's crowded fleets: its vehicles and station come first)

    def start(self, robot_id: str) -> subprocess.Popen:
        old = self.procs.get(robot_id)
        if old is not None and old.poll() is None:
            raise FleetError(f"agent {robot_id} is already running")
        logs = self.workdir / "logs"
        logs.mkdir(exist_ok=True)
        with open(logs / f"{robot_id}.log", "ab") as log:
            # What `fleet agent start` executes, without its interpreter (agent.run); the drop rate also
            # for an agent started again: the radio stays as lossy.
            command = daemon_command(self.config_path, robot_id, self.log_level, self.exit_after.get(robot_id),
                                     self.drop_rate)
            proc = subprocess.Popen(command, stdout=log,
                                    stderr=subprocess.STDOUT, env=agent_env(), start_new_session=True)
        if self.nice:
            lower_priority(proc.pid, self.nice)
        self.procs[robot_id] = proc
        self.started[robot_id] = time.monotonic()
        return proc

    def signal(self, robot_id: str, sig: int) -> None:
        proc = self.procs[robot_id]
        if proc.poll() is None:
            os.kill(proc.pid, sig)

    def kill(self, robot_id: str) -> None:
        self.signal(robot_id, signal.SIGKILL)
        self.procs[robot_id].wait(5)

    def log(self, robot_id: str) -> str:
        path = self.workdir / "logs" / f"{robot_id}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def ground_station(self, **kw):
        """A ground station session (listen=() for an extra observer beside a running one)."""
        from groundstation.station import GroundStation

        return GroundStation(self.cfg, **kw)

    def wait_ready(self, robots: list[str] | None = None, timeout: float = 30.0) -> set[str]:
        """Wait until the agents have declared ready (an observer session of the ground station)."""
        want = set(robots if robots is not None else self.procs)
        with self.ground_station(listen=()) as gs:  # no listen port: the ground station may be running
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                if gs.wait(lambda: want <= gs.ready, 0.2):
                    return set(gs.ready)
                dead = [r for r in want if r in self.procs and self.procs[r].poll() is not None]
                if dead:
                    raise FleetError(f"agent(s) {', '.join(dead)} exited: " + self.log(dead[0])[-2000:])
            raise FleetError(f"agents not ready after {timeout} s: {sorted(want - gs.ready)}")

    def stop(self, timeout: float = 10.0) -> dict[str, int | None]:
        """SIGTERM every agent, SIGKILL those still running after `timeout`; their exit codes."""
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                proc.send_signal(signal.SIGCONT)  # a stopped agent (fault drill) would never see the SIGTERM
        deadline = time.monotonic() + timeout
        codes = {}
        for rid, proc in self.procs.items():
            try:
                codes[rid] = proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
                codes[rid] = None  # did not stop on SIGTERM
        return codes


@contextlib.contextmanager
def launch(workdir: str | Path, positions=None, *, config: str | Path | None = None, start: list[str] | None = None,
           wait: bool = True, ready_timeout: float = 30.0, log_level: str = "info",
           exit_after: dict[str, str] | None = None, drop_rate: float = 0.0, nice: int = 0, **config_options):
    """Write a fleet config (or use `config`), start the agents (`start`: which ids, default all) and
    wait until they are ready. Yields a Fleet; every agent is stopped on the way out. `exit_after`:
    robots that leave right after publishing PHASE:K (`fleet agent start --exit-after`); `drop_rate`:
    each agent loses that share of its incoming mission messages (`fleet agent start --drop-rate`);
    `nice`: the agents' niceness."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    if config is None:
        if positions is None:
            raise FleetError("launch needs robot positions or a fleet config")
        config = write_fleet_config(workdir, positions, **config_options)
    config = Path(config)
    fl = Fleet(config, fleet_config.load(config), workdir, log_level=log_level, exit_after=exit_after or {},
               drop_rate=drop_rate, nice=nice)
    try:
        for rid in (start if start is not None else fl.cfg.robot_ids):
            fl.start(rid)
        if wait:
            fl.wait_ready(timeout=ready_timeout)
        yield fl
    finally:
        fl.stop()
