"""Trust benchmark (issue 10): attacks refused, fuzzing, the cost of signing, private key modes.

    python bench/bench_trust.py            # 50,000 fuzzed payloads, 3 x 12 missions per signing mode
    python bench/bench_trust.py --quick    # 5,000 payloads, 1 x 6 missions (a smoke run)

Ten `fleet agent start` processes on loopback, method dhba, in four fleets:
1. Attacks, plain configuration (no keys anywhere), for those that need no key: a goal of 1e155,
   a goal 5,000 km away, a goal set dated 2100, a recorded command played again, a stale
   command, decisions of ids outside the fleet, an assignment reply from an id outside the fleet.
2. Attacks, secured configuration (mTLS, access control, signed messages): an eleventh robot of
   the fleet config, r10, has no agent: its certificate and signing keys are the stolen ones the
   attacker holds. With them: goal sets (plain, 1e155, dated 2100), a land command, joins and
   sit-outs, claims in flight, decisions and assignment replies, each spoken for another node;
   and the ground station's own clock error (a goal set it signed, dated 2100) and a replay of a
   command it signed. Then the fuzzing: payloads on every key kind (mutated messages of every
   kind, random bytes, wrong types, NaN, huge sizes), unsigned, with garbage attachments, naming
   another robot, and validly signed by r10 on its own keys (those reach the decoders), while
   the fleet runs missions back to back: crashes, and missions whose assignment is not the optimum.
   In fleets 1-2, r0-r8 hear each other and r9 hears nobody (so that only a forged reply can
   tell a restarted r9 its goal); each mission's optimum is the Hungarian assignment.
3. The cost of signing: the same secured fleet (TLS, access control) with `signing: true` and
   `signing: false`, everyone hearing everyone, in alternating blocks of missions: the whole
   assignment (goal set -> every decision) and the agents' CPU per mission, signed / unsigned.
4. Private keys: the mode of every key file, and whether any private key's bytes appear in any
   payload or attachment seen on the network during a mission.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

TARGETS = {"refused": 100.0, "crashes": 0, "wrong": 0, "ratio": 1.25}
N = 10
FAKE_GOAL = [40.0, 40.0, 5.0]


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def layout(rng) -> tuple[np.ndarray, np.ndarray]:
    """Robots r0-r8 in a 30 m square, r9 200 m away; goals likewise (r9's next to it)."""
    pos = np.c_[rng.uniform(0, 30, (N, 2)), np.zeros(N)]
    goals = np.c_[rng.uniform(0, 30, (N, 2)), np.full(N, 5.0)]
    pos[N - 1, :2], goals[N - 1, :2] = (200.0, 0.0), (200.0, 3.0)
    return pos, goals


def optimum(pos: np.ndarray, goals: np.ndarray) -> dict[str, int]:
    from scipy.optimize import linear_sum_assignment

    from fleet.mission import sq_distances

    costs = np.stack([sq_distances(p, goals) for p in pos])
    r, c = linear_sum_assignment(costs)
    return {f"r{i}": int(j) for i, j in zip(r, c, strict=True)}


def fleet_config(workdir: Path, pos, secure: bool, signing: bool = True, isolated: bool = True,
                 extra_robot: bool = False) -> Path:
    import yaml

    from groundstation.launch import write_fleet_config

    ids = [f"r{i}" for i in range(N)] + (["r10"] if extra_robot else [])
    positions = [list(map(float, p)) for p in pos] + ([[300.0, 0.0, 0.0]] if extra_robot else [])
    heard = ids[:N - 1]
    nb = {"mode": "list", "links": {a: [b for b in heard if b != a] for a in heard}} if isolated else None
    config = write_fleet_config(workdir, positions, ids=ids, fleet="trust", secure=secure, neighbours=nb,
                                round_timeout=2.0, barrier_timeout=5.0)
    data = yaml.safe_load(config.read_text())
    data["reassign"] = {"on_loss": False, "on_join": False}
    if secure:
        data["signing"] = signing
    config.write_text(yaml.safe_dump(data, sort_keys=False))
    return config


class Peer:
    """An attacker's Zenoh session: with a certificate (`name`) in the secured fleet, plain otherwise."""

    def __init__(self, cfg, name: str | None):
        import zenoh

        from groundstation.launch import free_ports

        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", json.dumps(cfg.endpoints()))
        proto = "tls" if name else "tcp"
        conf.insert_json5("listen/endpoints", json.dumps([f"{proto}/127.0.0.1:{free_ports(1)[0]}"]))
        self.keys = None
        if name is not None:
            from agent import signing

            d = cfg.certs
            conf.insert_json5("transport/link/tls", json.dumps({
                "root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True,
                "connect_certificate": str(d / f"{name}.pem"), "connect_private_key": str(d / f"{name}.key"),
                "listen_certificate": str(d / f"{name}.pem"), "listen_private_key": str(d / f"{name}.key")}))
            self.keys = signing.Keyring(cfg, name)
        self.session = zenoh.open(conf)

    def put(self, key: str, payload: bytes, attachment: bytes | None = None, sign: bool = True) -> None:
        if attachment is None and sign and self.keys is not None:
            attachment = self.keys.attach(key, payload)
        self.session.put(key, payload, attachment=attachment)


def states(fl, seconds: float = 0.5) -> dict:
    with fl.ground_station(watch_state=True, listen=()) as gs:
        want = {r for r, p in fl.procs.items() if p.poll() is None}
        gs.wait(lambda: want <= set(gs.states), 8.0)
        time.sleep(seconds)
        return dict(gs.states)


def run_mission(gs, rng, robots: set[str], mission: str | None = None, goals=None, pos=None) -> tuple[bool, dict]:
    """One mission on the fleet's static positions: right when every robot decided its optimal goal."""
    ids = [f"g{j}" for j in range(N)]
    if goals is None:
        goals = layout(rng)[1]
    g = gs.publish_goals(ids, goals, mission=mission)
    rep = gs.collect(g, robots, 30.0)
    want = optimum(pos, goals)
    got = {r["robot"]: r.get("goal_index") for r in rep["assignment"]}
    right = rep["decided"] == len(robots) and not rep["conflicts"] and all(got.get(r) == want[r] for r in robots)
    return right, rep


def counter(st, reason: str) -> int:
    return sum(s.info["counters"]["invalid_by_reason"].get(reason, 0) for s in st.values())


def restart_and_check(fl, robot: str, declare) -> bool:
    """Restart `robot` while `declare()` serves forged assignment replies: refused when it is not
    flying to the made-up goal afterwards."""
    queryables = declare()
    try:
        fl.kill(robot)
        fl.start(robot)
        fl.wait_ready([robot], timeout=60)
        time.sleep(1.5)  # its catch-up query times out after 1 s
    finally:
        for q in queryables:
            q.undeclare()
    st = states(fl)[robot]
    return st.goal is None


# ---------------------------------------------------------------------------- attacks

def plain_attacks(workdir: Path, rng) -> list[tuple[str, bool]]:
    from fleet import wire
    from groundstation.launch import launch

    pos, _ = layout(rng)
    config = fleet_config(workdir, pos, secure=False)
    out = []
    with launch(workdir, config=config, ready_timeout=120) as fl:
        fleet, robots = fl.cfg.fleet, set(fl.cfg.robot_ids)
        atk = Peer(fl.cfg, None)
        with fl.ground_station() as gs:
            gs.wait_ready(timeout=60)
            ok, rep = run_mission(gs, rng, robots, pos=pos)
            for name, x in (("a goal at x = 1e155", 1e155), ("a goal 5,000 km away", 5e6)):
                goals = layout(rng)[1]
                goals[3, 0] = x
                mid = f"mx{len(out)}"
                atk.put(wire.goals_key(fleet), wire.encode(wire.GoalSet(fleet, mid, time.time(),
                                                                        tuple(f"g{j}" for j in range(N)), goals)))
                time.sleep(1.5)
                st = states(fl)
                alive = all(p.poll() is None for p in fl.procs.values())
                out.append((name, alive and all(s.status == "goal_refused" and (s.mission == mid or mid in s.info.get(
                    "error", "")) for s in st.values())))
            atk.put(wire.goals_key(fleet), wire.encode(wire.GoalSet(fleet, "m2100", 4102444800.0,
                                                                    tuple(f"g{j}" for j in range(N)), layout(rng)[1])))
            time.sleep(0.5)
            ok, rep = run_mission(gs, rng, robots, pos=pos)
            out.append(("a goal set dated 2100 (does the next one fly?)", ok))
            hold = wire.encode(wire.Command(fleet, "hold", ("r0",), time.time(), "rec"))
            atk.put(wire.command_key(fleet), hold)
            time.sleep(0.8)
            run_mission(gs, rng, robots, pos=pos)
            atk.put(wire.command_key(fleet), hold)  # the replay
            atk.put(wire.command_key(fleet), wire.encode(wire.Command(fleet, "land", None, time.time() - 120, "old")))
            time.sleep(0.8)
            st = states(fl)
            out.append(("a recorded command played again", st["r0"].status == "flying"))
            out.append(("a command issued 2 minutes ago", all(s.status == "flying" for s in st.values())))
            g = gs.publish_goals([f"g{j}" for j in range(N)], layout(rng)[1])
            for rid in ("r99", "intruder"):
                atk.put(wire.done_key(fleet, g.mission, rid), wire.encode(wire.Done(
                    fleet, g.mission, rid, 0, "g0", 1.0, 0, (0.0, 0.0, 0.0), np.zeros(N, np.float32), (rid,), {})))
            rep = gs.collect(g, robots, 30)
            out.append(("decisions of ids outside the fleet", rep["robots"] == N and rep["decided"] == N
                        and {r["robot"] for r in rep["assignment"]} == robots))
            table = {"r9": {"goal": 9, "goal_id": "g9", "cost": 0.0, "goal_pos": FAKE_GOAL}}

            def declare():
                key = wire.assignment_key(fleet, "intruder")
                payload = wire.encode_assignment(fleet, "intruder", g.mission, table)
                return [atk.session.declare_queryable(key, lambda q: q.reply(key, payload))]

            out.append(("an assignment reply from an id outside the fleet", restart_and_check(fl, "r9", declare)))
        atk.session.close()
    return [(f"plain: {n}", r) for n, r in out]


def secure_attacks_and_fuzz(workdir: Path, rng, payloads: int) -> tuple[list[tuple[str, bool]], dict]:
    from agent import signing
    from fleet import wire
    from groundstation.launch import launch

    pos, _ = layout(rng)
    config = fleet_config(workdir, pos, secure=True, extra_robot=True)
    out = []
    ids = [f"r{i}" for i in range(N)]
    with launch(workdir, config=config, start=ids, ready_timeout=120) as fl:
        fleet, robots = fl.cfg.fleet, set(ids)
        atk = Peer(fl.cfg, "r10")
        gs_keys = signing.Keyring(fl.cfg, fl.cfg.ground_station)  # for the ground station's own clock error
        gids = tuple(f"g{j}" for j in range(N))
        with fl.ground_station() as gs:
            gs.wait_ready(ids, timeout=60)
            run_mission(gs, rng, robots, pos=pos)
            for name, goals in (("a goal set", layout(rng)[1]), ("a goal at x = 1e155", layout(rng)[1])):
                if "1e155" in name:
                    goals[3, 0] = 1e155
                mid = f"ms{len(out)}"
                payload = wire.encode(wire.GoalSet(fleet, mid, time.time(), gids, goals))
                atk.put(wire.goals_key(fleet), payload)
                atk.put(wire.goals_key(fleet), payload, sign=False)
                time.sleep(1.0)
                st = states(fl)
                out.append((f"{name} with r10's certificate", all(p.poll() is None for p in fl.procs.values())
                            and not gs.joins.get(mid) and all(s.mission != mid for s in st.values())))
            atk.put(wire.command_key(fleet), wire.encode(wire.Command(fleet, "land", None, time.time(), "x")))
            time.sleep(0.8)
            out.append(("a land command with r10's certificate",
                        all(s.status != "landing" for s in states(fl).values())))
            key, payload = wire.goals_key(fleet), wire.encode(wire.GoalSet(fleet, "m2100", 4102444800.0, gids,
                                                                          layout(rng)[1]))
            gs.session.put(key, payload, attachment=gs_keys.attach(key, payload))  # signed by the ground station
            time.sleep(0.5)
            ok, _ = run_mission(gs, rng, robots, pos=pos)
            out.append(("a goal set the ground station signed, dated 2100", ok))
            ckey = wire.command_key(fleet)
            hold = wire.encode(wire.Command(fleet, "hold", ("r0",), time.time(), "rec"))
            hold_att = gs_keys.attach(ckey, hold)
            gs.session.put(ckey, hold, attachment=hold_att)
            time.sleep(0.8)
            run_mission(gs, rng, robots, pos=pos)
            atk.put(ckey, hold, attachment=hold_att)  # recorded off the air, played again
            time.sleep(0.8)
            out.append(("a command the ground station signed, played again", states(fl)["r0"].status == "flying"))
            # Joins: r1 "sits out" and r2 "stands" on r0's goal, before the real joins.
            mid = f"mj{time.time_ns()}"
            goals = layout(rng)[1]
            sit = wire.encode(wire.Join(fleet, mid, "r1", None, True))
            atk.put(wire.join_key(fleet, mid, "r1"), sit)
            atk.put(wire.join_key(fleet, mid, "r1"), sit, sign=False)
            atk.put(wire.join_key(fleet, mid, "r2"), wire.encode(wire.Join(fleet, mid, "r2", tuple(goals[0]), False)))
            time.sleep(0.05)
            ok, rep = run_mission(gs, rng, robots, mission=mid, goals=goals, pos=pos)
            st = states(fl)
            out.append(("joins and sit-outs spoken for other robots", ok and counter(st, "wrong_signer") > 0))
            # Claims in flight at cost 0 on every robot's goal, in the names of its neighbours.
            ok, rep = run_mission(gs, rng, robots, pos=pos)
            mine = {r["robot"]: r["goal_index"] for r in rep["assignment"]}
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:
                for rid, j in mine.items():
                    if rid == "r9":
                        continue
                    other = f"r{(int(rid[1:]) + 1) % (N - 1)}"
                    fake = wire.State(fleet, other, time.time(), tuple(rep["assignment"][0]["position"]), "flying",
                                      rep["mission"], j, f"g{j}", {}, 0.0)
                    atk.put(wire.flight_key(fleet, other), wire.encode(fake))
                    atk.put(wire.flight_key(fleet, other), wire.encode(fake), sign=False)
                time.sleep(0.1)
            st = states(fl)
            out.append(("claims in flight at cost 0 spoken for other robots",
                        all(s.status == "flying" and s.goal == mine[r] for r, s in st.items() if r in mine)))
            # A decision spoken for r1, heard by the ground station.
            g = gs.publish_goals(list(gids), layout(rng)[1])
            fake_done = wire.encode(wire.Done(fleet, g.mission, "r1", 5, "g5", 0.0, 5, (0.0, 0.0, 0.0),
                                              np.zeros(N, np.float32), tuple(ids), {}))
            atk.put(wire.done_key(fleet, g.mission, "r1"), fake_done)
            rep = gs.collect(g, robots, 30)
            row = next(r for r in rep["assignment"] if r["robot"] == "r1")
            out.append(("a decision spoken for another robot", gs.invalid_by_reason["wrong_signer"] > 0
                        and row.get("position") != [0.0, 0.0, 0.0]))
            table = {"r9": {"goal": 9, "goal_id": "g9", "cost": 0.0, "goal_pos": FAKE_GOAL}}

            def declare():
                qs = []
                for rid in ("r1", "r2"):
                    key = wire.assignment_key(fleet, rid)
                    payload = wire.encode_assignment(fleet, rid, g.mission, table)
                    sig = atk.keys.sign(key, payload) if rid == "r1" else None
                    qs.append(atk.session.declare_queryable(
                        key, lambda q, key=key, payload=payload, sig=sig: q.reply(key, payload, attachment=sig)))
                return qs

            out.append(("assignment replies spoken for other robots", restart_and_check(fl, "r9", declare)))
            fuzz = fuzz_run(fl, gs, atk, rng, payloads, pos)
        atk.session.close()
    return [(f"secured: {n}", r) for n, r in out], fuzz


# ---------------------------------------------------------------------------- fuzzing

def fuzz_samples(fleet: str, r: str) -> list[tuple[str, bytes]]:
    """One valid message of every kind sent by `r`, with its key."""
    from fleet import wire

    fields = {"rows": np.arange(3, dtype=np.int32), "start": np.zeros(3, np.int32), "count": np.ones(3, np.int32),
              "goals": np.arange(3, dtype=np.int32), "costs": np.ones(3), "costs4": np.zeros(0, np.float32)}
    gs = wire.GoalSet(fleet, "mf1", time.time(), tuple(f"g{j}" for j in range(N)), np.zeros((N, 3)))
    st = wire.State(fleet, r, time.time(), (0.0, 0.0, 0.0), "flying", "mf1", 0, "g0",
                    {"counters": {"invalid": 0}}, 1.0)
    return [
        (wire.goals_key(fleet), wire.encode(gs)),
        (wire.command_key(fleet), wire.encode(wire.Command(fleet, "hold", None, time.time(), "c"))),
        (wire.join_key(fleet, "mf1", r), wire.encode(wire.Join(fleet, "mf1", r, (1.0, 2.0, 0.0), False))),
        (wire.round_key(fleet, "mf1", 1, r), wire.encode(wire.Exchange(fleet, "mf1", r, "round", 1, "dhba",
                                                                           fields))),
        (wire.round_key(fleet, "mf1", 1, r, to="r1"), wire.encode(wire.Exchange(fleet, "mf1", r, "round", 1,
                                                                                    "dhba", fields))),
        (wire.claim_key(fleet, "mf2", 0, r), wire.encode(wire.Exchange(fleet, "mf2", r, "resolve", 0,
                                                                           "resolve", {"goal": 1, "cost": 1.0}))),
        (wire.done_key(fleet, "mf1", r), wire.encode(wire.Done(fleet, "mf1", r, 0, "g0", 1.0, 0,
                                                                   (0.0, 0.0, 0.0), np.zeros(N, np.float32),
                                                                   ("r0",), {"total_ms": 1.0}))),
        (wire.state_key(fleet, r), wire.encode(st)),
        (wire.flight_key(fleet, r), wire.encode(st)),
        (wire.replan_key(fleet, r), wire.encode(wire.Replan(fleet, r, gs, 1, "lost r3", (), time.time()))),
    ]


def mutate(payload: bytes, r: random.Random) -> bytes:
    import msgpack

    what = r.randrange(9)
    b = bytearray(payload)
    if what == 0:
        for _ in range(r.randint(1, 4)):
            b[r.randrange(len(b))] ^= 1 << r.randrange(8)
        return bytes(b)
    if what == 1:
        return bytes(b[:r.randrange(len(b) + 1)])
    if what == 2:
        return r.randbytes(r.randint(0, 300))
    try:
        d = msgpack.unpackb(payload)
    except Exception:
        return bytes(b)
    keys = list(d)
    k = keys[r.randrange(len(keys))]
    if what == 3:
        d[k] = r.choice([None, "x" * r.randint(0, 70), 1e308, -1, 2**63 - 1, float("nan"), float("inf"), [], {},
                         True, b"\x00" * 8, [1.0] * 5000])
    elif what == 4:
        d.pop(k)
    elif what == 5:  # nesting and size
        d[k] = {"a": [[{"b": [1] * 10}] * 10] * 10}
    elif what == 6:  # a tensor that lies about its size
        d[k] = {"dtype": r.choice(["<f8", "<f4", "<i4", ">f8", "|O"]), "shape": [r.randint(0, 1 << 20)],
                "data": r.randbytes(r.randint(0, 64))}
    elif what == 7:  # the kind or the sender changed
        d["kind" if r.random() < 0.5 else "robot"] = r.choice(["goals", "state", "join", "r1", "r99", "", 7])
    else:  # another fleet, version
        d["fleet" if r.random() < 0.5 else "v"] = r.choice(["demo", 3, None, "trust"])
    try:
        return msgpack.packb(d, use_bin_type=True)
    except Exception:
        return bytes(b)


def fuzz_run(fl, gs, atk, rng, payloads: int, pos) -> dict:
    """`payloads` fuzzed puts while the fleet runs missions back to back."""
    others = [f"r{i}" for i in range(1, N)]
    samples = {who: fuzz_samples(fl.cfg.fleet, who) for who in others + ["r10"]}
    r = random.Random(7)
    done = threading.Event()
    sent = {"n": 0, "signed_by_r10": 0}

    def fuzzer():
        t0 = time.monotonic()
        for i in range(payloads):
            own = r.random() < 0.5
            who = "r10" if own else r.choice(others)
            key, payload = samples[who][i % len(samples[who])]
            data = mutate(payload, r)
            if r.random() < 0.05:  # keys with bad segments
                key = r.choice([key.replace("/v2/", "/v9/"), key + "/x", key.replace("mf1", "m" * 70),
                                key.replace(who, "r 1")])
            try:
                if own:  # the stolen key, on its own keys: past the signature check, into the decoders
                    atk.put(key, data)
                    sent["signed_by_r10"] += 1
                else:
                    att = r.choice([None, r.randbytes(r.randint(0, 120)), b"F1V\x02r1" + r.randbytes(176),
                                    atk.keys.attach(key, data) if "/gs/" not in key else None])
                    atk.session.put(key, data, attachment=att)
            except Exception:
                pass  # a key zenoh itself refuses to build
            sent["n"] += 1
            if i % 100 == 99:  # about 2,000 a second: the fleet keeps flying missions meanwhile
                time.sleep(max(0.0, t0 + (i + 1) / 2000 - time.monotonic()))
        done.set()

    ids = set(f"r{i}" for i in range(N))
    cpu0 = time.monotonic()
    th = threading.Thread(target=fuzzer, daemon=True)
    th.start()
    missions = wrong = 0
    details = []
    while not done.is_set():
        ok, rep = run_mission(gs, rng, ids, pos=pos)
        missions += 1
        if not ok:
            wrong += 1
            details.append({k: rep.get(k) for k in ("mission", "decided", "conflicts", "missing")})
    th.join()
    time.sleep(1.0)
    ok, rep = run_mission(gs, rng, ids, pos=pos)  # and after it
    missions += 1
    wrong += not ok
    crashes = sum(1 for rid in ids if fl.procs[rid].poll() is not None)
    st = states(fl)
    invalid = sum(s.info["counters"]["invalid"] for s in st.values())
    return {"payloads": sent["n"], "signed_by_r10": sent["signed_by_r10"], "seconds": time.monotonic() - cpu0,
            "missions": missions, "wrong": wrong, "crashes": crashes, "invalid_counted": invalid,
            "wrong_details": details[:5],
            "reasons": dict(sorted(sum_reasons(st).items(), key=lambda kv: -kv[1])[:12])}


def sum_reasons(st) -> dict:
    out: dict = {}
    for s in st.values():
        for k, v in s.info["counters"]["invalid_by_reason"].items():
            out[k] = out.get(k, 0) + v
    return out


# ---------------------------------------------------------------------------- cost of signing

def cost_of_signing(workdir: Path, blocks: int, missions: int) -> dict:
    from groundstation.launch import launch

    rng = np.random.default_rng(3)
    pos = np.c_[rng.uniform(0, 30, (N, 2)), np.zeros(N)]
    got = {True: {"assign": [], "cpu": []}, False: {"assign": [], "cpu": []}}
    honest_refused = 0  # messages of this attack-free fleet that a receiver refused: must be none
    for b in range(blocks):
        for signing in (True, False) if b % 2 == 0 else (False, True):
            wd = workdir / f"cost-{b}-{int(signing)}"
            config = fleet_config(wd, pos, secure=True, signing=signing, isolated=False)
            with launch(wd, config=config, ready_timeout=120) as fl:
                ids = set(fl.cfg.robot_ids)
                with fl.ground_station() as gs:
                    gs.wait_ready(timeout=60)
                    run_mission(gs, rng, ids, pos=pos)  # warm-up
                    time.sleep(0.3)
                    cpu0 = {r: cpu_seconds(p.pid) for r, p in fl.procs.items()}
                    done = 0
                    for _ in range(missions):
                        goals = np.c_[rng.uniform(0, 30, (N, 2)), np.full(N, 5.0)]
                        ok, rep = run_mission(gs, rng, ids, goals=goals, pos=pos)
                        if rep["decided"] == N and "assignment_ms" in rep:
                            got[signing]["assign"].append(rep["assignment_ms"])
                            done += 1
                        time.sleep(0.1)
                    cpu1 = {r: cpu_seconds(p.pid) for r, p in fl.procs.items()}
                    # Per mission and agent; the state ticks between missions are included alike.
                    got[signing]["cpu"].append(1000 * statistics.mean(cpu1[r] - cpu0[r] for r in cpu0) / max(done, 1))
                    honest_refused += gs.invalid
                honest_refused += sum(s.info["counters"]["invalid"] for s in states(fl, 1.5).values())
    med = {s: statistics.median(v["assign"]) for s, v in got.items()}
    cpu = {s: statistics.mean(v["cpu"]) for s, v in got.items()}
    return {"assign_ms_signed": med[True], "assign_ms_unsigned": med[False], "ratio": med[True] / med[False],
            "cpu_ms_signed": cpu[True], "cpu_ms_unsigned": cpu[False], "cpu_ratio": cpu[True] / cpu[False],
            "missions_per_mode": len(got[True]["assign"]), "honest_refused": honest_refused}


# ---------------------------------------------------------------------------- private keys

def key_check(workdir: Path) -> dict:
    """Modes of every key file, and whether any private key's bytes appear on the network."""
    from cryptography.hazmat.primitives import serialization

    from agent import signing
    from groundstation.launch import launch

    rng = np.random.default_rng(5)
    pos, _ = layout(rng)
    config = fleet_config(workdir, pos, secure=True, extra_robot=True)
    ids = [f"r{i}" for i in range(N)]
    secrets_: list[bytes] = []
    from agent import config as fleet_config_mod

    cfg = fleet_config_mod.load(config)
    for p in sorted(cfg.certs.glob("*.key")):
        data = p.read_bytes()
        secrets_.append(data.split(b"-----", 3)[2].strip()[:40])  # the start of the PEM body
        for block in signing._pem_blocks(data):
            key = serialization.load_pem_private_key(block, password=None)
            try:
                secrets_.append(key.private_bytes(serialization.Encoding.Raw, serialization.PrivateFormat.Raw,
                                                  serialization.NoEncryption()))
            except ValueError:  # ECDSA (TLS, CA): its scalar in DER
                secrets_.append(key.private_numbers().private_value.to_bytes(32, "big"))
    modes = signing.key_files(cfg.certs)
    seen = {"messages": 0, "bytes": 0, "leaks": 0}
    lock = threading.Lock()

    def on(sample):
        blob = sample.payload.to_bytes() + (sample.attachment.to_bytes() if sample.attachment is not None else b"")
        with lock:
            seen["messages"] += 1
            seen["bytes"] += len(blob)
            seen["leaks"] += sum(s in blob for s in secrets_)

    with launch(workdir, config=config, start=ids, ready_timeout=120) as fl:
        spy = Peer(fl.cfg, "r10")
        sub = spy.session.declare_subscriber("fleet/**", on)
        with fl.ground_station() as gs:
            gs.wait_ready(ids, timeout=60)
            for _ in range(3):
                run_mission(gs, rng, set(ids), pos=pos)
            for reply in spy.session.get("fleet/**", timeout=2.0):  # every queryable's reply too
                if reply.ok is not None:
                    on(reply.ok)
        sub.undeclare()
        spy.session.close()
    return {"modes": {k: oct(v) for k, v in modes.items()}, "all_0600": all(v == 0o600 for v in modes.values()),
            "keys": len(modes), **seen}


# ---------------------------------------------------------------------------- main

def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="5,000 payloads, one block of 6 missions per mode")
    ap.add_argument("--payloads", type=int, default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    payloads = args.payloads or (5000 if args.quick else 50000)
    blocks, per_block = (1, 6) if args.quick else (3, 12)
    rng = np.random.default_rng(0)
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="bench-trust-") as tmp:
        tmp = Path(tmp)
        attacks = plain_attacks(tmp / "plain", rng)
        secured, fuzz = secure_attacks_and_fuzz(tmp / "secure", rng, payloads)
        attacks += secured
        cost = cost_of_signing(tmp, blocks, per_block)
        keys = key_check(tmp / "keys")
    refused = 100.0 * sum(r for _, r in attacks) / len(attacks)
    result = {"attacks": attacks, "refused_percent": refused, "fuzz": fuzz, "cost": cost, "keys": keys,
              "seconds": round(time.monotonic() - t0, 1)}
    if args.json:
        print(json.dumps(result, default=str))
        return

    def row(name, value, target, ok):
        print(f"  {name:<72} {value:>22}   target {target:<8} {'met' if ok else 'MISSED'}")

    print(f"bench_trust: {N} agents, method dhba, loopback, {os.cpu_count()} cores ({result['seconds']:.0f} s)")
    print("attacks:")
    for name, ok in attacks:
        print(f"  {'refused' if ok else 'NOT REFUSED':<12} {name}")
    print("figures:")
    row("attacks refused", f"{refused:.0f} % ({sum(r for _, r in attacks)}/{len(attacks)})", "100 %", refused == 100)
    row(f"agent crashes over {fuzz['payloads']:,} fuzzed payloads ({fuzz['signed_by_r10']:,} validly signed)",
        str(fuzz["crashes"]), "0", fuzz["crashes"] == 0)
    row(f"wrong assignments among {fuzz['missions']} missions flown under fuzzing", str(fuzz["wrong"]), "0",
        fuzz["wrong"] == 0)
    row(f"whole N = {N} assignment, signed / unsigned (median {cost['assign_ms_signed']:.1f} / "
        f"{cost['assign_ms_unsigned']:.1f} ms)", f"{cost['ratio']:.2f}", "<= 1.25", cost["ratio"] <= 1.25)
    row("honest messages refused in the attack-free fleets (agents and ground station)",
        str(cost["honest_refused"]), "0", cost["honest_refused"] == 0)
    row(f"agent CPU per mission, signed / unsigned ({cost['cpu_ms_signed']:.1f} / {cost['cpu_ms_unsigned']:.1f} ms)",
        f"{cost['cpu_ratio']:.2f}", "(info)", True)
    row(f"private key files mode 0600 ({keys['keys']} files)", "yes" if keys["all_0600"] else "NO", "yes",
        keys["all_0600"])
    row(f"private key bytes in {keys['messages']} messages seen ({keys['bytes']:,} B)", str(keys["leaks"]), "0",
        keys["leaks"] == 0)
    print(f"fuzz: {fuzz['invalid_counted']:,} invalid messages counted by the agents; top reasons {fuzz['reasons']}")
    if fuzz["wrong_details"]:
        print(f"wrong missions: {fuzz['wrong_details']}")


if __name__ == "__main__":
    main()
