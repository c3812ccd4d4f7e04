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

    def status(self) -> dict:
        return {"link": "static", "mode": self.mode}

    def close(self) -> None:
        pass


def make_autopilot(spec: dict, robot_id: str):
    """The autopilot link of a robot from its `autopilot:` entry of the fleet config."""
    kind = spec.get("type", "static")
    if kind == "static":
        return StaticAutopilot(spec.get("position"))
    try:
        from agent import autopilot as ap
    except ModuleNotFoundError:
        raise FleetError(f"robot {robot_id}: autopilot type {kind!r} needs agent/autopilot.py, "
                         "which is not installed; use type: static") from None
    options = {k: v for k, v in spec.items()}
    cfg = ap.AutopilotConfig.from_dict(options)
    classes = {"kinematic": "KinematicAutopilot", "mavlink": "MavlinkAutopilot"}
    if kind not in classes:
        raise FleetError(f"robot {robot_id}: unknown autopilot type {kind!r} (static, kinematic or mavlink)")
    return getattr(ap, classes[kind])(cfg)
