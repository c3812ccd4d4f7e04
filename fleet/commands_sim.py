"""`fleet sim`: the Monte Carlo motion simulation of section V-E (Table II, Fig. 6)."""

from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path

import numpy as np
import typer

from fleet.errors import FleetError

CSV_COLUMNS = ("method", "schedule", "robots", "rounds", "density", "density_measured", "comm_range", "runs",
               "mean", "q1", "median", "q3", "min", "max", "start_conflicts", "met_switches", "improve_switches",
               "unmet_at_end", "arrived", "rounds_used", "converged", "exchanges", "msg_bytes", "refine", "seconds")


def register(app: typer.Typer) -> None:
    app.command("sim")(sim)


def _numbers(text: str, what: str, cast, kind: str) -> tuple:
    try:
        values = tuple(cast(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise FleetError(f"{what} must be a comma-separated list of {kind}, got {text!r}") from None
    if not values:
        raise FleetError(f"{what} is empty")
    return values


def _ints(text: str, what: str) -> tuple[int, ...]:
    return _numbers(text, what, int, "integers")


def _floats(text: str, what: str) -> tuple[float, ...]:
    return _numbers(text, what, float, "numbers")


def sim(
    methods: str | None = typer.Option(None, help="comma list (default: every method available in this tree)"),
    robots: str | None = typer.Option(None, "--robots", "-n", help="team sizes N, comma list (default 5,10,15,20)"),
    rounds: str | None = typer.Option(None, "--rounds", "-L", help="rounds L at the start, comma list (default 1,3,5)"),
    densities: str | None = typer.Option(None, help="target D_com at the start, comma list (default 0.1..1.0)"),
    runs: int | None = typer.Option(None, help="Monte Carlo runs per setting (default 100)"),
    duration: float = typer.Option(10.0, help="T, seconds of motion"),
    dt: float = typer.Option(0.1, help="time step, s (one communication round per step for LH, D-CAPT)"),
    speed: float = typer.Option(2.0, help="robot speed, m/s"),
    seed: int = typer.Option(0, help="seed of the placements and of the methods' random choices"),
    out: Path = typer.Option(Path("sim-out"), "--out", help="directory for sim.csv, runs.npz, report.txt, fig6*.png"),
    as_json: bool = typer.Option(False, "--json", help="print the results as JSON on stdout"),
    quick: bool = typer.Option(False, help="a small grid: N 5,10; L 1,3; 3 densities; 6 runs"),
    workers: int = typer.Option(min(2, os.cpu_count() or 1), help="processes (spawned) to spread the runs over"),
    checkpoint: list[Path] | None = typer.Option(None, help="DGNN-GA model file(s) to use instead of the shipped "
                                                 "ones, one per L (repeat the option)"),
    msg_bytes: str = typer.Option("1400", "--msg-bytes", help="cap on what one robot sends in one exchange, bytes "
                                  "(msgpack of the fields + 100 B envelope); 0 or 'none': unlimited"),
    refine: str = typer.Option("0", "--refine", help="swap rounds of a refinement of the start, as the fleet runs "
                               "it (fleet/refine.py; auto, the fleet's and `fleet assign`'s default: by team "
                               "size); 0: the paper's start, as its Table II and Fig. 6"),
) -> None:
    """Drive the robots for T seconds with each method and score the paths driven (E %, eq. 16)."""
    from fleet import sim as fsim
    from fleet.commands_learning import cli_msg_bytes

    budget = cli_msg_bytes(msg_bytes)
    from fleet.refine import parse_refine_rounds

    try:
        refine = parse_refine_rounds(refine)
    except ValueError as exc:
        raise FleetError(f"--{exc}") from None
    motion = fsim.Motion(duration=duration, dt=dt, speed=speed)
    rounds_list = _ints(rounds, "--rounds") if rounds else (fsim.QUICK_ROUNDS if quick else fsim.DEFAULT_ROUNDS)
    if min(rounds_list) < 0:
        raise FleetError(f"--rounds must be >= 0, got {list(rounds_list)}")
    checkpoints = _checkpoints_by_rounds(checkpoint or [])
    if methods is None:
        chosen, skip, missing = fsim.available_methods(fsim.ALL_METHODS, rounds_list, checkpoints, budget)
    else:
        wanted = [m.strip() for m in methods.split(",") if m.strip()]
        unknown = [m for m in wanted if m not in fsim.ALL_METHODS]
        if unknown or not wanted:
            raise FleetError(f"unknown method(s) {', '.join(unknown) or repr(methods)}; "
                             f"choose from {', '.join(fsim.ALL_METHODS)}")
        chosen, skip, missing = fsim.available_methods(wanted, rounds_list, checkpoints, budget)
        if missing:  # asked for by name: do not quietly leave it out
            raise FleetError("; ".join(f"{k} cannot run: {v}" for k, v in missing.items()))
    grid = fsim.Grid(
        methods=tuple(chosen),
        robots=_ints(robots, "--robots") if robots else (fsim.QUICK_ROBOTS if quick else fsim.DEFAULT_ROBOTS),
        rounds=rounds_list,
        densities=(_floats(densities, "--densities") if densities
                   else (fsim.QUICK_DENSITIES if quick else fsim.DEFAULT_DENSITIES)),
        runs=runs if runs is not None else (fsim.QUICK_RUNS if quick else 100),
        seed=seed, motion=motion, skip=skip, checkpoints=tuple(sorted(checkpoints.items())), msg_bytes=budget,
        refine=refine)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FleetError(f"cannot create {out}: {exc}") from None
    if missing and not as_json:
        for name, reason in missing.items():
            typer.echo(f"skipping {name}: {reason}", err=True)

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    t0 = time.perf_counter()
    with Progress(TextColumn("fleet sim"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=Console(stderr=True)) as bar:
        job = bar.add_task("cells", total=None)

        def report(done: int, total: int) -> None:
            bar.update(job, completed=done, total=total)

        rows = fsim.run_grid(grid, workers=workers, progress=report)
    seconds = time.perf_counter() - t0

    files = write_outputs(out, rows, grid)
    table_text, bound_text = fsim.format_table2(rows), fsim.format_random_bound(rows)
    if as_json:
        typer.echo(json.dumps({
            "methods": list(grid.methods), "unavailable": missing, "robots": list(grid.robots),
            "rounds": list(grid.rounds), "densities": list(grid.densities), "runs": grid.runs, "seed": seed,
            "duration": duration, "dt": dt, "speed": speed, "msg_bytes": budget, "seconds": round(seconds, 2),
            "settings": fsim.summary_rows(rows),
            "table2": {m: {str(n): c for n, c in v.items()} for m, v in fsim.table2(rows).items()},
            "random_bound": {k: {str(n): x for n, x in v.items()} for k, v in fsim.random_bound(rows).items()},
            "files": [str(f) for f in files]}))
        return
    typer.echo(f"{len(rows)} settings x {grid.runs} runs of {', '.join(grid.methods)} in {seconds:.1f} s "
               f"({workers} worker{'s' if workers > 1 else ''})")
    typer.echo(table_text)
    typer.echo(bound_text)
    typer.echo("wrote " + ", ".join(str(f) for f in files))


def _checkpoints_by_rounds(paths: list[Path]) -> dict[int, str]:
    """DGNN-GA model files by the L they were trained for (a model runs only with its own L)."""
    from fleet.modelfile import read_model_file

    found: dict[int, str] = {}
    for path in paths:
        rounds = read_model_file(path).config.rounds
        if rounds in found:
            raise FleetError(f"two --checkpoint files for L = {rounds}: {found[rounds]} and {path}")
        found[rounds] = str(path.resolve())
    return found


def write_outputs(out: Path, rows: list[dict], grid) -> list[Path]:
    from fleet import sim as fsim

    files = []
    csv_path = out / "sim.csv"
    with csv_path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        for row in fsim.summary_rows(rows):
            writer.writerow({k: ("" if row[k] is None else row[k]) for k in CSV_COLUMNS})
    files.append(csv_path)
    runs_path = out / "runs.npz"
    np.savez_compressed(
        runs_path, gap=np.stack([row["gaps"] for row in rows]),
        method=np.array([row["method"] for row in rows]), robots=np.array([row["robots"] for row in rows]),
        rounds=np.array([-1 if row["rounds"] is None else row["rounds"] for row in rows]),
        density=np.array([row["density"] for row in rows]))
    files.append(runs_path)
    report_path = out / "report.txt"
    report_path.write_text(fsim.format_table2(rows) + "\n\n" + fsim.format_random_bound(rows) + "\n")
    files.append(report_path)
    files.extend(plot_fig6(out, rows, grid))
    return files


def plot_fig6(out: Path, rows: list[dict], grid) -> list[Path]:
    """Mean E % against D_com per method: one panel per N, one row of panels per L."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fleet import sim as fsim

    rounds_list = sorted({r["rounds"] for r in rows if r["rounds"] is not None}) or [None]
    robots_list = sorted({r["robots"] for r in rows})
    methods = [m for m in fsim.ALL_METHODS if any(r["method"] == m for r in rows)]
    fig, axes = plt.subplots(len(rounds_list), len(robots_list), squeeze=False, sharex=True,
                             figsize=(3.6 * len(robots_list), 2.9 * len(rounds_list)))
    for i, rounds in enumerate(rounds_list):
        for j, robots in enumerate(robots_list):
            ax = axes[i, j]
            for method in methods:
                # Methods that improve while moving have no L: the same curve in every row.
                cells = sorted((r for r in rows if r["method"] == method and r["robots"] == robots
                                and r["rounds"] in (rounds, None)), key=lambda r: r["density"])
                if not cells:
                    continue
                style = "--" if method in ("random", "hungarian") else "-"
                ax.plot([100 * c["density"] for c in cells], [c["mean"] for c in cells], style, marker="o",
                        markersize=3, label=fsim.LABELS[method])
            ax.set_yscale("symlog", linthresh=10)
            ax.grid(True, alpha=0.3)
            title = f"N = {robots}" + ("" if rounds is None else f", L = {rounds}")
            ax.set_title(title, fontsize=9)
            if i == len(rounds_list) - 1:
                ax.set_xlabel("D_com (%)")
            if j == 0:
                ax.set_ylabel("mean E (%)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"E % of the paths driven ({grid.runs} runs per point, T = {grid.motion.duration:g} s)", fontsize=10)
    fig.tight_layout()
    path = out / "fig6.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path, plot_fig6_exchanges(out, rows, grid)]


def plot_fig6_exchanges(out: Path, rows: list[dict], grid) -> Path:
    """Mean E % against the mean message exchanges used in all (method + resolution), one panel
    per N, one point per setting (L, D_com): methods compared at what they really exchange."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fleet import sim as fsim

    robots_list = sorted({r["robots"] for r in rows})
    methods = [m for m in fsim.ALL_METHODS if any(r["method"] == m for r in rows)]
    fig, axes = plt.subplots(1, len(robots_list), squeeze=False, figsize=(3.8 * len(robots_list), 3.2))
    for j, robots in enumerate(robots_list):
        ax = axes[0, j]
        for method in methods:
            cells = sorted((r for r in rows if r["method"] == method and r["robots"] == robots),
                           key=lambda r: (r["exchanges"], r["mean"]))
            if cells:
                ax.plot([c["exchanges"] for c in cells], [c["mean"] for c in cells], "o", markersize=3,
                        label=fsim.LABELS[method])
        ax.set_xscale("symlog", linthresh=10)
        ax.set_yscale("symlog", linthresh=10)
        ax.grid(True, alpha=0.3)
        ax.set_title(f"N = {robots}", fontsize=9)
        ax.set_xlabel("mean exchanges in all")
        if j == 0:
            ax.set_ylabel("mean E (%)")
    axes[0, 0].legend(fontsize=7)
    budget = "unlimited" if grid.msg_bytes is None else f"{grid.msg_bytes} B a message"
    fig.suptitle(f"E % against the exchanges used (each point one (L, D_com); {budget})", fontsize=10)
    fig.tight_layout()
    path = out / "fig6_exchanges.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
