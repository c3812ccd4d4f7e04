"""The demo's simulated vehicles in a process of their own (agent.vehicle_host): an agent's autopilot
link flies one over real MAVLink, and the demo reads it as it read an in-process SimVehicle."""

from __future__ import annotations

import os
import subprocess
import time

import numpy as np
import pytest
from mavlink_rig import FAST_LINK, FAST_SIM, wait_until

from agent.autopilot import MavlinkAutopilot
from agent.vehicle_host import VehicleHost
from agent.vehicle_sim import DEFAULT_HOME, SimError, sim_home
from groundstation.launch import lower_priority


def test_a_hosted_vehicle_flies_reboots_and_stops_with_its_process():
    configs = [{"autopilot": "px4", "instance": 0, "url": "udpin:127.0.0.1:0", "home": DEFAULT_HOME, **FAST_SIM},
               {"autopilot": "ardupilot", "instance": 1, "url": "tcpin:127.0.0.1:0",
                "home": sim_home(DEFAULT_HOME, (10.0, 0.0, 0.0)), "start_ned": (0.0, 0.0, 0.0), **FAST_SIM}]
    host = VehicleHost(configs)
    child = host._proc
    try:
        px4, ardu = host.vehicles
        assert child.pid != os.getpid() and child.poll() is None
        assert (px4.system_id, ardu.system_id) == (1, 2) and px4.config.home == DEFAULT_HOME
        assert px4.agent_url.startswith("udpout:127.0.0.1:") and ardu.agent_url.startswith("tcp:127.0.0.1:")
        np.testing.assert_allclose(px4.position_ned, [0.0, 0.0, 0.0])
        assert px4.setpoint_times() == [] and px4.events("booted") == []
        ap = MavlinkAutopilot({"url": px4.agent_url, "system_id": px4.system_id, "origin": list(DEFAULT_HOME),
                               "home_offset": [0.0, 0.0, 0.0], **FAST_LINK})
        ap.start()
        try:
            ap.go_to([3.0, 4.0, 2.0])  # east, north, up
            wait_until(lambda: ap.status()["state"] == "at_goal", "the hosted vehicle at its goal", status=ap.status)
        finally:
            ap.close()
        # Where the vehicle truly is (its own NED: north 4, east 3, down -2), from the other process.
        np.testing.assert_allclose(px4.position_ned, [4.0, 3.0, -2.0], atol=0.35)
        times = px4.setpoint_times()
        assert len(times) > 10 and times == sorted(times) and times[-1] <= time.monotonic()
        kinds = {e.kind for e in px4.events()}
        assert {"setpoint_first", "armed", "mode"} <= kinds, kinds
        before = time.monotonic()
        px4.reboot(0.2)
        wait_until(lambda: px4.events("booted"), "the reboot's boot event")
        assert px4.events("booted")[0].t >= before  # one clock: the host's events compare with ours
        with pytest.raises(SimError, match="index"):
            host.call("reboot", index=7, seconds=1.0)  # said by the child, which goes on
        assert ardu.position_ned.shape == (3,)
    finally:
        host.stop()
    assert child.returncode == 0
    host.stop()  # twice: nothing left to do


def hosts_running() -> list[int]:
    """Our child processes that are vehicle hosts."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            ppid = int(open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[1])
            cmd = open(f"/proc/{pid}/cmdline").read()
        except OSError:
            continue
        if ppid == os.getpid() and "agent.vehicle_host" in cmd:
            found.append(int(pid))
    return found


def test_a_vehicle_that_cannot_start_is_a_clear_error_and_leaves_no_process():
    with pytest.raises(SimError, match="unknown simulator option"):
        VehicleHost([{"autopilot": "px4", "url": "udpin:127.0.0.1:0", "wings": 2}])
    assert hosts_running() == []


def test_the_host_exits_when_the_demo_goes():
    """A demo killed without its clean-up closes the pipe: the vehicles stop, the process ends."""
    host = VehicleHost([{"autopilot": "px4", "url": "udpin:127.0.0.1:0"}])
    child = host._proc
    child.stdin.close()
    assert child.wait(20) == 0
    host._stopped = True
    child.stdout.close()


def test_lower_priority_sets_the_niceness_and_the_session_group():
    proc = subprocess.Popen(["sleep", "30"], start_new_session=True)
    try:
        lower_priority(proc.pid, 7)
        assert os.getpriority(os.PRIO_PROCESS, proc.pid) == 7
        enabled = "/proc/sys/kernel/sched_autogroup_enabled"
        if os.path.exists(enabled) and open(enabled).read().strip() == "1":  # where sessions are weighed alike
            assert open(f"/proc/{proc.pid}/autogroup").read().split()[-1] == "7"
    finally:
        proc.kill()
        proc.wait()
