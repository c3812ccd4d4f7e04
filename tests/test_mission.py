"""The mission protocol (fleet.mission.MissionProtocol) driven without Zenoh: a simulated network
with a clock, every message through the real wire encoding, for every method the fleet runs.

The reference is fleet.methods.per_robot.run_robots (every robot apart, synchronous), which tests
in test_per_robot hold equal to the batched `fleet assign` code; here the protocol must equal it,
also with lost, late, duplicated and reordered messages, and with robots that die mid-mission.
"""

from __future__ import annotations

import heapq

import numpy as np
import pytest

from fleet import wire
from fleet.instances import generate
from fleet.methods import ROBOT_REGISTRY, robot_method
from fleet.methods.per_robot import options_for, run_robots, shared_start
from fleet.mission import MissionProtocol, Plan, Resend, mission_seed
from fleet.netsim import SimulatedNetwork, instance_plan
from fleet.robot import Weights

METHODS = list(ROBOT_REGISTRY)
ROUNDS = {"auction": 60, "dgnn-auction": 60}  # budgets of methods that need more than L = 5 exchanges (to converge)


@pytest.fixture(scope="module")
def weights():
    return Weights.load()  # the shipped default model: what the fleet flies


def Network(inst, b, method, weights, *, rounds=None, round_timeout=1.0, barrier_timeout=2.0, exchanges_max=None,
            **network):
    """The robots of instance b on a simulated network (fleet.netsim), the shipped model's weights."""
    plan = instance_plan(inst, b, method, rounds or ROUNDS.get(method, 5), options={"weights": weights},
                         round_timeout=round_timeout, barrier_timeout=barrier_timeout, exchanges_max=exchanges_max)
    return SimulatedNetwork(inst, b, plan, **network)


def reference(inst, b, method, weights, rounds=None, drop=None, exchanges_max=None, keep=None):
    """run_robots on instance b (optionally only the robots `keep`), with the mission's shared start."""
    cls = robot_method(method)
    costs, adjacency = inst.costs[b:b + 1], inst.adjacency[b:b + 1]
    if keep is not None:
        costs, adjacency = costs[:, keep], adjacency[:, keep][:, :, keep]
    n, m = costs.shape[1:]
    start = shared_start(cls, 1, n, m, mission_seed("m1"))
    return run_robots(cls, costs, adjacency, rounds or ROUNDS.get(method, 5), start=start, drop=drop,
                      exchanges_max=exchanges_max, **options_for(cls, {"weights": weights}))


def instances(n=6, count=3, seed=21):
    inst, _ = generate(count, n, density=(0.3, 0.9), seed=seed)
    return inst


@pytest.mark.parametrize("method", METHODS)
def test_protocol_equals_the_robots_run_apart(method, weights):
    inst = instances()
    for b in range(inst.batch):
        net = Network(inst, b, method, weights).run()
        ref = reference(inst, b, method, weights)
        assert net.assignment().tolist() == ref.assignment[0].tolist()
        assert [net.decided[r].choice for r in net.ids] == ref.choice[0].tolist()
        assert max(d.exchanges for d in net.decided.values()) == ref.exchanges[0]
        assert not [n for n in net.notes if n.level == "warning"]  # nothing timed out
        assert all(p.resent == 0 for p in net.protocols.values())  # nothing lost: nothing repeated


@pytest.mark.parametrize("method", METHODS)
def test_duplicated_and_reordered_messages_change_nothing(method, weights):
    inst = instances(seed=22)
    net = Network(inst, 0, method, weights, duplicate=True, shuffle_seed=3).run()
    assert net.assignment().tolist() == reference(inst, 0, method, weights).assignment[0].tolist()
    assert sum(p.dropped["duplicate"] for p in net.protocols.values()) > 0


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("late", [False, True])
def test_a_link_down_for_an_exchange_is_the_round_without_that_link(method, weights, late):
    """Every copy of one exchange's message over one link is lost (or arrives after the
    receiver's deadline), repeats included: the receiver goes on without it, as run_robots does."""
    inst = instances(seed=23)
    adjacency = inst.adjacency[0]
    sender, receiver = map(int, np.argwhere(adjacency & ~np.eye(6, dtype=bool))[0])
    phase, exchange = "round", 1
    net = Network(inst, 0, method, weights, round_timeout=0.5)
    delivered = net.publish

    def publish(s, msg, to=None):  # the message goes missing, or arrives after the receiver's deadline
        hit = (isinstance(msg, wire.Exchange) and s == net.ids[sender] and (msg.phase, msg.round) == (phase, exchange))
        net.lose = (lambda m, r: r == net.ids[receiver]) if hit else None
        delivered(s, msg, to)
        if hit and late:
            heapq.heappush(net.queue, (net.now + 0.6, next(net.seq), net.ids[receiver], wire.message_key(msg),
                                       wire.encode(msg)))
        net.lose = None

    net.publish = publish
    net.run()
    ref = reference(inst, 0, method, weights,
                    drop=lambda ph, e, k, i: (ph, e, k, i) == (phase, exchange, sender, receiver))
    p = net.protocols[net.ids[receiver]]
    if p.robot.budget > exchange and not (robot_method(method).fixed_point and p.robot.exchanges_used() <= exchange):
        assert p.timeouts == 1
        assert any("went on without" in n.text for n in net.notes)
        if late:  # the first copy (and any repeat) came after the deadline: dropped as late
            assert p.dropped["late"] >= 1
    assert net.assignment().tolist() == ref.assignment[0].tolist()


def _lose_first(net, hit):
    """Lose, for every receiver, the first publication of each message `hit(sender, msg)` picks;
    what the sender repeats gets through."""
    delivered, seen = net.publish, set()

    def publish(s, msg, to=None):
        key = (s, type(msg).__name__, getattr(msg, "phase", None), getattr(msg, "round", None))
        first = hit(s, msg) and key not in seen
        seen.add(key)
        net.lose = (lambda m, r: True) if first else None
        delivered(s, msg, to)
        net.lose = None

    net.publish = publish


@pytest.mark.parametrize("method", METHODS)
def test_a_lost_message_is_repeated_and_the_round_is_the_same(method, weights):
    """One exchange message lost once, for everyone: the sender's neighbours wait, the sender
    (waiting for them in turn) repeats its last messages after a third of the round timeout, and
    the mission ends as if nothing was lost, well before the timeout would have passed."""
    inst = instances(seed=23)
    net = Network(inst, 0, method, weights, round_timeout=0.6)
    _lose_first(net, lambda s, m: isinstance(m, wire.Exchange) and s == "r1" and (m.phase, m.round) == ("round", 1))
    net.run()
    assert net.assignment().tolist() == reference(inst, 0, method, weights).assignment[0].tolist()
    assert sum(p.timeouts for p in net.protocols.values()) == 0
    assert not [n for n in net.notes if n.level == "warning"]
    assert sum(p.resent for p in net.protocols.values()) > 0


def test_repeats_go_to_the_neighbours_still_waited_for_only(weights):
    """An exchange repeated goes to the neighbours whose message is still missing, never to the
    whole fleet: robots that wait for a slow neighbour (not for a lost message) must not load
    everyone with decodes."""
    inst = instances(seed=23)
    net = Network(inst, 0, "dhba", weights, round_timeout=0.6)
    _lose_first(net, lambda s, m: isinstance(m, wire.Exchange) and s == "r1" and (m.phase, m.round) == ("round", 1))
    handled, resends = net.handle, []

    def handle(robot, out):
        resends.extend((robot, item) for item in out if isinstance(item, Resend))
        handled(robot, out)

    net.handle = handle
    net.run()
    exchanges = [(robot, item) for robot, item in resends if isinstance(item.msg, wire.Exchange)]
    assert exchanges
    for robot, item in exchanges:
        hears = set(net.protocols[robot].neighbours)
        assert item.to and set(item.to) <= hears, (robot, item.to)
    assert any(len(item.to) < len(net.protocols[robot].neighbours) for robot, item in exchanges)


def test_a_lost_join_is_repeated_and_every_robot_has_every_participant(weights):
    """Session 9's demo flake: r3's join lost for everyone once. Without repeats the others went
    on without r3 after the barrier timeout, and r3 waited out round timeouts with a graph nobody
    else had. Now r3 repeats its join while it waits, and all agree on the participants."""
    inst = instances(seed=27)
    for method in ("dgnn", "dhba"):
        net = Network(inst, 0, method, weights, barrier_timeout=1.5, round_timeout=0.6)
        _lose_first(net, lambda s, m: isinstance(m, wire.Join) and s == "r3")
        net.run()
        assert all(p.participants == net.ids for p in net.protocols.values())
        assert net.assignment().tolist() == reference(inst, 0, method, weights).assignment[0].tolist()
        assert not [n for n in net.notes if n.level == "warning"]
        assert net.now < 1.0  # a third of the barrier timeout, not all of it


def test_a_robot_that_decided_still_answers_for_its_join(weights):
    """A robot stuck at the barrier names in its repeated join the robots it never heard. One of
    them that has decided (and flies; the agent keeps that mission to answer for it) publishes its
    join again: once per half repeat interval, however often it is asked, and never when not named."""
    inst = instances(seed=27)
    net = Network(inst, 0, "dhba", weights, round_timeout=0.6).run()
    a = net.protocols["r1"]
    assert a.result is not None
    a.answers(net.now + 0.5)  # what its neighbours' last repeats asked of it
    t = net.now + 1.0
    ask = wire.Join("t", "m1", "r4", net.positions["r4"], False, None, ("r0", "r1"))
    a.receive(ask, t)
    assert a.answers(t) == [Resend(a.joins["r1"])]
    a.receive(ask, t + 0.01)
    assert a.answers(t + 0.01) == []  # asked again at once: no flood
    assert a.answers(t + 0.2) == [Resend(a.joins["r1"])]  # 0.1 s (half of a third of 0.6 s) later it answers
    a.receive(wire.Join("t", "m1", "r4", net.positions["r4"], False, None, ("r2",)), t + 1.0)
    assert a.answers(t + 1.0) == []  # not named


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("phase,exchange", [("round", 1), ("resolve", 0)])
def test_a_robot_that_dies_mid_mission_is_left_out_from_then_on(method, weights, phase, exchange):
    inst = instances(n=7, seed=24, count=2)
    checked = 0
    for b in range(inst.batch):
        degree = inst.adjacency[b].sum(1)
        victim = int(np.argmax(degree))  # the best-connected robot: its loss matters most
        net = Network(inst, b, method, weights, dies={f"r{victim}": (phase, exchange)}).run()

        def drop(ph, e, k, i, victim=victim):
            return k == victim and (ph == "resolve" and (phase == "round" or e > exchange)
                                    or ph == "round" and phase == "round" and e > exchange)

        ref = reference(inst, b, method, weights, drop=drop)
        others = [i for i in range(7) if i != victim]
        got = net.assignment()
        if f"r{victim}" in net.decided:  # it stopped before the exchange it was to die at
            continue
        assert got[others].tolist() == ref.assignment[0][others].tolist()
        # Nobody waited for the round timeout: the ready token's loss is enough.
        assert net.now < 1.0
        checked += 1
    assert checked


def test_invalid_messages_are_dropped_counted_and_change_nothing(weights):
    inst = instances(seed=25)
    net = Network(inst, 0, "dgnn", weights)
    real = net.publish

    def publish(s, msg, to=None):  # before each real exchange, a forged one under the same sender
        if isinstance(msg, wire.Exchange) and msg.phase == "round" and s == "r1":
            bad = [wire.Exchange(msg.fleet, msg.mission, s, "round", msg.round, "dhba", msg.fields),
                   wire.Exchange(msg.fleet, msg.mission, s, "round", msg.round, "dgnn",
                                 msg.fields | {"emb": msg.fields["emb"][:, :5]}),
                   wire.Exchange(msg.fleet, msg.mission, s, "round", msg.round, "dgnn",
                                 msg.fields | {"goals": msg.fields["goals"] + 1000})]
            for forged in bad:
                real(s, forged)
        real(s, msg, to)

    net.publish = publish
    net.run()
    assert net.assignment().tolist() == reference(inst, 0, "dgnn", weights).assignment[0].tolist()
    hearers = [p for p in net.protocols.values() if p.me != "r1" and "r1" in p.hear]
    assert hearers
    for p in hearers:
        assert p.invalid["method"] >= 1 and p.invalid["shape"] >= 1 and p.invalid["range"] >= 1, p.invalid


def test_a_join_with_an_invalid_exchange_0_is_not_used_at_all(weights):
    inst = instances(seed=26)
    net = Network(inst, 0, "dgnn", weights, barrier_timeout=0.5)
    real = net.publish

    def publish(s, msg, to=None):
        if isinstance(msg, wire.Join) and s == "r2":
            r0 = msg.round0
            broken = wire.Exchange(r0.fleet, r0.mission, s, "round", 0, "dgnn", r0.fields | {"lc": r0.fields["lc"][:1]})
            msg = wire.Join(msg.fleet, msg.mission, s, msg.position, False, broken)
        real(s, msg, to)

    net.publish = publish
    net.run()
    for r, p in net.protocols.items():
        if r != "r2":
            assert "r2" not in p.participants  # its position was not used either
    keep = [0, 1, 3, 4, 5]
    ref = reference(inst, 0, "dgnn", weights, keep=keep)
    assert net.assignment()[keep].tolist() == ref.assignment[0].tolist()


def test_the_barrier_goes_on_without_a_robot_that_never_joins(weights):
    inst = instances(seed=27)
    net = Network(inst, 0, "dhba", weights, barrier_timeout=0.5, never_joins=["r3"]).run()
    keep = [0, 1, 2, 4, 5]
    assert net.assignment()[keep].tolist() == reference(inst, 0, "dhba", weights, keep=keep).assignment[0].tolist()
    assert any("start barrier timed out without r3" in n.text for n in net.notes)
    assert 0.5 <= net.now < 1.0


def test_a_robot_without_position_sits_out():
    goals = wire.GoalSet("t", "m1", 1.0, ("a", "b"), np.zeros((2, 3)))
    plan = Plan(("r0", "r1"), "dhba", 5, lambda *a: True, 1.0, 1.0)
    p = MissionProtocol("r0", goals, plan, ["r0", "r1"], 0.0)
    out = p.start(None, 0.0)
    assert p.phase == "sat_out" and isinstance(out[0], wire.Join) and out[0].sit_out
    assert p.deadline() is None and p.poll(5.0) == []


@pytest.mark.parametrize("method", METHODS)
def test_every_method_message_is_documented(method):
    """docs/protocol.md has a row for each method the fleet runs, naming every field it sends."""
    from pathlib import Path

    doc = (Path(__file__).resolve().parent.parent / "docs" / "protocol.md").read_text()
    row = next((line for line in doc.splitlines() if line.startswith(f"| `{method}` |")), None)
    assert row is not None, f"docs/protocol.md has no row for {method}"
    for field in robot_method(method).fields:
        assert f"`{field}`" in row, (method, field)


def test_a_goal_set_no_robot_can_price_is_refused_not_fatal(weights):
    """Issue 10: a finite coordinate of 1e155 makes a squared distance infinite. Every robot sits
    the mission out with the reason, whatever the method; nothing raises."""
    for method in METHODS:
        goals = wire.GoalSet("t", "m1", 1.0, ("a", "b"), np.array([[0.0, 0.0, 5.0], [1e155, 0.0, 5.0]]))
        plan = Plan(("r0", "r1"), method, ROUNDS.get(method, 5), lambda *a: True, 1.0, 1.0, {"weights": weights})
        p = MissionProtocol("r0", goals, plan, ["r0", "r1"], 0.0)
        out = p.start((0.0, 0.0, 0.0), 0.0)
        assert p.phase == "sat_out" and "not finite" in p.refusal, method
        assert isinstance(out[0], wire.Join) and out[0].sit_out


@pytest.mark.parametrize("method", METHODS)
def test_fewer_goals_than_robots_the_others_hold_as_the_robots_run_apart(method, weights):
    """6 robots, 3 goals: the protocol pads each robot's costs with hold columns as run_robots
    (and `fleet assign`) do; the robots left over decide no goal (-1, cost inf), and no goal twice."""
    inst, _ = generate(2, 6, 3, density=(0.5, 1.0), seed=28)
    for b in range(inst.batch):
        net = Network(inst, b, method, weights).run()
        ref = reference(inst, b, method, weights)
        a = net.assignment()
        assert a.tolist() == ref.assignment[0].tolist()
        assert [net.decided[r].choice for r in net.ids] == ref.choice[0].tolist()
        holding = [r for r in net.ids if net.decided[r].goal == -1]
        assert all(net.decided[r].goal_id is None and np.isinf(net.decided[r].cost) for r in holding)
        # The resolution leaves no conflict between neighbours (others are settled in flight).
        adj = inst.adjacency[b]
        assert not [(i, j) for i in range(6) for j in range(i) if adj[i, j] and a[i] >= 0 and a[i] == a[j]]
        assert not [n for n in net.notes if n.level == "warning"]


# ---------------------------------------------------------------------------- re-plans

def _optimum_rows(costs):
    from scipy.optimize import linear_sum_assignment

    r, c = linear_sum_assignment(costs)
    return dict(zip(r.tolist(), c.tolist(), strict=True))


@pytest.mark.parametrize("method", METHODS)
def test_a_robot_at_its_goal_keeps_it_in_a_re_plan(method, weights):
    """The `arrived: keep` policy: the robot at goal g keeps it whatever the others' costs, and the
    others share the rest without it (no goal twice)."""
    inst, _ = generate(1, 5, density=1.0, seed=21)
    costs = inst.costs[0]
    opt = _optimum_rows(costs)
    # r2 keeps a goal the optimum gives to someone else: its neighbours must go around it.
    kept = next(g for g in range(5) if opt[2] != g)
    net = Network(inst, 0, method, weights, keeps={"r2": f"g{kept}"}).run()
    a = net.assignment()
    assert a[2] == kept
    taken = a[a >= 0]
    assert len(set(taken.tolist())) == len(taken), a


@pytest.mark.parametrize("method", ["dhba", "cbaa", "auction", "dgnn"])
def test_higher_priorities_are_served_first_when_goals_outnumber_robots(method, weights):
    """5 robots, 8 goals: the 3 high-priority goals are served whatever they cost; the robots
    left take the cheapest of the rest (exact methods), and no goal twice."""
    n, m = 5, 8
    inst, _ = generate(1, n, m, density=1.0, seed=22)
    costs = inst.costs[0]
    # The dearest goals of the optimum without priorities get the highest priority.
    free = _optimum_rows(costs)
    unserved = [g for g in range(m) if g not in free.values()]
    high = unserved[:3]
    prio = [2 if g in high else 0 for g in range(m)]
    net = Network(inst, 0, method, weights, priorities=prio).run()
    a = net.assignment()
    taken = a[a >= 0].tolist()
    assert len(set(taken)) == len(taken) == n, a
    if method != "dgnn":  # the learned model sees the penalty as far goals: served first, not proven
        assert set(high) <= set(taken), (high, a)
    if method in ("dhba",):
        penalty = np.where(np.asarray(prio) == 2, 0.0, 1e9)
        best = _optimum_rows(costs + penalty[None])
        assert sorted(a.tolist()) == sorted(best.values())


@pytest.mark.parametrize("method", METHODS)
def test_a_robot_that_hears_nobody_keeps_the_goal_it_flies_to(method, weights):
    """In a re-plan, a robot alone in the mission graph cannot learn whether a cheaper goal is free:
    it stays on the goal it had rather than its cheapest; robots that hear others re-plan as usual."""
    inst, _ = generate(1, 5, density=1.0, seed=23)
    inst.adjacency[0, 0, 1:] = inst.adjacency[0, 1:, 0] = False  # r0 hears nobody
    alone = Network(inst, 0, method, weights).run()  # without a goal of its own: what the method picks
    current = next(g for g in range(5) if g != alone.assignment()[0])
    net = Network(inst, 0, method, weights, currents={"r0": f"g{current}", "r1": "g0"}).run()
    assert net.assignment()[0] == current
    assert any("no neighbour heard, keeping goal" in n.text for n in net.notes)
    # r1 hears the others: its current goal does not bind it.
    assert net.assignment()[1:].tolist() == alone.assignment()[1:].tolist()


def test_the_fleet_config_sets_the_repeats():
    from agent import config as fleet_config
    from agent.daemon import plan_from_config

    base = {"fleet": "f", "robots": ["r0", "r1"], "method": "dhba"}
    assert plan_from_config(fleet_config.from_dict(base)).resend_share == pytest.approx(1 / 3)
    assert plan_from_config(fleet_config.from_dict({**base, "resend_share": 0})).resend_share == 0
    for bad in (1, -0.1, "often", True, float("nan")):
        with pytest.raises(fleet_config.ConfigError, match="resend_share must be"):
            fleet_config.from_dict({**base, "resend_share": bad})


def test_with_repeats_off_a_robot_never_repeats(weights):
    """`resend_share: 0`: the protocol of before, a lost message is the round without that link."""
    inst = instances(seed=23)
    plan = instance_plan(inst, 0, "dhba", 5, round_timeout=0.6, resend_share=0.0)
    net = SimulatedNetwork(inst, 0, plan, loss=0.2, seed=4).run()
    assert sum(p.resent for p in net.protocols.values()) == 0
    assert sum(p.timeouts for p in net.protocols.values()) > 0
