"""Every assignment method, through the one interface and through `fleet assign`."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from fleet.instances import Instances, generate, hops, hungarian
from fleet.methods import get_method, method_names
from fleet.metrics import gap_percent
from fleet.model import DGNNGA, to_model_file
from fleet.modelconfig import VARIANTS, ModelConfig

# LH and D-CAPT start from a random one-to-one assignment, which the paper assumes is given to the
# whole team: their choice depends on it, so locality is checked for them with that start fixed
# (in tests/test_baselines.py).
GLOBAL_START = {"lh", "dcapt"}


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("model") / "tiny.npz"
    cfg = ModelConfig(**{**VARIANTS["fleet"].to_dict(), "features": 16, "rounds": 2})
    to_model_file(DGNNGA(cfg)).save(path)
    return path


def method(name, small_model):
    return get_method(name, checkpoint=small_model) if name == "dgnn" else get_method(name)


ROUNDS = 2


@pytest.mark.parametrize("name", method_names())
def test_output_is_a_valid_assignment(name, small_model):
    inst, _ = generate(6, 8, density=(0.2, 1.0), seed=11)
    res = method(name, small_model).assign(inst, ROUNDS, seed=3)
    a = res.assignment
    assert a.shape == (6, 8) and np.issubdtype(a.dtype, np.integer)
    assert ((a >= -1) & (a < 8)).all()
    assert res.choice.rounds_used.shape == (6,) and (res.choice.rounds_used <= max(ROUNDS, 0)).all()
    assert res.conflicts.shape == (6,)
    # Conflicts reported are real: robots sharing a goal.
    for b in range(6):
        taken = a[b][a[b] >= 0]
        dup = len(taken) - len(set(taken.tolist()))
        assert (dup == 0) == (res.conflicts[b] == 0)


@pytest.mark.parametrize("name", method_names())
def test_same_seed_same_result(name, small_model):
    inst, _ = generate(4, 7, density=0.5, seed=12)
    m = method(name, small_model)
    a = m.assign(inst, ROUNDS, seed=5).assignment
    b = m.assign(inst, ROUNDS, seed=5).assignment
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", [n for n in method_names() if n not in GLOBAL_START | {"hungarian"}])
def test_choice_does_not_depend_on_robots_beyond_L_hops(name, small_model):
    # A path graph: robot 0 cannot know anything of robots 3 hops or more away after 2 rounds (6 or
    # more for dgnn, whose matching decode is DEFAULT_DECODE_HOPS exchanges more).
    from fleet.methods.dgnn_robot import DEFAULT_DECODE_HOPS

    n = 9
    reach = ROUNDS + (DEFAULT_DECODE_HOPS if name == "dgnn" else 0)
    adj = np.eye(n, dtype=bool)
    for i in range(n - 1):
        adj[i, i + 1] = adj[i + 1, i] = True
    rng = np.random.default_rng(4)
    costs = rng.uniform(1, 10, size=(5, n, n))
    far = costs.copy()
    far[:, reach + 1:] = rng.uniform(1, 10, size=(5, n - reach - 1, n))
    assert (hops(adj[None])[0, 0, reach + 1:] > reach).all()
    m = method(name, small_model)
    base = m.assign(Instances(costs, np.repeat(adj[None], 5, 0)), ROUNDS, seed=1, resolve_conflicts=False)
    moved = m.assign(Instances(far, np.repeat(adj[None], 5, 0)), ROUNDS, seed=1, resolve_conflicts=False)
    np.testing.assert_array_equal(base.assignment[:, 0], moved.assignment[:, 0])


def test_hungarian_is_optimal_and_conflict_free():
    inst, _ = generate(20, 10, seed=2)
    res = get_method("hungarian").assign(inst, 0)
    assert res.conflict_free.all()
    from scipy.optimize import linear_sum_assignment

    for b in range(20):
        r, c = linear_sum_assignment(inst.costs[b])
        assert inst.costs[b, np.arange(10), res.assignment[b]].sum() == pytest.approx(inst.costs[b, r, c].sum())


def test_fleet_assign_cli_writes_the_contract(tmp_path, small_model):
    inst, _ = generate(5, 6, seed=1)
    inst.save(tmp_path / "x.npz")
    run = subprocess.run([sys.executable, "-m", "fleet.cli", "assign", "--method", "dgnn", "--rounds", "2",
                          "--in", str(tmp_path / "x.npz"), "--out", str(tmp_path / "y.npz"), "--checkpoint",
                          str(small_model), "--json"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    with np.load(tmp_path / "y.npz") as out:
        assert out["assignment"].shape == (5, 6) and out["assignment"].dtype == np.int64
        scores = out["scores"]
        assert scores.shape == (5, 6, 6) and scores.dtype == np.float32
        assert ((scores >= 0) & (scores <= 1)).all()
    # A model for another number of rounds is a clear error.
    run = subprocess.run([sys.executable, "-m", "fleet.cli", "assign", "--method", "dgnn", "--rounds", "3",
                          "--in", str(tmp_path / "x.npz"), "--out", str(tmp_path / "z.npz"), "--checkpoint",
                          str(small_model)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and "L = 2" in run.stderr and "Traceback" not in run.stderr


# ---------------------------------------------------------------- DGNN-GA's matching decode


def test_the_matching_decode_gives_a_contested_goal_to_the_robot_that_loses_most_without_it():
    from fleet.match_decode import MatchDecode, neighbourhood_match

    goals = [np.array([0, 1]), np.array([0, 2])]
    # Both score goal 0 highest; robot 7 has a good second choice (goal 1), robot 3 has none.
    logits = [np.array([5.0, 4.0], np.float32), np.array([5.0, -3.0], np.float32)]
    assert neighbourhood_match([7, 3], goals, logits) == {7: 1, 3: 0}
    assert neighbourhood_match([3, 7], goals[::-1], logits[::-1]) == {7: 1, 3: 0}  # order given does not matter
    robot7 = MatchDecode(7, goals[0], logits[0])
    assert robot7.decision() == 0  # heard nobody: its own best
    empty = (np.zeros(0, np.int64), np.zeros((0, 2), np.int64), np.zeros((0, 2), np.float32))
    robot7.receive([(3, goals[1], logits[1], *empty)])
    assert robot7.decision() == 1
    # More robots than kept goals: the one left over takes its own best, as with argmax.
    robot1 = MatchDecode(1, np.array([4]), np.array([1.0], np.float32))
    robot1.receive([(0, np.array([4]), np.array([2.0], np.float32), *empty)])
    assert robot1.decision() == 4


def chain_decoders(room=None):
    """Robots 0 - 1 - 2 in a line: 0 and 2 both want goal 5 most; 2 has no other good goal."""
    from fleet.match_decode import MatchDecode

    rows = {0: ([5, 6], [3.0, 2.5]), 1: ([7, 8], [4.0, 0.0]), 2: ([5, 9], [3.0, -4.0])}
    robots = {i: MatchDecode(i, np.array(g), np.array(lg, np.float32), room) for i, (g, lg) in rows.items()}
    links = {0: [1], 1: [0, 2], 2: [1]}
    return robots, links


def decode_exchange(robots, links):
    sent = {i: (i, *r.own, *r.relay()) for i, r in robots.items()}
    for i, r in robots.items():
        r.receive([sent[k] for k in links[i]])


def test_two_decode_hops_let_robots_two_hops_apart_settle_a_contested_goal():
    robots, links = chain_decoders()
    decode_exchange(robots, links)
    # One hop: 0 and 2 do not hear each other and both take goal 5.
    assert robots[0].decision() == 5 and robots[2].decision() == 5
    decode_exchange(robots, links)  # robot 1 relays the rows it heard
    assert sorted(robots[0].rows) == [0, 1, 2] and sorted(robots[2].rows) == [0, 1, 2]
    assert robots[0].decision() == 6 and robots[2].decision() == 5 and robots[1].decision() == 7


def test_decode_relays_are_cut_to_the_byte_budget_best_entries_and_most_related_rows_first():
    from fleet.match_decode import MIN_RELAY_ENTRIES, MatchDecode, relay_plan, row_bytes

    assert relay_plan(10, None, 8) == (10, 8)
    assert relay_plan(10, 10 * row_bytes(8), 8) == (10, 8)
    assert relay_plan(10, 10 * row_bytes(3) + 5, 8) == (10, 3)
    rows, entries = relay_plan(100, 1000, 8)
    assert entries == MIN_RELAY_ENTRIES and rows == 1000 // row_bytes(MIN_RELAY_ENTRIES)
    me = MatchDecode(0, np.array([1, 2, 3]), np.array([0.0, 1.0, 2.0], np.float32), room=2 * row_bytes(2))
    empty = (np.zeros(0, np.int64), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.float32))
    heard = [(k, np.array(g), np.array([3.0, 2.0, 1.0], np.float32), *empty)
             for k, g in [(4, [7, 8, 9]), (5, [1, 2, 9]), (6, [3, 8, 9])]]
    me.receive(heard)
    ids, goals, logits = me.relay()
    # Room for two rows of two entries: robot 5 (two goals in common with robot 0), then 6 (one).
    assert ids.tolist() == [5, 6] and goals.tolist() == [[1, 2], [3, 8]]
    np.testing.assert_array_equal(logits, [[3.0, 2.0], [3.0, 2.0]])


def test_decode_messages_fit_the_budget_and_more_hops_lower_e_percent():
    from fleet.methods._common import message_bytes
    from fleet.methods.dgnn_robot import DEFAULT_DECODE_HOPS, DGNNRobot
    from fleet.methods.per_robot import contexts
    from fleet.robot import Weights

    inst, _ = generate(40, 20, density=(0.3, 0.7), seed=77)
    hops = DEFAULT_DECODE_HOPS
    one, two = get_method("dgnn", decode_hops=1), get_method("dgnn")
    argmax = get_method("dgnn", decode="argmax")
    a1, a2 = one.assign(inst, 5, resolve_conflicts=False), two.assign(inst, 5, resolve_conflicts=False)
    b = argmax.assign(inst, 5, resolve_conflicts=False)
    assert (a1.method_exchanges == 6).all() and (a2.method_exchanges == 5 + hops).all()
    assert (b.method_exchanges == 5).all()
    np.testing.assert_array_equal(a2.choice.scores, b.choice.scores)  # the same model rounds

    def neighbour_conflicts(choice):
        same = (choice[:, :, None] == choice[:, None, :]) & inst.adjacency & ~np.eye(inst.robots, dtype=bool)
        return int(same.sum())

    # The reason for the decode: two neighbours that score one goal highest no longer both take it.
    assert neighbour_conflicts(a1.assignment) < 0.5 * neighbour_conflicts(b.assignment)
    # And seeing further, fewer disagree: E % after the resolution drops.
    optimal = hungarian(inst.costs)
    e1, e2 = (gap_percent(inst.costs, m.assign(inst, 5).assignment, optimal).mean() for m in (one, two))
    assert e2 < 0.8 * e1, (e1, e2)
    # Every message of a run on a dense 50-robot team (relays cut) stays in 1,400 B.
    big, _ = generate(1, 50, density=0.8, seed=3)
    ctxs = contexts(big.adjacency[0], big.goals, 5, None, 1400)
    robots = [DGNNRobot(c, big.costs[0, i], Weights.load()) for i, c in enumerate(ctxs)]
    sizes = {}
    while not robots[0].done():
        sent = [r.outgoing() for r in robots]
        sizes[robots[0].exchange] = [message_bytes(m) for m in sent]
        for r, c in zip(robots, ctxs, strict=True):
            r.step({k: sent[k] for k in c.neighbours})
    assert sorted(sizes) == list(range(5 + hops)) and max(max(v) for v in sizes.values()) <= 1400
    assert max(sizes[5]) <= 400 and min(sizes[6]) > 1000  # own row only, then the relays fill the frame


def test_fleet_assign_decode_argmax_is_the_papers_decision(tmp_path):
    inst, _ = generate(6, 10, density=0.5, seed=5)
    inst.save(tmp_path / "x.npz")
    expected = get_method("dgnn", decode="argmax").assign(inst, 5)
    run = subprocess.run([sys.executable, "-m", "fleet.cli", "assign", "--method", "dgnn", "--decode", "argmax",
                          "--refine", "0", "--in", str(tmp_path / "x.npz"), "--out", str(tmp_path / "y.npz")],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    with np.load(tmp_path / "y.npz") as out:
        np.testing.assert_array_equal(out["assignment"], expected.assignment)
        np.testing.assert_array_equal(out["exchanges"], expected.exchanges)
    bad = subprocess.run([sys.executable, "-m", "fleet.cli", "assign", "--method", "dhba", "--decode", "argmax",
                          "--in", str(tmp_path / "x.npz"), "--out", str(tmp_path / "z.npz")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "Traceback" not in bad.stderr
    assert "--decode and --decode-hops are options of dgnn" in bad.stderr
    hops = subprocess.run([sys.executable, "-m", "fleet.cli", "assign", "--method", "dgnn", "--decode-hops", "0",
                           "--in", str(tmp_path / "x.npz"), "--out", str(tmp_path / "z.npz")],
                          capture_output=True, text=True, timeout=120)
    assert hops.returncode == 2 and hops.stderr == "error: --decode-hops must be from 1 to 8, got 0\n"


def test_the_fleet_config_chooses_dgnns_decode_for_the_agents():
    from agent import config as fleet_config
    from agent.daemon import plan_from_config

    base = {"fleet": "f", "robots": ["r0", "r1"], "method": "dgnn"}
    assert plan_from_config(fleet_config.from_dict(base)).options["decode"] == "match"
    assert plan_from_config(fleet_config.from_dict({**base, "decode": "argmax"})).options["decode"] == "argmax"
    with pytest.raises(fleet_config.ConfigError, match="decode must be one of match, argmax"):
        fleet_config.from_dict({**base, "decode": "best"})
    from fleet.methods.dgnn_robot import DEFAULT_DECODE_HOPS

    assert plan_from_config(fleet_config.from_dict(base)).options["decode_hops"] == DEFAULT_DECODE_HOPS
    assert plan_from_config(fleet_config.from_dict({**base, "decode_hops": 2})).options["decode_hops"] == 2
    for bad in (0, 9, "two", True, 1.5):
        with pytest.raises(fleet_config.ConfigError, match="decode_hops must be a whole number from 1 to 8"):
            fleet_config.from_dict({**base, "decode_hops": bad})
    from fleet.errors import FleetError

    with pytest.raises(FleetError, match="msg_bytes: dgnn's round message is 1386 B"):
        plan_from_config(fleet_config.from_dict({**base, "msg_bytes": 1200}))


def test_a_decode_message_with_bad_relays_is_refused_not_used():
    from fleet.methods.dgnn_robot import DGNNRobot
    from fleet.methods.per_robot import MessageError, contexts
    from fleet.robot import Weights

    inst, _ = generate(1, 12, density=1.0, seed=4)
    ctxs = contexts(inst.adjacency[0], inst.goals, 5)
    robots = [DGNNRobot(c, inst.costs[0, i], Weights.load()) for i, c in enumerate(ctxs)]
    for _ in range(6):  # the model's rounds and the first decode exchange
        sent = [r.outgoing() for r in robots]
        for r, c in zip(robots, ctxs, strict=True):
            r.step({k: sent[k] for k in c.neighbours})
    good = robots[1].outgoing()
    assert good["relay"].shape == (11, 9) and good["relay_score"].shape == (11, 8)  # the 11 rows it heard, whole
    robots[0].check(good)
    relay, score = good["relay"], good["relay_score"]
    bad_id, twice, nan = relay.copy(), relay.copy(), score.copy()
    bad_id[0, 0] = 12
    twice[0, 2] = twice[0, 1]
    nan[0, 0] = np.nan
    for broken in ({"relay": bad_id}, {"relay": twice}, {"relay_score": nan}, {"relay_score": score[:, :3]},
                   {"relay": relay[:, :1], "relay_score": score[:, :0]}):
        with pytest.raises(MessageError):
            robots[0].check({**good, **broken})
    fresh = DGNNRobot(ctxs[0], inst.costs[0, 0], Weights.load())
    with pytest.raises(MessageError, match="embedding"):
        fresh.check({**fresh.outgoing(), "relay": relay, "relay_score": score})  # relays in a model round
