"""`fleet sim-vehicle`: run simulated PX4 / ArduPilot multicopters that speak MAVLink on the SITL ports.

Faults from outside: ``kill -USR1 PID`` reboots every vehicle of the process (``--reboot-downtime`` s
silent, then a fresh boot on the ground), ``kill -USR2 PID`` drops their links (``--drop-seconds``).
The process prints (or, with ``--json``, writes as a JSON line) each fault it carries out."""

from __future__ import annotations

import json
import time
from pathlib import Path

import typer

from fleet.errors import FleetError


def register(app: typer.Typer) -> None:
    from agent import mavlink_key_commands

    app.command("sim-vehicle")(sim_vehicle_command)
    mavlink_key_commands.register(app)  # `fleet mavlink-key`: rides on this entry point, no line of its own


def _parse_origin(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise FleetError(f"--origin must be LAT,LON,ALT (degrees, degrees, metres), got {text!r}") from None
    return lat, lon, alt


def sim_vehicle_command(
    autopilot: str = typer.Option("px4", "--autopilot", help="px4 (UDP, OFFBOARD) or ardupilot (TCP, GUIDED)"),
    instances: int = typer.Option(1, "--instances", "-n", help="how many vehicles (system ids 1..N)"),
    base_port: int | None = typer.Option(
        None, "--base-port",
        help="PX4: vehicle i sends to UDP base+i (default 14540); ArduPilot: serves TCP base+10*i (default 5760); "
             "0: free ports (see the printed agent urls)"),
    host: str = typer.Option("127.0.0.1", help="address to send to (PX4) or listen on (ArduPilot)"),
    speed: float = typer.Option(5.0, help="max horizontal speed, m/s"),
    rate: float = typer.Option(20.0, help="LOCAL_POSITION_NED / GLOBAL_POSITION_INT rate, Hz"),
    origin: str = typer.Option("47.397742,8.545594,488.0", help="home of vehicle 0: LAT,LON,ALT (m AMSL)"),
    spacing: float = typer.Option(5.0, help="vehicle i starts i*spacing metres east of vehicle 0"),
    ekf_delay: float = typer.Option(0.0, "--ekf-delay", help="seconds until the EKF is ready (arming refused before)"),
    duration: float = typer.Option(0.0, help="stop after this many seconds (0: until Ctrl-C)"),
    status_every: float = typer.Option(5.0, "--status-every", help="print a status line every N s (0: never)"),
    as_json: bool = typer.Option(False, "--json", help="JSON lines: the vehicles at start, their status at exit"),
    battery: float = typer.Option(100.0, "--battery", help="battery remaining at boot, %"),
    reboot_downtime: float = typer.Option(3.0, "--reboot-downtime", help="s a vehicle is away when rebooted by "
                                                                           "SIGUSR1"),
    drop_seconds: float = typer.Option(3.0, "--drop-seconds", help="s the links are out after SIGUSR2"),
    signing_key: Path | None = typer.Option(
        None, "--signing-key", help="MAVLink 2 signing key file (fleet mavlink-key init): the vehicles sign and "
                                    "refuse unsigned messages, as PX4 / ArduPilot with a key installed"),
) -> None:
    """Simulated multicopters speaking real MAVLink, on the usual per-instance SITL ports.

    Point each agent at its vehicle with the printed agent url (PX4: udpin:HOST:14540+i; ArduPilot:
    tcp:HOST:5760+10*i) and system id i+1. SIGUSR1 reboots the vehicles (the link drops, they come back
    disarmed on the ground, ArduPilot silent until telemetry is asked for), SIGUSR2 drops their links.
    """
    import signal

    from agent.vehicle_sim import start_vehicles

    if autopilot not in ("px4", "ardupilot"):
        raise FleetError(f"--autopilot must be px4 or ardupilot, got {autopilot!r}")
    if not 1 <= instances <= 250:
        raise FleetError(f"--instances must be in 1..250, got {instances}")
    if base_port is not None and base_port != 0 and not 1 <= base_port <= 65535 - 10 * instances:
        raise FleetError(f"--base-port {base_port} leaves no room for {instances} instances")
    if not speed > 0 or not rate > 0:
        raise FleetError("--speed and --rate must be > 0")
    if duration < 0 or ekf_delay < 0 or status_every < 0:
        raise FleetError("--duration, --ekf-delay and --status-every must be >= 0")
    if not reboot_downtime > 0 or not drop_seconds > 0:
        raise FleetError("--reboot-downtime and --drop-seconds must be > 0")
    if not 0 <= battery <= 100:
        raise FleetError(f"--battery must be in [0, 100] %, got {battery}")
    key = None
    if signing_key is not None:
        from agent.autopilot.signing import load_key

        key = load_key(signing_key)
    vehicles = start_vehicles(instances, autopilot, base_port=base_port, host=host, origin=_parse_origin(origin),
                              spacing=spacing, speed=speed, telemetry_hz=rate, ekf_ready_after=ekf_delay,
                              signing_key=key, battery_percent=battery)
    faults: list[tuple[str, float]] = []  # noted by the handlers, printed by the loop (no I/O in a handler)

    def fault(kind: str, seconds: float):
        def handler(_signum, _frame) -> None:
            for v in vehicles:
                v.reboot(seconds) if kind == "reboot" else v.drop_link(seconds)
            faults.append((kind, seconds))
        return handler

    previous = {signal.SIGUSR1: signal.signal(signal.SIGUSR1, fault("reboot", reboot_downtime)),
                signal.SIGUSR2: signal.signal(signal.SIGUSR2, fault("drop_link", drop_seconds))}
    try:
        started = [{"instance": v.config.instance, "system_id": v.system_id, "autopilot": autopilot,
                    "sim_url": v.config.url, "agent_url": v.agent_url, "home": list(v.config.home)}
                   for v in vehicles]
        if as_json:
            typer.echo(json.dumps({"vehicles": started}), nl=True)
        else:
            for v in started:
                typer.echo(f"vehicle {v['instance']}: {autopilot} system {v['system_id']}, agent url "
                           f"{v['agent_url']}, home {v['home'][0]:.6f},{v['home'][1]:.6f},{v['home'][2]:.1f}")
            typer.echo("running; Ctrl-C to stop")
        t0 = time.monotonic()
        next_status = t0 + status_every
        try:
            while duration == 0 or time.monotonic() - t0 < duration:
                time.sleep(0.2)
                while faults:
                    kind, seconds = faults.pop(0)
                    if as_json:
                        typer.echo(json.dumps({"fault": kind, "seconds": seconds,
                                               "system_ids": [v.system_id for v in vehicles]}))
                    else:
                        typer.echo(f"{kind}: {len(vehicles)} vehicle(s), {seconds:g} s")
                if status_every and not as_json and time.monotonic() >= next_status:
                    next_status += status_every
                    for v in vehicles:
                        s = v.status()
                        n, e, d = s["position_ned"]
                        typer.echo(f"  system {s['system_id']}: {s['mode']:<12} {'armed' if s['armed'] else 'disarmed'}"
                                   f"  NED {n:7.1f} {e:7.1f} {d:6.1f}  setpoints {s['setpoints_received']}")
        except KeyboardInterrupt:
            pass
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        for v in vehicles:
            v.stop()
    if as_json:
        typer.echo(json.dumps({"vehicles": [v.status() for v in vehicles]}))
