"""Issue 12's targets for a fleet whose drones and goals come and go, on loopback (2 cores).

    python bench/bench_dynamics.py [--robots 6] [--goals 5] [--quick]

Every figure comes from the real commands: `fleet demo` runs (simulated MAVLink vehicles, real agent
processes, Zenoh on loopback) with `--fault`, and `fleet goals add` against a running fleet.

- loss of a robot in flight: `fleet demo --robots 6 --goals 5 --fault kill:rK@2` for every K; for the
  runs where rK held a goal, the time from the ground station seeing rK's liveliness token go to the
  survivors' re-plan that gave its goal to another robot (the re-plan's decided_at, from the agents'
  states), and whether that re-plan was conflict-free;
- setpoint pause: in the same runs, the longest gap in the setpoint stream (as the simulated vehicle
  received it) of each robot whose goal the re-plan left alone, from 0.5 s before the proposal to
  1 s after the decision;
- goals served at the end of the same runs (every live robot at its goal, each goal once);
- a goal added online: `fleet goals add` to a flying fleet of kinematic robots; the agents' time
  from the new goal set to the last decision (`assignment_ms`), whether the new goal was taken, and
  how many other robots changed goal;
- vehicle rebooted in flight: `fleet demo --fault reboot:r1@T` (silent 4 s, longer than the link
  timeout); from the vehicle's boot to the first position of the new boot that the agent has
  (its state's position_age_s), PX4 and ArduPilot.

A figure that cannot be measured (the feature is not built) prints "n/a (not built)".
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

FLEET = [sys.executable, "-m", "fleet.cli"]
TARGET_REPLAN_S = 1.0
TARGET_SETPOINT_HZ = 10.0
TARGET_ADD_S = 0.5
TARGET_FRESH_S = 2.0
NOT_BUILT = "n/a (not built)"


def demo(*args: str, timeout: float = 300) -> dict:
    proc = subprocess.run(FLEET + ["demo", "--json", *args], capture_output=True, text=True, timeout=timeout)
    if proc.returncode not in (0, 1) or not proc.stdout.strip():
        return {"failed": f"rc {proc.returncode}: {proc.stderr.strip().splitlines()[-1:] or ''}"}
    return json.loads(proc.stdout)


def verdict(ok: bool | None) -> str:
    return "n/a" if ok is None else ("PASS" if ok else "MISSED")


def kill_runs(args, ks) -> list[dict]:
    runs = []
    for k in ks:
        t = time.monotonic()
        r = demo("--robots", str(args.robots), "--goals", str(args.goals), "--seed", str(args.seed),
                 "--fault", f"kill:r{k}@2")
        r["wall_s"] = time.monotonic() - t
        r["killed"] = f"r{k}"
        runs.append(r)
        took = [x for x in r.get("reassignments", []) if x.get("from") == f"r{k}"]
        applied = next((f.get("applied_s") for f in r.get("faults", []) if f["kind"] == "kill"), None)
        r["load"] = os.getloadavg()[0]  # the host is shared: a pause in the setpoints may be its doing
        gaps = r.get("setpoint_gaps") or {}
        worst = max(gaps.items(), key=lambda kv: kv[1]["max_gap_s"], default=None)
        print(f"  kill:r{k}@2 (applied at {applied} s, lost: {r.get('lost')})  "
              + (r["failed"] if "failed" in r else
                 f"served {len(r['goals_served'])}/{args.goals}, re-plans {len(r['replans'])}, "
                 + (f"its goal to {took[0]['to']} {took[0].get('after_detection_s')} s after detection"
                    if took else "its goal: " + ("none held" if r["assignment"][k] < 0 else "not re-assigned"))
                 + (f", longest setpoint gap {worst[1]['max_gap_s']:.3f} s ({worst[0]})" if worst else "")
                 + (f", errors: {r['errors']}" if r["errors"] else "")
                 + f"  ({r['wall_s']:.0f} s, load {r['load']:.1f})"), flush=True)
    return runs


def goal_add(args) -> dict:
    """A fleet of kinematic robots flies a goal set; `fleet goals add` gives it one more goal."""
    import yaml

    from groundstation.launch import launch

    n = args.robots
    out: dict = {"assignment_ms": [], "taken": 0, "changed": [], "tries": 0, "errors": []}
    help_rc = subprocess.run(FLEET + ["goals", "add", "--help"], capture_output=True).returncode
    if help_rc != 0:
        out["not_built"] = True
        return out
    with tempfile.TemporaryDirectory() as tmp:
        positions = [[3.0 * i, 0.0, 0.0] for i in range(n)]
        autopilot = {"kind": "kinematic", "speed_max": 5.0}
        with launch(tmp, positions, fleet="bench-add", autopilot=autopilot, round_timeout=2.0,
                    barrier_timeout=3.0) as fl, fl.ground_station(watch_state=True) as gs:
            gs.wait_ready()
            for rep in range(args.repeat):
                base_ids = [f"b{rep}-{j}" for j in range(n - 1)]  # one robot left over: it holds
                base_pos = np.array([[3.0 * j, 6.0 + 3.0 * rep, 4.0] for j in range(n - 1)])
                goals = gs.publish_goals(base_ids, base_pos)
                gs.collect(goals, set(fl.cfg.robot_ids), 20.0)
                time.sleep(1.0)  # in flight, and the states name the goals of this set
                before = {r: gs.states[r].goal_id for r in fl.cfg.robot_ids if r in gs.states}
                new_id = f"add{rep}"
                path = Path(tmp) / f"{new_id}.yaml"
                path.write_text(yaml.safe_dump([{"id": new_id, "x": 3.0 * (n - 1), "y": 6.0 + 3.0 * rep,
                                                 "z": 4.0}]))
                proc = subprocess.run(FLEET + ["goals", "add", str(path), "--config", str(fl.config_path),
                                               "--json"], capture_output=True, text=True, timeout=60)
                out["tries"] += 1
                if proc.returncode != 0 or not proc.stdout.strip():
                    out["errors"].append(f"rc {proc.returncode}: {proc.stderr.strip()[-300:]}")
                    continue
                res = json.loads(proc.stdout)
                if res.get("assignment_ms") is not None:
                    out["assignment_ms"].append(res["assignment_ms"])
                rows = {row["robot"]: row.get("goal") for row in res.get("assignment", [])}
                out["taken"] += new_id in rows.values()
                out["changed"].append(sum(1 for r, g in rows.items() if g != new_id and before.get(r) not in (None, g)))
                time.sleep(0.5)
    return out


def reboot_runs(args) -> list[dict]:
    runs = []
    for autopilot in ("px4", "ardupilot"):
        r = demo("--robots", "3", "--seed", str(args.seed), "--autopilot", autopilot, "--fault", "reboot:r1@3")
        r["autopilot"] = autopilot
        rec = next((f for f in r.get("faults", []) if f["kind"] == "reboot"), {})
        print(f"  {autopilot} reboot:r1@3 (silent 4 s): "
              + (r["failed"] if "failed" in r else
                 f"at {rec.get('altitude_m')} m, vehicle back {rec.get('link_back_s')} s, position fresh "
                 f"{rec.get('position_fresh_s')} s after, at its goal again {rec.get('at_goal_again_s')} s after"
                 + (f", errors: {r['errors']}" if r["errors"] else "")), flush=True)
        runs.append(r)
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=6)
    parser.add_argument("--goals", type=int, default=5)
    parser.add_argument("--seed", type=int, default=12)
    parser.add_argument("--repeat", type=int, default=3, help="goals added online")
    parser.add_argument("--quick", action="store_true", help="kill only r0..r2")
    args = parser.parse_args()

    print(f"fleet demo --robots {args.robots} --goals {args.goals} --seed {args.seed} --fault kill:rK@2, every K")
    runs = kill_runs(args, range(3) if args.quick else range(args.robots))
    print("fleet goals add to a flying fleet of kinematic robots")
    add = goal_add(args)
    print("vehicle rebooted in flight")
    reboots = reboot_runs(args)

    ok_runs = [r for r in runs if "failed" not in r]
    replans_seen = any(r["replans"] for r in ok_runs)
    took = [x for r in ok_runs for x in r["reassignments"] if x.get("from") == r["killed"] and x.get("to")]
    held = [r for r in ok_runs if r["assignment"][int(r["killed"][1:])] >= 0]
    lat = [x["after_detection_s"] for x in took if x.get("after_detection_s") is not None]
    free = [next((p["conflict_free"] for p in r["replans"] if p["generation"] == x["generation"]), False)
            for r in ok_runs for x in r["reassignments"] if x.get("from") == r["killed"] and x.get("to")]
    gaps = [g["max_gap_s"] for r in ok_runs for g in r.get("setpoint_gaps", {}).values()]
    served = [(r["killed"], len(r["goals_served"]), not r["goals_unserved"] and r["ok"]) for r in ok_runs]
    fresh = [f.get("position_fresh_s") for r in reboots for f in r.get("faults", []) if f["kind"] == "reboot"]

    rows = []
    if not replans_seen:
        rows.append(("loss in flight -> goal re-assigned, conflict-free (median after detection)", NOT_BUILT,
                     f"<= {TARGET_REPLAN_S:g} s", "n/a"))
    else:
        med = statistics.median(lat) if lat else None
        rows.append(("loss in flight -> goal re-assigned, conflict-free (median after detection)",
                     (f"{med:.3f} s (max {max(lat):.3f} s), {len(took)}/{len(held)} lost goals re-assigned, "
                      f"{sum(free)}/{len(free)} conflict-free") if lat else f"never (0/{len(held)})",
                     f"<= {TARGET_REPLAN_S:g} s",
                     verdict(bool(lat) and med <= TARGET_REPLAN_S and len(took) == len(held) and all(free))))
    if gaps:
        worst = max(gaps)
        rows.append(("unchanged goal: setpoint stream during a re-assignment",
                     f"longest gap {1000 * worst:.0f} ms (>= {1 / worst:.1f} Hz), {len(gaps)} robot-runs",
                     f">= {TARGET_SETPOINT_HZ:g} Hz throughout", verdict(worst <= 1.0 / TARGET_SETPOINT_HZ)))
    else:
        rows.append(("unchanged goal: setpoint stream during a re-assignment", NOT_BUILT if not replans_seen
                     else "n/a (no re-plan left a robot's goal alone)", f">= {TARGET_SETPOINT_HZ:g} Hz", "n/a"))
    all_served = sum(ok for _, _, ok in served)
    rows.append((f"goals served at the end, --robots {args.robots} --goals {args.goals} --fault kill:rK@2",
                 f"all in {all_served}/{len(runs)} runs (" + ", ".join(f"{k}: {n}" for k, n, _ in served)
                 + (f"; {len(runs) - len(ok_runs)} failed" if len(ok_runs) < len(runs) else "") + ")",
                 "all, every K", verdict(all_served == len(runs))))
    if add.get("not_built"):
        rows.append(("goal added online: to assignment", NOT_BUILT, f"<= {TARGET_ADD_S:g} s", "n/a"))
    else:
        ms = add["assignment_ms"]
        rows.append(("goal added online: to assignment (agents: goal set in to last decision)",
                     (f"median {statistics.median(ms):.0f} ms (max {max(ms):.0f} ms), taken {add['taken']}/"
                      f"{add['tries']}, others changed goal: {add['changed']}") if ms else
                     f"none assigned ({'; '.join(add['errors'])[:200]})",
                     f"<= {1000 * TARGET_ADD_S:.0f} ms",
                     verdict(bool(ms) and max(ms) <= 1000 * TARGET_ADD_S and add["taken"] == add["tries"])))
    got = [f for f in fresh if f is not None]
    rows.append(("vehicle rebooted in flight: position fresh after the link returns (px4, ardupilot)",
                 ", ".join("never" if f is None else f"{f:.2f} s" for f in fresh) or "n/a",
                 f"<= {TARGET_FRESH_S:g} s", verdict(bool(fresh) and len(got) == len(fresh)
                                                     and max(got) <= TARGET_FRESH_S)))
    print()
    width = max(len(r[0]) for r in rows)
    print(f"{'figure':<{width}}  {'target':<26} verdict  measured")
    for name, figure, target, v in rows:
        print(f"{name:<{width}}  {target:<26} {v:<8} {figure}")


if __name__ == "__main__":
    main()
