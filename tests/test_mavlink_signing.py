"""MAVLink 2 signing of the autopilot link, against the vehicle simulator: real signed bytes (pymavlink).

A vehicle with a key obeys what is signed with it and drops, counted, what is unsigned or signed with
another key; the agent refuses a vehicle that does not sign with its key. Waits poll with deadlines.
"""

from __future__ import annotations

import json
import logging
import os
import time

import numpy as np
import pytest
from mavlink_rig import FAST_SIM, WAIT, Rig, wait_until

from agent.autopilot import AutopilotError, MavlinkAutopilot
from agent.autopilot.signing import KEY_BYTES, Refusals, load_key, sign, write_key
from agent.vehicle_sim import DEFAULT_HOME, SimVehicle

SIGNING_LINK = {"command_timeout": 0.8, "command_retries": 2}


@pytest.fixture
def rig():
    with Rig() as r:
        def make(autopilot: str, *, vehicle_key: bytes | None, agent_key_file=None, link: dict | None = None,
                 start: bool = True):
            agent = {} if agent_key_file is None else {"signing_key": str(agent_key_file)}
            return r.make(autopilot, sim={"signing_key": vehicle_key},
                          link={**SIGNING_LINK, **agent, **(link or {})}, start=start)
        yield make


def ground_station(url: str, key: bytes | None = None):
    """A plain pymavlink ground station on the vehicle's link, signing with ``key`` if given."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(url, source_system=250, source_component=190, retries=0)
    if key is not None:
        sign(conn.mav, key, Refusals(), link_id=7)
    return conn


def send_until(conn, sim, count_before: int, what):
    """Send ``what(conn)`` until the simulator has counted a new refusal (UDP needs a first packet)."""
    deadline = time.monotonic() + WAIT
    while sim.refusals.total() <= count_before:
        what(conn)
        if time.monotonic() > deadline:
            pytest.fail("the simulator counted no refusal")
        time.sleep(0.1)


def test_signed_link_flies_and_the_vehicle_drops_unsigned_commands(rig, tmp_path, caplog):
    caplog.set_level(logging.DEBUG)
    key_file = write_key(tmp_path / "keys" / "r0.key")
    key = load_key(key_file)
    sim, ap = rig("px4", vehicle_key=key, agent_key_file=key_file)
    ap.go_to(np.array([4.0, 2.0, 3.0]))
    wait_until(lambda: ap.status()["state"] == "at_goal", "at_goal over the signed link", status=ap.status)
    assert sim.armed and sim.mode == "OFFBOARD"
    assert sim.refusals.total() == 0, "every message the agent sent was signed"
    status = ap.status()
    assert status["signing"] is True and status["signing_refused"] == 0
    # An unsigned ground station tries to disarm the flying vehicle: dropped, counted, never acknowledged.
    gcs = ground_station(sim.agent_url)
    try:
        before = sim.refusals.unsigned
        send_until(gcs, sim, sim.refusals.total(),
                   lambda c: c.mav.command_long_send(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0))
        assert sim.refusals.unsigned > before and sim.refusals.by_message.get(76, 0) >= 1  # COMMAND_LONG
        assert gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0) is None
        assert sim.armed and not sim.events("disarmed")
    finally:
        gcs.close()
    # The secret is nowhere the agent writes: not in its logs, not in what it publishes.
    for text in (caplog.text, json.dumps(ap.status()), json.dumps(ap.config.to_dict())):
        assert key.hex() not in text and repr(key) not in text


def test_an_unsigned_agent_is_refused_by_a_vehicle_that_requires_signing(rig, tmp_path):
    key = load_key(write_key(tmp_path / "vehicle.key"))
    sim, ap = rig("px4", vehicle_key=key)  # the agent has no key: it hears the vehicle, is not obeyed
    ap.go_to(np.array([3.0, 0.0, 3.0]))
    wait_until(lambda: ap.status()["state"] == "error", "the refusal", status=ap.status)
    assert "refused OFFBOARD" in ap.status()["error"] and "no COMMAND_ACK" in ap.status()["error"]
    assert sim.mode != "OFFBOARD" and not sim.armed and sim.setpoints_received == 0
    assert sim.refusals.unsigned >= 2 and sim.refusals.bad_signature == 0
    assert not sim.events("command"), "no command of the unsigned agent was acted on"


def test_a_wrong_key_is_refused_both_ways(rig, tmp_path):
    vehicle_key = load_key(write_key(tmp_path / "vehicle.key"))
    other_file = write_key(tmp_path / "other.key")
    sim, ap = rig("px4", vehicle_key=vehicle_key, agent_key_file=other_file, link={"heartbeat_timeout": 2.0},
                  start=False)
    with pytest.raises(AutopilotError, match=r"signing refused .* with a bad signature .*installed on the vehicle"):
        ap.start()
    assert sim.refusals.bad_signature >= 1 and sim.refusals.unsigned == 0  # the agent's signed heartbeats
    # A ground station with the wrong key cannot arm it either.
    gcs = ground_station(sim.agent_url, load_key(other_file))
    try:
        send_until(gcs, sim, sim.refusals.total(), lambda c: c.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        assert not sim.armed and not [e for e in sim.events("command") if e.detail["command"] == 400]
    finally:
        gcs.close()


def test_mavlink_key_init_and_install_by_setup_signing(tmp_path):
    from typer.testing import CliRunner

    from fleet.cli import app

    runner = CliRunner()
    config = tmp_path / "fleet.yaml"
    config.write_text("fleet: demo\n")
    result = runner.invoke(app, ["mavlink-key", "init", "--id", "r3", "--config", str(config), "--json"])
    assert result.exit_code == 0, result.output
    key_file = tmp_path / "mavlink-keys" / "r3.key"
    assert json.loads(result.output)["autopilot_entry"] == {"signing_key": str(key_file)}
    assert key_file.stat().st_mode & 0o777 == 0o600 and len(key_file.read_bytes()) == KEY_BYTES
    assert (tmp_path / "mavlink-keys").stat().st_mode & 0o077 == 0
    again = runner.invoke(app, ["mavlink-key", "init", "--id", "r3", "--config", str(config)])
    assert again.exit_code != 0 and "exists" in str(again.exception)
    key = load_key(key_file)
    assert key.hex() not in result.output

    sim = SimVehicle(autopilot="ardupilot", url="tcpin:127.0.0.1:0", **FAST_SIM).start()
    try:
        assert sim.status()["signing"] is False
        installed = runner.invoke(app, ["mavlink-key", "install", "--key", str(key_file), "--url", sim.agent_url,
                                        "--system-id", "1", "--timeout", "10"])
        assert installed.exit_code == 0, installed.output
        assert sim.status()["signing"] is True and "now signs" in installed.output
        # Now an unsigned SETUP_SIGNING cannot replace the key, and an unsigned command is dropped.
        gcs = ground_station(sim.agent_url)
        try:
            send_until(gcs, sim, sim.refusals.total(),
                       lambda c: c.mav.setup_signing_send(1, 1, [7] * 32, 1))
            send_until(gcs, sim, sim.refusals.total(),
                       lambda c: c.mav.command_long_send(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0))
            assert sim.mode == "STABILIZE"
        finally:
            gcs.close()
        # Signed with the installed key, the same command is obeyed.
        gcs = ground_station(sim.agent_url, key)
        try:
            gcs.mav.command_long_send(1, 1, 176, 0, 1, 4, 0, 0, 0, 0, 0)
            ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5.0)
            assert ack is not None and ack.result == 0 and sim.mode == "GUIDED"
        finally:
            gcs.close()
        assert len([e for e in sim.events("signing") if e.detail["on"]]) == 1
    finally:
        sim.stop()


def test_key_files_must_be_private_and_32_bytes(tmp_path):
    path = write_key(tmp_path / "k.key")
    path.chmod(0o644)
    with pytest.raises(AutopilotError, match="accessible by others"):
        MavlinkAutopilot({"url": "udpin:127.0.0.1:14999", "origin": list(DEFAULT_HOME), "signing_key": str(path)})
    path.chmod(0o600)
    assert len(load_key(path)) == KEY_BYTES
    short = tmp_path / "short.key"
    short.write_bytes(b"x" * 16)
    short.chmod(0o600)
    with pytest.raises(AutopilotError, match="must hold 32 bytes"):
        load_key(short)
    with pytest.raises(AutopilotError, match="No such file"):
        load_key(tmp_path / "missing.key")
    replaced = write_key(path, force=True)  # --force keeps the mode private even over an existing file
    assert replaced.stat().st_mode & 0o777 == 0o600
