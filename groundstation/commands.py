"""`fleet goals send`, `fleet status`, `fleet land|hold|rtl`: the ground station's command line."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import typer

from fleet.errors import FleetError

goals_app = typer.Typer(help="Goal sets: validate and send them to the fleet.", no_args_is_help=True)
DEFAULT_CONFIG = Path("configs/fleet.yaml")
CONFIG_HELP = "the fleet config (YAML or JSON)"
# Options every goals command shares (typer reads them as metadata: one object serves them all).
CONFIG_OPTION = typer.Option(DEFAULT_CONFIG, "--config", "-c", help=CONFIG_HELP)
TIMEOUT_OPTION = typer.Option(None, help="s to wait for every decision (default from the config)")
READY_TIMEOUT_OPTION = typer.Option(5.0, help="s to wait for the fleet's agents to be ready")
JSON_OPTION = typer.Option(False, "--json", help="print the result as JSON")


def register(app: typer.Typer) -> None:
    app.add_typer(goals_app, name="goals")
    app.command("status")(status)
    for name in ("land", "hold", "rtl"):
        app.command(name)(_command(name))


def _load(config: Path):
    from agent import config as fleet_config

    return fleet_config.load(config)


def check_config(cfg) -> list[str]:
    """Everything about the fleet config that would otherwise fail only when a session opens or an
    agent starts: each node's Zenoh configuration (its file, certificates, endpoints) and each
    robot's autopilot entry. -> notes worth showing (which Zenoh files are used)."""
    from agent.static_link import check_autopilot
    from agent.transport import zenoh_config

    used = set()
    for node in [cfg.ground_station, *cfg.robot_ids]:
        zenoh_config(cfg, node)
        own = cfg.robot(node).zenoh if node in cfg.robot_ids else None
        used.add(str(own or cfg.zenoh or "built-in loopback settings"))
    for r in cfg.robots:
        check_autopilot(r.autopilot, r.id)
    return [f"Zenoh: {', '.join(sorted(used))}"]


@goals_app.command("send")
def send(
    file: Path = typer.Argument(..., help="goals: YAML, JSON or CSV with id, x, y[, z] in the fleet frame"),
    config: Path = CONFIG_OPTION,
    timeout: float | None = TIMEOUT_OPTION,
    ready_timeout: float = READY_TIMEOUT_OPTION,
    dry_run: bool = typer.Option(False, "--dry-run", help="check the goal file and the fleet config, send nothing"),
    as_json: bool = typer.Option(False, "--json", help="print the result as JSON"),
    follow: float = typer.Option(0.0, "--follow", help="s to watch conflicts left at decision time being settled "
                                                      "in flight (the robots settle them when they meet)"),
) -> None:
    """Send a goal set under a new mission id and print the fleet's assignment.

    Exit code 0: every live robot of the fleet decided and none refused its goal.

    Exit code 1: no agent is running, some live robot did not decide (or none did), or a goal was refused.

    Exit code 2: a mistake in the command, the goal file or the fleet config (nothing was sent).
    """
    from groundstation.goals import read_goals
    from groundstation.station import check_enough_goals

    _check_seconds(timeout, ready_timeout, follow)
    cfg = _load(config)
    goals_in = read_goals(file, cfg)
    _note_defaulted(cfg, goals_in)
    if dry_run:
        notes = check_config(cfg)
        check_enough_goals(len(goals_in.ids), len(cfg.robots))
        spare = len(cfg.robots) - len(goals_in.ids)
        typer.echo(f"{file}: {len(goals_in.ids)} valid goals for fleet {cfg.fleet!r} ({len(cfg.robots)} robots"
                   + (f"; with all of them flying, {spare} robots will hold" if spare > 0 else "") + "); "
                   + "; ".join(notes))
        return
    _send(cfg, lambda gs: (goals_in.ids, goals_in.positions, goals_in.priorities), timeout, ready_timeout, as_json,
          follow, goals_in.defaulted)


@goals_app.command("add")
def add(
    file: Path = typer.Argument(..., help="goals to add: YAML, JSON or CSV with id, x, y[, z][, priority]"),
    config: Path = CONFIG_OPTION,
    timeout: float | None = TIMEOUT_OPTION,
    ready_timeout: float = READY_TIMEOUT_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Add goals to the mission the fleet flies: the goals it has plus these, under a new mission id.

    Robots at their goals keep them (the config's `reassign.arrived`), the others re-plan from
    where they are: a goal changes hands only when that is cheaper. Exit codes as `goals send`."""
    from groundstation.goals import GoalFileError, check_separation, read_goals

    _check_seconds(timeout, ready_timeout, 0.0)
    cfg = _load(config)
    new = read_goals(file, cfg)
    _note_defaulted(cfg, new)

    def goal_set(gs):
        ids, pos, prio = _current_goals(gs)
        clash = sorted(set(ids) & set(new.ids))
        if clash:
            raise GoalFileError(f"{file}: goal id(s) {', '.join(clash[:5])} are already in the mission: "
                                "use other ids (or `fleet goals remove` first)")
        all_ids, all_pos = ids + new.ids, np.concatenate([pos, new.positions])
        check_separation(all_ids, all_pos, cfg.goal_separation, str(file))
        given = prio is not None or new.priorities is not None
        p = (np.concatenate([prio if prio is not None else np.zeros(len(ids), np.int64),
                             new.priorities if new.priorities is not None else np.zeros(len(new.ids), np.int64)])
             if given else None)
        return all_ids, all_pos, p

    _send(cfg, goal_set, timeout, ready_timeout, as_json, 0.0, new.defaulted)


@goals_app.command("remove")
def remove(
    goal_ids: list[str] = typer.Argument(..., help="ids of the goals to take out of the mission"),
    config: Path = CONFIG_OPTION,
    timeout: float | None = TIMEOUT_OPTION,
    ready_timeout: float = READY_TIMEOUT_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Take goals out of the mission the fleet flies (the rest under a new mission id): robots whose
    goal is gone take a goal left unserved, or hold. Exit codes as `goals send`."""
    _check_seconds(timeout, ready_timeout, 0.0)
    cfg = _load(config)

    def goal_set(gs):
        ids, pos, prio = _current_goals(gs)
        unknown = sorted(set(goal_ids) - set(ids))
        if unknown:
            raise FleetError(f"no goal {', '.join(unknown[:5])} in the mission the fleet flies "
                             f"(its goals: {', '.join(ids[:10])}{' ...' if len(ids) > 10 else ''})")
        gone = set(goal_ids)
        keep = [i for i, g in enumerate(ids) if g not in gone]
        if not keep:
            raise FleetError("that removes every goal of the mission: use `fleet hold --all` or `fleet land --all`")
        return [ids[i] for i in keep], pos[keep], None if prio is None else prio[keep]

    _send(cfg, goal_set, timeout, ready_timeout, as_json, 0.0, [])


def _check_seconds(timeout, ready_timeout, follow) -> None:
    for name, value in (("--timeout", timeout), ("--ready-timeout", ready_timeout), ("--follow", follow)):
        if value is not None and (not math.isfinite(value) or value < 0):
            raise FleetError(f"{name} must be a number of seconds >= 0, got {value}")


def _note_defaulted(cfg, goals_in) -> None:
    if goals_in.defaulted:
        typer.echo(f"note: z = {cfg.default_altitude:g} m (the fleet config's default_altitude) for "
                   f"{len(goals_in.defaulted)} goal(s) without z: {', '.join(goals_in.defaulted[:10])}"
                   + (" ..." if len(goals_in.defaulted) > 10 else ""), err=True)


def _current_goals(gs):
    """The goals of the mission the fleet flies now (its ground-station goal set less the goals
    done), from the agents: (ids, positions, priorities or None)."""
    current = gs.query_current()
    if current is None:
        typer.secho(f"error: no robot of fleet {gs.cfg.fleet!r} flies a mission: nothing to change "
                    "(use `fleet goals send`)", err=True, fg=typer.colors.RED)
        raise typer.Exit(1)
    b = current.base
    done = set(current.done)
    keep = [i for i, g in enumerate(b.ids) if g not in done]
    return ([b.ids[i] for i in keep], b.positions[keep], None if b.priorities is None else b.priorities[keep])


def _send(cfg, goal_set, timeout, ready_timeout, as_json, follow, defaulted) -> None:
    """Publish the goal set `goal_set(gs)` gives, wait for the decisions and report (exit codes)."""
    from groundstation.goals import check_message_size
    from groundstation.station import GroundStation, check_enough_goals

    with GroundStation(cfg, watch_state=True) as gs:
        ready = gs.wait_ready(timeout=ready_timeout) & set(cfg.robot_ids)
        if not ready:  # not a mistake in the command: the fleet is not there (exit code 1)
            typer.secho(f"error: no agent of fleet {cfg.fleet!r} is running (waited {ready_timeout} s); "
                        "nothing was sent", err=True, fg=typer.colors.RED)
            raise typer.Exit(1)
        ids, pos, priorities = goal_set(gs)
        check_message_size(cfg.fleet, list(ids), pos)
        check_enough_goals(len(ids), len(ready))
        goals = gs.publish_goals(ids, pos, priorities=priorities)
        if timeout is None:
            timeout = cfg.barrier_timeout + (10 + 2 * len(ready)) * cfg.round_timeout + 2.0
        result = gs.collect(goals, ready, timeout)
        result = gs.outcomes(result, goals, max(1.0, 4 * cfg.state_period))
        result = gs.follow_conflicts(result, goals, follow)
    for rid in cfg.robot_ids:
        if rid not in ready:
            result["missing"].setdefault(rid, "not running")
    result["default_altitude_for"] = defaulted
    live_undecided = sorted(set(result["missing"]) & ready)
    result["ok"] = not live_undecided and not result["refused"] and result["decided"] > 0
    if as_json:
        typer.echo(json.dumps(result))
    else:
        _print_result(result)
    if result["decided"] == 0:
        typer.secho(f"error: no robot decided mission {result['mission']} within {timeout:.1f} s "
                    f"({len(ready)} ready: " + ", ".join(f"{r} {result['missing'].get(r, '?')}" for r in sorted(ready))
                    + ")", err=True, fg=typer.colors.RED)
    elif not result["ok"]:
        parts = [f"{r} did not decide ({result['missing'][r]})" for r in live_undecided]
        parts += [f"{r} refused its goal: {why}" for r, why in result["refused"].items()]
        typer.secho("error: " + "; ".join(parts), err=True, fg=typer.colors.RED)
    if not result["ok"]:
        raise typer.Exit(1)


def _print_result(result: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    from groundstation.station import gap_line

    how = f" ({result['method']}, {result['exchanges']} exchanges)" if result.get("exchanges") else ""
    table = Table(title=f"mission {result['mission']}: {result['decided']}/{result['robots']} robots decided{how}")
    for col in ("robot", "goal", "cost", "choice", "exchanges", "position", "ms", "timeouts", "state"):
        table.add_column(col)
    for r in result["assignment"]:
        if "missing" in r:
            table.add_row(r["robot"], f"[red]{r['missing']}[/red]", "", "", "", "", "", "", "")
            continue
        pos = "" if r.get("position") is None else ", ".join(f"{v:.1f}" for v in r["position"])
        state = r.get("status") or ""
        if r.get("error"):
            state = f"[red]{state}: {r['error']}[/red]"
        table.add_row(r["robot"], str(r["goal"]), "" if r["cost"] is None else f"{r['cost']:.2f}",
                      str(r.get("dgnn_choice") or ""), "" if r.get("exchanges") is None else str(r["exchanges"]),
                      pos, "" if r.get("ms") is None else f"{r['ms']:.1f}",
                      str(r.get("timeouts") or 0), state)
    console = Console()
    console.print(table)
    ms = result.get("assignment_ms")
    console.print(gap_line(result) + (f"; assignment {ms:.1f} ms" if ms is not None else ""))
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
    if result.get("holding"):
        console.print(f"holding (no goal left for them: {result['goals']} goals): " + ", ".join(result["holding"]))
    if result["missing"]:
        console.print("[red]missing:[/red] " + ", ".join(f"{r} ({why})" for r, why in result["missing"].items()))


def _status_rows(cfg, gs) -> list[dict]:
    now = time.time()
    return [status_row(rid, gs.states.get(rid), rid in gs.ready, gs.state_seen.get(rid, now), now)
            for rid in cfg.robot_ids]


# What the vehicle's own state (the agent's autopilot.status()) says, worth a line of its own in the table:
# anything but the ordinary way to and at a goal. Red: it cannot serve its goal as things stand.
VEHICLE_NOTEWORTHY = {"link_lost", "failsafe", "landed", "disarmed", "overridden", "error", "holding", "landing",
                      "returning", "closed", "connecting"}
VEHICLE_BAD = {"link_lost", "failsafe", "disarmed", "overridden", "error", "closed"}


def status_row(rid: str, st, alive: bool, seen: float, now: float) -> dict:
    """One robot's row of `fleet status` from its last state message (None: none heard yet). The vehicle's
    part comes from the agent's ``info["autopilot"]`` (its autopilot's status(): state, reason, arrived,
    health, failsafe, error), the agent's own error from ``info["error"]``; `--json` prints these rows."""
    from groundstation.station import REFUSED, refusal_reason

    row = {"robot": rid, "alive": alive}
    if st is None:
        return row
    info = st.info if isinstance(st.info, dict) else {}
    t = info.get("timings") if isinstance(info.get("timings"), dict) else {}
    counters = info.get("counters") if isinstance(info.get("counters"), dict) else {}
    ap = info.get("autopilot") if isinstance(info.get("autopilot"), dict) else {}
    row.update({"status": st.status, "position": st.position, "mission": st.mission, "goal": st.goal_id,
                "age_s": round(now - seen, 2),
                "last_assignment_ms": t.get("total_ms"), "rounds_ms": t.get("rounds_ms"),
                "invalid": counters.get("invalid"), "timeouts": counters.get("timeouts"),
                "error": refusal_reason(st) if st.status in REFUSED else info.get("error")})
    failsafe = None
    if ap.get("failsafe_reason"):
        failsafe = {"reason": ap.get("failsafe_reason"), "action": ap.get("failsafe_action"),
                    "at": ap.get("failsafe_at"), "sent": ap.get("failsafe_sent")}
    row.update({"vehicle": ap.get("state"), "vehicle_reason": ap.get("reason"), "arrived": ap.get("arrived"),
                "health": ap.get("health"), "health_reason": ap.get("health_reason"),
                "vehicle_error": ap.get("error"), "failsafe": failsafe, "battery_percent": ap.get("battery_percent"),
                "connected": ap.get("connected"), "mode": ap.get("mode"), "armed": ap.get("armed"),
                "replan": info.get("replan") if isinstance(info.get("replan"), dict) else None})
    return row


def _vehicle_cell(r: dict) -> str:
    state = r.get("vehicle")
    if state is None:
        return "-"
    text = state
    if state == "failsafe" and r.get("failsafe"):
        text = f"failsafe {r['failsafe'].get('action') or ''}".strip()
    if r.get("arrived") and state != "at_goal":
        text += " (arrived)"  # it reached its goal before this
    if state in VEHICLE_BAD:
        return f"[red]{text}[/red]"
    return f"[green]{text}[/green]" if state == "at_goal" else text


def _health_cell(r: dict) -> str:
    health = r.get("health")
    if health is None:
        return "-"
    return {"ok": "ok", "degraded": "[yellow]degraded[/yellow]", "lost": "[red]lost[/red]"}.get(health, str(health))


def _status_notes(r: dict) -> list[str]:
    """The lines under the table for one robot: each thing worth saying about it, with its reason."""
    notes = []
    state = r.get("vehicle")
    if state in VEHICLE_NOTEWORTHY or state == "at_goal":
        notes.append(f"vehicle {state}: {r.get('vehicle_reason') or 'no reason given'}")
    if r.get("health") in ("degraded", "lost") and r.get("health_reason") and \
            r.get("health_reason") != r.get("vehicle_reason"):
        notes.append(f"health {r['health']}: {r.get('health_reason')}")
    fs = r.get("failsafe")
    if fs and fs.get("reason") not in (r.get("vehicle_reason") or ""):
        notes.append(f"failsafe taken ({fs.get('action')}): {fs.get('reason')}")
    vehicle_error = r.get("vehicle_error")
    if vehicle_error and vehicle_error not in (r.get("vehicle_reason"), r.get("error")):
        notes.append(f"autopilot error: {vehicle_error}")
    if r.get("error"):
        notes.append(str(r["error"]))
    rp = r.get("replan")
    if rp:  # who took over what, and when
        at = rp.get("decided_at")
        when = time.strftime("%H:%M:%S", time.localtime(at)) if isinstance(at, int | float) else "?"
        was = rp.get("previous_goal")
        change = (f"kept {rp.get('goal')}" if was == rp.get("goal") else
                  f"took {rp.get('goal') or 'no goal'} (had {was or 'none'})")
        notes.append(f"re-plan {rp.get('generation')} of {rp.get('base')} ({rp.get('reason')}, proposed by "
                     f"{rp.get('proposer')}): {change} at {when}")
    return notes


def _status_table(rows: list[dict]):
    from rich.table import Table

    caption = "\n".join(f"{r['robot']}: {note}" for r in rows for note in _status_notes(r))
    table = Table(title="fleet status", caption=caption or None, caption_justify="left")
    for col in ("robot", "alive", "status", "vehicle", "health", "position", "goal", "mission", "last ms",
                "round ms (max)", "invalid"):
        table.add_column(col)
    for r in rows:
        pos = r.get("position")
        rounds = r.get("rounds_ms") or []
        st = r.get("status", "-")
        st = f"[red]{st}[/red]" if r.get("error") else st
        table.add_row(r["robot"], "yes" if r["alive"] else "[red]no[/red]", st, _vehicle_cell(r), _health_cell(r),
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
    """A table of the fleet's agents: alive, position, state, goal, last round timings, and why a
    robot refused its goal; and each vehicle's own state (at the goal, link lost, failsafe taken,
    landed, disarmed, overridden, ...) and health (ok, degraded, lost), each with its reason under the
    table. One snapshot after --for s; --watch keeps it live until Ctrl-C. --json prints the same rows."""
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
        import signal
        import threading

        from rich.live import Live

        # Ctrl-C sets a flag instead of raising wherever the main thread is: a KeyboardInterrupt
        # inside a lock the Zenoh callbacks take would leave it held, and closing the session
        # then waits for those callbacks for ever.
        stop = threading.Event()
        previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
        try:
            with Live(_status_table(_status_rows(cfg, gs)), refresh_per_second=4) as live:
                while not stop.wait(0.25):
                    live.update(_status_table(_status_rows(cfg, gs)))
        finally:
            signal.signal(signal.SIGINT, previous)


def _command(name: str):
    def command(
        robot: list[str] = typer.Option([], "--robot", "-r", help="robot id (repeatable)"),
        all_robots: bool = typer.Option(False, "--all", help="every robot of the fleet"),
        config: Path = typer.Option(DEFAULT_CONFIG, "--config", "-c", help=CONFIG_HELP),
        timeout: float = typer.Option(3.0, "--timeout", help="s in all to reach the robots and see each carry it out"),
        as_json: bool = typer.Option(False, "--json", help="print the result as JSON"),
    ) -> None:
        from groundstation.station import GroundStation

        if bool(robot) == all_robots:
            raise FleetError("give --robot ID (one or more) or --all")
        if not math.isfinite(timeout) or timeout <= 0:
            raise FleetError(f"--timeout must be a positive number of seconds, got {timeout}")
        cfg = _load(config)
        for r in robot:
            cfg.robot(r)
        targets = list(dict.fromkeys(robot)) if robot else None
        with GroundStation(cfg, watch_state=True) as gs:
            result = gs.deliver_command(name, targets, timeout)
        if as_json:
            typer.echo(json.dumps(result))
        delivered = result["delivered"]
        line = (f"{name} carried out by {', '.join(delivered)} (slowest {max(delivered.values()):.2f} s)"
                if delivered else f"{name} reached no robot")
        if result["missing"]:
            line += f"; not confirmed within {timeout:g} s by " + ", ".join(
                f"{r} ({why})" for r, why in result["missing"].items())
            typer.secho("error: " + line, err=True, fg=typer.colors.RED)
            raise typer.Exit(1)
        if not as_json:
            typer.echo(line)

    command.__name__ = name
    command.__doc__ = (f"Tell robots to {name} (--robot ID, repeatable, or --all): the agents pass it to their "
                       "autopilots.\n\n"
                       "Exit code 0: every robot targeted carried it out (its state says so) within --timeout.\n\n"
                       "Exit code 1: some did not (the line says who and why).\n\n"
                       "Exit code 2: a mistake in the command.")
    return command
