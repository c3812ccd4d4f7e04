"""The agent daemon's process: what `fleet agent start` executes once it has checked its options.

A module of its own, without typer, so that the daemon's interpreter loads only what it runs. The
ground station's launcher (groundstation.launch, the demo and the tests) checks the same options
(`daemon_command`) and starts this module directly: the command line's interpreter was most of an
agent's start-up CPU (1.1 s with it, 0.35-0.45 s without, measured), which ten or fifty agents on
one machine pay at once.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from fleet.errors import FleetError


def run(config: Path, rid: str, log_level: str, exit_after: str | None, drop_rate: float) -> None:
    """The agent daemon itself (options checked by `start`)."""
    from agent import config as fleet_config
    from agent.daemon import plan_from_config, serve
    from agent.static_link import make_autopilot
    from agent.transport import zenoh_config

    cfg = fleet_config.load(config)
    logging.basicConfig(level=getattr(logging, log_level.upper()), stream=sys.stderr,
                        format=f"%(asctime)s {rid} %(levelname)s %(message)s")
    plan = plan_from_config(cfg)
    zc = zenoh_config(cfg, rid)
    autopilot = make_autopilot(cfg.robot(rid).autopilot, rid)
    import zenoh

    try:
        serve(cfg, rid, zc, autopilot, plan, parse_exit_after(exit_after), drop_rate)
    except zenoh.ZError as exc:  # the session did not open: a port in use, an address of another machine
        raise listen_error(cfg, rid, exc) from None


def daemon_command(config: Path, rid: str, log_level: str = "info", exit_after: str | None = None,
                   drop_rate: float = 0.0) -> list[str]:
    """The daemon's command line for robot `rid` of the fleet config `config`, its options checked
    (a clear error for each): what `fleet agent start` executes and what the launcher starts."""
    level = getattr(logging, log_level.upper(), None)
    if not isinstance(level, int):
        raise FleetError(f"unknown log level {log_level!r}")
    if not 0.0 <= drop_rate < 1.0:
        raise FleetError(f"--drop-rate must be in [0, 1), got {drop_rate}")
    parse_exit_after(exit_after)
    return [sys.executable, "-m", "agent.run", str(config), rid, log_level, exit_after or "", repr(float(drop_rate))]


def parse_exit_after(text: str | None) -> tuple[str, int] | None:
    if text is None:
        return None
    phase, _, exchange = text.partition(":")
    from fleet import wire

    if phase not in wire.EXCHANGE_PHASES or not exchange.isdigit():
        raise FleetError(f"--exit-after must be PHASE:K with PHASE one of {', '.join(wire.EXCHANGE_PHASES)}, "
                         f"got {text!r}")
    return phase, int(exchange)


def listen_error(cfg, rid: str, exc: BaseException) -> FleetError:
    """One line for a session that did not open. Checked after Zenoh tried rather than by binding a
    socket first: Zenoh's own rules decide (a pre-check refused ports Zenoh would have taken)."""
    from agent.transport import zenoh_error

    text = zenoh_error(exc)
    listen = ", ".join(cfg.robot(rid).listen) or "its listen endpoint"
    if "os error 98" in text or "address already in use" in text.lower():
        return FleetError(f"robot {rid}: {listen} is in use: is agent {rid} already running? "
                          "(or another program holds that port)")
    if "os error 99" in text or "cannot assign requested address" in text.lower():
        return FleetError(f"robot {rid}: this machine has none of the addresses of {listen}: "
                          "is --id right for this drone?")
    return FleetError(f"robot {rid}: Zenoh: {text}")


def _main(args: list[str]) -> None:
    """`python -m agent.run CONFIG ID LEVEL EXIT_AFTER DROP_RATE`: what `fleet agent start`
    executes once it has checked its options (not a command line for people)."""
    config, rid, log_level, exit_after, drop_rate = args
    try:
        run(Path(config), rid, log_level, exit_after or None, float(drop_rate))
    except FleetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    _main(sys.argv[1:])
