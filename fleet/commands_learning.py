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
    method: str = typer.Option(..., "--method", "-m", help="dgnn, dhba, cbaa, lh, dcapt, auction, dgnn-auction "
                                                           "(what the fleet can fly), hungarian or random"),
    rounds: int = typer.Option(5, "--rounds", "-L", help="communication rounds L (one-hop, synchronous)"),
    inp: Path = typer.Option(..., "--in", help="instance file (.npz with costs, adjacency)"),
    out: Path = typer.Option(..., "--out", help="where to write assignment [B, N] (and scores for dgnn)"),
    checkpoint: Path | None = typer.Option(None, help="dgnn / dgnn-auction model file (default: the shipped model "
                                                      "of the instances' cost family)"),
    decode: str = typer.Option("match", help="dgnn: each robot's decision after the L rounds: match (--decode-hops "
                                             "more exchanges of kept goals' logits, then the best joint choice of "
                                             "the robots that many hops away) or argmax (the paper's: its highest "
                                             "score)"),
    decode_hops: int = typer.Option(3, "--decode-hops", help="dgnn's match decode: exchanges, hence hops seen "
                                                              "(1-8; from the second on, each relays the rows heard "
                                                              "in the one before)"),
    seed: int = typer.Option(0, help="seed of the random initial choices (lh, dcapt, random); an agents' mission "
                                     "uses fleet.mission.mission_seed(mission id)"),
    no_resolve: bool = typer.Option(False, "--no-resolve", help="skip the greedy conflict resolution"),
    refine: str = typer.Option("auto", "--refine", help="after the resolution: settle what it left between robots "
                               "that do not hear each other, then this many rounds of goal swaps in groups "
                               "and pairs of neighbours (fleet/refine.py; the fleet's `refine`); auto: 8 up "
                               "to 48 robots, one per 6 robots beyond; 0: off"),
    exchanges_max: int | None = typer.Option(None, "--exchanges-max",
                                             help="cap on message exchanges of the method and the resolution "
                                                  "(the refinement comes after)"),
    msg_bytes: str = typer.Option("1400", "--msg-bytes", help="cap on what one robot sends in one exchange, bytes "
                                  "(msgpack of the fields + 100 B envelope); 0 or 'none': unlimited"),
    as_json: bool = typer.Option(False, "--json", help="print a JSON summary"),
) -> None:
    """Assign goals to robots for every instance of a file, with one method."""
    from fleet.instances import hungarian, load
    from fleet.methods import UnknownMethod, get_method
    from fleet.metrics import gap_percent

    if rounds < 0:
        raise FleetError(f"--rounds must be >= 0, got {rounds}")
    if exchanges_max is not None and exchanges_max < 0:
        raise FleetError(f"--exchanges-max must be >= 0, got {exchanges_max}")
    budget = cli_msg_bytes(msg_bytes)
    from fleet.refine import parse_refine_rounds, swap_rounds

    try:
        refine = parse_refine_rounds(refine)
    except ValueError as exc:
        raise FleetError(f"--{exc}") from None
    inst = load(inp)
    options = {}
    if method in ("dgnn", "dgnn-auction") and checkpoint is not None:
        options["checkpoint"] = checkpoint
    from fleet.methods.dgnn_robot import DECODES

    if decode not in DECODES:
        raise FleetError(f"--decode must be one of {', '.join(DECODES)}, got {decode!r}")
    from fleet.methods.dgnn_robot import DEFAULT_DECODE_HOPS, MAX_DECODE_HOPS

    if not 1 <= decode_hops <= MAX_DECODE_HOPS:
        raise FleetError(f"--decode-hops must be from 1 to {MAX_DECODE_HOPS}, got {decode_hops}")
    if method == "dgnn":
        options["decode"], options["decode_hops"] = decode, decode_hops
    elif decode != "match" or decode_hops != DEFAULT_DECODE_HOPS:
        raise FleetError(f"--decode and --decode-hops are options of dgnn, not of {method}")
    try:
        m = get_method(method, msg_bytes=budget, **options)
    except UnknownMethod as exc:
        raise FleetError(str(exc)) from None
    t0 = time.perf_counter()
    try:
        result = m.assign(inst, rounds, seed=seed, resolve_conflicts=not no_resolve, exchanges_max=exchanges_max,
                          refine_rounds=refine, msg_bytes=budget)
    except ValueError as exc:
        if "msg_bytes" not in str(exc):
            raise
        raise FleetError(f"--msg-bytes {msg_bytes}: {exc}") from None
    seconds = time.perf_counter() - t0
    arrays = {"assignment": result.assignment.astype(np.int64),
              "conflicts": result.conflicts.astype(np.int64),
              "choice": result.choice.assignment.astype(np.int64),  # each robot's own before the resolution
              "rounds_used": result.choice.rounds_used.astype(np.int64),
              "resolution_rounds": result.resolution_rounds.astype(np.int64),
              "exchanges": result.exchanges.astype(np.int64)}
    if result.refine_exchanges is not None:
        arrays["refine_exchanges"] = result.refine_exchanges.astype(np.int64)
    if result.choice.scores is not None:
        arrays["scores"] = result.choice.scores.astype(np.float32)
    if out.suffix != ".npz":  # numpy would add it; the path printed must be the one written
        out = out.with_name(out.name + ".npz")
    if not out.parent.is_dir():
        raise FleetError(f"cannot write {out}: no folder {out.parent} (create it first)")
    try:
        np.savez_compressed(out, **arrays)
    except OSError as exc:
        raise FleetError(f"cannot write {out}: {exc.strerror or exc}") from None
    gap = gap_percent(inst.costs, result.assignment, hungarian(inst.costs))
    summary = {
        "method": method, "rounds": rounds, "instances": inst.batch, "robots": inst.robots,
        "goals": inst.goals, "msg_bytes": budget, "refine": refine if not no_resolve else 0,
        "swap_rounds": swap_rounds(refine, inst.robots) if not no_resolve else 0,
        "seconds": round(seconds, 4),
        "conflict_free": float(result.conflict_free.mean()),
        "gap_percent_mean": float(gap.mean()), "exchanges_mean": float(result.exchanges.mean()),
        "exchanges_max": int(result.exchanges.max()), "out": str(out),
        "holding": [np.flatnonzero(a < 0).tolist() for a in result.assignment],  # robots with no goal: they hold
    }
    if as_json:
        typer.echo(json.dumps(summary))
    else:
        typer.echo(f"{method}: {inst.batch} instances of {inst.robots} robots, {seconds:.2f} s; "
                   f"conflict-free {100 * summary['conflict_free']:.1f} %, mean E {summary['gap_percent_mean']:.1f} %"
                   f" -> {out}")
        holding = summary["holding"]
        if any(holding):
            shown = "; ".join(f"instance {b}: {', '.join(map(str, h)) or 'none'}" for b, h in enumerate(holding[:5]))
            typer.echo(f"robots that hold (no goal; {inst.goals} goals for {inst.robots} robots): {shown}"
                       + (f"; ... ({inst.batch - 5} more instances)" if inst.batch > 5 else ""))


def dgnn_message_bytes(path: Path | None, robots: int) -> int:
    """Bytes of a DGNN-GA robot's message (msgpack + envelope, as the wire counts it) with this
    model at N = M = `robots`: its kept goals x width, the same every exchange."""
    from fleet.instances import generate as gen
    from fleet.methods._common import message_bytes
    from fleet.methods.dgnn_robot import DGNNRobot
    from fleet.methods.per_robot import contexts
    from fleet.robot import Weights

    weights = Weights.load(path)
    inst, _ = gen(1, max(robots, 2), density=1.0, seed=0)
    ctx = contexts(inst.adjacency[0], inst.goals, weights.config.rounds)[0]
    return message_bytes(DGNNRobot(ctx, inst.costs[0, 0], weights).outgoing())


def cli_msg_bytes(text: str) -> int | None:
    """--msg-bytes as the commands take it (a clear error, never a traceback)."""
    from fleet.methods._common import parse_msg_bytes

    try:
        return parse_msg_bytes(text)
    except ValueError as exc:
        raise FleetError(str(exc)) from None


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


def train(
    out: Path = typer.Option(..., "--out", help="model file to write (.npz); beside it .metrics.jsonl and .ckpt"),
    variant: str = typer.Option("fleet", help="paper, paper-mflinear, paper-uflinear, paper-mfulinear or fleet"),
    config: Path | None = typer.Option(None, help="model configuration file (JSON, configs/model/); "
                                                  "overrides --variant"),
    robots: str = typer.Option("10", help="team size(s) to train on, e.g. 10 or 5,10,20"),
    rounds: int = typer.Option(5, "--rounds", "-L", help="communication rounds L"),
    graphs: int = typer.Option(22000, help="training graphs (split evenly over the team sizes)"),
    epochs: int = typer.Option(40),
    batch: int = typer.Option(200),
    seed: int = typer.Option(1215),
    cost: str = typer.Option("uniform", help="uniform (the paper's learning sets) or sqdist (squared distances)"),
    density_min: float = typer.Option(0.2),
    density_max: float = typer.Option(1.0),
    lr: float = typer.Option(2e-3, help="Adam learning rate (cosine decay to 5 %)"),
    alpha: float = typer.Option(0.9, help="positive weight of the balanced cross-entropy (eq. 13)"),
    beta: float = typer.Option(0.8, help="weight of the edge loss against the matching loss (eq. 15)"),
    matching: str = typer.Option("rms", help="matching loss: paper (eq. 14 as printed), rms or none"),
    row_ce: float = typer.Option(0.0, help="weight of a row-wise softmax cross-entropy (0: the paper)"),
    labels: str = typer.Option("hungarian", help="hungarian (the paper) or local: imitate the L-hop optimum, "
                                                 "what a robot can know after L rounds"),
    val_graphs: int = typer.Option(500, help="validation graphs per team size (another seed)"),
    init: Path | None = typer.Option(None, help="warm start from this model file (matching shapes; a model for "
                                                "more rounds gives its first layers)"),
    features: int | None = typer.Option(None, help="feature size F (default: the variant's)"),
    edges: int | None = typer.Option(None, help="goals kept per robot K (default: the variant's)"),
    hidden: int | None = typer.Option(None, help="hidden width of every phi (default: the variant's; 0: F); "
                                                 "costs compute on each robot, not message bytes"),
    threads: int = typer.Option(2, help="CPU threads for torch"),
    resume: bool = typer.Option(False, help="continue from the checkpoint beside --out"),
    as_json: bool = typer.Option(False, "--json", help="print the final metrics as JSON"),
) -> None:
    """Train DGNN-GA by imitating the Hungarian assignment (the paper's set-up as defaults)."""
    import dataclasses

    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from fleet.modelconfig import VARIANTS, ModelConfig
    from fleet.trainconfig import TrainConfig, parse_sizes

    if config is not None:
        try:
            model_cfg = ModelConfig.from_file(config)
        except (OSError, ValueError, TypeError) as exc:
            raise FleetError(f"cannot read model configuration {config}: {exc}") from None
    elif variant in VARIANTS:
        model_cfg = VARIANTS[variant]
    else:
        raise FleetError(f"unknown variant {variant!r}; choose one of {', '.join(VARIANTS)}")
    overrides = {"rounds": rounds}
    if features is not None:
        overrides["features"] = features
    if edges is not None:
        overrides["edges_per_robot"] = edges
    if hidden is not None:
        overrides["hidden"] = hidden
    try:
        model_cfg = dataclasses.replace(model_cfg, **overrides)
    except ValueError as exc:
        raise FleetError(str(exc)) from None
    if cost not in ("uniform", "sqdist"):
        raise FleetError(f"--cost must be uniform or sqdist, got {cost!r}")
    cfg = TrainConfig(robots=parse_sizes(robots), graphs=graphs, epochs=epochs, batch=batch, seed=seed, lr=lr,
                      density=(density_min, density_max), cost=cost, alpha=alpha, beta=beta, matching=matching,
                      row_ce=row_ce, labels=labels, val_graphs=val_graphs, threads=threads,
                      init=None if init is None else str(init))
    from fleet.train import train as run_training  # torch: only once the options are known to be good

    with Progress(TextColumn("[bold]training"), BarColumn(), TextColumn("{task.completed}/{task.total} steps"),
                  TextColumn("epoch {task.fields[epoch]}"), TimeRemainingColumn(), transient=as_json) as bar:
        task = bar.add_task("train", total=None, epoch=0)

        def progress(done: int, total: int, info: dict) -> None:
            bar.update(task, completed=done, total=total, epoch=info["epoch"])

        import platform
        import sys

        note = {"command": "fleet " + " ".join(sys.argv[1:]), "machine": f"{platform.processor() or platform.machine()}"
                f", {threads} torch thread(s)", "torch": __import__("torch").__version__}
        meta = run_training(model_cfg, cfg, out, resume=resume, progress=progress, note=note)
    if as_json:
        typer.echo(json.dumps(meta))
    else:
        final = meta["final"]
        vals = ", ".join(f"{k}={v}" for k, v in final.items() if k.startswith("val_"))
        typer.echo(f"trained {meta['epochs_done']} epochs in {meta['train_seconds']:.0f} s; {vals} -> {out}")


def evaluate(
    checkpoint: list[Path] = typer.Option(None, "--checkpoint", "-c",
                                          help="model file(s) to evaluate (repeatable; default: shipped)"),
    robots: str = typer.Option("5,10,15,20,50", help="test team sizes"),
    graphs: int = typer.Option(1000, help="graphs per (N, density bin) test set"),
    cost: str = typer.Option("uniform", help="uniform (the paper's test sets) or sqdist"),
    bins: str = typer.Option("paper", help="'paper' (15-99 % in 10 % bins) or edges like 0.15,0.25,0.55,0.99"),
    seed: int = typer.Option(2024, help="seed of the test sets"),
    limit: bool = typer.Option(True, help="also compute the information limit (exact assignment within L hops)"),
    out: Path | None = typer.Option(None, "--out", help="folder for the PNG plot and results.json"),
    msg_bytes: str = typer.Option("1400", "--msg-bytes", help="cap on what one robot sends in one exchange, bytes; "
                                  "a model whose message does not fit is refused; 0 or 'none': unlimited"),
    refine: str = typer.Option("auto", "--refine", help="also E % after the refinement that follows the "
                               "resolution in the fleet (this many swap rounds, fleet/refine.py; auto: by team "
                               "size, as the fleet); 0: not measured"),
    as_json: bool = typer.Option(False, "--json", help="print the cells as JSON"),
) -> None:
    """Evaluate DGNN-GA models as the paper does: F1 per team size and density, E %, conflict-free share.
    E % is after the resolution: X is the mean message exchanges in all (L + resolution rounds); refined
    E % and X add the refinement the fleet runs after it."""
    from rich.console import Console
    from rich.table import Table

    from fleet.modelfile import read_model_file
    from fleet.trainconfig import parse_sizes

    sizes = parse_sizes(robots)
    bin_list = None  # "paper": fleet.evaluate's DEFAULT_BINS, once it is imported
    if bins != "paper":
        try:
            edges = [float(v) for v in bins.split(",")]
        except ValueError:
            raise FleetError(f"--bins takes 'paper' or increasing edges like 0.15,0.5,0.99; got {bins!r}") from None
        if len(edges) < 2 or sorted(edges) != edges or edges[0] < 0 or edges[-1] > 1:
            raise FleetError(f"--bins edges must increase within [0, 1]; got {bins!r}")
        bin_list = tuple(zip(edges[:-1], edges[1:], strict=True))
    if cost not in ("uniform", "sqdist"):
        raise FleetError(f"--cost must be uniform or sqdist, got {cost!r}")
    budget = cli_msg_bytes(msg_bytes)
    from fleet.refine import parse_refine_rounds

    try:
        refine = parse_refine_rounds(refine)
    except ValueError as exc:
        raise FleetError(f"--{exc}") from None
    models = {p.stem: p for p in checkpoint} if checkpoint else {"default": None}
    sent = {}
    for name, p in models.items():
        if p is not None:
            read_model_file(p)  # a clear error before minutes of test-set generation
        sent[name] = dgnn_message_bytes(p, max(sizes))
        if budget is not None and sent[name] > budget:
            raise FleetError(f"model {name} sends {sent[name]} B a message at N = {max(sizes)}, "
                             f"over --msg-bytes {budget}")
    from fleet.evaluate import DEFAULT_BINS, PAPER_TABLE1_NT10, evaluate_models, make_test_sets, plot_cells, summarize

    sets = make_test_sets(sizes, DEFAULT_BINS if bin_list is None else bin_list, graphs, cost, seed)
    err = Console(stderr=True)
    with err.status("evaluating") as status:
        cells = evaluate_models(models, sets, with_limit=limit, progress=lambda s: status.update(s),
                                refine_rounds=refine, msg_bytes=budget)
    summary = summarize(cells)
    # Bytes of one robot's message per model (at the largest N), beside the budget it was held to.
    budgets = {"msg_bytes": budget, "message_bytes": sent}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps({"cells": [c.to_dict() for c in cells], "summary": summary}
                                                     | budgets, indent=1))
        plot_cells(cells, out / f"f1_{cost}.png", f"DGNN-GA test F1 ({cost} costs)")
    if as_json:
        typer.echo(json.dumps({"cells": [c.to_dict() for c in cells], "summary": summary} | budgets))
        return
    console = Console()
    for model, per in summary.items():
        table = Table(title=f"{model}: {cost} costs, {graphs} graphs per cell")
        for col in ("N", "density %", "F1 %", "limit F1 %", "decoded F1 %", "E %", "X", "refined E %", "refined X",
                    "limit E %", "limit X", "conflict-free %"):
            table.add_column(col, justify="right")
        for c in (c for c in cells if c.model == model):
            table.add_row(str(c.robots), f"{100 * c.density:.0f}", f"{100 * c.f1:.1f}",
                          "-" if c.limit_f1 is None else f"{100 * c.limit_f1:.1f}", f"{100 * c.decoded_f1:.1f}",
                          f"{c.gap_percent:.1f}", "-" if c.exchanges is None else f"{c.exchanges:.1f}",
                          "-" if c.refined_gap_percent is None else f"{c.refined_gap_percent:.1f}",
                          "-" if c.refined_exchanges is None else f"{c.refined_exchanges:.1f}",
                          "-" if c.limit_gap_percent is None else f"{c.limit_gap_percent:.1f}",
                          "-" if c.limit_exchanges is None else f"{c.limit_exchanges:.1f}",
                          f"{100 * c.conflict_free:.0f}")
        console.print(table)
        t1 = Table(title=f"{model}: Table I (min F1 over densities) beside the paper's N_T = 10 column")
        for col in ("N_E", "min F1 %", "mean F1 %", "paper min F1 %", "mean limit F1 %"):
            t1.add_column(col, justify="right")
        for n, v in per.items():
            paper = PAPER_TABLE1_NT10.get(n)
            t1.add_row(str(n), f"{100 * v['min_f1']:.1f}", f"{100 * v['mean_f1']:.1f}",
                       "-" if paper is None else f"{paper:.1f}",
                       "-" if v["mean_limit_f1"] is None else f"{100 * v['mean_limit_f1']:.1f}")
        console.print(t1)
