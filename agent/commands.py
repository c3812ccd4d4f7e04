"""`fleet agent start` and `fleet certs init`. Heavy imports (zenoh, cryptography) stay inside."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import typer

from agent.run import daemon_command
from fleet.errors import FleetError

agent_app = typer.Typer(help="The agent daemon that runs on each drone.", no_args_is_help=True)
certs_app = typer.Typer(help="Certificates of the fleet (mTLS between robots and the ground station).",
                        no_args_is_help=True)


def register(app: typer.Typer) -> None:
    app.add_typer(agent_app, name="agent")
    app.add_typer(certs_app, name="certs")


def _robot_id(cfg, robot_id: str | None) -> str:
    if robot_id is None:
        if len(cfg.robots) != 1:
            raise FleetError(f"--id is needed: the fleet config lists {len(cfg.robots)} robots "
                             f"({', '.join(cfg.robot_ids)})")
        return cfg.robots[0].id
    cfg.robot(robot_id)  # a clear error if it is not in the fleet
    return robot_id


@agent_app.command("start")
def start(
    config: Path = typer.Option(..., "--config", "-c", help="the fleet config (YAML or JSON)"),
    robot_id: str | None = typer.Option(None, "--id", help="this robot's id in the fleet config"),
    log_level: str = typer.Option("info", help="debug, info, warning or error"),
    exit_after: str | None = typer.Option(None, hidden=True,
                                          help="fault drill: leave right after publishing PHASE:EXCHANGE"),
    drop_rate: float = typer.Option(0.0, hidden=True,
                                    help="fault drill: lose this share of incoming mission messages (0..1)"),
) -> None:
    """Run this robot's agent: join every mission the ground station starts, until SIGTERM."""
    from agent import config as fleet_config

    cfg = fleet_config.load(config)
    rid = _robot_id(cfg, robot_id)
    # The daemon runs for hours in a fresh interpreter (same pid: signals and supervisors still
    # reach it) without the command line's imports: typer brings pydantic, 10 MB of memory in
    # every agent process, 500 MB for 50 simulated drones on one machine.
    argv = daemon_command(config, rid, log_level, exit_after, drop_rate)
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(sys.executable, argv)


@certs_app.command("init")
def certs_init(
    config: Path | None = typer.Option(None, "--config", "-c", help="fleet config: robots, ground station, certs"),
    out: Path | None = typer.Option(None, "--out", help="certificate folder (default: the config's certs entry)"),
    robots: str | None = typer.Option(None, help="comma-separated robot ids, without --config"),
    ground_station: str = typer.Option("ground-station", help="ground station id, without --config"),
    fleet: str = typer.Option("fleet", help="fleet name for the CA, without --config"),
    host: list[str] = typer.Option([], "--host", help="extra DNS name or IP address in every certificate"),
    days: int = typer.Option(825, help="validity in days"),
    force: bool = typer.Option(False, help="replace an existing CA (every certificate must then be re-issued)"),
    as_json: bool = typer.Option(False, "--json", help="print the CA and certificate paths as JSON"),
) -> None:
    """Create the fleet CA and one certificate per robot and for the ground station."""
    from agent import certs
    from agent import config as fleet_config

    if config is not None:
        cfg = fleet_config.load(config)
        ids, gs, name = cfg.robot_ids, cfg.ground_station, cfg.fleet
        out = out or cfg.certs
    else:
        if not robots:
            raise FleetError("give --config FILE, or --robots r0,r1,... (and --out DIR)")
        ids = [r.strip() for r in robots.split(",") if r.strip()]
        gs, name = ground_station, fleet
    if out is None:
        raise FleetError("where to write the certificates? give --out DIR (or certs: in the fleet config)")
    if days < 1:
        raise FleetError("--days must be at least 1")
    written = certs.init(out, name, ids, gs, hosts=host, days=days, force=force)
    signing = {p.stem: {"certificate": str(c), "key": str(k)}
               for p in written for c, k in [certs.sign_paths(out, p.stem)] if c.exists()}
    if as_json:
        typer.echo(json.dumps({"ca": str(out / certs.CA_CERT), "certificates": {p.stem: str(p) for p in written},
                               "signing": signing}))
        return
    typer.echo(f"CA {out / certs.CA_CERT}; {len(written)} certificates: " + ", ".join(p.stem for p in written)
               + (f"; signing keys (mode 0600) and certificates for {len(signing)} nodes" if signing else ""))
