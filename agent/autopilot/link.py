"""``MavlinkAutopilot``: the agent's interface over one MAVLink vehicle. It owns the lifecycle, the goal and
the state reported in ``status()``, the setpoint stream and its supervision, and the worker thread that runs
command sequences; the connection, telemetry and each autopilot's flight mode are plugins beside it."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Mapping

import numpy as np

from agent.autopilot.base import Autopilot, Refused, Superseded, rounded
from agent.autopilot.config import AutopilotConfig, AutopilotError
from agent.autopilot.connection import MavlinkConnection
from agent.autopilot.guided import ArduPilotGuided
from agent.autopilot.offboard import Px4Offboard
from agent.autopilot.protocol import (
    ACTION_STATE,
    FLYING_STATES,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_COMP_ID_AUTOPILOT1,
    MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    MAV_FRAME_LOCAL_NED,
    MODE_STATE,
    MULTICOPTER_TYPES,
    TYPE_MASK_POSITION_ONLY,
)
from agent.autopilot.signing import load_key
from agent.autopilot.telemetry import Telemetry
from agent.frames import VehicleFrame

log = logging.getLogger("fleet.autopilot")


class MavlinkAutopilot(Autopilot):
    """A PX4 or ArduPilot vehicle over MAVLink (pymavlink), spoken to as its companion computer."""

    def __init__(self, config: AutopilotConfig | Mapping):
        cfg = AutopilotConfig.from_dict(config)
        if cfg.origin is None:
            raise AutopilotError("MavlinkAutopilot needs origin [lat, lon, alt] in its config")
        self.config = cfg
        self._lock = threading.RLock()
        self._stop = threading.Event()
        key = load_key(cfg.signing_key) if cfg.signing_key is not None else None
        self.connection = MavlinkConnection(cfg, self._lock, self._stop, signing_key=key)
        del key
        self.connection.on_lost = self._on_link_lost
        self.connection.on_recovered = self._on_link_recovered
        self.telemetry = Telemetry(cfg, self.connection)
        self._fleet = self.telemetry.fleet
        self._flight_modes = {"px4": Px4Offboard(self), "ardupilot": ArduPilotGuided(self)}
        self._requests: queue.Queue = queue.Queue()
        self._threads: list[threading.Thread] = []
        self._started = False
        self._closed = False
        # what we are doing
        self._state = "idle"
        self._error: str | None = None
        self._detail: str | None = None
        self._goal: np.ndarray | None = None
        self._carrot: np.ndarray | None = None  # the setpoint being streamed (fleet ENU)
        self._carrot_target: np.ndarray | None = None  # where the carrot is heading (None: stay on the vehicle)
        self._takeoff_z: float | None = None
        self._streaming = False
        self._stream_paused = False
        self._sent_times: deque = deque(maxlen=256)
        self._setpoints_sent = 0
        self._generation = 0
        self._expected_mode: str | None = None
        self._expected_since = 0.0
        self._expected_confirmed = False
        self._failsafe: dict | None = None

    @property
    def _flight(self):
        """The flight mode plugin for this vehicle (ArduPilot's until the heartbeat says PX4)."""
        return self._flight_modes["px4" if self.connection.kind == "px4" else "ardupilot"]

    # ------------------------------------------------------------ lifecycle

    def start(self) -> None:
        if self._closed:
            raise AutopilotError("this autopilot link was closed; make a new one")
        if self._started:
            return
        cfg = self.config
        conn = self.connection
        self._state = "connecting"
        deadline = time.monotonic() + cfg.heartbeat_timeout
        conn.open(deadline)
        self._started = True
        for name, target in (("tx", self._tx_loop), ("worker", self._worker_loop)):
            thread = threading.Thread(target=target, name=f"autopilot-{cfg.system_id}-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)
        while not conn.vehicle_seen.wait(0.1):
            if time.monotonic() > deadline:
                ignored = ", ".join(f"{n} {what}" for what, n in conn.ignored.items()) or "none"
                refused = conn.refusals.total()
                signing = (f"; signing refused {conn.refusals.describe()} messages: is this key installed on the "
                           "vehicle (fleet mavlink-key install)?" if refused else "")
                self.close()
                raise AutopilotError(f"no heartbeat from an autopilot with system id {cfg.system_id} on {cfg.url} "
                                     f"within {cfg.heartbeat_timeout:g} s (heartbeats ignored: {ignored}){signing}")
        with self._lock:
            kind, vehicle_type = conn.kind, conn.vehicle_type
        if cfg.autopilot != "auto" and kind != cfg.autopilot:
            self.close()
            raise AutopilotError(f"config says autopilot {cfg.autopilot} but system {cfg.system_id} on {cfg.url} "
                                 f"is {kind} (from its heartbeat)")
        if kind == "ardupilot" and vehicle_type not in MULTICOPTER_TYPES:
            self.close()
            raise AutopilotError(f"system {cfg.system_id} is an ArduPilot vehicle of MAV_TYPE {vehicle_type}, "
                                 "not a multicopter: only ArduCopter mode numbers are supported")
        with self._lock:
            self._state = "idle"
        log.info("autopilot link %s: %s system %d connected", cfg.url, kind, cfg.system_id)
        self._requests.put(("telemetry", None, None))

    def close(self) -> None:
        """Stop the threads and close the link (idempotent). Nothing is sent to the vehicle."""
        self._stop.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=3.0)
        self._threads.clear()
        self.connection.close()
        with self._lock:
            self._streaming = False
            if self._state not in ("error",):
                self._state = "closed"
        self._started = False
        self._closed = True

    def pause_setpoints(self, paused: bool = True) -> None:
        """Stop (or resume) sending setpoints without telling anyone: simulates a stalled agent in tests."""
        with self._lock:
            self._stream_paused = paused

    # ------------------------------------------------------------ the interface

    def position_enu(self) -> np.ndarray | None:
        with self._lock:
            return self.telemetry.position_enu()

    def go_to(self, goal_enu: np.ndarray) -> None:
        self._require_started()
        goal = self._accepted_goal(goal_enu)
        with self._lock:
            if not self.connection.connected:
                raise AutopilotError(f"system {self.config.system_id}: no link to the autopilot "
                                     f"({self._state}); goal not sent")
            self._goal = goal
            self._error = None
            if self._state in FLYING_STATES:
                if self._takeoff_z is None:
                    self._carrot_target = goal
                if self._state == "at_goal":
                    self._state = "flying"
                return  # the running stream just heads for the new goal
            if self._state == "arming":
                return  # the sequence in progress reads the latest goal
            self._generation += 1
            self._state = "arming"
            self._detail = "starting"
            self._requests.put(("goto", self._generation, None))

    def failsafe(self, reason: str) -> None:
        self._require_started()
        action = self.config.failsafe_action
        with self._lock:
            self._failsafe = {"reason": str(reason), "action": action, "time": time.time(), "sent": True}
        log.warning("system %d: failsafe (%s): %s", self.config.system_id, reason, action)
        self._action(action)

    def status(self) -> dict:
        with self._lock:
            tm, conn = self.telemetry, self.connection
            position = tm.position_enu()
            frame = tm.frame()
            distance = (None if position is None or self._goal is None
                        else round(float(np.linalg.norm(position - self._goal)), 3))
            kind = conn.kind or (self.config.autopilot if self.config.autopilot != "auto" else "unknown")
            age = None if conn.last_heartbeat is None else round(time.monotonic() - conn.last_heartbeat, 3)
            return {
                "autopilot": kind,
                "connected": conn.connected,
                "armed": tm.armed,
                "mode": tm.mode,
                "state": self._state,
                "error": self._error,
                "position": rounded(position),
                "goal": rounded(self._goal),
                "setpoint_hz": round(self._measured_setpoint_hz(), 2),
                "system_id": self.config.system_id,
                "url": self.config.url,
                "detail": self._detail,
                "failsafe": None if self._failsafe is None else dict(self._failsafe),
                "distance_to_goal": distance,
                "heartbeat_age_s": age,
                "setpoints_sent": self._setpoints_sent,
                "ekf_ready": tm.ekf_ready(),
                "vehicle_origin": None if frame is None else frame.vehicle_origin.as_list(),
                "home_enu": None if frame is None else rounded(frame.home_offset_enu),
                "signing": conn.signing,
                "signing_refused": conn.refusals.total(),
            }

    # ------------------------------------------------------------ helpers

    def _require_started(self) -> None:
        if self._closed:
            raise AutopilotError(f"system {self.config.system_id}: the autopilot link is closed")
        if not self._started:
            raise AutopilotError(f"system {self.config.system_id}: call start() before commanding the autopilot")

    def _who(self) -> str:
        return self.connection.who()

    def _measured_setpoint_hz(self) -> float:
        now = time.monotonic()
        times = [t for t in self._sent_times if now - t <= 2.0]
        if len(times) < 2 or now - times[-1] > max(0.5, 3.0 / self.config.setpoint_hz):
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])

    # ------------------------------------------------------------ link loss (called by the connection)

    def _on_link_lost(self, silent: float):
        action = self.config.failsafe_action
        self._generation += 1  # abort any sequence
        self._streaming = False
        self._state = "link_lost"
        self._error = (f"autopilot link lost: no heartbeat from system {self.config.system_id} "
                       f"for {silent:.1f} s; failsafe action {action}")
        self._detail = None
        was_armed = self.telemetry.armed
        self._failsafe = {"reason": "autopilot link lost", "action": action, "time": time.time(),
                          "sent": was_armed}
        log.warning("system %d: %s", self.config.system_id, self._error)
        if not was_armed:
            return None
        params = self._flight.action_params(action)
        # The link may be one-way only: try once, without waiting for an ack that may never come.
        return lambda: self.connection.send_command(MAV_CMD_DO_SET_MODE, params, 0)

    def _on_link_recovered(self, lost_for: float) -> None:
        if self._state == "link_lost":
            self._state = MODE_STATE.get(self.telemetry.mode, "overridden") if self.telemetry.armed else "idle"
            self._detail = f"link recovered after {lost_for:.1f} s; send a goal again to resume"
            self._error = None
        log.warning("system %d: autopilot link recovered after %.1f s", self.config.system_id, lost_for)

    # ------------------------------------------------------------ the setpoint stream

    def _send_setpoint(self, point_enu: np.ndarray, frame: VehicleFrame) -> bool:
        sysid = self.config.system_id
        boot_ms = int(time.monotonic() * 1000) & 0xFFFFFFFF
        if self.config.setpoint_frame == "global_int":
            geo = self._fleet.enu_to_geodetic(point_enu)
            lat, lon, _ = geo.to_mavlink_int()
            rel_alt = geo.alt_m - frame.vehicle_origin.alt_m  # relative to home: home is the EKF origin here
            return self.connection.send(lambda mav: mav.set_position_target_global_int_send(
                boot_ms, sysid, MAV_COMP_ID_AUTOPILOT1, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, TYPE_MASK_POSITION_ONLY,
                lat, lon, rel_alt, 0, 0, 0, 0, 0, 0, 0, 0))
        n, e, d = frame.fleet_enu_to_local_ned(point_enu)
        return self.connection.send(lambda mav: mav.set_position_target_local_ned_send(
            boot_ms, sysid, MAV_COMP_ID_AUTOPILOT1, MAV_FRAME_LOCAL_NED, TYPE_MASK_POSITION_ONLY,
            n, e, d, 0, 0, 0, 0, 0, 0, 0, 0))

    def _tx_loop(self) -> None:
        period = 1.0 / self.config.setpoint_hz
        now = time.monotonic()
        next_setpoint, next_heartbeat, last_tick = now, now, now
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_heartbeat:
                self.connection.send_heartbeat()
                next_heartbeat = now + 1.0
            if now >= next_setpoint:
                try:
                    self._setpoint_tick(min(now - last_tick, 0.25))
                except Exception:
                    log.exception("system %d: setpoint tick failed", self.config.system_id)
                last_tick = now
                next_setpoint += period
                if next_setpoint < now - period:  # fell behind (loaded machine): no burst to catch up
                    next_setpoint = now + period
            wait = min(next_setpoint, next_heartbeat) - time.monotonic()
            if wait > 0:
                self._stop.wait(wait)

    def _setpoint_tick(self, dt: float) -> None:
        with self._lock:
            self._supervise()
            if not self._streaming or self._stream_paused or not self.connection.connected:
                return
            frame = self.telemetry.frame()
            position = self.telemetry.position_enu()
            if frame is None or position is None:
                return
            if self._carrot is None or self._carrot_target is None or self._state == "arming":
                self._carrot = position.copy()  # before takeoff: "stay where you are"
            if self._carrot_target is not None and self._state in FLYING_STATES:
                delta = self._carrot_target - self._carrot
                distance = float(np.linalg.norm(delta))
                step = self.config.speed_max * dt
                if distance <= step:
                    self._carrot = self._carrot_target.copy()
                else:
                    self._carrot = self._carrot + delta * (step / distance)
                # Keep the carrot near the vehicle so that a hold or a slow vehicle does not leave it far ahead.
                lead_max = max(2.0, 1.5 * self.config.speed_max)
                lead = self._carrot - position
                lead_norm = float(np.linalg.norm(lead))
                if lead_norm > lead_max:
                    self._carrot = position + lead * (lead_max / lead_norm)
            setpoint = self._carrot.copy()
        if self._send_setpoint(setpoint, frame):
            with self._lock:
                self._sent_times.append(time.monotonic())
                self._setpoints_sent += 1

    def _supervise(self) -> None:
        """State changes seen from the telemetry: takeoff done, at the goal, mode taken away, landed."""
        now = time.monotonic()
        state = self._state
        tm = self.telemetry
        if state in FLYING_STATES:
            expected = self._expected_mode
            if expected is not None:
                if tm.mode == expected:
                    self._expected_confirmed = True
                elif self._expected_confirmed or now - self._expected_since > 3.0:
                    self._on_mode_taken(expected)
                    return
            if not tm.armed and now - tm.armed_at > 2.0:
                self._streaming = False
                self._expected_mode = None
                said = self.connection.recent_statustext(now - 5.0)
                self._state = "error"
                self._error = f"{self._who()} disarmed during {state}" + (f" (it says: '{said}')" if said else "")
                log.warning("system %d: %s", self.config.system_id, self._error)
                return
            position = tm.position_enu()
            if position is None or self._goal is None:
                return
            if self._takeoff_z is not None and state == "takeoff" and self._flight.takes_off_by_setpoint:
                if position[2] >= self._takeoff_z - 0.3:
                    self._takeoff_z = None
                    self._carrot_target = self._goal
                    self._state = "flying"
                    self._detail = "took off; heading for the goal"
                return
            distance = float(np.linalg.norm(position - self._goal))
            carrot_at_goal = self._carrot_target is not None and np.allclose(self._carrot_target, self._goal)
            if state == "flying" and carrot_at_goal and distance <= self.config.goal_tolerance:
                self._state = "at_goal"
                self._detail = "at the goal; holding it with setpoints"
            elif state == "at_goal" and distance > 2 * self.config.goal_tolerance:
                self._state = "flying"
        elif state in ("landing", "returning") and not tm.armed and now - tm.armed_at > 2.0:
            self._state = "idle"
            self._detail = "landed and disarmed"

    def _on_mode_taken(self, expected: str) -> None:
        said = self.connection.recent_statustext(time.monotonic() - 5.0)
        self._streaming = False
        self._expected_mode = None
        mode = self.telemetry.mode
        self._state = MODE_STATE.get(mode, "overridden")
        self._detail = (f"vehicle left {expected} for {mode}" + (f" (it says: '{said}')" if said else "")
                        + "; goal suspended, send a goal again to resume")
        log.warning("system %d: %s", self.config.system_id, self._detail)

    # ------------------------------------------------------------ the worker: command sequences

    def _worker_loop(self) -> None:
        while not self._stop.is_set():
            try:
                job, generation, arg = self._requests.get(timeout=0.2)
            except queue.Empty:
                continue
            if generation is not None and generation != self._generation:
                continue  # superseded before it started
            try:
                if job == "telemetry":
                    self.telemetry.request(lambda *a, **k: self._command(None, *a, **k))
                elif job == "goto":
                    self._flight.go_to(generation)
                elif job == "action":
                    self._run_action(generation, arg)
            except Superseded:
                pass
            except Refused as exc:
                self._fail(generation, str(exc))
            except Exception as exc:  # a bug must not kill the link: report it like a refusal
                log.exception("system %d: %s failed", self.config.system_id, job)
                self._fail(generation, f"internal error during {job}: {exc!r}")

    def _fail(self, generation: int | None, message: str) -> None:
        with self._lock:
            if generation is not None and generation != self._generation:
                return
            self._state = "error"
            self._error = message
            self._detail = None
            self._streaming = False
            self._expected_mode = None
        log.error("system %d: %s", self.config.system_id, message)

    # What the flight-mode plugins use to run their sequences (package-internal).

    def _check(self, generation: int | None) -> None:
        if self._stop.is_set() or (generation is not None and generation != self._generation):
            raise Superseded()

    def _sleep(self, seconds: float, generation: int | None) -> None:
        deadline = time.monotonic() + seconds
        while True:
            self._check(generation)
            left = deadline - time.monotonic()
            if left <= 0:
                return
            self._stop.wait(min(left, 0.05))

    def _set_detail(self, generation: int | None, detail: str, state: str | None = None) -> None:
        with self._lock:
            self._check(generation)
            self._detail = detail
            if state is not None:
                self._state = state
        log.info("system %d: %s", self.config.system_id, detail)

    def _command(self, generation: int | None, command: int, name: str, params, *, retries: int | None = None,
                 hint: str = "") -> None:
        """The connection's command with retries, abandoned when ``generation`` is superseded."""
        def on_retry(detail: str) -> None:
            self._detail = detail

        self.connection.command(command, name, params, check=lambda: self._check(generation),
                                sleep=lambda s: self._sleep(s, generation), on_retry=on_retry,
                                retries=retries, hint=hint)

    def _wait_position(self, generation: int) -> tuple[np.ndarray, VehicleFrame]:
        deadline = time.monotonic() + self.config.ready_timeout
        self._set_detail(generation, "waiting for the vehicle's position and EKF origin")
        while True:
            with self._lock:
                frame = self.telemetry.frame()
                position = self.telemetry.position_enu()
                local = self.telemetry.local_ned
            if frame is not None and position is not None and local is not None:
                break
            if time.monotonic() > deadline:
                raise Refused(f"{self._who()}: no LOCAL_POSITION_NED / GLOBAL_POSITION_INT (or no EKF origin) "
                              f"after {self.config.ready_timeout:g} s; set home_offset or check the GPS")
            self._sleep(0.1, generation)
        offset = frame.home_offset_enu
        if float(np.hypot(offset[0], offset[1])) > self.config.max_origin_distance:
            raise Refused(f"{self._who()}: its EKF origin is {np.hypot(offset[0], offset[1]):.0f} m from the fleet "
                          f"origin (max_origin_distance {self.config.max_origin_distance:g} m): check origin and "
                          "home_offset in the config")
        return position, frame

    def _expect_mode(self, mode: str) -> None:
        with self._lock:
            self._expected_mode = mode
            self._expected_since = time.monotonic()
            self._expected_confirmed = self.telemetry.mode == mode

    def _arm(self, generation: int) -> None:
        if self.telemetry.armed:
            return
        if self.config.arm:
            self._set_detail(generation, "arming")
            self._command(generation, MAV_CMD_COMPONENT_ARM_DISARM, "arming (COMPONENT_ARM_DISARM 400)", [1],
                          hint="check the vehicle's pre-arm checks")
            with self._lock:
                self.telemetry.armed = True  # the next heartbeat confirms; supervision tolerates 2 s of disagreement
                self.telemetry.armed_at = time.monotonic()
            return
        self._set_detail(generation, "waiting for the vehicle to be armed (config arm: false)")
        deadline = time.monotonic() + self.config.ready_timeout
        while not self.telemetry.armed:
            if time.monotonic() > deadline:
                raise Refused(f"{self._who()} was not armed within {self.config.ready_timeout:g} s "
                              "(config arm: false, so the agent does not arm it)")
            self._sleep(0.1, generation)

    # ------------------------------------------------------------ hold, land, rtl

    def _action(self, action: str) -> None:
        self._require_started()
        with self._lock:
            self._generation += 1
            if self._carrot is not None:
                self._carrot_target = self._carrot.copy()  # freeze the stream until the mode switch lands
                self._takeoff_z = None
            self._state = ACTION_STATE[action]
            self._detail = f"{action} requested"
            self._error = None
            self._requests.put(("action", self._generation, action))

    def _run_action(self, generation: int, action: str) -> None:
        flight = self._flight
        name = flight.action_mode_name(action)
        try:
            self._command(generation, MAV_CMD_DO_SET_MODE, f"{action} ({name}, DO_SET_MODE 176)",
                          flight.action_params(action))
        except Refused as exc:
            with self._lock:
                if action == "hold" and self._streaming and self.telemetry.mode == flight.mode:
                    # Still ours: hovering on a fixed setpoint is a hold too.
                    self._state = "holding"
                    self._error = f"{exc}; holding on a fixed setpoint in {self.telemetry.mode} instead"
                    log.warning("system %d: %s", self.config.system_id, self._error)
                    return
            raise
        with self._lock:
            self._check(generation)
            self._streaming = False
            self._expected_mode = None
            self._detail = f"{name} accepted"
