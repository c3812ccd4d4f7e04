"""The wire format between agents and the ground station: key expressions and msgpack messages.

Pure computation, no I/O (no zenoh here): the agent and the ground station hand bytes and keys in
and get validated messages out. docs/protocol.md is the readable version of this file.

Keys all start with `fleet/v1/<fleet>/`; the version segment changes with any incompatible
change of a key or a message. Every message is a msgpack map with `v` (SCHEMA_VERSION), `kind`,
`fleet` and the fields of its kind; tensors are maps {dtype, shape, data} with little-endian
dtypes. `decode(key, payload)` parses the key, checks that the payload agrees with it (kind,
fleet, mission, round, sender) and validates every field, raising WireError with the reason.
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Any

import msgpack
import numpy as np

SCHEMA_VERSION = 1
KEY_VERSION = "v1"
ID_PATTERN = r"[A-Za-z0-9_-]{1,32}"
MISSION_PATTERN = r"[A-Za-z0-9_-]{1,64}"
MAX_PAYLOAD = 1 << 20  # bytes: a goal set of a few thousand goals fits; anything larger is refused
MAX_GOALS = 4096
COMMANDS = ("land", "hold", "rtl")
TENSOR_DTYPES = ("<f4", "<f8", "<i4")

_ID = re.compile(ID_PATTERN)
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


def assignment_key(fleet: str, robot: str = "*") -> str:
    """Queryable: each agent serves the last mission's assignment as it knows it."""
    return f"{prefix(fleet)}/assignment/{robot}"


def mission_keys(fleet: str) -> str:
    return f"{prefix(fleet)}/mission/**"


def join_key(fleet: str, mission: str, robot: str) -> str:
    return f"{prefix(fleet)}/mission/{mission}/join/{robot}"


def round_key(fleet: str, mission: str, rnd: int, robot: str) -> str:
    return f"{prefix(fleet)}/mission/{mission}/round/{rnd}/{robot}"


def claim_key(fleet: str, mission: str, rnd: int, robot: str) -> str:
    return f"{prefix(fleet)}/mission/{mission}/resolve/{rnd}/{robot}"


def done_key(fleet: str, mission: str, robot: str) -> str:
    return f"{prefix(fleet)}/mission/{mission}/done/{robot}"


@dataclasses.dataclass(frozen=True)
class Key:
    kind: str  # goals, command, state, join, round, claim, done
    fleet: str
    robot: str | None = None
    mission: str | None = None
    round: int | None = None


_KEY = re.compile(r"fleet/([^/]+)/([^/]+)/(?:gs/(goals|command)|(state|flight)/([^/]+)"
                  r"|mission/([^/]+)/(?:(join|done)/([^/]+)|(round|resolve)/([0-9]{1,4})/([^/]+)))")
_CLAIM_KIND = {"round": "round", "resolve": "claim"}


def parse_key(key: str) -> Key:
    k = _KEY.fullmatch(str(key))
    if k is None:
        if not str(key).startswith("fleet/"):
            raise WireError("foreign", f"key {key!r} is not a fleet key")
        if str(key).split("/")[1:2] != [KEY_VERSION]:
            raise WireError("version", f"key {key!r}: this agent speaks {KEY_VERSION}")
        raise WireError("bad_key", f"unknown key {key!r}")
    version, fleet, gs, state, state_robot, mission, jd, jd_robot, rr, rnd, rr_robot = k.groups()
    if version != KEY_VERSION:
        raise WireError("version", f"key version {version!r}, this agent speaks {KEY_VERSION}")
    if not _ID.fullmatch(fleet):
        raise WireError("bad_key", f"fleet segment {fleet!r}")
    if gs is not None:
        return Key(gs, fleet)
    if state is not None:
        return Key("state", fleet, _robot(state_robot))
    if not _MISSION.fullmatch(mission):
        raise WireError("bad_key", f"mission segment {mission!r}")
    if jd is not None:
        return Key(jd, fleet, _robot(jd_robot), mission)
    return Key(_CLAIM_KIND[rr], fleet, _robot(rr_robot), mission, int(rnd))


def _robot(segment: str) -> str:
    if not _ID.fullmatch(segment):
        raise WireError("bad_key", f"sender segment {segment!r}")
    return segment


# ---------------------------------------------------------------------------- tensors

def pack_tensor(a: np.ndarray, dtype: str) -> dict:
    a = np.ascontiguousarray(a, dtype=np.dtype(dtype))
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


def unpack_tensor(obj: Any, field: str, dtype: str | tuple[str, ...], ndim: int) -> np.ndarray:
    # Written for speed: an agent decodes (N-1) x 3 of these per round.
    if type(obj) is not dict or len(obj) != 3:
        raise WireError("schema", f"{field} is not a tensor {{dtype, shape, data}}")
    dt, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if dt != dtype and (isinstance(dtype, str) or dt not in dtype):
        raise WireError("dtype", f"{field} has dtype {dt!r}, expected {dtype}")
    if type(shape) is not list or len(shape) != ndim or not all(type(s) is int and 0 <= s <= 1 << 18 for s in shape):
        raise WireError("shape", f"{field} shape {shape!r} is not {ndim}-D")
    count = shape[0] if ndim == 1 else math.prod(shape)
    itemsize = 8 if dt == "<f8" else 4
    if type(data) is not bytes or len(data) != count * itemsize:
        raise WireError("shape", f"{field} data length does not match shape {shape}")
    a = np.frombuffer(data, dtype=dt)
    if ndim != 1:
        a = a.reshape(shape)
    if dt[1] == "f" and not np.isfinite(a).all():
        raise WireError("not_finite", f"{field} has NaN or inf")
    return a


# ---------------------------------------------------------------------------- messages

@dataclasses.dataclass(frozen=True)
class GoalSet:
    """A mission: the goals to assign, published by the ground station."""

    fleet: str
    mission: str
    issued_at: float  # unix seconds at the ground station: a later goal set supersedes an earlier one
    ids: tuple[str, ...]
    positions: np.ndarray  # float64 [M, 3], fleet frame ENU metres

    @property
    def order(self) -> tuple[float, str]:
        return (self.issued_at, self.mission)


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

    It may carry the robot's round-0 message, which needs nothing from the others: the barrier
    and round 0 then cost one message instead of two."""

    fleet: str
    mission: str
    robot: str
    position: tuple[float, float, float] | None
    sit_out: bool
    round0: Round | None = None


@dataclasses.dataclass(frozen=True)
class Round:
    """One DGNN-GA communication round of one robot: its H_edges for the goals it kept."""

    fleet: str
    mission: str
    robot: str
    round: int
    goals: np.ndarray  # int32 [K]
    embedding: np.ndarray  # float32 [K, F]
    log_costs: np.ndarray  # float32 [K]


@dataclasses.dataclass(frozen=True)
class Claim:
    """One conflict resolution round: the goal a robot claims and what it costs it."""

    fleet: str
    mission: str
    robot: str
    round: int
    goal: int  # -1 = none
    cost: float  # inf when goal is -1
    last_change: int  # latest resolution round in which the sender knows that anyone changed (-1: none)


@dataclasses.dataclass(frozen=True)
class Done:
    """A robot's decision for a mission."""

    fleet: str
    mission: str
    robot: str
    goal: int  # after conflict resolution, -1 = none
    goal_id: str | None
    cost: float  # inf when goal is -1
    choice: int  # the DGNN-GA choice before resolution
    position: tuple[float, float, float]  # where the robot was when it computed its costs
    scores: np.ndarray  # float32 [M]: s_ij of the decoder
    participants: tuple[str, ...]
    timings: dict  # arrived, decided (unix s), rounds_ms, resolve_rounds, timeouts, ...


def _base(kind: str, fleet: str) -> dict:
    return {"v": SCHEMA_VERSION, "kind": kind, "fleet": fleet}


def _pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _position(p) -> list[float] | None:
    return None if p is None else [float(v) for v in p]


def encode(msg) -> bytes:
    """Message dataclass -> msgpack bytes."""
    if isinstance(msg, GoalSet):
        d = _base("goals", msg.fleet) | {"mission": msg.mission, "issued_at": float(msg.issued_at),
                                         "ids": list(msg.ids), "pos": pack_tensor(msg.positions, "<f8")}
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
            d |= _round_fields(msg.round0)
    elif isinstance(msg, Round):
        d = _base("round", msg.fleet) | {"mission": msg.mission, "robot": msg.robot, "round": int(msg.round)}
        d |= _round_fields(msg)
    elif isinstance(msg, Claim):
        d = _base("claim", msg.fleet) | {"mission": msg.mission, "robot": msg.robot, "round": int(msg.round),
                                         "goal": int(msg.goal), "cost": float(msg.cost),
                                         "last_change": int(msg.last_change)}
    elif isinstance(msg, Done):
        d = _base("done", msg.fleet) | {"mission": msg.mission, "robot": msg.robot, "goal": int(msg.goal),
                                        "goal_id": msg.goal_id, "cost": float(msg.cost), "choice": int(msg.choice),
                                        "pos": _position(msg.position), "scores": pack_tensor(msg.scores, "<f4"),
                                        "participants": list(msg.participants), "timings": msg.timings}
    else:
        raise TypeError(f"not a wire message: {type(msg).__name__}")
    return _pack(d)


def _round_fields(msg: Round) -> dict:
    return {"goals": pack_tensor(msg.goals, "<i4"), "emb": pack_tensor(msg.embedding, "<f4"),
            "lc": pack_tensor(msg.log_costs, "<f4")}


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
    return GoalSet(k.fleet, mission, _finite(d, "issued_at"), tuple(ids), pos.astype(np.float64))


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
    if "emb" in d:
        if sit_out:
            raise WireError("schema", "a robot that sits out sends no round 0")
        round0 = _round(Key("round", k.fleet, k.robot, k.mission, 0), d)
    return Join(k.fleet, k.mission, k.robot, _pos(d, "pos", optional=sit_out), sit_out, round0)


def _round(k: Key, d: dict) -> Round:
    goals = unpack_tensor(_field(d, "goals", dict), "goals", "<i4", 1)
    emb = unpack_tensor(_field(d, "emb", dict), "emb", "<f4", 2)
    lc = unpack_tensor(_field(d, "lc", dict), "lc", "<f4", 1)
    n = goals.shape[0]
    if n < 1 or emb.shape[0] != n or lc.shape[0] != n:
        raise WireError("shape", f"goals {goals.shape}, emb {emb.shape}, lc {lc.shape} disagree")
    values = goals.tolist()
    if min(values) < 0 or max(values) >= MAX_GOALS or len(set(values)) != n:
        raise WireError("range", "goal indices must be distinct and non-negative")
    return Round(k.fleet, k.mission, k.robot, k.round, goals, emb, lc)


def _claim(k: Key, d: dict) -> Claim:
    goal = _int(d, "goal", -1, MAX_GOALS - 1)
    cost = _finite(d, "cost", allow_inf=True)
    if (goal < 0) != math.isinf(cost) or cost < 0:
        raise WireError("range", "cost must be finite and >= 0 for a goal, inf for none")
    return Claim(k.fleet, k.mission, k.robot, k.round, goal, cost, _int(d, "last_change", -1, 9999))


def _done(k: Key, d: dict) -> Done:
    goal = _int(d, "goal", -1, MAX_GOALS - 1)
    cost = _finite(d, "cost", allow_inf=True)
    if (goal < 0) != math.isinf(cost) or cost < 0:
        raise WireError("range", "cost must be finite and >= 0 for a goal, inf for none")
    participants = _field(d, "participants", list)
    if not all(isinstance(p, str) and _ID.fullmatch(p) for p in participants):
        raise WireError("schema", "participants must be robot ids")
    scores = unpack_tensor(_field(d, "scores", dict), "scores", "<f4", 1)
    return Done(k.fleet, k.mission, k.robot, goal, _str_or_none(d, "goal_id"), cost,
                _int(d, "choice", -1, MAX_GOALS - 1), _pos(d, "pos"), scores, tuple(participants),
                _scalar_map(d.get("timings", {}), "timings"))


_DECODERS = {"goals": _goals, "command": _command, "state": _state, "join": _join, "round": _round,
             "claim": _claim, "done": _done}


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


def check_round(msg: Round, goal_count: int, features: int, max_kept: int) -> None:
    """What a round message must satisfy for this mission's model (beyond the schema)."""
    k = msg.goals.shape[0]
    if k > max_kept or k > goal_count:
        raise WireError("shape", f"{k} kept goals, at most {min(max_kept, goal_count)}")
    if msg.embedding.shape[1] != features:
        raise WireError("shape", f"embedding width {msg.embedding.shape[1]}, the model has F = {features}")
    if int(msg.goals.max()) >= goal_count:
        raise WireError("range", f"goal index {int(msg.goals.max())} outside this goal set of {goal_count}")
