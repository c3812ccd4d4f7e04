"""The interface the agent daemon uses (``Autopilot``), and what every link shares: the goal check."""

from __future__ import annotations

import abc
import logging

import numpy as np

from agent.autopilot.config import AutopilotConfig, AutopilotError

log = logging.getLogger("fleet.autopilot")



class Autopilot(abc.ABC):
    """What the agent daemon needs from its vehicle. Positions and goals are in the fleet frame (ENU m)."""

    config: AutopilotConfig

    @abc.abstractmethod
    def start(self) -> None:
        """Connect, wait for the vehicle heartbeat, detect PX4/ArduPilot, request telemetry."""

    @abc.abstractmethod
    def position_enu(self) -> np.ndarray | None:
        """Current position in the fleet frame (ENU metres, 3 values); None until known."""

    @abc.abstractmethod
    def go_to(self, goal_enu: np.ndarray) -> None:
        """Fly to a goal in the fleet frame. Outside the geofence or malformed: AutopilotError, nothing sent."""

    def hold(self) -> None:
        """Stop and hold position (PX4 AUTO.LOITER, ArduPilot BRAKE)."""
        self._action("hold")

    def land(self) -> None:
        """Land where it is."""
        self._action("land")

    def rtl(self) -> None:
        """Return to the vehicle's home and land. ArduPilot's home is where it was last armed: after a
        re-arm elsewhere (a landing and a new takeoff), RTL goes there, not to where it first took off."""
        self._action("rtl")

    @abc.abstractmethod
    def _action(self, action: str) -> None:
        """Carry out "hold", "land" or "rtl"; refusals go to status(), never raise past the link."""

    @abc.abstractmethod
    def failsafe(self, reason: str) -> None:
        """The mission or ground station went silent: run the configured failsafe action, record the reason."""

    @abc.abstractmethod
    def status(self) -> dict:
        """A small flat dict of scalars: state, reason, error, ... (MavlinkAutopilot.status has the keys)."""

    @abc.abstractmethod
    def health(self) -> tuple[str, str | None]:
        """Can the vehicle serve a goal: ``("ok", None)``, ``("degraded", reason)`` (transient: keep the goal,
        join no new mission) or ``("lost", reason)`` (hand the goal over; the vehicle is already made safe).
        The full contract is in ``MavlinkAutopilot.health``; never raises."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop threads and close the link. The vehicle is left to its own failsafes."""

    def __enter__(self) -> Autopilot:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _accepted_goal(self, goal_enu) -> np.ndarray:
        """_checked_goal, with a refusal recorded in status() and the log before it is raised."""
        try:
            return self._checked_goal(goal_enu)
        except AutopilotError as exc:
            with self._lock:
                self._error = str(exc)
            log.warning("system %d: %s", self.config.system_id, exc)
            raise

    def _checked_goal(self, goal_enu) -> np.ndarray:
        """The goal as a 3-vector (a 2-vector gets z = takeoff_alt), or AutopilotError if malformed or fenced off."""
        try:
            goal = np.asarray(goal_enu, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise AutopilotError(f"goal must be 2 or 3 numbers (fleet ENU metres), got {goal_enu!r}") from None
        if goal.shape == (2,):
            goal = np.array([goal[0], goal[1], self.config.takeoff_alt])
        if goal.shape != (3,) or not np.all(np.isfinite(goal)):
            raise AutopilotError(f"goal must be 2 or 3 finite numbers (fleet ENU metres), got {goal_enu!r}")
        why = self.config.geofence.violation(goal)
        if why is not None:
            raise AutopilotError(f"goal {rounded(goal)} (fleet ENU m) refused, no setpoint sent: {why}")
        return goal


def rounded(v) -> list[float] | None:
    return None if v is None else [round(float(x), 3) for x in v]


class Superseded(Exception):
    """A newer request replaced the running sequence (or the link is closing): stop it quietly."""


class Refused(Exception):
    """The vehicle refused for good (after retries) or never became ready: the message is the user's."""


class FlightMode(abc.ABC):
    """How one autopilot family flies to a goal over the shared link (``link``: the MavlinkAutopilot):
    PX4 OFFBOARD (``offboard``) or ArduPilot GUIDED (``guided``), as MAVSDK splits its plugins."""

    mode: str  # the mode the agent flies in
    action_modes: dict[str, tuple[str, tuple]]  # hold/land/rtl -> (mode name, DO_SET_MODE params 2..)
    takes_off_by_setpoint: bool  # PX4: a setpoint above it; ArduPilot: NAV_TAKEOFF

    def __init__(self, link):
        self.link = link

    @abc.abstractmethod
    def go_to(self, generation: int) -> None:
        """Mode, arming, takeoff as needed, then leave the setpoint stream heading for the link's goal."""

    def action_params(self, action: str) -> list[float]:
        return [1, *self.action_modes[action][1]]

    def action_mode_name(self, action: str) -> str:
        return self.action_modes[action][0]

    @abc.abstractmethod
    def mode_of(self, params) -> str:
        """The mode name a DO_SET_MODE with these params (base mode, custom mode ...) asks for."""
