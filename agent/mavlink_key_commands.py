"""`fleet mavlink-key`: make a robot's MAVLink 2 signing key, and install it on its vehicle (SETUP_SIGNING).

The key file is a 32-byte secret of mode 0600 in the robot's config folder (by default
``<fleet config folder>/mavlink-keys/<robot>.key``); the robot's ``autopilot:`` entry names it with
``signing_key``. The key is never printed, logged or sent anywhere but, once, to the vehicle.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import typer

from fleet.errors import FleetError

app = typer.Typer(help="MAVLink 2 signing keys of the autopilot links (see docs/autopilot.md).",
                  no_args_is_help=True)


def register(parent: typer.Typer) -> None:
    parent.add_typer(app, name="mavlink-key")


def default_key_path(config: Path, robot: str) -> Path:
    return config.resolve().parent / "mavlink-keys" / f"{robot}.key"


@app.command("init")
def init_command(
    robot: str = typer.Option(..., "--id", help="the robot whose vehicle the key is for"),
    config: Path | None = typer.Option(None, "--config", help="fleet config: the key goes beside it, "
                                       "in mavlink-keys/ROBOT.key"),
    out: Path | None = typer.Option(None, "--out", help="the key file (instead of the fleet config's folder)"),
    force: bool = typer.Option(False, "--force", help="replace an existing key (the vehicle then needs the new one)"),
    as_json: bool = typer.Option(False, "--json", help="print {robot, key_file, autopilot_entry} as JSON"),
) -> None:
    """Write a new random 32-byte signing key (mode 0600) and say how to use it."""
    from agent.autopilot.signing import write_key

    if out is None and config is None:
        raise FleetError("give --config FLEET.yaml (the key goes beside it) or --out FILE")
    path = (out if out is not None else default_key_path(config, robot)).resolve()
    write_key(path, force=force)
    entry = {"signing_key": str(path)}
    if as_json:
        typer.echo(json.dumps({"robot": robot, "key_file": str(path), "autopilot_entry": entry}))
        return
    typer.echo(f"wrote the MAVLink signing key of {robot}: {path} (mode 600)")
    typer.echo(f"add to {robot}'s autopilot entry in the fleet config:  signing_key: {path}")
    typer.echo(f"then install it on the vehicle: fleet mavlink-key install --key {path} --url URL --system-id N")


@app.command("install")
def install_command(
    key: Path = typer.Option(..., "--key", help="the key file (fleet mavlink-key init)"),
    url: str = typer.Option(..., "--url", help="the vehicle's MAVLink link, as in the autopilot entry "
                            "(udpin:HOST:PORT, tcp:HOST:PORT, /dev/ttyACM0:57600); prefer USB"),
    system_id: int = typer.Option(1, "--system-id", help="the vehicle's MAVLink system id"),
    timeout: float = typer.Option(10.0, help="seconds to wait for the vehicle, then for its first signed heartbeat"),
) -> None:
    """Send the key to the vehicle (SETUP_SIGNING, message 256), then check that it signs with it.

    The key crosses the link in the clear: do it over USB or a wired link, never over the radio. PX4
    takes it on any link while it has no key (a new key must then be sent signed with the old one);
    ArduPilot stores it and enforces signing on every link but USB.
    """
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    from agent.autopilot.config import parse_url
    from agent.autopilot.protocol import MAV_COMP_ID_AUTOPILOT1, MAV_COMP_ID_ONBOARD_COMPUTER
    from agent.autopilot.signing import Refusals, load_key, sign, timestamp_now

    secret = load_key(key)
    device, baud, _ = parse_url(url, 57600)
    try:
        conn = mavutil.mavlink_connection(device, baud=baud, source_system=system_id,
                                          source_component=MAV_COMP_ID_ONBOARD_COMPUTER, retries=0)
    except Exception as exc:
        raise FleetError(f"cannot open {url}: {exc}") from None
    try:
        def vehicle_heartbeat(deadline: float):
            while time.monotonic() < deadline:
                conn.mav.heartbeat_send(18, 8, 0, 0, 4)  # udpin links learn where we are from this
                msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
                if msg is not None and msg.get_srcSystem() == system_id and \
                        msg.get_srcComponent() == MAV_COMP_ID_AUTOPILOT1:
                    return msg
            return None

        if vehicle_heartbeat(time.monotonic() + timeout) is None:
            raise FleetError(f"no heartbeat from system {system_id} on {url} within {timeout:g} s")
        conn.mav.setup_signing_send(system_id, MAV_COMP_ID_AUTOPILOT1, list(secret), timestamp_now())
        refusals = Refusals()
        sign(conn.mav, secret, refusals)
        if vehicle_heartbeat(time.monotonic() + timeout) is None:
            raise FleetError(f"system {system_id} did not sign with this key within {timeout:g} s "
                             f"(refused: {refusals.describe()}); if it already had a key, it takes a new one "
                             "only signed with the old one")
    finally:
        conn.close()
    typer.echo(f"system {system_id} on {url} now signs with the key in {key}")
