"""The four decentralized baselines of section V-E: CBAA, DHBA, Local Hungarian, D-CAPT."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from fleet.instances import Instances, generate, hops, hungarian
from fleet.methods import dcapt, get_method, lh
from fleet.methods._common import initial_assignment, robot_priority, splitmix64
from fleet.resolve import count_conflicts

FULL3 = np.ones((3, 3), dtype=bool)
PATH3 = np.array([[1, 1, 0], [1, 1, 1], [0, 1, 1]], dtype=bool)


def one(costs, adjacency) -> Instances:
    return Instances(np.asarray(costs, dtype=float)[None], np.asarray(adjacency, dtype=bool)[None])


def choose(name, inst, rounds, seed=0):
    return get_method(name).choose(inst, rounds, np.random.default_rng(seed))


def total_cost(costs, assignment):
    b, n = assignment.shape
    return costs[np.arange(b)[:, None], np.arange(n)[None, :], assignment].sum(axis=1)


def connected(inst):
    h = hops(inst.adjacency)
    n = inst.robots
    return (h < n).all(axis=(1, 2)), h.max(axis=(1, 2))


def assert_one_to_one(assignment):
    for row in assignment:
        held = row[row >= 0]
        assert len(held) == len(set(held.tolist())), row


# ---------------------------------------------------------------- references written for the tests


def sequential_greedy(costs):
    """Repeatedly take the globally cheapest remaining (robot, goal); ties: lower robot, then goal."""
    n, m = costs.shape
    left = costs.astype(float).copy()
    out = np.full(n, -1)
    for _ in range(n):
        i, j = np.unravel_index(np.argmin(left), left.shape)  # row-major: lower robot id first
        out[i] = j
        left[i, :] = np.inf
        left[:, j] = np.inf
    return out


def cbaa_by_the_paper(costs, adjacency, rounds):
    """CBAA written robot by robot from Choi et al.'s two phases, with explicit per-robot tables."""
    n, m = costs.shape
    score = -costs
    y = np.full((n, m), -np.inf)
    z = np.full((n, m), n)
    x = np.full(n, -1)

    def auction():
        for i in range(n):
            if x[i] >= 0:
                continue
            options = [j for j in range(m) if score[i, j] > y[i, j] or (score[i, j] == y[i, j] and i < z[i, j])]
            if options:
                j = max(options, key=lambda g: (score[i, g], -g))
                x[i], y[i, j], z[i, j] = j, score[i, j], i

    used = rounds
    for l in range(rounds + 1):
        before = (y.copy(), z.copy(), x.copy())
        auction()
        sent_y, sent_z = y.copy(), z.copy()  # the snapshot every robot sends
        for i in range(n):
            for j in range(m):
                heard = [k for k in range(n) if adjacency[i, k]]
                best = max(heard, key=lambda k: (sent_y[k, j], -sent_z[k, j]))
                y[i, j], z[i, j] = sent_y[best, j], sent_z[best, j]
            if x[i] >= 0 and z[i, x[i]] != i:
                x[i] = -1
        if (y == before[0]).all() and (z == before[1]).all() and (x == before[2]).all():
            used = l
            y, z, x = before
            break
        if l == rounds:
            y, z, x = before  # that round only checked for a fixed point
    auction()
    return x, used


# ---------------------------------------------------------------- CBAA


def test_cbaa_hand_checked_complete_graph():
    # Round 1: all bid on goal 0, robot 0 (cost 1) wins. Round 2: robots 1 and 2 bid on goal 1,
    # robot 1 wins. Round 3: robot 2 takes goal 2. Round 4 changes nothing.
    costs = [[1, 4, 9], [2, 3, 9], [5, 6, 7]]
    expected = {0: ([0, 0, 0], 0, False), 1: ([0, 1, 1], 1, False), 2: ([0, 1, 2], 2, False),
                3: ([0, 1, 2], 3, True), 6: ([0, 1, 2], 3, True)}
    for rounds, (assignment, used, done) in expected.items():
        ch = choose("cbaa", one(costs, FULL3), rounds)
        assert ch.assignment[0].tolist() == assignment, rounds
        assert (ch.rounds_used[0], ch.converged[0]) == (used, done), rounds


def test_cbaa_hand_checked_path_needs_one_more_round():
    # On the path 0-1-2 the same bids settle as fast, but robot 0 hears robot 2's bid on goal 2
    # only in round 4 (through robot 1): the fixed point is reached one round later.
    costs = [[1, 4, 9], [2, 3, 9], [5, 6, 7]]
    ch = choose("cbaa", one(costs, PATH3), 3)
    assert ch.assignment[0].tolist() == [0, 1, 2] and not ch.converged[0]
    ch = choose("cbaa", one(costs, PATH3), 10)
    assert ch.assignment[0].tolist() == [0, 1, 2]
    assert (ch.rounds_used[0], ch.converged[0]) == (4, True)


def test_cbaa_ties_go_to_the_lower_robot_id_and_no_winner_is_not_robot_0():
    # Robots 0 and 1 bid the same on goal 0; robot 0 must win it, and robot 1 must not mistake the
    # initial "no winner" for robot 0 on goal 1.
    costs = [[0, 5, 5], [0, 1, 5], [5, 5, 0]]
    ch = choose("cbaa", one(costs, FULL3), 5)
    assert ch.assignment[0].tolist() == [0, 1, 2] and ch.converged[0]
    # Zero costs are fine: the bid -0 still beats "no bid".
    ch = choose("cbaa", one(np.zeros((3, 3)), FULL3), 5)
    assert ch.assignment[0].tolist() == [0, 1, 2]


def test_cbaa_with_enough_rounds_is_the_sequential_greedy_assignment():
    n = 9
    inst, _ = generate(60, n, density=(0.15, 1.0), seed=21)
    ok, diameter = connected(inst)
    assert ok.sum() >= 30
    ch = choose("cbaa", inst, n * n)
    assert ch.converged[ok].all()
    assert (ch.rounds_used[ok] <= n * diameter[ok]).all()
    assert (count_conflicts(ch.assignment)[ok] == 0).all()
    for b in np.flatnonzero(ok):
        np.testing.assert_array_equal(ch.assignment[b], sequential_greedy(inst.costs[b]))


@pytest.mark.parametrize("rounds", [0, 1, 2, 3, 5])
def test_cbaa_batch_equals_the_robot_by_robot_algorithm(rounds):
    # The batch keeps bids as a log of who heard what; it must be the paper's table exchange exactly,
    # including the round of the fixed point. Ties are frequent with integer costs.
    inst, _ = generate(12, 7, density=(0.2, 0.7), seed=30 + rounds)
    inst = Instances(np.round(inst.costs / 20.0), inst.adjacency)
    ch = choose("cbaa", inst, rounds)
    for b in range(inst.batch):
        x, used = cbaa_by_the_paper(inst.costs[b], inst.adjacency[b], rounds)
        np.testing.assert_array_equal(ch.assignment[b], x)
        assert ch.rounds_used[b] == used


# ---------------------------------------------------------------- DHBA


def test_dhba_hand_checked_path():
    # Path 0-1-2. Alone, all three want goal 0. After one round robot 0 knows rows {0, 1}
    # (optimum 0->0, 1->2), robot 1 knows everything (optimum 0->1, 1->2, 2->0), robot 2 knows
    # {1, 2} (1->2, 2->0): robots 0 and 2 collide on goal 0. After two rounds (the diameter) all
    # solve the full problem.
    costs = [[1, 3, 8], [2, 9, 3], [1, 4, 9]]
    expected = {0: ([0, 0, 0], 0, False), 1: ([0, 2, 0], 1, False), 2: ([1, 2, 0], 2, True),
                5: ([1, 2, 0], 2, True)}
    for rounds, (assignment, used, done) in expected.items():
        ch = choose("dhba", one(costs, PATH3), rounds)
        assert ch.assignment[0].tolist() == assignment, rounds
        assert (ch.rounds_used[0], ch.converged[0]) == (used, done), rounds


def test_dhba_with_diameter_rounds_is_the_hungarian_optimum():
    inst, _ = generate(40, 10, density=(0.15, 1.0), seed=22)
    ok, diameter = connected(inst)
    assert ok.sum() >= 20
    optimum = hungarian(inst.costs)
    for rounds in sorted(set(diameter[ok].tolist())):
        rows = np.flatnonzero(ok & (diameter == rounds))
        ch = choose("dhba", inst.subset(rows), rounds)
        np.testing.assert_array_equal(ch.assignment, optimum[rows])
        np.testing.assert_array_equal(ch.rounds_used, diameter[rows])
        assert ch.converged.all()


def test_dhba_robot_solves_exactly_its_L_hop_ball():
    inst, _ = generate(10, 9, density=0.3, seed=23)
    rounds = 2
    ch = choose("dhba", inst, rounds)
    h = hops(inst.adjacency)
    for b in range(inst.batch):
        for i in range(inst.robots):
            ball = np.flatnonzero(h[b, i] <= rounds)
            r, c = linear_sum_assignment(inst.costs[b, ball])
            assert ch.assignment[b, i] == c[list(ball[r]).index(i)]


# ---------------------------------------------------------------- locality (costs beyond L hops)


# Hops a method's information travels per round: LH and D-CAPT run a request/reply exchange per
# round (state, then the leader's answer or the proposals), so a round reaches two hops.
HOPS_PER_ROUND = {"cbaa": 1, "dhba": 1, "lh": 2, "dcapt": 2}


@pytest.mark.parametrize("name", ["cbaa", "dhba", "lh", "dcapt"])
@pytest.mark.parametrize("rounds", [1, 3])
def test_choice_ignores_costs_beyond_L_hops(name, rounds):
    # For LH and D-CAPT the random start is global by the paper's assumption: the same seed gives
    # the same start, and then only costs within 2L hops may matter.
    inst, _ = generate(16, 14, density=0.2, seed=24 + rounds)
    h = hops(inst.adjacency)
    reach = rounds * HOPS_PER_ROUND[name]
    rng = np.random.default_rng(7)
    base = choose(name, inst, rounds, seed=3).assignment
    checked = 0
    for i in (0, 5, 13):
        far = h[:, i, :] > reach  # [B, N]
        if not far.any():
            continue
        costs = inst.costs.copy()
        costs[far] = rng.uniform(0, costs.max(), size=(int(far.sum()), inst.goals))
        moved = choose(name, Instances(costs, inst.adjacency), rounds, seed=3).assignment
        np.testing.assert_array_equal(base[:, i], moved[:, i])
        checked += int(far.any(axis=1).sum())
        # The test can fail: costs of robots that are near do change the choices somewhere.
        near = ~far
        near[:, i] = False
        costs = inst.costs.copy()
        costs[near] = rng.uniform(0, costs.max(), size=(int(near.sum()), inst.goals))
        assert (choose(name, Instances(costs, inst.adjacency), rounds, seed=3).assignment != base).any()
    assert checked >= 10


@pytest.mark.parametrize("name", ["lh", "dcapt"])
def test_one_exchange_really_reaches_two_hops(name):
    # The reply is what makes a round of LH / D-CAPT reach two hops: costs of robots exactly two
    # hops away do change some robot's goal after one round (so the accounting above is needed).
    inst, _ = generate(40, 12, density=0.3, seed=40)
    h = hops(inst.adjacency)
    rng = np.random.default_rng(8)
    base = choose(name, inst, 1, seed=3).assignment
    changed = 0
    for i in range(inst.robots):
        two = h[:, i, :] == 2
        if not two.any():
            continue
        costs = inst.costs.copy()
        costs[two] = rng.uniform(0, costs.max(), size=(int(two.sum()), inst.goals))
        moved = choose(name, Instances(costs, inst.adjacency), 1, seed=3).assignment
        changed += int((moved[:, i] != base[:, i]).sum())
    assert changed > 0


# ---------------------------------------------------------------- LH


def test_initial_assignment_is_one_to_one_and_reproducible():
    a = initial_assignment(50, 6, 9, np.random.default_rng(1))
    assert a.shape == (50, 6) and ((a >= 0) & (a < 9)).all()
    assert_one_to_one(a)
    np.testing.assert_array_equal(a, initial_assignment(50, 6, 9, np.random.default_rng(1)))
    assert len({tuple(row) for row in a.tolist()}) > 40  # really random per instance
    with pytest.raises(ValueError):
        initial_assignment(1, 4, 3, np.random.default_rng(0))


def test_lh_hand_checked_complete_graph_solves_in_one_round():
    # One group, the whole team: the optimum of [[1,3,8],[2,9,3],[1,4,9]] is 0->1, 1->2, 2->0 (cost 7).
    costs = np.array([[1, 3, 8], [2, 9, 3], [1, 4, 9]], dtype=float)[None]
    new = lh.improve_round(np.array([[2, 0, 1]]), costs, FULL3[None], round_index=0)
    assert new.tolist() == [[1, 2, 0]]
    # Already optimal: nothing moves.
    assert lh.improve_round(new, costs, FULL3[None], round_index=1).tolist() == [[1, 2, 0]]


def test_an_lh_reply_that_does_not_fit_moves_whole_cycles_largest_gain_first():
    # A group of 5 whose optimum rotates 0 -> 1 -> 2 -> 0 (gain 3) and swaps 3 <-> 4 (gain 4).
    sub = np.full((5, 5), 9.0)
    np.fill_diagonal(sub, [1, 1, 1, 2, 2])
    sub[0, 1] = sub[1, 2] = sub[2, 0] = 0.0
    sub[3, 4] = sub[4, 3] = 0.0
    cols = np.array([1, 2, 0, 4, 3])
    assert lh.kept_moves(sub, cols, None).all() and lh.kept_moves(sub, cols, 5).all()
    assert lh.kept_moves(sub, cols, 4).tolist() == [False, False, False, True, True]  # the swap: more gain
    assert lh.kept_moves(sub, cols, 3).tolist() == [False, False, False, True, True]
    assert not lh.kept_moves(sub, cols, 1).any()  # no whole cycle fits
    sub[0, 1] = sub[1, 2] = sub[2, 0] = -5.0  # now the rotation gains more: it goes first
    assert lh.kept_moves(sub, cols, 4).tolist() == [True, True, True, False, False]
    np.testing.assert_array_equal(lh.group_moves(sub, 4), [1, 2, 0, 3, 4])  # the rest stay
    # Batched, under a budget that lets one reply move 3 members: the same cycle moves.
    start = np.arange(5)[None]
    full = ~np.eye(5, dtype=bool)[None]
    assert lh.improve_round(start, sub[None] + 5.0, full, 0, move_cap=3).tolist() == [[1, 2, 0, 3, 4]]
    assert lh.improve_round(start, sub[None] + 5.0, full, 0).tolist() == [[1, 2, 0, 4, 3]]


def test_lh_hand_checked_path_groups_follow_the_leader():
    # Path 0-1-2. If 1 has the highest priority it leads everyone: the optimum of the team (cost 7).
    # If 0 does, 0 leads {0, 1} (1 + 3 < 8 + 2: they trade) and 2 sits out or leads itself alone.
    # If 2 does, 2 leads {1, 2} (9 + 1 > 2 + 4: they keep their goals).
    costs = np.array([[1, 3, 8], [2, 9, 3], [1, 4, 9]], dtype=float)[None]
    start = np.array([[2, 0, 1]])  # costs 8, 2, 4
    outcomes = {1: ((0, 1, 2), [[1, 2, 0]]), 0: ((0, 1), [[0, 2, 1]]), 2: ((1, 2), [[2, 0, 1]])}
    seen = set()
    for r in range(24):
        top = int(np.argmin(robot_priority(r, 3)))
        group, outcome = outcomes[top]
        members = lh.groups(PATH3[None], r)[0]
        assert tuple(np.flatnonzero(members[top]).tolist()) == group
        assert (members.sum(axis=0) <= 1).all()  # no robot in two groups
        seen.add(top)
        assert lh.improve_round(start, costs, PATH3[None], r).tolist() == outcome
    assert seen == {0, 1, 2}  # the priorities rotate


def test_lh_groups_are_disjoint_stars_around_leaders():
    inst, _ = generate(20, 15, density=(0.1, 0.9), seed=25)
    n = inst.robots
    closed = inst.adjacency | np.eye(n, dtype=bool)
    for r in range(5):
        priority = robot_priority(r, n)
        members = lh.groups(inst.adjacency, r)
        leader = lh.leaders(inst.adjacency, r)
        assert (members.sum(axis=1) <= 1).all()  # no robot in two groups
        leads = np.zeros(members.shape[:2], dtype=bool)
        for b in range(inst.batch):
            for i in range(n):
                hood = np.flatnonzero(closed[b, i])
                leads[b, i] = priority[hood].min() == priority[i]
        for b in range(inst.batch):
            for k in range(n):
                heard = [g for g in np.flatnonzero(closed[b, k]) if leads[b, g]]
                # k joins the leader of highest priority it hears, and sits out when it hears none.
                expected = min(heard, key=lambda g: priority[g]) if heard else -1
                assert leader[b, k] == expected
                if expected >= 0:
                    assert members[b, expected, k] and closed[b, expected, k]
            for g in np.flatnonzero(leads[b]):
                assert members[b, g, g]
                others = np.arange(n) != g
                assert not (inst.adjacency[b, g] & leads[b] & others).any()  # leaders never hear each other
        covered = (leader >= 0).mean()
        assert covered > 0.7  # far more than the cliques of an earlier version (about half)


def test_lh_with_full_communication_reaches_the_optimum():
    inst, _ = generate(30, 12, density=1.0, seed=26)
    ch = choose("lh", inst, 1)
    np.testing.assert_array_equal(ch.assignment, hungarian(inst.costs))
    assert ch.converged.all() and (ch.rounds_used <= 1).all()


def test_lh_on_sparse_graphs_never_raises_cost_nor_duplicates_and_converges():
    inst, _ = generate(20, 10, density=(0.2, 0.6), seed=27)
    ch = choose("lh", inst, 60)
    assert_one_to_one(ch.assignment)
    assert ch.converged.mean() > 0.8
    assert lh.stable(ch.assignment, inst.costs, inst.adjacency)[ch.converged].all()
    start = initial_assignment(inst.batch, inst.robots, inst.goals, np.random.default_rng(0))
    np.testing.assert_array_equal(  # same seed, same start: the method starts from it
        lh.improve_round(start, inst.costs, inst.adjacency, 0),
        choose("lh", inst, 1).assignment)


# ---------------------------------------------------------------- D-CAPT


def greedy_swaps(costs, assignment, adjacency):
    """Reference: the greedy maximum-gain matching of improving neighbour swaps, heaviest first."""
    n = len(assignment)
    c = costs
    pairs = []
    for i, j in itertools.combinations(range(n), 2):
        if adjacency[i, j]:
            before, after = c[i, assignment[i]] + c[j, assignment[j]], c[i, assignment[j]] + c[j, assignment[i]]
            if before - after > 1e-12 * max(abs(before), abs(after)):
                pairs.append((-(before - after), i, j))
    out = np.full(n, -1)
    for _, i, j in sorted(pairs):
        if out[i] < 0 and out[j] < 0:
            out[i], out[j] = j, i
    return out


def test_dcapt_hand_checked_swaps():
    # Start 0->2, 1->0, 2->1 (costs 8, 2, 4). Pair {0,1} gains 8 + 2 - 1 - 3 = 6; pair {0,2} gains
    # 8 + 4 - 3 - 9 = 0; pair {1,2} loses. Robots 0 and 1 propose to each other and swap, whatever
    # the round; robot 2 proposes to nobody.
    costs = np.array([[1, 3, 8], [2, 9, 3], [1, 4, 9]], dtype=float)[None]
    start = np.array([[2, 0, 1]])
    for r in range(4):
        assert dcapt.proposals(start, costs, FULL3[None]).tolist() == [[1, 0, -1]]
        assert dcapt.improve_round(start, costs, FULL3[None], r).tolist() == [[0, 2, 1]]


def chain_costs(g01, g12, g23):
    # Four robots on goals 0..3 (cost 10 each); swapping neighbours k, k+1 gains g_k,k+1.
    c = np.full((4, 4), 10.0)
    for (i, j), g in (((0, 1), g01), ((1, 2), g12), ((2, 3), g23)):
        c[i, j] = c[j, i] = 10.0 - g / 2
    return c[None]


def test_dcapt_hand_checked_greedy_matching_in_one_round():
    start = np.array([[0, 1, 2, 3]])
    full = np.ones((1, 4, 4), dtype=bool)
    path = np.eye(4, dtype=bool) | np.eye(4, k=1, dtype=bool) | np.eye(4, k=-1, dtype=bool)
    # Complete graph, gains 18, 10, 16: everyone sees every pair, so both {0,1} and {2,3} swap at once.
    costs = chain_costs(18, 10, 16)
    assert dcapt.improve_round(start, costs, full, 0).tolist() == [[1, 0, 3, 2]]
    # Gains 18, 19, 16: the greedy matching takes {1,2} first, which blocks both others.
    costs = chain_costs(18, 19, 16)
    assert dcapt.improve_round(start, costs, full, 0).tolist() == [[0, 2, 1, 3]]
    # On the path 0-1-2-3 with gains 5, 6, 7, robot 1 sees pairs {0,1} and {1,2} only (not {2,3}):
    # it proposes to 2, which proposes to 3. {2,3} swap; 0 proposes to 1 in vain. The global greedy
    # matching would also swap {0,1}: a robot cannot know what it does not hear.
    costs = chain_costs(5, 6, 7)
    assert dcapt.proposals(start, costs, path[None]).tolist() == [[1, 2, 3, 2]]
    assert dcapt.improve_round(start, costs, path[None], 0).tolist() == [[0, 1, 3, 2]]


def test_dcapt_partners_are_a_matching_on_the_graph():
    inst, _ = generate(20, 15, density=(0.1, 0.9), seed=28)
    a = initial_assignment(inst.batch, inst.robots, inst.goals, np.random.default_rng(4))
    for _ in range(5):
        partner = dcapt.partners(a, inst.costs, inst.adjacency)
        b, i = np.nonzero(partner >= 0)
        assert (partner[b, partner[b, i]] == i).all()
        assert inst.adjacency[b, i, partner[b, i]].all() and (partner[b, i] != i).all()
        # Every instance where some neighbours can gain makes at least one swap (the heaviest pair).
        improvable = dcapt.pair_improvable(a, inst.costs, inst.adjacency)
        assert ((partner >= 0).any(axis=1) == improvable).all()
        a = dcapt.improve_round(a, inst.costs, inst.adjacency, 0)


def test_dcapt_on_a_complete_graph_applies_the_greedy_matching_and_is_soon_swap_stable():
    # On a complete graph every robot sees every pair, so each round swaps along the whole greedy
    # matching; total cost falls every round until no pair gains, within a few rounds.
    inst, _ = generate(40, 12, density=1.0, seed=32)
    a = initial_assignment(inst.batch, inst.robots, inst.goals, np.random.default_rng(5))
    cost = total_cost(inst.costs, a)
    rounds_to_stable = np.full(inst.batch, -1)
    for r in range(12):
        partner = dcapt.partners(a, inst.costs, inst.adjacency)
        for b in range(inst.batch):
            np.testing.assert_array_equal(partner[b], greedy_swaps(inst.costs[b], a[b], inst.adjacency[b]))
        a = dcapt.improve_round(a, inst.costs, inst.adjacency, r)
        new_cost = total_cost(inst.costs, a)
        stable = dcapt.stable(a, inst.costs, inst.adjacency)
        moved = (partner >= 0).any(axis=1)
        assert (new_cost[moved] < cost[moved]).all()
        rounds_to_stable[(rounds_to_stable < 0) & stable] = r + 1
        cost = new_cost
    assert (rounds_to_stable > 0).all()  # every instance 2-swap-stable within 12 rounds
    assert rounds_to_stable.mean() < 6


@pytest.mark.parametrize("module", [dcapt, lh])
def test_cost_never_increases_and_goals_never_duplicate_while_the_graph_changes(module):
    # As in the motion simulation: one round per time step on a different graph each time.
    inst, _ = generate(15, 10, density=(0.1, 0.8), seed=29)
    rng = np.random.default_rng(2)
    a = initial_assignment(inst.batch, inst.robots, inst.goals, rng)
    cost = total_cost(inst.costs, a)
    start_cost = cost.copy()
    for r in range(40):
        links = np.triu(rng.uniform(size=inst.adjacency.shape) < 0.3, 1)
        adjacency = links | links.transpose(0, 2, 1) | np.eye(inst.robots, dtype=bool)
        given = a.copy()
        new = module.improve_round(a, inst.costs, adjacency, r)
        np.testing.assert_array_equal(a, given)  # the input is left alone
        assert_one_to_one(new)
        np.testing.assert_array_equal(np.sort(new, axis=1), np.sort(a, axis=1))  # goals are only traded
        new_cost = total_cost(inst.costs, new)
        assert (new_cost <= cost * (1 + 1e-12)).all()
        a, cost = new, new_cost
    assert (cost < start_cost).all()


def test_dcapt_converges_to_a_swap_stable_assignment():
    inst, _ = generate(20, 8, density=(0.3, 1.0), seed=31)
    ch = choose("dcapt", inst, 30)
    assert_one_to_one(ch.assignment)
    assert ch.converged.all()
    assert dcapt.stable(ch.assignment, inst.costs, inst.adjacency)[ch.converged].all()
    # No neighbouring pair of a converged instance gains by swapping, checked pair by pair.
    for b in np.flatnonzero(ch.converged):
        a = ch.assignment[b]
        for i, j in itertools.combinations(range(inst.robots), 2):
            if inst.adjacency[b, i, j]:
                c = inst.costs[b]
                assert c[i, a[j]] + c[j, a[i]] >= (c[i, a[i]] + c[j, a[j]]) * (1 - 1e-12)


def test_unassigned_robots_take_part_with_no_goal():
    # A robot holding no goal (-1) takes a neighbour's goal when it is cheaper for it.
    costs = np.array([[5, 9, 9], [1, 9, 9], [9, 9, 9]], dtype=float)[None]
    both = np.array([[1, 1, 0], [1, 1, 0], [0, 0, 1]], dtype=bool)[None]
    start = np.array([[0, -1, 2]])
    assert dcapt.improve_round(start, costs, both, 0).tolist() == [[-1, 0, 2]]
    assert lh.improve_round(start, costs, both, 0).tolist() == [[-1, 0, 2]]


def test_priorities_and_rounds_raise_no_overflow_warning():
    # splitmix64 wraps modulo 2**64 on purpose; that must stay silent, scalars included.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for r in (0, 1, 2**40, 2**63 + 5):
            p = robot_priority(r, 50)
            assert len(set(p.tolist())) == 50
        splitmix64(7)
        splitmix64(np.uint64(2**64 - 1))
        inst, _ = generate(4, 6, density=0.5, seed=33)
        a = initial_assignment(4, 6, 6, np.random.default_rng(0))
        lh.improve_round(a, inst.costs, inst.adjacency, 2**62)
        dcapt.improve_round(a, inst.costs, inst.adjacency, 2**62)
