"""Benchmark of `fleet sim` (issue 3, section 2): the full grid, Table II and the random bound beside
the paper's, CBAA/DHBA rounds to convergence against their bounds, and the cost of a step vs N.

    python bench/bench_sim.py [--workers 2] [--runs 100] [--out bench-out/sim] [--skip-grid] [--checkpoint M.npz]
                              [--msg-bytes 1400|none]

E % is printed against L and against X, the mean message exchanges in all (method + resolution at
the start; LH and D-CAPT: two a time step until the run settles), every method under one byte budget.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from fleet import sim
from fleet.instances import hops

GRID_TARGET_SECONDS = 600.0
STEP_COST_ROBOTS = (5, 10, 20, 50, 100, 200)
STEP_COST_MAX_SECONDS = 1.0  # per step: larger N are left out for a method past this


def run_full_grid(workers: int, runs: int, out: Path, checkpoints: list[Path], msg_bytes: int | None) -> list[dict]:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from fleet.commands_sim import _checkpoints_by_rounds, write_outputs

    by_rounds = _checkpoints_by_rounds(checkpoints)
    methods, skip, missing = sim.available_methods(sim.ALL_METHODS, sim.DEFAULT_ROUNDS, by_rounds, msg_bytes)
    print(f"methods available: {', '.join(methods)}")
    for name, reason in missing.items():
        print(f"  not run: {name}: {reason}")
    grid = sim.Grid(methods=tuple(methods), runs=runs, skip=skip, checkpoints=tuple(sorted(by_rounds.items())),
                    msg_bytes=msg_bytes)
    t0 = time.perf_counter()
    with Progress(TextColumn("full grid"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=Console(stderr=True)) as bar:
        job = bar.add_task("cells", total=None)
        rows = sim.run_grid(grid, workers=workers, progress=lambda d, t: bar.update(job, completed=d, total=t))
    seconds = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    write_outputs(out, rows, grid)
    verdict = "within" if seconds <= GRID_TARGET_SECONDS else "OVER"
    budget = "unlimited" if msg_bytes is None else f"{msg_bytes} B"
    print(f"\nfull grid: {len(rows)} settings x {runs} runs (N {list(grid.robots)}, L {list(grid.rounds)}, "
          f"{len(grid.densities)} densities, messages {budget}) in {seconds:.0f} s on {workers} workers; target <= "
          f"{GRID_TARGET_SECONDS:.0f} s: {verdict}")
    print(f"outputs in {out}\n")
    print(sim.format_table2(rows))
    print()
    print(sim.format_random_bound(rows))
    print()
    print_mean_table(rows)
    return rows


def print_mean_table(rows: list[dict]) -> None:
    """Fig. 6 in numbers: mean E % per method at the sparsest, a middle and the densest D_com, each
    with the mean exchanges in all it took (X)."""
    densities = sorted({r["density"] for r in rows})
    shown = [densities[0], densities[len(densities) // 2], densities[-1]]
    print("Fig. 6 in numbers: mean E % [mean exchanges X] (columns: D_com " + " / ".join(f"{d:.1f}" for d in shown)
          + ")")
    for method in [m for m in sim.ALL_METHODS if any(r["method"] == m for r in rows)]:
        for robots in sorted({r["robots"] for r in rows}):
            for rounds in sorted({r["rounds"] for r in rows if r["method"] == method}, key=lambda x: -1 if x is None
                                 else x):
                cells = {r["density"]: r for r in rows
                         if r["method"] == method and r["robots"] == robots and r["rounds"] == rounds}
                label = "per step" if rounds is None else f"L={rounds}"
                values = " / ".join(f"{cells[d]['mean']:7.1f} [{cells[d]['exchanges']:5.1f}]" if d in cells
                                    else "      -        " for d in shown)
                extra = " / ".join(f"{cells[d]['unmet_at_end']:.2f}" if d in cells else "-" for d in shown)
                print(f"  {sim.LABELS[method]:<10} N={robots:<3} {label:<9} {values}   "
                      f"(robots with conflicts unmet at T: {extra})")


def diameters(adjacency: np.ndarray) -> np.ndarray:
    """Longest shortest path within a connected component, per instance."""
    n = adjacency.shape[1]
    h = hops(adjacency)
    return np.where(h < n, h, 0).max(axis=(1, 2))


def convergence(runs: int, densities=(0.2, 0.5, 1.0)) -> None:
    print("Rounds to convergence with a large L (Choice.rounds_used), against the theoretical bounds")
    print("  (CBAA: N x diameter; DHBA: diameter; both per instance; 'within' = share of instances at or under)")
    for method in ("cbaa", "dhba"):
        reason = sim.method_unavailable(method, 1)
        if reason:
            print(f"  {method}: not run ({reason})")
            continue
        m = sim._method(method)
        for robots in sim.DEFAULT_ROBOTS:
            for density in densities:
                inst, _ = sim.make_instances(runs, robots, density, seed=0)
                diam = diameters(inst.adjacency)
                bound = robots * diam if method == "cbaa" else diam
                limit = robots * robots + 1  # above both bounds on any graph
                result = m.assign(inst, limit, seed=0, resolve_conflicts=False)
                used = result.choice.rounds_used
                conv = result.choice.converged
                within = float((used[conv] <= bound[conv]).mean()) if conv.any() else float("nan")
                print(f"  {sim.LABELS[method]:<5} N={robots:<3} D={density:.1f}: rounds mean {used.mean():5.1f} "
                      f"max {used.max():3d} | diameter mean {diam.mean():4.1f} max {diam.max():2d} | bound mean "
                      f"{bound.mean():6.1f} | converged {100 * conv.mean():5.1f} % | within bound "
                      f"{100 * within:5.1f} % | conflicts left {result.conflicts.mean():.2f}")


def step_costs() -> None:
    print("Cost of one simulation step vs N (20 runs together; fixed range 3 m at 4 m^2 per point, so a fixed")
    print("graph degree of about 3.5; only the motion loop is timed; min of 3 repeats; the machine is shared)")
    for method in ("hungarian", "cbaa", "random", "lh", "dcapt"):
        if sim.method_unavailable(method, 3):
            print(f"  {method}: not available")
            continue
        points = []
        for robots in STEP_COST_ROBOTS:
            points += sim.step_cost([robots], method=method)
            if points[-1][1] > STEP_COST_MAX_SECONDS:
                break
        where = {"hungarian": "start conflict-free: motion and conflict search only",
                 "cbaa": "L=3: many conflicts met on the way",
                 "random": "random + resolution at the start: conflicts met on the way",
                 "lh": "one LH round per step: dense graph and costs every step",
                 "dcapt": "one D-CAPT round per step: dense graph and costs every step"}[method]
        cells = "  ".join(f"N={n}: {1e3 * t:.2f} ms" for n, t in points)
        print(f"  {sim.LABELS[method]:<9} ({where})")
        print(f"  {'':<9} {cells}")
        tail = [p for p in points if p[0] >= 50]
        fit = sim.loglog_slope(points) if len(points) >= 2 else float("nan")
        tail_fit = sim.loglog_slope(tail) if len(tail) >= 2 else float("nan")
        print(f"  {'':<9} log-log slope N = {points[0][0]}..{points[-1][0]}: {fit:.2f}; "
              f"N = 50..{points[-1][0]}: {tail_fit:.2f} (1 = linear)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--out", type=Path, default=Path("bench-out/sim"))
    parser.add_argument("--skip-grid", action="store_true", help="only convergence and step cost")
    parser.add_argument("--checkpoint", type=Path, action="append", default=[],
                        help="DGNN-GA model file instead of the shipped one, one per L (repeatable)")
    parser.add_argument("--msg-bytes", default="1400", help="cap on one robot's message, bytes (none: unlimited)")
    args = parser.parse_args()
    from fleet.methods._common import parse_msg_bytes

    msg_bytes = parse_msg_bytes(args.msg_bytes)
    t0 = time.perf_counter()
    if not args.skip_grid:
        run_full_grid(args.workers, args.runs, args.out, args.checkpoint, msg_bytes)
        print()
    convergence(args.runs)
    print()
    step_costs()
    print(f"\nbench total {time.perf_counter() - t0:.0f} s")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
