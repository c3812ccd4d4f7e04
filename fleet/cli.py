"""The `fleet` command line (Typer).

Each part of the project registers its own commands from its own module (`register(app)`), so this
file stays an index; `agent` and `groundstation` come in through entry points. Heavy imports (torch,
zenoh, pymavlink) happen inside the commands, which keeps `fleet --help` quick. A `FleetError`
anywhere becomes one clear line and exit code 2, never a traceback; so does a command that needs
torch on an install without the `learn` extra (the runtime needs none).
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
    """The core's own commands, then every part that declares itself in the `fleet.commands` entry-point
    group (pyproject.toml): the agent and the ground station plug in without the core importing them."""
    from importlib.metadata import entry_points

    from fleet import commands_learning, commands_sim

    commands_learning.register(app)
    commands_sim.register(app)
    for ep in sorted(entry_points(group="fleet.commands"), key=lambda e: e.name):
        ep.load()(app)


_register_all()


def main() -> None:
    try:
        app()
    except FleetError as exc:
        typer.secho(f"error: {exc}", err=True, fg=typer.colors.RED)
        sys.exit(2)
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] != "torch":
            raise
        args = sys.argv[1:]
        words = [a for a in args[:2] if not a.startswith("-")]
        for flag in ("--method", "-m"):  # `fleet assign --method dgnn`: the method is what needs it
            if flag in args[:-1]:
                words += ["--method", args[args.index(flag) + 1]]
                break
        command = " ".join(words)
        typer.secho(f"error: `fleet {command}` needs torch, which this install leaves out: "
                    "pip install 'fleet[learn]'", err=True, fg=typer.colors.RED)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.secho("interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
