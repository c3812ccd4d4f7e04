"""Benchmark of the refinement after the resolution (fleet/refine.py): what it buys, side by side.

    python bench/bench_refine.py              # 100 graphs a cell (N = 100: 50, N = 200: 20)
    python bench/bench_refine.py --quick      # 20 graphs a cell, N <= 100
    python bench/bench_refine.py --rounds 3,5 --sizes 50,100 --generators generate_varied  # the budget target

Every method at the fleet's defaults (L = 5, DGNN-GA's L = 5 model, 1,400 B a message; `--rounds`
other L, DGNN-GA with the shipped model for each) on the
same instances, from seeds no training uses, from two generators: `generate` (the project's) and
`generate_varied` (arena 2 sqrt(N) + 4 m, half the goals clustered), which no model was trained or
tuned on. Per cell: E % (eq. 16, conflicts left completed on the way) after the resolution alone,
then after the refinement with 4, 8 (the fleet's default) and 16 swap rounds, and the exchanges the
refinement adds (settle + 2 per swap round).

Targets printed beside the figures:
- the refinement never raises a cell's mean E % (ours: it only settles and swaps to lower totals);
- issue 8's E % at D = 50 %, N = 10 / 20 / 50 <= 3 / 4 / 5 % for DGNN-GA, as the fleet flies it;
- issue 8's budget target: DGNN-GA below DHBA and CBAA at 1,400 B, N in {50, 100}, every D and L, with
  both refined as the fleet flies them (and, for the record, without).
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import numpy as np

from fleet.instances import generate, generate_varied, hungarian
from fleet.methods import get_method
from fleet.methods._common import DEFAULT_MSG_BYTES
from fleet.metrics import gap_percent
from fleet.refine import DEFAULT_REFINE_ROUNDS

SEED = 93000
GAP_TARGETS = {10: 3.0, 20: 4.0, 50: 5.0}
DENSITIES = ((0.15, 0.25), (0.45, 0.55), (0.85, 0.95))
SWAP_ROUNDS = (4, DEFAULT_REFINE_ROUNDS, 16)


def instances(gen_name: str, n: int, density, graphs: int, seed: int):
    from fleet.instances import Instances

    gen = generate if gen_name == "generate" else generate_varied
    parts = [gen(min(50, graphs - s), n, density=density, seed=seed * 1000 + s)[0] for s in range(0, graphs, 50)]
    return Instances(*(np.concatenate([getattr(p, f) for p in parts])
                       for f in ("costs", "adjacency", "robot_pos", "goal_pos")), cost_family="sqdist")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--graphs", type=int, default=None)
    ap.add_argument("--sizes", default=None, help="team sizes (default 10,20,50,100,200; quick 10,20,50,100)")
    ap.add_argument("--methods", default="dgnn,dhba,cbaa")
    ap.add_argument("--generators", default="generate,generate_varied")
    ap.add_argument("--rounds", default="5", help="L of every method, comma-separated (the budget target: 3,5)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    graphs = args.graphs or (20 if args.quick else 100)
    sizes = [int(v) for v in (args.sizes or ("10,20,50,100" if args.quick else "10,20,50,100,200")).split(",")]
    methods = args.methods.split(",")
    rounds_list = [int(v) for v in args.rounds.split(",")]
    budget = DEFAULT_MSG_BYTES
    objs = {m: get_method(m, msg_bytes=budget) for m in methods}
    results = []
    print(f"E % after the resolution -> refined with {', '.join(map(str, SWAP_ROUNDS))} swap rounds "
          f"(the fleet's default {DEFAULT_REFINE_ROUNDS}); +X: exchanges the default refinement adds; "
          f"{budget} B a message", flush=True)
    for gen_name, L in itertools.product(args.generators.split(","), rounds_list):
        print(f"\ngenerator `{gen_name}`, L = {L}")
        print(f"  {'N':>3} {'D %':>4}  " + "  ".join(f"{m:>33}" for m in methods))
        for n in sizes:
            count = max(5, graphs // 2) if n == 100 else max(4, graphs // 5) if n >= 200 else graphs
            for di, dens in enumerate(DENSITIES):
                inst = instances(gen_name, n, dens, count, SEED + 10 * n + di + (0 if gen_name == "generate" else 500))
                opt = hungarian(inst.costs)
                cells = []
                for m in methods:
                    t0 = time.perf_counter()
                    plain = objs[m].assign(inst, L)
                    base = float(gap_percent(inst.costs, plain.assignment, opt).mean())
                    refined, extra = {}, 0.0
                    for r in SWAP_ROUNDS:
                        res = objs[m].assign(inst, L, refine_rounds=r, msg_bytes=budget)
                        refined[r] = float(gap_percent(inst.costs, res.assignment, opt).mean())
                        if r == DEFAULT_REFINE_ROUNDS:
                            extra = float(res.refine_exchanges.mean())
                    cells.append({"generator": gen_name, "method": m, "robots": n, "rounds": L,
                                  "density": float(inst.density().mean()), "density_bin": dens, "graphs": count,
                                  "gap": base, "refined": refined, "refine_exchanges": extra,
                                  "seconds": time.perf_counter() - t0})
                results += cells
                print(f"  {n:>3} {100 * np.mean([c['density'] for c in cells]):4.0f}  " + "  ".join(
                    f"{c['gap']:6.1f} -> " + " / ".join(f"{c['refined'][r]:4.1f}" for r in SWAP_ROUNDS)
                    + f" +{c['refine_exchanges']:4.1f}" for c in cells), flush=True)
    print("\nTargets")

    def row(label, value, target, ok):
        print(f"  {label:<78} {value:>9}   target {target}{'  ok' if ok else '  MISSED'}")

    worse = [c for c in results if c["refined"][DEFAULT_REFINE_ROUNDS] > c["gap"] + 1e-9]
    row("cells where the refinement raised the mean E %", f"{len(worse)} of {len(results)}", "0", not worse)
    for gen_name in args.generators.split(","):
        if "dgnn" in methods:
            for n, target in GAP_TARGETS.items():
                c = next((c for c in results if c["generator"] == gen_name and c["method"] == "dgnn"
                          and c["rounds"] == 5 and c["robots"] == n and c["density_bin"] == DENSITIES[1]), None)
                if c is None:
                    continue
                value = c["refined"][DEFAULT_REFINE_ROUNDS]
                row(f"[{gen_name}] dgnn E % at N = {n}, D = 50 %, refined (resolution only {c['gap']:.1f})",
                    f"{value:.1f} %", f"<= {target:.0f} %", value <= target)
        if {"dgnn", "dhba", "cbaa"} <= set(methods):
            for refined in (True, False):
                won = total = 0
                for L, n, dens in itertools.product(rounds_list, (50, 100), DENSITIES):
                    pick = {c["method"]: c for c in results if c["generator"] == gen_name and c["robots"] == n
                            and c["rounds"] == L and c["density_bin"] == dens}
                    if len(pick) < 3:
                        continue
                    value = {m: (c["refined"][DEFAULT_REFINE_ROUNDS] if refined else c["gap"])
                             for m, c in pick.items()}
                    total += 1
                    won += value["dgnn"] < min(value["dhba"], value["cbaa"])
                if total:
                    row(f"[{gen_name}] cells N = 50, 100 where dgnn is below dhba and cbaa"
                        f"{', refined' if refined else ', resolution only'}", f"{won} of {total}",
                        f"{total} of {total}", won == total)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
