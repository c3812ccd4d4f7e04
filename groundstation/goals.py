"""Goal files: YAML, JSON or CSV lists of goals with ids and positions in the fleet frame (ENU m).

    goals:                       # YAML / JSON: a list under `goals` (or the list itself)
      - {id: A, x: 10, y: 5, z: 3}
      - {id: B, pos: [0, 12, 3]}

    id,x,y,z                     # CSV: a header line, z optional (0)
    A,10,5,3
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from pathlib import Path

import numpy as np

from fleet.errors import FleetError

COLUMNS = ("id", "x", "y", "z")
GOAL_ID = re.compile(r"[^\s,]{1,64}")


class GoalFileError(FleetError):
    pass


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


def _rows_from_mapping(items, src: str) -> list[tuple[str, list[float]]]:
    if isinstance(items, dict) and set(items) == {"goals"}:
        items = items["goals"]
    if not isinstance(items, list):
        raise GoalFileError(f"{src}: expected a list of goals (or a mapping with one key `goals`)")
    rows = []
    for i, item in enumerate(items):
        where = f"{src}: goal {i + 1}"
        if not isinstance(item, dict):
            raise GoalFileError(f"{where}: expected a mapping with id and x, y[, z] (or pos)")
        unknown = set(item) - set(COLUMNS) - {"pos"}
        if unknown:
            raise GoalFileError(f"{where}: unknown keys {sorted(unknown)} (known: id, x, y, z, pos)")
        if "pos" in item:
            if set(item) & {"x", "y", "z"}:
                raise GoalFileError(f"{where}: give either pos or x, y, z")
            pos = item["pos"]
            if not isinstance(pos, list) or len(pos) not in (2, 3):
                raise GoalFileError(f"{where}: pos must be [x, y] or [x, y, z]")
        else:
            missing = {"x", "y"} - set(item)
            if missing:
                raise GoalFileError(f"{where}: missing {sorted(missing)}")
            pos = [item["x"], item["y"], item.get("z", 0.0)]
        if "id" not in item:
            raise GoalFileError(f"{where}: missing id")
        rows.append((str(item["id"]), [_number(v, f"{where} position") for v in pos]))
    return rows


def _rows_from_csv(text: str, src: str) -> list[tuple[str, list[float]]]:
    reader = csv.reader(io.StringIO(text))
    lines = [row for row in reader if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")]
    if not lines:
        raise GoalFileError(f"{src}: empty CSV file")
    header = [h.strip().lower() for h in lines[0]]
    unknown = [h for h in header if h not in COLUMNS]
    if unknown:
        raise GoalFileError(f"{src}: unknown columns {unknown} (known: id, x, y, z)")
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
        pos.append(_number(rec["z"], f"{src}: row {n} column z") if "z" in rec else 0.0)
        rows.append((rec["id"], pos))
    return rows


def load_goals(path: str | Path, geofence: tuple | None = None) -> tuple[list[str], np.ndarray]:
    """Read and validate a goal file -> (ids, positions float [M, 3])."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise GoalFileError(f"cannot read the goal file {path}: {exc.strerror or exc}") from None
    suffix = path.suffix.lower()
    if suffix == ".csv":
        rows = _rows_from_csv(text, str(path))
    elif suffix == ".json":
        try:
            rows = _rows_from_mapping(json.loads(text), str(path))
        except json.JSONDecodeError as exc:
            raise GoalFileError(f"{path} is not valid JSON: {exc}") from None
    elif suffix in (".yaml", ".yml"):
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise GoalFileError(f"{path} is not valid YAML: {exc}") from None
        rows = _rows_from_mapping(data, str(path))
    else:
        raise GoalFileError(f"{path}: unknown goal file type {suffix!r} (use .yaml, .json or .csv)")
    return check_goals(rows, str(path), geofence)


def check_goals(rows: list[tuple[str, list[float]]], src: str = "goals",
                geofence: tuple | None = None) -> tuple[list[str], np.ndarray]:
    if not rows:
        raise GoalFileError(f"{src}: no goals")
    ids = [r[0] for r in rows]
    for gid in ids:
        if not GOAL_ID.fullmatch(gid):
            raise GoalFileError(f"{src}: goal id {gid!r} must be 1-64 characters without spaces or commas")
    seen = set()
    for gid in ids:
        if gid in seen:
            raise GoalFileError(f"{src}: duplicate goal id {gid!r}")
        seen.add(gid)
    pos = np.array([p + [0.0] * (3 - len(p)) for _, p in rows], dtype=np.float64)
    if geofence is not None and geofence[0] is not None:
        lo, hi = np.asarray(geofence[0]), np.asarray(geofence[1])
        outside = ~((pos >= lo) & (pos <= hi)).all(axis=1)
        if outside.any():
            bad = [ids[i] for i in np.nonzero(outside)[0][:5]]
            raise GoalFileError(f"{src}: {int(outside.sum())} goal(s) outside the geofence "
                                f"{lo.tolist()} .. {hi.tolist()}: {', '.join(bad)}")
    return ids, pos
