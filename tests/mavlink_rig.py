"""What the MAVLink tests share: a simulated vehicle and a MavlinkAutopilot on loopback, and polling waits.

Every wait polls with a deadline (generous: the CI machine has 2 loaded cores); the simulator and the
link are configured fast (short pre-stream, quick retries, fast vehicle) so that the files stay short.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from agent.autopilot import MavlinkAutopilot
from agent.vehicle_sim import DEFAULT_HOME, SimVehicle

WAIT = 20.0  # s: upper bound for anything that normally takes 1-3 s

FAST_SIM = {"speed": 12.0, "climb_speed": 6.0, "land_speed": 6.0, "heartbeat_hz": 5.0}
FAST_LINK = {"offboard_prestream": 0.3, "speed_max": 12.0, "takeoff_alt": 2.0, "command_timeout": 1.0,
             "command_retries": 3, "retry_interval": 0.2, "link_timeout": 1.5, "heartbeat_timeout": 10.0,
             "goal_tolerance": 0.3}


def wait_until(predicate, what: str, timeout: float = WAIT, status=None):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            extra = f"; last status: {json.dumps(status())}" if status else ""
            pytest.fail(f"timed out after {timeout:g} s waiting for {what}{extra}")
        time.sleep(0.05)


class Rig:
    """``make(autopilot, sim={...}, link={...})`` -> (sim, autopilot); all stopped on exit."""

    def __init__(self):
        self.made = []

    def make(self, autopilot: str, sim: dict | None = None, link: dict | None = None, start: bool = True):
        url = "udpin:127.0.0.1:0" if autopilot == "px4" else "tcpin:127.0.0.1:0"  # port 0: a free one
        vehicle = SimVehicle(autopilot=autopilot, url=url, **{**FAST_SIM, **(sim or {})}).start()
        self.made.append(vehicle)
        config = {"url": vehicle.agent_url, "system_id": vehicle.system_id, "origin": list(DEFAULT_HOME),
                  "home_offset": [0.0, 0.0, 0.0], **FAST_LINK, **(link or {})}
        ap = MavlinkAutopilot(config)
        self.made.append(ap)
        if start:
            ap.start()
        return vehicle, ap

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc) -> None:
        for thing in reversed(self.made):
            thing.close() if isinstance(thing, MavlinkAutopilot) else thing.stop()


def state_is(ap, *states):
    """Predicate for wait_until: the autopilot link's state is one of `states`."""
    return lambda: ap.status()["state"] in states


def fly_to(ap, goal):
    ap.go_to(np.array(goal, dtype=float))
    wait_until(state_is(ap, "at_goal"), f"at_goal {goal}", status=ap.status)
