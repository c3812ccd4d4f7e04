"""The Monte Carlo motion simulation of the paper's section V-E (Table II, Fig. 6).

Robots drive at a constant speed straight towards their current goal. Every time step the
communication graph is the disk graph of the *current* positions with the run's range, and the
costs a robot sees are squared distances from where it is now:

- LH and D-CAPT start from a random one-to-one assignment and run one communication round per
  time step while moving (`improve_round` of their modules).
- Every other method (CBAA, DHBA, DGNN-GA, random, Hungarian) uses its L rounds on the initial
  instance, then the robots move. Conflicts that survived those rounds (robots that could not
  hear each other) are met on the way: each time step, robots in range that claim the same goal
  run one round of the shared greedy resolution (`fleet.resolve.resolve_step`), with a `lost`
  memory per robot kept for the whole run.

What is scored is what the robots do: for each robot, (path driven + distance left to its goal at
T)^2, summed, against the Hungarian optimum of the initial squared distances (E % of eq. 16).
With fewer goals than robots the N - M left over hold where they are: they claim hold columns
(fleet.methods.per_robot.pad_holds) in every resolution round, as the methods do, and the optimum
is the rectangular one.
Conflicts still unmet at T are settled as if the robots met (the same greedy rule, everyone in
range), so a goal is never counted twice.

Everything is vectorized over the Monte Carlo runs: a step is numpy work on [B, N, ...] arrays.
Conflicts are found by sorting claims (O(N log N) per run), and the graph and costs are only
built around the robots that have something to decide, so a step is near-linear in N at a fixed
graph degree, unless a method needs the whole graph every step (LH, D-CAPT: O(N^2) for the graph,
plus what their round costs).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import importlib
import multiprocessing
import os
import time
import zlib
from collections.abc import Callable, Iterable

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from fleet.errors import FleetError
from fleet.instances import Instances, disk_graph, generate, hungarian
from fleet.methods._common import DEFAULT_MSG_BYTES
from fleet.methods.per_robot import pad_holds, padded_goals, unpad
from fleet.metrics import complete_on_the_way
from fleet.resolve import count_conflicts, resolve_step

# Methods that improve a one-to-one assignment one round per time step while the robots move.
MOVING_METHODS = {"lh": "fleet.methods.lh", "dcapt": "fleet.methods.dcapt"}
INITIAL_ASSIGNMENT = "fleet.methods._common"
# The paper's order, then the two reference points.
ALL_METHODS = ("dgnn", "cbaa", "dhba", "lh", "dcapt", "random", "hungarian")
LABELS = {"dgnn": "DGNN-GA", "cbaa": "CBAA", "dhba": "DHBA", "lh": "LH", "dcapt": "D-CAPT",
          "random": "random", "hungarian": "Hungarian"}

DEFAULT_ROBOTS = (5, 10, 15, 20)
DEFAULT_ROUNDS = (1, 3, 5)
DEFAULT_DENSITIES = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
QUICK_ROBOTS = (5, 10)
QUICK_ROUNDS = (1, 3)
QUICK_DENSITIES = (0.2, 0.6, 1.0)
QUICK_RUNS = 6

# Section V-E of the paper. The text extraction of Table II lost one of the five columns: each
# row has four numbers for DGNN-GA, CBAA, DHBA, LH, D-CAPT. The first two columns are DGNN-GA and
# CBAA (the lead's reading of the paper); the other two belong to two of DHBA / LH / D-CAPT, in
# an order the extraction does not tell.
PAPER_TABLE2 = {
    "dgnn": {5: (0, 123), 10: (0, 298), 15: (0, 535), 20: (18, 489)},
    "cbaa": {5: (77, 144), 10: (130, 385), 15: (176, 751), 20: (194, 709)},
}
PAPER_TABLE2_UNATTRIBUTED = {
    "column 3": {5: (0, 160), 10: (0, 365), 15: (0, 750), 20: (0, 708)},
    "column 4": {5: (4, 72), 10: (5, 281), 15: (5, 503), 20: (4, 146)},
}
PAPER_RANDOM_HIGH = (100, 230)  # mean E %, high connectivity, N = 5 -> 20
PAPER_RANDOM_LOW = (320, 2080)  # mean E %, low connectivity, N = 5 -> 20

ImproveRound = Callable[[np.ndarray, np.ndarray, np.ndarray, int], np.ndarray]


@dataclasses.dataclass(frozen=True)
class Motion:
    duration: float = 10.0  # T, s
    dt: float = 0.1  # s
    speed: float = 2.0  # m/s

    def __post_init__(self) -> None:
        for name in ("duration", "dt", "speed"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise FleetError(f"{name} must be a positive number, got {value}")
        if self.dt > self.duration:
            raise FleetError(f"the time step dt = {self.dt} s is longer than the run (T = {self.duration} s)")

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.dt))


@dataclasses.dataclass
class Outcome:
    """One batch of runs of one method, after T seconds."""

    cost: np.ndarray  # float [B]: sum over robots of (driven + left)^2
    optimal: np.ndarray  # float [B]: Hungarian optimum of the initial squared distances
    goal: np.ndarray  # int [B, N]: each robot's goal at the end (one-to-one; -1: it holds, M < N)
    driven: np.ndarray  # float [B, N]: path length driven in T
    left: np.ndarray  # float [B, N]: distance left to the final goal at T
    arrival: np.ndarray  # float [B, N]: time the robot reached its final goal (nan: not within T)
    start_conflicts: np.ndarray  # int [B]: robots sharing a goal when they start moving
    met_switches: np.ndarray  # int [B]: goal changes forced by conflicts met on the way
    improve_switches: np.ndarray  # int [B]: goal changes made by per-step rounds (LH, D-CAPT)
    unmet_at_end: np.ndarray  # int [B]: robots still sharing a goal at T (settled as if they met)
    trace: dict[str, np.ndarray] | None = None  # with record=True: times, pos, goal, links
    step_seconds: float = 0.0  # wall time per time step of the motion loop (all B runs together)
    steps_active: np.ndarray | None = None  # int [B]: time steps before the run settled (LH, D-CAPT: rounds)

    @property
    def gap(self) -> np.ndarray:
        """E % of eq. (16) on the cost of the paths driven."""
        gap = 100.0 * (self.cost - self.optimal) / np.maximum(self.optimal, 1e-12)
        # A path summed from 0.2 m steps differs from the straight distance by rounding only.
        return np.where(np.abs(gap) < 1e-9, 0.0, gap)


def squared_distances(pos: np.ndarray, goal_pos: np.ndarray) -> np.ndarray:
    """c_ij = d_ij^2 from the robots' current positions, [B, N, M]."""
    return ((pos[:, :, None, :] - goal_pos[:, None, :, :]) ** 2).sum(-1)


def _costs(pos: np.ndarray, goal_pos: np.ndarray, holds: int) -> np.ndarray:
    """What the robots price now: squared distances [B, N, M] and `holds` hold columns after them."""
    return pad_holds(squared_distances(pos, goal_pos), goal_pos.shape[1] + holds)


def _onto_holds(choice: np.ndarray, goals: int, holds: int) -> np.ndarray:
    """Robots that hold (-1) on hold columns of their own, in robot order, while there are free
    ones (a robot left over keeps looking for a goal, as any robot without one)."""
    out = choice.copy()
    for b in np.flatnonzero((choice < 0).any(axis=1)):
        free = [h for h in range(goals, goals + holds) if h not in set(choice[b].tolist())]
        idle = np.flatnonzero(choice[b] < 0)[:len(free)]
        out[b, idle] = free[:idle.size]
    return out


def shared_goal_pairs(choice: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (run, robot a, robot b) with a != b claiming the same goal; found by sorting the claims."""
    order = np.argsort(choice, axis=1, kind="stable")
    claims = np.take_along_axis(choice, order, axis=1)
    runs, first, second = [], [], []
    for offset in range(1, choice.shape[1]):
        same = (claims[:, offset:] == claims[:, :-offset]) & (claims[:, offset:] >= 0)
        if not same.any():
            break  # no group of `offset + 1` equal claims, so none larger either
        r, k = np.nonzero(same)
        runs.append(r)
        first.append(order[r, k])
        second.append(order[r, k + offset])
    if not runs:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty
    return np.concatenate(runs), np.concatenate(first), np.concatenate(second)


def _has_shared_goal(choice: np.ndarray) -> np.ndarray:
    """bool [R]: two robots claim the same goal (count_conflicts != 0, by sorting instead of N^2)."""
    claims = np.sort(choice, axis=1)
    return ((claims[:, 1:] == claims[:, :-1]) & (claims[:, 1:] >= 0)).any(axis=1)


def _met_conflicts(pos: np.ndarray, choice: np.ndarray, comm_range: np.ndarray) -> np.ndarray:
    """bool [R, N]: robots claiming the same goal as a robot in range (the test disk_graph makes)."""
    r, a, b = shared_goal_pairs(choice)
    met = np.zeros(choice.shape, dtype=bool)
    if r.size:
        # Same arithmetic as disk_graph, so the decision is identical at the range boundary.
        close = np.linalg.norm(pos[r, a] - pos[r, b], axis=-1) <= comm_range[r]
        met[r[close], a[close]] = True
        met[r[close], b[close]] = True
    return met


def _resolve_around(pos: np.ndarray, choice: np.ndarray, comm_range: np.ndarray, goal_pos: np.ndarray,
                    lost: np.ndarray, involved: np.ndarray, holds: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """resolve_step on the robots that can change (`involved`: in a met conflict or without a goal)
    and their neighbours only, one connected group of them at a time; everyone else would keep
    their goal anyway, and robots in different groups do not hear each other. Same result as
    resolve_step on the whole team, at a cost that grows with the conflicts rather than with N^3.

    pos [R, N, d], choice [R, N], comm_range [R], goal_pos [R, M, d], lost [R, N, M + holds] (updated
    in place), holds: hold columns after the goals. Returns the new choices and a bool [R, N] of
    robots that moved.
    """
    r, n = choice.shape
    ri, ci = np.nonzero(involved)
    near = np.linalg.norm(pos[ri, ci][:, None, :] - pos[ri], axis=-1) <= comm_range[ri, None]  # [P, N]
    keep = involved.copy()
    np.logical_or.at(keep, ri, near)
    # The kept robots of each run, packed in increasing id, to find their groups.
    k = int(keep.sum(axis=1).max())
    order = np.argsort(~keep, axis=1, kind="stable")[:, :k]
    real = np.take_along_axis(keep, order, axis=1)
    links = disk_graph(pos[np.arange(r)[:, None], order], comm_range) & real[:, :, None] & real[:, None, :]
    lr, li, lj = np.nonzero(links)
    graph = scipy.sparse.csr_matrix((np.ones(lr.size, dtype=bool), (lr * k + li, lr * k + lj)), shape=(r * k, r * k))
    label = scipy.sparse.csgraph.connected_components(graph, directed=False)[1].reshape(r, k)
    # One row per group; within it the robots keep increasing id (resolve_step breaks ties by
    # index). Padding robots hear no one and hold goal 0: they neither lose nor block anything.
    rs, ks = np.nonzero(real)
    by_group = np.lexsort((ks, label[rs, ks]))
    rs, ks, group = rs[by_group], ks[by_group], label[rs, ks][by_group]
    starts = np.flatnonzero(np.r_[True, group[1:] != group[:-1]])
    sizes = np.diff(np.r_[starts, group.size])
    row = np.repeat(np.arange(starts.size), sizes)
    slot = np.arange(group.size) - np.repeat(starts, sizes)
    robots_of = order[rs, ks]
    out = choice.copy()
    moved_all = np.zeros_like(involved)
    # Groups of similar size together (powers of two), so that padding stays under 2x.
    bucket = np.ceil(np.log2(sizes)).astype(np.int64)
    for size_class in np.unique(bucket):
        groups = np.flatnonzero(bucket == size_class)
        members = np.isin(row, groups)
        g_row = np.searchsorted(groups, row[members])
        g_slot = slot[members]
        run = rs[starts[groups]]
        robot = np.zeros((groups.size, int(sizes[groups].max())), dtype=np.int64)
        present = np.zeros(robot.shape, dtype=bool)
        robot[g_row, g_slot] = robots_of[members]
        present[g_row, g_slot] = True
        g_pos = pos[run[:, None], robot]
        g_adj = disk_graph(g_pos, comm_range[run]) & present[:, :, None] & present[:, None, :]
        g_adj[:, np.arange(robot.shape[1]), np.arange(robot.shape[1])] = True
        g_choice = np.where(present, choice[run[:, None], robot], 0)
        g_lost = lost[run[:, None], robot]
        new, moved = resolve_step(g_choice, _costs(g_pos, goal_pos[run], holds), g_adj, g_lost)
        at = (run[g_row], robot[g_row, g_slot])
        out[at] = new[g_row, g_slot]
        lost[at] = g_lost[g_row, g_slot]
        moved_all[at] = moved[g_row, g_slot]
    return out, moved_all


def simulate(robot_pos: np.ndarray, goal_pos: np.ndarray, comm_range: np.ndarray, assignment: np.ndarray,
             motion: Motion = Motion(), improve: ImproveRound | None = None, record: bool = False,
             reference: bool = False) -> Outcome:
    """Drive B runs for T seconds from `assignment` (int [B, N], -1 = none; with M < N goals -1, or a
    hold column M .. N-1, is a robot that holds).

    improve: one communication round of an assignment-improving method (LH, D-CAPT), called every
    step as improve(assignment, costs, adjacency, step). record: keep positions, goals and link
    counts per step in `Outcome.trace`. reference: the plain loop (full graph, costs and a
    resolution round for every run at every step, no early stop); the default gives the same
    result with less work, and the tests hold it to that.
    """
    robot_pos = np.asarray(robot_pos, dtype=np.float64)
    goal_pos = np.asarray(goal_pos, dtype=np.float64)
    comm_range = np.broadcast_to(np.asarray(comm_range, dtype=np.float64), robot_pos.shape[:1]).copy()
    b, n, _ = robot_pos.shape
    m = goal_pos.shape[1]
    holds = padded_goals(m, n) - m
    choice = np.asarray(assignment, dtype=np.int64).copy()
    if choice.shape != (b, n) or (choice >= m + holds).any() or (choice < -1).any():
        raise FleetError(f"assignment must be [B, N] = {(b, n)} of goal indices in [-1, {m - 1}]"
                         + (f" or hold columns {m} .. {m + holds - 1}" if holds else "")
                         + f", got shape {choice.shape}")
    if holds:
        choice = _onto_holds(choice, m, holds)
    start_costs = squared_distances(robot_pos, goal_pos)
    best = hungarian(start_costs)  # rectangular when M < N: -1 for the robots that hold
    optimal = np.where(best >= 0, start_costs[np.arange(b)[:, None], np.arange(n), np.maximum(best, 0)], 0.0).sum(1)

    pos = robot_pos.copy()
    lost = np.zeros((b, n, m + holds), dtype=bool)
    driven = np.zeros((b, n))
    arrival = np.full((b, n), np.nan)
    met_switches = np.zeros(b, dtype=np.int64)
    improve_switches = np.zeros(b, dtype=np.int64)
    start_conflicts = count_conflicts(choice)
    step_length = motion.speed * motion.dt
    active = np.ones(b, dtype=bool)  # runs in which something can still change
    steps_active = np.zeros(b, dtype=np.int64)
    trace = {"pos": [pos.copy()], "goal": [unpad(choice, m)], "links": []} if record else None
    every_run = reference or record

    loop_start, steps_run = time.perf_counter(), 0
    for step in range(motion.steps):
        rows = np.arange(b) if every_run else np.flatnonzero(active)
        if rows.size == 0:
            break  # every run has settled: all robots on distinct goals, nothing moves again
        steps_active += active
        p, c, ranges = pos[rows], choice[rows], comm_range[rows]
        adjacency = costs = None
        if improve is not None or every_run:
            adjacency = disk_graph(p, ranges)
            costs = _costs(p, goal_pos[rows], holds)
            if record:
                trace["links"].append((adjacency.sum(axis=(1, 2)) - n) // 2)
        if improve is not None:
            new = np.asarray(improve(c.copy(), costs, adjacency, step), dtype=np.int64)
            if new.shape != c.shape or (new >= m + holds).any() or (new < -1).any():
                raise FleetError(f"improve_round returned an invalid assignment of shape {new.shape}")
            improve_switches[rows] += (new != c).sum(axis=1)
            c = new
        # Conflicts met on the way: one synchronous resolution round. The fast path runs it only
        # in runs where it can change something (two robots in range on one goal, or a robot
        # without a goal) and only among those robots and their neighbours; everywhere else
        # resolve_step would return its input unchanged.
        if reference:
            lost_rows = lost[rows]
            resolved, moved = resolve_step(c, costs, adjacency, lost_rows)
            lost[rows] = lost_rows
            c = resolved
            met_switches[rows] += moved.sum(axis=1)
        else:
            involved = _met_conflicts(p, c, ranges) | (c < 0)
            need = involved.any(axis=1)
            if need.any():
                sub = rows[need]
                sub_lost = lost[sub]
                resolved, moved = _resolve_around(p[need], c[need], ranges[need], goal_pos[sub], sub_lost,
                                                  involved[need], holds)
                lost[sub] = sub_lost
                c[need] = resolved
                met_switches[sub] += moved.sum(axis=1)
        changed = c != choice[rows]
        choice[rows] = c
        arrival_rows = arrival[rows]
        arrival_rows[changed] = np.nan

        # Straight towards the current goal at full speed; a robot within one step lands on it. One
        # that holds (a hold column, or no goal) stays where it is.
        has_goal = (c >= 0) & (c < m)
        target = np.where(has_goal[..., None], goal_pos[rows[:, None], np.clip(c, 0, m - 1)], p)
        delta = target - p
        dist = np.linalg.norm(delta, axis=-1)
        lands = dist <= step_length * (1 + 1e-9)
        scale = np.where(lands, 1.0, step_length / np.maximum(dist, 1e-300))
        new_p = np.where(lands[..., None], target, p + delta * scale[..., None])
        driven[rows] += np.where(lands, dist, step_length)
        pos[rows] = new_p
        now = (step + 1) * motion.dt
        arrival_rows[has_goal & lands & np.isnan(arrival_rows)] = now
        arrival[rows] = arrival_rows
        if record:
            trace["pos"].append(pos.copy())
            trace["goal"].append(unpad(choice, m))
        # A run is settled when every robot sits on its own goal (or holds on a hold column of its
        # own): a robot on its goal costs 0 so it never loses it, and no per-step round can lower a
        # total that is already 0.
        at_goal = has_goal & lands
        settled = (at_goal | (c >= m)).all(axis=1) & ~_has_shared_goal(c)
        active[rows] = ~settled
        steps_run += 1
    step_seconds = (time.perf_counter() - loop_start) / max(steps_run, 1)

    # Conflicts never met within T: settle them as the robots would when they meet (everyone in
    # range, the same greedy rule on the distances left), so that no goal is counted twice.
    final_costs = _costs(pos, goal_pos, holds)
    unmet = count_conflicts(choice) + (choice < 0).sum(axis=1)
    goal = complete_on_the_way(choice, final_costs) if unmet.any() else choice
    if (goal < 0).any() or (count_conflicts(goal) > 0).any():
        raise FleetError("internal error: the final assignment is not one-to-one")
    arrival[goal != choice] = np.nan
    goal = unpad(goal, m)  # a robot that holds has nothing left to fly
    left = np.where(goal >= 0, np.sqrt(final_costs[np.arange(b)[:, None], np.arange(n), np.maximum(goal, 0)]), 0.0)
    cost = ((driven + left) ** 2).sum(axis=1)
    if record:
        trace = {"times": np.arange(len(trace["pos"])) * motion.dt, "pos": np.stack(trace["pos"], 1),
                 "goal": np.stack(trace["goal"], 1), "links": np.stack(trace["links"], 1)}
    return Outcome(cost, optimal, goal, driven, left, arrival, start_conflicts, met_switches,
                   improve_switches, unmet, trace, step_seconds, steps_active)


# ----------------------------------------------------------------------------- methods


def method_unavailable(name: str, rounds: int | None = None, checkpoint: str | None = None,
                       msg_bytes: int | None = None) -> str | None:
    """Why a method cannot run in this tree with L = `rounds` (None: it can). `checkpoint`: a
    DGNN-GA model file to use instead of the shipped one; `msg_bytes`: its byte budget.

    The methods are written in parallel and DGNN-GA needs a model file per L, so this tries the
    real thing on a tiny instance rather than guessing from file names.
    """
    if name in MOVING_METHODS:
        for module, attr in ((MOVING_METHODS[name], "improve_round"), (INITIAL_ASSIGNMENT, "initial_assignment")):
            try:
                mod = importlib.import_module(module)
            except ModuleNotFoundError as exc:
                return f"{module} is not there yet ({exc})"
            if not hasattr(mod, attr):
                return f"{module} has no {attr}()"
        try:
            moving_round(name, 3, msg_bytes)
        except ValueError as exc:
            return str(exc)
        return None
    from fleet.methods import REGISTRY

    if name not in REGISTRY:
        return f"unknown method {name!r}"
    try:
        inst, _ = generate(1, 3, density=1.0, seed=0)
        _method(name, checkpoint, msg_bytes).assign(inst, 1 if rounds is None else int(rounds), seed=0)
    except ModuleNotFoundError as exc:
        return f"its module is not there yet ({exc})"
    except FleetError as exc:  # e.g. no model file for this L
        return str(exc)
    except Exception as exc:  # noqa: BLE001 -- a method being edited must not stop the others; the reason is shown
        return f"it fails on a 3-robot instance ({type(exc).__name__}: {exc})"
    return None


def available_methods(names: Iterable[str] = ALL_METHODS, rounds: Iterable[int] = DEFAULT_ROUNDS,
                      checkpoints: dict[int, str] | None = None, msg_bytes: int | None = None
                      ) -> tuple[list[str], frozenset[tuple[str, int]], dict[str, str]]:
    """The methods that run for at least one L, the (method, L) pairs that do not, and why.
    `checkpoints`: DGNN-GA model files by L, used instead of the shipped models; `msg_bytes`: the
    byte budget they must run with."""
    ok, skip, missing = [], set(), {}
    for name in names:
        if name in MOVING_METHODS:  # no L: one round per time step
            reason = method_unavailable(name, msg_bytes=msg_bytes)
            if reason is None:
                ok.append(name)
            else:
                missing[name] = reason
            continue
        reasons = {}
        for r in rounds:
            reason = method_unavailable(name, r, (checkpoints or {}).get(r) if name == "dgnn" else None, msg_bytes)
            if reason is not None:
                reasons[r] = reason
                skip.add((name, r))
        if len(reasons) < len(tuple(rounds)):
            ok.append(name)
        for r, reason in reasons.items():
            missing[f"{name} L={r}"] = reason
    return ok, frozenset(skip), missing


@functools.cache
def _method(name: str, checkpoint: str | None = None, msg_bytes: int | None = None):
    from fleet.methods import get_method

    # Loaded once per process (DGNN-GA reads its model file).
    options = {} if checkpoint is None else {"checkpoint": checkpoint}
    return get_method(name, msg_bytes=msg_bytes, **options)


def moving_round(method: str, goals: int, msg_bytes: int | None = None) -> ImproveRound:
    """The per-step round of LH or D-CAPT under a byte budget (their messages cut to fit)."""
    return importlib.import_module(MOVING_METHODS[method]).budgeted_round(msg_bytes, goals)


def run_method(inst: Instances, comm_range: np.ndarray, method: str, rounds: int | None, seed: int,
               motion: Motion = Motion(), checkpoint: str | None = None, msg_bytes: int | None = None,
               refine_rounds: int | str = 0, **sim_options) -> tuple[Outcome, dict[str, np.ndarray]]:
    """One method on a batch of instances: its start, then the motion. Also returns what the
    method reported at the start (rounds used, converged) and the message exchanges of each run:
    the method's and the start resolution's, or for LH and D-CAPT their two a time step (request
    and reply) until the run settled. `msg_bytes` caps one robot's message in one exchange;
    `refine_rounds` > 0: the start assignment is refined (fleet.refine) before the robots move."""
    b, n, m = inst.costs.shape
    rng = np.random.default_rng(seed)
    if method in MOVING_METHODS:
        improve = moving_round(method, padded_goals(m, n), msg_bytes)
        initial = importlib.import_module(INITIAL_ASSIGNMENT).initial_assignment(b, n, padded_goals(m, n), rng)
        outcome = simulate(inst.robot_pos, inst.goal_pos, comm_range, initial, motion, improve=improve,
                           **sim_options)
        from fleet.methods import get_method

        per_round = get_method(method).exchanges_per_round
        info = {"rounds_used": np.full(b, motion.steps), "converged": np.zeros(b, dtype=bool),
                "exchanges": per_round * outcome.steps_active}
        return outcome, info
    result = _method(method, checkpoint, msg_bytes).assign(inst, int(rounds), seed=seed, resolve_conflicts=True,
                                                           refine_rounds=refine_rounds, msg_bytes=msg_bytes)
    outcome = simulate(inst.robot_pos, inst.goal_pos, comm_range, result.assignment, motion, **sim_options)
    return outcome, {"rounds_used": result.choice.rounds_used, "converged": result.choice.converged,
                     "exchanges": result.exchanges}


# ----------------------------------------------------------------------------- the grid


@dataclasses.dataclass(frozen=True)
class Grid:
    methods: tuple[str, ...]
    robots: tuple[int, ...] = DEFAULT_ROBOTS
    rounds: tuple[int, ...] = DEFAULT_ROUNDS
    densities: tuple[float, ...] = DEFAULT_DENSITIES
    runs: int = 100
    seed: int = 0
    motion: Motion = Motion()
    skip: frozenset[tuple[str, int]] = frozenset()  # (method, L) that cannot run here
    checkpoints: tuple[tuple[int, str], ...] = ()  # (L, DGNN-GA model file) instead of the shipped ones
    msg_bytes: int | None = DEFAULT_MSG_BYTES  # cap on one robot's message in one exchange (None: unlimited)
    refine: int | str = 0  # swap rounds of the start's refinement (fleet.refine), or "auto"; 0: the paper's start

    def __post_init__(self) -> None:
        if not self.methods:
            raise FleetError("no methods to simulate")
        if self.runs < 1:
            raise FleetError(f"--runs must be >= 1, got {self.runs}")
        if not self.robots or min(self.robots) < 2:
            raise FleetError(f"--robots must be team sizes >= 2, got {list(self.robots)}")
        if not self.rounds or min(self.rounds) < 0:
            raise FleetError(f"--rounds must be >= 0, got {list(self.rounds)}")
        if not self.densities or not all(0.0 <= d <= 1.0 for d in self.densities):
            raise FleetError(f"--densities must lie in [0, 1], got {list(self.densities)}")
        from fleet.methods._common import check_budget

        try:
            check_budget(self.msg_bytes)
        except ValueError as exc:
            raise FleetError(str(exc)) from None


@dataclasses.dataclass(frozen=True)
class Task:
    """One (method, N, D_com) cell: every L of that method on the same runs."""

    method: str
    robots: int
    density: float
    density_index: int
    rounds: tuple[int | None, ...]
    runs: int
    seed: int
    motion: Motion
    checkpoints: tuple[tuple[int, str], ...] = ()
    msg_bytes: int | None = DEFAULT_MSG_BYTES
    refine: int | str = 0


def instance_seed(seed: int, robots: int) -> int:
    # The same placements at every density (generate draws positions first), so the density
    # curves compare like with like; every method sees the same runs.
    return int(np.random.SeedSequence([seed, robots]).generate_state(1)[0])


def method_seed(seed: int, robots: int, density_index: int, method: str) -> int:
    # A stable hash of the name, so that the seed does not depend on which methods are listed.
    return int(np.random.SeedSequence([seed, robots, density_index, zlib.crc32(method.encode())]).generate_state(1)[0])


def make_instances(runs: int, robots: int, density: float, seed: int) -> tuple[Instances, np.ndarray]:
    return generate(runs, robots, density=float(density), seed=instance_seed(seed, robots), min_sep=1.0)


def run_task(task: Task) -> list[dict]:
    t0 = time.perf_counter()
    inst, comm_range = make_instances(task.runs, task.robots, task.density, task.seed)
    rows = []
    for rounds in task.rounds:
        checkpoint = dict(task.checkpoints).get(rounds) if task.method == "dgnn" else None
        outcome, info = run_method(inst, comm_range, task.method, rounds,
                                   method_seed(task.seed, task.robots, task.density_index, task.method), task.motion,
                                   checkpoint=checkpoint, msg_bytes=task.msg_bytes, refine_rounds=task.refine)
        gap = outcome.gap
        q1, median, q3 = np.percentile(gap, [25, 50, 75])
        rows.append({
            "method": task.method, "schedule": "moving" if task.method in MOVING_METHODS else "start",
            "robots": task.robots, "rounds": rounds, "density": task.density,
            "density_measured": float(inst.density().mean()), "comm_range": float(comm_range.mean()),
            "runs": task.runs, "mean": float(gap.mean()), "q1": float(q1), "median": float(median),
            "q3": float(q3), "min": float(gap.min()), "max": float(gap.max()),
            "start_conflicts": float(outcome.start_conflicts.mean()),
            "met_switches": float(outcome.met_switches.mean()),
            "improve_switches": float(outcome.improve_switches.mean()),
            "unmet_at_end": float(outcome.unmet_at_end.mean()),
            "arrived": float(np.isfinite(outcome.arrival).mean()),
            "rounds_used": float(np.mean(info["rounds_used"])), "converged": float(np.mean(info["converged"])),
            "exchanges": float(np.mean(info["exchanges"])), "msg_bytes": task.msg_bytes,
            "refine": task.refine if task.method not in MOVING_METHODS else 0,
            "gaps": gap,
        })
    seconds = time.perf_counter() - t0
    for row in rows:
        row["seconds"] = seconds / len(rows)
    return rows


def tasks_for(grid: Grid) -> list[Task]:
    tasks = []
    for method in grid.methods:
        rounds = (None,) if method in MOVING_METHODS else tuple(r for r in grid.rounds if (method, r) not in grid.skip)
        if not rounds:
            continue
        for robots in grid.robots:
            for k, density in enumerate(grid.densities):
                tasks.append(Task(method, robots, float(density), k, rounds, grid.runs, grid.seed, grid.motion,
                                  grid.checkpoints, grid.msg_bytes, grid.refine))
    return tasks


def _quiet_worker() -> None:
    # Two processes on two cores: one thread each, or BLAS/torch threads fight over the cores.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"


def run_grid(grid: Grid, workers: int = 1, progress: Callable[[int, int], None] | None = None) -> list[dict]:
    """Every (method, N, L, D_com) setting of the grid; rows in grid order whatever the workers."""
    if workers < 1:
        raise FleetError(f"--workers must be >= 1, got {workers}")
    tasks = tasks_for(grid)
    results: dict[int, list[dict]] = {}
    done = 0
    if progress:
        progress(0, len(tasks))
    if workers == 1:
        for k, task in enumerate(tasks):
            results[k] = run_task(task)
            done += 1
            if progress:
                progress(done, len(tasks))
    else:
        # Heavy cells first so the last ones to finish are short; results are keyed by task, so
        # the order of completion does not matter.
        order = sorted(range(len(tasks)), key=lambda k: -tasks[k].robots * len(tasks[k].rounds))
        context = multiprocessing.get_context("spawn")  # never fork: torch and threads do not survive it
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context, initializer=_quiet_worker) as pool:
            futures = {pool.submit(run_task, tasks[k]): k for k in order}
            for future in concurrent.futures.as_completed(futures):
                results[futures[future]] = future.result()
                done += 1
                if progress:
                    progress(done, len(tasks))
    return [row for k in range(len(tasks)) for row in results[k]]


# ----------------------------------------------------------------------------- reports


def table2(rows: list[dict]) -> dict[str, dict[int, dict]]:
    """Min and max over the settings (L, D_com) of the third quartile of E, per method and N."""
    out: dict[str, dict[int, dict]] = {}
    for row in rows:
        cell = out.setdefault(row["method"], {}).setdefault(row["robots"], {"min": None, "max": None})
        where = {"q3": row["q3"], "rounds": row["rounds"], "density": row["density"],
                 "exchanges": row.get("exchanges")}
        if cell["min"] is None or row["q3"] < cell["min"]["q3"]:
            cell["min"] = where
        if cell["max"] is None or row["q3"] > cell["max"]["q3"]:
            cell["max"] = where
    return out


def _where(cell: dict) -> str:
    rounds = "step" if cell["rounds"] is None else f"L{cell['rounds']}"
    return f"{rounds},D{cell['density']:.1f}"


def _exchanges(cell: dict) -> str:
    return "-" if cell.get("exchanges") is None else f"{cell['exchanges']:.1f}"


def format_table2(rows: list[dict]) -> str:
    t = table2(rows)
    lines = ["Table II: third quartile q of E % (min / max over the settings (L, D_com)), ours vs the paper;",
             "X: mean message exchanges in all at that setting (method + resolution; LH, D-CAPT: 2 a time step)",
             f"{'method':<10}{'N':>4}  {'ours min':>9} {'at':<10} {'X':>6} {'ours max':>9} {'at':<10} {'X':>6}"
             f"  paper min / max"]
    for method in [m for m in ALL_METHODS if m in t]:
        for robots in sorted(t[method]):
            cell = t[method][robots]
            paper = PAPER_TABLE2.get(method, {}).get(robots)
            if paper is not None:
                ref = f"{paper[0]} / {paper[1]}"
            elif method in ("dhba", "lh", "dcapt"):
                ref = "lost in the text extraction (see below)"
            else:
                ref = "-"
            lines.append(f"{LABELS[method]:<10}{robots:>4}  {cell['min']['q3']:>9.1f} {_where(cell['min']):<10} "
                         f"{_exchanges(cell['min']):>6} {cell['max']['q3']:>9.1f} {_where(cell['max']):<10} "
                         f"{_exchanges(cell['max']):>6}  {ref}")
    lines.append("The paper's DHBA, LH and D-CAPT columns: the extracted text has two columns left for three "
                 "methods, unattributed:")
    for name, values in PAPER_TABLE2_UNATTRIBUTED.items():
        lines.append(f"  {name}: " + ", ".join(f"N={k} {v[0]} / {v[1]}" for k, v in values.items()))
    lines.append("(The paper says its minima are at low (L, D_com) and maxima at high; we print where ours are.)")
    return "\n".join(lines)


def random_bound(rows: list[dict]) -> dict[str, dict[int, float]]:
    """Mean E % of the random assignment at the sparsest and the densest setting, per N."""
    rand = [r for r in rows if r["method"] == "random"]
    if not rand:
        return {}
    lo_d, hi_d = min(r["density"] for r in rand), max(r["density"] for r in rand)
    out: dict[str, dict[int, float]] = {"low": {}, "high": {}}
    for key, density in (("low", lo_d), ("high", hi_d)):
        for robots in sorted({r["robots"] for r in rand}):
            cell = [r["mean"] for r in rand if r["robots"] == robots and r["density"] == density]
            out[key][robots] = float(np.mean(cell))  # random ignores L: the cells agree
    out["densities"] = {"low": lo_d, "high": hi_d}
    return out


def format_random_bound(rows: list[dict]) -> str:
    bound = random_bound(rows)
    if not bound:
        return "Random bound: random was not simulated."
    lines = ["Random bound (random choice + greedy resolution), mean E %, ours vs the paper (N 5 -> 20):"]
    for key, paper, label in (("high", PAPER_RANDOM_HIGH, "high connectivity"),
                              ("low", PAPER_RANDOM_LOW, "low connectivity")):
        ours = "  ".join(f"N={k}: {v:.0f}" for k, v in bound[key].items())
        lines.append(f"  {label:<18} (D_com {bound['densities'][key]:.1f}): {ours}   paper {paper[0]}-{paper[1]}")
    return "\n".join(lines)


def summary_rows(rows: list[dict]) -> list[dict]:
    """The rows without the per-run arrays (for CSV and JSON)."""
    return [{k: v for k, v in row.items() if k != "gaps"} for row in rows]


# ----------------------------------------------------------------------------- step cost


def step_cost(robots: Iterable[int], method: str = "hungarian", runs: int = 20, comm_range: float = 3.0,
              steps: int = 20, seed: int = 0, repeats: int = 3) -> list[tuple[int, float]]:
    """Seconds per simulation step (all `runs` together) against N at a fixed graph degree: the
    arena grows with N at a fixed area per point and the range is fixed. Only the motion loop is
    timed (not the method's start, the optimum or the settling at T). 20 steps = 2 s of driving:
    at N = 5 a few runs settle before that, which only makes the small-N steps cheaper."""
    out = []
    for n in robots:
        inst, _ = generate(runs, n, density=1.0, seed=seed)
        ranges = np.full(runs, comm_range)
        inst = Instances(inst.costs, disk_graph(inst.robot_pos, ranges), inst.robot_pos, inst.goal_pos,
                         inst.cost_family)
        improve = None
        if method in MOVING_METHODS:
            improve = importlib.import_module(MOVING_METHODS[method]).improve_round
            start = importlib.import_module(INITIAL_ASSIGNMENT).initial_assignment(
                runs, n, n, np.random.default_rng(seed))
        else:
            start = _method(method).assign(inst, 3, seed=seed).assignment
        motion = Motion(duration=steps * 0.1, dt=0.1)
        best = min(simulate(inst.robot_pos, inst.goal_pos, ranges, start, motion, improve=improve).step_seconds
                   for _ in range(repeats))
        out.append((n, best))
    return out


def loglog_slope(points: list[tuple[int, float]]) -> float:
    x = np.log([p[0] for p in points])
    y = np.log([p[1] for p in points])
    return float(np.polyfit(x, y, 1)[0])
