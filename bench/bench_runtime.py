"""Runtime benchmark of the agents on this machine, figures printed beside issue 13's targets.

    python bench/bench_runtime.py                      # N = 10, 20, 50; dgnn, dhba, auction
    python bench/bench_runtime.py --sizes 10 --methods dgnn --missions 10   # quicker

Measured side by side in one run, so the same background load weighs on every figure:
1. A bare Zenoh round per N: N processes with the agents' Zenoh settings each publish a message
   of a DGNN-GA round's size and wait for the other N-1, no compute (`--worker bare`).
2. The agents, per N and method: N `fleet agent start` processes on static positions, `--missions`
   goal sets one after the other. At N = 10 everyone hears everyone (as the bare round); at
   N >= 20 a radio disk graph of density 20 % (the agents' `range` rule), where neighbour-scoped
   traffic shows. From the agents' own timings and counters: the method's round (an exchange),
   the whole assignment (goal set sent -> every decision at the ground station), CPU per agent
   per mission (/proc), resident memory, and the exchange messages each agent received per
   exchange beside its degree.

Zenoh settings, for the bare rounds and the agents alike: configs/zenoh-loopback.json5 as
groundstation.launch writes it for a fleet of that size (lease 3 s up to 20 robots, 10 s beyond:
loopback_lease_ms).

On two cores N processes are CPU-bound: a round lasts about (CPU of all N) / 2, so the CPU per
agent per mission is the figure that scales. Beside it: the thread switches an agent makes per
mission (every thread of the process, /proc) and what one sleep and wake-up of a thread costs in
CPU on this machine, measured here (a virtual machine: tens to 150 us, where bare metal takes a few),
because switches x that cost is most of an agent's CPU per mission.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

TARGETS = {"cpu_ms_n10": 6.0, "round_ratio": 1.5, "assign_ms_n10": 50.0, "assign_ms_n50": 1000.0, "rss_mb_n50": 80.0}
PAYLOAD = 1281  # bytes of a DGNN-GA round message (K = 8, F = 32) on the wire
ROUNDS = {"auction": 200, "dgnn-auction": 200}  # budgets; both stop at their fixed point
DENSITY = 0.2  # of the graphs at N >= 20


def bare_worker(config: str, robot_id: str, rounds: int, out: str) -> None:
    """One process of the bare round: same session settings and wake-up pattern as an agent."""
    import resource

    import zenoh

    from agent import config as fleet_config
    from agent.transport import zenoh_config

    cfg = fleet_config.load(config)
    others = set(cfg.robot_ids) - {robot_id}
    inbox = collections.defaultdict(set)
    alive, ready = set(), set()
    cond = threading.Condition()

    def on_sample(sample):
        _, _, r, sender = str(sample.key_expr).split("/")
        with cond:
            inbox[int(r)].add(sender)
            if len(inbox[int(r)]) >= len(others):  # wake the waiting thread once per round, as the agents do
                cond.notify()

    def on_live(sample):
        parts = str(sample.key_expr).split("/")
        with cond:
            (alive if parts[1] == "alive" else ready).add(parts[2])
            cond.notify()

    times = []
    payload = os.urandom(PAYLOAD)
    with zenoh.open(zenoh_config(cfg, robot_id)) as s:
        sub = s.declare_subscriber("bench/round/*/*", on_sample)
        live = s.liveliness()
        lsub = live.declare_subscriber("bench/*/*", on_live, history=True)
        tok = live.declare_token(f"bench/alive/{robot_id}")
        with cond:
            cond.wait_for(lambda: others <= alive, 60)
        tok2 = live.declare_token(f"bench/ready/{robot_id}")
        with cond:
            cond.wait_for(lambda: others <= ready, 60)
        cpu0 = resource.getrusage(resource.RUSAGE_SELF)
        for r in range(rounds):
            t0 = time.monotonic()
            s.put(f"bench/round/{r}/{robot_id}", payload, congestion_control=zenoh.CongestionControl.BLOCK,
                  priority=zenoh.Priority.REAL_TIME, express=True)
            with cond:
                cond.wait_for(lambda r=r: others <= inbox[r], 5.0)
            times.append(1000 * (time.monotonic() - t0))
            inbox.pop(r - 2, None)
        cpu1 = resource.getrusage(resource.RUSAGE_SELF)
        cpu_ms = 1000 * (cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime) / rounds
        time.sleep(1.0)  # the slowest still needs our last message
        for d in (tok2, tok, lsub, sub):
            d.undeclare()
    Path(out).write_text(json.dumps({"times": times, "cpu_ms_per_round": cpu_ms}))


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def thread_switches(pid: int) -> int:
    """Context switches of every thread of a process so far (voluntary and not)."""
    total = 0
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            total += sum(int(line.split()[1]) for line in (task / "status").read_text().splitlines()
                         if "ctxt_switches" in line)
        except FileNotFoundError:  # a thread that ended meanwhile
            pass
    return total


def wakeup_cost_us(seconds: float = 1.0) -> dict[str, float]:
    """CPU (us) a thread spends per sleep and wake-up, for sleeps of 1, 12.5 and 50 ms (the periods of
    a busy exchange, a setpoint stream and an idle poll)."""
    out = {}
    for period in (0.001, 0.0125, 0.05):
        n, cpu0, t_end = 0, time.thread_time(), time.monotonic() + seconds
        while time.monotonic() < t_end:
            time.sleep(period)
            n += 1
        out[f"{1000 * period:g} ms"] = 1e6 * (time.thread_time() - cpu0) / n
    return out


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def pct(values, q):
    return float(np.percentile(values, q)) if len(values) else float("nan")


def layout(n: int, seed: int = 0):
    """Static positions and the neighbour rule: everyone at N = 10, a 20 % disk graph above."""
    from fleet.instances import disk_graph, range_for_density

    rng = np.random.default_rng(seed)
    side = np.sqrt(8.0 * n)
    pos = rng.uniform(0, side, (n, 2))
    if n <= 10:
        return side, pos, {"mode": "all"}, np.ones((n, n), dtype=bool)
    comm = float(range_for_density(pos[None], np.array([DENSITY]))[0])
    return side, pos, {"mode": "range", "range": comm}, disk_graph(pos[None], np.array([comm]))[0]


def bare_round(n: int, rounds: int, workdir: Path) -> dict:
    from groundstation.launch import agent_env, write_fleet_config

    _, pos, _, _ = layout(n)
    config = write_fleet_config(workdir, np.c_[pos, np.zeros(n)].tolist(), fleet="bench")
    outs = [workdir / f"r{i}.json" for i in range(n)]
    procs = [subprocess.Popen([sys.executable, __file__, "--worker", "bare", "--config", str(config), "--id", f"r{i}",
                               "--rounds", str(rounds), "--out", str(outs[i])], env=agent_env())
             for i in range(n)]
    for p in procs:
        p.wait(300)
    got = [json.loads(o.read_text()) for o in outs if o.exists()]
    times = [t for g in got for t in g["times"][1:]]  # round 0 follows the barrier
    return {"round_ms": statistics.median(times), "round_p90_ms": pct(times, 90),
            "cpu_ms_per_round": statistics.median(g["cpu_ms_per_round"] for g in got)}


def agents(n: int, method: str, missions: int, workdir: Path) -> dict:
    from groundstation.launch import launch

    side, pos, neighbours, adjacency = layout(n)
    rng = np.random.default_rng(1)
    ids = [f"r{i}" for i in range(n)]
    rounds = ROUNDS.get(method)
    with launch(workdir, np.c_[pos, np.zeros(n)].tolist(), fleet="bench", method=method, rounds=rounds,
                neighbours=neighbours, round_timeout=2.0, barrier_timeout=5.0, ready_timeout=120.0) as fl:
        with fl.ground_station() as gs:
            gs.wait_ready(timeout=120)
            t0 = time.monotonic()
            rounds_ms, assign, exchanges = [], [], []
            cpu0 = {r: cpu_seconds(p.pid) for r, p in fl.procs.items()}
            switches0 = {r: thread_switches(p.pid) for r, p in fl.procs.items()}
            for k in range(missions):
                goals = np.c_[rng.uniform(0, side, (n, 2)), np.full(n, 5.0)]
                g = gs.publish_goals([f"g{j}" for j in range(n)], goals)
                rep = gs.collect(g, set(ids), 30.0)
                if rep["decided"] != n:
                    print(f"  N={n} {method} mission {k}: only {rep['decided']} decisions", file=sys.stderr)
                    continue
                for d in gs.done[g.mission].values():
                    rounds_ms.extend(d.timings["rounds_ms"][1:])  # exchange 0 follows the barrier
                    exchanges.append(len(d.timings["rounds_ms"]))
                assign.append(rep["assignment_ms"])
                time.sleep(0.1)
            cpu1 = {r: cpu_seconds(p.pid) for r, p in fl.procs.items()}
            switches1 = {r: thread_switches(p.pid) for r, p in fl.procs.items()}
            rss = [rss_mb(p.pid) for p in fl.procs.values()]
            elapsed = time.monotonic() - t0
        # What each agent received per exchange of the method, beside its degree.
        with fl.ground_station(watch_state=True, listen=()) as obs:
            obs.wait(lambda: set(ids) <= set(obs.states), 20.0)
            time.sleep(0.6)
            states = dict(obs.states)
    from fleet.methods import robot_method

    degree = adjacency.sum(1) - 1
    per_exchange, excess = [], []
    # Round messages a neighbour sends per mission: every exchange but (dgnn) the one that rides on
    # the joins, plus the final message of a method stopped at its fixed point.
    cls = robot_method(method)
    sent = max(1.0, statistics.mean(exchanges) - (1 if cls.early_message else 0) + (1 if cls.fixed_point else 0)) \
        if exchanges else 1
    for i, r in enumerate(ids):
        got = states[r].info["counters"].get("received", {}).get("round", 0) if r in states else 0
        per = got / (sent * missions) if assign else float("nan")  # every mission sent: incomplete ones too
        per_exchange.append(per)
        excess.append(per - (degree[i] + 1))
    return {"round_ms": statistics.median(rounds_ms) if rounds_ms else float("nan"),
            "assign_ms": statistics.median(assign) if assign else float("nan"), "assign_p90_ms": pct(assign, 90),
            "missions": len(assign), "cpu_ms_per_mission": 1000 * statistics.median(
                cpu1[r] - cpu0[r] for r in cpu0) / max(len(assign), 1),
            "switches_per_mission": statistics.median(
                switches1[r] - switches0[r] for r in switches0) / max(len(assign), 1),
            "rss_mb_max": max(rss), "exchanges": statistics.median(exchanges) if exchanges else float("nan"),
            "received_per_exchange_max": max(per_exchange), "degree_mean": float(degree.mean()),
            "degree_max": int(degree.max()), "received_over_degree_plus_1_max": max(excess),
            "seconds": elapsed}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="10,20,50")
    ap.add_argument("--methods", default="dgnn,dhba,auction")
    ap.add_argument("--missions", type=int, default=20)
    ap.add_argument("--bare-rounds", type=int, default=100)
    ap.add_argument("--json", help="write the figures here too")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--config", help=argparse.SUPPRESS)
    ap.add_argument("--id", help=argparse.SUPPRESS)
    ap.add_argument("--rounds", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker == "bare":
        bare_worker(args.config, args.id, args.rounds, args.out)
        return
    sizes = [int(v) for v in args.sizes.split(",")]
    methods = args.methods.split(",")
    results: dict = {"bare": {}, "agents": {}, "wakeup_us": wakeup_cost_us()}
    with tempfile.TemporaryDirectory(prefix="fleet-bench-") as tmp:
        for n in sizes:
            results["bare"][n] = bare_round(n, args.bare_rounds if n <= 20 else args.bare_rounds // 2,
                                            Path(tmp) / f"bare{n}")
            for method in methods:
                missions = args.missions if n <= 20 else max(3, args.missions // 2)
                r = results["agents"][f"{n}/{method}"] = agents(n, method, missions, Path(tmp) / f"{method}{n}")
                print(f"  N={n} {method}: {r['missions']} missions in {r['seconds']:.0f} s", file=sys.stderr)
    results["load_average"] = os.getloadavg()

    def row(label, value, target=""):
        print(f"  {label:<64} {value:>12}   {target}")

    print("Runtime on loopback, 2 cores, side by side in one run (issue 13's targets)")
    for n in sizes:
        bare = results["bare"][n]
        print(f"N = {n} ({'everyone hears everyone' if n <= 10 else f'disk graph, density {DENSITY:.0%}'})")
        row("bare Zenoh round (median; others' messages only, no compute)", f"{bare['round_ms']:.2f} ms",
            "reference")
        for method in methods:
            a = results["agents"][f"{n}/{method}"]
            ratio = a["round_ms"] / bare["round_ms"]
            row(f"{method}: round (median)", f"{a['round_ms']:.2f} ms",
                f"÷ bare = {ratio:.2f}" + (f"  (target <= {TARGETS['round_ratio']})" if method == "dgnn" and n == 10
                                          else ""))
            target = {10: f"<= {TARGETS['assign_ms_n10']:.0f} ms", 50: f"<= {TARGETS['assign_ms_n50']:.0f} ms"}
            row(f"{method}: whole assignment, {a['exchanges']:.0f} exchanges (median / p90)",
                f"{a['assign_ms']:.0f} / {a['assign_p90_ms']:.0f} ms", target.get(n, "") if method == "dgnn" else "")
            row(f"{method}: agent CPU per mission (median)", f"{a['cpu_ms_per_mission']:.1f} ms",
                f"<= {TARGETS['cpu_ms_n10']:.0f} ms" if (n, method) == (10, "dgnn") else "")
            wake_us = results["wakeup_us"]["1 ms"]
            row(f"{method}: thread switches per agent per mission (median)", f"{a['switches_per_mission']:.0f}",
                f"x {wake_us:.0f} us = {a['switches_per_mission'] * wake_us / 1000:.1f} ms" if n == 10 else "")
            row(f"{method}: exchange messages received per agent per exchange (max)",
                f"{a['received_per_exchange_max']:.1f}",
                f"degree mean {a['degree_mean']:.1f}, max {a['degree_max']}; worst minus (degree + 1): "
                f"{a['received_over_degree_plus_1_max']:+.1f}" + (" (target <= 0)" if n == 50 else ""))
            row(f"{method}: agent resident memory (max)", f"{a['rss_mb_max']:.0f} MB",
                f"<= {TARGETS['rss_mb_n50']:.0f} MB" if n == 50 else "")
    print(f"(load average at the end: {', '.join(f'{v:.1f}' for v in results['load_average'])}; 2 cores)")
    print("CPU of one sleep and wake-up of a thread on this machine, before the run: "
          + ", ".join(f"{v:.0f} us ({k} sleeps)" for k, v in results["wakeup_us"].items()))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2, default=float))


if __name__ == "__main__":
    main()
