"""`fleet goals send`, `fleet status`, `fleet land|hold|rtl`: the ground station's command line."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import typer

from fleet.errors import FleetError

goals_app = typer.Typer(help="Goal sets: validate and send them to the fleet.", no_args_is_help=True)
DEFAULT_CONFIG = Path("configs/fleet.yaml")
CONFIG_HELP = "the fleet config (YAML or JSON)"


def register(app: typer.Typer) -> None:
    app.add_typer(goals_app, name="goals")
    app.command("status")(status)
    for name in ("land", "hold", "rtl"):
        app.command(name, help=f"Tell robots to {name} (passed to their autopilots).")(_command(name))


def _load(config: Path):
    from agent import config as fleet_config

    return fleet_config.load(config)


@goals_app.command("send")
def send(
    file: Path = typer.Argument(..., help="goals: YAML, JSON or CSV with id, x, y[, z] in the fleet frame"),
    config: Path = typer.Option(DEFAULT_CONFIG, "--config", "-c", help=CONFIG_HELP),
    timeout: float | None = typer.Option(None, help="s to wait for every decision (default from the config)"),
    ready_timeout: float = typer.Option(5.0, help="s to wait for the fleet's agents to be ready"),
    dry_run: bool = typer.Option(False, "--dry-run", help="validate the file and stop"),
    as_json: bool = typer.Option(False, "--json", help="print the result as JSON"),
    follow: float = typer.Option(0.0, "--follow", help="s to watch conflicts left at decision time being settled "
                                                      "in flight (the robots settle them when they meet)"),
) -> None:
    """Send a goal set under a new mission id and print the fleet's assignment."""
    from groundstation.goals import load_goals
    from groundstation.station import GroundStation, check_enough_goals

    cfg = _load(config)
    ids, pos = load_goals(file, (cfg.geofence_min, cfg.geofence_max))
    if dry_run:
        check_enough_goals(len(ids), len(cfg.robots))
        typer.echo(f"{file}: {len(ids)} valid goals")
        return
    if not math.isfinite(follow) or follow < 0:
        raise FleetError(f"--follow must be a number of seconds >= 0, got {follow}")
    with GroundStation(cfg, watch_state=True) as gs:
        ready = gs.wait_ready(timeout=ready_timeout) & set(cfg.robot_ids)
        if not ready:
            raise FleetError(f"no agent of fleet {cfg.fleet!r} is running (waited {ready_timeout} s)")
        check_enough_goals(len(ids), len(ready))
        goals = gs.publish_goals(ids, pos)
        if timeout is None:
            timeout = cfg.barrier_timeout + (10 + 2 * len(ready)) * cfg.round_timeout + 2.0
        result = gs.collect(goals, ready, timeout)
        result = gs.follow_conflicts(result, goals, follow)
    for rid in cfg.robot_ids:
        if rid not in ready:
            result["missing"].setdefault(rid, "not running")
    if as_json:
        typer.echo(json.dumps(result))
        return
    _print_result(result)


def _print_result(result: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"mission {result['mission']}: {result['decided']}/{result['robots']} robots decided")
    for col in ("robot", "goal", "cost", "DGNN choice", "position", "ms", "timeouts"):
        table.add_column(col)
    for r in result["assignment"]:
        if "missing" in r:
            table.add_row(r["robot"], f"[red]{r['missing']}[/red]", "", "", "", "", "")
            continue
        pos = "" if r.get("position") is None else ", ".join(f"{v:.1f}" for v in r["position"])
        table.add_row(r["robot"], str(r["goal"]), "" if r["cost"] is None else f"{r['cost']:.2f}",
                      str(r.get("dgnn_choice") or ""), pos, "" if r.get("ms") is None else f"{r['ms']:.1f}",
                      str(r.get("timeouts") or 0))
    console = Console()
    console.print(table)
    gap = result.get("gap_percent")
    console.print(f"total cost {result['total_cost']:.2f}; optimum {result.get('optimal_cost', float('nan')):.2f}; "
                  f"gap {'n/a' if gap is None else f'{gap:.2f} %'}; "
                  f"assignment {result.get('assignment_ms', float('nan')):.1f} ms")
    if result["conflicts"]:
        console.print("[yellow]conflicts left at decision time:[/yellow] " + "; ".join(
            f"{g}: {', '.join(rs)}" for g, rs in result["conflicts"].items()))
        moved = result.get("settled_in_flight") or {}
        if moved:
            console.print("settled in flight: " + ", ".join(f"{r} {m['from']} -> {m['to'] or 'none'}"
                                                            for r, m in moved.items()))
        if result.get("conflicts_now"):
            console.print("[yellow]still shared:[/yellow] " + "; ".join(
                f"{g}: {', '.join(rs)}" for g, rs in result["conflicts_now"].items())
                + " (the robots settle them when they come in range; `fleet status` shows their goals)")
    if result["missing"]:
        console.print("[red]missing:[/red] " + ", ".join(f"{r} ({why})" for r, why in result["missing"].items()))


def _status_rows(cfg, gs) -> list[dict]:
    now = time.time()
    rows = []
    for rid in cfg.robot_ids:
        st = gs.states.get(rid)
        row = {"robot": rid, "alive": rid in gs.ready}
        if st is not None:
            t = st.info.get("timings", {}) if isinstance(st.info, dict) else {}
            counters = st.info.get("counters", {}) if isinstance(st.info, dict) else {}
            row.update({"status": st.status, "position": st.position, "mission": st.mission, "goal": st.goal_id,
                        "age_s": round(now - gs.state_seen.get(rid, now), 2),
                        "last_assignment_ms": t.get("total_ms"), "rounds_ms": t.get("rounds_ms"),
                        "invalid": counters.get("invalid"), "timeouts": counters.get("timeouts"),
                        "error": st.info.get("error") if isinstance(st.info, dict) else None})
        rows.append(row)
    return rows


def _status_table(rows: list[dict]):
    from rich.table import Table

    table = Table(title="fleet status", caption="\n".join(f"{r['robot']}: {r['error']}" for r in rows
                                                         if r.get("error")) or None)
    for col in ("robot", "alive", "status", "position", "goal", "mission", "last ms", "round ms (max)", "invalid"):
        table.add_column(col)
    for r in rows:
        pos = r.get("position")
        rounds = r.get("rounds_ms") or []
        st = r.get("status", "-")
        st = f"[red]{st}[/red]" if r.get("error") else st
        table.add_row(r["robot"], "yes" if r["alive"] else "[red]no[/red]", st,
                      "-" if pos is None else ", ".join(f"{v:.1f}" for v in pos), str(r.get("goal") or "-"),
                      str(r.get("mission") or "-"),
                      "-" if r.get("last_assignment_ms") is None else f"{r['last_assignment_ms']:.1f}",
                      f"{max(rounds):.1f}" if rounds else "-", str(r.get("invalid", "-")))
    return table


def status(
    config: Path = typer.Option(DEFAULT_CONFIG, "--config", "-c", help=CONFIG_HELP),
    listen_for: float = typer.Option(1.0, "--for", help="s to listen for state messages"),
    watch: bool = typer.Option(False, "--watch", "-w", help="keep the table live until Ctrl-C"),
    as_json: bool = typer.Option(False, "--json", help="print the states as JSON"),
) -> None:
    """A table of the fleet's agents: alive, position, state, goal, last round timings."""
    from groundstation.station import GroundStation

    cfg = _load(config)
    with GroundStation(cfg, watch_state=True) as gs:
        if not watch:
            time.sleep(listen_for)
            rows = _status_rows(cfg, gs)
            if as_json:
                typer.echo(json.dumps(rows))
            else:
                from rich.console import Console

                Console().print(_status_table(rows))
            return
        from rich.live import Live

        try:
            with Live(_status_table(_status_rows(cfg, gs)), refresh_per_second=4) as live:
                while True:
                    time.sleep(0.25)
                    live.update(_status_table(_status_rows(cfg, gs)))
        except KeyboardInterrupt:
            pass


def _command(name: str):
    def command(
        robot: list[str] = typer.Option([], "--robot", "-r", help="robot id (repeatable)"),
        all_robots: bool = typer.Option(False, "--all", help="every robot of the fleet"),
        config: Path = typer.Option(DEFAULT_CONFIG, "--config", "-c", help=CONFIG_HELP),
        ready_timeout: float = typer.Option(3.0, help="s to wait for the targeted agents"),
    ) -> None:
        from groundstation.station import GroundStation

        if bool(robot) == all_robots:
            raise FleetError("give --robot ID (one or more) or --all")
        cfg = _load(config)
        for r in robot:
            cfg.robot(r)
        targets = list(robot) if robot else None
        with GroundStation(cfg) as gs:
            ready = gs.wait_ready(targets, timeout=ready_timeout)
            gs.send_command(name, targets)
            time.sleep(0.1)  # let the put leave before the session closes
        reached = sorted((set(targets) if targets else set(cfg.robot_ids)) & ready)
        typer.echo(f"{name} sent to {', '.join(reached) if reached else 'no running agent'}")

    command.__name__ = name
    command.__doc__ = f"Tell robots to {name}: the agents pass it to their autopilots."
    return command
