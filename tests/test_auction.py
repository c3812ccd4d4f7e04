"""The distributed ε-auction (fleet.methods.auction): guarantees, the two forms equal, messages."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from fleet.instances import Instances, generate, hops, hungarian
from fleet.methods import get_method, robot_method
from fleet.methods.auction import AuctionMethod, AuctionRobot, auction_bytes, epsilons
from fleet.methods.per_robot import MessageError, check_message, contexts, run_exchanges, run_robots


def connected(inst: Instances) -> np.ndarray:
    return (hops(inst.adjacency) < inst.robots).all(axis=(1, 2))


def cost_of(costs: np.ndarray, assignment: np.ndarray) -> np.ndarray:
    b, n = assignment.shape
    return costs[np.arange(b)[:, None], np.arange(n)[None, :], assignment].sum(axis=1)


def two_parts(n_a: int, n_b: int) -> np.ndarray:
    """Two cliques that cannot hear each other."""
    adj = np.zeros((n_a + n_b, n_a + n_b), dtype=bool)
    adj[:n_a, :n_a] = True
    adj[n_a:, n_a:] = True
    return adj


def test_connected_graphs_end_conflict_free_within_the_epsilon_bound():
    inst, _ = generate(40, 12, density=(0.3, 1.0), seed=3)
    keep = connected(inst)
    inst = inst.subset(np.flatnonzero(keep))
    res = AuctionMethod().assign(inst, 3000, resolve_conflicts=False)
    assert res.choice.converged.all() and res.choice.complete.all()
    assert res.conflict_free.all()
    opt = cost_of(inst.costs, hungarian(inst.costs))
    got = cost_of(inst.costs, res.assignment)
    eps_final = epsilons(inst.costs)[..., -1].sum(axis=1)
    gap = got - opt
    # Σ ε_i of the last phase (plus the float32 rounding of prices), and that is <= δ x optimum.
    assert (gap <= eps_final * (1 + 1e-4)).all()
    assert (eps_final <= 0.01 * opt + 1e-12).all()
    # The dual certificate is a true bound, and tight enough to be useful.
    assert (gap <= res.choice.bound * (1 + 1e-6) + 1e-9).all()
    assert (res.choice.bound <= eps_final * (1 + 1e-4)).all()
    # Not vacuous: the auction moved robots away from their cheapest goals.
    assert (res.assignment != inst.costs.argmin(axis=2)).any()


def test_integer_costs_are_solved_exactly_with_epsilon_below_one_over_n():
    rng = np.random.default_rng(5)
    n = 9
    costs = rng.integers(0, 12, size=(30, n, n)).astype(float)  # many ties: the hard case for exactness
    adj = np.ones((30, n, n), dtype=bool)
    adj[:, 0, 5:] = adj[:, 5:, 0] = False  # not a clique: the consensus takes more than one hop
    inst = Instances(costs, adj)
    res = AuctionMethod(epsilon=1.0 / (n + 1)).assign(inst, 5000, resolve_conflicts=False)
    assert res.choice.converged.all() and res.conflict_free.all()
    np.testing.assert_array_equal(cost_of(costs, res.assignment), cost_of(costs, hungarian(costs)))
    # With a coarse ε the same instances are not all solved exactly: the test above can fail.
    coarse = AuctionMethod(epsilon=3.0, phases=1).assign(inst, 5000, resolve_conflicts=False)
    assert (cost_of(costs, coarse.assignment) > cost_of(costs, hungarian(costs))).any()


def test_more_goals_than_robots():
    inst, _ = generate(20, 7, goals=11, density=1.0, seed=8)
    res = AuctionMethod().assign(inst, 3000, resolve_conflicts=False)
    assert res.choice.converged.all() and res.conflict_free.all()
    gap = cost_of(inst.costs, res.assignment) - cost_of(inst.costs, hungarian(inst.costs))
    assert (gap <= res.choice.bound * (1 + 1e-6) + 1e-9).all()
    assert (gap <= epsilons(inst.costs, robots=7)[..., -1].sum(axis=1) * (1 + 1e-4)).all()


def test_a_disconnected_graph_ends_each_part_conflict_free_and_says_so():
    rng = np.random.default_rng(2)
    adj = two_parts(4, 5)
    costs = rng.uniform(1, 10, size=(6, 9, 9))
    inst = Instances(costs, np.repeat(adj[None], 6, 0))
    res = AuctionMethod().assign(inst, 2000, resolve_conflicts=False)
    assert not res.choice.converged.any() and not res.choice.complete.any()
    for a in res.assignment:
        for part in (a[:4], a[4:]):
            assert np.unique(part).size == part.size  # conflict-free within each part
    # The robots say so themselves.
    robots = [AuctionRobot(ctx, costs[0, i]) for i, ctx in enumerate(contexts(adj, 9, 2000))]
    run_exchanges(robots)
    assert all(r.settled_final() for r in robots) and not any(r.complete() for r in robots)
    # ... and on a connected graph they say the opposite.
    full = np.ones((9, 9), dtype=bool)
    robots = [AuctionRobot(ctx, costs[0, i]) for i, ctx in enumerate(contexts(full, 9, 2000))]
    run_exchanges(robots)
    assert all(r.settled_final() and r.complete() for r in robots)


def random_instances(seed: int) -> Instances:
    """Random sizes and densities, one disconnected graph; more goals than robots in some, fewer
    in the odd seeds (the robots pad their rows with holds)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(4, 9))
    m = n + int(rng.integers(0, 3)) if seed % 2 == 0 else n - int(rng.integers(1, 4))
    inst, _ = generate(4, n, goals=m, density=(0.1, 1.0), seed=seed)
    adj = inst.adjacency.copy()
    adj[0] = two_parts(n // 2, n - n // 2)
    return Instances(inst.costs, adj)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("budget", [dict(rounds=2000), dict(rounds=9), dict(rounds=2000, exchanges_max=25)])
def test_batched_equals_per_robot(seed, budget):
    inst = random_instances(seed)
    res = AuctionMethod().assign(inst, budget["rounds"], exchanges_max=budget.get("exchanges_max"))
    rr = run_robots(AuctionRobot, inst.costs, inst.adjacency, budget["rounds"],
                    exchanges_max=budget.get("exchanges_max"))
    np.testing.assert_array_equal(res.choice.assignment, rr.choice)
    np.testing.assert_array_equal(res.method_exchanges, rr.method_exchanges)
    np.testing.assert_array_equal(res.assignment, rr.assignment)
    np.testing.assert_array_equal(res.exchanges, rr.exchanges)


def test_registered_in_both_forms():
    assert robot_method("auction") is AuctionRobot
    assert isinstance(get_method("auction"), AuctionMethod)


def test_deterministic_and_independent_of_message_order():
    inst, _ = generate(3, 8, density=0.6, seed=4)
    a = AuctionMethod().assign(inst, 500)
    b = AuctionMethod().assign(inst, 500)
    np.testing.assert_array_equal(a.assignment, b.assignment)
    np.testing.assert_array_equal(a.exchanges, b.exchanges)
    # A robot's step does not depend on the order its neighbours' messages come in.
    ctxs = contexts(inst.adjacency[0], 8, 50)
    robots = [AuctionRobot(c, inst.costs[0, i]) for i, c in enumerate(ctxs)]
    msgs = {r.ctx.robot: r.outgoing() for r in robots}
    twin = AuctionRobot(ctxs[0], inst.costs[0, 0])
    got = {k: msgs[k] for k in ctxs[0].neighbours}
    robots[0].step(got)
    twin.step(dict(reversed(list(got.items()))))
    np.testing.assert_array_equal(robots[0].prices, twin.prices)
    np.testing.assert_array_equal(robots[0].bidders, twin.bidders)


def packed_size(msg: dict) -> int:
    """msgpack bytes of the fields as {dtype, shape, data} maps, plus a 100 B envelope."""
    def pack(v):
        if isinstance(v, np.ndarray):
            return {"dtype": v.dtype.str, "shape": list(v.shape), "data": v.tobytes()}
        return v

    return len(msgpack.packb({k: pack(v) for k, v in msg.items()}, use_bin_type=True)) + 100


@pytest.mark.parametrize("m", [10, 50, 150])
def test_message_is_O_M_and_fits_1400_bytes(m):
    rng = np.random.default_rng(m)
    adj = np.ones((m, m), dtype=bool)
    robots = [AuctionRobot(c, rng.uniform(0, 1e4, m)) for c in contexts(adj, m, 10)]
    run_exchanges(robots, max_exchanges=3)
    msg = robots[1].outgoing()
    assert set(msg) == {"prices", "bidders", "changed"}
    assert packed_size(msg) <= 1400
    assert packed_size(msg) <= auction_bytes(m)  # the bound the budget check uses holds
    check_message(AuctionRobot, msg, m, m)
    robots[0].check(msg)


def test_a_byte_budget_below_the_message_is_a_clear_error(shipped):
    from fleet.methods.auction import DGNNAuctionMethod, DGNNAuctionRobot

    path, weights = shipped
    inst, _ = generate(1, 150, density=1.0, seed=1)
    with pytest.raises(ValueError, match="msg_bytes >= 1385"):
        AuctionMethod(msg_bytes=1000).assign(inst, 10)
    assert AuctionMethod(msg_bytes=1400).assign(inst, 3).assignment.shape == (1, 150)
    ctx = contexts(inst.adjacency[0], 150, 10, msg_bytes=1000)[0]
    with pytest.raises(ValueError, match="msg_bytes"):
        AuctionRobot(ctx, inst.costs[0, 0])
    # dgnn-auction's auction stage also carries the (empty) DGNN-GA fields: 1,400 B hold M <= 140 goals.
    with pytest.raises(ValueError, match="msg_bytes >= 1477"):
        DGNNAuctionMethod(checkpoint=path, msg_bytes=1400).assign(inst, 10)
    with pytest.raises(ValueError, match="msg_bytes"):
        DGNNAuctionRobot(contexts(inst.adjacency[0], 150, 10, msg_bytes=1400)[0], inst.costs[0, 0], weights=weights)
    assert auction_bytes(140, 32, 8) <= 1400


def test_bad_input_is_a_clear_error():
    ctx = contexts(np.ones((3, 3), dtype=bool), 3, 10)[0]
    with pytest.raises(ValueError, match="delta"):
        AuctionMethod(delta=0)
    with pytest.raises(ValueError, match="epsilon"):
        AuctionRobot(ctx, np.ones(3), epsilon=-1.0)
    with pytest.raises(ValueError, match="phases"):
        AuctionRobot(ctx, np.ones(3), phases=0)
    with pytest.raises(ValueError, match="anchor"):
        AuctionRobot(ctx, np.ones(3), anchor=3)
    robot = AuctionRobot(ctx, np.ones(3))
    good = robot.outgoing()
    for bad, reason in (({"bidders": np.array([0, 4, 1], dtype=np.int32)}, "range"),
                        ({"prices": np.array([0, np.inf, 0], dtype=np.float32)}, "range"),
                        ({"prices": np.zeros(2, dtype=np.float32)}, "shape")):
        with pytest.raises(MessageError) as err:
            robot.check({**good, **bad})
        assert err.value.reason == reason


# ---------------------------------------------------------------------------- dgnn-auction

@pytest.fixture(scope="module")
def shipped():
    from fleet.modelfile import default_model_path
    from fleet.robot import Weights

    return default_model_path(), Weights.load()


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("budget", [dict(rounds=2000), dict(rounds=12), dict(rounds=2000, exchanges_max=20),
                                    dict(rounds=3)])  # 3 < L = 5: the cold auction in both forms
def test_dgnn_auction_batched_equals_per_robot(seed, budget, shipped):
    from fleet.methods.auction import DGNNAuctionMethod, DGNNAuctionRobot

    path, weights = shipped
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 9))
    inst, _ = generate(3, n, density=(0.2, 1.0), seed=seed)
    adj = inst.adjacency.copy()
    adj[0] = two_parts(n // 2, n - n // 2)
    inst = Instances(inst.costs, adj)
    res = DGNNAuctionMethod(checkpoint=path).assign(inst, budget["rounds"], exchanges_max=budget.get("exchanges_max"))
    rr = run_robots(DGNNAuctionRobot, inst.costs, inst.adjacency, budget["rounds"],
                    exchanges_max=budget.get("exchanges_max"), weights=weights)
    # The warm start reads the learned scores only through each robot's argmax: decisions are compared.
    np.testing.assert_array_equal(res.choice.assignment, rr.choice)
    np.testing.assert_array_equal(res.assignment, rr.assignment)
    np.testing.assert_array_equal(res.exchanges, rr.exchanges)
    if budget["rounds"] >= 5:
        assert (res.method_exchanges >= 5).all()  # DGNN-GA's L rounds count


def test_dgnn_auction_messages_validate_in_both_stages(shipped):
    from fleet.methods.auction import DGNNAuctionRobot

    _, weights = shipped
    inst, _ = generate(1, 6, density=1.0, seed=1)
    ctxs = contexts(inst.adjacency[0], 6, 100)
    robots = [DGNNAuctionRobot(c, inst.costs[0, i], weights=weights) for i, c in enumerate(ctxs)]
    first = robots[1].outgoing()
    check_message(DGNNAuctionRobot, first, 6, 6)
    robots[0].check(first)
    run_exchanges(robots, max_exchanges=6)  # past L = 5: the auction stage
    later = robots[1].outgoing()
    check_message(DGNNAuctionRobot, later, 6, 6)
    robots[0].check(later)
    assert later["prices"].size == 6 and later["goals"].size == 0
    with pytest.raises(MessageError):
        robots[0].check(first)  # a DGNN-GA message in the auction stage


def test_warm_start_keeps_the_guarantees(shipped):
    from fleet.methods.auction import DGNNAuctionMethod

    path, _ = shipped
    inst, _ = generate(30, 10, density=(0.4, 1.0), seed=7)
    inst = inst.subset(np.flatnonzero(connected(inst)))
    warm = DGNNAuctionMethod(checkpoint=path).assign(inst, 5000, resolve_conflicts=False)
    assert warm.choice.converged.all() and warm.conflict_free.all()
    gap = cost_of(inst.costs, warm.assignment) - cost_of(inst.costs, hungarian(inst.costs))
    assert (gap <= epsilons(inst.costs)[..., -1].sum(axis=1) * (1 + 1e-4)).all()
    assert (warm.method_exchanges > 5).all()


@pytest.mark.xfail(strict=True, reason="MISSED target (issue 9): prices set from DGNN-GA's decisions (77 % right "
                   "at N = 20) are no closer to the auction's equilibrium than cold ones; see bench/bench_auction.py")
def test_warm_start_halves_the_exchanges_to_converge(shipped):
    from fleet.methods.auction import DGNNAuctionMethod

    path, _ = shipped
    inst, _ = generate(40, 20, density=0.9, seed=9)
    inst = inst.subset(np.flatnonzero(connected(inst)))
    cold = AuctionMethod().assign(inst, 5000)
    warm = DGNNAuctionMethod(checkpoint=path).assign(inst, 5000)
    assert warm.choice.converged.all() and cold.choice.converged.all()
    assert np.median(warm.exchanges) <= 0.5 * np.median(cold.exchanges)
