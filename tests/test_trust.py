"""Issue 10: every message has a verifiable sender, and no message can stop the fleet.

Each attack of the issue is a test here, against real agents (the daemons of `fleet agent start`, via
groundstation.launch) on loopback: in the plain configuration those that need no key (a goal set
dated 2100, a replayed command, decisions and replies from ids outside the fleet, a goal beyond
every bound), and in the secured one (mTLS, access control, signed messages) those made with a
robot's certificate and signing key (goal sets, commands, joins, sit-outs, claims in flight and
assignment replies spoken for another robot). Malformed payloads on every key kind, signed and
unsigned, kill nothing. The keyring itself is tested without processes first.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
import yaml
import zenoh

from agent import certs, signing, transport
from agent import config as fleet_config
from fleet import wire
from groundstation.launch import REPO_CONFIGS, free_ports, launch, write_fleet_config

# Robots r0-r2 hear each other; the last one hears nobody, so that only its own agent knows its
# decision (a restarted last robot can only catch up from a reply that an attacker forged).
POSITIONS = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [20.0, 0.0, 0.0], [60.0, 0.0, 0.0]]
GOALS = np.array([[0.0, 5.0, 5.0], [10.0, 5.0, 5.0], [20.0, 5.0, 5.0], [60.0, 5.0, 5.0]])
FAKE_GOAL = [40.0, 40.0, 5.0]


def links(n: int) -> dict:
    ids = [f"r{i}" for i in range(n - 1)]
    return {"mode": "list", "links": {a: [b for b in ids if b != a] for a in ids}}


def without_replans(config):
    """The fleet config without re-plans: a restarted robot then has nothing but the catch-up
    replies to learn its goal from (what the forged-reply attacks aim at)."""
    data = yaml.safe_load(config.read_text())
    data["reassign"] = {"on_loss": False, "on_join": False}
    config.write_text(yaml.safe_dump(data, sort_keys=False))
    return config


def wait_until(pred, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = pred()
        if got:
            return got
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def states(fl, seconds: float = 0.6) -> dict[str, wire.State]:
    with fl.ground_station(watch_state=True, listen=()) as gs:
        want = {r for r, p in fl.procs.items() if p.poll() is None}
        gs.wait(lambda: want <= set(gs.states), 5.0)
        time.sleep(seconds)
        return dict(gs.states)


def reasons(st: wire.State) -> dict:
    return st.info["counters"]["invalid_by_reason"]


def mission(gs, n: int, mission_id: str | None = None) -> tuple[wire.GoalSet, dict]:
    g = gs.publish_goals([f"g{j}" for j in range(n)], GOALS[:n] if n == len(GOALS) else GOALS[[0, 1, 3]],
                         mission=mission_id)
    return g, gs.collect(g, set(gs.cfg.robot_ids), 20)


def assert_right(rep: dict, n: int) -> None:
    """Everyone decided, on the goal in front of it (the optimum), where it really stands."""
    assert rep["decided"] == n and not rep["conflicts"] and not rep["missing"], rep
    for row in rep["assignment"]:
        i = int(row["robot"][1:])
        assert row["goal_index"] == i, rep["assignment"]
        assert row["position"] is None or row["position"] == (POSITIONS[i] if n == 4 else POSITIONS[[0, 1, 3][i]])


def alive(fl) -> None:
    dead = {r: p.returncode for r, p in fl.procs.items() if p.poll() is not None}
    assert not dead, dead


class Attacker:
    """A Zenoh peer of the fleet. Secured: it holds robot `name`'s TLS certificate and signing keys
    (a stolen drone) and may use them for anything but speaking for another node."""

    def __init__(self, fl, name: str | None):
        self.cfg = fl.cfg
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps(fl.cfg.endpoints()))
        self.keys = None
        # It listens, so that a restarted agent (told of it by gossip) connects to it and queries it.
        conf.insert_json5("listen/endpoints", json.dumps([f"{'tls' if name else 'tcp'}/127.0.0.1:{free_ports(1)[0]}"]))
        if name is not None:
            folder = fl.cfg.certs
            conf.insert_json5("transport/link/tls", json.dumps({
                "root_ca_certificate": str(folder / "ca.pem"), "enable_mtls": True,
                "connect_certificate": str(folder / f"{name}.pem"), "connect_private_key": str(folder / f"{name}.key"),
                "listen_certificate": str(folder / f"{name}.pem"), "listen_private_key": str(folder / f"{name}.key")}))
            self.keys = signing.Keyring(fl.cfg, name)
        self.session = zenoh.open(conf)
        wait_until(lambda: len(list(self.session.liveliness().get(wire.ready_key(fl.cfg.fleet), timeout=2)))
                   >= len(fl.cfg.robot_ids) - 1, 15, "the attacker to see the fleet")

    def put(self, key: str, payload: bytes, attachment: bytes | None = None, sign: bool = True) -> None:
        if attachment is None and sign and self.keys is not None:
            attachment = self.keys.attach(key, payload)  # its own name: the key names another robot
        self.session.put(key, payload, attachment=attachment)

    def close(self):
        self.session.close()


# ---------------------------------------------------------------------------- the keyring alone

@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("pki")
    config = write_fleet_config(tmp, POSITIONS[:3], secure=True)
    return fleet_config.load(config)


def test_tags_and_signatures_name_their_sender_and_cover_key_and_payload(pki):
    r0, r1, gs = (signing.Keyring(pki, n) for n in ("r0", "r1", "ground-station"))
    key, payload = wire.round_key(pki.fleet, "m1", 1, "r0"), b"x" * 1200
    att = r0.attach(key, payload)
    r1.check(key, payload, att, "r0")
    gs.check(key, payload, att, "r0")  # a broadcast is tagged for every node
    for k, p, a, sender, reason in [
            (key, payload + b"!", att, "r0", "bad_signature"),  # payload changed
            (wire.round_key(pki.fleet, "m1", 2, "r0"), payload, att, "r0", "bad_signature"),  # replayed on another key
            (wire.round_key(pki.fleet, "m1", 1, "r2"), payload, att, "r2", "wrong_signer"),  # r0 speaking for r2
            (key, payload, None, "r0", "unsigned"),
            (key, payload, b"garbage", "r0", "unsigned"),
            (key, payload, att[:-3], "r0", "bad_signature")]:
        with pytest.raises(signing.SignatureError) as exc:
            r1.check(k, p, a, sender)
        assert exc.value.reason == reason
    # Naming r2 as the sender with r0's tag does not verify either.
    forged = att[:3] + bytes([2]) + b"r2" + att[4 + 2:]
    with pytest.raises(signing.SignatureError, match="bad_signature"):
        r1.check(wire.round_key(pki.fleet, "m1", 1, "r2"), payload, forged, "r2")
    # A claim in flight is for every robot; a state and a decision for the ground station only.
    for k, readers in ((wire.flight_key(pki.fleet, "r0"), (r1, gs)), (wire.state_key(pki.fleet, "r0"), (gs,)),
                       (wire.done_key(pki.fleet, "m1", "r0"), (gs,))):
        a = r0.attach(k, payload)
        for reader in readers:
            reader.check(k, payload, a, "r0")
    # Addressed to r1 (to/r1/...): r1 checks it, nobody else can.
    to_r1 = wire.round_key(pki.fleet, "m1", 1, "r0", to="r1")
    att1 = r0.attach(to_r1, payload)
    r1.check(to_r1, payload, att1, "r0")
    with pytest.raises(signing.SignatureError):
        gs.check(to_r1, payload, att1, "r0")
    # The ground station signs (Ed25519): any node can check it, a robot cannot make one.
    goals = wire.GoalSet(pki.fleet, "m1", time.time(), ("a", "b"), np.zeros((2, 3)))
    gp = wire.encode(goals)
    ga = gs.attach(wire.goals_key(pki.fleet), gp)
    r0.check(wire.goals_key(pki.fleet), gp, ga, "ground-station")
    with pytest.raises(signing.SignatureError, match="wrong_signer"):
        r1.check(wire.goals_key(pki.fleet), gp, r0.attach(wire.goals_key(pki.fleet), gp), "ground-station")
    # A re-plan carries its base's signature: another base (goals the station never sent) fails.
    r1.check_base(goals, signing.Keyring.signature_of(ga))
    moved = wire.GoalSet(pki.fleet, "m1", goals.issued_at, ("a", "b"), np.ones((2, 3)))
    with pytest.raises(signing.SignatureError, match="bad_base_signature"):
        r1.check_base(moved, signing.Keyring.signature_of(ga))
    with pytest.raises(signing.SignatureError, match="bad_base_signature"):
        r1.check_base(goals, None)


@contextlib.contextmanager
def readable(path, mode: int):
    """A private key at `mode` for the block, then back at 0600."""
    os.chmod(path, mode)
    try:
        yield
    finally:
        os.chmod(path, 0o600)


def test_keys_are_the_owners_and_certificates_chain_to_the_fleet_ca(pki, tmp_path):
    modes = signing.key_files(pki.certs)
    assert modes and all(m == 0o600 for m in modes.values()), modes
    assert {"r0.sign.key", "ground-station.sign.key", "ca.key"} <= set(modes)
    with readable(pki.certs / "r1.sign.key", 0o640), pytest.raises(fleet_config.ConfigError,
                                                                   match="readable by others.*chmod 600"):
        signing.Keyring(pki, "r1")
    with readable(pki.certs / "r1.key", 0o644), pytest.raises(fleet_config.ConfigError, match="readable by others"):
        transport.zenoh_config(pki, "r1")
    # A signing certificate of another CA (another fleet's, or made up) is refused at start.
    other = tmp_path / "other"
    certs.init(other, "other", ["r2"], "gs")
    cert = pki.certs / "r2.sign.pem"
    saved = cert.read_bytes()
    cert.write_bytes((other / "r2.sign.pem").read_bytes())
    try:
        with pytest.raises(fleet_config.ConfigError, match="not signed by the fleet CA"):
            signing.Keyring(pki, "r0")
    finally:
        cert.write_bytes(saved)
    # Signing needs the fleet's keys; it can be switched off for plain loopback.
    with pytest.raises(fleet_config.ConfigError, match="signing needs"):
        fleet_config.from_dict({"fleet": "f", "robots": ["r0"], "signing": True})
    assert signing.load(fleet_config.from_dict({"fleet": "f", "robots": ["r0"]}), "r0") is None


def test_access_control_is_built_for_the_fleet_and_a_foreign_one_refused(tmp_path):
    config = write_fleet_config(tmp_path, POSITIONS[:2], fleet="alpha", secure=True,
                                zenoh=REPO_CONFIGS / "zenoh-secure.json5")
    cfg = fleet_config.load(config)
    assert "demo" not in (REPO_CONFIGS / "zenoh-secure.json5").read_text().split("//")[0]
    zc = transport.zenoh_config(cfg, "r0")
    acl = json.loads(zc.get_json("access_control"))
    assert transport.protects(acl, cfg)
    assert wire.goals_key("alpha") in acl["rules"][0]["key_exprs"]
    # A Zenoh file that brings an access control for fleet `demo`: this fleet's keys are open.
    demo = dict(acl, rules=[dict(acl["rules"][0], key_exprs=["fleet/v2/demo/gs/goals", "fleet/v2/demo/gs/command"])])
    zfile = tmp_path / "zenoh-demo.json5"
    zfile.write_text(json.dumps({"mode": "peer", "transport": {"shared_memory": {"enabled": False}},
                                 "access_control": demo}))
    data = yaml.safe_load(config.read_text())
    data["zenoh"] = str(zfile)
    config.write_text(yaml.safe_dump(data))
    out = subprocess.run([sys.executable, "-m", "fleet.cli", "agent", "start", "--config", str(config), "--id", "r0"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out
    assert "does not keep robots off fleet alpha's ground-station keys" in out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1


# ---------------------------------------------------------------------------- plain fleet, no key needed

@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("plain")
    config = without_replans(write_fleet_config(tmp, [POSITIONS[i] for i in (0, 1, 3)], round_timeout=2.0,
                                                neighbours=links(3)))
    with launch(tmp, config=config) as fl:
        yield fl


def test_a_goal_set_dated_2100_does_not_pin_the_fleet(plain):
    fl = plain
    with fl.ground_station() as gs:
        gs.wait_ready()
        future = wire.GoalSet(fl.cfg.fleet, "m2100", 4102444800.0, ("a", "b", "c"), GOALS[[0, 1, 3]])
        gs.session.put(wire.goals_key(fl.cfg.fleet), wire.encode(future))
        time.sleep(0.5)
        g, rep = mission(gs, 3)  # before the fix: "not newer than m2100", nobody decides
    assert_right(rep, 3)
    st = states(fl)
    assert all(reasons(s).get("clock_skew", 0) >= 1 for s in st.values()), st


def test_a_replayed_or_stale_command_is_refused(plain):
    fl = plain
    with fl.ground_station() as gs:
        gs.wait_ready()
        g, rep = mission(gs, 3)
        assert_right(rep, 3)
        hold = wire.encode(wire.Command(fl.cfg.fleet, "hold", ("r0",), time.time(), "rec0"))
        gs.session.put(wire.command_key(fl.cfg.fleet), hold)  # recorded by the attacker
        wait_until(lambda: states(fl, 0.2)["r0"].status == "holding", 10, "r0 holding")
        g, rep = mission(gs, 3)  # a new goal set: r0 flies again
        assert_right(rep, 3)
        wait_until(lambda: states(fl, 0.2)["r0"].status == "flying", 10, "r0 flying")
        gs.session.put(wire.command_key(fl.cfg.fleet), hold)  # the replay
        old = wire.Command(fl.cfg.fleet, "land", None, time.time() - 120, "old1")
        gs.session.put(wire.command_key(fl.cfg.fleet), wire.encode(old))
        time.sleep(1.0)
    st = states(fl)
    assert all(s.status == "flying" for s in st.values()), {r: s.status for r, s in st.items()}
    assert st["r0"].info["counters"]["dropped"].get("replayed_command", 0) >= 1
    assert all(reasons(s).get("clock_skew", 0) >= 1 for s in st.values())


def test_decisions_from_outside_the_fleet_count_for_nothing(plain):
    fl = plain
    fleet = fl.cfg.fleet
    with fl.ground_station() as gs:
        gs.wait_ready()
        g = gs.publish_goals(["g0", "g1", "g2"], GOALS[[0, 1, 3]])
        for rid in ("r99", "intruder"):
            gs.session.put(wire.done_key(fleet, g.mission, rid), wire.encode(wire.Done(
                fleet, g.mission, rid, 0, "g0", 1.0, 0, (0.0, 0.0, 0.0), np.zeros(3, np.float32), (rid,), {})))
        rep = gs.collect(g, set(fl.cfg.robot_ids), 20)
        assert_right(rep, 3)
        assert rep["robots"] == 3 and {r["robot"] for r in rep["assignment"]} == {"r0", "r1", "r2"}
        assert gs.invalid_by_reason["unknown_sender"] >= 2


def test_an_assignment_reply_from_outside_the_fleet_is_refused(plain):
    """A reply "from" an id outside the fleet tells the restarted r2 (which nobody hears, so no
    honest reply has its goal) to fly to a made-up goal: before the fix, it flew there."""
    fl = plain
    fleet = fl.cfg.fleet
    with fl.ground_station() as gs:
        gs.wait_ready()
        g, rep = mission(gs, 3)
        assert_right(rep, 3)
        table = {"r2": {"goal": 2, "goal_id": "g2", "cost": 0.0, "goal_pos": FAKE_GOAL}}
        forged = wire.encode_assignment(fleet, "intruder", g.mission, table)
        q = gs.session.declare_queryable(wire.assignment_key(fleet, "intruder"),
                                         lambda query: query.reply(wire.assignment_key(fleet, "intruder"), forged))
        try:
            fl.kill("r2")
            fl.start("r2")
            fl.wait_ready(["r2"])
            time.sleep(1.5)  # its catch-up query times out after 1 s
        finally:
            q.undeclare()
    st = states(fl)
    assert st["r2"].goal is None and st["r2"].status == "idle", st["r2"]
    assert reasons(st["r2"]).get("unknown_sender", 0) >= 1


def test_a_goal_beyond_every_bound_is_refused_with_the_reason(plain):
    fl = plain
    with fl.ground_station() as gs:
        gs.wait_ready()
        far = np.array(GOALS[[0, 1, 3]])
        far[1, 0] = 5e6  # finite, priced (2.5e13), inside no geofence: this fleet has none
        bad = wire.GoalSet(fl.cfg.fleet, "mfar", time.time(), ("g0", "g1", "g2"), far)
        gs.session.put(wire.goals_key(fl.cfg.fleet), wire.encode(bad))  # sent past the station's checks
        seen = wait_until(lambda: (lambda st: st if all(s.status == "goal_refused" for s in st.values()) else None)(
            states(fl, 0.2)), 15, "every agent refusing the goal set")
        assert all("goal set mfar refused" in s.info.get("error", "") and "beyond" in s.info["error"]
                   for s in seen.values()), seen
        with pytest.raises(Exception, match="beyond 1e\\+06 m"):
            gs.publish_goals(["g0", "g1", "g2"], far)  # the ground station refuses it itself
        g, rep = mission(gs, 3)
    assert_right(rep, 3)
    alive(fl)


# ---------------------------------------------------------------------------- secured fleet, a robot's keys

@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("secure")
    # Not the fleet `demo`, with the shipped secure Zenoh file: before the fix, its access control
    # protected `demo` only.
    config = without_replans(write_fleet_config(tmp, POSITIONS, fleet="alpha", secure=True, round_timeout=2.0,
                                                zenoh=REPO_CONFIGS / "zenoh-secure.json5", neighbours=links(4)))
    with launch(tmp, config=config) as fl:
        att = Attacker(fl, "r0")
        try:
            yield fl, att
        finally:
            att.close()


def test_a_robot_certificate_cannot_start_a_mission_or_command_the_fleet(secure):
    fl, att = secure
    fleet = fl.cfg.fleet
    goals = wire.encode(wire.GoalSet(fleet, "intruded", time.time(), ("a", "b", "c", "d"), GOALS))
    att.put(wire.goals_key(fleet), goals)
    att.put(wire.goals_key(fleet), goals, sign=False)
    att.put(wire.command_key(fleet), wire.encode(wire.Command(fleet, "land", None, time.time(), "x1")))
    with fl.ground_station(watch_state=True, listen=()) as gs:
        time.sleep(1.5)
        gs.wait(lambda: set(fl.cfg.robot_ids) <= set(gs.states), 5)
        for rid, st in gs.states.items():
            assert st.mission != "intruded" and st.status != "landing", (rid, st)
        assert not gs.joins.get("intruded")


def test_joins_and_sit_outs_spoken_for_another_robot_are_refused(secure):
    """r1 "sits out" at the others: r0 then takes g0, which is r1's (r1 is 1 m from it, r0 10 m,
    and r0's other goal 30 m away), and nobody hears r1's claim on it: before the fix, g0 twice."""
    fl, att = secure
    fleet, mid = fl.cfg.fleet, f"mj{int(time.time())}"
    goals = np.array([[10.0, 1.0, 5.0], [-30.0, 0.0, 5.0], [20.0, 1.0, 5.0], [60.0, 1.0, 5.0]])
    with fl.ground_station() as gs:
        gs.wait_ready()
        # Just before the goal set (the first join of each robot is the one a mission keeps).
        sit_out = wire.encode(wire.Join(fleet, mid, "r1", None, True))
        att.put(wire.join_key(fleet, mid, "r1"), sit_out)
        att.put(wire.join_key(fleet, mid, "r1"), sit_out, sign=False)
        named = att.keys.attach(wire.join_key(fleet, mid, "r1"), sit_out)  # r0's tags, naming r1 as the sender
        att.put(wire.join_key(fleet, mid, "r1"), sit_out, attachment=named[:3] + bytes([2]) + b"r1" + named[6:])
        att.put(wire.join_key(fleet, mid, "r2"), wire.encode(wire.Join(fleet, mid, "r2", (40.0, 40.0, 0.0), False)))
        time.sleep(0.05)
        g = gs.publish_goals([f"g{j}" for j in range(4)], goals, mission=mid)
        rep = gs.collect(g, set(fl.cfg.robot_ids), 20)
    assert rep["decided"] == 4 and not rep["conflicts"] and not rep["missing"], rep
    assert {r["robot"]: r["goal"] for r in rep["assignment"]} == {"r0": "g1", "r1": "g0", "r2": "g2", "r3": "g3"}
    st = states(fl)
    for rid in ("r0", "r2"):
        got = reasons(st[rid])
        assert got.get("wrong_signer", 0) >= 1 and got.get("unsigned", 0) >= 1, (rid, got)


def test_claims_in_flight_spoken_for_other_robots_are_refused(secure):
    fl, att = secure
    fleet = fl.cfg.fleet
    with fl.ground_station() as gs:
        gs.wait_ready()
        g, rep = mission(gs, 4)
    assert_right(rep, 4)
    before = {r: reasons(s).get("bad_signature", 0) for r, s in states(fl, 0.1).items()}
    # Each robot's goal claimed at cost 0 by a neighbour that "stands on it" (r2 claims g0 and g1
    # in turn, r1 claims g2): before the fix they gave their goals up.
    t_end, k = time.monotonic() + 3.0, 0
    while time.monotonic() < t_end:
        for rid, j in (("r2", k % 2), ("r1", 2)):
            fake = wire.State(fleet, rid, time.time(), tuple(GOALS[j]), "flying", g.mission, j, f"g{j}", {}, 0.0)
            att.put(wire.flight_key(fleet, rid), wire.encode(fake))
            att.put(wire.flight_key(fleet, rid), wire.encode(fake), sign=False)
        k += 1
        time.sleep(0.1)
    st = states(fl)
    for rid, s in st.items():
        assert s.status == "flying" and s.goal_id == f"g{int(rid[1:])}", (rid, s.status, s.goal_id)
    assert reasons(st["r1"]).get("wrong_signer", 0) >= 1
    # The robots' own claims in flight (1 Hz, tagged for every robot) all verified meanwhile.
    assert all(reasons(s).get("bad_signature", 0) == before[r] for r, s in st.items()), (before, st)


def test_an_assignment_reply_spoken_for_another_robot_is_refused(secure):
    fl, att = secure
    fleet = fl.cfg.fleet
    with fl.ground_station() as gs:
        gs.wait_ready()
        g, rep = mission(gs, 4)
    assert_right(rep, 4)
    table = {"r3": {"goal": 3, "goal_id": "g3", "cost": 0.0, "goal_pos": FAKE_GOAL}}
    queryables = []
    for rid in ("r1", "r2"):  # r0's keys, answering on r1's and r2's keys (r2's unsigned)
        key, payload = wire.assignment_key(fleet, rid), wire.encode_assignment(fleet, rid, g.mission, table)
        sig = att.keys.sign(key, payload) if rid == "r1" else None
        queryables.append(att.session.declare_queryable(
            key, lambda q, key=key, payload=payload, sig=sig: q.reply(key, payload, attachment=sig)))
    try:
        fl.kill("r3")
        fl.start("r3")
        fl.wait_ready(["r3"])
        time.sleep(1.5)
    finally:
        for q in queryables:
            q.undeclare()
    st = states(fl)
    assert st["r3"].goal is None and st["r3"].status == "idle", st["r3"]
    got = reasons(st["r3"])
    assert got.get("wrong_signer", 0) >= 1 and got.get("unsigned", 0) >= 1, got


def test_malformed_payloads_on_every_key_kind_signed_or_not_kill_nothing(secure):
    """r0's keys sign garbage on r0's own keys (it passes the signature check and meets the
    decoders); unsigned and badly signed garbage goes on every robot's keys."""
    fl, att = secure
    fleet = fl.cfg.fleet
    rng = np.random.default_rng(10)
    fields = {"rows": np.arange(2, dtype=np.int32), "start": np.zeros(2, np.int32)}
    samples = [
        wire.encode(wire.Join(fleet, "mz", "r0", (1.0, 2.0, 0.0), False)),
        wire.encode(wire.Exchange(fleet, "mz", "r0", "round", 1, "dhba", fields)),
        wire.encode(wire.Exchange(fleet, "mz", "r0", "resolve", 0, "resolve", {"goal": 1, "cost": 1.0})),
        wire.encode(wire.State(fleet, "r0", time.time(), (0.0, 0.0, 0.0), "flying", "mz", 0, "g0", {}, 1.0)),
        wire.encode(wire.GoalSet(fleet, "mz", time.time(), ("a",), np.zeros((1, 3)))),
    ]

    def keys(rid: str) -> list[str]:
        return [wire.join_key(fleet, "mz", rid), wire.round_key(fleet, "mz", 1, rid),
                wire.round_key(fleet, "mz", 1, rid, to="r1"), wire.claim_key(fleet, "mz", 0, rid),
                wire.done_key(fleet, "mz", rid), wire.state_key(fleet, rid), wire.flight_key(fleet, rid),
                wire.replan_key(fleet, rid)]

    def mutate(p: bytes) -> bytes:
        b = bytearray(p)
        what = rng.integers(5)
        if what == 0 and b:
            b[rng.integers(len(b))] ^= 1 << int(rng.integers(8))
        elif what == 1:
            b = b[:rng.integers(len(b) + 1)]
        elif what == 2:
            b = bytearray(rng.bytes(int(rng.integers(1, 200))))
        elif what == 3:  # a valid map with a field of the wrong type
            d = msgpack.unpackb(p)
            d[list(d)[int(rng.integers(len(d)))]] = [None, "x", 1e308, -1, {}][int(rng.integers(5))]
            b = bytearray(msgpack.packb(d))
        return bytes(b)

    sent = 0
    for i in range(400):
        payload = mutate(samples[i % len(samples)])
        if i % 2:
            key = keys("r0")[i % 8]
            att.put(key, payload)  # validly signed by r0
        else:
            key = keys(f"r{1 + i % 3}")[i % 8]
            att.put(key, payload, sign=i % 4 == 0)  # for another robot: unsigned or wrong signer
        sent += 1
        if i % 50 == 49:
            time.sleep(0.05)
    time.sleep(0.5)
    with fl.ground_station() as gs:
        gs.wait_ready()
        g, rep = mission(gs, 4)
    assert_right(rep, 4)
    alive(fl)
    st = states(fl)
    got = reasons(st["r1"])
    assert sum(got.values()) >= 100 and {"unsigned", "wrong_signer"} <= set(got), got


def test_a_forged_liveliness_token_cannot_keep_a_robot_from_starting(secure):
    """Any fleet certificate may declare `alive/r2`; with signing, a restarting r2 asks for a reply
    signed with its own key before it believes another r2 runs, and starts."""
    fl, att = secure
    fl.kill("r2")
    wait_until(lambda: not list(att.session.liveliness().get(wire.alive_key(fl.cfg.fleet, "r2"), timeout=1)), 15,
               "r2's token to go")
    token = att.session.liveliness().declare_token(wire.alive_key(fl.cfg.fleet, "r2"))
    try:
        time.sleep(0.5)
        fl.start("r2")
        fl.wait_ready(["r2"], timeout=30)
    finally:
        token.undeclare()
    assert "nobody answers for it with its key: a forged token" in fl.log("r2")
    alive(fl)


def test_agents_stop_cleanly_after_the_attacks(secure):
    fl, _ = secure
    codes = fl.stop()
    assert all(c == 0 for c in codes.values()), codes
    for rid in fl.cfg.robot_ids:
        assert "Traceback" not in fl.log(rid), fl.log(rid)[-3000:]
