"""Goal files: YAML, JSON or CSV lists of goals with ids and positions in the fleet frame (ENU m).

    goals:                       # YAML / JSON: a list under `goals` (or the list itself)
      - {id: A, x: 10, y: 5, z: 3}
      - {id: B, pos: [0, 12, 3], priority: 2}

    id,x,y,z,priority            # CSV: a header line, z and priority optional
    A,10,5,3,0

`priority` (an integer, default 0): when goals outnumber the robots, higher priorities are served
first, also after a robot is lost.

Everything is checked before anything is sent (`read_goals`): the file's size before it is read
(and never more than that is read), its encoding, its syntax, then the goal set against the fleet
config: z given or the config's `default_altitude`, the fleet geofence, every robot's autopilot
geofence (its altitude limits included: the autopilot would refuse the goal), the minimum
separation between goals, the number of goals and the size of the message that carries them.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import re
import stat
import time
from pathlib import Path

import numpy as np

from fleet import wire
from fleet.errors import FleetError

COLUMNS = ("id", "x", "y", "z", "priority")
GOAL_ID = re.compile(r"[^\s,]{1,64}")
# A goal is one short line; MAX_GOALS of them with comments fit in well under this. A larger file is
# refused from its size alone, before a byte is parsed (a 50 MB file must not take 40 s and 1.7 GB).
MIB = 1 << 20
MAX_FILE_BYTES = 4 * MIB
BOMS = ((b"\xef\xbb\xbf", "UTF-8"), (b"\xff\xfe\x00\x00", "UTF-32"), (b"\x00\x00\xfe\xff", "UTF-32"),
        (b"\xff\xfe", "UTF-16"), (b"\xfe\xff", "UTF-16"))


class GoalFileError(FleetError):
    pass


@dataclasses.dataclass(frozen=True)
class Goals:
    ids: list[str]
    positions: np.ndarray  # float [M, 3]
    defaulted: list[str]  # ids of the goals that got the config's default altitude
    source: str
    priorities: np.ndarray | None = None  # int [M]; None when the file gives none


def read_text(path: str | Path, limit: int = MAX_FILE_BYTES) -> str:
    """The file's text, or one clear GoalFileError: too large (from its size, read no further),
    binary, UTF-16/32 (by its byte-order mark), or not UTF-8. A UTF-8 BOM is dropped."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            size = _size(f)
            if size is not None and size > limit:
                raise GoalFileError(f"{path} is {size / MIB:.1f} MiB; a goal file may be at most {limit / MIB:.0f} MiB "
                                    f"({wire.MAX_GOALS} goals)")
            data = f.read(limit + 1)  # a pipe or a growing file: still never more than the limit
    except IsADirectoryError:
        raise GoalFileError(f"{path} is a directory, not a goal file") from None
    except OSError as exc:
        raise GoalFileError(f"cannot read the goal file {path}: {exc.strerror or exc}") from None
    if len(data) > limit:
        raise GoalFileError(f"{path} is larger than {limit / MIB:.0f} MiB, the most a goal file may be")
    for bom, name in BOMS:
        if data.startswith(bom):
            if name == "UTF-8":
                data = data[len(bom):]
                break
            raise GoalFileError(f"{path} is {name} text (byte-order mark {bom.hex(' ')}): save it as UTF-8")
    if b"\x00" in data:
        raise GoalFileError(f"{path} is a binary file (NUL byte at offset {data.index(0)}), not a goal file")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise GoalFileError(f"{path} is not UTF-8 text (byte {data[exc.start]:#04x} at offset {exc.start}): "
                            "save it as UTF-8") from None


def _size(f) -> int | None:
    st = os.fstat(f.fileno())
    return st.st_size if stat.S_ISREG(st.st_mode) else None


def _number(value, where: str) -> float:
    if isinstance(value, bool):
        raise GoalFileError(f"{where}: expected a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise GoalFileError(f"{where}: expected a number, got {value!r}") from None
    if not math.isfinite(v):
        raise GoalFileError(f"{where}: must be a finite number, got {value!r}")
    return v


Row = tuple[str, list[float | None], int | None]  # id, [x, y, z or None], priority or None


def _priority(value, where: str) -> int | None:
    if value is None or value == "":
        return None
    try:
        v = int(value) if not isinstance(value, bool | float) else None
    except (TypeError, ValueError):
        v = None
    if isinstance(value, float) and value.is_integer():
        v = int(value)
    if v is None or abs(v) > wire.MAX_PRIORITY:
        raise GoalFileError(f"{where}: priority must be a whole number in [-{wire.MAX_PRIORITY}, "
                            f"{wire.MAX_PRIORITY}], got {value!r}")
    return v


def _rows_from_mapping(items, src: str) -> list[Row]:
    if isinstance(items, dict) and set(items) == {"goals"}:
        items = items["goals"]
    if not isinstance(items, list):
        raise GoalFileError(f"{src}: expected a list of goals (or a mapping with one key `goals`)")
    if len(items) > wire.MAX_GOALS:
        raise GoalFileError(f"{src}: {len(items)} goals; a goal set has at most {wire.MAX_GOALS}")
    rows = []
    for i, item in enumerate(items):
        where = f"{src}: goal {i + 1}"
        if not isinstance(item, dict):
            raise GoalFileError(f"{where}: expected a mapping with id and x, y[, z] (or pos)")
        unknown = set(item) - set(COLUMNS) - {"pos"}
        if unknown:
            raise GoalFileError(f"{where}: unknown keys {sorted(unknown)} (known: id, x, y, z, pos, priority)")
        if "pos" in item:
            if set(item) & {"x", "y", "z"}:
                raise GoalFileError(f"{where}: give either pos or x, y, z")
            pos = item["pos"]
            if not isinstance(pos, list) or len(pos) not in (2, 3):
                raise GoalFileError(f"{where}: pos must be [x, y] or [x, y, z]")
            pos = list(pos) + [None] * (3 - len(pos))
        else:
            missing = {"x", "y"} - set(item)
            if missing:
                raise GoalFileError(f"{where}: missing {sorted(missing)}")
            pos = [item["x"], item["y"], item.get("z")]
        if "id" not in item:
            raise GoalFileError(f"{where}: missing id")
        rows.append((str(item["id"]), [None if v is None else _number(v, f"{where} position") for v in pos],
                     _priority(item.get("priority"), where)))
    return rows


def _rows_from_csv(text: str, src: str) -> list[Row]:
    reader = csv.reader(io.StringIO(text))
    lines = [row for row in reader if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")]
    if not lines:
        raise GoalFileError(f"{src}: empty CSV file")
    if len(lines) - 1 > wire.MAX_GOALS:
        raise GoalFileError(f"{src}: {len(lines) - 1} goals; a goal set has at most {wire.MAX_GOALS}")
    header = [h.strip().lower() for h in lines[0]]
    unknown = [h for h in header if h not in COLUMNS]
    if unknown:
        raise GoalFileError(f"{src}: unknown columns {unknown} (known: id, x, y, z, priority)")
    if len(set(header)) != len(header):
        raise GoalFileError(f"{src}: a column appears twice in the header")
    for need in ("id", "x", "y"):
        if need not in header:
            raise GoalFileError(f"{src}: missing column {need!r} (header: {', '.join(header)})")
    rows = []
    for n, line in enumerate(lines[1:], start=2):
        if len(line) != len(header):
            raise GoalFileError(f"{src}: row {n} has {len(line)} fields, the header has {len(header)}")
        rec = dict(zip(header, (c.strip() for c in line), strict=True))
        pos = [_number(rec[c], f"{src}: row {n} column {c}") for c in ("x", "y")]
        pos.append(_number(rec["z"], f"{src}: row {n} column z") if rec.get("z") else None)
        rows.append((rec["id"], pos, _priority(rec.get("priority"), f"{src}: row {n} column priority")))
    return rows


def parse_goal_file(path: str | Path) -> list[Row]:
    """The goals of a file, z None where the file gives none; syntax and encoding checked."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".json", ".yaml", ".yml"):
        raise GoalFileError(f"{path}: unknown goal file type {suffix!r} (use .yaml, .json or .csv)")
    text = read_text(path)
    if suffix == ".csv":
        return _rows_from_csv(text, str(path))
    if suffix == ".json":
        try:
            return _rows_from_mapping(json.loads(text), str(path))
        except json.JSONDecodeError as exc:
            raise GoalFileError(f"{path} is not valid JSON: {exc}") from None
    import yaml

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise GoalFileError(f"{path} is not valid YAML: {' '.join(str(exc).split())}") from None
    return _rows_from_mapping(data, str(path))


def load_goals(path: str | Path, geofence: tuple | None = None,
               default_altitude: float | None = None) -> tuple[list[str], np.ndarray]:
    """Read and validate a goal file -> (ids, positions float [M, 3]); without a fleet config
    (`read_goals` checks it against one)."""
    g = check_goals(parse_goal_file(path), str(path), geofence, default_altitude)
    return g.ids, g.positions


def read_goals(path: str | Path, cfg) -> Goals:
    """A goal file checked against the fleet config `cfg` (agent.config.FleetConfig)."""
    return check_goals(parse_goal_file(path), str(path), (cfg.geofence_min, cfg.geofence_max), cfg.default_altitude,
                       cfg=cfg)


def check_goals(rows: list[Row], src: str = "goals", geofence: tuple | None = None,
                default_altitude: float | None = None, cfg=None) -> Goals:
    if not rows:
        raise GoalFileError(f"{src}: no goals")
    if len(rows) > wire.MAX_GOALS:
        raise GoalFileError(f"{src}: {len(rows)} goals; a goal set has at most {wire.MAX_GOALS}")
    ids = [r[0] for r in rows]
    for gid in ids:
        if not GOAL_ID.fullmatch(gid):
            raise GoalFileError(f"{src}: goal id {gid!r} must be 1-64 characters without spaces or commas")
    seen = set()
    for gid in ids:
        if gid in seen:
            raise GoalFileError(f"{src}: duplicate goal id {gid!r}")
        seen.add(gid)
    defaulted = [gid for gid, p, _ in rows if p[2] is None]
    if defaulted and default_altitude is None:
        raise GoalFileError(f"{src}: {len(defaulted)} goal(s) without z ({_few(defaulted)}): give z, or "
                            "default_altitude in the fleet config")
    pos = np.array([p[:2] + [default_altitude if p[2] is None else p[2]] for _, p, _ in rows], dtype=np.float64)
    given = [r[2] for r in rows]
    priorities = None if all(p is None for p in given) else np.array([p or 0 for p in given], dtype=np.int64)
    if geofence is not None and geofence[0] is not None:
        lo, hi = np.asarray(geofence[0]), np.asarray(geofence[1])
        outside = ~((pos >= lo) & (pos <= hi)).all(axis=1)
        if outside.any():
            bad = [ids[i] for i in np.nonzero(outside)[0]]
            raise GoalFileError(f"{src}: {int(outside.sum())} goal(s) outside the fleet geofence "
                                f"{lo.tolist()} .. {hi.tolist()}: {_few(bad)}")
    if cfg is not None:
        check_robot_limits(cfg, ids, pos, src)
        check_separation(ids, pos, cfg.goal_separation, src)
        check_message_size(cfg.fleet, ids, pos, src)
    return Goals(ids, pos, defaulted, src, priorities)


def _few(names: list[str], k: int = 5) -> str:
    return ", ".join(names[:k]) + (f" and {len(names) - k} more" if len(names) > k else "")


def check_robot_limits(cfg, ids: list[str], pos: np.ndarray, src: str) -> None:
    """Any robot may be given any goal, so each goal must be inside every robot's autopilot geofence
    (altitude limits too): otherwise that robot's autopilot refuses it after the decision."""
    from agent.autopilot import AutopilotError, Geofence

    for robot in cfg.robots:
        spec = robot.autopilot or {}
        if spec.get("kind", spec.get("type", "static")) == "static":
            continue  # a vehicle that never moves has no limits
        try:
            fence = Geofence.from_dict(spec.get("geofence") or {})
        except AutopilotError as exc:
            raise GoalFileError(f"fleet config: robot {robot.id}: {exc}") from None
        for gid, p in zip(ids, pos, strict=True):
            why = fence.violation(p)
            if why is not None:
                raise GoalFileError(f"{src}: goal {gid}: {why} of robot {robot.id}'s autopilot, which would "
                                    "refuse it")


def check_separation(ids: list[str], pos: np.ndarray, separation: float, src: str) -> None:
    if separation <= 0 or len(ids) < 2:
        return
    from scipy.spatial import cKDTree

    pairs = cKDTree(pos).query_pairs(separation - 1e-9, output_type="ndarray")
    if len(pairs):
        d = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1)
        i, j = pairs[int(np.argmin(d))]
        raise GoalFileError(f"{src}: goals {ids[i]} and {ids[j]} are {d.min():.2f} m apart "
                            f"({len(pairs)} pair(s) closer than the fleet config's goal_separation {separation:g} m)")


def check_message_size(fleet: str, ids: list[str], pos: np.ndarray, src: str = "goals") -> None:
    """Agents drop a message larger than wire.MAX_PAYLOAD: refuse it here instead."""
    size = len(wire.encode(wire.GoalSet(fleet, "m" * 64, time.time(), tuple(ids), pos)))
    if size > wire.MAX_PAYLOAD:
        raise GoalFileError(f"{src}: the goal set would be a {size / MIB:.2f} MiB message; the agents accept at most "
                            f"{wire.MAX_PAYLOAD / MIB:.2f} MiB")
