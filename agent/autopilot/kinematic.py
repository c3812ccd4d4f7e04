"""An in-process point vehicle (no MAVLink) behind the same interface: for the agent's tests and simulations."""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping

import numpy as np

from agent.autopilot.base import Autopilot
from agent.autopilot.config import AutopilotConfig, AutopilotError


class KinematicAutopilot(Autopilot):
    """A point vehicle in the fleet frame, no MAVLink: for the agent's own tests and fast simulations.

    It starts disarmed on the ground at ``start_position`` (default ``home_offset``, else the origin),
    takes off vertically to ``takeoff_alt``, then flies straight to the goal at ``speed_max``. Motion is
    computed from the clock when asked (no thread), so a fake ``clock`` makes it deterministic.
    """

    VERTICAL_SPEED_FRACTION = 1.0  # climbs and descends at speed_max too: keeps simulations simple

    def __init__(self, config: AutopilotConfig | Mapping | None = None, clock=time.monotonic):
        cfg = AutopilotConfig.from_dict(config if config is not None else {"kind": "kinematic"})
        self.config = cfg
        self._clock = clock
        start = cfg.start_position or cfg.home_offset or (0.0, 0.0, 0.0)
        self._home = np.array(cfg.home_offset or start, dtype=float)
        self._position = np.array(start, dtype=float)
        self._ground_z = float(self._position[2])
        self._lock = threading.RLock()
        self._t = clock()
        self._started = False
        self._closed = False
        self._armed = False
        self._state = "idle"
        self._mode = "IDLE"
        self._goal: np.ndarray | None = None
        self._waypoints: list[np.ndarray] = []  # what remains of the current path
        self._then = "at_goal"  # state when the path is done: at_goal, holding, or "land"
        self._error: str | None = None
        self._failsafe: dict | None = None
        self._lost: str | None = None  # health(): a failsafe taken, until the next goal

    def start(self) -> None:
        if self._closed:
            raise AutopilotError("this autopilot was closed; make a new one")
        with self._lock:
            self._started = True
            self._t = self._clock()

    def close(self) -> None:
        with self._lock:
            self._advance()
            self._started = False
            self._closed = True

    def _require_started(self) -> None:
        if not self._started:
            raise AutopilotError("call start() before commanding the autopilot" if not self._closed
                                 else "the autopilot is closed")

    def _advance(self) -> None:
        now = self._clock()
        budget = max(0.0, now - self._t) * self.config.speed_max  # metres it may move
        self._t = now
        while self._waypoints and budget > 0:
            target = self._waypoints[0]
            delta = target - self._position
            distance = float(np.linalg.norm(delta))
            if distance <= budget:
                self._position = target.copy()
                budget -= distance
                self._waypoints.pop(0)
                if self._state == "takeoff" and self._waypoints:
                    self._state = "flying"
            else:
                self._position = self._position + delta * (budget / distance)
                budget = 0.0
        if not self._waypoints and self._state in ("takeoff", "flying", "landing", "returning"):
            if self._then == "land":
                self._armed = False
                self._state = "idle"
                self._mode = "IDLE"
            else:
                self._state = self._then

    def position_enu(self) -> np.ndarray | None:
        with self._lock:
            self._advance()
            return self._position.copy()

    def go_to(self, goal_enu: np.ndarray) -> None:
        self._require_started()
        goal = self._accepted_goal(goal_enu)
        with self._lock:
            self._advance()
            self._goal = goal
            self._error = None
            self._lost = None
            self._armed = True
            self._mode = "GOTO"
            self._then = "at_goal"
            if self._position[2] <= self._ground_z + 0.05:
                climb = self._position.copy()
                climb[2] = self._ground_z + self.config.takeoff_alt
                self._waypoints = [climb, goal]
                self._state = "takeoff"
            else:
                self._waypoints = [goal]
                self._state = "flying"
            self._advance()

    def failsafe(self, reason: str) -> None:
        self._require_started()
        with self._lock:
            self._failsafe = {"reason": str(reason), "action": self.config.failsafe_action, "time": time.time(),
                              "sent": True}
            self._lost = f"failsafe taken ({self.config.failsafe_action}): {reason}"
        self._action(self.config.failsafe_action)

    def health(self) -> tuple[str, str | None]:
        """As MavlinkAutopilot.health, for what a point vehicle can go through: degraded before start(),
        lost once closed or after a failsafe (until the next goal)."""
        with self._lock:
            if self._closed:
                return "lost", "the autopilot is closed"
            if not self._started:
                return "degraded", "the autopilot is not started"
            if self._lost is not None:
                return "lost", self._lost
            return "ok", None

    def _action(self, action: str) -> None:
        self._require_started()
        with self._lock:
            self._advance()
            self._error = None
            here = self._position.copy()
            on_ground = here[2] <= self._ground_z + 0.05
            if action == "hold" or (on_ground and action == "land"):
                self._waypoints = []
                self._state = "holding" if not on_ground else "idle"
                self._mode = "HOLD"
                if on_ground:
                    self._armed = False
                return
            if action == "land":
                self._waypoints = [np.array([here[0], here[1], self._ground_z])]
                self._state, self._mode = "landing", "LAND"
            else:
                self._waypoints = [np.array([self._home[0], self._home[1], here[2]]),
                                   np.array([self._home[0], self._home[1], self._ground_z])]
                self._state, self._mode = "returning", "RTL"
            self._then = "land"
            self._advance()

    def status(self) -> dict:
        """The same flat keys as MavlinkAutopilot.status() where they apply."""
        with self._lock:
            self._advance()
            distance = None if self._goal is None else round(float(np.linalg.norm(self._position - self._goal)), 3)
            failsafe = self._failsafe or {}
            health, health_reason = self.health()
            return {
                "autopilot": "kinematic",
                "system_id": self.config.system_id,
                "connected": self._started,
                "armed": self._armed,
                "mode": self._mode,
                "state": self._state if self._started or not self._closed else "closed",
                "error": self._error,
                "detail": None,
                "arrived": self._goal is not None and distance is not None and distance < 1e-6,
                "distance_to_goal": distance,
                "health": health,
                "health_reason": health_reason,
                "setpoint_hz": 0.0,  # no setpoint stream: the motion is computed
                "failsafe_reason": failsafe.get("reason"),
                "failsafe_action": failsafe.get("action"),
                "failsafe_at": failsafe.get("time"),
                "failsafe_sent": failsafe.get("sent"),
            }
