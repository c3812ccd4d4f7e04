"""Which method should a fleet fly by default? Every method the fleet runs, at the fleet's defaults.

    nice -n 10 python bench/bench_methods.py            # 1,000 hidden-style instances per cell
    nice -n 10 python bench/bench_methods.py --quick    # 100 per cell

The fleet's defaults: L = 5 rounds (the shipped model's), 1,400 B per robot per exchange (one
Wi-Fi / UDP frame), the shared resolution after the method's rounds, then the refinement with
its default swap rounds (fleet/refine.py; `--refine 0`: the resolution alone, the table of
before). Instances from the second generator (`fleet.instances.generate_varied`: the arena
grows as 2 sqrt(N) + 4 m, half the goals clustered, radio disk graphs), which no model was
trained on. Per method and cell: E % of the paths flown (after the resolution, conflicts left
settled on the way), the conflict-free share at decision time, and the exchanges used in all
(method + resolution + refinement; what the agents' latency is made of, one round trip each).
The auction and its DGNN-GA warm start need far more than 5
rounds: they are also run with a budget of 60 rounds, beside the others at 5.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from fleet.instances import generate_varied, hungarian
from fleet.methods import ROBOT_REGISTRY, get_method
from fleet.methods._common import DEFAULT_MSG_BYTES
from fleet.metrics import complete_on_the_way, gap_percent
from fleet.refine import DEFAULT_REFINE_ROUNDS, parse_refine_rounds

ROBOTS = (10, 20, 50)
DENSITIES = (0.2, 0.5, 0.9)
L = 5
LONG = 60  # rounds for the auction variants' own row


def runs(methods):
    for name in methods:
        yield name, L
        if "auction" in name:
            yield name, LONG


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="100 instances per cell")
    ap.add_argument("--graphs", type=int, default=None)
    ap.add_argument("--methods", default=",".join(ROBOT_REGISTRY))
    ap.add_argument("--json", help="write the figures here too")
    ap.add_argument("--refine", type=parse_refine_rounds, default=None,
                    help="swap rounds of the refinement, or auto (default: the fleet's)")
    args = ap.parse_args()
    graphs = args.graphs or (100 if args.quick else 1000)
    methods = args.methods.split(",")
    refine = DEFAULT_REFINE_ROUNDS if args.refine is None else args.refine
    table: dict = {}
    for n in ROBOTS:
        for d in DENSITIES:
            inst, _ = generate_varied(graphs, n, density=d, seed=7_000 + 10 * n + int(100 * d))
            best = hungarian(inst.costs)
            for name, rounds in runs(methods):
                t0 = time.perf_counter()
                res = get_method(name, msg_bytes=DEFAULT_MSG_BYTES).assign(inst, rounds, refine_rounds=refine,
                                                                          msg_bytes=DEFAULT_MSG_BYTES)
                flown = complete_on_the_way(res.assignment, inst.costs)
                table[(name, rounds, n, d)] = {
                    "E": float(gap_percent(inst.costs, flown, best).mean()),
                    "conflict_free": float(res.conflict_free.mean()),
                    "exchanges": float(res.exchanges.mean()), "seconds": time.perf_counter() - t0}
    print(f"E % flown (mean) | conflict-free % at decision | exchanges in all (mean); {graphs} hidden-style "
          f"instances per cell, L = {L}, {DEFAULT_MSG_BYTES} B per message, refinement: {refine} swap rounds")
    cells = [(n, d) for n in ROBOTS for d in DENSITIES]
    print(f"{'method':<22}" + "".join(f"{f'N={n} D={int(100 * d)}%':>22}" for n, d in cells) + f"{'mean E %':>10}")
    for name, rounds in runs(methods):
        label = f"{name} (L={rounds})"
        row = [table[(name, rounds, n, d)] for n, d in cells]
        print(f"{label:<22}" + "".join(f"{r['E']:8.1f} {100 * r['conflict_free']:4.0f} {r['exchanges']:6.1f}  "
                                       for r in row) + f"{np.mean([r['E'] for r in row]):10.1f}")
    at_l = {name: np.mean([table[(name, L, n, d)]["E"] for n, d in cells]) for name in methods}
    pick = min(at_l, key=at_l.get)
    print(f"lowest mean E % at L = {L} and {DEFAULT_MSG_BYTES} B: {pick} ({at_l[pick]:.1f} %)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({f"{k[0]}|{k[1]}|{k[2]}|{k[3]}": v for k, v in table.items()}, fh, indent=2)


if __name__ == "__main__":
    main()
