"""`fleet demo` end to end: real vehicles simulators over MAVLink, real agent processes, real Zenoh.

The demo's assignment must be what `fleet assign` computes on the instance it saved (same model),
every drone must reach its goal, and a user mistake must be one line, never a traceback.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fleet.errors import FleetError
from fleet.instances import hungarian, load
from fleet.methods.dgnn_robot import DEFAULT_DECODE_HOPS
from fleet.metrics import gap_percent
from groundstation.demo import ARDUPILOT_SITL_HOME, agent_costs, costs_match, parse_faults, vehicle_urls
from groundstation.launch import free_ports, random_model

L = 5
FLEET = [sys.executable, "-m", "fleet.cli"]


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return random_model(tmp_path_factory.mktemp("model") / "model.npz")


def run_demo(*args, timeout=240, rc=0):
    proc = subprocess.run(FLEET + ["demo", "--json", *args], capture_output=True, text=True, timeout=timeout)
    lines = [line for line in proc.stdout.splitlines() if line.strip()]
    # On a failed run the reason is in the JSON's errors (stdout), not on stderr.
    why = json.loads(lines[-1]).get("errors") if lines and lines[-1].startswith("{") else proc.stdout[-2000:]
    assert proc.returncode == rc, (proc.stderr[-3000:], why)
    assert len(lines) == 1, proc.stdout  # one JSON object, nothing else on stdout
    return json.loads(lines[0])


def agents_running(workdir: Path) -> list[int]:
    """Pids of processes whose command line names this demo's fleet config."""
    needle = str(workdir / "fleet.yaml").encode()
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if needle in (entry / "cmdline").read_bytes():
                    pids.append(int(entry.name))
            except OSError:
                pass
    return pids


def decided(workdir: Path) -> bool:
    """Some agent has decided its goal (the daemon logs "mission ...: goal ... (dgnn choice ...)")."""
    return any(" choice " in log.read_text(errors="replace") for log in (workdir / "logs").glob("*.log"))


def test_demo_equals_fleet_assign_and_every_drone_arrives(tmp_path, model):
    inst_path = tmp_path / "demo.npz"
    result = run_demo("--robots", "5", "--method", "dgnn", "--rounds", str(L), "--seed", "7", "--speed", "10",
                      "--checkpoint", str(model), "--save-instance", str(inst_path))
    n = 5
    assert result["round_timeouts"] == 0, "a round went on without a neighbour: the result is not comparable"
    assert result["costs_match"], "the saved costs are not the ones the agents computed"

    inst = load(inst_path)
    assert inst.costs.shape == (1, n, n) and inst.adjacency.shape == (1, n, n)
    assert inst.robot_pos.shape == (1, n, 3) and inst.goal_pos.shape == (1, n, 3)
    assert np.allclose(inst.robot_pos[0, :, 2], 0.0, atol=0.05)  # on the ground
    assert (inst.goal_pos[0, :, 2] >= 1.0).all()  # at a flight altitude inside the geofence
    pts = np.r_[inst.robot_pos[0, :, :2], inst.goal_pos[0, :, :2]]
    sep = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(2 * n) * 1e9
    assert sep.min() >= 1.0 - 1e-9

    out = tmp_path / "assign.npz"
    subprocess.run(FLEET + ["assign", "--method", "dgnn", "--rounds", str(L), "--in", str(inst_path), "--out", str(out),
                            "--checkpoint", str(model)], check=True, capture_output=True, timeout=120)
    with np.load(out) as batched:
        assert batched["assignment"][0].tolist() == result["assignment"]

    assert result["arrived"] == [True] * n, result["errors"]
    # Conflicts left at decision time were settled on the way: every drone at a goal of its own.
    assert sorted(result["flown_assignment"]) == list(range(n)), result
    assert all(t is not None and t > 0 for t in result["arrival_s"])
    want_gap = gap_percent(inst.costs, np.array([result["assignment"]]), hungarian(inst.costs))[0]
    assert result["decision_gap_percent"] == pytest.approx(want_gap, abs=1e-3)
    # The headline E % is what was flown, after the conflicts were settled in flight.
    costs, rows = inst.costs[0], np.arange(n)
    flown_cost = costs[rows, result["flown_assignment"]].sum()
    best = costs[rows, hungarian(inst.costs)[0]].sum()
    assert result["optimal_cost"] == pytest.approx(best, abs=1e-3)
    assert result["flown_cost"] == pytest.approx(flown_cost, abs=1e-3)
    assert result["gap_percent"] == pytest.approx(100 * (flown_cost - best) / best, abs=1e-3)
    assert result["gap_percent"] >= 0
    assert result["optimal_assignment"] == hungarian(inst.costs)[0].tolist()
    # Exchange 0 rides on the joins, so it can take no time at all once the barrier is past; the
    # L model rounds are followed by the matching decode's exchanges.
    assert len(result["round_ms"]) == L + DEFAULT_DECODE_HOPS and result["round_ms"][0] >= 0
    assert all(ms > 0 for ms in result["round_ms"][1:])
    assert set(result["seconds"]) >= {"start", "ready", "assign", "fly", "total"}
    assert result["seconds"]["total"] >= result["seconds"]["fly"]


def test_demo_flies_ardupilot(tmp_path, model):
    result = run_demo("--robots", "3", "--autopilot", "ardupilot", "--seed", "3", "--speed", "10",
                      "--checkpoint", str(model), "--workdir", str(tmp_path / "run"))
    assert result["autopilot"] == "ardupilot"
    assert result["arrived"] == [True] * 3, result["errors"]
    assert "GUIDED" in (tmp_path / "run" / "logs" / "r0.log").read_text()


@pytest.mark.parametrize("args,message", [
    (["--robots", "1"], "--robots"),
    (["--autopilot", "foo"], "--autopilot"),
    (["--save-instance", "out.txt"], ".npz"),
    (["--method", "dgnn", "--rounds", "3"], "L = 5"),
    (["--fault", "kill:r3"], "kill:rK@T"),
    (["--robots", "3", "--fault", "stop:r7@1+2"], "no robot 'r7'"),
    (["--robots", "3", "--vehicles", "tcp:127.0.0.1:5760,tcp:127.0.0.1:5770"], "2 vehicle URL(s) for 3 robots"),
])
def test_bad_option_is_one_clear_line(tmp_path, model, args, message):
    proc = subprocess.run(FLEET + ["demo", "--checkpoint", str(model), *args], capture_output=True, text=True,
                          timeout=60, cwd=tmp_path)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], proc.stderr


def test_sigterm_stops_agents_and_vehicles(tmp_path, model):
    workdir = tmp_path / "run"
    # Slow vehicles: the signal comes while they fly.
    # As the `fleet` console script runs it (`python -m fleet.cli` sometimes ends by SIGINT after
    # printing its rc-130 message: CPython's runpy path, see the closing note of session 2).
    console = [sys.executable, "-c", "import sys; from fleet.cli import main; sys.exit(main())"]
    proc = subprocess.Popen(console + ["demo", "--json", "--robots", "3", "--speed", "0.5", "--checkpoint", str(model),
                                     "--workdir", str(workdir)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.monotonic() + 120
        while not decided(workdir):
            assert proc.poll() is None and time.monotonic() < deadline, "the demo did not get to a decision"
            time.sleep(0.2)
        assert agents_running(workdir)
        os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130
    assert "Traceback" not in err and "stopped" in err
    assert agents_running(workdir) == []
    for log in (workdir / "logs").glob("*.log"):
        assert "stopping" in log.read_text()  # each agent left through its SIGTERM handler


def test_saved_costs_are_horizontal_squared_distances():
    robots = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    goals = np.array([[1.0, 0.0, 5.0], [3.0, 2.0, 5.0]])
    flat = ((goals[None, :, :2] - robots[:, None, :2]) ** 2).sum(-1)  # altitude is flown, not priced
    costs = agent_costs(robots, goals)
    assert np.allclose(costs, flat) and costs[0, 0] == 1.0
    assert costs_match(costs, [(0, 0, 1.0), (1, 1, 4.0)])
    assert not costs_match(costs, [(0, 0, 26.0)])


IDS = [f"r{i}" for i in range(6)]


@pytest.mark.parametrize("specs,message", [
    (["kill:r3@"], "expected kill:rK@T"),
    (["boom:r3@1"], "expected one of"),
    (["kill:r9@1"], "no robot 'r9'"),
    (["kill:r1@-0.5"], "must be >= 0"),
    (["kill:r1@1+2"], "a kill lasts"),
    (["stop:r1@1"], "for how long"),
    (["stop:r1@1+0"], "duration must be > 0"),
    (["reboot:r1@nan"], "expected reboot:rK@T[+D]"),
    (["drop:1"], "in [0, 1)"),
    (["drop:0.1", "drop:0.2"], "more than once"),
    (["kill:r1@1", "kill:r1@2"], "kills r1 twice"),
    ([f"kill:{r}@1" for r in IDS], "at least one must survive"),
])
def test_bad_fault_is_one_clear_line(specs, message):
    with pytest.raises(FleetError, match=None) as err:
        parse_faults(specs, IDS)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_faults_parse():
    kill, stop, reboot, short, drop = parse_faults(
        ["kill:r3@2.0", "stop:r5@1.0+3.0", "reboot:r2@3", "reboot:r1@0+1.5", "drop:0.3"], IDS)
    assert (kill.kind, kill.robot, kill.at, kill.duration) == ("kill", "r3", 2.0, None)
    assert (stop.robot, stop.at, stop.end) == ("r5", 1.0, 4.0)
    assert reboot.duration > 3.0  # by default longer than the agents' link_timeout: a real loss
    assert short.duration == 1.5 and drop.rate == 0.3
    with pytest.raises(FleetError, match="built-in simulated vehicles"):
        parse_faults(["reboot:r2@3"], IDS, external=True)


def test_vehicle_urls():
    assert vehicle_urls(["tcp:127.0.0.1:5760+10i"], 3) == [
        ("tcp:127.0.0.1:5760", 1), ("tcp:127.0.0.1:5770", 2), ("tcp:127.0.0.1:5780", 3)]
    assert vehicle_urls(["udpin:0.0.0.0:14540+1i#1"], 2) == [("udpin:0.0.0.0:14540", 1), ("udpin:0.0.0.0:14541", 1)]
    assert vehicle_urls(["udpin:127.0.0.1:14540, udpin:127.0.0.1:14541", "/dev/ttyUSB0,57600#7"], 3) == [
        ("udpin:127.0.0.1:14540", 1), ("udpin:127.0.0.1:14541", 2), ("/dev/ttyUSB0,57600", 7)]
    for values, message in ((["tcp:127.0.0.1:5760"] * 2, "twice"), (["tcp:127.0.0.1:65530+10i"], "65535"),
                            (["ftp:host:1", "tcp:h:2"], "not understood"), (["tcp:h:1#0", "tcp:h:2"], "1..254")):
        with pytest.raises(FleetError, match=message):
            vehicle_urls(values, 2)


def test_kill_in_flight_hands_the_goal_over():
    # 4 robots, 3 goals: one robot holds; r2 flies to a goal of its own (seed 5) and is killed on the way.
    # Everyone hears everyone: how the fleet's methods do on sparse graphs is bench_dynamics' business.
    result = run_demo("--robots", "4", "--goals", "3", "--seed", "5", "--speed", "10", "--comm-range", "100",
                      "--fault", "kill:r2@1")
    assert result["goals"] == 3 and result["lost"] == ["r2"]
    (fault,) = result["faults"]
    assert fault["kind"] == "kill" and fault["robot"] == "r2" and 1.0 <= fault["applied_s"] < 2.0
    assert fault["detected_s"] >= fault["applied_s"] - 0.1  # the ground station saw its token go
    said = {k: result[k] for k in ("assignment", "faults", "replans", "reassignments", "errors", "arrival_s")}
    lost_goal = result["goal_ids"][result["assignment"][2]]
    assert result["assignment"][2] >= 0 and result["arrival_s"][2] is None, "r2 must be killed in flight"
    # The survivors re-planned: someone took r2's goal, conflict-free, soon after the loss was seen.
    assert result["replans"] and all(r["conflict_free"] for r in result["replans"]), said
    assert any("r2" in r["reason"] for r in result["replans"]), said
    took = [r for r in result["reassignments"] if r["from"] == "r2"]
    assert len(took) == 1 and took[0]["goal"] == lost_goal and took[0]["to"] not in (None, "r2"), said
    assert 0 < took[0]["after_detection_s"] < 5.0 and took[0]["latency_s"] >= took[0]["after_detection_s"]
    # Every goal is served at the end, by a live robot.
    assert sorted(result["goals_served"]) == ["g0", "g1", "g2"] and result["goals_unserved"] == [], said
    assert "r2" not in result["goals_served"].values() and result["goals_served"][lost_goal] == took[0]["to"]
    assert result["flown_assignment"][2] == -1 and result["ok"] and result["errors"] == {}, said
    # Robots whose goal the re-plan left alone kept their setpoint stream.
    assert result["setpoint_gaps"] and all(g["max_gap_s"] < 0.5 for g in result["setpoint_gaps"].values())


def test_stop_reboot_and_lossy_radio_are_applied_and_reported():
    # A freeze shorter than the Zenoh lease: nobody sees r1 go. r3's vehicle reboots in flight for 1 s:
    # it lands (disarmed) and its agent flies it to its goal again.
    result = run_demo("--robots", "4", "--seed", "5", "--speed", "10", "--fault", "stop:r1@0.5+1",
                      "--fault", "reboot:r3@1.5+1", "--fault", "drop:0.02")
    drop, stop, reboot = result["faults"]
    said = {k: result[k] for k in ("faults", "replans", "reassignments", "errors", "arrival_s")}
    assert drop == {"kind": "drop", "robot": None, "at_s": 0.0, "rate": 0.02}
    assert stop["robot"] == "r1" and stop["resumed_s"] - stop["applied_s"] == pytest.approx(1.0, abs=0.5), said
    assert reboot["robot"] == "r3" and reboot["link_back_s"] >= reboot["applied_s"] + 0.9, said
    assert reboot["position_fresh_s"] is not None and reboot["position_fresh_s"] >= 0, said
    assert result["lost"] == [] and result["arrived"] == [True] * 4, said
    assert sorted(result["goals_served"]) == ["g0", "g1", "g2", "g3"] and result["ok"], said


def test_a_lossy_radio_costs_repeats_not_rounds():
    """drop:0.1, every agent losing a tenth of what it receives: robots still waiting repeat their
    messages (and a decided robot answers for its join), so almost no exchange goes on without a
    neighbour. Without repeats 8 robots at this rate timed out 37-41 times a mission (session 10)."""
    result = run_demo("--robots", "4", "--seed", "3", "--speed", "10", "--fault", "drop:0.1")
    said = {k: result[k] for k in ("round_timeouts", "resent", "errors", "arrival_s")}
    assert result["ok"] and result["arrived"] == [True] * 4, said
    assert result["resent"] > 0 and result["round_timeouts"] <= 4, said


def test_demo_flies_external_vehicles():
    """--vehicles: the demo starts no simulator; it flies MAVLink endpoints it is given (here simulated
    ArduPilots this test starts on known ports, as SITL would listen), the goals around where they are."""
    from agent.vehicle_sim import SimVehicle, sim_home

    base = free_ports(3, step=10)[0]
    sims = [SimVehicle(autopilot="ardupilot", instance=i, url=f"tcpin:127.0.0.1:{base + 10 * i}",
                       home=sim_home(ARDUPILOT_SITL_HOME, (3.0 * i, 1.0, 0.0)), speed=10.0, climb_speed=6.0).start()
            for i in range(3)]
    try:
        result = run_demo("--robots", "3", "--autopilot", "ardupilot", "--vehicles", f"tcp:127.0.0.1:{base}+10i",
                          "--seed", "2", "--speed", "10", "--goals", "2")
        assert result["vehicles"] == "external" and result["ok"], result["errors"]
        # The robots are where the vehicles are (fleet frame: ArduPilot SITL's home is the origin).
        assert np.allclose(np.array(result["robot_pos"])[:, :2], [[0, 1], [3, 1], [6, 1]], atol=0.05)
        assert len(result["goals_served"]) == 2
        for goal, robot in result["goals_served"].items():
            i, g = int(robot[1:]), result["goal_ids"].index(goal)
            # The vehicle itself is there (its LOCAL_NED, home = where it started).
            assert sims[i].position_ned[2] == pytest.approx(-5.0, abs=0.6)
            assert result["distance_left_m"][i] <= 0.5 and result["flown_assignment"][i] == g
        assert sum(s.setpoints_received > 0 for s in sims) >= 2
    finally:
        for s in sims:
            s.stop()


def test_the_built_in_vehicles_slow_down_only_beyond_ten():
    """The demo's vehicles are threads of one process: up to 10 they run at the simulator's and the
    agents' own rates; beyond, slower, but never below what PX4 needs (2 Hz of setpoints) nor with
    a physics step longer than the arrival tolerance at the demo's speed."""
    from agent.autopilot.config import AutopilotConfig
    from agent.vehicle_sim import SimVehicleConfig
    from groundstation.demo import ARRIVAL_TOLERANCE, sim_offboard_loss_timeout, sim_rates

    sim = SimVehicleConfig()
    for n in (2, 5, 10):
        assert sim_rates(n) == {"physics_hz": sim.physics_hz, "telemetry_hz": sim.telemetry_hz,
                                "setpoint_hz": AutopilotConfig.setpoint_hz}
    for n in (20, 50, 200):
        rates = sim_rates(n)
        assert rates["setpoint_hz"] >= 2.0 and rates["telemetry_hz"] >= 2.0
        assert 5.0 / rates["physics_hz"] <= ARRIVAL_TOLERANCE
    assert sim_rates(50)["physics_hz"] < sim.physics_hz
    # PX4's offboard-loss timeout: its default while the fleet is small, longer only beyond 20.
    assert all(sim_offboard_loss_timeout(n) == sim.offboard_loss_timeout for n in (2, 10, 20))
    assert sim_offboard_loss_timeout(50) > sim.offboard_loss_timeout


def test_a_large_demo_calls_a_vehicle_lost_later_and_a_reboot_still_a_loss(tmp_path):
    """Beyond 20 robots the built-in vehicles share the demo's process with 50 others: the agents
    wait longer before they call a vehicle's link lost, and a reboot's default silence stays past it.
    They publish their states once a second, not four times (the ground station shares that process)."""
    from agent import config as fleet_config
    from agent.autopilot.config import AutopilotConfig
    from groundstation.demo import DemoOptions, autopilot_entry, demo_link_timeout, plan_instance, write_demo_config

    for n, period in ((10, fleet_config.FleetConfig.state_period), (50, 1.0)):
        opts = DemoOptions(robots=n)
        plan = plan_instance(opts, 3)
        links = [(f"udpout:127.0.0.1:{14550 + i}", i + 1) for i in range(n)]
        path = write_demo_config(tmp_path / str(n), opts, plan, links, None, (47.0, 8.0, 400.0))
        assert fleet_config.load(path).state_period == period

    ids = [f"r{i}" for i in range(50)]
    for n, ids_n in ((10, IDS), (50, ids)):
        opts = DemoOptions(robots=n)
        plan = plan_instance(opts, 3)
        entry = autopilot_entry("udpout:127.0.0.1:14550", 1, "px4", opts, plan, (47.0, 8.0, 400.0))
        assert entry["link_timeout"] == demo_link_timeout(n)
        reboot, = parse_faults(["reboot:r2@3"], ids_n)
        assert reboot.duration > entry["link_timeout"]  # a real loss, seen by the agent
    assert demo_link_timeout(10) == AutopilotConfig.link_timeout < demo_link_timeout(50)
    external = autopilot_entry("udpin:0.0.0.0:14540", 1, "px4", DemoOptions(robots=50,
                               vehicles=("udpin:0.0.0.0:14540",)), plan_instance(DemoOptions(robots=50), 3),
                               (47.0, 8.0, 400.0))
    assert "link_timeout" not in external  # a real autopilot keeps the agents' default


def test_a_large_demo_writes_a_longer_zenoh_lease_and_waits_past_it(tmp_path):
    """Up to 20 robots the agents get configs/zenoh-loopback.json5 as it is (3 s lease: a stopped
    agent is seen lost soon); beyond, the file written for them carries a 10 s lease, and the demo
    waits past that lease to see a killed or stopped robot go."""
    import zenoh

    from agent import config as fleet_config
    from agent.transport import zenoh_config
    from groundstation.demo import DemoOptions, detect_wait, plan_instance, write_demo_config

    for n, lease in ((5, 3000), (20, 3000), (30, 10000)):
        opts = DemoOptions(robots=n, method="dhba")
        plan = plan_instance(opts, 7)
        links = [(f"udpout:127.0.0.1:{14000 + i}", i + 1) for i in range(n)]
        path = write_demo_config(tmp_path / str(n), opts, plan, links, None, opts.fleet_origin())
        cfg = fleet_config.load(path)
        zc = zenoh_config(cfg, "r0")
        assert isinstance(zc, zenoh.Config)
        assert json.loads(zc.get_json("transport/link/tx/lease")) == lease
        assert detect_wait(n) > lease / 1000


def test_a_robot_without_a_decision_or_a_position_is_placed_where_its_vehicle_started():
    """Seen at 50 robots: a vehicle lost during the assignment left its robot without a decision and
    its last state without a position, and the demo stopped on a numpy traceback building the
    positions of the instance flown."""
    import types

    from groundstation.demo import Plan, _last_position

    plan = Plan(3, 10.0, np.arange(12.0).reshape(4, 3), np.zeros((4, 3)), 5.0, 10.0)
    done = {"r0": types.SimpleNamespace(position=(1.0, 2.0, 0.5))}
    states = {"r1": types.SimpleNamespace(position=None), "r2": types.SimpleNamespace(position=(3.0, 4.0, 5.0))}
    assert _last_position("r0", 0, done, states, plan) == [1.0, 2.0, 0.5]
    assert _last_position("r1", 1, done, states, plan) == plan.robot_pos[1].tolist()  # no position: its start
    assert _last_position("r2", 2, done, states, plan) == [3.0, 4.0, 5.0]
    assert _last_position("r3", 3, done, states, plan) == plan.robot_pos[3].tolist()  # no state at all
