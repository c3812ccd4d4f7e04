"""Benchmark of the learning core (issue 2): every figure printed beside its target.

    python bench/bench_learning.py            # the full run (trains the paper's configuration)
    python bench/bench_learning.py --quick    # a few minutes: smaller sets, no full training

What it measures:
1. Training the paper's configuration (22 000 graphs, 40 epochs, N = 10, L = 5, paper variant,
   uniform costs): wall time against the 6-minute target, and its test F1 beside Table I.
2. The shipped model on the paper's family (uniform costs): F1 per (N, density) cell, the mean
   at N = 10 (target >= 85 %) and the minimum over the grid (target >= 75 %), beside Table I.
3. The shipped model on squared distances: F1 against the information limit in every cell of
   N in {5, 10, 20, 50} x density {20, 50, 90 %} (target >= 80 % of the limit), and the mean E %
   at N = 10, D ~ 50 % (target <= 10 %).
4. One robot's compute for one round (target <= 0.1 ms) and `fleet assign` on 1000 instances of
   N = 50 (target <= 20 s).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def row(label: str, value: str, target: str, ok: bool | None) -> None:
    mark = "" if ok is None else ("  ok" if ok else "  MISSED")
    print(f"  {label:<52} {value:>14}   target {target}{mark}", flush=True)


def robot_round_ms(model_path: Path | None, repeats: int = 2000) -> float:
    from fleet.instances import generate
    from fleet.robot import RobotDGNN, Weights

    weights = Weights.load(model_path)
    inst, _ = generate(1, 10, density=0.5, seed=0)
    robots = [RobotDGNN(weights, inst.costs[0, i]) for i in range(10)]
    msgs = [r.message() for r in robots]
    nbrs = [msgs[k] for k in range(1, 10) if inst.adjacency[0, 0, k]]
    r = robots[0]
    times = []
    for _ in range(repeats):
        r.round = 0
        t0 = time.perf_counter()
        r.message()
        r.step(nbrs)
        times.append(time.perf_counter() - t0)
    return 1000 * float(np.median(times))


def assign_seconds(model_path: Path | None, tmp: Path) -> float:
    from fleet.instances import generate

    inst, _ = generate(1000, 50, density=(0.15, 0.99), seed=5)
    inst.save(tmp / "n50.npz")
    cmd = [sys.executable, "-m", "fleet.cli", "assign", "--method", "dgnn", "--rounds", "5", "--in",
           str(tmp / "n50.npz"), "--out", str(tmp / "n50_out.npz"), "--json"]
    if model_path is not None:
        cmd += ["--checkpoint", str(model_path)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="small test sets, skip the full paper training")
    ap.add_argument("--model", type=Path, default=None, help="squared-distance model (default: shipped default)")
    ap.add_argument("--uniform-model", type=Path, default=None,
                    help="model for the paper's uniform family (default: shipped uniform.npz)")
    ap.add_argument("--graphs", type=int, default=None, help="graphs per test cell (default 1000, quick 100)")
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--json", type=Path, default=None, help="also write all figures to this file")
    args = ap.parse_args()
    graphs = args.graphs or (100 if args.quick else 1000)

    from fleet.evaluate import DEFAULT_BINS, DEFAULT_SIZES, PAPER_TABLE1_NT10, evaluate_models, make_test_sets
    from fleet.modelconfig import VARIANTS
    from fleet.modelfile import default_model_path, read_model_file
    from fleet.train import TrainConfig, train

    results: dict = {}
    tmp = Path(tempfile.mkdtemp(prefix="fleet-bench-"))
    model = args.model or default_model_path()
    uniform_model = args.uniform_model or default_model_path().with_name("uniform.npz")
    for what, path in (("squared distances", model), ("uniform costs", uniform_model)):
        meta = read_model_file(path).meta
        print(f"model for {what}: {path}")
        print(f"  trained with: {meta.get('command', json.dumps(meta.get('train_config')))}")

    # 1. The paper's configuration, trained here.
    if not (args.quick or args.skip_train):
        print("\n1. Training the paper's configuration (22 000 graphs, 40 epochs, N = 10, L = 5, paper variant)")
        t0 = time.perf_counter()
        pmeta = train(VARIANTS["paper"], TrainConfig(), tmp / "paper.npz")
        wall = time.perf_counter() - t0
        results["paper_training_seconds"] = wall
        row("wall time (data + training + validation)", f"{wall / 60:.1f} min", "<= 6 min", wall <= 360)
        row("training F1 at N = 10 (paper: 81.02 %)", f"{100 * pmeta['train_f1_n10']:.1f} %", "-", None)
        sets = make_test_sets(DEFAULT_SIZES, DEFAULT_BINS, graphs, "uniform")
        cells = evaluate_models({"paper": tmp / "paper.npz"}, sets, with_limit=False)
        print("   paper variant, test F1 (%) per N: min over densities [mean]  beside the paper's Table I (N_T = 10)")
        for n in DEFAULT_SIZES:
            f1s = [c.f1 for c in cells if c.robots == n]
            print(f"     N = {n:>2}: {100 * min(f1s):5.1f} [{100 * np.mean(f1s):5.1f}]"
                  f"   paper {PAPER_TABLE1_NT10[n]:.2f}")
        results["paper_cells"] = [c.to_dict() for c in cells]

    # 2. The shipped model on the paper's family.
    print(f"\n2. Shipped uniform-family model, uniform random costs ({graphs} graphs per cell, L = 5)")
    sets = make_test_sets(DEFAULT_SIZES, DEFAULT_BINS, graphs, "uniform")
    cells = evaluate_models({"shipped": uniform_model}, sets, with_limit=True)
    results["uniform_cells"] = [c.to_dict() for c in cells]
    print("     N  density   F1 %   limit %   E %   conflict-free %")
    for c in cells:
        print(f"    {c.robots:>2}   {100 * c.density:5.0f}   {100 * c.f1:5.1f}   {100 * c.limit_f1:6.1f}  "
              f"{c.gap_percent:5.1f}   {100 * c.conflict_free:5.0f}")
    for n in DEFAULT_SIZES:
        f1s = [c.f1 for c in cells if c.robots == n]
        print(f"   Table I cell N_E = {n:>2}: min {100 * min(f1s):5.1f} %, mean {100 * np.mean(f1s):5.1f} %"
              f"   (paper, N_T = 10: min {PAPER_TABLE1_NT10[n]:.2f} %)")
    mean10 = float(np.mean([c.f1 for c in cells if c.robots == 10]))
    grid_min = float(min(c.f1 for c in cells))
    row("F1 at N = 10, mean over density bins (paper 81.0 %)", f"{100 * mean10:.1f} %", ">= 85 %", mean10 >= 0.85)
    row("F1 minimum over the grid (paper's best 71.6 %)", f"{100 * grid_min:.1f} %", ">= 75 %", grid_min >= 0.75)

    # 3. Squared distances against the information limit.
    print(f"\n3. Shipped model, squared-distance costs ({graphs} graphs per cell, L = 5)")
    sq_bins = ((0.15, 0.25), (0.45, 0.55), (0.85, 0.95))
    sets = make_test_sets((5, 10, 20, 50), sq_bins, graphs, "sqdist")
    cells = evaluate_models({"shipped": model}, sets, with_limit=True)
    results["sqdist_cells"] = [c.to_dict() for c in cells]
    worst = 1e9
    print("     N  density   F1 %   limit %   ratio   E %   limit E %   conflict-free %")
    for c in cells:
        ratio = c.f1 / c.limit_f1
        worst = min(worst, ratio)
        print(f"    {c.robots:>2}   {100 * c.density:5.0f}   {100 * c.f1:5.1f}   {100 * c.limit_f1:6.1f}   "
              f"{ratio:5.2f}  {c.gap_percent:5.1f}   {c.limit_gap_percent:7.1f}   {100 * c.conflict_free:5.0f}")
    row("worst F1 / information limit over the 12 cells", f"{worst:.2f}", ">= 0.80", worst >= 0.8)
    gap50 = next(c.gap_percent for c in cells if c.robots == 10 and c.density_bin == (0.45, 0.55))
    row("E % mean at N = 10, L = 5, D ~ 50 % (prototype 17-21 %)", f"{gap50:.1f} %", "<= 10 %", gap50 <= 10)

    # 4. Speed.
    print("\n4. Speed")
    ms = robot_round_ms(model)
    row("one robot, one round (numpy, N = 10, D = 50 %)", f"{ms:.3f} ms", "<= 0.1 ms", ms <= 0.1)
    secs = assign_seconds(model, tmp)
    row("fleet assign --method dgnn, 1000 instances of N = 50", f"{secs:.1f} s", "<= 20 s", secs <= 20)
    results.update(robot_round_ms=ms, assign_n50_seconds=secs, mean_f1_n10=mean10, grid_min_f1=grid_min,
                   worst_limit_ratio=worst, gap_n10_d50=gap50)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
