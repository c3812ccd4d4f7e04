"""The wire format (fleet.wire) and the pure mission helpers (fleet.mission): no network."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from agent.config import Neighbours
from fleet import wire
from fleet.instances import disk_graph, generate
from fleet.methods.per_robot import ResolutionRobot, contexts, run_exchanges
from fleet.mission import diameter, neighbour_graph, sq_distances
from fleet.resolve import resolve

F, K = 32, 10


def round_msg(robot="r1", rnd=0, k=K, f=F, mission="m1"):
    rng = np.random.default_rng(0)
    fields = {"goals": rng.permutation(20)[:k].astype(np.int32), "emb": rng.normal(size=(k, f)).astype(np.float32),
              "lc": rng.normal(size=k).astype(np.float32)}
    return wire.Exchange("demo", mission, robot, "round", rnd, "dgnn", fields)


def claim_msg(rnd=0, goal=2, cost=1.0, changed=-1):
    fields = {"goal": goal, "cost": cost, "changed": changed}
    return wire.Exchange("demo", "m1", "r1", "resolve", rnd, "resolve", fields)


def same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, wire.Exchange):
        return all(same(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__)
    return a == b


def messages():
    yield wire.goals_key("demo"), wire.GoalSet("demo", "m1", 1.5, ("a", "b"), np.array([[0, 1, 2], [3, 4, 5.0]]))
    yield wire.command_key("demo"), wire.Command("demo", "land", ("r1",), 2.0, "c1")
    yield wire.command_key("demo"), wire.Command("demo", "rtl", None, 2.0, "c2")
    yield wire.state_key("demo", "r1"), wire.State("demo", "r1", 3.0, (1.0, 2.0, 3.0), "idle", None, None, None,
                                                   {"counters": {"invalid": 0}, "timings": {"rounds_ms": [1.0]}})
    yield wire.state_key("demo", "r2"), wire.State("demo", "r2", 3.0, (1.0, 2.0, 3.0), "flying", "m1", 1, "b", {},
                                                   12.25)  # a claim in flight
    yield wire.join_key("demo", "m1", "r1"), wire.Join("demo", "m1", "r1", (1.0, 2.0, 0.0), False)
    yield wire.join_key("demo", "m1", "r2"), wire.Join("demo", "m1", "r2", None, True)
    yield wire.join_key("demo", "m1", "r1"), wire.Join("demo", "m1", "r1", (1.0, 2.0, 0.0), False,
                                                       round_msg(rnd=0))
    yield wire.join_key("demo", "m1", "r1"), wire.Join("demo", "m1", "r1", (1.0, 2.0, 0.0), False, None,
                                                       ("r2", "r7"))  # a repeat at the barrier
    yield wire.round_key("demo", "m1", 3, "r1"), round_msg(rnd=3)
    yield wire.round_key("demo", "m1", 3, "r1"), wire.Exchange("demo", "m1", "r1", "round", 3, "cbaa", {
        "bids": np.array([-np.inf, -2.5]), "winners": np.array([2, 0], np.int32), "changed": 1}, True)
    yield wire.claim_key("demo", "m1", 2, "r1"), claim_msg(2, 4, 12.5, 1)
    yield wire.claim_key("demo", "m1", 0, "r1"), claim_msg(0, -1, math.inf, -1)
    yield wire.done_key("demo", "m1", "r1"), wire.Done("demo", "m1", "r1", 1, "b", 3.0, 0, (0.0, 0.0, 0.0),
                                                       np.array([0.2, 0.7], np.float32), ("r1", "r2"),
                                                       {"total_ms": 12.0, "rounds_ms": [1.0, 2.0]}, "dhba", 7)


@pytest.mark.parametrize("key,msg", list(messages()), ids=lambda v: v if isinstance(v, str) else "")
def test_every_message_round_trips(key, msg):
    back = wire.decode(key, wire.encode(msg))
    assert type(back) is type(msg)
    for field in msg.__dataclass_fields__:
        assert same(getattr(msg, field), getattr(back, field)), field
    assert wire.message_key(msg) == key if isinstance(msg, wire.Join | wire.Exchange | wire.Done) else True


def test_a_peek_at_a_mission_key_agrees_with_its_parse():
    """The agent files mission messages unread and wakes on what their keys say (wire.peek_key):
    for every mission key, broadcast or addressed, the peek names the parse's phase, mission,
    exchange and sender; other keys and junk peek as None (they are judged when read)."""
    phase = {"join": "join", "round": "round", "claim": "resolve"}
    for key, msg in messages():
        keys = [key] + ([wire.message_key(msg, to="r9")] if isinstance(msg, wire.Exchange) else [])
        for k in keys:
            parsed = wire.parse_key(k)
            if parsed.kind in phase:
                assert wire.peek_key(k) == (phase[parsed.kind], parsed.mission, parsed.round or 0, parsed.robot), k
            else:
                assert wire.peek_key(k) is None, k
    for junk in ("", "fleet", "fleet/v2/demo/mission/m1/round/x/r1", "fleet/v2/demo/mission/m1/join",
                 "fleet/v2/demo/to/r1/mission/m1/join/r2/extra", "fleet/v2/demo/mission/m1/vote/1/r1"):
        assert wire.peek_key(junk) is None, junk


def test_keys_are_versioned_and_scoped():
    assert wire.round_key("demo", "m1", 3, "r1") == "fleet/v2/demo/mission/m1/round/3/r1"
    k = wire.parse_key("fleet/v2/demo/mission/m1/resolve/2/r7")
    assert (k.kind, k.fleet, k.mission, k.round, k.robot, k.to) == ("claim", "demo", "m1", 2, "r7", None)
    k = wire.parse_key(wire.flight_key("demo", "r3"))  # a state message on the agents' own key
    assert (k.kind, k.robot) == ("state", "r3") and wire.flight_key("demo", "r3") == "fleet/v2/demo/flight/r3"
    with pytest.raises(wire.WireError) as e:
        wire.parse_key("fleet/v1/demo/gs/goals")
    assert e.value.reason == "version"


def test_exchanges_can_be_addressed_to_one_neighbour():
    """Neighbour-scoped traffic: an addressed exchange sits under to/<receiver>, which only that
    robot subscribes to (wire.addressed_keys); decisions are under done/, which agents do not hear."""
    key = wire.round_key("demo", "m1", 3, "r1", to="r4")
    assert key == "fleet/v2/demo/to/r4/mission/m1/round/3/r1"
    k = wire.parse_key(key)
    assert (k.kind, k.robot, k.to, k.round) == ("round", "r1", "r4", 3)
    assert wire.parse_key(wire.claim_key("demo", "m1", 0, "r1", to="r2")).to == "r2"
    msg = round_msg(rnd=3)
    assert wire.message_key(msg, to="r4") == key and wire.decode(key, wire.encode(msg)).round == 3
    assert wire.addressed_keys("demo", "r4") == "fleet/v2/demo/to/r4/**"
    assert wire.parse_key(wire.done_key("demo", "m1", "r2")).kind == "done"
    assert not wire.done_key("demo", "m1", "r2").startswith(wire.mission_keys("demo")[:-2])
    for bad in ("fleet/v2/demo/to/r4/mission/m1/join/r1", "fleet/v2/demo/to/r*/mission/m1/round/0/r1"):
        with pytest.raises(wire.WireError):
            wire.parse_key(bad)


def tamper(key, msg, **changes):
    d = msgpack.unpackb(wire.encode(msg))
    d.update(changes)
    return key, msgpack.packb(d, use_bin_type=True)


def bad_messages():
    key, msg = wire.round_key("demo", "m1", 0, "r1"), round_msg()
    good = msgpack.unpackb(wire.encode(msg))
    yield "not_msgpack", key, b"\xc1\xff garbage"
    yield "schema", key, msgpack.packb([1, 2, 3])
    yield "version", *tamper(key, msg, v=wire.SCHEMA_VERSION - 1)  # an agent of the previous schema
    yield "mismatch", *tamper(key, msg, robot="r2")
    yield "mismatch", *tamper(key, msg, fleet="other")
    yield "mismatch", *tamper(key, msg, round=1)
    yield "mismatch", *tamper(key, msg, kind="claim")
    emb = good["fields"]["emb"]
    nan = emb | {"data": np.full((K, F), np.nan, np.float32).tobytes()}
    yield "not_finite", *tamper(key, msg, fields=good["fields"] | {"emb": nan})
    yield "shape", *tamper(key, msg, fields=good["fields"] | {"emb": emb | {"shape": [K, F + 1]}})
    yield "dtype", *tamper(key, msg, fields=good["fields"] | {"emb": emb | {"dtype": "<f2"}})
    yield "shape", *tamper(key, msg, fields=good["fields"] | {"emb": emb | {"shape": [1, K, F]}})
    yield "schema", *tamper(key, msg, fields=good["fields"] | {"goals": "nope"})
    yield "schema", *tamper(key, msg, fields={f"f{i}": 1 for i in range(wire.MAX_FIELDS + 1)})
    yield "schema", *tamper(key, msg, method="DROP TABLE")
    yield "range", *tamper(key, msg, fields={"x": 1 << 40})
    yield "not_finite", *tamper(key, msg, fields={"x": math.nan})
    yield "schema", *tamper(key, msg, final="yes")
    yield "bad_key", "fleet/v2/demo/mission/m*1/round/0/r1", wire.encode(msg)
    yield "foreign", "other/v2/demo/gs/goals", wire.encode(msg)
    ck = wire.claim_key("demo", "m1", 0, "r1")
    claim = claim_msg()
    yield "not_finite", *tamper(ck, claim, fields={"goal": 2, "cost": math.nan, "changed": -1})
    yield "mismatch", *tamper(ck, claim, kind="round")
    sk = wire.state_key("demo", "r1")
    state = wire.State("demo", "r1", 1.0, None, "flying", "m1", 2, "c", {}, 4.0)
    yield "range", *tamper(sk, state, cost=-1.0)
    yield "range", *tamper(sk, state, goal=None)  # a claim without a goal
    yield "not_finite", *tamper(sk, state, cost=math.inf)
    gk = wire.goals_key("demo")
    goals = wire.GoalSet("demo", "m1", 1.0, ("a", "b"), np.zeros((2, 3)))
    yield "schema", *tamper(gk, goals, ids=["a", "a"])
    yield "shape", *tamper(gk, goals, ids=["a", "b", "c"])
    yield "not_finite", *tamper(gk, goals, issued_at=math.inf)
    yield "schema", *tamper(wire.command_key("demo"), wire.Command("demo", "hold", None, 1.0, "x"),
                            command="selfdestruct")
    jk, join = wire.join_key("demo", "m1", "r1"), wire.Join("demo", "m1", "r1", (1.0, 2.0, 0.0), False)
    yield "schema", *tamper(jk, join, missing="r2")
    yield "schema", *tamper(jk, join, missing=["r*"])
    yield "schema", *tamper(jk, join, missing=[f"r{i}" for i in range(wire.MAX_MISSING + 1)])


@pytest.mark.parametrize("reason,key,payload", list(bad_messages()), ids=lambda v: v if len(str(v)) < 40 else "")
def test_invalid_messages_are_rejected_with_their_reason(reason, key, payload):
    with pytest.raises(wire.WireError) as e:
        wire.decode(key, payload)
    assert e.value.reason == reason


def test_random_bytes_only_ever_raise_wire_errors():
    rng = np.random.default_rng(1)
    good = wire.encode(round_msg())
    key = wire.round_key("demo", "m1", 0, "r1")
    for n in range(3000):
        if n % 2:
            payload = rng.bytes(int(rng.integers(0, 200)))
        else:  # flip bytes of a valid message: mostly valid msgpack with broken contents
            b = bytearray(good)
            for i in rng.integers(0, len(b), size=3):
                b[i] = int(rng.integers(0, 256))
            payload = bytes(b)
        try:
            wire.decode(key, payload)
        except wire.WireError:
            pass


def test_neighbour_graph_is_the_instances_disk_graph():
    inst, comm_range = generate(5, 8, density=(0.2, 0.8), seed=3)
    for b in range(5):
        ids = [f"r{i}" for i in range(8)]
        pos = {r: [*inst.robot_pos[b, i], 0.0] for i, r in enumerate(ids)}
        graph = neighbour_graph(ids, pos, Neighbours("range", range=float(comm_range[b])))
        adj = disk_graph(inst.robot_pos[b:b + 1], comm_range[b:b + 1])[0]
        for i, a in enumerate(ids):
            assert {ids[k] for k in np.nonzero(adj[i])[0] if k != i} == graph[a]
        # Goals at flight altitude: the costs stay the planar squared distances of the instance.
        assert np.allclose(sq_distances(pos["r0"], np.c_[inst.goal_pos[b], np.full(8, 25.0)]), inst.costs[b, 0])


def test_diameter():
    chain = {"a": {"b"}, "b": {"a", "c"}, "c": {"b"}, "d": set()}
    assert diameter(chain) == 2
    assert diameter({"a": set()}) == 0


def distributed_resolve(choice, costs, adjacency):
    """What the agents run (fleet.methods.per_robot.ResolutionRobot), each robot apart, each one
    stopping on its own at the fixed point it can detect (or on a clique, at once)."""
    n, m = costs.shape
    robots = [ResolutionRobot(ctx, costs[i], int(choice[i])) for i, ctx in enumerate(contexts(adjacency, m, n))]
    run_exchanges(robots)
    return [r.decision() for r in robots], max(r.exchanges_used() for r in robots)


@pytest.mark.parametrize("density", [0.1, 0.4, 1.0])
def test_early_stop_reaches_the_batched_fixed_point(density):
    inst, _ = generate(40, 9, density=density, seed=4)
    rng = np.random.default_rng(5)
    start = rng.integers(0, 9, size=(40, 9))
    batched = resolve(start, inst.costs, inst.adjacency)
    for b in range(40):
        got, rounds = distributed_resolve(start[b], inst.costs[b], inst.adjacency[b])
        assert got == batched.assignment[b].tolist()
        assert rounds == batched.rounds[b]


@pytest.mark.parametrize("name", ["dhba", "dgnn", "cbaa", "lh", "dcapt", "auction"])
@pytest.mark.parametrize("msg_bytes", [None, 1400])
def test_every_methods_real_messages_cross_the_wire(name, msg_bytes):
    """Each method's own messages of a whole run (every field, every dtype it uses), encoded and
    decoded as the agents do: what arrives is what was sent."""
    from fleet.methods import robot_method
    from fleet.methods.per_robot import shared_start

    inst, _ = generate(1, 12, density=0.5, seed=4)
    cls = robot_method(name)
    options = {}
    rounds = 5
    if name == "dgnn":
        from fleet.robot import Weights

        options["weights"] = Weights.load()
    start = shared_start(cls, 1, 12, 12, 5)
    ctxs = contexts(inst.adjacency[0], 12, rounds, None if start is None else start[0], msg_bytes)
    robots = [cls(ctx, inst.costs[0, i], **options) for i, ctx in enumerate(ctxs)]
    crossed = 0
    for exchange in range(40):
        if all(r.done() for r in robots):
            break
        sent = {r.ctx.robot: r.outgoing() for r in robots if not r.done()}
        for i, fields in sent.items():
            msg = wire.Exchange("demo", "m1", f"r{i}", "round", exchange, name, fields)
            key = wire.round_key("demo", "m1", exchange, f"r{i}")
            back = wire.decode(key, wire.encode(msg))
            assert same(back.fields, {k: v for k, v in fields.items()}), (name, exchange, i)
            crossed += 1
        for r in robots:
            if not r.done():
                r.step({k: sent[k] for k in r.ctx.neighbours if k in sent})
    assert crossed >= 12
