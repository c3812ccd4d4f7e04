"""What message loss costs a mission, with and without repeats (fleet.mission, Plan.resend_share).

    python bench/bench_loss.py [--sizes 10,20] [--losses 0,0.05,0.1,0.2] [--graphs 20] [--methods dhba,dgnn]

Every robot runs the real mission protocol (fleet.mission.MissionProtocol) on a simulated network
(fleet.netsim: virtual clock, 1 ms latency, the real wire encoding), each delivery of each message
lost at random with the given probability, on `generate_varied` instances (D 30-70 %). Side by side
on the same instances and the same losses: robots that repeat their last messages after a third of a
timeout while they wait (the default), and robots that never repeat (`resend_share: 0`). Printed per
cell: the mission's duration (virtual s from the goal set to the last decision; round timeout 0.5 s,
barrier 2 s), exchanges gone on without a neighbour per robot (timeouts), messages repeated per
robot, robots sharing their goal after the resolution, and E % (conflicts left over settled on the way).
Target (ours): with repeats, at 10 % loss, the duration at most half of that without, and E % no
worse; at 0 % loss, the same decisions and no repeat.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fleet.instances import generate_varied, hungarian  # noqa: E402
from fleet.metrics import gap_percent  # noqa: E402
from fleet.netsim import SimulatedNetwork, instance_plan  # noqa: E402
from fleet.resolve import count_conflicts  # noqa: E402

ROUNDS = {"auction": 60, "dgnn-auction": 60}


def run_cell(method: str, n: int, loss: float, graphs: int, share: float, options: dict, seed: int) -> dict:
    inst, _ = generate_varied(graphs, n, density=(0.3, 0.7), seed=seed)
    optimal = hungarian(inst.costs)
    rows = []
    for b in range(graphs):
        plan = instance_plan(inst, b, method, ROUNDS.get(method, 5), options=options, round_timeout=0.5,
                             barrier_timeout=2.0, msg_bytes=1400, resend_share=share)
        net = SimulatedNetwork(inst, b, plan, loss=loss, seed=seed + b).run(limit=600.0)
        a = net.assignment()[None]
        rows.append({"s": net.now,
                     "timeouts": sum(p.timeouts for p in net.protocols.values()) / n,
                     "resent": sum(p.resent for p in net.protocols.values()) / n,
                     "twice": int(count_conflicts(a)[0]),
                     "gap": float(gap_percent(inst.costs[b:b + 1], a, optimal[b:b + 1])[0]),
                     "assignment": a[0].tolist()})
    return {k: statistics.fmean(r[k] for r in rows) for k in ("s", "timeouts", "resent", "twice", "gap")} | {
        "assignments": [r["assignment"] for r in rows]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10,20")
    ap.add_argument("--losses", default="0,0.05,0.1,0.2")
    ap.add_argument("--graphs", type=int, default=20)
    ap.add_argument("--methods", default="dhba,dgnn")
    ap.add_argument("--seed", type=int, default=515000)
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    losses = [float(s) for s in args.losses.split(",")]
    options: dict = {}
    if "dgnn" in args.methods.split(",") or "dgnn-auction" in args.methods.split(","):
        from fleet.robot import Weights

        options["weights"] = Weights.load()
    print(f"{'method':<8} {'N':>3} {'loss':>5} | {'duration s':>17} | {'timeouts/robot':>15} | "
          f"{'repeats/robot':>13} | {'sharing goal':>12} | {'E %':>13}")
    print(f"{'':<8} {'':>3} {'':>5} | {'never':>8} {'repeat':>8} | {'never':>7} {'repeat':>7} | {'repeat':>13} | "
          f"{'never':>5} {'repeat':>6} | {'never':>6} {'repeat':>6}")
    verdicts = []
    for method in args.methods.split(","):
        for n in sizes:
            for loss in losses:
                never = run_cell(method, n, loss, args.graphs, 0.0, options, args.seed + n)
                rep = run_cell(method, n, loss, args.graphs, 1 / 3, options, args.seed + n)
                print(f"{method:<8} {n:>3} {loss:>5.2f} | {never['s']:>8.2f} {rep['s']:>8.2f} | "
                      f"{never['timeouts']:>7.2f} {rep['timeouts']:>7.2f} | {rep['resent']:>13.2f} | "
                      f"{never['twice']:>5.2f} {rep['twice']:>6.2f} | {never['gap']:>6.1f} {rep['gap']:>6.1f}",
                      flush=True)
                if loss == 0:
                    verdicts.append((f"{method} N={n} lossless: same decisions, no repeat",
                                     never["assignments"] == rep["assignments"] and rep["resent"] == 0))
                if abs(loss - 0.1) < 1e-9:
                    verdicts.append((f"{method} N={n} 10 % loss: duration <= half ({rep['s']:.2f} vs "
                                     f"{never['s']:.2f} s), E % no worse ({rep['gap']:.1f} vs {never['gap']:.1f})",
                                     rep["s"] <= 0.5 * never["s"] and rep["gap"] <= never["gap"] + 0.5))
    print()
    for what, ok in verdicts:
        print(f"{'ok    ' if ok else 'MISSED'} {what}")


if __name__ == "__main__":
    main()
