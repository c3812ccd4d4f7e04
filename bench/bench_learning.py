"""Benchmark of the learning core (issue 8): every figure printed beside its target.

    python bench/bench_learning.py            # 1000 graphs per cell (tens of minutes on 2 cores)
    python bench/bench_learning.py --quick    # 100 graphs per cell (N = 100: 50, N = 200: 20)

Test instances are drawn fresh, from seeds no training uses (training draws from `generate` with
seeds from 1215 on; these start at 91000), from two generators:
- `generate`, the project's (arena grows with the number of points, goals uniform), and
- `generate_varied` (arena 2 sqrt(N) + 4 m, half the goals in 3 clusters) which no model is trained
  or tuned on.

What it prints, per generator:
1. Squared distances, L = 5: F1 (s_ij > 0.5 against the Hungarian labels, all edges) beside the
   L-hop information limit, in every cell N in {5, 10, 20, 50} x D in {20, 50, 90} % (target
   F1 / limit >= 0.9) and zero-shot at N = 100 and 200 (>= 0.8); E % after the decentralized
   resolution at D = 50 %, N = 10 / 20 / 50 (<= 3 / 4 / 5 %), with DGNN-GA's matching decode over
   three hops under the fleet's 1,400 B budget (the default, three exchanges more) and, beside it, over
   one hop (session 6's, one exchange more) and with the paper's argmax; and "E % refined", with the
   refinement the fleet runs after the resolution (fleet/refine.py, its default swap rounds), whose figure is
   what a fleet flies by default.
2. Uniform costs, L = 5 (the paper's family): Table I's minimum F1 over the density bins per N_E
   (target >= min(paper's N_T = 10 value, 0.95 x the limit's minimum)) and the mean F1 at N = 10
   (>= 85 %).
Then one robot's round at N = 200 (<= 0.2 ms) and its message size, the training time of each
shipped model (<= 30 min on 2 cores), and (`--parts paper-training`, not by default: it trains) the
paper's configuration trained here from the command to the written model (<= 6 min).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SQ_SIZES = (5, 10, 20, 50)
ZERO_SHOT = (100, 200)
SQ_DENSITIES = ((0.15, 0.25), (0.45, 0.55), (0.85, 0.95))
GAP_TARGETS = {10: 3.0, 20: 4.0, 50: 5.0}
TEST_SEED = 91000


def row(label: str, value: str, target: str, ok: bool | None) -> None:
    mark = "" if ok is None else ("  ok" if ok else "  MISSED")
    print(f"  {label:<58} {value:>14}   target {target}{mark}", flush=True)


def test_set(gen_name: str, n: int, density: tuple[float, float], graphs: int, cost: str, seed: int):
    from fleet.evaluate import TestSet
    from fleet.instances import Instances, generate, generate_varied, hungarian

    gen = generate if gen_name == "generate" else generate_varied
    # In chunks of 100: the generators' separation check holds [B, 2N, 2N] distances at once.
    parts = [gen(min(100, graphs - s), n, cost=cost, density=density, seed=seed * 1000 + s)[0]
             for s in range(0, graphs, 100)]
    inst = Instances(*(np.concatenate([getattr(p, f) for p in parts])
                       for f in ("costs", "adjacency", "robot_pos", "goal_pos")), cost_family=cost)
    return TestSet(n, density, inst, hungarian(inst.costs))


def evaluate(path: Path, sets, rounds: int = 5, with_limit: bool = True, refine: bool = False, **decode):
    """Cells of DGNN-GA under the fleet's default budget; `decode`: DGNNMethod's decode options;
    `refine`: also E % after the fleet's refinement (`refined_gap_percent`)."""
    from fleet.evaluate import evaluate_choices, information_limit
    from fleet.methods._common import DEFAULT_MSG_BYTES
    from fleet.methods.dgnn import DGNNMethod
    from fleet.refine import DEFAULT_REFINE_ROUNDS

    method = DGNNMethod(path, msg_bytes=DEFAULT_MSG_BYTES, **decode)
    cells = []
    for ts in sets:
        choice = method.choose(ts.inst, rounds, np.random.default_rng(0))
        cells.append(evaluate_choices("dgnn", ts, choice.assignment, choice.scores,
                                      information_limit(ts.inst, rounds) if with_limit else None,
                                      refine_rounds=DEFAULT_REFINE_ROUNDS if refine else 0,
                                      msg_bytes=DEFAULT_MSG_BYTES))
    return cells


def squared_distances(gen_name: str, path: Path, graphs: int, large_graphs: int, graphs_200: int,
                      results: dict, sizes=SQ_SIZES + ZERO_SHOT, other_decodes: bool = True) -> None:
    print(f"\n1. Squared distances, L = 5, generator `{gen_name}` ({graphs} graphs per cell; N = 100: "
          f"{large_graphs}, N = 200: {graphs_200})", flush=True)
    print("     N  D_com %   F1 %  limit F1 %  F1/limit    E %  E % refined  E % 1 hop  E % argmax  limit E %"
          "  conflict-free %  target")
    cells = []
    for n in sizes:
        for di, dens in enumerate(SQ_DENSITIES):
            t0 = time.perf_counter()
            count = graphs_200 if n == 200 else large_graphs if n in ZERO_SHOT else graphs
            ts = test_set(gen_name, n, dens, count, "sqdist",
                          TEST_SEED + 100 * n + di + (0 if gen_name == "generate" else 50_000))
            c, = evaluate(path, [ts], refine=True)
            if other_decodes:
                one_hop, = evaluate(path, [ts], with_limit=False, decode_hops=1)
                paper, = evaluate(path, [ts], with_limit=False, decode="argmax")
            else:
                one_hop = paper = dataclasses.replace(c, gap_percent=float("nan"))
            ratio = c.f1 / c.limit_f1
            target = 0.8 if n in ZERO_SHOT else 0.9
            cells.append({**c.to_dict(), "ratio": ratio, "gap_percent_argmax": paper.gap_percent,
                          "gap_percent_one_hop": one_hop.gap_percent,
                          "generator": gen_name, "graphs": count,
                          "seconds": time.perf_counter() - t0})
            print(f"    {n:>3}  {100 * c.density:6.0f}  {100 * c.f1:5.1f}  {100 * c.limit_f1:9.1f}  {ratio:8.2f}  "
                  f"{c.gap_percent:6.1f}  {c.refined_gap_percent:11.1f}  {one_hop.gap_percent:9.1f}  "
                  f"{paper.gap_percent:10.1f}  "
                  f"{c.limit_gap_percent:8.1f}  "
                  f"{100 * c.conflict_free:14.0f}   "
                  f">= {target}{'  ok' if ratio >= target else '  MISSED'}", flush=True)
    results[f"sqdist_{gen_name}"] = cells
    small = [c["ratio"] for c in cells if c["robots"] in SQ_SIZES]
    large = [c["ratio"] for c in cells if c["robots"] in ZERO_SHOT]
    if small:
        row(f"[{gen_name}] worst F1 / limit, N = 5-50 ({len(small)} cells)", f"{min(small):.2f}", ">= 0.9",
            min(small) >= 0.9)
    if large:
        row(f"[{gen_name}] worst F1 / limit, zero-shot N = 100, 200", f"{min(large):.2f}", ">= 0.8", min(large) >= 0.8)
    for n, target in GAP_TARGETS.items():
        if n not in sizes:
            continue
        c = next(c for c in cells if c["robots"] == n and c["density_bin"] == SQ_DENSITIES[1])
        row(f"[{gen_name}] E % at N = {n}, D = 50 %, resolution only (limit {c['limit_gap_percent']:.1f} %)",
            f"{c['gap_percent']:.1f} %", f"<= {target:.0f} %", c["gap_percent"] <= target)
        row(f"[{gen_name}] E % at N = {n}, D = 50 %, refined as the fleet flies",
            f"{c['refined_gap_percent']:.1f} %", f"<= {target:.0f} %", c["refined_gap_percent"] <= target)


def uniform_costs(gen_name: str, path: Path, graphs: int, results: dict) -> None:
    from fleet.evaluate import DEFAULT_BINS, DEFAULT_SIZES, PAPER_TABLE1_NT10

    print(f"\n2. Uniform costs, L = 5, generator `{gen_name}` ({graphs} graphs per cell, density bins 15-99 %)",
          flush=True)
    print("    N_E   min F1 %  mean F1 %  limit min %  limit mean %  paper min % (N_T = 10)  target")
    cells = []
    for n in DEFAULT_SIZES:
        sets = [test_set(gen_name, n, b, graphs, "uniform", TEST_SEED + 7 + 100 * n + bi
                         + (0 if gen_name == "generate" else 50_000)) for bi, b in enumerate(DEFAULT_BINS)]
        cs = evaluate(path, sets)
        cells += [{**c.to_dict(), "generator": gen_name} for c in cs]
        f1s, lims = [c.f1 for c in cs], [c.limit_f1 for c in cs]
        target = min(PAPER_TABLE1_NT10[n] / 100, 0.95 * min(lims))
        print(f"    {n:>3}   {100 * min(f1s):7.1f}  {100 * np.mean(f1s):8.1f}  {100 * min(lims):10.1f}  "
              f"{100 * np.mean(lims):11.1f}  {PAPER_TABLE1_NT10[n]:20.2f}   >= {100 * target:.1f}"
              f"{'  ok' if min(f1s) >= target else '  MISSED'}", flush=True)
    results[f"uniform_{gen_name}"] = cells
    mean10 = float(np.mean([c["f1"] for c in cells if c["robots"] == 10]))
    row(f"[{gen_name}] uniform: mean F1 at N = 10 (paper's training F1 81.0 %)", f"{100 * mean10:.1f} %", ">= 85 %",
        mean10 >= 0.85)


def robot_round_ms(path: Path, n: int = 200, density: float = 0.5, repeats: int = 100) -> tuple[float, float, int, int]:
    """One robot's round (its message, then its step with its neighbours' messages of that round), as a
    fresh robot flies a whole L-round mission: the median of the mean round over the mission, and of
    round 0 alone (round 0 also matches the neighbours' goals to ours; later rounds reuse that)."""
    from fleet.instances import generate
    from fleet.methods.dgnn_robot import round_message_bytes
    from fleet.robot import RobotDGNN, Weights

    weights = Weights.load(path)
    rounds = weights.config.rounds
    inst, _ = generate(1, n, density=density, seed=0)
    robots = [RobotDGNN(weights, inst.costs[0, i]) for i in range(n)]
    heard_ids = [k for k in range(1, n) if inst.adjacency[0, 0, k]]
    heard = []  # per round: robot 0's neighbours' messages of that round
    for _ in range(rounds):
        msgs = [r.message() for r in robots]
        heard.append([msgs[k] for k in heard_ids])
        for i, r in enumerate(robots):
            r.step([msgs[k] for k in range(n) if k != i and inst.adjacency[0, i, k]])
    means, firsts = [], []
    for _ in range(repeats):
        r = RobotDGNN(weights, inst.costs[0, 0])
        times = []
        for t in range(rounds):
            t0 = time.perf_counter()
            r.message()
            r.step(heard[t])
            times.append(time.perf_counter() - t0)
        means.append(np.mean(times))
        firsts.append(times[0])
    return (1000 * float(np.median(means)), 1000 * float(np.median(firsts)), len(heard_ids),
            round_message_bytes(weights.config.edges_per_robot, weights.config.features))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="100 graphs per cell (50 at N >= 100)")
    ap.add_argument("--model", type=Path, default=None, help="squared-distance L = 5 model (default: shipped)")
    ap.add_argument("--uniform-model", type=Path, default=None, help="uniform-family L = 5 model (default: shipped)")
    ap.add_argument("--graphs", type=int, default=None, help="graphs per cell (default 1000, quick 100)")
    ap.add_argument("--large-graphs", type=int, default=None,
                    help="graphs per cell at N = 100 (default: --graphs; quick 50)")
    ap.add_argument("--graphs-200", type=int, default=None,
                    help="graphs per cell at N = 200 (default: --graphs; quick 20; each takes ~0.5 s here)")
    ap.add_argument("--generators", default="generate,generate_varied")
    ap.add_argument("--parts", default="sqdist,uniform,speed,training")
    ap.add_argument("--sizes", default=None, help="squared-distance team sizes (default 5,10,20,50,100,200)")
    ap.add_argument("--json", type=Path, default=None, help="also write all figures to this file")
    ap.add_argument("--default-decode-only", action="store_true",
                    help="E % with the default decode only (the one-hop and argmax columns print nan)")
    args = ap.parse_args()
    graphs = args.graphs or (100 if args.quick else 1000)
    large = args.large_graphs or (50 if args.quick else graphs)
    graphs_200 = args.graphs_200 or (20 if args.quick else graphs)
    parts = set(args.parts.split(","))

    from fleet.modelfile import model_for_rounds, read_model_file, shipped_models

    model = args.model or model_for_rounds(5, "sqdist")
    uniform_model = args.uniform_model or model_for_rounds(5, "uniform")
    for what, path in (("squared distances", model), ("uniform costs", uniform_model)):
        print(f"model for {what}: {path}\n  trained with: {read_model_file(path).meta.get('command')}")
    results: dict = {"graphs": graphs, "large_graphs": large, "graphs_200": graphs_200}
    t_all = time.perf_counter()
    for gen_name in args.generators.split(","):
        if "sqdist" in parts:
            sizes = tuple(int(v) for v in args.sizes.split(",")) if args.sizes else SQ_SIZES + ZERO_SHOT
            squared_distances(gen_name, model, graphs, large, graphs_200, results, sizes,
                              other_decodes=not args.default_decode_only)
        if "uniform" in parts:
            uniform_costs(gen_name, uniform_model, graphs, results)
    if "speed" in parts:
        print("\n3. One robot (numpy, what the agent runs)")
        ms, first_ms, heard, size = robot_round_ms(model)
        row(f"one round at N = 200, D = 50 % ({heard} neighbours heard), mean over the mission", f"{ms:.3f} ms",
            "<= 0.2 ms", ms <= 0.2)
        row("  round 0 alone (it also matches the neighbours' goals to ours)", f"{first_ms:.3f} ms", "<= 0.2 ms",
            first_ms <= 0.2)
        row("round message on the wire (msgpack + 100 B envelope; the decode's relays are cut to the budget)",
            f"{size} B", "<= 1400 B", size <= 1400)
        results.update(robot_round_ms_n200=ms, robot_round0_ms_n200=first_ms, message_bytes=size)
    if "training" in parts:
        from fleet.train import total_training_seconds

        print("\n4. Training time of each shipped model (wall, data + epochs, 1 torch thread, shared 2-core machine;"
              " a warm-started model adds the time of the model it started from)")
        for name, path in shipped_models().items():
            meta = read_model_file(path).meta
            minutes = total_training_seconds(meta) / 60
            how = f"{(meta.get('train_seconds', 0) + meta.get('data_seconds', 0)) / 60:.1f} min" + (
                f" + {meta['init']['total_seconds'] / 60:.1f} min warm start" if "init" in meta else "")
            row(f"{name} ({how})", f"{minutes:.1f} min", "<= 30 min", minutes <= 30)
            results.setdefault("training_minutes", {})[name] = minutes
    if "paper-training" in parts:
        print("\n5. The paper's configuration (`fleet train --variant paper`: 22,000 graphs x 40 epochs, N = 10, "
              "batch 200, uniform costs, 2 torch threads), from the command to the written model")
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "fleet.cli", "train", "--variant", "paper", "--threads", "2",
                            "--out", str(Path(tmp) / "paper.npz"), "--json"], check=True, stdout=subprocess.DEVNULL)
            wall = time.perf_counter() - t0
            meta = read_model_file(Path(tmp) / "paper.npz").meta
        row(f"paper's configuration (data {meta['data_seconds']:.0f} s, epochs {meta['train_seconds']:.0f} s, "
            f"validation F1 {meta['final'].get('val_f1_n10', float('nan')):.3f})", f"{wall / 60:.2f} min",
            "<= 6 min", wall <= 360)
        results["paper_training_minutes"] = wall / 60
    print(f"\n(benchmark wall time {(time.perf_counter() - t_all) / 60:.1f} min)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
