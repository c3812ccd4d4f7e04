"""Runtime benchmark of the agents on this machine, figures printed beside the issue's targets.

    python bench/bench_runtime.py [--robots 10] [--missions 30] [--json out.json]

1. A bare Zenoh round: N processes with the agents' Zenoh settings publish a message of a round
   message's size and wait for the other N-1, no compute (`--worker bare`, started by this script).
2. The agents: N `fleet agent start` processes (everyone hears everyone, as in the bare round),
   `--missions` goal sets one after the other. Their own timings give the DGNN-GA round time and
   the whole assignment (goal set arrival at the first agent to the last agent's decision).
3. Footprint: resident memory of each agent, and the time from starting one more agent (the
   others running) to its ready token.
Both rounds are measured in the same run, so the same background load weighs on both.

On two cores ten processes are CPU-bound: a round lasts about (CPU of all ten) / 2. The bare
round costs each process ~0.7 ms of CPU (Zenoh and a small Python callback); an agent adds the
validation of nine messages and RobotDGNN.step, so the figures below show that ratio of CPU more
than any network latency. The CPU per process is printed too.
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

TARGET_ROUND_RATIO = 1.5
TARGET_ASSIGNMENT_MS = 50.0
TARGET_RSS_MB = 150.0
TARGET_READY_S = 2.0
PAYLOAD = 1506  # bytes of a round message with K = 10, F = 32


def bare_worker(config: str, robot_id: str, rounds: int, out: str) -> None:
    """One process of the bare round: same session settings and wake-up pattern as an agent."""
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
    import resource
    with zenoh.open(zenoh_config(cfg, robot_id)) as s:
        sub = s.declare_subscriber("bench/round/*/*", on_sample)
        live = s.liveliness()
        lsub = live.declare_subscriber("bench/*/*", on_live, history=True)
        tok = live.declare_token(f"bench/alive/{robot_id}")
        with cond:
            cond.wait_for(lambda: others <= alive, 30)
        tok2 = live.declare_token(f"bench/ready/{robot_id}")
        with cond:
            cond.wait_for(lambda: others <= ready, 30)
        cpu0 = resource.getrusage(resource.RUSAGE_SELF)
        for r in range(rounds):
            t0 = time.monotonic()
            s.put(f"bench/round/{r}/{robot_id}", payload, congestion_control=zenoh.CongestionControl.BLOCK,
                  priority=zenoh.Priority.REAL_TIME, express=True)
            with cond:
                cond.wait_for(lambda r=r: others <= inbox[r], 2.0)
            times.append(1000 * (time.monotonic() - t0))
            inbox.pop(r - 2, None)
        cpu1 = resource.getrusage(resource.RUSAGE_SELF)
        cpu_ms = 1000 * (cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime) / rounds
        time.sleep(0.5)  # the slowest still needs our last message
        for d in (tok2, tok, lsub, sub):
            d.undeclare()
    Path(out).write_text(json.dumps({"times": times, "cpu_ms_per_round": cpu_ms}))


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def pct(values, q):
    return float(np.percentile(values, q)) if values else float("nan")


def run(n: int, missions: int, bare_rounds: int, model: str | None, workdir: Path) -> dict:
    from groundstation.launch import agent_env, launch, random_model, write_fleet_config

    rng = np.random.default_rng(0)
    side = np.sqrt(4.0 * 2 * n)
    positions = np.c_[rng.uniform(0, side, (n, 2)), np.zeros(n)]
    result: dict = {"robots": n}

    # 1. bare Zenoh rounds
    bare_dir = workdir / "bare"
    config = write_fleet_config(bare_dir, positions.tolist(), fleet="bench")
    outs = [bare_dir / f"r{i}.json" for i in range(n)]
    procs = [subprocess.Popen([sys.executable, __file__, "--worker", "bare", "--config", str(config), "--id", f"r{i}",
                               "--rounds", str(bare_rounds), "--out", str(outs[i])], env=agent_env())
             for i in range(n)]
    for p in procs:
        p.wait(120)
    got = [json.loads(o.read_text()) for o in outs if o.exists()]
    bare = [t for g in got for t in g["times"][1:]]  # round 0 follows the barrier
    result["bare_cpu_ms_per_round"] = statistics.median(g["cpu_ms_per_round"] for g in got)
    result["bare_round_ms"] = {"median": statistics.median(bare), "p90": pct(bare, 90), "count": len(bare)}

    # 2. agents
    if model is None:
        model = str(workdir / "model.npz")
        random_model(model)
    ids = [f"r{i}" for i in range(n)]
    with launch(workdir / "agents", positions.tolist(), model=model, fleet="bench", start=ids[:-1],
                round_timeout=1.0) as fl:
        # 3a. the last agent starts while the others run: time to its ready token
        with fl.ground_station() as gs:
            t0 = time.monotonic()
            fl.start(ids[-1])
            gs.wait(lambda: ids[-1] in gs.ready, 30)
            result["ready_s"] = time.monotonic() - t0
            gs.wait_ready(timeout=30)
            rounds, assign, totals = [], [], []
            cpu0 = {r: cpu_seconds(p.pid) for r, p in fl.procs.items()}
            for k in range(missions):
                goals = np.c_[rng.uniform(0, side, (n, 2)), np.zeros(n)]
                g = gs.publish_goals([f"g{j}" for j in range(n)], goals)
                rep = gs.collect(g, set(ids), 10.0)
                if rep["decided"] != n:
                    print(f"mission {k}: only {rep['decided']} decisions", file=sys.stderr)
                    continue
                done = gs.done[g.mission]
                for d in done.values():
                    rounds.extend(d.timings["rounds_ms"][1:])  # round 0 follows the barrier, as above
                    totals.append(d.timings["total_ms"])
                assign.append(rep["assignment_ms"])
                time.sleep(0.05)
            cpu1 = {r: cpu_seconds(p.pid) for r, p in fl.procs.items()}
            # 3b. memory after the missions
            rss = [rss_mb(p.pid) for p in fl.procs.values()]
    result["agent_cpu_ms_per_mission"] = 1000 * statistics.median(cpu1[r] - cpu0[r] for r in cpu0) / missions
    result["dgnn_round_ms"] = {"median": statistics.median(rounds), "p90": pct(rounds, 90), "count": len(rounds)}
    result["round_ratio"] = result["dgnn_round_ms"]["median"] / result["bare_round_ms"]["median"]
    result["assignment_ms"] = {"median": statistics.median(assign), "p90": pct(assign, 90), "count": len(assign),
                               "per_agent_median": statistics.median(totals)}
    result["rss_mb"] = {"max": max(rss), "median": statistics.median(rss)}
    result["load_average"] = os.getloadavg()
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, default=10)
    ap.add_argument("--missions", type=int, default=30)
    ap.add_argument("--bare-rounds", type=int, default=100)
    ap.add_argument("--model", help="model file (default: the shipped model, else random weights)")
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
    model = args.model
    if model is None:
        from fleet.modelfile import default_model_path

        model = str(default_model_path()) if default_model_path().exists() else None
    with tempfile.TemporaryDirectory(prefix="fleet-bench-") as tmp:
        r = run(args.robots, args.missions, args.bare_rounds, model, Path(tmp))
    n = r["robots"]
    rows = [
        (f"bare Zenoh round, {n} processes (median)", f"{r['bare_round_ms']['median']:.2f} ms", "reference"),
        (f"DGNN-GA round, {n} agents (median)", f"{r['dgnn_round_ms']['median']:.2f} ms",
         f"<= {TARGET_ROUND_RATIO} x bare"),
        ("  ratio DGNN-GA / bare", f"{r['round_ratio']:.2f}", f"<= {TARGET_ROUND_RATIO}"),
        (f"whole assignment N={n}, L=5, arrival -> every decision (median)",
         f"{r['assignment_ms']['median']:.1f} ms", f"<= {TARGET_ASSIGNMENT_MS:.0f} ms"),
        ("  p90", f"{r['assignment_ms']['p90']:.1f} ms", ""),
        ("agent resident memory (max)", f"{r['rss_mb']['max']:.0f} MB", f"<= {TARGET_RSS_MB:.0f} MB"),
        ("agent ready after start", f"{r['ready_s']:.2f} s", f"<= {TARGET_READY_S:.0f} s"),
    ]
    width = max(len(a) for a, _, _ in rows)
    print(f"{'measure':<{width}}  {'value':>10}  target")
    for a, b, c in rows:
        print(f"{a:<{width}}  {b:>10}  {c}")
    print(f"(load average during the run: {', '.join(f'{v:.1f}' for v in r['load_average'])}; 2 cores)")
    print(f"CPU per process: bare round {r['bare_cpu_ms_per_round']:.2f} ms; agent, whole mission "
          f"{r['agent_cpu_ms_per_mission']:.1f} ms (includes the other agents' 45 round, ~9 x R claim, "
          "9 join and 9 decision messages it receives): with 10 processes on 2 cores every round is CPU-bound")
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=2))


if __name__ == "__main__":
    main()
