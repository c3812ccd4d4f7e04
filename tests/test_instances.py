"""Problem instances: the generator, the file format, and clear errors on bad input."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from fleet.instances import InstanceError, Instances, generate, hops, hungarian, load


@pytest.mark.parametrize("target", [0.15, 0.2, 0.5, 0.9, 1.0])
@pytest.mark.parametrize("robots", [5, 10, 50])
def test_generator_reaches_the_requested_density(target, robots):
    inst, comm_range = generate(40, robots, density=target, seed=1)
    reached = inst.density()
    pairs = robots * (robots - 1) / 2
    # Exact up to one link (rounding the number of links), which is large for small teams.
    assert np.abs(reached - target).max() <= 1.0 / pairs + 1e-9
    # It is a radio graph: linked exactly when within the range.
    d = np.linalg.norm(inst.robot_pos[:, :, None] - inst.robot_pos[:, None], axis=-1)
    assert ((d <= comm_range[:, None, None]) == inst.adjacency).all()


def test_points_keep_their_distance_and_costs_are_squared_distances():
    inst, _ = generate(20, 15, seed=3)
    pts = np.concatenate([inst.robot_pos, inst.goal_pos], axis=1)
    d = np.linalg.norm(pts[:, :, None] - pts[:, None], axis=-1) + np.eye(30) * 99
    assert d.min() >= 1.0
    expected = ((inst.robot_pos[:, :, None] - inst.goal_pos[:, None]) ** 2).sum(-1)
    np.testing.assert_allclose(inst.costs, expected)


def test_uniform_family_and_seeded_determinism():
    a, _ = generate(5, 6, cost="uniform", seed=7)
    b, _ = generate(5, 6, cost="uniform", seed=7)
    np.testing.assert_array_equal(a.costs, b.costs)
    np.testing.assert_array_equal(a.adjacency, b.adjacency)
    assert 0 <= a.costs.min() and a.costs.max() <= 1


def test_file_round_trip(tmp_path):
    inst, _ = generate(3, 5, seed=0)
    inst.save(tmp_path / "x.npz")
    again = load(tmp_path / "x.npz")
    np.testing.assert_array_equal(again.costs, inst.costs)
    np.testing.assert_array_equal(again.adjacency, inst.adjacency)
    np.testing.assert_array_equal(again.robot_pos, inst.robot_pos)


def test_hungarian_is_optimal_on_a_hand_case():
    costs = np.array([[[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0]]])
    assert hungarian(costs).tolist() == [[1, 0, 2]]


def test_hops_on_a_path():
    adj = np.eye(4, dtype=bool)
    for i in range(3):
        adj[i, i + 1] = adj[i + 1, i] = True
    assert hops(adj[None])[0, 0].tolist() == [0, 1, 2, 3]
    two = np.eye(4, dtype=bool)[None]
    assert hops(two)[0, 0, 1] == 4  # unreachable: more than any path


def good():
    return np.ones((2, 3, 3)), np.ones((2, 3, 3), dtype=bool)


@pytest.mark.parametrize("mutate,match", [
    (lambda c, a: (np.where(np.arange(9).reshape(1, 3, 3) == 4, np.nan, c), a), "finite"),
    (lambda c, a: (np.where(np.arange(9).reshape(1, 3, 3) == 4, np.inf, c), a), "finite"),
    (lambda c, a: (c[:, :, :0], a), "at least 1 goal"),  # fewer goals than robots is fine (tests/test_fewer_goals.py)
    (lambda c, a: (c[:, :1, :], a[:, :1, :1]), "at least 2 robots"),
    (lambda c, a: (c, a[:, :2, :2]), "adjacency must be"),
    (lambda c, a: (c, np.triu(a)), "symmetric"),
    (lambda c, a: (c, a & ~np.eye(3, dtype=bool)), "diagonal"),
    (lambda c, a: (-c, a), "non-negative"),
    (lambda c, a: (c[0, 0], a), r"\[B, N, M\]"),
    (lambda c, a: (c[:0], a[:0]), "empty"),
])
def test_bad_instances_are_clear_errors(mutate, match):
    costs, adj = mutate(*good())
    with pytest.raises(InstanceError, match=match):
        Instances(costs, adj)


def test_bad_files_are_clear_errors(tmp_path):
    with pytest.raises(InstanceError, match="no such"):
        load(tmp_path / "missing.npz")
    (tmp_path / "empty.npz").write_bytes(b"")
    with pytest.raises(InstanceError, match="empty"):
        load(tmp_path / "empty.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip at all")
    with pytest.raises(InstanceError, match="not an .npz instance file") as e:
        load(tmp_path / "junk.npz")
    assert "pickle" not in str(e.value)  # never numpy's hint to load it unsafely
    (tmp_path / "broken.npz").write_bytes(b"PK\x03\x04 and then garbage")
    with pytest.raises(InstanceError, match="not a readable"):
        load(tmp_path / "broken.npz")
    np.savez(tmp_path / "nocosts.npz", adjacency=np.ones((1, 2, 2), dtype=bool))
    with pytest.raises(InstanceError, match="missing"):
        load(tmp_path / "nocosts.npz")


def test_cli_reports_bad_input_without_a_traceback(tmp_path):
    costs = np.ones((1, 3, 3))
    costs[0, 1, 1] = np.nan
    np.savez(tmp_path / "nan.npz", costs=costs, adjacency=np.ones((1, 3, 3), dtype=bool))
    run = subprocess.run([sys.executable, "-m", "fleet.cli", "assign", "--method", "hungarian", "--in",
                          str(tmp_path / "nan.npz"), "--out", str(tmp_path / "o.npz")],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    assert "finite" in run.stderr and "Traceback" not in run.stderr
    assert not (tmp_path / "o.npz").exists()
