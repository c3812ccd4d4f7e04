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
from fleet.refine import DEFAULT_REFINE_ROUNDS

NAMES = list(ROBOT_REGISTRY)


@functools.cache
def weights():
    from fleet.robot import Weights

    return Weights.load()  # the shipped default model


# name -> (batched options, per-robot options, fixed rounds or None); others need none.
OPTIONS = {
    "dgnn": lambda: ({}, {"weights": weights()}, weights().config.rounds),
    "dgnn-auction": lambda: ({}, {"weights": weights()}, None),  # loaded once, as an agent does
}
# Methods whose per-robot form is slow here: the equality runs on fewer cases (N <= 10, L = 3).
LIGHT = {"dgnn-auction"}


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
    # Fewer goals than robots: every robot pads its row with holds, as the batched form does.
    out.append(("fewer-goals-N10-M6", generate_varied(4, 10, goals=6, density=(0.15, 1.0), seed=12)[0]))
    out.append(("fewer-goals-disconnected-N8-M3", disconnected(generate(3, 8, goals=3, density=0.7, seed=8)[0])))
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
    light = name in LIGHT
    checked = 0
    for _, inst in cases():
        if light and inst.robots > 10:
            continue
        for rounds in sorted({rounds_for(name, 3)} if light else {rounds_for(name, 1), rounds_for(name, 3)}):
            method_ex = rounds * cls.exchanges_per_round
            # No cap; a cap that cuts the resolution; one that cuts the method's own rounds too.
            caps = [None, method_ex + 1]
            if options(name)[2] is None:
                caps.append(max(1, method_ex - 1))
            for cap in caps:
                assert_equal(*run_both(name, inst, rounds, exchanges_max=cap))
                checked += 1
    assert checked >= 15


@pytest.mark.parametrize("name", NAMES)
def test_a_cap_on_the_exchanges_is_never_exceeded(name):
    # A mission's cap holds for the method and the resolution together, robots apart as batched. A
    # method whose model fixes L keeps its L rounds: the cap comes out of what follows them.
    inst = cases()[3][1]
    rounds = rounds_for(name, 3)
    fixed = options(name)[2] is not None
    free, _ = run_both(name, inst, rounds)
    total = int(free.exchanges.max())
    caps = sorted({cap for cap in (rounds, rounds + 1, rounds + 2, total - 1) if cap >= (rounds if fixed else 1)})
    assert any(cap < total for cap in caps)
    for cap in caps:
        batched, robots = run_both(name, inst, rounds, exchanges_max=cap)
        assert_equal(batched, robots)
        assert robots.exchanges.max() <= cap, f"cap {cap}: {robots.exchanges.max()} exchanges"


def test_a_cap_cuts_dgnns_decode_to_the_hops_it_leaves():
    # L rounds, then as many decode hops as fit: none at a cap of L (the argmax), one at L + 1.
    inst = cases()[3][1]
    rounds = rounds_for("dgnn", 3)
    for cap, decode in ((rounds, dict(decode="argmax")), (rounds + 1, dict(decode_hops=1)),
                        (rounds + 2, dict(decode_hops=2))):
        capped = batched_method("dgnn").assign(inst, rounds, exchanges_max=cap, resolve_conflicts=False)
        uncapped = get_method("dgnn", **decode).assign(inst, rounds, resolve_conflicts=False)
        np.testing.assert_array_equal(capped.choice.assignment, uncapped.choice.assignment)
        np.testing.assert_array_equal(capped.method_exchanges, uncapped.method_exchanges)
        assert capped.method_exchanges.max() == cap
    # ... and the cut decodes differ from the default three hops somewhere on these instances.
    full = batched_method("dgnn").assign(inst, rounds, resolve_conflicts=False).choice.assignment
    argmax = batched_method("dgnn").assign(inst, rounds, exchanges_max=rounds, resolve_conflicts=False)
    assert (argmax.choice.assignment != full).any()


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


# ---------------------------------------------------------------- a per-message byte budget


def budgeted():
    return [name for name in NAMES if name in REGISTRY and type(batched_method(name)).budgeted]


# A budget that binds at N = 10 and 20 for every budgeted method (its own smallest where larger),
# and a looser one. DGNN-GA's smallest is its round message (K x F floats); only its decode's relays
# are cut, which binds on a team of 60 (`binding_case`).
TIGHT = {"dhba": 380, "dgnn": 1386}
LOOSE = {"dgnn": 1600}
BUDGETS = ("tight", "loose")


def budget(name, which):
    return TIGHT.get(name, 300) if which == "tight" else LOOSE.get(name, 700)


@functools.cache
def binding_case(name):
    """Instances on which the tight budget binds: N = 20 of `cases`, or 60 robots for dgnn."""
    return generate(2, 60, density=(0.2, 0.4), seed=9)[0] if name == "dgnn" else cases()[6][1]


@pytest.mark.parametrize("name", budgeted())
@pytest.mark.parametrize("which", BUDGETS)
def test_under_a_byte_budget_robots_apart_equal_the_batched_method(name, which):
    msg_bytes = budget(name, which)
    cls = robot_method(name)
    insts = [inst for _, inst in cases()] + ([binding_case(name)] if name == "dgnn" else [])
    for inst in insts:
        for rounds in sorted({rounds_for(name, 1), rounds_for(name, 3)}):
            method_ex = rounds * cls.exchanges_per_round
            caps = [None, method_ex + 1] + ([max(1, method_ex - 1)] if options(name)[2] is None else [])
            for cap in caps:
                assert_equal(*run_both(name, inst, rounds, exchanges_max=cap, msg_bytes=msg_bytes))


@pytest.mark.parametrize("name", budgeted())
def test_every_message_fits_the_budget_and_the_budget_binds(name):
    inst = binding_case(name)
    rounds = rounds_for(name, 3)
    _, _, free = messages(name, inst, rounds)
    assert max(message_bytes(msg) for msg in free) > budget(name, "tight")
    for msg_bytes in (budget(name, which) for which in BUDGETS):
        checked = []

        def check(robot, msg, checked=checked):
            robot.check(msg)  # at the stage it was sent in (DGNN-GA's decode exchanges check otherwise)
            checked.append(msg)

        cls, robot, sent = messages(name, inst, rounds, msg_bytes=msg_bytes, on_sent=check)
        assert max(message_bytes(msg) for msg in sent) <= msg_bytes and checked
        for msg in sent:
            check_message(cls, msg, inst.robots, inst.goals)
    # ... and changes what the robots decide, or how many exchanges they need, somewhere. DGNN-GA's
    # decode cuts far rows to their best entries first, and the shipped model's choice is mostly among
    # them: on the 60-robot case no decision changes, and the more the relays are cut the more do
    # (session 9's model, L = 5: 0 of 120 robots changed, 25 of 150).
    if name == "dgnn":
        inst = generate(1, 150, density=(0.2, 0.3), seed=9)[0]
    differ = False
    for rounds in sorted({rounds_for(name, 3), rounds_for(name, 30)}):
        unlimited = batched_method(name).assign(inst, rounds, seed=5)
        tight = batched_method(name, budget(name, "tight")).assign(inst, rounds, seed=5)
        differ |= bool((unlimited.choice.assignment != tight.choice.assignment).any()
                       or (unlimited.method_exchanges != tight.method_exchanges).any())
    assert differ


@pytest.mark.parametrize("name", budgeted())
@pytest.mark.parametrize("msg_bytes", [-1, 1.5, 50])
def test_a_bad_budget_is_a_clear_error(name, msg_bytes):
    inst = cases()[0][1]
    rounds = rounds_for(name, 1)
    with pytest.raises(ValueError, match="msg_bytes"):
        get_method(name, msg_bytes=msg_bytes, **options(name)[0]).assign(inst, rounds)
    cls = robot_method(name)
    ctx = contexts(inst.adjacency[0], inst.goals, rounds, shared_start(cls, 1, inst.robots, inst.goals, 0)[0]
                   if cls.needs_start else None, msg_bytes)[0]
    with pytest.raises(ValueError, match="msg_bytes"):
        cls(ctx, inst.costs[0, 0], **options(name)[1])


def test_unlimited_is_none_or_zero():
    inst = cases()[6][1]
    for name in budgeted():
        rounds = rounds_for(name, 2)
        a = batched_method(name).assign(inst, rounds, seed=1).assignment
        np.testing.assert_array_equal(get_method(name, msg_bytes=0).assign(inst, rounds, seed=1).assignment, a)


def test_cbaa_tables_equal_the_bid_log_without_a_budget():
    # The explicit tables (used under a budget) and the bid log are two forms of the same consensus.
    from fleet.methods.cbaa import choose_tables

    for _, inst in cases():
        for rounds in (1, 4, 30):
            ch = batched_method("cbaa").choose(inst, rounds, np.random.default_rng(0))
            final, used, fixed, _, own = choose_tables(-inst.costs, inst.adjacency, rounds, None)
            np.testing.assert_array_equal(final, ch.assignment)
            np.testing.assert_array_equal(used, ch.rounds_used)
            np.testing.assert_array_equal(own, ch.robot_exchanges)


def test_dhba_budget_sends_news_nearest_rows_first():
    from fleet.methods.dhba import _BASE, piece_bytes, send_plan

    m = 50
    count = np.array([m, m, 7, 0, m])
    first = np.array([0, 1, 2, 99, 1])
    nothing = np.zeros(5, dtype=np.int64)
    plan = send_plan(count, nothing, first, m, 900)
    assert plan[3] == 0 and (plan <= count).all() and plan[0] >= plan[1] >= 1
    assert plan[2] == min(7, plan[1])  # a row known in part sends no more than it knows
    assert piece_bytes(nothing, plan, m).sum() <= 900 - _BASE
    # What was sent is not sent again: the next exchange goes on from there.
    again = send_plan(count, plan, first, m, 900)
    assert (again >= plan).all() and (again > plan).any()
    np.testing.assert_array_equal(send_plan(count, count, first, m, 900), count)  # no news: nothing
    np.testing.assert_array_equal(send_plan(count, nothing, first, m, 10 ** 6), count)  # all fits


# ---------------------------------------------------------------- messages


def messages(name, inst, rounds, b=0, on_sent=None, **robot_opts):
    """Every message the robots of instance b send (and one receiving robot), in a synchronous run.
    on_sent(robot, msg) is called for each message with robot 0 at the exchange it is sent in (its
    checks may depend on the stage: DGNN-GA's decode exchange, dgnn-auction's stages)."""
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
                if on_sent is not None and not robots[0].done():
                    on_sent(robots[0], last[r.ctx.robot])
        for r in robots:
            if not r.done():
                r.step({k: last[k] for k in r.ctx.neighbours if k in last})
    return cls, robots[0], sent


def other_dtype(v: np.ndarray) -> np.ndarray:
    return v.astype("<f8" if v.dtype != np.dtype("<f8") else "<f4")


@pytest.mark.parametrize("name", NAMES)
def test_messages_pass_their_schema_and_broken_ones_fail_it(name):
    inst = cases()[3][1]
    checked = []
    cls, robot, sent = messages(name, inst, rounds_for(name, 2),
                                on_sent=lambda robot, msg: checked.append(robot.check(msg) or msg))
    n, m = inst.robots, inst.goals
    assert sent and set(cls.fields) <= set(sent[0]) and checked
    for msg in sent:
        check_message(cls, msg, n, m)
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
    tried = 0

    def check_broken(robot, msg):
        nonlocal tried
        robot.check(msg)  # as sent it passes, at the robot's stage; out of range it must not
        for field, spec in cls.fields.items():
            v = msg[field]
            if spec.kind == "int":
                bad = 10 ** 6
            elif spec.kind in ("<i4", "<u2") and v.size:
                bad = np.full_like(v, np.iinfo(v.dtype).max)  # beyond every robot and goal index here
            else:
                continue
            with pytest.raises(MessageError):
                robot.check({**msg, field: bad})
            tried += 1

    cls = robot_method(name)
    messages(name, inst, rounds_for(name, 2), on_sent=check_broken)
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


def locality_cases():
    out = [(name, None) for name in decentralized()]
    return out + [(name, budget(name, "tight")) for name in budgeted()]


@pytest.mark.parametrize(("name", "msg_bytes"), locality_cases())
def test_final_output_ignores_costs_beyond_the_exchanges_used(name, msg_bytes):
    """After resolution, at its total exchanges X (method + resolution), a robot's goal does not
    depend on the costs of robots more than X hops away, with or without a byte budget. The
    schedule is that of the base run: its method rounds, then X minus their exchanges of resolution."""
    fixed = options(name)[2]
    method = batched_method(name, msg_bytes)
    rounds = 1 if fixed is None else fixed
    inst, _ = generate(10, 14, density=0.15, seed=31)
    h = hops(inst.adjacency)
    base = method.assign(inst, rounds, seed=3)
    rng = np.random.default_rng(4)
    checked = near_moved = 0
    # Rounds asked, the method's exchanges (DGNN-GA's decode exchange included), exchanges in all.
    asked = base.choice.rounds_used if method.fixed_point else np.full(inst.batch, rounds)
    schedule = np.stack([asked, base.method_exchanges, base.exchanges], axis=1)
    for r, e, x in np.unique(schedule, axis=0):
        group = np.flatnonzero((schedule == (r, e, x)).all(axis=1))
        run = functools.partial(run_scheduled, method, inst.adjacency, int(r), int(x - e))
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


# ---------------------------------------------------------------- the resolution with a budget per robot


def test_resolution_with_a_budget_per_robot_equals_the_robots_apart():
    # Under a cap each robot counts its resolution budget from what it knows; a robot past its
    # budget stands by its last claim, one with none is never heard.
    import dataclasses

    from fleet.methods.per_robot import ResolutionRobot, pad_holds, run_exchanges
    from fleet.resolve import resolve, resolve_budgets

    rng = np.random.default_rng(0)
    differs = 0
    for _, inst in cases():
        b, n = inst.batch, inst.robots
        costs = pad_holds(inst.costs, n)  # fewer goals than robots: the resolution sees the holds
        choice = rng.integers(0, n, size=(b, n))
        for budgets in (rng.integers(0, 4, size=(b, n)), np.full((b, n), 2)):
            res = resolve_budgets(choice, costs, inst.adjacency, budgets)
            for bi in range(b):
                ctxs = contexts(inst.adjacency[bi], inst.goals, 0)
                robots = [ResolutionRobot(dataclasses.replace(ctx, rounds=int(budgets[bi, i])), inst.costs[bi, i],
                                          int(choice[bi, i])) for i, ctx in enumerate(ctxs)]
                run_exchanges(robots)
                np.testing.assert_array_equal([r.decision() for r in robots], res.assignment[bi])
                assert max(r.exchanges_used() for r in robots) == res.rounds[bi]
        # The same budget for all is the plain capped resolution; unequal budgets do matter.
        uniform = resolve(choice, costs, inst.adjacency, max_rounds=2)
        same = resolve_budgets(choice, costs, inst.adjacency, np.full((b, n), 2))
        np.testing.assert_array_equal(same.assignment, uniform.assignment)
        unequal = resolve_budgets(choice, costs, inst.adjacency, rng.integers(0, 3, size=(b, n)))
        differs += int((unequal.assignment != uniform.assignment).any())
    assert differs > 0


# ---------------------------------------------------------------- fleet assign --msg-bytes


def test_fleet_assign_takes_a_byte_budget(tmp_path):
    import json

    from typer.testing import CliRunner

    from fleet.cli import app
    from fleet.errors import FleetError

    inst = cases()[6][1]
    path = tmp_path / "x.npz"
    inst.save(path)
    runner = CliRunner()

    def assign(budget):
        out = tmp_path / f"y-{budget}.npz"
        run = runner.invoke(app, ["assign", "-m", "dhba", "-L", "3", "--in", str(path), "--out", str(out),
                                  "--msg-bytes", budget, "--json"])
        return run, out

    results = {}
    for text in ("none", "0", "380"):
        run, out = assign(text)
        assert run.exit_code == 0, run.output
        summary = json.loads(run.output.strip().splitlines()[-1])
        assert summary["msg_bytes"] == (None if text in ("none", "0") else int(text))
        results[text] = np.load(out)["assignment"]
    np.testing.assert_array_equal(results["none"], results["0"])
    # As the fleet flies it: the resolution, then the refinement under the same budget.
    expected = batched_method("dhba", 380).assign(inst, 3, refine_rounds=DEFAULT_REFINE_ROUNDS, msg_bytes=380)
    np.testing.assert_array_equal(results["380"], expected.assignment)
    assert (results["380"] != results["none"]).any()
    for bad in ("abc", "-5", "100"):
        run, _ = assign(bad)
        # A FleetError: the command line prints it as one line (fleet.cli.main), never a traceback.
        assert run.exit_code != 0 and isinstance(run.exception, FleetError), run.output
        assert "msg-bytes" in str(run.exception) or "msg_bytes" in str(run.exception)


def test_the_agents_lean_assignment_solver_is_scipys():
    """fleet.lsap loads scipy's compiled linear_sum_assignment without scipy.optimize (49 MB per
    agent): it must be the same function, with the same answers and the same refusal."""
    import scipy.optimize

    from fleet.lsap import linear_sum_assignment

    rng = np.random.default_rng(0)
    for shape in ((1, 1), (5, 5), (7, 12), (12, 7)):
        costs = rng.uniform(0, 10, shape)
        for got, want in zip(linear_sum_assignment(costs), scipy.optimize.linear_sum_assignment(costs), strict=True):
            assert np.array_equal(got, want)
    with pytest.raises(ValueError):
        linear_sum_assignment(np.array([[np.inf, np.inf], [1.0, np.inf]]))
