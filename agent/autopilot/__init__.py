"""The autopilot link: from a goal in the fleet frame to a flying drone (PX4 OFFBOARD or ArduPilot GUIDED).

The agent daemon uses only the ``Autopilot`` interface::

    autopilot = make_autopilot(config_dict)   # or MavlinkAutopilot(AutopilotConfig.from_dict(...))
    autopilot.start()                          # connect, wait for the vehicle, request telemetry
    autopilot.go_to(np.array([30.0, 10.0, 8.0]))   # fleet frame, ENU metres; geofence-checked
    autopilot.status()                         # flat scalars (state, reason, error, ...), for `fleet status`
    autopilot.health()                         # ("ok", None) / ("degraded", why) / ("lost", why): serve a goal?
    autopilot.close()

``go_to`` / ``hold`` / ``land`` / ``rtl`` / ``failsafe`` return at once: the MAVLink sequence (mode switch,
arming, takeoff, setpoints) runs on a worker thread, and its progress and any refusal show in
``status()`` (``state``, ``detail``, ``error``) and in the log ``fleet.autopilot``. Only what the agent
itself got wrong raises ``AutopilotError`` (a goal outside the geofence, a malformed goal, a link that
was never opened), so a refusing autopilot never crashes the agent.

Frames (see ``agent.frames``): goals and positions are in the fleet frame (ENU metres from the fleet
origin). Setpoints go out in the vehicle's LOCAL_NED (origin: its EKF origin, given as ``home_offset`` in
the fleet frame or learnt from GPS_GLOBAL_ORIGIN / the vehicle's own positions), or as
SET_POSITION_TARGET_GLOBAL_INT with relative altitude when ``setpoint_frame`` is ``"global_int"``.

Safety: goals outside the geofence are refused before any setpoint; setpoints move toward the goal no
faster than ``speed_max`` (a "carrot" that is also kept close to the vehicle), and ArduPilot also gets
DO_CHANGE_SPEED; when nothing at all comes from the vehicle for ``link_timeout`` seconds (any message
proves the link alive, not only the heartbeat), or the agent calls ``failsafe(reason)`` because the
mission or ground station went silent, the configured ``failsafe_action`` (hold, land or rtl) is
commanded. A link back within ``link_lost_grace_s`` (and ``resume_timeout``) resumes the goal that
stood, or one given meanwhile; telemetry is asked for again on every (re)connect. A sequence that fails
leaves the vehicle commanded (failsafe action in the air, disarmed on the ground), never hovering
unattended in GUIDED; ``status()`` says which, and why, and ``health()`` whether the vehicle can still
serve a goal (its contract, which the daemon relies on, is in ``MavlinkAutopilot.health`` and
``docs/autopilot.md``). ``close()`` only stops this link: the vehicle then
applies its own failsafe (PX4: offboard loss; ArduPilot: holds its last position target).

The package is split the way MAVSDK splits its plugins, one module per concern:

- ``config``: ``AutopilotConfig`` (one robot's ``autopilot:`` entry) and ``Geofence``;
- ``protocol``: MAVLink numbers and the PX4 / ArduCopter mode tables (checked in
  ``shared/notes/autopilots.md``);
- ``base``: the ``Autopilot`` interface, the goal check, the ``FlightMode`` plugin interface;
- ``connection``: the MAVLink link (open and reopen, heartbeats, who the vehicle is, liveness,
  dispatch, COMMAND_LONG with ACK and retries);
- ``telemetry``: what the vehicle says about itself, the streams asked for, its LOCAL_NED frame;
- ``offboard``: PX4 OFFBOARD; ``guided``: ArduPilot GUIDED;
- ``signing``: MAVLink 2 signing keys (``fleet mavlink-key``, ``docs/autopilot.md``);
- ``link``: ``MavlinkAutopilot``, which puts them together (state, setpoint stream, command sequences);
- ``kinematic``: ``KinematicAutopilot``, an in-process point vehicle for tests and simulations.
"""

from __future__ import annotations

from collections.abc import Mapping

from agent.autopilot.base import Autopilot, FlightMode
from agent.autopilot.config import AutopilotConfig, AutopilotError, Geofence
from agent.autopilot.kinematic import KinematicAutopilot
from agent.autopilot.link import MavlinkAutopilot
from agent.autopilot.protocol import ACTIONS, FLYING_STATES

__all__ = ["ACTIONS", "FLYING_STATES", "Autopilot", "AutopilotConfig", "AutopilotError", "FlightMode", "Geofence",
           "KinematicAutopilot", "MavlinkAutopilot", "make_autopilot"]


def make_autopilot(config: AutopilotConfig | Mapping) -> Autopilot:
    """The autopilot a config asks for: ``kind: mavlink`` -> MavlinkAutopilot, ``kind: kinematic`` -> Kinematic."""
    cfg = AutopilotConfig.from_dict(config)
    if cfg.kind == "kinematic":
        return KinematicAutopilot(cfg)
    return MavlinkAutopilot(cfg)
