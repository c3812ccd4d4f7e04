"""Simulated vehicles in a process of their own, driven from another (`fleet demo`).

Each built-in vehicle of the demo is an `agent.vehicle_sim.SimVehicle` thread. In the demo's own
process they shared its interpreter lock with the ground station: at 50 vehicles on two cores the
station heard the agents' decisions 60-250 s after they were made (the agents decided in 14-21 s;
the first decision reached the station 7 s late, and its queries took 7-14 s), and 2 of 3 runs ended
without every drone at its goal. With the same 50 vehicles in another process every decision reached
the station within 0.2 s. So the demo starts them here: `VehicleHost` runs `python -m
agent.vehicle_host` and speaks to it over its stdin / stdout, one JSON object a line, one request at
a time; `HostedVehicle` is the part of SimVehicle the demo reads (where the vehicle truly is, its
reboot fault, its events and setpoint times). The child stops its vehicles and exits when its stdin
closes, so a demo that dies leaves no vehicle behind.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import threading
import time

import numpy as np

from agent.vehicle_sim import SimError, SimEvent, SimVehicle, SimVehicleConfig

POSITIONS_MAX_AGE_S = 0.05  # one request answers for every vehicle's position this long


class VehicleHost:
    """The vehicles of `configs` (SimVehicleConfig keyword options, one dict each) in a child process.
    `vehicles` are their HostedVehicle stand-ins; `stop()` ends them all (safe to call twice)."""

    def __init__(self, configs: list[dict], start_timeout: float = 60.0):
        self._lock = threading.Lock()
        self._proc = subprocess.Popen([sys.executable, "-m", "agent.vehicle_host"], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, text=True, bufsize=1)
        self._positions: tuple[float, np.ndarray] | None = None
        self._stopped = False
        try:
            started = self.call("start", configs=configs, timeout=start_timeout)
        except BaseException:
            self.stop()
            raise
        self.vehicles = [HostedVehicle(self, i, SimVehicleConfig(**{**c, "system_id": s["system_id"]}), s["agent_url"])
                         for i, (c, s) in enumerate(zip(configs, started, strict=True))]

    def call(self, op: str, timeout: float = 30.0, **args):
        """One request and its answer; SimError when the child says it failed or has gone."""
        with self._lock:
            if self._proc.poll() is not None:
                raise SimError(f"the simulated vehicles' process has ended (exit code {self._proc.returncode})")
            try:
                self._proc.stdin.write(json.dumps({"op": op, **args}) + "\n")
                self._proc.stdin.flush()
                line = _read_line(self._proc, timeout)
            except (OSError, ValueError) as exc:
                raise SimError(f"the simulated vehicles' process does not answer: {exc}") from None
        answer = json.loads(line)
        if "error" in answer:
            raise SimError(answer["error"])
        return answer["result"]

    def position(self, index: int) -> np.ndarray:
        now = time.monotonic()
        cached = self._positions
        if cached is None or now - cached[0] > POSITIONS_MAX_AGE_S:
            cached = (now, np.asarray(self.call("positions"), dtype=float))
            self._positions = cached
        return cached[1][index].copy()

    def stop(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        try:
            if self._proc.poll() is None:
                self.call("stop", timeout=15.0)
        except SimError:
            pass
        finally:
            try:
                self._proc.stdin.close()
            except OSError:
                pass
            try:
                self._proc.wait(10.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            self._proc.stdout.close()


class HostedVehicle:
    """One vehicle of a VehicleHost, read like a SimVehicle."""

    def __init__(self, host: VehicleHost, index: int, config: SimVehicleConfig, agent_url: str):
        self._host, self._index = host, index
        self.config = config
        self.system_id = int(config.system_id)
        self.agent_url = agent_url

    @property
    def position_ned(self) -> np.ndarray:
        return self._host.position(self._index)

    def reboot(self, seconds: float) -> None:
        self._host.call("reboot", index=self._index, seconds=float(seconds))

    def events(self, kind: str | None = None) -> list[SimEvent]:
        return [SimEvent(e["t"], e["kind"], e["detail"])
                for e in self._host.call("events", index=self._index, kind=kind)]

    def setpoint_times(self) -> list[float]:
        return self._host.call("setpoint_times", index=self._index)

    def stop(self) -> None:
        """Stops the whole host: the demo stops its vehicles together (the host's stop is idempotent)."""
        self._host.stop()


def _read_line(proc: subprocess.Popen, timeout: float) -> str:
    """The child's next line, or ValueError after `timeout` s (a child that hangs must not hang us)."""
    if not select.select([proc.stdout], [], [], timeout)[0]:
        raise ValueError(f"no answer within {timeout:.0f} s")
    line = proc.stdout.readline()
    if not line:
        raise ValueError("it closed its output")
    return line


def _plain(value):
    """json.dumps's fallback for what an event's detail may hold: numpy arrays and scalars."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON")


def _serve(vehicles: list[SimVehicle], request: dict):
    op = request["op"]
    if op == "start":
        for options in request["configs"]:
            vehicles.append(SimVehicle(**options).start())
        return [{"agent_url": v.agent_url, "system_id": v.system_id} for v in vehicles]
    if op == "positions":
        return [v.position_ned.tolist() for v in vehicles]
    vehicle = vehicles[int(request["index"])]
    if op == "reboot":
        vehicle.reboot(float(request["seconds"]))
        return None
    if op == "events":
        return [{"t": e.t, "kind": e.kind, "detail": e.detail} for e in vehicle.events(request["kind"])]
    if op == "setpoint_times":
        return vehicle.setpoint_times()
    raise SimError(f"unknown request {op!r}")


def main() -> None:
    # Ctrl-C reaches the whole process group: the demo stops us (its stdin closes), in its own time.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    vehicles: list[SimVehicle] = []
    out = os.fdopen(os.dup(sys.stdout.fileno()), "w")  # the answers; anything printed goes to stderr
    sys.stdout = sys.stderr
    try:
        for line in sys.stdin:
            request = json.loads(line)
            if request.get("op") == "stop":
                break
            try:
                answer = {"result": _serve(vehicles, request)}
            except Exception as exc:  # a vehicle that cannot start (port in use), a bad index: said, not raised
                answer = {"error": str(exc) or type(exc).__name__}
            out.write(json.dumps(answer, default=_plain) + "\n")
            out.flush()
    finally:
        for v in vehicles:
            v.stop()
    try:
        out.write(json.dumps({"result": None}) + "\n")
        out.flush()
    except OSError:  # the demo closed our output first
        pass


if __name__ == "__main__":
    main()
