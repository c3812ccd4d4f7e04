"""The fleet configuration file: who is in the fleet, how they talk, and the round parameters.

One YAML (or JSON) file is shared by every robot and the ground station; `fleet agent start
--config FILE --id ID` picks the robot. Relative paths in it are relative to the file. See
configs/fleet.yaml for an annotated example.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from agent.rejoin import DEFAULT_HOLD, HOLD_MAX
from fleet.errors import FleetError
from fleet.wire import ID_PATTERN

NEIGHBOUR_MODES = ("all", "range", "list")
# Two multicopters hovering at goals closer than this would touch, given a position error of a
# few decimetres each; a fleet of small drones may lower it in its config.
DEFAULT_GOAL_SEPARATION = 2.0
# m from the fleet origin, on every axis: no radio link reaches farther, and the squared
# distances of such goals (~1e12) stay well inside what every method computes in float32.
COORDINATE_LIMIT = 1e6
# s a goal set's or a command's issued_at may differ from the receiver's clock (fleet config
# `clock_skew`): a message dated further ahead could pin the fleet, one older is a replay.
DEFAULT_CLOCK_SKEW = 30.0
# Endpoint protocols written host:port, whose port is checked here rather than by Zenoh at open.
HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
# Where a Zenoh file named without a folder is found when it is not next to the fleet config:
# the project's own configs/ (a copied configs/fleet.yaml keeps working anywhere).
SHIPPED_CONFIGS = Path(__file__).resolve().parent.parent / "configs"


class ConfigError(FleetError):
    pass


def check_id(value: Any, what: str) -> str:
    if not isinstance(value, str) or not re.fullmatch(ID_PATTERN, value):
        raise ConfigError(f"{what} {value!r} must be 1-32 letters, digits, '_' or '-'")
    return value


@dataclasses.dataclass(frozen=True)
class RobotEntry:
    id: str
    index: int  # position in the fleet list: the tie-break order of conflict resolution
    listen: tuple[str, ...] = ()  # Zenoh endpoints this robot listens on
    autopilot: dict = dataclasses.field(default_factory=dict)
    zenoh: Path | None = None  # this robot's own Zenoh file (another radio); None = the fleet's


@dataclasses.dataclass(frozen=True)
class Neighbours:
    """The fleet's link rule; calling it answers whether robots a and b (at pa, pb) hear each other
    (fleet.mission.Link), as fleet.instances.disk_graph does for mode range."""

    mode: str = "all"  # all: everyone reachable; range: disk graph; list: explicit links
    range: float = math.inf
    links: dict[str, frozenset[str]] = dataclasses.field(default_factory=dict)

    def matrix(self, ids: list[str], positions: list) -> np.ndarray:
        """The rule over a whole mission at once: bool [P, P] (diagonal left to the caller)."""
        n = len(ids)
        if self.mode == "all":
            return np.ones((n, n), dtype=bool)
        if self.mode == "list":
            return np.array([[b in self.links.get(a, ()) for b in ids] for a in ids], dtype=bool).reshape(n, n)
        known = np.array([p is not None for p in positions])
        pos = np.array([p if p is not None else (np.nan,) * 3 for p in positions], dtype=np.float64).reshape(n, -1)
        d = np.linalg.norm(pos[:, None] - pos[None, :], axis=-1)
        return (d <= self.range) & known[:, None] & known[None, :]

    def __call__(self, a: str, b: str, pa, pb) -> bool:
        if self.mode == "all":
            return True
        if self.mode == "list":
            return b in self.links.get(a, ())
        if pa is None or pb is None:
            return False
        d = np.asarray(pa, dtype=np.float64) - np.asarray(pb, dtype=np.float64)
        return bool(np.linalg.norm(d) <= self.range)


ARRIVED_POLICIES = ("keep", "replan")


@dataclasses.dataclass(frozen=True)
class Reassign:
    """What the fleet does when robots come and go during a mission (fleet config `reassign`)."""

    on_loss: bool = True  # survivors re-assign the goals when a robot is lost
    on_join: bool = True  # a robot that joins or comes back during a mission takes part in a re-plan
    arrived: str = "keep"  # robots at their goals: keep them (others re-plan around), or replan too
    queue: bool = False  # a robot at its goal takes the next unserved goal (its goal counts as done)
    delay: float = 0.05  # s: losses and joins this close together make one re-plan
    # s a vehicle back from a loss must stay usable before its robot is offered again; doubles with
    # each loss soon after an offer (agent.rejoin), so a flapping link does not re-plan the fleet
    rejoin_hold: float = DEFAULT_HOLD


@dataclasses.dataclass(frozen=True)
class FleetConfig:
    fleet: str
    robots: tuple[RobotEntry, ...]
    neighbours: Neighbours
    ground_station: str = "ground-station"
    ground_station_listen: tuple[str, ...] = ()
    rounds: int | None = None  # L; None = the model's (dgnn) or DEFAULT_ROUNDS
    method: str = "dhba"  # the assignment method the agents run (fleet.methods.ROBOT_REGISTRY, DEFAULT_METHOD)
    exchanges_max: int | None = None  # cap on a mission's message exchanges, method and resolution together
    msg_bytes: int | None = 1400  # cap on one robot's message in one exchange (None: unlimited)
    round_timeout: float = 0.5  # s a round waits for a neighbour before going on without it
    barrier_timeout: float = 2.0  # s the start barrier waits for live robots to join a mission
    resend_share: float = 1 / 3  # a waiting robot repeats its messages after this share of round_timeout; 0: never
    refine_rounds: int | str = "auto"  # swap rounds of the refinement after the resolution (fleet.refine),
    # "auto": by the mission's team size (fleet.refine.swap_rounds); 0: none
    state_period: float = 0.25  # s between state messages
    model: Path | None = None  # None = the model shipped with the package
    decode: str = "match"  # dgnn's decision: "match" (decode_hops more exchanges) or "argmax" (the paper's)
    decode_hops: int = 3  # dgnn's match: exchanges after the model's rounds, hops seen (DEFAULT_DECODE_HOPS)
    zenoh: Path | None = None  # a Zenoh json5 file (None = built-in loopback peer settings)
    certs: Path | None = None  # mTLS certificate folder (agent.certs layout); None = no TLS
    geofence_min: tuple[float, float, float] | None = None
    geofence_max: tuple[float, float, float] | None = None
    goal_separation: float = DEFAULT_GOAL_SEPARATION  # m: closer goals in one set are refused
    default_altitude: float | None = None  # m (fleet-frame z) for goals without z; None = z is required
    reassign: Reassign = Reassign()
    # s a flying robot may hear no other robot of the fleet before it runs its autopilot's
    # failsafe (its radio is cut off); None: never. A fleet of one never triggers it.
    silence_failsafe: float | None = 30.0
    # Messages signed and checked (agent.signing): needs `certs`; on by default when certs are set.
    signing: bool = False
    clock_skew: float = DEFAULT_CLOCK_SKEW  # s, see DEFAULT_CLOCK_SKEW
    path: Path | None = None

    @property
    def robot_ids(self) -> list[str]:
        return [r.id for r in self.robots]

    def robot(self, robot_id: str) -> RobotEntry:
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise ConfigError(f"robot {robot_id!r} is not in the fleet {self.fleet!r} "
                          f"(robots: {', '.join(self.robot_ids)})")

    def index(self, robot_id: str) -> int:
        return self.robot(robot_id).index

    def endpoints(self, exclude: str | None = None) -> list[str]:
        """Every listen endpoint of the fleet but those of `exclude`: what a node connects to."""
        out = [] if exclude == self.ground_station else list(self.ground_station_listen)
        for r in self.robots:
            if r.id != exclude:
                out.extend(r.listen)
        return out

    def inside_geofence(self, pos) -> bool:
        if self.geofence_min is None or self.geofence_max is None:
            return True
        return all(lo <= float(p) <= hi for p, lo, hi in zip(pos, self.geofence_min, self.geofence_max, strict=False))


def _endpoints(value: Any, where: str) -> tuple[str, ...]:
    if value is None:
        return ()
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not all(isinstance(v, str) and "/" in v for v in value):
        raise ConfigError(f"{where}: listen must be an endpoint such as tcp/127.0.0.1:7447 or a list of them")
    for v in value:
        endpoint_port(v, where)
    return tuple(value)


def endpoint_port(endpoint: str, where: str = "endpoint") -> tuple[str, int] | None:
    """(host, port) of a host:port endpoint such as tcp/127.0.0.1:7447, checked; None for other forms.
    Zenoh would only refuse a bad port when the session opens (ZError "invalid port value")."""
    proto, _, rest = endpoint.partition("/")
    if proto not in HOST_PORT_PROTOCOLS:
        return None
    addr = rest.split("#", 1)[0].split("?", 1)[0]
    host, sep, port = addr.rpartition(":")
    if not sep or not host:
        raise ConfigError(f"{where}: endpoint {endpoint!r} needs host:port, such as {proto}/127.0.0.1:7447")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"{where}: endpoint {endpoint!r} has port {port!r}; a port is a number in 0..65535")
    return host.strip("[]"), int(port)


def _number(data: dict, key: str, default: float, where: str, positive: bool = True) -> float:
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or (
            positive and value <= 0):
        raise ConfigError(f"{where}: {key} must be a {'positive ' if positive else ''}number, got {value!r}")
    return float(value)


def _share(data: dict, key: str, default: float, where: str) -> float:
    value = _number(data, key, default, where, positive=False)
    if not 0 <= value < 1:
        raise ConfigError(f"{where}: {key} must be in [0, 1) (0: never), got {value!r}")
    return value


def _refine(data: dict, where: str) -> int | str:
    from fleet.refine import DEFAULT_REFINE_ROUNDS, check_refine_rounds

    try:
        return check_refine_rounds(data.get("refine", DEFAULT_REFINE_ROUNDS))
    except ValueError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _path(base: Path, value: Any, key: str) -> Path | None:
    if value is None:
        return None
    if not isinstance(value, str):
        raise ConfigError(f"{key} must be a path, got {value!r}")
    p = Path(value).expanduser()
    return p if p.is_absolute() else base / p


def _zenoh_path(base: Path, value: Any, key: str) -> Path | None:
    """Relative to the fleet config, as every path in it; a bare file name that is not there is the
    project's own configs/ file of that name (configs/fleet.yaml copied elsewhere names
    zenoh-loopback.json5). `fleet goals send --dry-run` says which file is used."""
    p = _path(base, value, key)
    if p is None or p.exists():
        return p
    shipped = SHIPPED_CONFIGS / str(value)
    if Path(str(value)).name == str(value) and shipped.is_file():
        return shipped
    return p  # missing: zenoh_config (and --dry-run) say so


KNOWN_KEYS = {"fleet", "robots", "neighbours", "ground_station", "rounds", "method", "exchanges_max", "msg_bytes",
              "round_timeout", "barrier_timeout", "resend_share", "refine", "state_period", "model", "decode",
              "decode_hops", "zenoh", "certs", "geofence",
              "goal_separation", "default_altitude", "reassign", "silence_failsafe", "signing", "clock_skew",
              "schema"}


def from_dict(data: Any, base: Path = Path("."), path: Path | None = None) -> FleetConfig:
    where = str(path) if path else "fleet config"
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping at the top level")
    unknown = set(data) - KNOWN_KEYS
    if unknown:
        raise ConfigError(f"{where}: unknown keys {sorted(unknown)} (known: {sorted(KNOWN_KEYS)})")
    fleet = check_id(data.get("fleet"), f"{where}: fleet name")
    raw_robots = data.get("robots")
    if not isinstance(raw_robots, list) or len(raw_robots) < 1:
        raise ConfigError(f"{where}: robots must be a non-empty list")
    robots = []
    for i, item in enumerate(raw_robots):
        if isinstance(item, str):
            item = {"id": item}
        if not isinstance(item, dict):
            raise ConfigError(f"{where}: robots[{i}] must be an id or a mapping with an id")
        extra = set(item) - {"id", "listen", "autopilot", "zenoh"}
        if extra:
            raise ConfigError(f"{where}: robots[{i}] has unknown keys {sorted(extra)}")
        rid = check_id(item.get("id"), f"{where}: robots[{i}].id")
        autopilot = item.get("autopilot") or {}
        if not isinstance(autopilot, dict):
            raise ConfigError(f"{where}: robots[{i}].autopilot must be a mapping")
        listen = _endpoints(item.get("listen"), f"{where}: robots[{i}] ({rid})")
        for v in listen:
            hp = endpoint_port(v)
            if hp is not None and hp[1] == 0:
                raise ConfigError(f"{where}: robots[{i}] ({rid}) listens on {v}: port 0 is a random port, "
                                  "which the others cannot connect to")
        autopilot = dict(autopilot)
        if isinstance(autopilot.get("signing_key"), str):  # relative to this file, as every path in it
            autopilot["signing_key"] = str(_path(base, autopilot["signing_key"], "signing_key"))
        robots.append(RobotEntry(rid, i, listen, autopilot,
                                 _zenoh_path(base, item.get("zenoh"), f"robots[{i}].zenoh")))
    ids = [r.id for r in robots]
    dup = sorted({r for r in ids if ids.count(r) > 1})
    if dup:
        raise ConfigError(f"{where}: duplicate robot ids {dup}")
    seen: dict[str, str] = {}
    for r in robots:
        for v in r.listen:
            if v in seen:
                raise ConfigError(f"{where}: robots {seen[v]} and {r.id} both listen on {v}")
            seen[v] = r.id
    gs = data.get("ground_station") or {}
    if isinstance(gs, str):
        gs = {"id": gs}
    if not isinstance(gs, dict):
        raise ConfigError(f"{where}: ground_station must be a mapping with id and listen")
    gs_id = check_id(gs.get("id", "ground-station"), f"{where}: ground_station.id")
    if gs_id in ids:
        raise ConfigError(f"{where}: the ground station id {gs_id!r} is also a robot id")
    nb = data.get("neighbours") or {"mode": "all"}
    if not isinstance(nb, dict) or nb.get("mode", "all") not in NEIGHBOUR_MODES:
        raise ConfigError(f"{where}: neighbours.mode must be one of {NEIGHBOUR_MODES}")
    mode = nb.get("mode", "all")
    if mode == "range":
        neighbours = Neighbours("range", range=_number(nb, "range", math.inf, f"{where}: neighbours"))
    elif mode == "list":
        raw = nb.get("links")
        if not isinstance(raw, dict):
            raise ConfigError(f"{where}: neighbours.links must map robot ids to lists of robot ids")
        links: dict[str, set[str]] = {r: set() for r in ids}
        for a, others in raw.items():
            if a not in links or not isinstance(others, list) or any(o not in links or o == a for o in others):
                raise ConfigError(f"{where}: neighbours.links[{a!r}] must be a list of other robots of the fleet")
            for o in others:  # radio links go both ways
                links[a].add(o)
                links[o].add(a)
        neighbours = Neighbours("list", links={k: frozenset(v) for k, v in links.items()})
    else:
        neighbours = Neighbours("all")
    rounds = data.get("rounds")
    if rounds is not None and (isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 1):
        raise ConfigError(f"{where}: rounds must be a positive integer (or left out: the model's L)")
    from fleet.methods import DEFAULT_METHOD, ROBOT_REGISTRY

    method = data.get("method", DEFAULT_METHOD)
    if method not in ROBOT_REGISTRY:
        raise ConfigError(f"{where}: method {method!r} is not one the fleet runs; choose one of "
                          + ", ".join(ROBOT_REGISTRY))
    caps = {}
    for key in ("exchanges_max", "msg_bytes"):
        v = data.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
            raise ConfigError(f"{where}: {key} must be a whole number >= 0 (msg_bytes 0 or null: no cap)")
        caps[key] = v
    # One Wi-Fi / UDP frame per robot and exchange unless the config says otherwise (as fleet assign).
    from fleet.methods._common import DEFAULT_MSG_BYTES

    caps["msg_bytes"] = DEFAULT_MSG_BYTES if "msg_bytes" not in data else (caps["msg_bytes"] or None)
    fence = data.get("geofence")
    fmin = fmax = None
    if fence is not None:
        try:
            fmin = tuple(float(v) for v in fence["min"])
            fmax = tuple(float(v) for v in fence["max"])
        except (TypeError, KeyError, ValueError):
            raise ConfigError(f"{where}: geofence must be {{min: [x, y, z], max: [x, y, z]}}") from None
        if len(fmin) != 3 or len(fmax) != 3 or any(a > b for a, b in zip(fmin, fmax, strict=True)):
            raise ConfigError(f"{where}: geofence min and max must be 3 values each, min <= max")
    default_altitude = data.get("default_altitude")
    if default_altitude is not None:
        default_altitude = _number(data, "default_altitude", 0.0, where, positive=False)
    separation = data.get("goal_separation", DEFAULT_GOAL_SEPARATION)
    if isinstance(separation, bool) or not isinstance(separation, int | float) or not 0 <= separation < math.inf:
        raise ConfigError(f"{where}: goal_separation must be a number of metres >= 0, got {separation!r}")
    reassign = _reassign(data.get("reassign"), where)
    silence = data.get("silence_failsafe", 30.0)
    if silence is not None:
        silence = _number(data, "silence_failsafe", 30.0, where)
    from fleet.methods.dgnn_robot import DECODES, DEFAULT_DECODE_HOPS, MAX_DECODE_HOPS

    decode = data.get("decode", "match")
    if decode not in DECODES:
        raise ConfigError(f"{where}: decode must be one of {', '.join(DECODES)} (dgnn's decision), got {decode!r}")
    decode_hops = data.get("decode_hops", DEFAULT_DECODE_HOPS)
    if isinstance(decode_hops, bool) or not isinstance(decode_hops, int) or not 1 <= decode_hops <= MAX_DECODE_HOPS:
        raise ConfigError(f"{where}: decode_hops must be a whole number from 1 to {MAX_DECODE_HOPS} (exchanges of "
                          f"dgnn's match decode), got {decode_hops!r}")
    certs = _path(base, data.get("certs"), "certs")
    signing = data.get("signing", certs is not None)
    if not isinstance(signing, bool):
        raise ConfigError(f"{where}: signing must be true or false, got {signing!r}")
    if signing and certs is None:
        raise ConfigError(f"{where}: signing needs the fleet's keys: set certs (made by `fleet certs init`), "
                          "or signing: false")
    return FleetConfig(
        fleet=fleet, robots=tuple(robots), neighbours=neighbours, ground_station=gs_id,
        ground_station_listen=_endpoints(gs.get("listen"), f"{where}: ground_station"), rounds=rounds,
        method=method, exchanges_max=caps["exchanges_max"], msg_bytes=caps["msg_bytes"],
        round_timeout=_number(data, "round_timeout", 0.5, where),
        barrier_timeout=_number(data, "barrier_timeout", 2.0, where),
        resend_share=_share(data, "resend_share", 1 / 3, where), refine_rounds=_refine(data, where),
        state_period=_number(data, "state_period", 0.25, where),
        model=_path(base, data.get("model"), "model"), decode=decode, decode_hops=decode_hops,
        zenoh=_zenoh_path(base, data.get("zenoh"), "zenoh"),
        certs=certs, geofence_min=fmin, geofence_max=fmax,
        goal_separation=float(separation), default_altitude=default_altitude, reassign=reassign,
        silence_failsafe=silence, signing=signing,
        clock_skew=_number(data, "clock_skew", DEFAULT_CLOCK_SKEW, where), path=path)


def _reassign(raw: Any, where: str) -> Reassign:
    if raw is None:
        return Reassign()
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: reassign must be a mapping (on_loss, on_join, arrived, queue, delay, "
                          "rejoin_hold)")
    known = {f.name for f in dataclasses.fields(Reassign)}
    unknown = set(raw) - known
    if unknown:
        raise ConfigError(f"{where}: reassign has unknown keys {sorted(unknown)} (known: {sorted(known)})")
    for key in ("on_loss", "on_join", "queue"):
        if key in raw and not isinstance(raw[key], bool):
            raise ConfigError(f"{where}: reassign.{key} must be true or false")
    if raw.get("arrived", "keep") not in ARRIVED_POLICIES:
        raise ConfigError(f"{where}: reassign.arrived must be one of {ARRIVED_POLICIES}, got {raw['arrived']!r}")
    delay = _number(raw, "delay", 0.05, f"{where}: reassign", positive=False)
    hold = _number(raw, "rejoin_hold", DEFAULT_HOLD, f"{where}: reassign", positive=False)
    if not 0 <= hold <= HOLD_MAX:
        raise ConfigError(f"{where}: reassign.rejoin_hold must be from 0 to {HOLD_MAX:g} s, got {hold!r}")
    return Reassign(**{k: raw[k] for k in ("on_loss", "on_join", "arrived", "queue") if k in raw}, delay=delay,
                    rejoin_hold=hold)


def load(path: str | Path) -> FleetConfig:
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8-sig")  # a BOM from a Windows editor is harmless
    except OSError as exc:
        raise ConfigError(f"cannot read the fleet config {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path} is not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset {exc.start}): "
                          "a fleet config is a YAML or JSON text file") from None
    try:
        if path.suffix == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except (ValueError, ImportError) as exc:
        raise ConfigError(f"{path} is not valid {'JSON' if path.suffix == '.json' else 'YAML'}: {exc}") from None
    except Exception as exc:  # yaml.YAMLError without importing yaml up front
        raise ConfigError(f"{path} is not valid YAML: {exc}") from None
    return from_dict(data, path.parent, path)


def coordinates_error(ids, positions) -> str | None:
    """Why a goal set's coordinates cannot be flown (None: they can): every coordinate finite and
    within COORDINATE_LIMIT of the fleet origin. The ground station refuses such a set before
    publishing it, and an agent that gets one anyway refuses it whole (an invalid goal invalidates
    the goal set)."""
    pos = np.asarray(positions, dtype=np.float64).reshape(len(ids), -1)
    bad = ~(np.isfinite(pos) & (np.abs(pos) <= COORDINATE_LIMIT)).all(axis=1)
    if not bad.any():
        return None
    names = [str(ids[i]) for i in np.flatnonzero(bad)[:5]]
    return (f"{int(bad.sum())} goal(s) beyond {COORDINATE_LIMIT:.0e} m of the fleet origin or not finite: "
            f"{', '.join(names)}")
