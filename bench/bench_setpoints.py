"""Setpoint stream rate held per vehicle: 10 MavlinkAutopilots flying 10 simulated vehicles on 2 cores.

    python bench/bench_setpoints.py [--vehicles 10] [--autopilot px4] [--seconds 10] [--layouts processes,threads]

The rate is measured where it matters, at the vehicle: the simulator timestamps every setpoint it
receives, and each vehicle's rate is its count over the measurement window (which covers arming,
takeoff, the flight and the hover at the goal). The largest gap between two setpoints is printed too:
PX4 drops out of OFFBOARD when it exceeds COM_OF_LOSS_T (1 s). Target: >= 10 Hz per vehicle (the
link is configured for 20 Hz). Link losses are counted too: nothing cuts a link here, so every one is
false (issue 12 target: 0 under CPU load).

Layouts: ``processes`` runs one agent process per vehicle (as on a real fleet and in ``fleet demo``),
the vehicles in one simulator process; ``threads`` runs all agents and vehicles in one process, the
worst case for the GIL.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agent.autopilot import MavlinkAutopilot  # noqa: E402
from agent.vehicle_sim import DEFAULT_HOME, start_vehicles  # noqa: E402

SPACING = 5.0
TARGET_HZ = 10.0


def link_config(url: str, system_id: int, index: int, rate: float, link_timeout: float = 3.0) -> dict:
    return {"url": url, "system_id": system_id, "origin": list(DEFAULT_HOME),
            "home_offset": [index * SPACING, 0.0, 0.0], "setpoint_hz": rate, "speed_max": 5.0,
            "takeoff_alt": 3.0, "offboard_prestream": 1.0, "heartbeat_timeout": 30.0, "link_timeout": link_timeout}


def goals(count: int, seed: int) -> np.ndarray:
    """One goal per vehicle, within 15 m of its home (fleet frame), 4-10 m up."""
    rng = np.random.default_rng(seed)
    homes_x = np.arange(count) * SPACING
    xy = np.column_stack([homes_x, np.zeros(count)]) + rng.uniform(-15.0, 15.0, size=(count, 2))
    return np.column_stack([xy, rng.uniform(4.0, 10.0, size=count)])


def agent_process(config: dict, goal: list[float], stop, out) -> None:
    ap = MavlinkAutopilot(config)
    try:
        ap.start()
        ap.go_to(np.array(goal))
        stop.wait()
        out.put(ap.status())
    except Exception as exc:  # reported, not raised: the bench must print what it measured
        out.put({"system_id": config["system_id"], "state": "error", "error": repr(exc)})
    finally:
        ap.close()


def measure(vehicles, t0: float, t1: float) -> list[dict]:
    rows = []
    for v in vehicles:
        times = [t for t in v.setpoint_times() if t0 <= t <= t1]
        gaps = np.diff(times) if len(times) > 1 else np.array([t1 - t0])
        rows.append({"system_id": v.system_id, "hz": len(times) / (t1 - t0), "max_gap_ms": float(gaps.max()) * 1e3,
                     "failsafes": len(v.events("failsafe")), "mode": v.mode})
    return rows


def run(layout: str, count: int, autopilot: str, seconds: float, rate: float, seed: int,
        link_timeout: float = 3.0) -> dict:
    vehicles = start_vehicles(count, autopilot, base_port=0, spacing=SPACING, speed=5.0)
    goal_list = goals(count, seed)
    agents: list = []
    processes: list = []
    try:
        configs = [link_config(v.agent_url, v.system_id, i, rate, link_timeout) for i, v in enumerate(vehicles)]
        if layout == "processes":
            ctx = mp.get_context("spawn")
            out, stop = ctx.Queue(), ctx.Event()
            for config, goal in zip(configs, goal_list, strict=True):
                p = ctx.Process(target=agent_process, args=(config, goal.tolist(), stop, out), daemon=True)
                p.start()
                processes.append(p)
        else:
            for config, goal in zip(configs, goal_list, strict=True):
                ap = MavlinkAutopilot(config)
                ap.start()
                ap.go_to(goal)
                agents.append(ap)
        deadline = time.monotonic() + 60.0
        while not all(v.setpoints_received for v in vehicles):  # every stream is up
            if time.monotonic() > deadline:
                raise SystemExit(f"{layout}: not every vehicle received setpoints within 60 s")
            time.sleep(0.1)
        time.sleep(1.0)  # the window opens once every stream has run for a second
        t0 = time.monotonic()
        time.sleep(seconds)
        t1 = time.monotonic()
        rows = measure(vehicles, t0, t1)
        if layout == "processes":
            stop.set()
            statuses = [out.get(timeout=60.0) for _ in processes]
        else:
            statuses = [ap.status() for ap in agents]
    finally:
        for ap in agents:
            ap.close()
        for p in processes:
            p.join(timeout=20.0)
            if p.is_alive():
                p.terminate()
        for v in vehicles:
            v.stop()
    hz = [r["hz"] for r in rows]
    return {"layout": layout, "vehicles": count, "autopilot": autopilot, "configured_hz": rate,
            "min_hz": min(hz), "median_hz": statistics.median(hz), "max_gap_ms": max(r["max_gap_ms"] for r in rows),
            "failsafes": sum(r["failsafes"] for r in rows),
            "at_goal": sum(s.get("state") == "at_goal" for s in statuses),
            "link_losses": sum(s.get("link_losses") or 0 for s in statuses),  # false ones: nothing was cut
            "agent_errors": [s.get("error") for s in statuses if s.get("state") == "error"],
            "per_vehicle": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vehicles", type=int, default=10)
    parser.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4")
    parser.add_argument("--seconds", type=float, default=10.0, help="measurement window")
    parser.add_argument("--rate", type=float, default=20.0, help="configured setpoint rate, Hz")
    parser.add_argument("--layouts", default="processes,threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--link-timeout", type=float, default=3.0, help="s of silence that is a link loss")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    results = [run(layout, args.vehicles, args.autopilot, args.seconds, args.rate, args.seed, args.link_timeout)
               for layout in args.layouts.split(",")]
    if args.json:
        print(json.dumps(results, indent=1))
        return
    print(f"setpoint stream per vehicle: {args.vehicles} {args.autopilot} vehicles and {args.vehicles} agents on "
          f"{os.cpu_count()} cores, configured {args.rate:g} Hz, target >= {TARGET_HZ:g} Hz, "
          f"window {args.seconds:g} s")
    print(f"{'layout':<10} {'min Hz':>7} {'median Hz':>10} {'target':>7} {'max gap ms':>11} {'failsafes':>10} "
          f"{'at goal':>8} {'link losses':>12}")
    for r in results:
        ok = "ok" if r["min_hz"] >= TARGET_HZ else "LOW"
        print(f"{r['layout']:<10} {r['min_hz']:7.1f} {r['median_hz']:10.1f} {'>=10 ' + ok:>7} {r['max_gap_ms']:11.0f} "
              f"{r['failsafes']:10d} {r['at_goal']:>5d}/{r['vehicles']} {r['link_losses']:12d}")
        for error in r["agent_errors"]:
            print(f"  agent error: {error}")


if __name__ == "__main__":
    main()
