"""The paper's evaluation (Fig. 3, Table I, Fig. 4, Fig. 5) and the information limit beside it.

Test sets: for each team size N and each communication-density bin, `graphs` instances. For each
model and cell: the paper's binary F1 on assignment edges (s_ij > 0.5 against the Hungarian
labels), the accuracy of each robot's decoded goal, the optimality gap E % after the decentralized
conflict resolution (conflicts left are completed on the way, see fleet.metrics), and the fraction
of conflict-free results. Beside them, the information limit: each robot solves the exact
assignment over the robots within L hops (all it can know after L rounds) and keeps its own goal.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from fleet.instances import Instances, generate, hops, hungarian, one_hot
from fleet.lsap import linear_sum_assignment
from fleet.metrics import f1_score, gap_percent
from fleet.resolve import resolve

DEFAULT_BINS = ((0.15, 0.25), (0.25, 0.35), (0.35, 0.45), (0.45, 0.55), (0.55, 0.65), (0.65, 0.75),
                (0.75, 0.85), (0.85, 0.99))
DEFAULT_SIZES = (5, 10, 15, 20, 50)

# The paper's Table I, column N_T = 10 (minimum test F1 in % over densities, L = 5).
PAPER_TABLE1_NT10 = {5: 70.47, 10: 76.68, 15: 73.26, 20: 73.38, 50: 71.57}
PAPER_TABLE1 = {  # N_E -> {N_T: F1 %}
    5: {5: 79.03, 6: 77.51, 7: 76.31, 8: 72.29, 9: 66.09, 10: 70.47},
    10: {5: 71.04, 6: 73.35, 7: 74.85, 8: 76.78, 9: 75.70, 10: 76.68},
    15: {5: 67.78, 6: 69.96, 7: 70.56, 8: 72.78, 9: 72.05, 10: 73.26},
    20: {5: 68.08, 6: 69.43, 7: 69.58, 8: 72.33, 9: 71.79, 10: 73.38},
    50: {5: 66.21, 6: 68.27, 7: 67.85, 8: 69.67, 9: 69.87, 10: 71.57},
}


@dataclasses.dataclass
class TestSet:
    robots: int
    density_bin: tuple[float, float]
    inst: Instances
    optimal: np.ndarray  # [B, N]

    @property
    def label(self) -> np.ndarray:
        return one_hot(self.optimal, self.inst.goals)


def make_test_sets(sizes: Sequence[int], bins: Sequence[tuple[float, float]], graphs: int, cost: str,
                   seed: int = 2024) -> list[TestSet]:
    sets = []
    for n in sizes:
        for bi, (lo, hi) in enumerate(bins):
            inst, _ = generate(graphs, n, cost=cost, density=(lo, hi), seed=seed + 1000 * n + bi)
            sets.append(TestSet(n, (lo, hi), inst, hungarian(inst.costs)))
    return sets


def information_limit(inst: Instances, rounds: int) -> np.ndarray:
    """Each robot's goal when it solves the exact assignment over the robots within `rounds` hops
    (-1: it holds, when they outnumber the goals: the rectangular optimum).

    Robots with the same set of robots within reach solve the same problem: it is solved once.
    """
    b, n, m = inst.costs.shape
    h = hops(inst.adjacency)
    near = (h <= rounds) & (h < n)  # hops() marks unreachable robots with N
    out = np.empty((b, n), dtype=np.int64)
    for bi in range(b):
        sets, first = np.unique(near[bi], axis=0, return_inverse=True)
        for si in range(sets.shape[0]):
            members = np.flatnonzero(sets[si])
            rows, cols = linear_sum_assignment(inst.costs[bi, members])
            goal_of = dict(zip(members[rows].tolist(), cols.tolist(), strict=True))
            for i in np.flatnonzero(first.reshape(-1) == si):
                out[bi, i] = goal_of.get(int(i), -1)
    return out


@dataclasses.dataclass
class Cell:
    model: str
    robots: int
    density: float  # mean density reached in the set
    density_bin: tuple[float, float]
    f1: float  # the paper's metric, s_ij > 0.5
    decoded_f1: float  # F1 of the decoded goals (one per robot) before resolution
    gap_percent: float  # mean E % after decentralized resolution (+ completion on the way)
    conflict_free: float
    limit_f1: float | None = None
    limit_gap_percent: float | None = None
    # Mean message exchanges in all: the L rounds plus the resolution's (E % is at these, not at L).
    exchanges: float | None = None
    limit_exchanges: float | None = None
    # E % and exchanges in all when the refinement (fleet.refine) follows the resolution, as the fleet runs it.
    refined_gap_percent: float | None = None
    refined_exchanges: float | None = None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def resolve_holds(choice: np.ndarray, costs: np.ndarray, adjacency: np.ndarray, refine_rounds: int | str = 0,
                  msg_bytes: int | None = None):
    """The shared resolution as `Method.assign` runs it: with M < N goals the robots see the hold
    columns (a robot that holds, -1, claims one), and who ends on one holds (-1). `refine_rounds`
    not 0: the refinement follows (fleet.refine); its exchanges are added to `rounds`."""
    from fleet.methods.per_robot import pad_holds, unpad
    from fleet.resolve import count_conflicts

    b, n, m = costs.shape
    padded = costs if m >= n else pad_holds(costs, n)
    if m < n:
        # The k-th robot that holds claims hold column k (they are all alike; more holders than holds share).
        rank = np.cumsum(choice < 0, axis=1) - 1
        choice = np.where(choice < 0, m + rank % (n - m), choice)
    res = resolve(choice, padded, adjacency)
    if refine_rounds != 0:
        from fleet.refine import refine

        res.assignment, extra = refine(res.assignment, padded, adjacency, refine_rounds, msg_bytes)
        res.rounds = res.rounds + extra
    res.assignment = unpad(res.assignment, m)
    res.conflicts = count_conflicts(res.assignment)  # robots that hold share no goal
    return res


def evaluate_choices(name: str, ts: TestSet, choice: np.ndarray, scores: np.ndarray | None,
                     limit: np.ndarray | None, rounds: int | None = None, refine_rounds: int | str = 0,
                     msg_bytes: int | None = None) -> Cell:
    inst = ts.inst
    label = ts.label
    decoded = one_hot(choice, inst.goals)
    res = resolve_holds(choice, inst.costs, inst.adjacency)
    cell = Cell(name, ts.robots, float(inst.density().mean()), ts.density_bin,
                f1_score(scores > 0.5, label) if scores is not None else f1_score(decoded, label),
                f1_score(decoded, label), float(gap_percent(inst.costs, res.assignment, ts.optimal).mean()),
                float((res.conflicts == 0).mean()))
    if rounds is not None:
        cell.exchanges = float(rounds + res.rounds.mean())
    if refine_rounds != 0:
        refined = resolve_holds(choice, inst.costs, inst.adjacency, refine_rounds, msg_bytes)
        cell.refined_gap_percent = float(gap_percent(inst.costs, refined.assignment, ts.optimal).mean())
        if rounds is not None:
            cell.refined_exchanges = float(rounds + refined.rounds.mean())
    if limit is not None:
        cell.limit_f1 = f1_score(one_hot(limit, inst.goals), label)
        lres = resolve_holds(limit, inst.costs, inst.adjacency)
        cell.limit_gap_percent = float(gap_percent(inst.costs, lres.assignment, ts.optimal).mean())
        if rounds is not None:
            cell.limit_exchanges = float(rounds + lres.rounds.mean())
    return cell


def evaluate_models(models: dict[str, Path | None], sets: Sequence[TestSet], with_limit: bool = True,
                    progress: Callable[[str], None] | None = None, refine_rounds: int | str = 0,
                    msg_bytes: int | None = None) -> list[Cell]:
    """Evaluate each named model file (None: the shipped default) on every test set."""
    from fleet.methods.dgnn import DGNNMethod

    cells = []
    limits: dict[tuple[int, int], np.ndarray] = {}
    for name, path in models.items():
        method = DGNNMethod(path)
        for si, ts in enumerate(sets):
            if progress:
                progress(f"{name}: N={ts.robots} D={ts.density_bin[0]:.2f}-{ts.density_bin[1]:.2f}")
            rounds = method.model_rounds()
            choice = method.choose(ts.inst, rounds, np.random.default_rng(0))
            limit = None
            if with_limit:
                if (si, rounds) not in limits:
                    limits[(si, rounds)] = information_limit(ts.inst, rounds)
                limit = limits[(si, rounds)]
            cells.append(evaluate_choices(name, ts, choice.assignment, choice.scores, limit, rounds,
                                          refine_rounds, msg_bytes))
    return cells


def summarize(cells: Sequence[Cell]) -> dict:
    """Per model and N: mean and min F1 over density bins (Fig. 3 and Table I)."""
    out: dict = {}
    for c in cells:
        d = out.setdefault(c.model, {}).setdefault(c.robots, {"f1": [], "limit_f1": [], "gap": []})
        d["f1"].append(c.f1)
        d["gap"].append(c.gap_percent)
        if c.limit_f1 is not None:
            d["limit_f1"].append(c.limit_f1)
    return {m: {n: {"mean_f1": float(np.mean(v["f1"])), "min_f1": float(np.min(v["f1"])),
                    "mean_gap_percent": float(np.mean(v["gap"])),
                    "mean_limit_f1": float(np.mean(v["limit_f1"])) if v["limit_f1"] else None}
                for n, v in per.items()} for m, per in out.items()}


def plot_cells(cells: Sequence[Cell], path: Path, title: str) -> None:
    """F1 against density, one line per (model, N), the information limit dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = sorted({c.model for c in cells})
    sizes = sorted({c.robots for c in cells})
    fig, axes = plt.subplots(1, len(models), figsize=(5 * len(models), 4), squeeze=False, sharey=True)
    for ax, model in zip(axes[0], models, strict=True):
        for n in sizes:
            cs = sorted((c for c in cells if c.model == model and c.robots == n), key=lambda c: c.density)
            if not cs:
                continue
            line, = ax.plot([100 * c.density for c in cs], [100 * c.f1 for c in cs], marker="o", label=f"N={n}")
            if cs[0].limit_f1 is not None:
                ax.plot([100 * c.density for c in cs], [100 * c.limit_f1 for c in cs], ls="--",
                        color=line.get_color(), alpha=0.6)
        ax.set_title(model)
        ax.set_xlabel("communication density D_com (%)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("test F1 (%)  (dashed: information limit)")
    axes[0][-1].legend(loc="lower right", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
