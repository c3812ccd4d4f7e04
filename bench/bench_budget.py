"""Benchmark of the per-message byte budget (issue 8 item 2) for the baselines that take one.

    python bench/bench_budget.py [--graphs 100] [--budget 1400] [--sizes-only]

1. Bytes per message (msgpack of the fields + 100 B envelope, as the wire counts them) of every
   per-robot method, at N = M = 10, 50, 150 (one instance, L = 5, D = 50 %), unlimited and under
   the budget: mean and largest over all the messages of a run.
2. E % after the resolution, and the exchanges used in all (X), of DHBA, CBAA, LH and D-CAPT
   unlimited against under the budget, on N in {20, 50, 100} x D in {20, 50, 90} % x L in {3, 5};
   beside them DGNN-GA under the same budget (the shipped L = 3 and 5 models; the matching decode
   over three hops, the default, whose relays the budget cuts; over one hop; the paper's argmax), and
   issue 8's verdict: DGNN-GA below DHBA and CBAA under the budget at N = 50 and 100, every D and L.
   DGNN-GA's X counts its decode exchanges (L + 3 with the default).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fleet.instances import generate, hungarian
from fleet.methods import ROBOT_REGISTRY, get_method, robot_method
from fleet.methods._common import message_bytes
from fleet.methods.per_robot import contexts, shared_start
from fleet.metrics import gap_percent


def run_messages(name: str, n: int, msg_bytes: int | None, rounds: int = 5, seed: int = 0) -> list[int]:
    """Bytes of every message the robots of one instance send, run apart, synchronously."""
    inst, _ = generate(1, n, density=0.5, seed=seed)
    cls = robot_method(name)
    options = {}
    if name == "dgnn":
        from fleet.robot import Weights

        options["weights"] = Weights.load()
        rounds = options["weights"].config.rounds
    start = shared_start(cls, 1, n, n, seed)
    try:
        ctxs = contexts(inst.adjacency[0], n, rounds, None if start is None else start[0], msg_bytes)
        robots = [cls(ctx, inst.costs[0, i], **options) for i, ctx in enumerate(ctxs)]
    except (ValueError, TypeError) as exc:
        raise RuntimeError(str(exc)) from None
    sizes, last = [], {}
    while not all(r.done() for r in robots):
        for r in robots:
            if not r.done():
                last[r.ctx.robot] = r.outgoing()
                sizes.append(message_bytes(last[r.ctx.robot]))
        for r in robots:
            if not r.done():
                r.step({k: last[k] for k in r.ctx.neighbours if k in last})
    return sizes


def sizes_table(budget: int) -> None:
    print(f"Bytes per message, mean / max over a run (N = M, L = 5, D = 50 %): unlimited -> {budget} B")
    for name in ROBOT_REGISTRY:
        cells = []
        for n in (10, 50, 150):
            pair = []
            for cap in (None, budget):
                try:
                    s = run_messages(name, n, cap)
                    pair.append(f"{np.mean(s):.0f} / {max(s)}")
                except RuntimeError as exc:
                    pair.append(f"refused ({str(exc)[:30]}...)")
            cells.append(f"N={n}: " + " -> ".join(pair))
        print(f"  {name:<13} " + " | ".join(cells), flush=True)


DGNN_DECODES = {"match": {}, "match1": {"decode_hops": 1}, "argmax": {"decode": "argmax"}}


def gaps_table(graphs: int, budget: int, sizes=(20, 50, 100), baselines=("dhba", "cbaa", "lh", "dcapt")) -> None:
    print(f"\nE % after the resolution [X = exchanges in all], unlimited -> {budget} B, {graphs} graphs a cell")
    verdicts = []
    for n in sizes:
        for density in (0.2, 0.5, 0.9):
            inst, _ = generate(graphs, n, density=density, seed=1000 * n + int(100 * density))
            opt = hungarian(inst.costs)
            parts, budgeted = [], {}
            for name in baselines:
                for rounds in (3, 5):
                    cell = []
                    for cap in (None, budget):
                        res = get_method(name, msg_bytes=cap).assign(inst, rounds, seed=0)
                        gap = gap_percent(inst.costs, res.assignment, opt).mean()
                        cell.append(f"{gap:6.1f} [{res.exchanges.mean():4.1f}]")
                    budgeted[name, rounds] = gap
                    parts.append(f"{name} L{rounds}: " + " -> ".join(cell))
            # DGNN-GA under the budget: its round message fits by design, its decode's relays are cut.
            for rounds in (3, 5):
                for decode, options in DGNN_DECODES.items():
                    res = get_method("dgnn", msg_bytes=budget, **options).assign(inst, rounds, seed=0)
                    gap = gap_percent(inst.costs, res.assignment, opt).mean()
                    parts.append(f"dgnn/{decode} L{rounds}: {gap:6.1f} [{res.exchanges.mean():4.1f}]")
                    if decode == "match" and n >= 50 and ("dhba", rounds) in budgeted and ("cbaa", rounds) in budgeted:
                        best = min(budgeted["dhba", rounds], budgeted["cbaa", rounds])
                        verdicts.append((n, density, rounds, gap, budgeted["dhba", rounds], budgeted["cbaa", rounds],
                                         gap < best))
            print(f"  N={n:<3} D={int(100 * density):>2}%  " + " | ".join(parts), flush=True)
    print(f"\nIssue 8: DGNN-GA (matching decode) against DHBA and CBAA under {budget} B, E % (target: lower in "
          "every cell)")
    for n, density, rounds, gap, dhba, cbaa, ok in verdicts:
        print(f"  N={n:<3} D={int(100 * density):>2}% L={rounds}: dgnn {gap:6.1f}  dhba {dhba:6.1f}  cbaa {cbaa:6.1f}"
              f"  {'ok' if ok else 'MISSED'}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--graphs", type=int, default=100)
    parser.add_argument("--budget", type=int, default=1400)
    parser.add_argument("--sizes-only", action="store_true")
    parser.add_argument("--sizes", default="20,50,100", help="team sizes of the E % table")
    parser.add_argument("--baselines", default="dhba,cbaa,lh,dcapt", help="baselines of the E % table")
    args = parser.parse_args()
    t0 = time.perf_counter()
    sizes_table(args.budget)
    if not args.sizes_only:
        gaps_table(args.graphs, args.budget, tuple(int(x) for x in args.sizes.split(",")),
                   tuple(args.baselines.split(",")))
    print(f"\nbench total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
