"""The wire format between agents and the ground station: key expressions and msgpack messages.

Pure computation, no I/O (no zenoh here): the agent and the ground station hand bytes and keys in
and get validated messages out. docs/protocol.md is the readable version of this file.

Keys all start with `fleet/v2/<fleet>/`; the version segment changes with any incompatible
change of a key or a message. Every message is a msgpack map with `v` (SCHEMA_VERSION), `kind`,
`fleet` and the fields of its kind; tensors are maps {dtype, shape, data} with little-endian
dtypes. `decode(key, payload)` parses the key, checks that the payload agrees with it (kind,
fleet, mission, round, sender) and validates every field, raising WireError with the reason.
"""

from __future__ import annotations

import dataclasses
import math
import re
import zlib
from typing import Any

import msgpack
import numpy as np

SCHEMA_VERSION = 2  # 2: method exchanges of any method (Exchange), decisions name their method
KEY_VERSION = "v2"  # v2: exchanges addressed to a neighbour (to/<robot>/...), decisions under done/
ID_PATTERN = r"[A-Za-z0-9_-]{1,32}"
MISSION_PATTERN = r"[A-Za-z0-9_-]{1,64}"
MAX_PAYLOAD = 1 << 20  # bytes: a goal set of a few thousand goals fits; anything larger is refused
MAX_GOALS = 4096
MAX_MISSING = 256  # robots a repeated join names as not heard (a larger gap: the barrier times out)
MAX_PRIORITY = 1000
COMMANDS = ("land", "hold", "rtl")
TENSOR_DTYPES = ("<f4", "<f8", "<i4", "<u2")  # <u2: indices and counts that stay below 65,536
_ITEMSIZE = {dt: np.dtype(dt).itemsize for dt in TENSOR_DTYPES}
MAX_FIELDS = 16  # fields of one method message
METHOD_PATTERN = r"[a-z][a-z0-9-]{0,31}"

_ID = re.compile(ID_PATTERN)
_METHOD = re.compile(METHOD_PATTERN)
_MISSION = re.compile(MISSION_PATTERN)


class WireError(ValueError):
    """A message that does not follow the protocol; `reason` is a short counter name."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


# ---------------------------------------------------------------------------- keys

def prefix(fleet: str) -> str:
    return f"fleet/{KEY_VERSION}/{fleet}"


def goals_key(fleet: str) -> str:
    return f"{prefix(fleet)}/gs/goals"


def command_key(fleet: str) -> str:
    return f"{prefix(fleet)}/gs/command"


def ground_station_keys(fleet: str) -> str:
    """Everything only the ground station may publish (what the access control rules guard)."""
    return f"{prefix(fleet)}/gs/*"


def alive_key(fleet: str, robot: str) -> str:
    """Liveliness token of a running agent (declared once its session is open)."""
    return f"{prefix(fleet)}/alive/{robot}"


def ready_key(fleet: str, robot: str = "*") -> str:
    """Liveliness token of an agent ready to take part in a mission (model loaded, subscribed)."""
    return f"{prefix(fleet)}/ready/{robot}"


def state_key(fleet: str, robot: str = "*") -> str:
    return f"{prefix(fleet)}/state/{robot}"


def flight_key(fleet: str, robot: str = "*") -> str:
    """A state (kind `state`, no info) published only while the robot flies to a goal it claims:
    what the agents subscribe to for settling conflicts in flight. A key of its own, so that the
    periodic states are not routed to every agent, least of all during a mission."""
    return f"{prefix(fleet)}/flight/{robot}"


def replan_key(fleet: str, robot: str = "*") -> str:
    """A robot's proposal to re-assign the standing mission's goals (a loss, a join, a goal done)."""
    return f"{prefix(fleet)}/replan/{robot}"


def current_key(fleet: str, robot: str = "*") -> str:
    """Queryable: each agent serves the standing mission as a Replan (its goal set and generation),
    for `fleet goals add/remove` to build on."""
    return f"{prefix(fleet)}/current/{robot}"


def assignment_key(fleet: str, robot: str = "*") -> str:
    """Queryable: each agent serves the last mission's assignment as it knows it."""
    return f"{prefix(fleet)}/assignment/{robot}"


def mission_keys(fleet: str) -> str:
    """What every agent hears of a mission: joins, and the exchanges of robots that broadcast."""
    return f"{prefix(fleet)}/mission/**"


def addressed_keys(fleet: str, robot: str) -> str:
    """The exchanges addressed to one robot by its neighbours (neighbour-scoped traffic)."""
    return f"{prefix(fleet)}/to/{robot}/**"


def done_keys(fleet: str) -> str:
    """Every robot's decisions (the ground station listens; agents learn their neighbours'
    decisions from their final claims, so their traffic does not grow with the fleet)."""
    return f"{prefix(fleet)}/done/*/*"


def join_key(fleet: str, mission: str, robot: str) -> str:
    return f"{prefix(fleet)}/mission/{mission}/join/{robot}"


def _to(fleet: str, to: str | None) -> str:
    return prefix(fleet) if to is None else f"{prefix(fleet)}/to/{to}"


# The phases of a mission's exchanges, in order: the method's rounds, the conflict resolution, and
# the refinement's two (fleet.refine); each has its key segment and its message kind.
EXCHANGE_PHASES = ("round", "resolve", "settle", "swap")


def exchange_key(fleet: str, mission: str, phase: str, rnd: int, robot: str, to: str | None = None) -> str:
    """An exchange of a phase, broadcast or (`to`) addressed to one neighbour."""
    return f"{_to(fleet, to)}/mission/{mission}/{phase}/{rnd}/{robot}"


def round_key(fleet: str, mission: str, rnd: int, robot: str, to: str | None = None) -> str:
    """A method exchange, broadcast or (`to`) addressed to one neighbour."""
    return exchange_key(fleet, mission, "round", rnd, robot, to)


def claim_key(fleet: str, mission: str, rnd: int, robot: str, to: str | None = None) -> str:
    return exchange_key(fleet, mission, "resolve", rnd, robot, to)


def done_key(fleet: str, mission: str, robot: str) -> str:
    return f"{prefix(fleet)}/done/{mission}/{robot}"


def message_key(msg, to: str | None = None) -> str:
    """The key a mission message (Join, Exchange, Done) is published on; an Exchange may be
    addressed `to` one robot."""
    if isinstance(msg, Join):
        return join_key(msg.fleet, msg.mission, msg.robot)
    if isinstance(msg, Exchange):
        return exchange_key(msg.fleet, msg.mission, msg.phase, msg.round, msg.robot, to)
    if isinstance(msg, Done):
        return done_key(msg.fleet, msg.mission, msg.robot)
    raise TypeError(f"not a mission message: {type(msg).__name__}")


@dataclasses.dataclass(frozen=True)
class Key:
    kind: str  # goals, command, state, replan, join, round, claim, settle, swap, done
    fleet: str
    robot: str | None = None
    mission: str | None = None
    round: int | None = None
    to: str | None = None  # the robot an exchange is addressed to (None: broadcast)


_KEY = re.compile(r"fleet/([^/]+)/([^/]+)/(?:gs/(goals|command)|(state|flight|replan|current)/([^/]+)"
                  r"|done/([^/]+)/([^/]+)"
                  r"|(?:to/([^/]+)/)?mission/([^/]+)/(?:(join)/([^/]+)|(round|resolve|settle|swap)/([0-9]{1,4})/([^/]+)))")
_CLAIM_KIND = {"round": "round", "resolve": "claim", "settle": "settle", "swap": "swap"}


def parse_key(key: str) -> Key:
    k = _KEY.fullmatch(str(key))
    if k is None:
        if not str(key).startswith("fleet/"):
            raise WireError("foreign", f"key {key!r} is not a fleet key")
        if str(key).split("/")[1:2] != [KEY_VERSION]:
            raise WireError("version", f"key {key!r}: this agent speaks {KEY_VERSION}")
        raise WireError("bad_key", f"unknown key {key!r}")
    (version, fleet, gs, state, state_robot, done_mission, done_robot, to, mission, join, join_robot, rr, rnd,
     rr_robot) = k.groups()
    if version != KEY_VERSION:
        raise WireError("version", f"key version {version!r}, this agent speaks {KEY_VERSION}")
    if not _ID.fullmatch(fleet):
        raise WireError("bad_key", f"fleet segment {fleet!r}")
    if gs is not None:
        return Key(gs, fleet)
    if state is not None:
        return Key("replan" if state in ("replan", "current") else "state", fleet, _robot(state_robot))
    if done_mission is not None:
        mission, join, join_robot = done_mission, "done", done_robot
    if not _MISSION.fullmatch(mission):
        raise WireError("bad_key", f"mission segment {mission!r}")
    if join is not None:
        if to is not None:
            raise WireError("bad_key", "joins are not addressed")
        return Key(join, fleet, _robot(join_robot), mission)
    return Key(_CLAIM_KIND[rr], fleet, _robot(rr_robot), mission, int(rnd), None if to is None else _robot(to))


_PEEK_PHASES = frozenset((*EXCHANGE_PHASES, "join"))


def peek_key(key: str) -> tuple[str, str, int, str] | None:
    """(phase, mission, exchange, sender) of a mission key, or None: a quick look, no validation.

    For the agent's receive path, which files messages raw and must tell from the key alone whether
    one completes what it waits for; `parse_key` and `decode` judge the message when it is read.
    The phase is the protocol's ("join" or one of EXCHANGE_PHASES); a join's exchange is 0."""
    parts = key.split("/")
    if len(parts) > 7 and parts[3] == "to":
        del parts[3:5]
    if len(parts) < 7 or parts[3] != "mission":
        return None
    phase = parts[5]
    if phase not in _PEEK_PHASES:
        return None
    if phase == "join":
        return (phase, parts[4], 0, parts[6]) if len(parts) == 7 else None
    if len(parts) != 8 or not parts[6].isdigit():
        return None
    return phase, parts[4], int(parts[6]), parts[7]


def _robot(segment: str) -> str:
    if not _ID.fullmatch(segment):
        raise WireError("bad_key", f"sender segment {segment!r}")
    return segment


# ---------------------------------------------------------------------------- tensors

def pack_tensor(a: np.ndarray, dtype: str) -> dict:
    a = np.ascontiguousarray(a, dtype=np.dtype(dtype))
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


def unpack_tensor(obj: Any, field: str, dtype: str | tuple[str, ...], ndim: int, allow_inf: bool = False) -> np.ndarray:
    # Written for speed: an agent decodes (N-1) x 3 of these per round.
    if type(obj) is not dict or len(obj) != 3:
        raise WireError("schema", f"{field} is not a tensor {{dtype, shape, data}}")
    dt, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if dt != dtype and (isinstance(dtype, str) or dt not in dtype):
        raise WireError("dtype", f"{field} has dtype {dt!r}, expected {dtype}")
    if type(shape) is not list or len(shape) != ndim or not all(type(s) is int and 0 <= s <= 1 << 18 for s in shape):
        raise WireError("shape", f"{field} shape {shape!r} is not {ndim}-D")
    count = shape[0] if ndim == 1 else math.prod(shape)
    itemsize = _ITEMSIZE[dt]
    if type(data) is not bytes or len(data) != count * itemsize:
        raise WireError("shape", f"{field} data length does not match shape {shape}")
    a = np.frombuffer(data, dtype=dt)
    if ndim != 1:
        a = a.reshape(shape)
    if dt[1] == "f" and not (np.isfinite(a).all() or (allow_inf and not np.isnan(a).any())):
        raise WireError("not_finite", f"{field} has NaN" + ("" if allow_inf else " or inf"))
    return a


# ---------------------------------------------------------------------------- messages

@dataclasses.dataclass(frozen=True)
class GoalSet:
    """A mission: the goals to assign, published by the ground station (or derived from one by a
    Replan: then `base`, `generation` and `proposer` say which)."""

    fleet: str
    mission: str
    issued_at: float  # unix seconds at the ground station: a later goal set supersedes an earlier one
    ids: tuple[str, ...]
    positions: np.ndarray  # float64 [M, 3], fleet frame ENU metres
    priorities: np.ndarray | None = None  # int64 [M]: higher first when goals outnumber robots
    base: str | None = None  # a re-plan's ground-station mission
    generation: int = 0
    proposer: str = ""
    reason: str = ""

    @property
    def order(self) -> tuple[float, str, int, str]:
        """Which of two goal sets is newer: the ground station's time, then a re-plan after its base
        (a later generation first, ties broken by the proposer's id, the same at every robot)."""
        return (self.issued_at, self.base or self.mission, self.generation, self.proposer)

    @property
    def base_mission(self) -> str:
        return self.base or self.mission


MAX_GENERATION = 1 << 20


def replan_mission(base: str, generation: int, proposer: str) -> str:
    """The id of a re-plan: every robot derives the same from the proposal (<= 64 characters)."""
    return f"{base[:44]}-re{generation}-{zlib.crc32(proposer.encode()):08x}"


@dataclasses.dataclass(frozen=True)
class Replan:
    """A robot's proposal to re-assign the goals of a ground-station goal set among the robots ready
    now: after a robot was lost or joined, or a goal was done (queue mode). It names no goal of its
    own: the goals are the base's, less those `done`, so a robot cannot send the fleet anywhere new."""

    fleet: str
    robot: str  # the proposer
    base: GoalSet  # the ground station's goal set, as it sent it
    generation: int  # a later generation supersedes an earlier one
    reason: str  # e.g. "lost r3", "joined r2", "done g1"
    done: tuple[str, ...] = ()  # goal ids served and finished, left out from now on
    proposed_at: float = 0.0  # unix s at the proposer (for the record: order is by generation)

    def goals(self) -> GoalSet:
        done = set(self.done)
        keep = [i for i, g in enumerate(self.base.ids) if g not in done]
        b = self.base
        return GoalSet(self.fleet, replan_mission(b.mission, self.generation, self.robot), b.issued_at,
                       tuple(b.ids[i] for i in keep), b.positions[keep],
                       None if b.priorities is None else b.priorities[keep], b.mission, self.generation,
                       self.robot, self.reason)


@dataclasses.dataclass(frozen=True)
class Command:
    fleet: str
    command: str  # land, hold, rtl
    robots: tuple[str, ...] | None  # None = every robot
    issued_at: float
    id: str


@dataclasses.dataclass(frozen=True)
class State:
    fleet: str
    robot: str
    time: float
    position: tuple[float, float, float] | None
    status: str
    mission: str | None
    goal: int | None
    goal_id: str | None
    info: dict  # autopilot status, counters, last timings: small maps of scalars
    # What `goal` costs the robot (mission costs): its claim for settling conflicts in flight. None
    # unless it is flying to a goal of `mission`.
    cost: float | None = None


@dataclasses.dataclass(frozen=True)
class Join:
    """Start barrier of a mission: the robot has the goal set (or sits the mission out).

    It may carry the robot's exchange-0 message when the method needs nothing of the mission's
    graph for it (DGNN-GA): the barrier and exchange 0 then cost one message instead of two."""

    fleet: str
    mission: str
    robot: str
    position: tuple[float, float, float] | None
    sit_out: bool
    round0: Exchange | None = None
    # A repeated join of a robot still at the barrier: the robots whose join it has not heard (each
    # answers with its own join, also after it has decided: the one lost join was theirs).
    missing: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class Exchange:
    """One exchange of one robot: a round of the mission's method (`phase` "round"), of the
    conflict resolution ("resolve"), or of the refinement ("settle", "swap"). `fields` are the
    method's message (fleet.methods.per_robot: each method lists its fields; scalars are ints or
    floats, tensors numpy arrays). `final`: the
    sender has stopped this phase and stands by this message for every later exchange of it."""

    fleet: str
    mission: str
    robot: str
    phase: str  # one of EXCHANGE_PHASES
    round: int
    method: str
    fields: dict
    final: bool = False


@dataclasses.dataclass(frozen=True)
class Done:
    """A robot's decision for a mission."""

    fleet: str
    mission: str
    robot: str
    goal: int  # after conflict resolution, -1 = none
    goal_id: str | None
    cost: float  # inf when goal is -1
    choice: int  # the method's choice before resolution
    position: tuple[float, float, float]  # where the robot was when it computed its costs
    scores: np.ndarray  # float32 [M]: s_ij of the decoder (dgnn); empty for other methods
    participants: tuple[str, ...]
    timings: dict  # arrived, decided (unix s), rounds_ms, resolve_rounds, timeouts, ...
    method: str = "dgnn"
    exchanges: int = 0  # message exchanges that carried information: the method's plus the resolution's


def _base(kind: str, fleet: str) -> dict:
    return {"v": SCHEMA_VERSION, "kind": kind, "fleet": fleet}


def _pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _position(p) -> list[float] | None:
    return None if p is None else [float(v) for v in p]


def encode(msg) -> bytes:
    """Message dataclass -> msgpack bytes."""
    if isinstance(msg, GoalSet):
        d = _base("goals", msg.fleet) | _goal_fields(msg)
    elif isinstance(msg, Replan):
        d = _base("replan", msg.fleet) | {"robot": msg.robot, "base": _goal_fields(msg.base),
                                          "generation": int(msg.generation), "reason": msg.reason,
                                          "done": list(msg.done), "proposed_at": float(msg.proposed_at)}
    elif isinstance(msg, Command):
        d = _base("command", msg.fleet) | {"command": msg.command, "issued_at": float(msg.issued_at), "id": msg.id,
                                           "robots": None if msg.robots is None else list(msg.robots)}
    elif isinstance(msg, State):
        d = _base("state", msg.fleet) | {"robot": msg.robot, "t": float(msg.time), "pos": _position(msg.position),
                                         "status": msg.status, "mission": msg.mission, "goal": msg.goal,
                                         "goal_id": msg.goal_id, "info": msg.info,
                                         "cost": None if msg.cost is None else float(msg.cost)}
    elif isinstance(msg, Join):
        d = _base("join", msg.fleet) | {"mission": msg.mission, "robot": msg.robot,
                                        "pos": _position(msg.position), "sit_out": bool(msg.sit_out)}
        if msg.round0 is not None:
            d["round0"] = _exchange_fields(msg.round0)
        if msg.missing:
            d["missing"] = list(msg.missing)
    elif isinstance(msg, Exchange):
        d = _base(_PHASE_KIND[msg.phase], msg.fleet) | {"mission": msg.mission, "robot": msg.robot,
                                                        "round": int(msg.round)} | _exchange_fields(msg)
    elif isinstance(msg, Done):
        d = _base("done", msg.fleet) | {"mission": msg.mission, "robot": msg.robot, "goal": int(msg.goal),
                                        "goal_id": msg.goal_id, "cost": float(msg.cost), "choice": int(msg.choice),
                                        "pos": _position(msg.position), "scores": pack_tensor(msg.scores, "<f4"),
                                        "participants": list(msg.participants), "timings": msg.timings,
                                        "method": msg.method, "exchanges": int(msg.exchanges)}
    else:
        raise TypeError(f"not a wire message: {type(msg).__name__}")
    return _pack(d)


def _goal_fields(msg: GoalSet) -> dict:
    if msg.base is not None:
        raise TypeError("a re-plan's goal set travels as its Replan")
    d = {"mission": msg.mission, "issued_at": float(msg.issued_at), "ids": list(msg.ids),
         "pos": pack_tensor(msg.positions, "<f8")}
    if msg.priorities is not None:
        d["prio"] = [int(p) for p in msg.priorities]
    return d


_PHASE_KIND = _CLAIM_KIND
_KIND_PHASE = {v: k for k, v in _PHASE_KIND.items()}
_DTYPE_NAME = {np.dtype(dt): dt for dt in TENSOR_DTYPES}


def _exchange_fields(msg: Exchange) -> dict:
    return {"method": msg.method, "final": bool(msg.final),
            "fields": {name: _pack_value(name, v) for name, v in msg.fields.items()}}


def _pack_value(name: str, v):
    if isinstance(v, np.ndarray):
        if v.dtype not in _DTYPE_NAME:
            raise TypeError(f"field {name}: dtype {v.dtype} is not one of {TENSOR_DTYPES}")
        return pack_tensor(v, _DTYPE_NAME[v.dtype])
    if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
        raise TypeError(f"field {name}: {type(v).__name__} is not an int, a float or a tensor")
    return int(v) if isinstance(v, int | np.integer) else float(v)


def encode_assignment(fleet: str, robot: str, mission: str | None, table: dict[str, dict]) -> bytes:
    """Reply of the assignment queryable: {robot id: {goal, goal_id, cost}} of the last mission."""
    return _pack(_base("assignment", fleet) | {"robot": robot, "mission": mission, "table": table})


# ---------------------------------------------------------------------------- decoding

def _field(d: dict, name: str, types, what: str = ""):
    if name not in d:
        raise WireError("schema", f"missing field {name!r}")
    v = d[name]
    if not isinstance(v, types) or (isinstance(v, bool) and bool not in _as_tuple(types)):
        raise WireError("schema", f"field {name!r} has type {type(v).__name__}{what}")
    return v


def _as_tuple(types) -> tuple:
    return types if isinstance(types, tuple) else (types,)


def _int(d: dict, name: str, lo: int, hi: int) -> int:
    v = _field(d, name, int)
    if not lo <= v <= hi:
        raise WireError("range", f"{name} = {v} outside [{lo}, {hi}]")
    return v


def _finite(d: dict, name: str, allow_inf: bool = False) -> float:
    v = float(_field(d, name, (int, float)))
    if math.isnan(v) or (math.isinf(v) and not (allow_inf and v > 0)):
        raise WireError("not_finite", f"{name} = {v}")
    return v


def _pos(d: dict, name: str, optional: bool = False) -> tuple[float, float, float] | None:
    v = d.get(name, None) if optional else _field(d, name, list)
    if v is None and optional:
        return None
    if not isinstance(v, list) or len(v) != 3 or not all(
            isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v):
        raise WireError("schema", f"{name} must be 3 finite numbers")
    return (float(v[0]), float(v[1]), float(v[2]))


def _str_or_none(d: dict, name: str, pattern: re.Pattern | None = None, maxlen: int = 64) -> str | None:
    v = d.get(name)
    if v is None:
        return None
    if not isinstance(v, str) or len(v) > maxlen or (pattern is not None and not pattern.fullmatch(v)):
        raise WireError("schema", f"field {name!r} is not a valid string")
    return v


def _scalar_map(v: Any, name: str, depth: int = 0) -> dict:
    """Small maps of str -> scalars / lists of numbers / nested maps (state info, timings)."""
    if not isinstance(v, dict) or len(v) > 64:
        raise WireError("schema", f"{name} must be a small map")
    for k, x in v.items():
        if not isinstance(k, str) or len(k) > 64:
            raise WireError("schema", f"{name} has a non-string key")
        if isinstance(x, dict) and depth < 2:
            _scalar_map(x, f"{name}.{k}", depth + 1)
        elif isinstance(x, list):
            if len(x) > 256 or not all(isinstance(e, int | float | str) for e in x):
                raise WireError("schema", f"{name}.{k} must be a short list of scalars")
        elif not (x is None or isinstance(x, bool | int | float) or (isinstance(x, str) and len(x) <= 256)):
            raise WireError("schema", f"{name}.{k} is not a scalar")
    return v


def decode(key: str, payload: bytes, parsed: Key | None = None) -> Any:
    """Key + payload -> one of the message dataclasses, or WireError. Never anything else.
    `parsed` is parse_key(key) when the caller already has it."""
    k = parsed or parse_key(key)
    if len(payload) > MAX_PAYLOAD:
        raise WireError("too_large", f"{len(payload)} bytes")
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=MAX_PAYLOAD,
                            max_str_len=1 << 16, max_array_len=MAX_GOALS, max_map_len=1024)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise WireError("not_msgpack", type(exc).__name__) from None
    if not isinstance(d, dict):
        raise WireError("schema", "message is not a map")
    if d.get("v") != SCHEMA_VERSION:
        raise WireError("version", f"schema version {d.get('v')!r}, this agent speaks {SCHEMA_VERSION}")
    if d.get("kind") != k.kind:
        raise WireError("mismatch", f"kind {d.get('kind')!r} on a {k.kind} key")
    if d.get("fleet") != k.fleet:
        raise WireError("mismatch", "fleet in the message differs from the key")
    if k.robot is not None and d.get("robot") != k.robot:
        raise WireError("mismatch", "sender in the message differs from the key")
    if k.mission is not None and d.get("mission") != k.mission:
        raise WireError("mismatch", "mission in the message differs from the key")
    if k.round is not None and d.get("round") != k.round:
        raise WireError("mismatch", "round in the message differs from the key")
    return _DECODERS[k.kind](k, d)


def _goals(k: Key, d: dict) -> GoalSet:
    mission = _field(d, "mission", str)
    if not _MISSION.fullmatch(mission):
        raise WireError("schema", "mission id")
    ids = _field(d, "ids", list)
    if not ids or not all(isinstance(i, str) and 0 < len(i) <= 64 for i in ids):
        raise WireError("schema", "goal ids must be non-empty strings")
    if len(set(ids)) != len(ids):
        raise WireError("schema", "duplicate goal ids")
    pos = unpack_tensor(_field(d, "pos", dict), "pos", "<f8", 2)
    if pos.shape != (len(ids), 3):
        raise WireError("shape", f"pos is {pos.shape}, expected ({len(ids)}, 3)")
    prio = d.get("prio")
    if prio is not None:
        if (not isinstance(prio, list) or len(prio) != len(ids)
                or not all(isinstance(p, int) and not isinstance(p, bool) and abs(p) <= MAX_PRIORITY for p in prio)):
            raise WireError("schema", f"prio must be one integer in [-{MAX_PRIORITY}, {MAX_PRIORITY}] per goal")
        prio = np.asarray(prio, dtype=np.int64)
    return GoalSet(k.fleet, mission, _finite(d, "issued_at"), tuple(ids), pos.astype(np.float64), prio)


def _replan(k: Key, d: dict) -> Replan:
    base = _goals(k, _field(d, "base", dict))
    reason = _field(d, "reason", str)
    if len(reason) > 64:
        raise WireError("schema", "reason too long")
    done = _field(d, "done", list)
    if not all(isinstance(g, str) for g in done) or not set(done) <= set(base.ids):
        raise WireError("schema", "done must name goals of the base")
    if len(set(done)) >= len(base.ids):
        raise WireError("range", "a re-plan leaves at least one goal")
    return Replan(k.fleet, k.robot, base, _int(d, "generation", 0, MAX_GENERATION), reason, tuple(dict.fromkeys(done)),
                  _finite(d, "proposed_at"))


def _command(k: Key, d: dict) -> Command:
    cmd = _field(d, "command", str)
    if cmd not in COMMANDS:
        raise WireError("schema", f"unknown command {cmd!r}")
    robots = d.get("robots")
    if robots is not None:
        if not isinstance(robots, list) or not all(isinstance(r, str) and _ID.fullmatch(r) for r in robots):
            raise WireError("schema", "robots must be a list of robot ids or nil")
        robots = tuple(robots)
    cid = _field(d, "id", str)
    if len(cid) > 64:
        raise WireError("schema", "command id too long")
    return Command(k.fleet, cmd, robots, _finite(d, "issued_at"), cid)


def _state(k: Key, d: dict) -> State:
    status = _field(d, "status", str)
    if len(status) > 32:
        raise WireError("schema", "status too long")
    goal = d.get("goal")
    if goal is not None and (not isinstance(goal, int) or isinstance(goal, bool) or not -1 <= goal < MAX_GOALS):
        raise WireError("schema", "goal must be an index or nil")
    cost = d.get("cost")
    if cost is not None:
        cost = _finite(d, "cost")
        if cost < 0 or goal is None or goal < 0:
            raise WireError("range", "a state's cost is >= 0 and comes with a goal")
    return State(k.fleet, k.robot, _finite(d, "t"), _pos(d, "pos", optional=True), status,
                 _str_or_none(d, "mission", _MISSION), goal, _str_or_none(d, "goal_id"),
                 _scalar_map(d.get("info", {}), "info"), cost)


def _join(k: Key, d: dict) -> Join:
    sit_out = _field(d, "sit_out", bool)
    round0 = None
    if d.get("round0") is not None:
        if sit_out:
            raise WireError("schema", "a robot that sits out sends no exchange 0")
        round0 = _exchange(Key("round", k.fleet, k.robot, k.mission, 0), _field(d, "round0", dict) | {"round": 0})
    missing = d.get("missing", [])
    if not isinstance(missing, list) or len(missing) > MAX_MISSING or not all(
            isinstance(r, str) and _ID.fullmatch(r) for r in missing):
        raise WireError("schema", f"a join's missing is a list of at most {MAX_MISSING} robot ids")
    return Join(k.fleet, k.mission, k.robot, _pos(d, "pos", optional=sit_out), sit_out, round0, tuple(missing))


def _exchange(k: Key, d: dict) -> Exchange:
    """The generic part of a method message: its method, its fields (scalars and tensors, NaN
    refused, inf allowed: "no bid" and "no goal" are infinite); the method checks the rest."""
    method = _field(d, "method", str)
    if not _METHOD.fullmatch(method):
        raise WireError("schema", f"method name {method[:40]!r}")
    fields = _field(d, "fields", dict)
    if len(fields) > MAX_FIELDS:
        raise WireError("schema", f"{len(fields)} fields, at most {MAX_FIELDS}")
    out = {}
    for name, v in fields.items():
        if not isinstance(name, str) or not 0 < len(name) <= 16:
            raise WireError("schema", "field names are short strings")
        if isinstance(v, dict):
            ndim = len(v.get("shape", ())) if isinstance(v.get("shape"), list) else -1
            if not 1 <= ndim <= 2:
                raise WireError("shape", f"{name} must be a 1-D or 2-D tensor")
            out[name] = unpack_tensor(v, name, TENSOR_DTYPES, ndim, allow_inf=True)
        elif isinstance(v, bool) or not isinstance(v, int | float):
            raise WireError("schema", f"field {name!r} is a {type(v).__name__}, not a number or a tensor")
        elif isinstance(v, float) and math.isnan(v):
            raise WireError("not_finite", f"{name} is NaN")
        elif isinstance(v, int) and not -(1 << 31) <= v < (1 << 31):
            raise WireError("range", f"{name} = {v} is out of range")
        else:
            out[name] = v
    return Exchange(k.fleet, k.mission, k.robot, _KIND_PHASE[k.kind], k.round, method, out,
                    _field(d, "final", bool))


def _done(k: Key, d: dict) -> Done:
    goal = _int(d, "goal", -1, MAX_GOALS - 1)
    cost = _finite(d, "cost", allow_inf=True)
    if (goal < 0) != math.isinf(cost) or cost < 0:
        raise WireError("range", "cost must be finite and >= 0 for a goal, inf for none")
    participants = _field(d, "participants", list)
    if not all(isinstance(p, str) and _ID.fullmatch(p) for p in participants):
        raise WireError("schema", "participants must be robot ids")
    scores = unpack_tensor(_field(d, "scores", dict), "scores", "<f4", 1)
    method = _field(d, "method", str)
    if not _METHOD.fullmatch(method):
        raise WireError("schema", "method name")
    return Done(k.fleet, k.mission, k.robot, goal, _str_or_none(d, "goal_id"), cost,
                _int(d, "choice", -1, MAX_GOALS - 1), _pos(d, "pos"), scores, tuple(participants),
                _scalar_map(d.get("timings", {}), "timings"), method, _int(d, "exchanges", 0, 1 << 20))


_DECODERS = {"goals": _goals, "replan": _replan, "command": _command, "state": _state, "join": _join,
             "round": _exchange, "claim": _exchange, "settle": _exchange, "swap": _exchange, "done": _done}


def decode_assignment(payload: bytes) -> dict:
    """Reply of the assignment queryable -> {"robot", "mission", "table"} (validated)."""
    try:
        d = msgpack.unpackb(payload, raw=False, max_bin_len=MAX_PAYLOAD, max_array_len=MAX_GOALS)
    except Exception as exc:
        raise WireError("not_msgpack", type(exc).__name__) from None
    if not isinstance(d, dict) or d.get("v") != SCHEMA_VERSION or d.get("kind") != "assignment":
        raise WireError("schema", "not an assignment reply")
    table = d.get("table")
    if not isinstance(table, dict):
        raise WireError("schema", "table must be a map")
    for rid, entry in table.items():
        if not isinstance(rid, str) or not _ID.fullmatch(rid) or not isinstance(entry, dict):
            raise WireError("schema", "table entries must be robot id -> map")
        g = entry.get("goal")
        if not isinstance(g, int) or isinstance(g, bool) or not -1 <= g < MAX_GOALS:
            raise WireError("schema", "table goal must be an index")
    mission = d.get("mission")
    if mission is not None and (not isinstance(mission, str) or not _MISSION.fullmatch(mission)):
        raise WireError("schema", "mission id")
    return {"robot": d.get("robot"), "mission": mission, "table": table}
