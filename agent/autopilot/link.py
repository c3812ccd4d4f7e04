"""``MavlinkAutopilot``: the agent's interface over one MAVLink vehicle. It owns the lifecycle, the goal and
the state reported in ``status()``, the setpoint stream and its supervision, and the worker thread that runs
command sequences; the connection, telemetry and each autopilot's flight mode are plugins beside it."""

from __future__ import annotations

import logging
import math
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
        self._starting = False
        self._closed = False
        # what we are doing
        self._state = "idle"
        self._reason: str | None = None  # why the vehicle is in this state, in a line
        self._error: str | None = None
        self._detail: str | None = None
        self._pending: tuple | None = None  # ("goto", None) or ("action", name): carried out once the link is up
        self._arrived = False  # reached the current goal (at_goal at least once)
        self._link_losses = 0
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
        # health(): what makes the vehicle unable to serve a goal until the agent gives one again (go_to)
        # or the vehicle reboots: a failsafe, an override, a disarm or landing nobody asked for, a failure.
        self._lost: str | None = None
        self._handed_over = False  # health() said lost: the goal is not resumed (link back, reboot) until go_to
        self._start_error: str | None = None  # why the last start() failed (health: lost while it retries)
        self._battery_low = False
        self._boots_seen = 0
        self._link_lost_at = -math.inf  # when the link was last declared lost (monotonic)
        self._intent_goal = False  # the agent's last word was "fly the goal" (not an action, not given up)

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
        with self._lock:
            self._starting = True
            self._state = "connecting"
            self._reason = f"waiting for the heartbeat of system {cfg.system_id} on {cfg.url}"
        self._stop.clear()
        deadline = time.monotonic() + cfg.heartbeat_timeout
        try:
            conn.open(deadline)
        except AutopilotError as exc:
            self._start_failed(str(exc))
            raise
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
                raise self._start_failed(f"no heartbeat from an autopilot with system id {cfg.system_id} on "
                                         f"{cfg.url} within {cfg.heartbeat_timeout:g} s (heartbeats ignored: "
                                         f"{ignored}){signing}")
        with self._lock:
            kind, vehicle_type = conn.kind, conn.vehicle_type
        if cfg.autopilot != "auto" and kind != cfg.autopilot:
            raise self._start_failed(f"config says autopilot {cfg.autopilot} but system {cfg.system_id} on "
                                     f"{cfg.url} is {kind} (from its heartbeat)")
        if kind == "ardupilot" and vehicle_type not in MULTICOPTER_TYPES:
            raise self._start_failed(f"system {cfg.system_id} is an ArduPilot vehicle of MAV_TYPE {vehicle_type}, "
                                     "not a multicopter: only ArduCopter mode numbers are supported")
        with self._lock:
            self._starting = False
            self._start_error = None
            self._state = "idle"
            self._reason = f"{kind} system {cfg.system_id} connected"
            if self._pending is not None:
                self._run_pending("the link is up")  # a goal given while it was starting
        log.info("autopilot link %s: %s system %d connected", cfg.url, kind, cfg.system_id)

    def _start_failed(self, message: str) -> AutopilotError:
        """Stop what start() began, keep the reason in status(); start() may be called again (a goal given
        meanwhile is kept for it)."""
        self._stop_threads()
        with self._lock:
            self._starting = False
            self._started = False
            self._state = "error"
            self._error = self._reason = self._start_error = message
            self._streaming = False
        log.error("system %d: %s", self.config.system_id, message)
        return AutopilotError(message)

    def _stop_threads(self) -> None:
        self._stop.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=3.0)
        self._threads.clear()
        self.connection.close()

    def close(self) -> None:
        """Stop the threads and close the link (idempotent). Nothing is sent to the vehicle."""
        self._stop_threads()
        with self._lock:
            self._streaming = False
            if self._state not in ("error",):
                self._state = "closed"
                self._reason = "the agent closed the link"
            self._pending = None
        self._started = False
        self._closed = True

    def pause_setpoints(self, paused: bool = True) -> None:
        """Stop (or resume) sending setpoints without telling anyone: simulates a stalled agent in tests."""
        with self._lock:
            self._stream_paused = paused

    # ------------------------------------------------------------ the interface

    def position_enu(self) -> np.ndarray | None:
        """Where the vehicle is now; None when no position came for ``link_timeout`` (a vehicle lost or
        rebooting is not where it was last heard: an agent must not join a mission with that)."""
        with self._lock:
            return self.telemetry.position_enu(max_age=self.config.link_timeout)

    def go_to(self, goal_enu: np.ndarray) -> None:
        """Fly to the goal; while the link is not started yet (or its start failed and is tried again),
        starting or lost, the goal is kept and flown once it is up. Refused (AutopilotError) when closed,
        outside the geofence, malformed, or with the battery below ``battery_min_percent``. A goal given
        takes the vehicle back: it clears a lost verdict of health() that only a new goal clears."""
        if self._closed:
            raise AutopilotError(f"system {self.config.system_id}: the autopilot link is closed")
        goal = self._accepted_goal(goal_enu)
        with self._lock:
            low = self._battery_refusal()
            if low is not None:
                self._error = f"goal {rounded(goal)} (fleet ENU m) refused: {low}"
                log.warning("system %d: %s", self.config.system_id, self._error)
                raise AutopilotError(self._error)
            if self._goal is None or not np.allclose(goal, self._goal):
                self._arrived = False
            self._goal = goal
            self._error = None
            self._lost = None
            self._handed_over = False
            if not self._started or self._starting or not self.connection.connected:
                self._pending = ("goto", None)
                self._detail = "goal kept: flown as soon as the link to the vehicle is up"
                log.warning("system %d: no link to the vehicle (%s); %s", self.config.system_id, self._state,
                            self._detail)
                return
            if self._state in FLYING_STATES:
                if self._takeoff_z is None:
                    self._carrot_target = goal
                if self._state == "at_goal":
                    self._state = "flying"
                return  # the running stream just heads for the new goal
            if self._state == "arming":
                return  # the sequence in progress reads the latest goal
            self._queue_goto("flying to the goal")

    def _queue_goto(self, reason: str) -> None:
        self._generation += 1
        self._expected_mode = None  # the sequence sets what it expects once the vehicle accepted it
        self._intent_goal = True
        self._state = "arming"
        self._reason = reason
        self._detail = "starting"
        self._requests.put(("goto", self._generation, None))

    def failsafe(self, reason: str) -> None:
        self._require_started()
        action = self.config.failsafe_action
        with self._lock:
            self._failsafe = {"reason": str(reason), "action": action, "time": time.time(), "sent": True}
            self._lost = f"failsafe taken ({action}): {reason}"
        log.warning("system %d: failsafe (%s): %s", self.config.system_id, reason, action)
        self._action(action, state="failsafe", reason=f"failsafe: {reason}")

    def health(self) -> tuple[str, str | None]:
        """Can this vehicle serve a goal? ``("ok", None)``, ``("degraded", reason)`` or ``("lost", reason)``.

        The contract the agent daemon relies on (poll it at its state period; cheap; never raises):

        ``ok``: the link is up, a position fresher than ``link_timeout``, the battery at or above
        ``battery_min_percent`` (or not reported), and no lost verdict below.

        ``degraded``, transient, may recover by itself; keep the goal, sit new missions out:
        the link not started yet, or connecting for the first time; connected but no fresh position yet
        (ArduPilot streams nothing until asked); the link lost (nothing at all heard for ``link_timeout``)
        for at most ``link_lost_grace_s`` since it was declared lost.

        ``lost``: the vehicle cannot serve a goal; withdraw the robot and hand its goal over.

        - Live, "ok" again as soon as they end: the link lost for longer than ``link_lost_grace_s``
          (``link_timeout`` + ``link_lost_grace_s`` of silence in all); the battery below
          ``battery_min_percent`` (ok again 5 points above it: a fresh battery, not a voltage bounce);
          start() failed (also while it is tried again); the link closed.
        - Sticky, until the agent gives a goal again (``go_to``: it takes the vehicle back) or the
          vehicle reboots (its boot clock goes back): a failsafe taken (``failsafe()``, the failsafe
          action after a failed sequence, a land or rtl failsafe found when the link comes back); a
          failed sequence (a refusal, no COMMAND_ACK, takeoff timeout, EKF never ready; ``error`` says
          which); the vehicle leaving the agent's mode, or the mode of an action it was given (a pilot,
          or the vehicle's own failsafe: an override, or a landing nobody asked for); a disarm in
          flight the agent did not command. hold(), land() and rtl() do not clear them.

        When it says ``lost`` the vehicle is already made safe (the failsafe action, ``battery_action``
        if it was flying for the agent, or what the pilot or the vehicle chose); ``status()["reason"]``
        says which. The daemon need not command it.

        Handing over: once this returned ``lost`` (but not for a failed start), the goal that stood is
        not flown again behind the daemon's back: a link that comes back, or a vehicle that reboots,
        does not resume it (in the air it is held by the failsafe action, never left hovering in
        GUIDED/OFFBOARD without setpoints), until the next ``go_to``. A loss that ends within the grace
        (no ``lost`` returned) resumes the goal as before. ``status()["health"]`` shows the same verdict
        without this effect.
        """
        with self._lock:
            verdict, reason, cause = self._verdict()
            if verdict == "lost" and cause in ("link", "battery", "sticky"):
                self._handed_over = True  # the daemon hands the goal over: it must not be flown behind its back
            return verdict, reason

    def _verdict(self) -> tuple[str, str | None, str | None]:
        """(verdict, reason, cause) of health(), without its side effect (under the lock)."""
        cfg, conn = self.config, self.connection
        if self._closed:
            return "lost", "the autopilot link is closed", "closed"
        if not self._started or self._starting:
            if self._start_error is not None:
                again = ": trying again" if self._starting else ""
                return "lost", f"the autopilot link did not start{again}: {self._start_error}", "start"
            if self._starting:
                return "degraded", self._reason, "start"
            return "degraded", "the autopilot link is not started", "start"
        now = time.monotonic()
        if not conn.connected:
            lost_for = 0.0 if conn.link_lost_at is None else now - conn.link_lost_at
            silent = lost_for if conn.last_heard is None else now - conn.last_heard
            what = f"autopilot link lost: nothing from system {cfg.system_id} for {silent:.1f} s"
            if lost_for > cfg.link_lost_grace_s:
                return "lost", f"{what} (link_lost_grace_s {cfg.link_lost_grace_s:g} s passed)", "link"
            return "degraded", f"{what} (lost after link_lost_grace_s {cfg.link_lost_grace_s:g} s more)", "link"
        if self._battery_low:
            return "lost", self._battery_refusal() or "battery low", "battery"
        if self._lost is not None:
            return "lost", self._lost, "sticky"
        if self.telemetry.position_enu(max_age=cfg.link_timeout) is None:
            return "degraded", f"no position from system {cfg.system_id} yet", "position"
        return "ok", None, None

    def _battery_refusal(self) -> str | None:
        """Why the battery refuses goals (under the lock), or None."""
        pct, minimum = self.telemetry.battery_percent, self.config.battery_min_percent
        if minimum <= 0 or pct is None or not (self._battery_low or pct < minimum):
            return None
        return f"battery at {pct:.0f} %, below battery_min_percent {minimum:g} %"

    def status(self) -> dict:
        """A small flat dict of scalars (the agent publishes it in its state): what the vehicle is doing and why.

        ``state``: connecting, idle, arming, takeoff, flying, at_goal, holding, landing, returning, failsafe,
        link_lost, overridden (someone else took the mode), landed, disarmed (in flight, or not by us),
        error, closed; ``reason`` says why in a line, ``error`` what failed, ``arrived`` whether the current
        goal was reached, ``health`` / ``health_reason`` the verdict of health() (without its side effect),
        ``failsafe_*`` the last failsafe the link took."""
        with self._lock:
            tm, conn = self.telemetry, self.connection
            position = tm.position_enu()
            distance = (None if position is None or self._goal is None
                        else round(float(np.linalg.norm(position - self._goal)), 3))
            kind = conn.kind or (self.config.autopilot if self.config.autopilot != "auto" else "unknown")
            now = time.monotonic()
            age = None if conn.last_heartbeat is None else round(now - conn.last_heartbeat, 3)
            heard = None if conn.last_heard is None else round(now - conn.last_heard, 3)
            position_age = tm.position_age()
            failsafe = self._failsafe or {}
            health, health_reason, _ = self._verdict()
            return {
                "autopilot": kind,
                "system_id": self.config.system_id,
                "connected": conn.connected,
                "armed": tm.armed,
                "mode": tm.mode,
                "state": self._state,
                "reason": self._reason,
                "error": self._error,
                "detail": self._detail,
                "arrived": self._arrived,
                "health": health,
                "health_reason": health_reason,
                "battery_percent": tm.battery_percent,
                "distance_to_goal": distance,
                "setpoint_hz": round(self._measured_setpoint_hz(), 2),
                "setpoints_sent": self._setpoints_sent,
                "heartbeat_age_s": age,
                "message_age_s": heard,
                "position_age_s": None if position_age is None else round(position_age, 3),
                "ekf_ready": tm.ekf_ready(),
                "link_losses": self._link_losses,
                "backlog_saves": conn.drained_false_losses,
                "telemetry_requests": tm.requests,
                "failsafe_reason": failsafe.get("reason"),
                "failsafe_action": failsafe.get("action"),
                "failsafe_at": failsafe.get("time"),
                "failsafe_sent": failsafe.get("sent"),
                "signing": conn.signing,
                "signing_refused": conn.refusals.total(),
            }

    def goal_enu(self) -> np.ndarray | None:
        with self._lock:
            return None if self._goal is None else self._goal.copy()

    def vehicle_frame(self) -> VehicleFrame | None:
        """The vehicle's LOCAL_NED frame in the fleet frame (its EKF origin), once known."""
        with self._lock:
            return self.telemetry.frame()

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
        if self._goal is not None and self._state in (*FLYING_STATES, "arming"):
            self._pending = ("goto", None)  # resumed if the link is back within resume_timeout
        self._generation += 1  # abort any sequence
        self._streaming = False
        self._link_losses += 1
        self._link_lost_at = time.monotonic()
        self._state = "link_lost"
        self._error = (f"autopilot link lost: no message from system {self.config.system_id} "
                       f"for {silent:.1f} s; failsafe action {action}")
        self._reason = self._error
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
        log.warning("system %d: autopilot link recovered after %.1f s", self.config.system_id, lost_for)
        handed_over = self._handed_over
        if self._state != "link_lost":
            return
        cfg = self.config
        self._error = None
        back = f"link back after {lost_for:.1f} s"
        pending = self._pending
        # An action asked for while the link was down is carried out; the goal only if it was not handed over.
        if pending is not None and lost_for <= cfg.resume_timeout and (pending[0] == "action" or not handed_over):
            self._run_pending(back)
            return
        if pending is not None and pending[0] == "goto":
            back += (" (health() said lost: the goal was handed over, not resumed)" if handed_over else
                     f" (longer than resume_timeout {cfg.resume_timeout:g} s: not resumed)")
        self._pending = None
        tm = self.telemetry
        mode = tm.mode
        self._detail = "send a goal again to fly"
        if not tm.armed:
            self._state = "idle"
            self._reason = f"{back}; the vehicle is in {mode}, disarmed"
            return
        if mode == self._flight.mode:
            # Hovering on its last setpoint with nobody streaming: never left so. The failsafe action.
            action = cfg.failsafe_action
            self._queue_action(action, "failsafe" if action != "hold" else "holding", f"{back}; {action} commanded")
            if action != "hold":
                self._lost = f"failsafe taken ({action}): {back}"
            return
        self._state = MODE_STATE.get(mode, "overridden")
        self._reason = f"{back}; the vehicle is in {mode}"
        self._expect_mode(mode)
        if self._state != "holding":  # a hold, whoever chose it, can serve a goal again
            # Landing, returning or a mode of someone else's: it cannot serve a goal now.
            who = ("the agent's failsafe" if mode == self._flight.action_mode_name(cfg.failsafe_action)
                   else "not at the agent's request")
            self._lost = f"during the link loss the vehicle went to {mode} ({who})"

    def _run_pending(self, why: str) -> None:
        """Carry out what was asked while the link was down or starting (under the lock)."""
        pending, self._pending = self._pending, None
        log.info("system %d: %s: resuming %s", self.config.system_id, why, pending[0])
        if pending[0] == "goto" and self._goal is not None:
            self._queue_goto(f"{why}: resuming the goal")
        elif pending[0] == "action":
            self._queue_action(pending[1], ACTION_STATE[pending[1]], f"{why}: {pending[1]} as asked")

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
        next_setpoint, next_heartbeat, next_streams, last_tick = now, now, now, now
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_heartbeat:
                self.connection.send_heartbeat()
                next_heartbeat = now + 1.0
            if now >= next_streams:
                self.telemetry.keep_streams(now)  # sends only: never holds up the setpoints
                next_streams = now + 0.2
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
        """State changes seen from the telemetry: takeoff done, at the goal, mode taken away, landed, a
        reboot, a battery running low."""
        now = time.monotonic()
        tm = self.telemetry
        if tm.boots != self._boots_seen:
            self._on_reboot()
        self._supervise_battery()
        state = self._state
        if state in FLYING_STATES:
            expected = self._expected_mode
            if expected is not None and self._mode_left(expected, now):
                self._on_mode_taken(expected)
                return
            if not tm.armed and now - tm.armed_at > 2.0:
                self._streaming = False
                self._expected_mode = None
                said = self.connection.recent_statustext(now - 5.0)
                self._state = "disarmed"
                self._error = f"{self._who()} disarmed during {state}" + (f" (it says: '{said}')" if said else "")
                self._reason = self._lost = self._error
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
                self._arrived = True
                self._reason = f"arrived: within {self.config.goal_tolerance:g} m of the goal"
                self._detail = "at the goal; holding it with setpoints"
            elif state == "at_goal" and distance > 2 * self.config.goal_tolerance:
                self._state = "flying"
        elif state in ("landing", "returning", "failsafe", "holding"):
            if not tm.armed and now - tm.armed_at > 2.0:
                self._state = "landed"
                self._reason = f"landed and disarmed after {state} ({tm.mode})"
                self._detail = "landed and disarmed"
                self._expected_mode = None
            elif self._expected_mode is not None and tm.armed and self._mode_left(self._expected_mode, now):
                self._on_mode_taken(self._expected_mode)  # the pilot, or the vehicle's own failsafe (a battery RTL)

    def _mode_left(self, expected: str, now: float) -> bool:
        """Has the vehicle left the mode the agent expects? Confirmed only by a heartbeat heard since the
        expectation began (one sent before the switch may still arrive), then any other mode is a leave;
        unconfirmed for 3 s is one too."""
        tm = self.telemetry
        if tm.mode == expected:
            if tm.mode_heard_at >= self._expected_since:
                self._expected_confirmed = True
            return False
        if not self._expected_confirmed and tm.mode_heard_at < self._expected_since:
            return False  # only our own optimistic record so far
        return self._expected_confirmed or now - self._expected_since > 3.0

    def _on_reboot(self) -> None:
        """The vehicle's boot clock went back: a fresh vehicle, disarmed on the ground (under the lock). What
        the old one did no longer holds against it; the goal the agent was flying is flown again (what the
        reboot itself looked like, a disarm or a mode change, does not count), unless health() handed it
        over."""
        self._boots_seen = self.telemetry.boots
        self._lost = None
        self._battery_low = False
        # Rebooted while the link was declared lost: the recovery met the fresh vehicle and already did
        # what follows (the goal flown again from the ground), so it is not started a second time.
        inside_loss = self._link_lost_at >= self.telemetry.last_boot_heard_before_reboot
        log.warning("system %d: the vehicle rebooted (%s%s)", self.config.system_id, self._state,
                    "; during the link loss, which the recovery handled" if inside_loss else "")
        if self._goal is not None and self._intent_goal and not self._handed_over and not inside_loss and \
                self.connection.connected and self._state != "link_lost":
            self._streaming = False
            self._expected_mode = None
            self._queue_goto("the vehicle rebooted: resuming the goal")

    def _supervise_battery(self) -> None:
        """Below battery_min_percent: lost (health), goals refused, and a vehicle flying for the agent is sent
        to battery_action; 5 points above it again (a fresh battery): ok."""
        cfg, tm = self.config, self.telemetry
        pct = tm.battery_percent
        if cfg.battery_min_percent <= 0 or pct is None:
            return
        if self._battery_low:
            if pct >= cfg.battery_min_percent + 5.0:
                self._battery_low = False
                log.warning("system %d: battery at %.0f %% again", cfg.system_id, pct)
            return
        if pct >= cfg.battery_min_percent:
            return
        self._battery_low = True
        why = self._battery_refusal()
        log.warning("system %d: %s", cfg.system_id, why)
        if self._state not in (*FLYING_STATES, "arming", "holding") or not self.connection.connected:
            return  # already landing, returning, in someone else's hands, or on the ground doing nothing
        if not tm.armed or tm.on_ground():
            self._fail(None, f"{why}: goal abandoned")  # disarmed if armed on the ground
            return
        action = cfg.battery_action
        self._failsafe = {"reason": why, "action": action, "time": time.time(), "sent": True}
        self._queue_action(action, "failsafe", f"failsafe {action}: {why}")

    def _on_mode_taken(self, expected: str) -> None:
        said = self.connection.recent_statustext(time.monotonic() - 5.0)
        self._streaming = False
        mode = self.telemetry.mode
        self._state = MODE_STATE.get(mode, "overridden")
        self._detail = (f"vehicle left {expected} for {mode}" + (f" (it says: '{said}')" if said else "")
                        + "; goal suspended, send a goal again to resume")
        # Not fought over: a pilot (or the vehicle's own failsafe) has it, in a mode of its own. Watched on:
        # a pilot landing it from LOITER is seen too.
        self._reason = f"the vehicle left {expected} for {mode}, not at the agent's request"
        self._lost = f"overridden: {self._reason}" + (f" (it says: '{said}')" if said else "")
        self._expected_mode = mode
        self._expected_since = time.monotonic()
        self._expected_confirmed = True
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
                if job == "goto":
                    self._flight.go_to(generation)
                elif job == "action":
                    self._run_action(generation, arg)
                elif job == "disarm":
                    self._command(generation, MAV_CMD_COMPONENT_ARM_DISARM, "disarming (COMPONENT_ARM_DISARM 400)",
                                  [0], retries=2)
                    self._set_detail(generation, "disarmed on the ground after the failure")
            except Superseded:
                pass
            except Refused as exc:
                self._fail(generation, str(exc), job, arg)
            except Exception as exc:  # a bug must not kill the link: report it like a refusal
                log.exception("system %d: %s failed", self.config.system_id, job)
                self._fail(generation, f"internal error during {job}: {exc!r}", job, arg)

    # When a command sequence fails, what makes the vehicle safe: a failed goal or hold -> the
    # failsafe action (a failed land: none left); on the ground, armed -> disarm. Never a silent hover.
    _ESCALATE = {"hold": "land", "rtl": "land", "land": None}

    def _fail(self, generation: int | None, message: str, job: str | None = None, arg=None) -> None:
        with self._lock:
            if generation is not None and generation != self._generation:
                return
            if job == "action" and self._state == "failsafe" and self._error:
                message = f"{self._error}; then {message}"  # the failsafe itself failed: keep the first cause
            self._state = "error"
            self._error = self._reason = message
            self._detail = None
            self._expected_mode = None
            self._intent_goal = False
            tm = self.telemetry
            airborne = self.connection.connected and tm.armed and not tm.on_ground()
            if not (self.connection.connected and tm.armed) or job == "disarm":
                safe = None
            elif tm.on_ground():
                safe = "disarm"
            elif job == "action":
                safe = self._ESCALATE.get(arg)
            else:
                safe = self.config.failsafe_action
            # In the air in the agent's own mode, a fixed setpoint holds it until the safe mode is accepted
            # (ArduPilot GUIDED would hover silently, PX4 would run its offboard-loss failsafe).
            ours = airborne and tm.mode == self._flight.mode
            if ours:
                self._hold_here()
            else:
                self._streaming = False
            self._lost = message + (f"; made safe: {safe}" if safe else "")
            if safe == "disarm":
                self._generation += 1
                self._detail = "disarming on the ground"
                self._requests.put(("disarm", self._generation, None))
            elif safe is not None:
                self._failsafe = {"reason": message, "action": safe, "time": time.time(), "sent": True}
                self._queue_action(safe, "failsafe", f"failsafe {safe} after: {message}", keep_error=True)
            elif ours:
                # Nothing else was accepted: still commanded, by the setpoint stream.
                self._state = "holding"
                self._error = f"{message}; holding on a fixed setpoint in {tm.mode} (nothing else was accepted)"
                self._lost = self._reason = self._error
                self._expected_mode = tm.mode
                self._expected_since = time.monotonic()
                self._expected_confirmed = True
        log.error("system %d: %s%s", self.config.system_id, message,
                  f"; making it safe: {safe}" if safe else (" ; holding on a fixed setpoint" if ours else ""))

    def _hold_here(self) -> None:
        """Stream a fixed setpoint where the vehicle is (or where the stream already stands)."""
        position = self.telemetry.position_enu()
        if self._carrot is None and position is not None:
            self._carrot = position.copy()
        if self._carrot is not None:
            self._carrot_target = self._carrot.copy()
            self._takeoff_z = None
            self._streaming = True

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
        if command == MAV_CMD_DO_SET_MODE and len(params) >= 2:
            # Accepted: the vehicle is in that mode now, though its next heartbeat may be a moment away. A
            # sequence that reads the mode right after (go_to after hold) must not see the old one.
            with self._lock:
                self.telemetry.mode = self._flight.mode_of(params)

    def _position_now(self, generation: int) -> np.ndarray:
        """Where the vehicle is; when the last position is older than link_timeout (seen: no position
        through the retries of an arming on a loaded machine), the next fresh one, waited for as
        _wait_position does (Refused when none comes)."""
        position = self.position_enu()
        return position if position is not None else self._wait_position(generation)[0]

    def _wait_position(self, generation: int) -> tuple[np.ndarray, VehicleFrame]:
        deadline = time.monotonic() + self.config.ready_timeout
        self._set_detail(generation, "waiting for the vehicle's position and EKF origin")
        while True:
            with self._lock:
                frame = self.telemetry.frame()
                position = self.telemetry.position_enu()
                age = self.telemetry.position_age()
            # Fresh, not what was heard before a loss or a reboot.
            if frame is not None and position is not None and age is not None and \
                    age <= max(1.0, 5.0 / self.config.telemetry_hz):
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
            self._expected_confirmed = False  # by the next heartbeat (_mode_left)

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

    def _action(self, action: str, state: str | None = None, reason: str | None = None) -> None:
        self._require_started()
        with self._lock:
            if not self.connection.connected:
                # Kept for when the link is back, and tried once now: the link may be one-way only.
                self._pending = ("action", action)
                self._detail = f"{action} kept: sent again when the link is back"
                params = self._flight.action_params(action)
            else:
                self._queue_action(action, state or ACTION_STATE[action], reason or f"{action} requested")
                return
        self.connection.send_command(MAV_CMD_DO_SET_MODE, params, 0)

    def _queue_action(self, action: str, state: str, reason: str, keep_error: bool = False) -> None:
        self._generation += 1
        self._expected_mode = None  # the mode is about to change at our request: watched again once accepted
        self._intent_goal = False
        if self._carrot is not None:
            self._carrot_target = self._carrot.copy()  # freeze the stream until the mode switch lands
            self._takeoff_z = None
        self._state = state
        self._reason = reason
        self._detail = f"{action} requested"
        if not keep_error:
            self._error = None
        self._pending = None
        self._requests.put(("action", self._generation, action))

    def _run_action(self, generation: int, action: str) -> None:
        flight = self._flight
        name = flight.action_mode_name(action)
        try:
            self._command(generation, MAV_CMD_DO_SET_MODE, f"{action} ({name}, DO_SET_MODE 176)",
                          flight.action_params(action))
        except Refused as exc:
            with self._lock:
                if action == "hold" and self._state != "failsafe" and self._streaming and \
                        self.telemetry.mode == flight.mode:
                    # Still ours: hovering on a fixed setpoint is a hold too. (A failsafe hold escalates to
                    # land instead: something already went wrong.)
                    self._state = "holding"
                    self._error = f"{exc}; holding on a fixed setpoint in {self.telemetry.mode} instead"
                    self._expect_mode(flight.mode)
                    log.warning("system %d: %s", self.config.system_id, self._error)
                    return
            raise
        with self._lock:
            self._check(generation)
            self._streaming = False
            self._detail = f"{name} accepted"
            self._expect_mode(name)  # watched: a pilot or the vehicle's own failsafe may take it from there
