"""Problem instances: robots, goals, their costs and the communication graph.

An instance batch is what the brief's `.npz` contract describes: `costs [B, N, M]`,
`adjacency [B, N, N]` (symmetric, diagonal true) and optionally `robot_pos [B, N, d]`,
`goal_pos [B, M, d]`. Everything entering the project goes through `validate`, so a bad file
is a clear `InstanceError`, never a traceback deep in the model.
"""

from __future__ import annotations

import dataclasses
import zipfile
from pathlib import Path

import numpy as np

from fleet.errors import FleetError


class InstanceError(FleetError, ValueError):
    """An instance (file or arrays) that the project cannot use, with the reason."""


COST_FAMILIES = ("sqdist", "uniform")

# Area of arena per point (robot or goal), m^2. With the 1 m separation this leaves about 80 %
# of the arena free, so rejection sampling converges in a few passes at any N.
AREA_PER_POINT = 4.0


@dataclasses.dataclass
class Instances:
    costs: np.ndarray  # float [B, N, M]
    adjacency: np.ndarray  # bool [B, N, N]
    robot_pos: np.ndarray | None = None  # float [B, N, d]
    goal_pos: np.ndarray | None = None  # float [B, M, d]
    cost_family: str | None = None  # how the costs were made (COST_FAMILIES), when known
    # Hold columns at the end of costs (never in a file): fleet.methods pads M < N goals with N - M
    # of them for the methods to see (fleet.methods.per_robot.pad_holds).
    holds: int = 0

    def __post_init__(self) -> None:
        validate(self)

    @property
    def batch(self) -> int:
        return self.costs.shape[0]

    @property
    def robots(self) -> int:
        return self.costs.shape[1]

    @property
    def goals(self) -> int:
        return self.costs.shape[2]

    def density(self) -> np.ndarray:
        """D_com of eq. (2) per instance."""
        n = self.robots
        return (self.adjacency.sum(axis=(1, 2)) - n) / (n * n - n)

    def subset(self, index) -> Instances:
        def pick(a):
            return None if a is None else a[index]

        return Instances(pick(self.costs), pick(self.adjacency), pick(self.robot_pos), pick(self.goal_pos),
                         self.cost_family, self.holds)

    def save(self, path: str | Path, **extra: np.ndarray) -> None:
        arrays = {"costs": self.costs, "adjacency": self.adjacency}
        if self.robot_pos is not None:
            arrays["robot_pos"] = self.robot_pos
        if self.goal_pos is not None:
            arrays["goal_pos"] = self.goal_pos
        if self.cost_family is not None:
            arrays["cost_family"] = np.array(self.cost_family)
        arrays.update(extra)
        np.savez_compressed(Path(path), **arrays)


def validate(inst: Instances) -> None:
    """Coerce dtypes in place and raise InstanceError on anything the methods cannot use."""
    costs = np.asarray(inst.costs)
    if costs.ndim == 2:
        costs = costs[None]
    if costs.ndim != 3:
        raise InstanceError(f"costs must be [B, N, M], got shape {costs.shape}")
    b, n, m = costs.shape
    if b < 1:
        raise InstanceError("the instance batch is empty (B = 0)")
    if n < 2:
        raise InstanceError(f"need at least 2 robots, got N = {n}")
    if m < 1:
        raise InstanceError("need at least 1 goal, got M = 0 (with M < N goals the robots left over hold)")
    if not np.issubdtype(costs.dtype, np.number) or np.iscomplexobj(costs):
        raise InstanceError(f"costs must be real numbers, got dtype {costs.dtype}")
    costs = costs.astype(np.float64, copy=False)
    bad = ~np.isfinite(costs)
    if bad.any():
        where = tuple(int(v) for v in np.argwhere(bad)[0])
        raise InstanceError(f"costs must be finite: {bad.sum()} entries are NaN or inf (first at {where})")
    if (costs < 0).any():
        raise InstanceError("costs must be non-negative")
    adj = np.asarray(inst.adjacency)
    if adj.ndim == 2:
        adj = adj[None]
    if adj.shape != (b, n, n):
        raise InstanceError(f"adjacency must be [B, N, N] = {(b, n, n)}, got {adj.shape}")
    if adj.dtype != bool:
        if not np.isin(adj, (0, 1)).all():
            raise InstanceError("adjacency must be boolean (0/1)")
        adj = adj.astype(bool)
    if not (adj == adj.transpose(0, 2, 1)).all():
        raise InstanceError("adjacency must be symmetric (radio links go both ways)")
    if not adj[:, np.arange(n), np.arange(n)].all():
        raise InstanceError("adjacency must have a true diagonal (every robot hears itself)")
    for name, count in (("robot_pos", n), ("goal_pos", m)):
        pos = getattr(inst, name)
        if pos is None:
            continue
        pos = np.asarray(pos, dtype=np.float64)
        if pos.ndim == 2:
            pos = pos[None]
        if pos.ndim != 3 or pos.shape[:2] != (b, count) or pos.shape[2] not in (2, 3):
            raise InstanceError(f"{name} must be [B, {count}, 2 or 3] for B = {b}, got {pos.shape}")
        if not np.isfinite(pos).all():
            raise InstanceError(f"{name} must be finite")
        setattr(inst, name, pos)
    if not 0 <= inst.holds < m:
        raise InstanceError(f"holds must count hold columns among the M = {m}, got {inst.holds}")
    if inst.cost_family is not None and not isinstance(inst.cost_family, str):
        raise InstanceError(f"cost_family must be a string such as 'sqdist' or 'uniform', got {inst.cost_family!r}")
    inst.costs = costs
    inst.adjacency = adj


def load(path: str | Path) -> Instances:
    path = Path(path)
    if not path.exists():
        raise InstanceError(f"no such instance file: {path}")
    if path.stat().st_size == 0:
        raise InstanceError(f"instance file is empty: {path}")
    with open(path, "rb") as fh:
        head = fh.read(4)
    if head != b"PK\x03\x04":  # not a zip archive: numpy would suggest unpickling it, never do that
        raise InstanceError(f"{path} is not an .npz instance file (not a zip archive of arrays; "
                            "`fleet generate` writes one)")
    try:
        with np.load(path, allow_pickle=False) as data:
            files = set(data.files)
            missing = {"costs", "adjacency"} - files
            if missing:
                raise InstanceError(f"{path}: missing array(s) {sorted(missing)}; found {sorted(files)}")
            arrays = {k: data[k] for k in ("costs", "adjacency", "robot_pos", "goal_pos") if k in files}
            if "cost_family" in files:
                family = data["cost_family"]
                if family.ndim != 0 or family.dtype.kind not in "US":
                    raise InstanceError(f"{path}: cost_family must be a string such as 'sqdist' or 'uniform'")
                arrays["cost_family"] = str(family)
    except InstanceError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise InstanceError(f"{path} is not a readable .npz instance file ({exc})") from None
    return Instances(**arrays)


def hungarian(costs: np.ndarray) -> np.ndarray:
    """Optimal assignment per instance: goal index per robot, int [B, N]; with M < N goals the
    rectangular optimum (which M robots serve, at least total cost), -1 for the robots that hold."""
    from fleet.lsap import linear_sum_assignment  # scipy's, without scipy.optimize's package init

    costs = np.asarray(costs)
    out = np.full(costs.shape[:2], -1, dtype=np.int64)
    for b in range(costs.shape[0]):
        rows, cols = linear_sum_assignment(costs[b])
        out[b, rows] = cols
    return out


def one_hot(assignment: np.ndarray, goals: int) -> np.ndarray:
    """[B, N] goal indices (-1 none) -> bool [B, N, M] assignment matrix."""
    out = np.zeros(assignment.shape + (goals,), dtype=bool)
    b, i = np.nonzero(assignment >= 0)
    out[b, i, assignment[b, i]] = True
    return out


def sample_points(rng: np.random.Generator, batch: int, count: int, side: float, dim: int,
                  min_sep: float) -> np.ndarray:
    """Uniform points in [0, side]^dim with at least `min_sep` between any two (resampling)."""
    pts = rng.uniform(0.0, side, size=(batch, count, dim))
    for _ in range(10_000):
        d = np.linalg.norm(pts[:, :, None] - pts[:, None, :], axis=-1)
        # A point is redrawn when it is too close to an earlier one: earlier points stay put,
        # so each pass fixes at least the first offender and the loop terminates.
        close = np.triu(d < min_sep, k=1)
        bad = close.any(axis=1)
        if not bad.any():
            return pts
        pts[bad] = rng.uniform(0.0, side, size=(int(bad.sum()), dim))
    raise InstanceError(f"could not place {count} points {min_sep} m apart in a {side:.1f} m arena")


def disk_graph(pos: np.ndarray, comm_range: np.ndarray) -> np.ndarray:
    """Robots within communication range of each other hear each other (diagonal true)."""
    d = np.linalg.norm(pos[:, :, None] - pos[:, None, :], axis=-1)
    return d <= comm_range[:, None, None]


def range_for_density(pos: np.ndarray, density: np.ndarray) -> np.ndarray:
    """The communication range whose disk graph has (as nearly as possible) the given D_com."""
    b, n, _ = pos.shape
    d = np.linalg.norm(pos[:, :, None] - pos[:, None, :], axis=-1)
    iu = np.triu_indices(n, k=1)
    pair = np.sort(d[:, iu[0], iu[1]], axis=1)  # [B, P]
    links = np.clip(np.round(density * pair.shape[1]).astype(int), 0, pair.shape[1])
    lo = np.where(links > 0, pair[np.arange(b), np.maximum(links - 1, 0)], 0.0)
    hi = np.where(links < pair.shape[1], pair[np.arange(b), np.minimum(links, pair.shape[1] - 1)], np.inf)
    # Midway between the last link kept and the first one dropped.
    return np.where(np.isfinite(hi), (lo + hi) / 2, lo + 1.0)


def generate(batch: int, robots: int, goals: int | None = None, cost: str = "sqdist",
             density: float | tuple[float, float] = (0.2, 1.0), seed: int | None = None,
             dim: int = 2, min_sep: float = 1.0) -> tuple[Instances, np.ndarray]:
    """The paper's instances: robots and goals >= min_sep apart, a radio (disk) graph whose range
    is chosen per instance to reach a density drawn uniformly from `density`.

    Returns the instances and the communication range used for each.
    """
    goals, lo, hi = _check_generator(robots, goals, cost, density)
    rng = np.random.default_rng(seed)
    side = float(np.sqrt(AREA_PER_POINT * (robots + goals)))
    pts = sample_points(rng, batch, robots + goals, side, dim, min_sep)
    return _instances_from_points(rng, pts, robots, lo, hi, cost)


def _check_generator(robots: int, goals: int | None, cost: str, density) -> tuple[int, float, float]:
    """A generator's arguments checked: (goals, lowest and highest density)."""
    goals = robots if goals is None else goals
    if robots < 2:
        raise InstanceError(f"need at least 2 robots, got {robots}")
    if goals < 1:
        raise InstanceError(f"need at least 1 goal, got {goals} (with fewer goals than robots the others hold)")
    if cost not in COST_FAMILIES:
        raise InstanceError(f"unknown cost family {cost!r}; choose one of {COST_FAMILIES}")
    lo, hi = (density, density) if np.isscalar(density) else density
    if not (0.0 <= lo <= hi <= 1.0):
        raise InstanceError(f"density must lie in [0, 1], got {density}")
    return goals, lo, hi


def _instances_from_points(rng: np.random.Generator, pts: np.ndarray, robots: int, lo: float, hi: float,
                           cost: str) -> tuple[Instances, np.ndarray]:
    """Robots are the first `robots` points, goals the rest; a disk graph at a density drawn from
    [lo, hi] per instance; the costs of the family."""
    batch = pts.shape[0]
    robot_pos, goal_pos = pts[:, :robots], pts[:, robots:]
    comm_range = range_for_density(robot_pos, rng.uniform(lo, hi, size=batch))
    adjacency = disk_graph(robot_pos, comm_range)
    if cost == "sqdist":
        costs = ((robot_pos[:, :, None] - goal_pos[:, None, :]) ** 2).sum(-1)
    else:
        costs = rng.uniform(0.0, 1.0, size=(batch, robots, pts.shape[1] - robots))
    return Instances(costs, adjacency, robot_pos, goal_pos, cost), comm_range


def hops(adjacency: np.ndarray) -> np.ndarray:
    """Hop distance between robots, int [B, N, N]; unreachable pairs get N (more than any path)."""
    b, n, _ = adjacency.shape
    dist = np.where(adjacency, 1, n).astype(np.int64)
    dist[:, np.arange(n), np.arange(n)] = 0
    reach = adjacency.copy()
    frontier = adjacency.astype(np.int64)
    for h in range(2, n):
        frontier = (frontier @ adjacency.astype(np.int64) > 0)
        new = frontier & ~reach
        if not new.any():
            break
        dist[new] = h
        reach |= new
        frontier = frontier.astype(np.int64)
    return dist


def generate_varied(batch: int, robots: int, goals: int | None = None, cost: str = "sqdist",
                    density: float | tuple[float, float] = (0.2, 1.0), seed: int | None = None,
                    clustered: float = 0.5, clusters: int = 3, min_sep: float = 1.0) -> tuple[Instances, np.ndarray]:
    """A second generator, unlike the paper's: the arena grows as 2 sqrt(N) + 4 m (not with the
    point count at a fixed density of points), and a share `clustered` of the goals lies in a few
    Gaussian clusters (sigma a tenth of the arena) instead of uniformly. Models are evaluated on it
    without ever being trained on it. Same contract as `generate`.
    """
    goals, lo, hi = _check_generator(robots, goals, cost, density)
    if not 0.0 <= clustered <= 1.0:
        raise InstanceError(f"clustered must lie in [0, 1], got {clustered}")
    rng = np.random.default_rng(seed)
    if batch > 64:  # bounded memory: the separation check holds [B, N + M, N + M] distances
        parts = [generate_varied(min(64, batch - s), robots, goals, cost, density, int(rng.integers(2**63)),
                                 clustered, clusters, min_sep) for s in range(0, batch, 64)]
        return (Instances(*(np.concatenate([getattr(p[0], f) for p in parts])
                            for f in ("costs", "adjacency", "robot_pos", "goal_pos")), cost),
                np.concatenate([p[1] for p in parts]))
    side = 2.0 * float(np.sqrt(robots)) + 4.0
    pts = rng.uniform(0.0, side, size=(batch, robots + goals, 2))
    centres = rng.uniform(0.15 * side, 0.85 * side, size=(batch, clusters, 2))
    in_cluster = np.zeros((batch, robots + goals), dtype=bool)
    in_cluster[:, robots + goals - int(round(clustered * goals)):] = True

    def draw(mask: np.ndarray) -> None:
        bi, pi = np.nonzero(mask)
        uniform = rng.uniform(0.0, side, size=(bi.size, 2))
        centre = centres[bi, rng.integers(0, clusters, size=bi.size)]
        near = np.clip(centre + rng.normal(0.0, side / 10, size=(bi.size, 2)), 0.0, side)
        pts[bi, pi] = np.where(in_cluster[bi, pi][:, None], near, uniform)

    draw(in_cluster)
    for _ in range(10_000):
        d = np.linalg.norm(pts[:, :, None] - pts[:, None, :], axis=-1)
        bad = np.triu(d < min_sep, k=1).any(axis=1)
        if not bad.any():
            break
        draw(bad)
    else:
        raise InstanceError(f"could not place {robots + goals} points {min_sep} m apart in a {side:.1f} m arena")
    return _instances_from_points(rng, pts, robots, lo, hi, cost)
