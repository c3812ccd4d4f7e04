"""The wire format (fleet.wire) and the agents' pure mission helpers (agent.mission): no network."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from agent.config import Neighbours
from agent.mission import clique_settled, diameter, neighbour_graph, resolution_done, sq_distances
from fleet import wire
from fleet.instances import disk_graph, generate
from fleet.resolve import RobotResolver, resolve

F, K = 32, 10


def round_msg(robot="r1", rnd=0, k=K, f=F, mission="m1"):
    rng = np.random.default_rng(0)
    return wire.Round("demo", mission, robot, rnd, rng.permutation(20)[:k].astype(np.int32),
                      rng.normal(size=(k, f)).astype(np.float32), rng.normal(size=k).astype(np.float32))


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
    yield wire.round_key("demo", "m1", 3, "r1"), round_msg(rnd=3)
    yield wire.claim_key("demo", "m1", 2, "r1"), wire.Claim("demo", "m1", "r1", 2, 4, 12.5, 1)
    yield wire.claim_key("demo", "m1", 0, "r1"), wire.Claim("demo", "m1", "r1", 0, -1, math.inf, -1)
    yield wire.done_key("demo", "m1", "r1"), wire.Done("demo", "m1", "r1", 1, "b", 3.0, 0, (0.0, 0.0, 0.0),
                                                       np.array([0.2, 0.7], np.float32), ("r1", "r2"),
                                                       {"total_ms": 12.0, "rounds_ms": [1.0, 2.0]})


@pytest.mark.parametrize("key,msg", list(messages()), ids=lambda v: v if isinstance(v, str) else "")
def test_every_message_round_trips(key, msg):
    back = wire.decode(key, wire.encode(msg))
    assert type(back) is type(msg)
    for field in msg.__dataclass_fields__:
        a, b = getattr(msg, field), getattr(back, field)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b)
        elif isinstance(a, wire.Round):
            assert np.array_equal(a.embedding, b.embedding) and np.array_equal(a.goals, b.goals)
        else:
            assert a == b, field


def test_keys_are_versioned_and_scoped():
    assert wire.round_key("demo", "m1", 3, "r1") == "fleet/v1/demo/mission/m1/round/3/r1"
    k = wire.parse_key("fleet/v1/demo/mission/m1/resolve/2/r7")
    assert (k.kind, k.fleet, k.mission, k.round, k.robot) == ("claim", "demo", "m1", 2, "r7")
    k = wire.parse_key(wire.flight_key("demo", "r3"))  # a state message on the agents' own key
    assert (k.kind, k.robot) == ("state", "r3") and wire.flight_key("demo", "r3") == "fleet/v1/demo/flight/r3"
    with pytest.raises(wire.WireError) as e:
        wire.parse_key("fleet/v2/demo/gs/goals")
    assert e.value.reason == "version"


def tamper(key, msg, **changes):
    d = msgpack.unpackb(wire.encode(msg))
    d.update(changes)
    return key, msgpack.packb(d, use_bin_type=True)


def bad_messages():
    key, msg = wire.round_key("demo", "m1", 0, "r1"), round_msg()
    good = msgpack.unpackb(wire.encode(msg))
    yield "not_msgpack", key, b"\xc1\xff garbage"
    yield "schema", key, msgpack.packb([1, 2, 3])
    yield "version", *tamper(key, msg, v=2)
    yield "mismatch", *tamper(key, msg, robot="r2")
    yield "mismatch", *tamper(key, msg, fleet="other")
    yield "mismatch", *tamper(key, msg, round=1)
    yield "mismatch", *tamper(key, msg, kind="claim")
    nan = good["emb"] | {"data": np.full((K, F), np.nan, np.float32).tobytes()}
    yield "not_finite", *tamper(key, msg, emb=nan)
    yield "shape", *tamper(key, msg, emb=good["emb"] | {"shape": [K, F + 1]})
    yield "dtype", *tamper(key, msg, emb=good["emb"] | {"dtype": "<f8"})
    yield "range", *tamper(key, msg, goals=wire.pack_tensor(np.full(K, 3, np.int32), "<i4"))
    yield "schema", *tamper(key, msg, goals="nope")
    yield "bad_key", "fleet/v1/demo/mission/m*1/round/0/r1", wire.encode(msg)
    yield "foreign", "other/v1/demo/gs/goals", wire.encode(msg)
    ck = wire.claim_key("demo", "m1", 0, "r1")
    claim = wire.Claim("demo", "m1", "r1", 0, 2, 1.0, -1)
    yield "range", *tamper(ck, claim, cost=math.inf)
    yield "not_finite", *tamper(ck, claim, cost=math.nan)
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


@pytest.mark.parametrize("reason,key,payload", list(bad_messages()))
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


def test_round_checked_against_the_mission_model():
    msg = round_msg()
    wire.check_round(msg, goal_count=20, features=F, max_kept=K)
    for kwargs in ({"goal_count": 5}, {"features": F + 1}, {"max_kept": K - 1}):
        args = {"goal_count": 20, "features": F, "max_kept": K} | kwargs
        with pytest.raises(wire.WireError):
            wire.check_round(msg, **args)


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
    """What the agents do: per-robot resolvers, one-hop claims carrying the last known change,
    each robot stopping on its own by resolution_done / clique_settled."""
    n = costs.shape[0]
    ids = [str(i) for i in range(n)]
    graph = {ids[i]: {ids[k] for k in range(n) if k != i and adjacency[i, k]} for i in range(n)}
    hops = diameter(graph)
    robots = [RobotResolver(i, costs[i], choice[i]) for i in range(n)]
    last = [-1] * n
    active = set(range(n))
    final = {}
    for r in range(n):
        if not active:
            break
        claims = {i: (robots[i].claim(), last[i]) for i in active}
        claims.update({i: (final[i], None) for i in final})
        stopping = set()
        new_last = list(last)
        for i in active:
            seen = {k: claims[k][0] for k in range(n) if k != i and adjacency[i, k]}
            heard = [claims[k][1] for k in seen if claims[k][1] is not None]
            settled = hops <= 1 and clique_settled(robots[i].choice, seen)
            new_last[i] = max([last[i], *heard])
            if robots[i].step(seen):
                new_last[i] = r
            if settled or resolution_done(r, hops, new_last[i]):
                stopping.add(i)
        last = new_last
        for i in stopping:
            final[i] = robots[i].claim()
        active -= stopping
    return [r.choice for r in robots], r


@pytest.mark.parametrize("density", [0.1, 0.4, 1.0])
def test_early_stop_reaches_the_batched_fixed_point(density):
    inst, _ = generate(40, 9, density=density, seed=4)
    rng = np.random.default_rng(5)
    start = rng.integers(0, 9, size=(40, 9))
    batched = resolve(start, inst.costs, inst.adjacency)
    for b in range(40):
        got, _ = distributed_resolve(start[b], inst.costs[b], inst.adjacency[b])
        assert got == batched.assignment[b].tolist()
