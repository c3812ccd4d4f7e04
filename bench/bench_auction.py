"""Benchmark of the distributed ε-auction and its DGNN-GA warm start (issue 9, item 2), against its targets.

    nice -n 10 python bench/bench_auction.py            # hidden-style instances, 1,000 per cell
    nice -n 10 python bench/bench_auction.py --quick    # 100 per cell
    ... --paper                                          # also the paper's generator (fleet.instances.generate)

Cells: N in {10, 20, 50} x D_com in {20, 50, 90} %. Per cell: the share of connected graphs; the
auction's conflict-free share on them (target 100 %); its E % at convergence (target <= 1 %, mean and
max); median exchanges to converge (cold and dgnn-auction, connected graphs; target for the ratio at
N = 20 and 50: <= 0.5); dgnn-auction's E % within 2 x diameter + L exchanges in all (the cap
`exchanges_max`, per instance) beside DHBA's under the same cap (target <= DHBA's); and the auction
message size (msgpack of the fields as {dtype, shape, data} maps plus a 100 B envelope; target
<= 1,400 B for M <= 150). The batched forms run here (tests/test_auction.py holds them equal to the
per-robot forms). E % is after the shared resolution, leftover conflicts completed on the way.
"""

from __future__ import annotations

import argparse
import json
import time

import msgpack
import numpy as np

from fleet.instances import generate, generate_varied, hops, hungarian
from fleet.methods.auction import AuctionMethod, AuctionRobot, DGNNAuctionMethod
from fleet.methods.dhba import DHBAMethod
from fleet.methods.per_robot import contexts, run_exchanges
from fleet.metrics import gap_percent

ROBOTS = (10, 20, 50)
DENSITIES = (0.2, 0.5, 0.9)
L = 5  # the shipped default model's rounds


def message_bytes(m: int) -> int:
    rng = np.random.default_rng(m)
    robots = [AuctionRobot(c, rng.uniform(0, 1e4, m)) for c in contexts(np.ones((m, m), dtype=bool), m, 10)]
    run_exchanges(robots, max_exchanges=3)
    msg = robots[0].outgoing()
    packed = {k: ({"dtype": v.dtype.str, "shape": list(v.shape), "data": v.tobytes()}
                  if isinstance(v, np.ndarray) else v) for k, v in msg.items()}
    return len(msgpack.packb(packed, use_bin_type=True)) + 100


def capped(method, inst, caps: np.ndarray):
    """assign with exchanges_max per instance (grouped by cap)."""
    out = np.zeros(inst.batch, dtype=np.int64)
    assignment = np.zeros((inst.batch, inst.robots), dtype=np.int64)
    for cap in np.unique(caps):
        idx = np.flatnonzero(caps == cap)
        res = method.assign(inst.subset(idx), 10**6, exchanges_max=int(cap))
        assignment[idx], out[idx] = res.assignment, res.exchanges
    return assignment, out


def cell(gen, n: int, d: float, count: int, seed: int) -> dict:
    inst, _ = gen(count, n, density=d, seed=seed)
    inst.cost_family = "sqdist"
    dist = hops(inst.adjacency)
    conn = (dist < n).all(axis=(1, 2))
    diam = np.where(dist < n, dist, 0).max(axis=(1, 2))
    opt = hungarian(inst.costs)
    t0 = time.time()
    cold = AuctionMethod().assign(inst, 10**6)
    t_cold = time.time() - t0
    warm = DGNNAuctionMethod().assign(inst, 10**6)
    e_cold = gap_percent(inst.costs, cold.assignment, opt)
    conv = cold.choice.converged
    caps = 2 * diam + L
    a_w, _ = capped(DGNNAuctionMethod(), inst, caps)
    a_d, _ = capped(DHBAMethod(), inst, caps)
    e_w = gap_percent(inst.costs, a_w, opt)
    e_d = gap_percent(inst.costs, a_d, opt)
    c = conn
    med_cold = float(np.median(cold.exchanges[c])) if c.any() else float("nan")
    med_warm = float(np.median(warm.exchanges[c])) if c.any() else float("nan")
    return {
        "N": n, "D": d, "instances": count, "connected": float(c.mean()),
        "conflict_free_connected": float(cold.conflict_free[c].mean()) if c.any() else float("nan"),
        "converged_connected": float(conv[c].mean()) if c.any() else float("nan"),
        "E_conv_mean": float(e_cold[conv].mean()) if conv.any() else float("nan"),
        "E_conv_max": float(e_cold[conv].max()) if conv.any() else float("nan"),
        "bound_pct_max": float(np.nanmax(100 * cold.choice.bound[conv] / inst.costs[conv].min(axis=2).sum(axis=1)))
        if conv.any() else float("nan"),
        "ex_cold_median": med_cold, "ex_cold_p90": float(np.percentile(cold.exchanges[c], 90)) if c.any() else None,
        "ex_cold_max": int(cold.exchanges[c].max()) if c.any() else None,
        "ex_warm_median": med_warm, "ratio": med_warm / med_cold,
        "warm_conflict_free_connected": float(warm.conflict_free[c].mean()) if c.any() else float("nan"),
        "E_warm_conv_mean": float(gap_percent(inst.costs, warm.assignment, opt)[warm.choice.converged].mean())
        if warm.choice.converged.any() else float("nan"),
        "cap_median": float(np.median(caps)),
        "E_warm_capped": float(e_w.mean()), "E_dhba_capped": float(e_d.mean()),
        "E_all_cold": float(e_cold.mean()), "seconds_cold": t_cold,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="100 instances per cell instead of 1,000")
    ap.add_argument("--count", type=int, default=None, help="instances per cell")
    ap.add_argument("--paper", action="store_true", help="also the paper's generator")
    ap.add_argument("--json", default=None, help="write the rows to this file")
    args = ap.parse_args()
    count = args.count or (100 if args.quick else 1000)
    gens = [("hidden-style", generate_varied)] + ([("paper", generate)] if args.paper else [])
    rows = []
    t0 = time.time()
    for gname, gen in gens:
        print(f"\n## {gname} instances ({gen.__module__}.{gen.__name__}), {count} per cell, L = {L}")
        print("| N | D % | connected % | auction conflict-free % (conn.) [100] | E % at conv. mean / max [<= 1] "
              "| certified bound % of Σ min c, max | exchanges cold med / p90 / max | dgnn-auction med | ratio "
              "[<= 0.5 at N >= 20] | cap 2 diam + L med | E % dgnn-auction / DHBA at cap [<=] |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for n in ROBOTS:
            for d in DENSITIES:
                r = cell(gen, n, d, count, seed=1000 * n + int(100 * d))
                r["generator"] = gname
                rows.append(r)
                print(f"| {n} | {int(100 * d)} | {100 * r['connected']:.0f} | {100 * r['conflict_free_connected']:.1f} "
                      f"| {r['E_conv_mean']:.4f} / {r['E_conv_max']:.3f} | {r['bound_pct_max']:.2f} "
                      f"| {r['ex_cold_median']:.0f} / {r['ex_cold_p90']:.0f} / {r['ex_cold_max']} "
                      f"| {r['ex_warm_median']:.0f} "
                      f"| {r['ratio']:.2f} | {r['cap_median']:.0f} "
                      f"| {r['E_warm_capped']:.1f} / {r['E_dhba_capped']:.1f} |", flush=True)
    sizes = {m: message_bytes(m) for m in (10, 50, 100, 150)}
    print("\nauction message per robot per round (msgpack + 100 B envelope) [<= 1,400 B]: "
          + ", ".join(f"M = {m}: {b} B" for m, b in sizes.items()))
    hs = [r for r in rows if r["generator"] == "hidden-style"]
    worst_cf = min(r["conflict_free_connected"] for r in hs)
    worst_e = max(r["E_conv_mean"] for r in hs)
    ratios = [r["ratio"] for r in hs if r["N"] >= 20]
    beats = sum(r["E_warm_capped"] <= r["E_dhba_capped"] for r in hs)

    def verdict(ok: bool) -> str:
        return "met" if ok else "MISSED"

    print("\n| figure (hidden-style) | measured | target | |")
    print("|---|---|---|---|")
    print(f"| auction conflict-free share on connected graphs, worst cell | {100 * worst_cf:.1f} % | 100 % "
          f"| {verdict(worst_cf == 1.0)} |")
    print(f"| auction E % at convergence, worst cell (mean) | {worst_e:.4f} % | <= 1 % | {verdict(worst_e <= 1)} |")
    print(f"| dgnn-auction / cold median exchanges, N = 20 and 50 | {min(ratios):.2f} - {max(ratios):.2f} | <= 0.5 "
          f"| {verdict(max(ratios) <= 0.5)} |")
    print(f"| dgnn-auction E % at 2 diam + L vs DHBA, cells at or below DHBA | {beats} of {len(hs)} | all "
          f"| {verdict(beats == len(hs))} |")
    print(f"| auction message, M = 150 | {sizes[150]} B | <= 1,400 B | {verdict(sizes[150] <= 1400)} |")
    print(f"\n{time.time() - t0:.0f} s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rows": rows, "message_bytes": sizes}, fh, indent=1)


if __name__ == "__main__":
    main()
