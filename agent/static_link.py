"""A vehicle that stays where the fleet config puts it: for tests, benches and dry runs of the
assignment without an autopilot. Same interface as agent.autopilot.Autopilot."""

from __future__ import annotations

import numpy as np

from fleet.errors import FleetError


class StaticAutopilot:
    def __init__(self, position):
        try:
            p = np.asarray(position, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            p = np.array([])
        if p.shape not in ((2,), (3,)) or not np.isfinite(p).all():
            raise FleetError(f"a static autopilot needs position: [x, y] or [x, y, z] in metres, got {position!r}")
        self._pos = np.concatenate([p, [0.0]]) if p.shape == (2,) else p
        self.goal: np.ndarray | None = None
        self.mode = "idle"

    def start(self) -> None:
        pass

    def position_enu(self) -> np.ndarray | None:
        return self._pos.copy()

    def go_to(self, goal_enu) -> None:
        self.goal = np.asarray(goal_enu, dtype=np.float64)
        self.mode = "go_to"

    def hold(self) -> None:
        self.mode = "hold"

    def land(self) -> None:
        self.mode = "land"

    def rtl(self) -> None:
        self.mode = "rtl"

    def failsafe(self, reason: str) -> None:
        self.mode = f"failsafe: {reason}"

    def health(self) -> tuple[str, str | None]:
        return "ok", None  # it never goes anywhere, so it never fails to

    def status(self) -> dict:
        return {"link": "static", "mode": self.mode, "health": "ok"}

    def close(self) -> None:
        pass


KINDS = ("static", "kinematic", "mavlink")


def _kind(spec: dict, robot_id: str) -> tuple[str, dict]:
    spec = dict(spec)
    kind = spec.pop("type", None) or spec.get("kind", "static")
    if kind not in KINDS:  # checked first: a typo must not be reported as the options it does not take
        raise FleetError(f"robot {robot_id}: unknown autopilot kind {kind!r} (kinds: {', '.join(KINDS)})")
    return kind, spec


def check_autopilot(spec: dict, robot_id: str) -> None:
    """Validate an `autopilot:` entry without opening any link (`fleet goals send --dry-run`)."""
    kind, spec = _kind(spec, robot_id)
    if kind == "static":
        make_autopilot(spec, robot_id)
        return
    from agent import autopilot as ap

    spec["kind"] = kind
    try:
        ap.AutopilotConfig.from_dict(spec)
    except FleetError as exc:
        raise FleetError(f"robot {robot_id}: {exc}") from None


def make_autopilot(spec: dict, robot_id: str):
    """The autopilot link of a robot from its `autopilot:` entry of the fleet config.

    `kind: static` (or `type: static`, or no entry) is the fixed vehicle above; anything else goes to
    agent.autopilot (`kind: kinematic` or `kind: mavlink` with their options)."""
    kind, spec = _kind(spec, robot_id)
    if kind == "static":
        extra = set(spec) - {"position", "kind"}
        if extra:
            raise FleetError(f"robot {robot_id}: a static autopilot takes only position, not {sorted(extra)}")
        return StaticAutopilot(spec.get("position"))
    from agent import autopilot as ap

    spec["kind"] = kind
    try:
        return ap.make_autopilot(spec)
    except FleetError as exc:
        raise FleetError(f"robot {robot_id}: {exc}") from None
