"""Who may speak: mTLS between every node and access control on every receiving agent.

A fleet of agents on TLS endpoints with certificates from `fleet certs init`; the ground station's
certificate may publish goal sets, an intruder with a valid certificate of its own may not, and a
peer without a certificate does not get in at all.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
import zenoh

from agent import certs
from agent import config as fleet_config
from fleet import wire
from groundstation.launch import launch, random_model, write_fleet_config

N = 3


@pytest.fixture(scope="module")
def secure_fleet(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("secure")
    model = random_model(tmp / "model.npz")
    rng = np.random.default_rng(0)
    config = write_fleet_config(tmp, np.c_[rng.uniform(0, 10, (N, 2)), np.zeros(N)].tolist(), secure=True,
                                model=model)
    certs.issue(tmp / "certs", "intruder")
    with launch(tmp, config=config) as fl:
        yield fl


def peer_config(fl, name: str | None, tls: bool = True, **extra) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    endpoints = fl.cfg.endpoints()
    if not tls:
        endpoints = [e.replace("tls/", "tcp/") for e in endpoints]
    conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    if name is not None:
        folder = fl.cfg.certs
        conf.insert_json5("transport/link/tls", json.dumps({
            "root_ca_certificate": str(folder / "ca.pem"), "enable_mtls": True,
            "connect_certificate": str(folder / f"{name}.pem"), "connect_private_key": str(folder / f"{name}.key")}))
    elif tls:
        conf.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(fl.cfg.certs / "ca.pem")}))
    for k, v in extra.items():
        conf.insert_json5(k, json.dumps(v))
    return conf


def joins_seen(session, fl, seconds: float) -> list[str]:
    seen = []
    sub = session.declare_subscriber(wire.prefix(fl.cfg.fleet) + "/mission/*/join/*",
                                     lambda s: seen.append(str(s.key_expr)))
    time.sleep(seconds)
    sub.undeclare()
    return seen


def goal_set(fl, mission):
    rng = np.random.default_rng(1)
    return wire.encode(wire.GoalSet(fl.cfg.fleet, mission, time.time(), tuple(f"g{j}" for j in range(N)),
                                    np.c_[rng.uniform(0, 10, (N, 2)), np.zeros(N)]))


def test_the_ground_station_certificate_starts_missions(secure_fleet):
    fl = secure_fleet
    with fl.ground_station() as gs:
        assert gs.wait_ready(timeout=20) >= set(fl.cfg.robot_ids)
        g = gs.publish_goals([f"g{j}" for j in range(N)], np.c_[np.arange(N) * 3.0, np.zeros((N, 2))])
        rep = gs.collect(g, set(fl.cfg.robot_ids), 20)
    assert rep["decided"] == N and not rep["conflicts"]


def test_an_intruder_with_a_valid_certificate_is_ignored_by_every_agent(secure_fleet):
    fl = secure_fleet
    with zenoh.open(peer_config(fl, "intruder")) as s:
        alive = list(s.liveliness().get(wire.ready_key(fl.cfg.fleet), timeout=5))
        deadline = time.monotonic() + 10
        while len(alive) < N and time.monotonic() < deadline:  # it is connected: it sees the fleet
            time.sleep(0.2)
            alive = list(s.liveliness().get(wire.ready_key(fl.cfg.fleet), timeout=5))
        assert len(alive) == N
        s.put(wire.goals_key(fl.cfg.fleet), goal_set(fl, "intruded"))
        s.put(wire.command_key(fl.cfg.fleet), wire.encode(wire.Command(fl.cfg.fleet, "land", None, time.time(), "x")))
        seen = joins_seen(s, fl, 1.5)
    assert not [k for k in seen if "/intruded/" in k]  # no agent joined the intruder's mission
    with fl.ground_station(watch_state=True, listen=()) as gs:
        gs.wait(lambda: set(fl.cfg.robot_ids) <= set(gs.states), 10)
        time.sleep(0.5)
        for rid in fl.cfg.robot_ids:
            assert gs.states[rid].mission != "intruded"
            assert gs.states[rid].status != "landing"


@pytest.mark.parametrize("tls", [True, False], ids=["tls-without-certificate", "plain-tcp"])
def test_a_peer_without_a_certificate_cannot_connect(secure_fleet, tls):
    fl = secure_fleet
    conf = peer_config(fl, None, tls=tls, **{"connect/timeout_ms": 3000, "connect/exit_on_failure": True})
    try:
        session = zenoh.open(conf)
    except zenoh.ZError:
        return  # refused outright
    with session:  # if open() did not fail, it must at least see and reach nobody
        assert not list(session.liveliness().get(wire.ready_key(fl.cfg.fleet), timeout=2))
        session.put(wire.goals_key(fl.cfg.fleet), goal_set(fl, "nocert"))
        assert not joins_seen(session, fl, 1.0)


def test_certs_init_command(tmp_path):
    config = write_fleet_config(tmp_path, [[0, 0, 0], [1, 0, 0]], secure=False)
    data = yaml.safe_load(config.read_text())
    data["certs"] = "pki"
    config.write_text(yaml.safe_dump(data))
    out = subprocess.run([sys.executable, "-m", "fleet.cli", "certs", "init", "--config", str(config),
                          "--host", "10.0.0.7"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    cfg = fleet_config.load(config)
    from cryptography import x509

    for name in ("r0", "r1", "ground-station"):
        cert = x509.load_pem_x509_certificate((cfg.certs / f"{name}.pem").read_bytes())
        assert cert.subject.rfc4514_string() == f"CN={name}"
        sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert "localhost" in sans.get_values_for_type(x509.DNSName)
        assert (cfg.certs / f"{name}.key").stat().st_mode & 0o077 == 0
    bad = subprocess.run([sys.executable, "-m", "fleet.cli", "certs", "init", "--robots", "r 0", "--out",
                          str(tmp_path / "x")], capture_output=True, text=True)
    assert bad.returncode == 2 and "robot id" in bad.stderr and "Traceback" not in bad.stderr
