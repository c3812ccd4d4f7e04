"""The ground station: goal files, and `fleet goals send` / `fleet status` / `fleet hold` against agents."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from groundstation.goals import GoalFileError, load_goals
from groundstation.launch import _bindable, _ephemeral_range, free_ports, launch, random_model

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def fleet_cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "fleet.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("name", ["square.yaml", "line.csv", "ring.json"])
def test_example_goal_files_load(name):
    ids, pos = load_goals(CONFIGS / "goals" / name)
    assert len(ids) == 5 and pos.shape == (5, 3) and np.isfinite(pos).all()


@pytest.mark.parametrize("name,text,message", [
    ("g.csv", "id,x,y,w\na,1,2,3\n", "unknown columns ['w']"),
    ("g.csv", "id,x,y\na,1,2\na,3,4\n", "duplicate goal id 'a'"),
    ("g.csv", "id,x,y\na,1,nan\n", "finite"),
    ("g.csv", "id,x\na,1\n", "missing column 'y'"),
    ("g.csv", "id,x,y\na,1\n", "row 2 has 2 fields"),
    ("g.yaml", "goals:\n  - {id: a, x: 1, y: 2, speed: 3}\n", "unknown keys ['speed']"),
    ("g.yaml", "goals:\n  - {id: a, x: 1, y: .inf}\n", "finite"),
    ("g.yaml", "goals: [", "not valid YAML"),
    ("g.json", '{"goals": [{"id": "a", "pos": [1]}]}', "pos must be"),
    ("g.json", '[{"id": "a", "x": 500, "y": 0, "z": 5}]', "outside the fleet geofence"),
    ("g.txt", "a,1,2", "unknown goal file type"),
])
def test_goal_file_errors_are_clear(tmp_path, name, text, message):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(GoalFileError) as e:
        load_goals(path, ((-100, -100, 0), (100, 100, 50)))
    assert message in str(e.value)


def test_cli_refuses_bad_input_with_one_line(tmp_path):
    bad = tmp_path / "g.csv"
    bad.write_text("id,x,y\na,1,2\na,1,2\n")
    out = fleet_cli("goals", "send", bad, "--config", CONFIGS / "fleet.yaml", "--dry-run")
    assert out.returncode == 2 and "duplicate goal id" in out.stderr and "Traceback" not in out.stderr
    few = tmp_path / "few.csv"
    few.write_text("id,x,y\na,1,2\n")
    out = fleet_cli("goals", "send", few, "--config", CONFIGS / "fleet.yaml", "--dry-run")
    assert out.returncode == 0 and "1 valid goals" in out.stdout and "4 robots will hold" in out.stdout
    out = fleet_cli("goals", "send", CONFIGS / "goals" / "square.yaml", "--config", tmp_path / "nope.yaml")
    assert out.returncode == 2 and "cannot read the fleet config" in out.stderr
    out = fleet_cli("agent", "start", "--config", CONFIGS / "fleet.yaml", "--id", "r9")
    assert out.returncode == 2 and "robot 'r9' is not in the fleet" in out.stderr
    out = fleet_cli("hold", "--config", CONFIGS / "fleet.yaml")
    assert out.returncode == 2 and "--robot ID" in out.stderr
    out = fleet_cli("goals", "send", CONFIGS / "goals" / "square.yaml", "--config", CONFIGS / "fleet.yaml",
                    "--dry-run")
    assert out.returncode == 0 and "5 valid goals" in out.stdout


def test_goals_send_status_and_commands_against_running_agents(tmp_path):
    model = random_model(tmp_path / "model.npz")
    positions = [[-10, -10, 0], [-5, -10, 0], [0, -10, 0], [5, -10, 0], [10, -10, 0]]
    geofence = {"min": [-50, -50, 0], "max": [50, 50, 30]}
    with launch(tmp_path / "fleet", positions, model=model, geofence=geofence, round_timeout=2.0,
                start=["r0", "r1", "r2", "r3"], wait=False) as fl:
        # r4 as a drone starts it, through the command line (the launcher starts the daemon directly).
        with open(tmp_path / "r4.log", "wb") as log:
            fl.procs["r4"] = subprocess.Popen([sys.executable, "-m", "fleet.cli", "agent", "start", "--config",
                                               str(fl.config_path), "--id", "r4"], stdout=log,
                                              stderr=subprocess.STDOUT, start_new_session=True)
        fl.wait_ready()
        out = fleet_cli("goals", "send", CONFIGS / "goals" / "square.yaml", "--config", fl.config_path, "--json")
        assert out.returncode == 0, out.stderr
        result = json.loads(out.stdout)
        assert result["decided"] == 5 and not result["missing"]
        assert {r["goal"] for r in result["assignment"]} <= {"north", "east", "south", "west", "centre"}
        assert result["optimal_cost"] <= result["total_cost"] + 1e-9
        if not result["conflicts"]:
            assert result["gap_percent"] >= -1e-9
        table = fleet_cli("goals", "send", CONFIGS / "goals" / "line.csv", "--config", fl.config_path)
        assert table.returncode == 0 and "optimum" in table.stdout and "at decision time" in table.stdout
        out = fleet_cli("hold", "--robot", "r1", "--config", fl.config_path)
        assert out.returncode == 0 and "hold carried out by r1" in out.stdout, out.stderr
        status = fleet_cli("status", "--config", fl.config_path, "--json")
        assert status.returncode == 0, status.stderr
        rows = {r["robot"]: r for r in json.loads(status.stdout)}
        assert all(rows[r]["alive"] for r in rows)
        assert rows["r1"]["status"] == "holding"
        assert rows["r0"]["status"] == "flying" and rows["r0"]["goal"] in {"p1", "p2", "p3", "p4", "p5"}
        pretty = fleet_cli("status", "--config", fl.config_path)
        assert pretty.returncode == 0 and "fleet status" in pretty.stdout
        fl.kill("r4")
        out = fleet_cli("goals", "send", CONFIGS / "goals" / "ring.json", "--config", fl.config_path, "--json",
                        "--ready-timeout", "1")
        result = json.loads(out.stdout)
        assert result["missing"] == {"r4": "not running"} and result["decided"] == 4


def test_conflict_left_by_a_split_graph_is_settled_in_flight(tmp_path):
    """Two robots 30 m apart with an 8 m radio cannot hear each other at decision time; their costs are
    the same, so they pick the same goal. Flying (kinematic vehicles), they come into range and the
    greedy rule settles it: a tie, so r0 (lower index) keeps it and r1 takes the other goal."""
    model = random_model(tmp_path / "model.npz")
    goals = tmp_path / "goals.yaml"
    goals.write_text("goals:\n  - {id: near, x: 0, y: 0, z: 5}\n  - {id: far, x: 0, y: 40, z: 5}\n")
    with launch(tmp_path / "fleet", [[-15, 0, 0], [15, 0, 0]], model=model, round_timeout=2.0,
                neighbours={"mode": "range", "range": 8.0}, autopilot={"kind": "kinematic", "speed_max": 10.0}) as fl:
        out = fleet_cli("goals", "send", goals, "--config", fl.config_path, "--json", "--follow", "40")
        assert out.returncode == 0, out.stderr
        result = json.loads(out.stdout)
        decided = {r["robot"]: r["goal"] for r in result["assignment"]}
        assert decided["r0"] == decided["r1"] and list(result["conflicts"].values()) == [["r0", "r1"]], result
        other = {"near", "far"} - {decided["r0"]}
        assert result["settled_in_flight"] == {"r1": {"from": decided["r0"], "to": other.pop()}}, result
        assert result["conflicts_now"] == {}
        # E % of the goals flown (after settling), beside E % at decision time, against the optimum.
        goals_pos = {"near": (0.0, 0.0), "far": (0.0, 40.0)}
        flown = {r["robot"]: r.get("goal_now", r["goal"]) for r in result["assignment"]}
        pos = {r["robot"]: r["position"][:2] for r in result["assignment"]}

        def cost(robot, goal):
            return float(np.sum((np.array(pos[robot]) - goals_pos[goal]) ** 2))

        best = min(cost("r0", "near") + cost("r1", "far"), cost("r0", "far") + cost("r1", "near"))
        got = cost("r0", flown["r0"]) + cost("r1", flown["r1"])
        assert result["optimal_cost"] == pytest.approx(best, abs=1e-2)
        assert result["flown_cost"] == pytest.approx(got, abs=1e-2)
        assert result["gap_percent"] == pytest.approx(100 * (got - best) / best, abs=1e-2)
        assert result["decision_gap_percent"] is not None
        status = fleet_cli("status", "--config", fl.config_path, "--json")
        rows = {r["robot"]: r for r in json.loads(status.stdout)}
        assert {rows["r0"]["goal"], rows["r1"]["goal"]} == {"near", "far"}, rows
        assert rows["r0"]["goal"] == decided["r0"] and rows["r1"]["status"] == "flying"
    assert "gave goal" in fl.log("r1") and "gave goal" not in fl.log("r0")


def test_free_ports_are_distinct_bindable_and_never_ephemeral():
    # An ephemeral port can be handed to another agent's outgoing connection before ours binds it.
    import socket

    low, high = _ephemeral_range()
    ports = free_ports(60)
    assert len(set(ports)) == 60 and all(p < low for p in ports)
    held = socket.socket()
    held.bind(("127.0.0.1", ports[0]))
    held.listen()
    with held:
        assert not _bindable(ports[0])  # so a port a listener holds is never given out
    assert _bindable(ports[0])


def test_fleet_config_takes_one_autopilot_per_robot(tmp_path):
    from agent import config as fleet_config
    from fleet.errors import FleetError
    from groundstation.launch import write_fleet_config

    link = {"kind": "mavlink", "url": "udpin:127.0.0.1:14541", "system_id": 2}
    path = write_fleet_config(tmp_path, [[0, 0, 0], [5, 0, 0], [9, 1, 0]], rounds=5,
                              autopilot=["static", link, {"kind": "kinematic", "speed_max": 3.0}])
    cfg = fleet_config.load(path)
    assert cfg.rounds == 5
    assert [r.autopilot for r in cfg.robots] == [
        {"kind": "static", "position": [0.0, 0.0, 0.0]}, link,
        {"kind": "kinematic", "speed_max": 3.0, "start_position": [9.0, 1.0, 0.0]}]
    with pytest.raises(FleetError, match="one entry per robot"):
        write_fleet_config(tmp_path, [[0, 0, 0]], autopilot=["static", "static"])


# ---------------------------------------------------------------------------- fleet status: the vehicles


def _state(status: str, autopilot: dict, error: str | None = None):
    from fleet import wire

    info = {"autopilot": autopilot, "counters": {}, "timings": {}}
    if error is not None:
        info["error"] = error
    return wire.State("test", "r", 0.0, (1.0, 2.0, 3.0), status, "m1", 0, "g0", info)


def test_status_rows_show_each_vehicle_state_with_its_reason():
    """`fleet status` from the autopilot status the agents publish (info["autopilot"]) and their own
    error (info["error"]): at goal, link lost, failsafe taken, landed, disarmed, overridden, each with
    its reason, in the table and the same in --json."""
    from rich.console import Console

    from groundstation.commands import _status_table, status_row

    cases = {
        "r0": _state("flying", {"state": "at_goal", "reason": "arrived: within 0.5 m of the goal", "arrived": True,
                                "health": "ok", "health_reason": None}),
        "r1": _state("flying", {"state": "link_lost", "arrived": True, "health": "degraded",
                                "reason": "autopilot link lost: no message from system 2 for 3.1 s; failsafe "
                                          "action hold",
                                "health_reason": "autopilot link lost: nothing from system 2 for 3.1 s (lost after "
                                                 "link_lost_grace_s 5 s more)",
                                "failsafe_reason": "autopilot link lost", "failsafe_action": "hold",
                                "failsafe_at": 1.0, "failsafe_sent": True}),
        "r2": _state("flying", {"state": "failsafe", "reason": "failsafe land after: ArduPilot (system 3) did not "
                                "reach the takeoff altitude 5 m within 60 s (at 0.4 m)", "health": "lost",
                                "health_reason": "ArduPilot (system 3) did not reach the takeoff altitude 5 m within "
                                                 "60 s (at 0.4 m); made safe: land",
                                "failsafe_reason": "ArduPilot (system 3) did not reach the takeoff altitude 5 m "
                                                   "within 60 s (at 0.4 m)", "failsafe_action": "land"}),
        "r3": _state("flying", {"state": "landed", "reason": "landed and disarmed after landing (LAND)",
                                "health": "ok"}),
        "r4": _state("flying", {"state": "disarmed", "reason": "PX4 (system 5) disarmed during at_goal (it says: "
                                "'Disarmed: kill switch')", "health": "lost", "arrived": True}),
        "r5": _state("flying", {"state": "overridden", "reason": "the vehicle left GUIDED for ALT_HOLD, not at the "
                                "agent's request", "health": "lost"}),
        "r6": _state("autopilot_error", {"state": "error", "error": "no heartbeat from an autopilot with system id 7",
                                         "reason": "no heartbeat from an autopilot with system id 7"},
                     error="the autopilot link did not start: no heartbeat from an autopilot with system id 7"),
        "r7": _state("flying", {"link": "static", "mode": "go_to", "health": "ok"}),  # no vehicle state at all
    }
    rows = [status_row(rid, st, True, 0.0, 0.5) for rid, st in cases.items()] + [status_row("r8", None, False, 0, 0)]
    by = {r["robot"]: r for r in rows}
    assert by["r0"]["vehicle"] == "at_goal" and by["r0"]["arrived"] is True and by["r0"]["health"] == "ok"
    assert by["r1"]["vehicle"] == "link_lost" and by["r1"]["failsafe"]["action"] == "hold"
    assert by["r1"]["health"] == "degraded" and "link_lost_grace_s" in by["r1"]["health_reason"]
    assert by["r2"]["failsafe"]["reason"].startswith("ArduPilot (system 3) did not reach")
    assert by["r6"]["error"].startswith("the autopilot link did not start") and by["r6"]["vehicle"] == "error"
    assert by["r7"]["vehicle"] is None and by["r8"] == {"robot": "r8", "alive": False}
    printed = {r["robot"]: r for r in json.loads(json.dumps(rows))}  # --json prints these rows
    assert printed["r1"]["failsafe"] == by["r1"]["failsafe"] and printed["r4"]["vehicle_reason"] == by["r4"][
        "vehicle_reason"]
    console = Console(record=True, width=250)
    console.print(_status_table(rows))
    text = console.export_text()
    for line in ("r0: vehicle at_goal: arrived: within 0.5 m of the goal",
                 "r1: vehicle link_lost: autopilot link lost: no message from system 2 for 3.1 s",
                 "r1: health degraded: autopilot link lost",
                 "r2: vehicle failsafe: failsafe land after: ArduPilot (system 3) did not reach",
                 "r2: health lost: ArduPilot (system 3) did not reach the takeoff altitude 5 m within 60 s (at 0.4 m); "
                 "made safe: land",
                 "r3: vehicle landed: landed and disarmed after landing (LAND)",
                 "r4: vehicle disarmed: PX4 (system 5) disarmed during at_goal (it says: 'Disarmed: kill switch')",
                 "r5: vehicle overridden: the vehicle left GUIDED for ALT_HOLD, not at the agent's request",
                 "r6: the autopilot link did not start"):
        assert line in text, f"{line!r} not in:\n{text}"
    assert "failsafe land" in text and "disarmed (arrived)" in text


def test_fleet_status_shows_a_real_vehicle_at_its_goal_then_its_link_lost(tmp_path):
    """End to end: an agent flying a simulated PX4 over MAVLink; `fleet status --json` and the table show
    what its autopilot link says, with the reason, soon after it happens."""
    import time

    from agent.vehicle_sim import DEFAULT_HOME, SimVehicle

    sim = SimVehicle(autopilot="px4", url="udpin:127.0.0.1:0", speed=10.0, climb_speed=6.0, heartbeat_hz=5.0).start()
    link = {"kind": "mavlink", "url": sim.agent_url, "system_id": 1, "origin": list(DEFAULT_HOME),
            "home_offset": [0.0, 0.0, 0.0], "offboard_prestream": 0.3, "takeoff_alt": 2.0, "speed_max": 10.0,
            "link_timeout": 1.5, "link_lost_grace_s": 1.0, "goal_tolerance": 0.3}
    goals = tmp_path / "goals.yaml"
    goals.write_text("goals:\n  - {id: g0, x: 3, y: 2, z: 3}\n")

    def rows():
        out = fleet_cli("status", "--config", fl.config_path, "--json", "--for", "0.5")
        assert out.returncode == 0, out.stderr
        return {r["robot"]: r for r in json.loads(out.stdout)}

    def poll(predicate, what, timeout=40.0):
        deadline = time.monotonic() + timeout
        while True:
            row = rows()["r0"]
            if predicate(row):
                return row
            assert time.monotonic() < deadline, f"timed out waiting for {what}: {row}"

    try:
        with launch(tmp_path / "fleet", [[0, 0, 0]], model=random_model(tmp_path / "model.npz"), autopilot=link,
                    geofence={"min": [-50, -50, 0], "max": [50, 50, 30]}) as fl:
            poll(lambda r: r.get("health") == "ok", "the vehicle connected")
            out = fleet_cli("goals", "send", goals, "--config", fl.config_path, "--json")
            assert out.returncode == 0, out.stderr
            row = poll(lambda r: r.get("vehicle") == "at_goal", "at_goal")
            assert row["arrived"] is True and row["vehicle_reason"].startswith("arrived: within 0.3 m")
            sim.drop_link(60.0)
            dropped = time.monotonic()
            row = poll(lambda r: r.get("vehicle") == "link_lost", "link_lost")
            print(f"\nlink_lost shown by fleet status {time.monotonic() - dropped:.2f} s after the radio went out "
                  f"(link_timeout 1.5 s, plus the status command's own start and --for 0.5 s)")
            assert "autopilot link lost: no message from system 1" in row["vehicle_reason"]
            assert row["failsafe"]["reason"] == "autopilot link lost" and row["failsafe"]["action"] == "hold"
            row = poll(lambda r: r.get("health") == "lost", "lost after the grace")
            assert "link_lost_grace_s 1 s passed" in row["health_reason"]
            table = fleet_cli("status", "--config", fl.config_path, "--for", "0.5", "--json")
            assert table.returncode == 0
            pretty = fleet_cli("status", "--config", fl.config_path, "--for", "0.5")
            assert "r0: vehicle link_lost: autopilot link lost" in pretty.stdout.replace("\n", " ") or \
                "vehicle link_lost" in pretty.stdout, pretty.stdout
    finally:
        sim.stop()
