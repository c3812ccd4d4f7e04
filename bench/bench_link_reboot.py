"""Vehicle rebooted in flight: how soon after it is back does the agent have a fresh position, and fly again?

    python bench/bench_link_reboot.py [--reboots 5] [--autopilots ardupilot,px4] [--downtime 4]

One simulated vehicle (``agent.vehicle_sim``) and one MavlinkAutopilot on loopback. Each round: fly to a
goal, reboot the vehicle for ``--downtime`` s (ArduPilot: its TCP port closes, and a new link streams
nothing until asked; PX4: silent on UDP), then measure from the vehicle's boot to the agent's first
LOCAL_POSITION_NED of the new boot (target from issue 12: <= 2 s), and to at_goal again (the goal that
stood is resumed: arm, take off, fly). Prints one JSON line per autopilot.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agent.autopilot import MavlinkAutopilot  # noqa: E402
from agent.vehicle_sim import DEFAULT_HOME, SimVehicle  # noqa: E402

TARGET_S = 2.0


def wait(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def run(autopilot: str, reboots: int, downtime: float) -> dict:
    url = "udpin:127.0.0.1:0" if autopilot == "px4" else "tcpin:127.0.0.1:0"
    sim = SimVehicle(autopilot=autopilot, url=url, speed=10.0, climb_speed=5.0, heartbeat_hz=1.0).start()
    ap = MavlinkAutopilot({"url": sim.agent_url, "system_id": 1, "origin": list(DEFAULT_HOME),
                           "home_offset": [0, 0, 0], "offboard_prestream": 0.5,  # link_timeout: the default 3 s
                           "takeoff_alt": 2.0, "speed_max": 10.0})
    fresh, flying, failures = [], [], []
    try:
        ap.start()
        for i in range(reboots):
            goal = np.array([3.0 * (i % 2), 2.0, 3.0])
            ap.go_to(goal)
            if not wait(lambda: ap.status()["state"] == "at_goal", 30.0):
                failures.append(f"round {i}: not at the goal before the reboot: {ap.status()['reason']}")
                continue
            booted_before = len(sim.events("booted"))
            sim.reboot(downtime)
            if not wait(lambda n=booted_before: len(sim.events("booted")) > n, downtime + 5.0):
                failures.append(f"round {i}: the vehicle did not boot")
                continue
            booted = sim.events("booted")[-1].t
            if not wait(lambda t=booted: (ap.connection.heard.get(32) or 0.0) > t, 10.0):
                failures.append(f"round {i}: no fresh position within 10 s")
                continue
            fresh.append(ap.connection.heard[32] - booted)
            if wait(lambda: ap.status()["state"] == "at_goal", 30.0):
                flying.append(time.monotonic() - booted)
            else:
                failures.append(f"round {i}: goal not resumed: {ap.status()['reason']}")
    finally:
        ap.close()
        sim.stop()
    return {"autopilot": autopilot, "reboots": reboots, "downtime_s": downtime,
            "position_fresh_s": {"median": round(statistics.median(fresh), 3) if fresh else None,
                                 "max": round(max(fresh), 3) if fresh else None},
            "at_goal_again_s": {"median": round(statistics.median(flying), 3) if flying else None,
                                "max": round(max(flying), 3) if flying else None},
            "target_position_fresh_s": TARGET_S, "met": bool(fresh) and max(fresh) <= TARGET_S and not failures,
            "failures": failures}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reboots", type=int, default=5)
    parser.add_argument("--autopilots", default="ardupilot,px4")
    parser.add_argument("--downtime", type=float, default=4.0, help="s the vehicle is away (> link_timeout 3)")
    args = parser.parse_args()
    for autopilot in args.autopilots.split(","):
        print(json.dumps(run(autopilot, args.reboots, args.downtime)), flush=True)


if __name__ == "__main__":
    main()
