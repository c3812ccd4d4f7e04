"""`fleet demo --robots 10`: wall time from the command to every vehicle at its goal, beyond the flight itself.

    python bench/bench_demo.py [--robots 10] [--repeat 3] [--method dhba] [--autopilot px4] [--speed 5]
                               [--checkpoint FILE]
    python bench/bench_demo.py --robots 50 --repeat 5      # issue 13: 50 drones on this machine

Each run is the real command in a subprocess (10 simulated vehicles, 10 agent processes, a ground
station). The flight itself is the vehicles' own kinematic time for the slowest drone (climb to the
flight altitude, then level at --speed); everything else until the last vehicle is at its goal is
overhead: interpreter and imports, vehicle and agent start-up, the assignment, the PX4/ArduPilot
mode, arming and takeoff sequences. Target: overhead <= 30 s. The whole-assignment time is printed
too (ground station: goal set sent to every decision in; agents: first goal set received to last
decision), and whether each run ran to the end (exit code 0: every drone at a goal of its own) and
decided what `fleet assign --method M` decides on the instance it saved.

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


def run_once(args, checkpoint: Path, seed: int, tmp: Path) -> dict:
    instance = tmp / f"instance-{seed}.npz"
    cmd = [sys.executable, "-m", "fleet.cli", "demo", "--json", "--robots", str(args.robots), "--rounds",
           str(args.rounds), "--seed", str(seed), "--autopilot", args.autopilot, "--speed", str(args.speed),
           "--method", args.method, "--checkpoint", str(checkpoint), "--save-instance", str(instance)]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    wall = time.monotonic() - t0
    if proc.returncode not in (0, 1) or not proc.stdout.strip():  # 1 with no report: it ended before one
        raise SystemExit(f"fleet demo failed ({proc.returncode}): {proc.stderr[-2000:]}")
    result = json.loads(proc.stdout)
    result["ran_to_end"] = proc.returncode == 0
    # From the command to the last vehicle at its goal: the process's wall time without its shutdown.
    result["to_goals_s"] = wall - result["seconds"]["stop"]
    result["wall_s"] = wall
    result["equals_assign"] = equals_fleet_assign(args, checkpoint, instance, result["assignment"], tmp)
    return result


def equals_fleet_assign(args, checkpoint: Path, instance: Path, assignment: list[int], tmp: Path) -> bool:
    """Whether `fleet assign` with the demo's method (and model) decides the demo's assignment."""
    import numpy as np

    out = tmp / f"{instance.stem}-assign.npz"
    cmd = [sys.executable, "-m", "fleet.cli", "assign", "--in", str(instance), "--out", str(out), "--method",
           args.method, "--rounds", str(args.rounds)] + (["--checkpoint", str(checkpoint)]
                                                         if args.method == "dgnn" else [])
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        raise SystemExit(f"fleet assign failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return bool(np.array_equal(np.load(out)["assignment"].reshape(-1), np.asarray(assignment)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--method", default="dhba", help="the agents' method (the demo's default: dhba)")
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
        print(f"fleet demo --robots {args.robots} --method {args.method} --autopilot {args.autopilot} "
              f"--speed {args.speed:g}, {args.repeat} run(s)")
        header = (f"{'run':>3} {'start':>6} {'ready':>6} {'assign':>7} {'fly':>6} {'total':>6} {'to goals':>9} "
                  f"{'flight':>7} {'overhead':>9} {'GS ms':>7} {'agents ms':>10} {'max round ms':>13} "
                  f"{'arrived':>8} {'E %':>7} {'end':>4} {'= assign':>8}")
        print(header)
        runs = []
        for k in range(args.repeat):
            r = run_once(args, checkpoint, args.seed + k, Path(tmp))
            s = r["seconds"]
            r["overhead"] = r["to_goals_s"] - r["flight_ideal_s"]
            runs.append(r)
            print(f"{k:>3} {s['start']:>6.2f} {s['ready']:>6.2f} {s['assign']:>7.3f} {s['fly']:>6.2f} "
                  f"{s['total']:>6.2f} {r['to_goals_s']:>9.2f} {r['flight_ideal_s']:>7.2f} {r['overhead']:>9.2f} "
                  f"{1000 * s['assign']:>7.0f} {r['assignment_ms'] or float('nan'):>10.0f} "
                  f"{max(r['round_ms']):>13.1f} {sum(r['arrived']):>4}/{r['robots']:<3} {_num(r['gap_percent']):>7.1f}"
                  f" {'yes' if r['ran_to_end'] else 'no':>4} {'yes' if r['equals_assign'] else 'no':>8}")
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
        print(f"ran to the end: {sum(r['ran_to_end'] for r in runs)}/{len(runs)} runs; decided what "
              f"`fleet assign --method {args.method}` decides on the saved instance: "
              f"{sum(r['equals_assign'] for r in runs)}/{len(runs)}")
        gs_ms = statistics.median(1000 * r["seconds"]["assign"] for r in runs)
        print(f"whole assignment: ground station median {gs_ms:.0f} ms, "
              f"agents median {statistics.median(r['assignment_ms'] for r in runs):.0f} ms "
              f"({args.rounds} rounds + conflict resolution)")


if __name__ == "__main__":
    main()
