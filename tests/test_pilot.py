"""A ground station a pilot can rely on (issue 11): ground-station processes that never collide, a
fleet command delivered within a bound, exit codes a script can trust, goal files checked before
anything is sent, one line per user mistake. Real agent processes over real Zenoh on loopback.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from groundstation.launch import free_ports, launch, write_fleet_config

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
SQUARE = CONFIGS / "goals" / "square.yaml"


def fleet_cli(*args, timeout=60, env=None):
    return subprocess.run([sys.executable, "-m", "fleet.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env)


def one_line_error(out, rc=2) -> str:
    """The command failed with exit code `rc` and said why in exactly one line, no traceback."""
    assert "Traceback" not in out.stderr, out.stderr
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode == rc and len(lines) == 1 and lines[0].startswith("error: "), (out.returncode, out.stderr)
    return lines[0]


def fleet_in_process(capfd, monkeypatch, *args) -> subprocess.CompletedProcess:
    """`fleet ARGS` through fleet.cli.main in this process (no Python start-up per case): its exit
    code and what it printed."""
    from fleet import cli

    capfd.readouterr()
    monkeypatch.setattr(sys, "argv", ["fleet", *map(str, args)])
    code = 0
    try:
        cli.main()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out, err = capfd.readouterr()
    return subprocess.CompletedProcess(args, code, out, err)


def port_bound(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def connected(pid: int, port: int) -> bool:
    """Does process `pid` hold an established TCP connection to 127.0.0.1:`port` (from /proc)?"""
    inodes = set()
    try:
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            target = os.readlink(fd)
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
        lines = Path("/proc/net/tcp").read_text().splitlines()[1:] + Path("/proc/net/tcp6").read_text().splitlines()[1:]
    except OSError:
        return False
    for line in lines:
        f = line.split()
        if f[3] == "01" and int(f[2].rsplit(":", 1)[1], 16) == port and f[9] in inodes:  # 01: ESTABLISHED
            return True
    return False


def wait_for(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


POSITIONS = [[-10, -10, 0], [-5, -10, 0], [0, -10, 0], [5, -10, 0], [10, -10, 0]]


def test_land_while_two_status_watch_run_reaches_every_agent_within_a_second(tmp_path):
    with launch(tmp_path / "fleet", POSITIONS, round_timeout=2.0) as fl:
        gs_port = int(fl.cfg.ground_station_listen[0].rsplit(":", 1)[1])
        watch = [subprocess.Popen([sys.executable, "-m", "fleet.cli", "status", "--watch", "--config",
                                   str(fl.config_path)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
                 for _ in range(2)]
        try:
            wait_for(lambda: port_bound(gs_port), 30, "the first `status --watch` to take the listen port")
            agent_port = int(fl.cfg.robot("r0").listen[0].rsplit(":", 1)[1])
            for p in watch:  # both sessions are open (each has a link to r0), not crashed as they used to
                wait_for(lambda p=p: p.poll() is not None or connected(p.pid, agent_port), 30, "a watch's session")
            assert all(p.poll() is None for p in watch), [p.stderr.read() for p in watch if p.poll() is not None]
            # A goal set too, while both watch.
            sent = fleet_cli("goals", "send", SQUARE, "--config", fl.config_path, "--json")
            assert sent.returncode == 0, sent.stderr
            land = fleet_cli("land", "--all", "--config", fl.config_path, "--json")
            assert land.returncode == 0, land.stderr
            result = json.loads(land.stdout)
            assert set(result["delivered"]) == set(fl.cfg.robot_ids) and not result["missing"], result
            assert max(result["delivered"].values()) <= 1.0, result  # the target: every agent within 1 s
            for rid in fl.cfg.robot_ids:
                assert "fleet command land" in fl.log(rid)
            with fl.ground_station(watch_state=True, listen=()) as gs:
                gs.wait(lambda: all(gs.states.get(r) is not None and gs.states[r].status == "landing"
                                    for r in fl.cfg.robot_ids), 10.0)
                assert {r: gs.states[r].status for r in fl.cfg.robot_ids} == dict.fromkeys(fl.cfg.robot_ids, "landing")
            assert all(p.poll() is None for p in watch)
        finally:
            for p in watch:
                if p.poll() is None:
                    p.send_signal(signal.SIGINT)
            for p in watch:
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        assert [p.returncode for p in watch] == [0, 0], [p.stderr.read() for p in watch]


def test_a_command_or_goal_set_nobody_carries_out_fails_in_one_line_within_its_timeout(tmp_path):
    path = write_fleet_config(tmp_path, POSITIONS[:2])  # nobody runs this fleet
    t0 = time.monotonic()
    out = fleet_cli("land", "--all", "--config", path, "--timeout", "1.5")
    elapsed = time.monotonic() - t0
    line = one_line_error(out, rc=1)
    assert "land reached no robot" in line and "r0 (not running)" in line and "r1 (not running)" in line
    assert elapsed < 1.5 + 15  # the timeout, plus starting Python and Zenoh on a loaded machine
    line = one_line_error(fleet_cli("goals", "send", SQUARE, "--config", path, "--ready-timeout", "1"), rc=1)
    assert "no agent of fleet 'test' is running" in line


def _unreachable_mavlink(**extra) -> dict:
    """A MAVLink link to a port where no vehicle answers: the agent sits missions out."""
    return {"kind": "mavlink", "url": f"udpin:127.0.0.1:{free_ports(1)[0]}", "origin": [47.0, 8.0, 400.0],
            "heartbeat_timeout": 600.0, **extra}


def test_goals_send_exit_code_says_whether_every_live_robot_decided(tmp_path):
    # r2 has no vehicle yet: it sits out, so not every live robot decides.
    positions = POSITIONS[:3]
    with launch(tmp_path / "some", positions, round_timeout=2.0,
                autopilot=["static", "static", _unreachable_mavlink()]) as fl:
        out = fleet_cli("goals", "send", SQUARE, "--config", fl.config_path, "--json")
        line = one_line_error(out, rc=1)
        assert "r2 did not decide (sat out)" in line
        result = json.loads(out.stdout)
        assert result["decided"] == 2 and not result["ok"] and result["missing"] == {"r2": "sat out"}
    # No robot has a vehicle: none decides, and the command says so.
    with launch(tmp_path / "none", positions[:2], round_timeout=2.0, autopilot=_unreachable_mavlink()) as fl:
        out = fleet_cli("goals", "send", SQUARE, "--config", fl.config_path)
        line = one_line_error(out, rc=1)
        assert "no robot decided" in line


def test_a_goal_refused_by_a_robot_fails_the_send_and_says_why(tmp_path):
    # The drones' own config gives their autopilots a ceiling of 3 m; the ground station's copy does
    # not know it (a config edited on the drones), so only the robots can refuse the 5 m goals.
    agents = write_fleet_config(tmp_path / "drones", POSITIONS[:2], round_timeout=2.0,
                                autopilot={"kind": "kinematic", "geofence": {"alt_max": 3.0}})
    data = yaml.safe_load(agents.read_text())
    for r in data["robots"]:
        r["autopilot"] = {"kind": "static", "position": r["autopilot"]["start_position"]}
    station = tmp_path / "station.yaml"
    station.write_text(yaml.safe_dump(data))
    with launch(tmp_path / "drones", config=agents):
        out = fleet_cli("goals", "send", SQUARE, "--config", station, "--json")
        line = one_line_error(out, rc=1)
        assert "r0 refused its goal" in line and "r1 refused its goal" in line
        result = json.loads(out.stdout)
        assert set(result["refused"]) == {"r0", "r1"} and result["decided"] == 2
        assert result["gap_percent"] is None and "refused" in result["gap_note"]
        status = fleet_cli("status", "--config", station, "--json")
        rows = {r["robot"]: r for r in json.loads(status.stdout)}
        assert rows["r0"]["status"] == "autopilot_error" and rows["r0"]["error"], rows


def test_the_report_counts_only_the_fleet_members(tmp_path):
    """A robot of another config on the same fleet keys (r2 here) is not in the ground station's report."""
    from agent import config as fleet_config
    from groundstation.goals import load_goals
    from groundstation.station import GroundStation

    with launch(tmp_path / "fleet", POSITIONS[:3], round_timeout=2.0) as fl:
        data = yaml.safe_load(fl.config_path.read_text())
        data["robots"] = data["robots"][:2]
        two = tmp_path / "two.yaml"
        two.write_text(yaml.safe_dump(data))
        cfg = fleet_config.load(two)
        ids, pos = load_goals(SQUARE)
        with GroundStation(cfg, listen=()) as gs:
            gs.wait(lambda: {"r0", "r1"} <= gs.ready, 20)
            goals = gs.publish_goals(ids, pos)
            # The outsider decides too (it runs the other config), but its messages are dropped on arrival.
            assert gs.wait(lambda: {"r0", "r1"} <= set(gs.done[goals.mission]), 20)
            time.sleep(0.5)
            assert "r2" not in gs.done[goals.mission]
            result = gs.collect(goals, {"r0", "r1"}, 5)
        assert result["robots"] == 2 and result["decided"] == 2, result
        assert [r["robot"] for r in result["assignment"]] == ["r0", "r1"]


def _write(path: Path, data: bytes | str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(data, str):
        data = data.encode()
    path.write_bytes(data)
    return path


def _config(tmp_path: Path, name: str, **changes) -> Path:
    data = yaml.safe_load((CONFIGS / "fleet.yaml").read_text())
    data["zenoh"] = str(CONFIGS / "zenoh-loopback.json5")
    for key, value in changes.items():
        if value is None:
            data.pop(key, None)
        else:
            data[key] = value
    return _write(tmp_path / name, yaml.safe_dump(data))


def test_every_user_mistake_is_one_line(tmp_path, capfd, monkeypatch):
    """Each case of issue 11, and the ones found on the way: exit code 2, one line, no traceback,
    and the line names the problem as such."""
    cfg = CONFIGS / "fleet.yaml"
    mavlink = {"kind": "mavlink", "url": "udpin:127.0.0.1:14550", "origin": [47.0, 8.0, 400.0],
               "geofence": {"alt_min": 1.0, "alt_max": 20.0}}
    robots_mav = [dict(r, autopilot=mavlink) for r in yaml.safe_load(cfg.read_text())["robots"]]
    big = tmp_path / "big.csv"
    with open(big, "wb") as f:  # 50 MB without writing them: the check must not read it
        f.truncate(50 << 20)
    cases = [
        # goal files
        ((_write(tmp_path / "bin.yaml", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR"),), "binary file"),
        ((_write(tmp_path / "latin1.csv", "id,x,y,z\ncaf\xe9,1,2,3\n".encode("latin-1")),), "not UTF-8"),
        ((_write(tmp_path / "u16.csv", "id,x,y,z\na,1,2,3\n".encode("utf-16")),), "UTF-16 text (byte-order mark"),
        ((big,), "50.0 MiB; a goal file may be at most"),
        ((_write(tmp_path / "many.csv", "id,x,y,z\n" + "".join(f"g{i},{i % 90 - 45},{i // 90 - 45},5\n"
                                                             for i in range(5000))),), "at most 4096"),
        ((_write(tmp_path / "close.yaml", "goals:\n  - {id: a, x: 0, y: 0, z: 5}\n  - {id: b, x: 0.5, y: 0, z: 5}\n"
                 + "".join(f"  - {{id: c{i}, x: {3 * i}, y: 9, z: 5}}\n" for i in range(4))),),
         "goals a and b are 0.50 m apart"),
        ((_write(tmp_path / "noz.csv", "id,x,y\n" + "".join(f"p{i},{3 * i},0\n" for i in range(5))),
          "--config", _config(tmp_path, "noalt.yaml", default_altitude=None)), "5 goal(s) without z"),
        ((_write(tmp_path / "far.json", json.dumps([{"id": f"g{i}", "x": 60 * i, "y": 0, "z": 5} for i in range(5)])),),
         "outside the fleet geofence"),
        ((_write(tmp_path / "low.csv", "id,x,y,z\n" + "".join(f"p{i},{3 * i},0,0.5\n" for i in range(5))),
          "--config", _config(tmp_path, "mav.yaml", robots=robots_mav)),
         "goal p0: z=0.5 m is below the geofence alt_min 1 m of robot r0's autopilot"),
        # fleet configs
        ((SQUARE, "--config", _config(tmp_path, "p99999.yaml", ground_station={"listen": "tcp/127.0.0.1:99999"})),
         "has port '99999'; a port is a number in 0..65535"),
        ((SQUARE, "--config", _config(tmp_path, "nozenoh.yaml", zenoh="zenoh-nowhere.json5")),
         "no such Zenoh config file"),
        ((SQUARE, "--config", _config(tmp_path, "statik.yaml", robots=[
            dict(r, autopilot={"kind": "statik", "position": [0, 0, 0]}) for r in robots_mav])),
         "unknown autopilot kind 'statik' (kinds: static, kinematic, mavlink)"),
        ((SQUARE, "--config", _write(tmp_path / "binary.yaml", b"\xff\xd8\xff\xe0 JFIF")), "is not UTF-8 text"),
    ]
    for args, message in cases:
        if "--config" not in args:
            args = (*args, "--config", cfg)
        t0 = time.monotonic()
        out = fleet_in_process(capfd, monkeypatch, "goals", "send", *args, "--dry-run")
        line = one_line_error(out)
        assert message in line, (args, line)
        if args[0] == big:  # refused from its size: parsing it took 40 s and 1.7 GB
            assert time.monotonic() - t0 < 5, "the 50 MB file was not refused fast"

    # A port in use (this robot's agent is already running, or another program holds it).
    data = yaml.safe_load(cfg.read_text())
    port = free_ports(1)[0]
    data["robots"][0]["listen"] = f"tcp/127.0.0.1:{port}"
    data["zenoh"] = str(CONFIGS / "zenoh-loopback.json5")
    taken = _write(tmp_path / "taken.yaml", yaml.safe_dump(data))
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
        s.listen()
        line = one_line_error(fleet_cli("agent", "start", "--config", taken, "--id", "r0"))
        assert f"tcp/127.0.0.1:{port} is in use: is agent r0 already running?" in line
    # Port 99999 for an agent, and an endpoint of another machine (the wrong --id for this drone).
    data["robots"][0]["listen"] = "tcp/127.0.0.1:99999"
    line = one_line_error(fleet_cli("agent", "start", "--config", _write(tmp_path / "a.yaml", yaml.safe_dump(data)),
                                    "--id", "r0"))
    assert "port '99999'" in line
    data["robots"][0]["listen"] = "tcp/192.0.2.7:7451"
    line = one_line_error(fleet_cli("agent", "start", "--config", _write(tmp_path / "b.yaml", yaml.safe_dump(data)),
                                    "--id", "r0"))
    assert "this machine has none of the addresses of tcp/192.0.2.7:7451" in line


def test_goal_files_that_are_fine(tmp_path, capfd, monkeypatch):
    """A BOM from a spreadsheet, and goals without z where the config has a default altitude (shown)."""
    bom = _write(tmp_path / "bom.csv", "\ufeffid,x,y,z\n" + "".join(f"p{i},{3 * i},0,4\n" for i in range(5)))
    out = fleet_in_process(capfd, monkeypatch, "goals", "send", bom, "--config", CONFIGS / "fleet.yaml", "--dry-run")
    assert out.returncode == 0 and "5 valid goals" in out.stdout, out.stderr
    noz = _write(tmp_path / "noz.yaml", "goals:\n" + "".join(f"  - {{id: p{i}, x: {3 * i}, y: 0}}\n" for i in range(5)))
    out = fleet_in_process(capfd, monkeypatch, "goals", "send", noz, "--config", CONFIGS / "fleet.yaml", "--dry-run")
    assert out.returncode == 0, out.stderr
    assert "z = 5 m (the fleet config's default_altitude) for 5 goal(s) without z" in out.stderr

    from agent import config as fleet_config
    from groundstation.goals import read_goals

    g = read_goals(noz, fleet_config.load(CONFIGS / "fleet.yaml"))
    assert np.allclose(g.positions[:, 2], 5.0) and g.defaulted == [f"p{i}" for i in range(5)]


def test_a_copied_fleet_config_works_outside_configs(tmp_path, capfd, monkeypatch):
    """configs/fleet.yaml copied elsewhere names zenoh-loopback.json5: the project's file is used, and
    --dry-run says which."""
    copy = tmp_path / "mine" / "fleet.yaml"
    copy.parent.mkdir()
    shutil.copyfile(CONFIGS / "fleet.yaml", copy)
    out = fleet_in_process(capfd, monkeypatch, "goals", "send", SQUARE, "--config", copy, "--dry-run")
    assert out.returncode == 0, out.stderr
    assert f"Zenoh: {CONFIGS / 'zenoh-loopback.json5'}" in out.stdout
    # A file of its own next to the copy wins.
    (copy.parent / "zenoh-loopback.json5").write_text((CONFIGS / "zenoh-loopback.json5").read_text())
    out = fleet_in_process(capfd, monkeypatch, "goals", "send", SQUARE, "--config", copy, "--dry-run")
    assert out.returncode == 0 and f"Zenoh: {copy.parent / 'zenoh-loopback.json5'}" in out.stdout


def test_the_message_size_limit_is_checked_before_publishing(monkeypatch):
    from fleet import wire
    from groundstation.goals import GoalFileError, check_message_size

    ids = [f"goal-{i:04d}" for i in range(100)]
    pos = np.zeros((100, 3))
    check_message_size("f", ids, pos)  # a few kB: fine
    monkeypatch.setattr(wire, "MAX_PAYLOAD", 1000)
    with pytest.raises(GoalFileError, match="the agents accept at most"):
        check_message_size("f", ids, pos)


def test_runtime_needs_no_torch(tmp_path, monkeypatch):
    """The agent, the ground station and the demo run with torch unimportable (as on a drone's
    companion computer installed with `pip install fleet`); a torch command says how to get it."""
    block = tmp_path / "block"
    _write(block / "sitecustomize.py", "import sys\nsys.modules['torch'] = None  # as if not installed\n")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(block), os.environ.get("PYTHONPATH", "")]))
    env = dict(os.environ)
    probe = subprocess.run([sys.executable, "-c", "import agent.daemon, agent.commands, agent.autopilot, "
                            "groundstation.commands, groundstation.demo, groundstation.station, fleet.cli, sys; "
                            "import importlib.util; assert sys.modules['torch'] is None; print('ok')"],
                           capture_output=True, text=True, env=env, timeout=60)
    assert probe.stdout.strip() == "ok", probe.stderr
    line = one_line_error(fleet_cli("train", "--out", tmp_path / "m.npz", "--graphs", "10", "--epochs", "1", env=env))
    assert "needs torch" in line and "pip install 'fleet[learn]'" in line
    # The README's main job: real agents and the ground station (the demo passes the environment on).
    demo = fleet_cli("demo", "--robots", "2", "--speed", "10", "--json", timeout=240, env=env)
    assert demo.returncode == 0, demo.stderr[-2000:]
    assert all(json.loads(demo.stdout)["arrived"])


def test_readme_matches_the_commands_and_the_install():
    import re
    import tomllib

    from typer.testing import CliRunner

    from fleet.cli import app

    root = Path(__file__).resolve().parent.parent
    readme = (root / "README.md").read_text()
    runner = CliRunner()

    def help_of(*cmd) -> str:
        out = runner.invoke(app, [*cmd, "--help"], terminal_width=200)
        assert out.exit_code == 0, (cmd, out.output)
        return out.output

    sentence = re.search(r"`--json` \(one JSON object on stdout\) is on (.+?);", readme, re.S).group(1)
    with_json = re.findall(r"`([a-z][a-z -]*)`", sentence.replace("`/`", "` `"))
    assert {"demo", "goals send", "status", "land", "hold", "rtl", "certs init"} <= set(with_json)
    for name in with_json:
        assert "--json" in help_of(*name.split()), name
    for name in ("land", "hold", "rtl"):
        h = help_of(name)
        assert "--robot" in h and "--all" in h
    assert "--watch" in help_of("status") and "fleet status --watch" in readme
    assert "python -m pip install -e . && fleet demo" in readme
    assert "python -m pip install torch==2.13.0 && python -m pip install -e '.[test]' && python -m pytest" in readme
    for heading in ("### Exit codes", "### Which autopilots move", "### E % and density", "### `fleet train` against"):
        assert heading in readme
    project = tomllib.loads((root / "pyproject.toml").read_text())["project"]
    assert not any(d.split(">")[0].split("=")[0].strip() == "torch" for d in project["dependencies"])
    assert project["optional-dependencies"]["learn"] == ["torch"]  # unpinned: the CPU build installed first wins
    assert "fleet[learn]" in project["optional-dependencies"]["test"]


def test_certs_init_prints_json(tmp_path):
    out = fleet_cli("certs", "init", "--robots", "a,b", "--out", tmp_path / "certs", "--json")
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert Path(got["ca"]).is_file() and set(got["certificates"]) == {"a", "b", "ground-station"}
    assert set(got["signing"]) == {"a", "b", "ground-station"}
    for entry in got["signing"].values():  # the private signing keys are the owner's alone
        assert Path(entry["certificate"]).is_file() and Path(entry["key"]).stat().st_mode & 0o777 == 0o600


def test_a_command_the_agent_refuses_fails_at_once_with_its_reason(tmp_path):
    """An agent that says it refused a command (state info `command`: {id, ok, error}) is reported
    as such right away, not after the timeout. The robot is a bare Zenoh peer speaking the wire format."""
    import threading

    import zenoh

    from agent import config as fleet_config
    from agent.transport import zenoh_config
    from fleet import wire

    path = write_fleet_config(tmp_path, POSITIONS[:1])
    cfg = fleet_config.load(path)
    answer: dict = {}
    stop = threading.Event()

    def on_command(sample):
        cmd = wire.decode(str(sample.key_expr), sample.payload.to_bytes())
        answer["command"] = {"id": cmd.id, "ok": False, "error": "the vehicle is not armed"}

    with zenoh.open(zenoh_config(cfg, "r0")) as session:
        sub = session.declare_subscriber(wire.command_key(cfg.fleet), on_command)
        token = session.liveliness().declare_token(wire.ready_key(cfg.fleet, "r0"))

        def publish_states():
            while not stop.wait(0.1):
                st = wire.State(cfg.fleet, "r0", time.time(), (0.0, 0.0, 0.0), "idle", None, None, None, dict(answer))
                session.put(wire.state_key(cfg.fleet, "r0"), wire.encode(st))

        t = threading.Thread(target=publish_states, daemon=True)
        t.start()
        try:
            out = fleet_cli("land", "--robot", "r0", "--config", path, "--timeout", "30", "--json")
        finally:
            stop.set()
            t.join(5)
            token.undeclare()
            sub.undeclare()
    line = one_line_error(out, rc=1)
    assert "r0 (refused: the vehicle is not armed)" in line
    assert json.loads(out.stdout)["seconds"] < 10  # at once, not the 30 s timeout
