"""Every method the fleet can fly, run robot by robot, equals its batched form.

Parametrized over `ROBOT_REGISTRY`, so a method registered later is covered without a change here;
a method that needs constructor options gets them from `OPTIONS` below.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from fleet.instances import Instances, generate, generate_varied, hops
from fleet.methods import REGISTRY, ROBOT_REGISTRY, get_method, robot_method
from fleet.methods._common import fields_bound, message_bytes
from fleet.methods.per_robot import MessageError, check_message, contexts, run_robots, shared_start

NAMES = list(ROBOT_REGISTRY)


@functools.cache
def weights():
    from fleet.robot import Weights

    return Weights.load()  # the shipped default model


# name -> (batched options, per-robot options, fixed rounds or None); others need none.
OPTIONS = {
    "dgnn": lambda: ({}, {"weights": weights()}, weights().config.rounds),
}


def options(name):
    return OPTIONS[name]() if name in OPTIONS else ({}, {}, None)


def disconnected(inst: Instances) -> Instances:
    """The same instances with the graph cut in two halves (two components)."""
    n = inst.robots
    half = np.arange(n) < n // 2
    adjacency = inst.adjacency & (half[:, None] == half[None, :])
    return Instances(inst.costs, adjacency, inst.robot_pos, inst.goal_pos, inst.cost_family)


@functools.cache
def cases():
    out = []
    for n in (5, 10, 20):
        batch = 3 if n == 20 else 4
        for gen, dens in ((generate, (0.15, 0.5)), (generate, (0.5, 1.0)), (generate_varied, (0.15, 1.0))):
            out.append((f"{gen.__name__}-N{n}-D{dens[0]}", gen(batch, n, density=dens, seed=100 + n)[0]))
    out.append(("disconnected-N10", disconnected(generate(3, 10, density=0.6, seed=7)[0])))
    return out


@functools.cache
def batched_method(name, msg_bytes=None):
    """One batched method object per name and budget (dgnn loads its model once)."""
    budget = {} if msg_bytes is None else {"msg_bytes": msg_bytes}
    return get_method(name, **options(name)[0], **budget)


def run_both(name, inst, rounds, exchanges_max=None, msg_bytes=None, seed=5):
    _, robot_opts, _ = options(name)
    batched = batched_method(name, msg_bytes).assign(inst, rounds, seed=seed, exchanges_max=exchanges_max)
    cls = robot_method(name)
    start = shared_start(cls, inst.batch, inst.robots, inst.goals, seed)
    robots = run_robots(cls, inst.costs, inst.adjacency, rounds, start=start, exchanges_max=exchanges_max,
                        msg_bytes=msg_bytes, **robot_opts)
    return batched, robots


def assert_equal(batched, robots):
    np.testing.assert_array_equal(robots.choice, batched.choice.assignment)
    np.testing.assert_array_equal(robots.assignment, batched.assignment)
    np.testing.assert_array_equal(robots.method_exchanges, batched.method_exchanges)
    np.testing.assert_array_equal(robots.resolution_rounds, batched.resolution_rounds)
    np.testing.assert_array_equal(robots.exchanges, batched.exchanges)


def rounds_for(name, default):
    fixed = options(name)[2]
    return default if fixed is None else fixed


@pytest.mark.parametrize("name", NAMES)
def test_robots_apart_equal_the_batched_method(name):
    cls = robot_method(name)
    checked = 0
    for _, inst in cases():
        for rounds in sorted({rounds_for(name, 1), rounds_for(name, 3)}):
            method_ex = rounds * cls.exchanges_per_round
            # No cap; a cap that cuts the resolution; one that cuts the method's own rounds too.
            caps = [None, method_ex + 1]
            if options(name)[2] is None:
                caps.append(max(1, method_ex - 1))
            for cap in caps:
                assert_equal(*run_both(name, inst, rounds, exchanges_max=cap))
                checked += 1
    assert checked >= 20


@pytest.mark.parametrize("name", NAMES)
def test_the_comparison_can_fail(name):
    # Another seed or one round less is seen: the equality above is not comparing constants.
    inst = cases()[3][1]
    rounds = rounds_for(name, 3)
    batched, robots = run_both(name, inst, rounds)
    cls = robot_method(name)
    if cls.needs_start:
        _, other = run_both(name, inst, rounds, seed=6)
    else:
        if options(name)[2] is not None:
            pytest.skip(f"{name}: its model fixes L, and it needs no seed")
        _, other = run_both(name, inst, rounds - 1)
    assert (other.choice != batched.choice.assignment).any() or (other.exchanges != batched.exchanges).any()


@pytest.mark.parametrize("name", NAMES)
def test_same_input_same_output(name):
    inst = cases()[4][1]
    rounds = rounds_for(name, 2)
    _, a = run_both(name, inst, rounds)
    _, b = run_both(name, inst, rounds)
    np.testing.assert_array_equal(a.assignment, b.assignment)
    np.testing.assert_array_equal(a.exchanges, b.exchanges)


# ---------------------------------------------------------------- messages


def messages(name, inst, rounds, b=0, **robot_opts):
    """Every message the robots of instance b send (and one receiving robot), in a synchronous run."""
    _, opts, _ = options(name)
    cls = robot_method(name)
    start = shared_start(cls, inst.batch, inst.robots, inst.goals, 5)
    ctxs = contexts(inst.adjacency[b], inst.goals, rounds, None if start is None else start[b],
                    robot_opts.pop("msg_bytes", None))
    robots = [cls(ctx, inst.costs[b, i], **opts, **robot_opts) for i, ctx in enumerate(ctxs)]
    sent, last = [], {}
    while not all(r.done() for r in robots):
        for r in robots:
            if not r.done():
                last[r.ctx.robot] = r.outgoing()
                sent.append(last[r.ctx.robot])
        for r in robots:
            if not r.done():
                r.step({k: last[k] for k in r.ctx.neighbours if k in last})
    return cls, robots[0], sent


def other_dtype(v: np.ndarray) -> np.ndarray:
    return v.astype("<f8" if v.dtype != np.dtype("<f8") else "<f4")


@pytest.mark.parametrize("name", NAMES)
def test_messages_pass_their_schema_and_broken_ones_fail_it(name):
    inst = cases()[3][1]
    cls, robot, sent = messages(name, inst, rounds_for(name, 2))
    n, m = inst.robots, inst.goals
    assert sent and set(cls.fields) <= set(sent[0])
    for msg in sent:
        check_message(cls, msg, n, m)
        robot.check(msg)
    msg = sent[-1]
    for field, spec in cls.fields.items():
        broken = dict(msg)
        del broken[field]
        with pytest.raises(MessageError):
            check_message(cls, broken, n, m)
        v = msg[field]
        if isinstance(v, np.ndarray):
            wrong = [other_dtype(v), v[None], v.astype(np.int64)]
        elif spec.kind == "int":
            wrong = [1.5, "1", True]
        else:
            wrong = ["1.0", float("nan")]
        for w in wrong:
            with pytest.raises(MessageError):
                check_message(cls, {**msg, field: w}, n, m)
    with pytest.raises(MessageError):
        check_message(cls, {**msg, "extra": 1}, n, m)


@pytest.mark.parametrize("name", NAMES)
def test_out_of_range_indices_fail_the_methods_check(name):
    inst = cases()[3][1]
    cls, robot, sent = messages(name, inst, rounds_for(name, 2))
    tried = 0
    for msg in sent:
        for field, spec in cls.fields.items():
            v = msg[field]
            if spec.kind == "int":
                bad = 10 ** 6
            elif spec.kind == "<i4" and v.size:
                bad = np.full_like(v, 10 ** 6)
            else:
                continue
            with pytest.raises(MessageError):
                robot.check({**msg, field: bad})
            tried += 1
    assert tried > 0


@pytest.mark.parametrize("n", [10, 50, 150])
def test_fields_bound_is_an_upper_bound_close_to_msgpack(n):
    rng = np.random.default_rng(n)
    for k in (0, 1, n, n * n // 4):
        msg = {"a": rng.integers(0, n, size=k).astype("<i4"), "costs": rng.uniform(size=k), "changed": -1}
        bound = fields_bound({"a": 4 * k, "costs": 8 * k}, ("changed",))
        assert message_bytes(msg) <= bound <= message_bytes(msg) + 40


# ---------------------------------------------------------------- locality at the exchanges used


def decentralized():
    return [name for name in REGISTRY if batched_method(name).decentralized]


def run_scheduled(method, adjacency, rounds, resolution_rounds, costs):
    return method.assign(Instances(costs, adjacency), rounds, seed=3, resolution_rounds=resolution_rounds).assignment


@pytest.mark.parametrize("name", decentralized())
def test_final_output_ignores_costs_beyond_the_exchanges_used(name):
    """After resolution, at its total exchanges X (method + resolution), a robot's goal does not
    depend on the costs of robots more than X hops away. The schedule is that of the base run:
    its method rounds, then X minus their exchanges of resolution."""
    fixed = options(name)[2]
    method = batched_method(name)
    rounds = 1 if fixed is None else fixed
    inst, _ = generate(10, 14, density=0.15, seed=31)
    h = hops(inst.adjacency)
    base = method.assign(inst, rounds, seed=3)
    per_round = method.exchanges_per_round
    rng = np.random.default_rng(4)
    checked = near_moved = 0
    schedule = np.stack([base.method_exchanges // per_round, base.exchanges], axis=1)
    for r, x in np.unique(schedule, axis=0):
        group = np.flatnonzero((schedule == (r, x)).all(axis=1))
        run = functools.partial(run_scheduled, method, inst.adjacency, int(r), int(x - r * per_round))
        np.testing.assert_array_equal(run(inst.costs)[group], base.assignment[group])
        for i in (0, 4, 9, 13):
            far = np.zeros(h.shape[:2], dtype=bool)
            far[group] = h[group, i, :] > x
            if far.any():
                costs = inst.costs.copy()
                costs[far] = rng.uniform(0, costs.max(), size=(int(far.sum()), inst.goals))
                np.testing.assert_array_equal(run(costs)[group, i], base.assignment[group, i])
                checked += int(far.any(axis=1).sum())
            near = np.zeros_like(far)
            near[group] = (h[group, i, :] <= x) & (h[group, i, :] > 0)
            costs = inst.costs.copy()
            costs[near] = rng.uniform(0, costs.max(), size=(int(near.sum()), inst.goals))
            near_moved += int((run(costs)[group] != base.assignment[group]).any())
    assert checked >= 5, "too few robots beyond X hops: the test would prove nothing"
    if name != "random":  # random's choice ignores every cost
        assert near_moved > 0, "costs within X hops never matter: the test could not fail"
