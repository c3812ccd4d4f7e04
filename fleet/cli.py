"""The `fleet` command line (Typer).

Each part of the project registers its own commands from its own module (`register(app)`), so
this file stays an index. Heavy imports (torch, zenoh, pymavlink) happen inside the commands,
which keeps `fleet --help` instant. A `FleetError` anywhere becomes one clear line and exit
code 2, never a traceback.
"""

from __future__ import annotations

import sys

import typer

from fleet.errors import FleetError

app = typer.Typer(
    name="fleet",
    help="Decentralized goal assignment for drone fleets (DGNN-GA over Zenoh, MAVLink autopilots).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


def _register_all() -> None:
    from fleet import commands_learning

    commands_learning.register(app)
    for module in ("fleet.commands_sim", "agent.commands", "agent.vehicle_commands", "groundstation.commands",
                   "groundstation.demo"):
        try:
            mod = __import__(module, fromlist=["register"])
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
            continue  # that part of the project is not installed in this tree
        mod.register(app)


_register_all()


def main() -> None:
    try:
        app()
    except FleetError as exc:
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.secho("interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
