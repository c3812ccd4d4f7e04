"""The MAVLink connection to one vehicle: open and reopen the link, the receive thread, who the vehicle is
(from its heartbeat), whether the link is alive, message dispatch, and COMMAND_LONG with ACK and retries.

What the messages mean is for the plugins (``telemetry``, ``offboard``, ``guided``) that subscribe here.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections import Counter, deque

from agent.autopilot.base import Refused
from agent.autopilot.config import AutopilotConfig, AutopilotError, parse_url
from agent.autopilot.protocol import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_INVALID,
    MAV_AUTOPILOT_PX4,
    MAV_COMP_ID_AUTOPILOT1,
    MAV_COMP_ID_ONBOARD_COMPUTER,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_IN_PROGRESS,
    MAV_RESULT_NAMES,
    MAV_RESULT_UNSUPPORTED,
    MAV_STATE_ACTIVE,
    MAV_TYPE_ONBOARD_CONTROLLER,
    NOT_A_VEHICLE_TYPES,
)
from agent.autopilot.signing import Refusals, sign

log = logging.getLogger("fleet.autopilot")


class MavlinkConnection:
    """One vehicle's link, spoken as its companion computer (the vehicle's system id, component 191).

    ``lock`` is the owner's: every handler runs under it, so the plugins share one consistent state.
    Handlers: ``subscribe(TYPE, fn(msg))`` for messages from the vehicle (system id, component 1),
    ``on_heartbeat(fn(msg, kind))``; ``on_lost(silent_s)`` and ``on_recovered(lost_for_s)`` are called
    under the lock when the vehicle sends nothing at all for ``link_timeout`` (any message it sends
    proves the link alive: a loaded PX4 keeps streaming when a heartbeat is late) and when its
    heartbeat is heard again
    (``on_lost`` may return a callable, run after the lock is released).
    """

    def __init__(self, config: AutopilotConfig, lock: threading.RLock, stop: threading.Event,
                 signing_key: bytes | None = None):
        self.config = config
        self._signing_key = signing_key  # never logged: only whether it is set
        self.refusals = Refusals()  # what signing refused from the vehicle's side of the link
        self.lock = lock
        self._ack_cond = threading.Condition(lock)
        self._send_lock = threading.Lock()
        self._stop = stop
        self._device, self._baud, self._transport = parse_url(config.url, config.baud)
        self._conn = None
        self._link_broken = False
        self._thread: threading.Thread | None = None
        self._handlers: dict = {}
        self._heartbeat_handlers: list = []
        self.on_lost = None
        self.on_recovered = None
        self.vehicle_seen = threading.Event()
        # who the vehicle is, and whether we hear it
        self.kind: str | None = None  # "px4" or "ardupilot", from the first heartbeat
        self.vehicle_type: int | None = None
        self.connected = False
        self.last_heartbeat: float | None = None
        self.last_heard: float | None = None  # any message from the vehicle proves the link alive
        self.heard: dict[int, float] = {}  # message id -> when it last came from the vehicle
        self.reopened = 0  # TCP reconnects and link recoveries: telemetry is asked for again after each
        self.link_lost_at: float | None = None
        self.drained_false_losses = 0  # watchdog near-misses: silence that was only an unread backlog
        self.ignored = Counter()
        self.statustexts: deque = deque(maxlen=20)
        self._acks: dict[int, tuple[int, float]] = {}

    def subscribe(self, msg_type: str, handler) -> None:
        self._handlers[msg_type] = handler

    def on_heartbeat(self, handler) -> None:
        self._heartbeat_handlers.append(handler)

    # ------------------------------------------------------------ opening and closing

    def open(self, deadline: float) -> None:
        """Open the link (TCP: retried until ``deadline`` while refused) and start the receive thread."""
        os.environ.setdefault("MAVLINK20", "1")  # before pymavlink picks its dialect: speak MAVLink 2
        from pymavlink import mavutil

        cfg = self.config
        while True:
            try:
                conn = mavutil.mavlink_connection(
                    self._device, baud=self._baud, source_system=cfg.system_id,
                    source_component=MAV_COMP_ID_ONBOARD_COMPUTER, retries=0,
                    autoreconnect=self._transport == "serial")
                break
            except Exception as exc:  # OSError, serial.SerialException, ValueError: all "cannot open"
                # ArduPilot SITL may not be listening yet: keep trying TCP until the heartbeat deadline.
                if self._transport == "tcp" and isinstance(exc, ConnectionRefusedError) and \
                        time.monotonic() + 0.5 < deadline:
                    time.sleep(0.5)
                    continue
                raise AutopilotError(f"cannot open autopilot link {cfg.url}: {exc}") from None
        if self._transport == "tcp":
            def broken() -> None:
                self._link_broken = True

            # pymavlink would print and keep reading a dead socket; we reconnect ourselves instead.
            conn.handle_eof = broken
            conn.handle_disconnect = broken
        self._link_broken = False
        _roomy_receive_buffer(conn)
        self._sign(conn, None)
        self._conn = conn
        self._thread = threading.Thread(target=self._rx_loop, name=f"autopilot-{cfg.system_id}-rx", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Join the receive thread (the owner has set ``stop``) and close the link."""
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=3.0)
        self._thread = None
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:
                pass
        with self.lock:
            self.connected = False

    def _reconnect_tcp(self) -> None:
        from pymavlink import mavutil

        try:
            conn = mavutil.mavlink_connection(self._device, source_system=self.config.system_id,
                                              source_component=MAV_COMP_ID_ONBOARD_COMPUTER, retries=0)
        except Exception:
            return
        _roomy_receive_buffer(conn)
        with self._send_lock:
            self._sign(conn, self._conn)
            old, self._conn = self._conn, conn
            conn.handle_eof = conn.handle_disconnect = lambda: setattr(self, "_link_broken", True)
            self._link_broken = False
        if old is not None:
            try:
                old.close()
            except Exception:
                pass
        with self.lock:
            self.reopened += 1
        log.info("system %d: TCP link %s reopened", self.config.system_id, self.config.url)

    @property
    def signing(self) -> bool:
        return self._signing_key is not None

    def _sign(self, conn, previous) -> None:
        """Sign on a new (or reopened) connection; its timestamp never goes back (a vehicle refuses replays)."""
        if self._signing_key is None:
            return
        sign(conn.mav, self._signing_key, self.refusals, link_id=self.config.system_id & 0xFF)
        if previous is not None:
            conn.mav.signing.timestamp = max(conn.mav.signing.timestamp, previous.mav.signing.timestamp + 1)

    def who(self) -> str:
        name = {"px4": "PX4", "ardupilot": "ArduPilot"}.get(self.kind or "", "the autopilot")
        return f"{name} (system {self.config.system_id})"

    # ------------------------------------------------------------ receiving

    def _rx_loop(self) -> None:
        last_reconnect = 0.0
        while not self._stop.is_set():
            msg = None
            if self._link_broken:
                if time.monotonic() - last_reconnect >= 0.5:  # a rebooting SITL is back within seconds
                    last_reconnect = time.monotonic()
                    self._reconnect_tcp()
                else:
                    self._stop.wait(0.1)
            else:
                conn = self._conn
                if conn is None:
                    break
                try:
                    msg = conn.recv_msg()
                    if msg is None:
                        # Wake on data, else after RX_IDLE_WAIT for the watchdog. recv_match's own
                        # blocking wait woke every 50 ms: idle wake-ups cost a small computer CPU.
                        conn.select(RX_IDLE_WAIT)
                        msg = conn.recv_msg()
                except Exception as exc:  # a dying socket or serial port: the watchdog reports the loss
                    log.debug("system %d: receive error: %s", self.config.system_id, exc)
                    self._stop.wait(0.2)
            if msg is not None:
                try:
                    self._handle(msg)
                except Exception:
                    log.exception("system %d: cannot handle %s", self.config.system_id, msg.get_type())
            self._watchdog()

    def _from_vehicle(self, msg) -> bool:
        return (self.kind is not None and msg.get_srcSystem() == self.config.system_id
                and msg.get_srcComponent() == MAV_COMP_ID_AUTOPILOT1)

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg)
            return
        if kind == "BAD_DATA":
            return
        with self.lock:
            if not self._from_vehicle(msg):
                return
            now = time.monotonic()
            self.last_heard = now
            self.heard[msg.get_msgId()] = now
            if kind == "COMMAND_ACK":
                target_system = getattr(msg, "target_system", 0)
                target_component = getattr(msg, "target_component", 0)
                if target_system in (0, self.config.system_id) and \
                        target_component in (0, MAV_COMP_ID_ONBOARD_COMPUTER):
                    self._acks[int(msg.command)] = (int(msg.result), time.monotonic())
                    self._ack_cond.notify_all()
            elif kind == "STATUSTEXT":
                text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(errors="replace")
                text = text.rstrip("\x00").strip()
                self.statustexts.append((time.monotonic(), int(msg.severity), text))
                log.info("system %d says: %s", self.config.system_id, text)
            else:
                handler = self._handlers.get(kind)
                if handler is not None:
                    handler(msg)

    def _on_heartbeat(self, msg) -> None:
        cfg = self.config
        src_system, src_component = msg.get_srcSystem(), msg.get_srcComponent()
        with self.lock:
            if src_component != MAV_COMP_ID_AUTOPILOT1 or msg.type in NOT_A_VEHICLE_TYPES or \
                    msg.autopilot == MAV_AUTOPILOT_INVALID:
                self.ignored[f"from {src_system}/{src_component} (type {msg.type})"] += 1
                return
            if src_system != cfg.system_id:
                self.ignored[f"from other system {src_system}"] += 1
                return
            if msg.autopilot == MAV_AUTOPILOT_PX4:
                kind = "px4"
            elif msg.autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
                kind = "ardupilot"
            else:
                self.ignored[f"unsupported autopilot {msg.autopilot}"] += 1
                return
            now = time.monotonic()
            if self.kind is None:
                self.kind, self.vehicle_type = kind, int(msg.type)
            self.last_heartbeat = self.last_heard = now
            self.heard[0] = now
            for handler in self._heartbeat_handlers:
                handler(msg, kind)
            if not self.connected:
                # Back only on a heartbeat: it brings armed state and mode, which the resumed goal needs.
                self.connected = True
                if self.link_lost_at is not None:
                    lost_for = now - self.link_lost_at
                    self.link_lost_at = None
                    self.reopened += 1
                    if self.on_recovered is not None:
                        self.on_recovered(lost_for)
        self.vehicle_seen.set()

    def recent_statustext(self, since: float) -> str | None:
        texts = [text for t, _, text in self.statustexts if t >= since]
        return texts[-1] if texts else None

    def _silent_for(self) -> float | None:
        """Seconds since anything came from the vehicle, past link_timeout; None while it is alive."""
        with self.lock:
            if not self.connected or self.last_heard is None:
                return None
            silent = time.monotonic() - self.last_heard
            return silent if silent > self.config.link_timeout else None

    def _drain(self, limit: int = 1000) -> None:
        """Handle what is already waiting on the link, without blocking. A receive thread starved on a
        loaded host wakes with a backlog, and pymavlink's recv_match returns None on its own timeout
        before reading it: that backlog is not silence (issue 12's false losses)."""
        conn = self._conn
        for _ in range(limit):
            if conn is None or self._link_broken or self._stop.is_set():
                return
            try:
                msg = conn.recv_match(blocking=False)
            except Exception:
                return
            if msg is None:
                return
            try:
                self._handle(msg)
            except Exception:
                log.exception("system %d: cannot handle %s", self.config.system_id, msg.get_type())
            if self._silent_for() is None:
                return  # alive after all

    def _watchdog(self) -> None:
        if self._silent_for() is None:
            return
        self._drain()
        with self.lock:
            if not self.connected or self.last_heard is None:
                return
            silent = time.monotonic() - self.last_heard
            if silent <= self.config.link_timeout:
                self.drained_false_losses += 1  # counted: how often the backlog saved the link
                return
            self.connected = False
            self.link_lost_at = time.monotonic()
            after = self.on_lost(silent) if self.on_lost is not None else None
        if after is not None:
            after()  # what the owner sends about the loss, outside the lock

    # ------------------------------------------------------------ sending

    def send(self, build) -> bool:
        """Send one message built by ``build(mav)``; False when the link cannot take it."""
        with self._send_lock:
            conn = self._conn
            if conn is None or self._link_broken:
                return False
            try:
                build(conn.mav)
                return True
            except Exception as exc:
                log.debug("system %d: send failed: %s", self.config.system_id, exc)
                return False

    def send_command(self, command: int, params, confirmation: int) -> bool:
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        sysid = self.config.system_id
        return self.send(lambda mav: mav.command_long_send(sysid, MAV_COMP_ID_AUTOPILOT1, command, confirmation, *p))

    def send_heartbeat(self) -> None:
        self.send(lambda mav: mav.heartbeat_send(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0,
                                                 MAV_STATE_ACTIVE))

    def command(self, command: int, name: str, params, *, check, sleep, on_retry=None, retries: int | None = None,
                hint: str = "") -> None:
        """Send a COMMAND_LONG until it is ACCEPTED, with bounded retries; Refused with the reason otherwise.

        ``check()`` raises to abandon (a superseded sequence), ``sleep(s)`` waits between attempts, and
        ``on_retry(text)`` (under the lock) reports each refusal that will be retried."""
        cfg = self.config
        attempts = cfg.command_retries if retries is None else retries
        reason = "?"
        attempt = 0
        for attempt in range(1, attempts + 1):
            check()
            with self.lock:
                self._acks.pop(command, None)
                sent_at = time.monotonic()
            self.send_command(command, params, min(attempt - 1, 255))
            result = self._wait_ack(command, sent_at, check)
            if result == MAV_RESULT_ACCEPTED:
                return
            with self.lock:
                said = self.recent_statustext(sent_at - 0.2)
            reason = (f"no COMMAND_ACK within {cfg.command_timeout:g} s" if result is None
                      else MAV_RESULT_NAMES.get(result, f"result {result}"))
            if said:
                reason += f" (it says: '{said}')"
            if result == MAV_RESULT_UNSUPPORTED:
                break  # asking again will not help
            if attempt < attempts:
                detail = f"{name} refused: {reason}; retry {attempt}/{attempts - 1}"
                with self.lock:
                    check()
                    if on_retry is not None:
                        on_retry(detail)
                log.warning("system %d: %s", cfg.system_id, detail)
                sleep(cfg.retry_interval)
        raise Refused(f"{self.who()} refused {name}: {reason}, after {attempt} attempt(s)"
                      + (f"; {hint}" if hint else ""))

    def _wait_ack(self, command: int, sent_at: float, check) -> int | None:
        deadline = sent_at + self.config.command_timeout
        with self._ack_cond:
            while True:
                check()
                ack = self._acks.get(command)
                if ack is not None and ack[1] >= sent_at:
                    if ack[0] != MAV_RESULT_IN_PROGRESS:
                        return ack[0]
                    deadline = max(deadline, ack[1] + self.config.command_timeout)  # still working on it
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._ack_cond.wait(min(left, 0.1))


RECEIVE_BUFFER_BYTES = 4 << 20
RX_IDLE_WAIT = 0.25  # s the receive thread waits for data before it runs the watchdog (link_timeout >= 1 s)


def _roomy_receive_buffer(conn) -> None:
    """A bigger socket receive queue: PX4's onboard link sends ~400 messages a second, and on a loaded
    host the kernel dropped tens of thousands of them from the default queue (issue 12)."""
    sock = getattr(conn, "port", None)
    if hasattr(sock, "setsockopt"):
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)  # capped by rmem_max
        except OSError:
            pass
