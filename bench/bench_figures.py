"""Fig. 4 (influence of L) and Fig. 5 (ablations) of the paper, reproduced with `fleet train`/`fleet eval`.

    python bench/bench_figures.py --out runs/figures [--graphs 22000 --epochs 40]

Trains the paper variant for L = 1, 3, 5, 8, 10 and the three ablations (MFLinear, UFLinear,
MFULinear) at N = 10 on the paper's family (uniform costs), then evaluates each on N = 10 across
the density bins, beside the information limit for its L. The defaults are a reduced budget
(5 500 graphs, 20 epochs each) so that all eight trainings fit in well under an hour on 2 cores;
pass the paper's --graphs 22000 --epochs 40 for the full set-up.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np


def fleet(*args: str, threads: int = 1) -> None:
    # One torch/BLAS thread per child unless told otherwise: the figures run beside other work.
    env = os.environ | {k: str(threads) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    subprocess.run([sys.executable, "-m", "fleet.cli", *args], check=True, env=env)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path("runs/figures"))
    ap.add_argument("--graphs", type=int, default=5500)
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--test-graphs", type=int, default=300)
    ap.add_argument("--rounds", default="1,3,5,8,10")
    ap.add_argument("--skip-missing", action="store_true", help="only the models already trained: no training")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of each training and evaluation")
    ap.add_argument("--resume", action="store_true", help="continue a training cut short from its checkpoint")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    budget = ["--graphs", str(args.graphs), "--epochs", str(args.epochs), "--cost", "uniform", "--robots", "10"]
    # Training order: L <= 5, then the ablations (at L = 5), then the deeper stacks (the longest).
    rounds = [int(r) for r in args.rounds.split(",")]
    runs = {f"paper-L{r}": ("paper", r) for r in rounds if r <= 5}
    runs.update({v: (v, 5) for v in ("paper-mflinear", "paper-uflinear", "paper-mfulinear")})
    runs.update({f"paper-L{r}": ("paper", r) for r in rounds if r > 5})
    if args.skip_missing:  # figures from the trainings done so far (a partial full-budget run)
        runs = {name: v for name, v in runs.items() if (args.out / f"{name}.npz").exists()}
    for name, (variant, rounds) in runs.items():
        path = args.out / f"{name}.npz"
        if not path.exists():
            fleet("train", "--variant", variant, "--rounds", str(rounds), "--out", str(path), *budget,
                  "--threads", str(args.threads), *(["--resume"] if args.resume else []), threads=args.threads)
    summary = {}
    for name in runs:
        res = args.out / f"eval-{name}"
        if not (res / "results.json").exists():
            fleet("eval", "--checkpoint", str(args.out / f"{name}.npz"), "--robots", "10", "--graphs",
                  str(args.test_graphs), "--out", str(res), "--json", threads=args.threads)
        cells = json.loads((res / "results.json").read_text())["cells"]
        summary[name] = cells
    print("\nFig. 4: test F1 (%) at N = 10 per density bin, paper variant, for each L: the paper's F1 (s > 0.5) /"
          " decoded F1 (each robot's best goal) [information limit]")
    for name, cells in summary.items():
        if name.startswith("paper-L"):
            line = "  ".join(f"{100 * c['f1']:4.1f}/{100 * c['decoded_f1']:4.1f}[{100 * c['limit_f1']:5.1f}]"
                             for c in cells)
            print(f"  {name:<16} mean {100 * np.mean([c['f1'] for c in cells]):5.1f}   {line}")
    print("\nFig. 5: ablations at N = 10, L = 5 (paper: nonlinear > MFLinear ~ UFLinear > MFULinear)")
    for name in ("paper-L5", "paper-mflinear", "paper-uflinear", "paper-mfulinear"):
        if name in summary:
            cells = summary[name]
            print(f"  {name:<16} mean F1 {100 * np.mean([c['f1'] for c in cells]):5.1f} %   "
                  f"min {100 * np.min([c['f1'] for c in cells]):5.1f} %   "
                  f"decoded F1 {100 * np.mean([c['decoded_f1'] for c in cells]):5.1f} %")
    plot(summary, args.out)


def plot(summary: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for name, cells in summary.items():
        ax = axes[0] if name.startswith("paper-L") else axes[1]
        x = [100 * c["density"] for c in cells]
        ax.plot(x, [100 * c["f1"] for c in cells], marker="o", label=name)
    ref = summary.get("paper-L5")
    if ref:
        axes[1].plot([100 * c["density"] for c in ref], [100 * c["f1"] for c in ref], marker="o", label="paper-L5")
    for ax, title in zip(axes, ("Fig. 4: influence of L (N = 10)", "Fig. 5: ablations (N = 10, L = 5)"), strict=True):
        ax.set_title(title)
        ax.set_xlabel("communication density D_com (%)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("test F1 (%)")
    fig.tight_layout()
    fig.savefig(out / "fig4_fig5.png", dpi=110)
    print(f"\nplots: {out / 'fig4_fig5.png'}")


if __name__ == "__main__":
    main()
