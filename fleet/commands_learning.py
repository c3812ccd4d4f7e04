"""`fleet assign`, `fleet generate`, `fleet train`, `fleet eval`: the batch side of the project."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import typer

from fleet.errors import FleetError


def register(app: typer.Typer) -> None:
    app.command("assign")(assign)
    app.command("generate")(generate)
    app.command("train")(train)
    app.command("eval")(evaluate)


def assign(
    method: str = typer.Option(..., "--method", "-m", help="dgnn, hungarian, cbaa, dhba, lh, dcapt or random"),
    rounds: int = typer.Option(5, "--rounds", "-L", help="communication rounds L (one-hop, synchronous)"),
    inp: Path = typer.Option(..., "--in", help="instance file (.npz with costs, adjacency)"),
    out: Path = typer.Option(..., "--out", help="where to write assignment [B, N] (and scores for dgnn)"),
    checkpoint: Path | None = typer.Option(None, help="dgnn model file (default: the shipped model)"),
    seed: int = typer.Option(0, help="seed of the random initial choices (lh, dcapt, random)"),
    no_resolve: bool = typer.Option(False, "--no-resolve", help="skip the greedy conflict resolution"),
    as_json: bool = typer.Option(False, "--json", help="print a JSON summary"),
) -> None:
    """Assign goals to robots for every instance of a file, with one method."""
    from fleet.instances import hungarian, load
    from fleet.methods import UnknownMethod, get_method
    from fleet.metrics import gap_percent

    if rounds < 0:
        raise FleetError(f"--rounds must be >= 0, got {rounds}")
    inst = load(inp)
    options = {}
    if method == "dgnn" and checkpoint is not None:
        options["checkpoint"] = checkpoint
    try:
        m = get_method(method, **options)
    except UnknownMethod as exc:
        raise FleetError(str(exc)) from None
    t0 = time.perf_counter()
    result = m.assign(inst, rounds, seed=seed, resolve_conflicts=not no_resolve)
    seconds = time.perf_counter() - t0
    arrays = {"assignment": result.assignment.astype(np.int64),
              "conflicts": result.conflicts.astype(np.int64),
              "rounds_used": result.choice.rounds_used.astype(np.int64),
              "resolution_rounds": result.resolution_rounds.astype(np.int64)}
    if result.choice.scores is not None:
        arrays["scores"] = result.choice.scores.astype(np.float32)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(out, **arrays)
    except OSError as exc:
        raise FleetError(f"cannot write {out}: {exc}") from None
    gap = gap_percent(inst.costs, result.assignment, hungarian(inst.costs))
    summary = {
        "method": method, "rounds": rounds, "instances": inst.batch, "robots": inst.robots,
        "goals": inst.goals, "seconds": round(seconds, 4),
        "conflict_free": float(result.conflict_free.mean()),
        "gap_percent_mean": float(gap.mean()), "out": str(out),
    }
    if as_json:
        typer.echo(json.dumps(summary))
    else:
        typer.echo(f"{method}: {inst.batch} instances of {inst.robots} robots, {seconds:.2f} s; "
                   f"conflict-free {100 * summary['conflict_free']:.1f} %, mean E {summary['gap_percent_mean']:.1f} %"
                   f" -> {out}")


def generate(
    out: Path = typer.Option(..., "--out", help="instance file to write (.npz)"),
    robots: int = typer.Option(10, "--robots", "-n"),
    goals: int | None = typer.Option(None, "--goals", help="default: as many as robots"),
    count: int = typer.Option(1000, "--count", "-b", help="number of instances"),
    cost: str = typer.Option("sqdist", help="sqdist (squared distances) or uniform (the paper's learning sets)"),
    density_min: float = typer.Option(0.2, help="lowest communication density D_com"),
    density_max: float = typer.Option(1.0, help="highest communication density D_com"),
    seed: int = typer.Option(0),
) -> None:
    """Generate problem instances (robots and goals >= 1 m apart, a radio graph of a given density)."""
    from fleet.instances import generate as gen

    inst, comm_range = gen(count, robots, goals, cost=cost, density=(density_min, density_max), seed=seed)
    inst.save(out, comm_range=comm_range)
    d = inst.density()
    typer.echo(f"wrote {count} instances of {robots} robots to {out}; density reached "
               f"{100 * d.min():.0f}-{100 * d.max():.0f} % (mean {100 * d.mean():.0f} %)")


def train(*args, **kwargs):  # replaced below once the training module exists
    raise FleetError("training is not available in this build")


def evaluate(*args, **kwargs):
    raise FleetError("evaluation is not available in this build")
