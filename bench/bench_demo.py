"""`fleet demo --robots 10`: wall time from the command to every vehicle at its goal, beyond the flight itself.

    python bench/bench_demo.py [--robots 10] [--repeat 3] [--autopilot px4] [--speed 5] [--checkpoint FILE]

Each run is the real command in a subprocess (10 simulated vehicles, 10 agent processes, a ground
station). The flight itself is the vehicles' own kinematic time for the slowest drone (climb to the
flight altitude, then level at --speed); everything else until the last vehicle is at its goal is
overhead: interpreter and imports, vehicle and agent start-up, the assignment, the PX4/ArduPilot
mode, arming and takeoff sequences. Target: overhead <= 30 s. The whole-assignment time is printed
too (ground station: goal set sent to every decision in; agents: first goal set received to last
decision).

Without --checkpoint it uses the shipped model, or random weights of the shipped shapes when none is
shipped yet (the timings do not depend on the weights).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleet.modelfile import default_model_path  # noqa: E402
from groundstation.launch import random_model  # noqa: E402

TARGET_OVERHEAD_S = 30.0


def _num(v):
    return float("nan") if v is None else v  # E % flown is None unless every drone has a goal of its own


def run_once(args, checkpoint: Path, seed: int) -> dict:
    cmd = [sys.executable, "-m", "fleet.cli", "demo", "--json", "--robots", str(args.robots), "--rounds",
           str(args.rounds), "--seed", str(seed), "--autopilot", args.autopilot, "--speed", str(args.speed),
           "--checkpoint", str(checkpoint)]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    wall = time.monotonic() - t0
    if proc.returncode not in (0, 1):
        raise SystemExit(f"fleet demo failed ({proc.returncode}): {proc.stderr[-2000:]}")
    result = json.loads(proc.stdout)
    # From the command to the last vehicle at its goal: the process's wall time without its shutdown.
    result["to_goals_s"] = wall - result["seconds"]["stop"]
    result["wall_s"] = wall
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--autopilot", default="px4", choices=("px4", "ardupilot"))
    parser.add_argument("--speed", type=float, default=5.0)
    parser.add_argument("--seed", type=int, default=100, help="seed of the first run (then +1 per run)")
    parser.add_argument("--checkpoint", type=Path)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = args.checkpoint
        if checkpoint is None:
            checkpoint = default_model_path()
            if not checkpoint.exists():
                checkpoint = random_model(Path(tmp) / "random.npz")
                print(f"no shipped model yet: random weights ({checkpoint.name})")
        print(f"fleet demo --robots {args.robots} --autopilot {args.autopilot} --speed {args.speed:g}, "
              f"{args.repeat} run(s)")
        header = (f"{'run':>3} {'start':>6} {'ready':>6} {'assign':>7} {'fly':>6} {'total':>6} {'to goals':>9} "
                  f"{'flight':>7} {'overhead':>9} {'GS ms':>7} {'agents ms':>10} {'max round ms':>13} "
                  f"{'arrived':>8} {'E %':>7}")
        print(header)
        runs = []
        for k in range(args.repeat):
            r = run_once(args, checkpoint, args.seed + k)
            s = r["seconds"]
            r["overhead"] = r["to_goals_s"] - r["flight_ideal_s"]
            runs.append(r)
            print(f"{k:>3} {s['start']:>6.2f} {s['ready']:>6.2f} {s['assign']:>7.3f} {s['fly']:>6.2f} "
                  f"{s['total']:>6.2f} {r['to_goals_s']:>9.2f} {r['flight_ideal_s']:>7.2f} {r['overhead']:>9.2f} "
                  f"{1000 * s['assign']:>7.0f} {r['assignment_ms'] or float('nan'):>10.0f} "
                  f"{max(r['round_ms']):>13.1f} {sum(r['arrived']):>4}/{r['robots']:<3} {_num(r['gap_percent']):>7.1f}")
        worst = max(r["overhead"] for r in runs)
        all_arrived = all(all(r["arrived"]) for r in runs)
        print()
        print("columns: phases in s (start: vehicles, config, ground station, agents spawned; ready: agents ready "
              "with a vehicle position; assign: goal set to every decision; fly: decisions to the last vehicle "
              "at its goal); to goals: command to the last vehicle at its goal, interpreter start included; "
              "flight: the slowest drone's own flight time; overhead = to goals - flight")
        print(f"overhead beyond the flight: median {statistics.median(r['overhead'] for r in runs):.2f} s, "
              f"worst {worst:.2f} s   target <= {TARGET_OVERHEAD_S:.0f} s   "
              f"{'PASS' if worst <= TARGET_OVERHEAD_S and all_arrived else 'FAIL'}"
              + ("" if all_arrived else " (not every vehicle arrived)"))
        gs_ms = statistics.median(1000 * r["seconds"]["assign"] for r in runs)
        print(f"whole assignment: ground station median {gs_ms:.0f} ms, "
              f"agents median {statistics.median(r['assignment_ms'] for r in runs):.0f} ms "
              f"({args.rounds} rounds + conflict resolution)")


if __name__ == "__main__":
    main()
