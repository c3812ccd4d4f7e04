"""False link losses under CPU load: 10 autopilot links flying 10 simulated vehicles, the host at load >= 8.

    python bench/bench_link_load.py [--seconds 300] [--links 10] [--busy 9] [--autopilot mixed]
                                    [--extra-hz 300] [--min-load 8]

Issue 12 saw an agent declare "autopilot link lost" twice while a loaded PX4 SITL kept flying and
sending. Here nothing ever cuts a link, so every link loss an agent declares is false (target: 0).

Layout, as on a fleet and its SITL instances: one process per agent (a MavlinkAutopilot at the default
``link_timeout`` of 3 s, setpoints at 20 Hz, flying between two goals every 20 s), one process per
vehicle (``agent.vehicle_sim``; ``mixed``: half PX4 over UDP, sending an extra ``--extra-hz`` ATTITUDE
messages a second like PX4's onboard stream of ~400 messages a second, half ArduPilot over TCP), and
``--busy`` busy-loop processes. The window starts once every vehicle is at its first goal and the
1-minute load average is at least ``--min-load``, and lasts ``--seconds``.

Printed: the false link-loss events (and when), beside the target; the load average over the window;
how often the watchdog found the link alive only by reading its backlog; the longest silence each
vehicle really made (its longest gap between two packets sent: a loss is only false if that stayed
below link_timeout); the oldest message age each agent saw; the PX4 vehicles' own offboard-loss
failsafes (setpoint gaps over 1 s at the vehicle); the kernel's UDP receive-queue drops.
One JSON line, then a summary line.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TARGET_FALSE_LOSSES = 0
LINK_TIMEOUT = 3.0  # the link's default: what issue 12's agents ran with
GOAL_PERIOD = 20.0
SPACING = 6.0


# ---------------------------------------------------------------------------- children


def _stdin_events() -> tuple[threading.Event, threading.Event]:
    """("start" line seen, stdin closed): how the parent drives a child."""
    started, ended = threading.Event(), threading.Event()

    def read() -> None:
        for line in sys.stdin:
            if line.strip() == "start":
                started.set()
        ended.set()

    threading.Thread(target=read, daemon=True).start()
    return started, ended


def run_vehicle(spec: dict) -> None:
    from agent.vehicle_sim import SimVehicle

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent ends us by closing stdin
    started, ended = _stdin_events()
    sim = SimVehicle(autopilot=spec["autopilot"], instance=spec["index"], system_id=spec["system_id"],
                     url=spec["sim_url"], home=tuple(spec["home"]), speed=5.0, climb_speed=3.0,
                     extra_stream_hz=spec["extra_hz"] if spec["autopilot"] == "px4" else 0.0).start()
    print(json.dumps({"ready": True}), flush=True)
    try:
        started.wait()
        t0 = time.monotonic()
        sim.max_send_gap(reset=True)
        ended.wait()
        t1 = time.monotonic()
        times = [t for t in sim.setpoint_times() if t0 <= t <= t1]
        gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
        failsafes = [e for e in sim.events("failsafe") if t0 <= e.t <= t1]
        print(json.dumps({"system_id": sim.system_id, "autopilot": spec["autopilot"],
                          "max_send_gap_s": round(sim.max_send_gap(), 3),
                          "setpoint_hz": round(len(times) / (t1 - t0), 2) if t1 > t0 else None,
                          "max_setpoint_gap_s": round(max(gaps), 3) if gaps else None,
                          "vehicle_failsafes": len(failsafes)}), flush=True)
    finally:
        sim.stop()


def run_agent(spec: dict) -> None:
    import numpy as np

    from agent.autopilot import MavlinkAutopilot
    from agent.vehicle_sim import DEFAULT_HOME

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    started, ended = _stdin_events()
    east = spec["index"] * SPACING
    goals = [np.array([east, 4.0, 4.0]), np.array([east + 3.0, -2.0, 5.0])]
    ap = MavlinkAutopilot({"url": spec["agent_url"], "system_id": spec["system_id"], "origin": list(DEFAULT_HOME),
                           "home_offset": [east, 0.0, 0.0], "link_timeout": LINK_TIMEOUT,
                           "heartbeat_timeout": 120.0, "speed_max": 5.0, "takeoff_alt": 3.0})
    ap.start()
    ap.go_to(goals[0])
    deadline = time.monotonic() + 300.0
    while ap.status()["state"] != "at_goal":
        if time.monotonic() > deadline:
            print(json.dumps({"ready": False, "status": ap.status()}), flush=True)
            ap.close()
            return
        time.sleep(0.1)
    print(json.dumps({"ready": True}), flush=True)
    baseline = None
    losses: list[dict] = []
    max_age = max_hb_age = 0.0
    states: dict[str, int] = {}
    health: dict[str, int] = {}
    errors: list[str] = []
    next_goal, which = time.monotonic() + GOAL_PERIOD, 0
    while not ended.is_set():
        s = ap.status()
        if started.is_set():
            if baseline is None:
                baseline = s["link_losses"]
                losses.clear()
            if s["link_losses"] - baseline > len(losses):
                losses.append({"at": round(time.time(), 3), "reason": s["reason"]})
            max_age = max(max_age, s["message_age_s"] or 0.0)
            max_hb_age = max(max_hb_age, s["heartbeat_age_s"] or 0.0)
            states[s["state"]] = states.get(s["state"], 0) + 1
            health[s["health"]] = health.get(s["health"], 0) + 1
            if s["error"] and s["error"] not in errors:
                errors.append(s["error"])
        if time.monotonic() >= next_goal:
            which = 1 - which
            next_goal += GOAL_PERIOD
            try:
                ap.go_to(goals[which])
            except Exception as exc:  # reported, never fatal: the count is what matters
                errors.append(f"go_to: {exc}")
        time.sleep(0.1)
    s = ap.status()
    ap.close()
    print(json.dumps({"system_id": spec["system_id"], "autopilot": spec["autopilot"],
                      "link_losses": (s["link_losses"] - baseline) if baseline is not None else None,
                      "backlog_saves": s["backlog_saves"],
                      "losses": losses, "max_message_age_s": round(max_age, 3),
                      "max_heartbeat_age_s": round(max_hb_age, 3), "states": states, "health": health,
                      "telemetry_requests": s["telemetry_requests"], "errors": errors[:5]}), flush=True)


# ---------------------------------------------------------------------------- the parent


def _udp_rcvbuf_errors() -> int | None:
    try:
        lines = Path("/proc/net/snmp").read_text().splitlines()
    except OSError:
        return None
    udp = [line.split() for line in lines if line.startswith("Udp:")]
    if len(udp) < 2:
        return None
    head, values = udp[0], udp[1]
    return int(values[head.index("RcvbufErrors")]) if "RcvbufErrors" in head else None


def _load() -> tuple[float, int]:
    fields = Path("/proc/loadavg").read_text().split()
    return float(fields[0]), int(fields[3].split("/")[0])


def _spawn(role: str, spec: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--role", role, "--spec", json.dumps(spec)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)


def _read_json(proc: subprocess.Popen, timeout: float, what: str) -> dict:
    box: list = []
    reader = threading.Thread(target=lambda: box.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout)
    if not box or not box[0]:
        raise SystemExit(f"bench_link_load: no answer from {what} within {timeout:g} s")
    return json.loads(box[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=300.0, help="length of the measured window")
    parser.add_argument("--links", type=int, default=10, help="agents, and as many vehicles")
    parser.add_argument("--busy", type=int, default=9, help="busy-loop processes that load the host")
    parser.add_argument("--autopilot", choices=("mixed", "px4", "ardupilot"), default="mixed")
    parser.add_argument("--extra-hz", type=float, default=300.0, help="extra messages/s of each PX4 vehicle")
    parser.add_argument("--min-load", type=float, default=8.0, help="1-min load average before the window")
    parser.add_argument("--warmup-max", type=float, default=300.0, help="s to wait for --min-load at most")
    parser.add_argument("--role", choices=("vehicle", "agent"), help=argparse.SUPPRESS)
    parser.add_argument("--spec", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "vehicle":
        return run_vehicle(json.loads(args.spec))
    if args.role == "agent":
        return run_agent(json.loads(args.spec))
    if args.seconds <= 0 or args.links < 1 or args.busy < 0 or not 0 <= args.extra_hz <= 1000:
        parser.error("--seconds > 0, --links >= 1, --busy >= 0, --extra-hz in [0, 1000]")

    from agent.vehicle_sim import DEFAULT_HOME, sim_home
    from groundstation.launch import free_ports

    ports = free_ports(args.links)
    specs = []
    for i in range(args.links):
        kind = args.autopilot if args.autopilot != "mixed" else ("px4" if i % 2 == 0 else "ardupilot")
        sim_url, agent_url = ((f"udpout:127.0.0.1:{ports[i]}", f"udpin:127.0.0.1:{ports[i]}") if kind == "px4"
                              else (f"tcpin:127.0.0.1:{ports[i]}", f"tcp:127.0.0.1:{ports[i]}"))
        specs.append({"index": i, "system_id": i + 1, "autopilot": kind, "sim_url": sim_url, "agent_url": agent_url,
                      "home": list(sim_home(DEFAULT_HOME, (i * SPACING, 0.0, 0.0))), "extra_hz": args.extra_hz})
    busy, vehicles, agents = [], [], []
    try:
        busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
        t_load = time.monotonic()
        for spec in specs:
            vehicles.append(_spawn("vehicle", spec))
        for proc, spec in zip(vehicles, specs, strict=True):
            _read_json(proc, 120.0, f"vehicle {spec['system_id']}")
        for spec in specs:
            agents.append(_spawn("agent", spec))
        not_ready = []
        for proc, spec in zip(agents, specs, strict=True):
            answer = _read_json(proc, 400.0, f"agent {spec['system_id']}")
            if not answer.get("ready"):
                not_ready.append({"system_id": spec["system_id"], "status": answer.get("status")})
        if not_ready:
            raise SystemExit(f"bench_link_load: agents not at their first goal: {json.dumps(not_ready)}")
        while _load()[0] < args.min_load and time.monotonic() - t_load < args.warmup_max:
            time.sleep(2.0)
        warmup = time.monotonic() - t_load
        udp_drops0 = _udp_rcvbuf_errors()
        for proc in [*vehicles, *agents]:
            proc.stdin.write("start\n")
            proc.stdin.flush()
        t0 = time.time()
        samples = []
        end = time.monotonic() + args.seconds
        while time.monotonic() < end:
            samples.append(_load())
            time.sleep(min(2.0, max(0.0, end - time.monotonic())))
        udp_drops1 = _udp_rcvbuf_errors()
        for proc in [*agents, *vehicles]:
            proc.stdin.close()
        agent_results = [_read_json(p, 60.0, "an agent's result") for p in agents]
        vehicle_results = [_read_json(p, 60.0, "a vehicle's result") for p in vehicles]
    finally:
        for proc in [*agents, *vehicles, *busy]:
            if proc.poll() is None:
                proc.kill()
        for proc in [*agents, *vehicles, *busy]:
            proc.wait()

    loads = [load for load, _ in samples]
    false_losses = sum(r["link_losses"] or 0 for r in agent_results)
    real_silences = [v["system_id"] for v in vehicle_results if v["max_send_gap_s"] >= LINK_TIMEOUT]
    result = {
        "seconds": args.seconds, "links": args.links, "autopilot": args.autopilot, "busy_processes": args.busy,
        "cores": os.cpu_count(), "extra_hz_px4": args.extra_hz, "link_timeout_s": LINK_TIMEOUT,
        "warmup_s": round(warmup, 1), "window_started": t0,
        "load_1min": {"min": round(min(loads), 2), "mean": round(sum(loads) / len(loads), 2),
                      "max": round(max(loads), 2)},
        "runnable_mean": round(sum(n for _, n in samples) / len(samples), 1),
        "false_link_losses": false_losses, "target": TARGET_FALSE_LOSSES, "met": false_losses <= TARGET_FALSE_LOSSES,
        "vehicles_really_silent_for_link_timeout": real_silences,
        "backlog_saves": sum(r["backlog_saves"] for r in agent_results),
        "udp_rcvbuf_errors": None if udp_drops0 is None or udp_drops1 is None else udp_drops1 - udp_drops0,
        "max_message_age_s": max(r["max_message_age_s"] for r in agent_results),
        "max_heartbeat_age_s": max(r["max_heartbeat_age_s"] for r in agent_results),
        "max_vehicle_send_gap_s": max(v["max_send_gap_s"] for v in vehicle_results),
        "px4_offboard_failsafes": sum(v["vehicle_failsafes"] for v in vehicle_results),
        "min_setpoint_hz_at_vehicle": min((v["setpoint_hz"] for v in vehicle_results if v["setpoint_hz"] is not None),
                                          default=None),
        "max_setpoint_gap_s": max((v["max_setpoint_gap_s"] for v in vehicle_results
                                   if v["max_setpoint_gap_s"] is not None), default=None),
        "agents": agent_results, "vehicles": vehicle_results,
    }
    print(json.dumps(result), flush=True)
    print(f"false link-loss events: {false_losses} (target {TARGET_FALSE_LOSSES}: "
          f"{'met' if result['met'] else 'MISSED'}) over {args.seconds:g} s, {args.links} links, load "
          f"{result['load_1min']['min']}-{result['load_1min']['max']} (1-min) on {os.cpu_count()} cores; "
          f"oldest message seen {result['max_message_age_s']} s (link_timeout {LINK_TIMEOUT:g} s), "
          f"longest real vehicle silence {result['max_vehicle_send_gap_s']} s, "
          f"PX4 offboard-loss failsafes {result['px4_offboard_failsafes']}, "
          f"losses averted by reading the backlog {result['backlog_saves']}, "
          f"UDP receive-queue drops {result['udp_rcvbuf_errors']}", flush=True)


if __name__ == "__main__":
    main()
