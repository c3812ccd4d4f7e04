"""A MAVLink vehicle simulator: a kinematic multicopter that speaks real MAVLink 2 (pymavlink) over UDP/TCP.

It stands in for PX4 or ArduPilot Copter SITL where those are too heavy (tests, benches, the demo):
heartbeats with the autopilot's identity and custom modes, DO_SET_MODE / COMPONENT_ARM_DISARM /
NAV_TAKEOFF / NAV_LAND / NAV_RETURN_TO_LAUNCH / DO_CHANGE_SPEED with COMMAND_ACKs, position setpoints
(SET_POSITION_TARGET_LOCAL_NED and _GLOBAL_INT), LOCAL_POSITION_NED / GLOBAL_POSITION_INT /
EKF_STATUS_REPORT / EXTENDED_SYS_STATE telemetry honouring SET_MESSAGE_INTERVAL, and the refusals that
real autopilots make and a companion computer must survive (see ``shared/notes/autopilots.md``):

- PX4 refuses OFFBOARD unless a setpoint stream (>= 2 Hz) is already running, and runs its
  offboard-loss failsafe (hold or land, ``COM_OBL_RC_ACT``) when setpoints stop for
  ``offboard_loss_timeout`` (``COM_OF_LOSS_T``) while armed in OFFBOARD.
- ArduPilot only streams telemetry that was asked for, refuses NAV_TAKEOFF unless armed, in GUIDED,
  landed and with a ready EKF (result 4), refuses arming before the EKF is ready (optional), ignores
  position targets while landed, and disarms itself when armed on the ground without taking off.
- With a signing key (``signing_key``, or one installed by SETUP_SIGNING) it signs what it sends and
  drops, counted in ``refusals``, every message that is unsigned or signed with another key.
- What a link must survive, on request (fault switches, for tests, benches and the demo):

  - ``reboot(s)``: the autopilot restarts. The link drops (TCP clients closed and the port refused;
    UDP silent), for ``s`` seconds nothing is sent and everything received is lost; then a fresh boot
    where it is, on the ground: disarmed, boot mode, boot clock from 0, EKF anew, streams back to their
    defaults, so an ArduPilot is silent but for its heartbeat until telemetry is asked for again.
  - ``drop_link(s)``: the radio goes out (a lost link); the vehicle flies on (PX4 runs its
    offboard-loss failsafe when setpoints stop). ``disconnect()``: TCP clients closed (the vehicle
    flies on and accepts the next one; with ``new_link_silent`` that link gets no stream until it asks).
  - ``mute_heartbeats(s)`` (late heartbeats, telemetry flowing), ``mute_position(s)`` (no position
    messages, heartbeats and ACKs flowing), ``ignore_command(id)`` (a COMMAND_ACK
    that never comes), ``refuse_command(id, result)`` (an ACK that says FAILED, UNSUPPORTED, ...),
    ``refuse_mode(name)`` (only DO_SET_MODE to that mode refused), ``pilot_mode(name)`` (a pilot taking
    the mode), ``force_disarm()`` (a disarm in flight), ``set_battery(percent, over=s)`` (the battery,
    reported in SYS_STATUS and BATTERY_STATUS, drained to ``percent`` over ``s`` seconds),
    ``ekf_ready_after`` (an EKF that is never ready: a large value).

  From another process: ``fleet sim-vehicle`` reboots every vehicle it runs on SIGUSR1 (for
  ``--reboot-downtime`` s, default 3) and drops their links on SIGUSR2 (``--drop-seconds``, default
  3); run one process per vehicle to hit one. In-process, call ``SimVehicle.reboot(seconds)``.

The vehicle is a point: it moves toward its target at ``speed`` horizontally and ``climb_speed``
vertically (``land_speed`` when landing); the ground is the start altitude. Its LOCAL_NED origin (the
"EKF origin") is ``home``; GLOBAL_POSITION_INT is computed from it with pymap3d.

Each ``SimVehicle`` runs one thread. Default endpoints follow multi-vehicle SITL: PX4 instance i has
system id i+1 and sends to UDP 14540+i (the agent listens there, ``udpin:``); ArduPilot instance i
serves TCP 5760+10*i (the agent connects, ``tcp:``). Any ``url`` can be given instead, and port 0 picks
a free port (``SimVehicle.port`` / ``SimVehicle.agent_url`` tell which).
"""

from __future__ import annotations

import logging
import math
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field, fields

import numpy as np
import pymap3d
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from agent.autopilot.signing import KEY_BYTES, Refusals, sign
from fleet.errors import FleetError

log = logging.getLogger("fleet.vehicle_sim")

PX4_SITL_UDP_BASE = 14540
ARDUPILOT_SITL_TCP_BASE = 5760
# PX4 SITL's default home (Zurich), also used for ArduPilot instances unless told otherwise.
DEFAULT_HOME = (47.397742, 8.545594, 488.0)

# PX4 custom modes: (main, sub) -> name. In the heartbeat: main in bits 16-23, sub in bits 24-31.
PX4_MODES = {
    (1, 0): "MANUAL", (2, 0): "ALTCTL", (3, 0): "POSCTL", (4, 1): "AUTO.READY", (4, 2): "AUTO.TAKEOFF",
    (4, 3): "AUTO.LOITER", (4, 4): "AUTO.MISSION", (4, 5): "AUTO.RTL", (4, 6): "AUTO.LAND", (5, 0): "ACRO",
    (6, 0): "OFFBOARD", (7, 0): "STABILIZED",
}
PX4_MODE_BY_NAME = {name: key for key, name in PX4_MODES.items()}
# ArduCopter mode numbers (a subset: the ones a companion computer uses, plus the boot mode).
ARDUCOPTER_MODES = {0: "STABILIZE", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 9: "LAND",
                    16: "POSHOLD", 17: "BRAKE"}
ARDUCOPTER_MODE_BY_NAME = {name: num for num, name in ARDUCOPTER_MODES.items()}
ARDUCOPTER_ARMABLE = {"STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "POSHOLD"}

# What each mode makes the point vehicle do. Pilot modes hold: there is no RC pilot in the simulation.
_BEHAVIOUR = {
    "OFFBOARD": "offboard", "GUIDED": "guided", "AUTO.TAKEOFF": "takeoff", "AUTO.RTL": "rtl", "RTL": "rtl",
    "AUTO.LAND": "land", "LAND": "land",
}
PX4_TAKEOFF_ALT = 2.5  # MIS_TAKEOFF_ALT default

# EKF_STATUS_REPORT flags (ardupilotmega.xml EKF_STATUS_FLAGS)
EKF_READY_FLAGS = 1 | 2 | 4 | 8 | 16 | 32 | 256 | 512  # attitude, velocities, positions, predicted positions
EKF_BOOT_FLAGS = 1 | 4 | 128  # attitude, vertical velocity, constant-position mode: no GPS yet

# Messages the simulator can stream, and their default interval when asked with interval 0.
_STREAMABLE = {1: "SYS_STATUS", 24: "GPS_RAW_INT", 30: "ATTITUDE", 32: "LOCAL_POSITION_NED",
               33: "GLOBAL_POSITION_INT", 147: "BATTERY_STATUS", 193: "EKF_STATUS_REPORT", 242: "HOME_POSITION",
               245: "EXTENDED_SYS_STATE", 49: "GPS_GLOBAL_ORIGIN"}
_MAX_STREAM_HZ = 100.0

R = mavlink2  # MAV_RESULT_* and friends


class SimError(FleetError):
    """The simulator cannot start (bad option, port in use)."""


@dataclass(frozen=True)
class SimEvent:
    """Something the simulated vehicle did or was asked, with its monotonic time."""

    t: float
    kind: str  # setpoint_first, setpoint_rejected, command, mode, armed, disarmed, takeoff, landed, failsafe
    detail: dict


@dataclass
class SimVehicleConfig:
    autopilot: str = "px4"  # "px4" or "ardupilot"
    instance: int = 0
    system_id: int | None = None  # default instance + 1
    url: str | None = None  # udpout:/udpin:/tcpin:HOST:PORT; default per instance as in SITL
    host: str = "127.0.0.1"  # for the default url
    home: tuple[float, float, float] = DEFAULT_HOME  # EKF origin (lat deg, lon deg, alt m AMSL)
    start_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)  # start on the ground here (LOCAL_NED)
    speed: float = 5.0  # max horizontal speed, m/s
    climb_speed: float = 3.0  # max vertical speed, m/s
    land_speed: float = 1.5  # descent speed in LAND / RTL, m/s
    telemetry_hz: float = 20.0  # LOCAL_POSITION_NED and GLOBAL_POSITION_INT default rate
    heartbeat_hz: float = 1.0
    physics_hz: float = 50.0
    ekf_ready_after: float = 0.0  # s after start until the EKF has a GPS position
    refuse_arm_before_ekf: bool = True
    offboard_loss_timeout: float = 1.0  # PX4 COM_OF_LOSS_T
    offboard_loss_action: str = "hold"  # PX4 COM_OBL_RC_ACT: "hold" (5) or "land" (4)
    auto_disarm_after: float = 10.0  # disarm when armed on the ground this long (ArduPilot and PX4 do)
    rtl_alt: float = 15.0  # m above home
    streams_on_request: bool | None = None  # None: ArduPilot waits for SET_MESSAGE_INTERVAL, PX4 streams
    new_link_silent: bool = False  # every new TCP client starts with no stream until it asks (harsher than SITL)
    battery_percent: float = 100.0  # remaining at boot, reported in SYS_STATUS / BATTERY_STATUS
    # ATTITUDE messages a second on top of the default streams (PX4's; ArduPilot has none), as PX4's onboard
    # link sends ~400 messages a second in all (benches: the load a companion computer's parser must keep
    # up with); 0: none.
    extra_stream_hz: float = 0.0
    extra_heartbeats: bool = False  # also emit GCS, gimbal and other-companion heartbeats on the link
    refuse_commands: dict[int, int] = field(default_factory=dict)  # command id -> MAV_RESULT (tests)
    # MAVLink 2 signing key installed on the vehicle (32 bytes); None: none, it accepts anything (as PX4
    # without a key). With a key it signs what it sends and drops, counted, whatever arrives unsigned or
    # signed with another key, as PX4 and ArduPilot do. SETUP_SIGNING installs, replaces or clears it.
    signing_key: bytes | None = None

    def __post_init__(self) -> None:
        if self.autopilot not in ("px4", "ardupilot"):
            raise SimError(f"autopilot must be 'px4' or 'ardupilot', got {self.autopilot!r}")
        if not isinstance(self.instance, int) or self.instance < 0:
            raise SimError(f"instance must be an integer >= 0, got {self.instance!r}")
        if self.system_id is None:
            self.system_id = self.instance + 1
        if not 1 <= int(self.system_id) <= 254:
            raise SimError(f"system_id must be in 1..254, got {self.system_id}")
        for name in ("speed", "climb_speed", "land_speed", "telemetry_hz", "heartbeat_hz", "physics_hz",
                     "offboard_loss_timeout", "auto_disarm_after"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not value > 0 or not math.isfinite(value):
                raise SimError(f"{name} must be a positive number, got {value!r}")
        if isinstance(self.battery_percent, bool) or not isinstance(self.battery_percent, int | float) or \
                not 0 <= self.battery_percent <= 100:
            raise SimError(f"battery_percent must be in [0, 100], got {self.battery_percent!r}")
        if isinstance(self.extra_stream_hz, bool) or not isinstance(self.extra_stream_hz, int | float) or \
                not 0 <= self.extra_stream_hz <= 1000:
            raise SimError(f"extra_stream_hz must be in [0, 1000], got {self.extra_stream_hz!r}")
        if self.offboard_loss_action not in ("hold", "land"):
            raise SimError(f"offboard_loss_action must be 'hold' or 'land', got {self.offboard_loss_action!r}")
        if self.streams_on_request is None:
            self.streams_on_request = self.autopilot == "ardupilot"
        if self.signing_key is not None and len(bytes(self.signing_key)) != KEY_BYTES:
            raise SimError(f"signing_key must be {KEY_BYTES} bytes")
        if self.url is None:
            if self.autopilot == "px4":
                self.url = f"udpout:{self.host}:{PX4_SITL_UDP_BASE + self.instance}"
            else:
                self.url = f"tcpin:{self.host}:{ARDUPILOT_SITL_TCP_BASE + 10 * self.instance}"
        _parse_sim_url(self.url)


def _parse_sim_url(url: str) -> tuple[str, str, int]:
    scheme, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in ("udpout", "udpin", "tcpin") or not host or not port.isdigit() or int(port) > 65535:
        raise SimError(f"simulator url must be udpout:HOST:PORT, udpin:HOST:PORT or tcpin:HOST:PORT, got {url!r}")
    return scheme, host, int(port)


class _Peer:
    """One remote end of the link with its own MAVLink parser (TCP client or UDP address)."""

    def __init__(self, address, sock: socket.socket | None = None, key: bytes | None = None,
                 refusals: Refusals | None = None):
        self.address = address
        self.sock = sock
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True  # a refused signature is a BAD_DATA, not an exception
        if key is not None:
            sign(self.parser, key, refusals)
        self.last_seen = time.monotonic()


class _Broadcast:
    """File-like object the MAVLink encoder writes to: sends each packet to every peer."""

    def __init__(self, sim: SimVehicle):
        self.sim = sim

    def write(self, buf: bytes) -> None:
        self.sim._write(buf)


class SimVehicle:
    """A simulated multicopter on its own thread. ``SimVehicle(autopilot="px4", instance=0, ...)``."""

    def __init__(self, config: SimVehicleConfig | None = None, **options):
        if config is None:
            known = {f.name for f in fields(SimVehicleConfig)}
            unknown = sorted(set(options) - known)
            if unknown:
                raise SimError(f"unknown simulator option(s): {', '.join(unknown)}")
            config = SimVehicleConfig(**options)
        elif options:
            raise SimError("give either a SimVehicleConfig or keyword options, not both")
        self.config = config
        self.system_id = int(config.system_id)
        self._scheme, self._host, self._port = _parse_sim_url(config.url)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None  # UDP socket or TCP listening socket
        self._peers: dict = {}  # address -> _Peer
        self._udp_dest = None
        out = _Broadcast(self)
        self._mav = mavlink2.MAVLink(out, srcSystem=self.system_id, srcComponent=1)
        # Heartbeats of other components that a companion computer must ignore (GCS, gimbal, companion).
        self._noise = [
            (mavlink2.MAVLink(out, srcSystem=255, srcComponent=190), mavlink2.MAV_TYPE_GCS),
            (mavlink2.MAVLink(out, srcSystem=self.system_id, srcComponent=154), mavlink2.MAV_TYPE_GIMBAL),
            (mavlink2.MAVLink(out, srcSystem=self.system_id, srcComponent=195), mavlink2.MAV_TYPE_ONBOARD_CONTROLLER),
        ]
        self._home = tuple(float(v) for v in config.home)
        self._silent_until = 0.0  # link down (radio out, or rebooting): nothing sent, everything received dropped
        self._boot_at: float | None = None  # a reboot in progress: the vehicle boots again at this time
        self._ignore: set[int] = set()  # commands dropped without an ACK (tests)
        self._reboot_sockets = False
        self._heartbeat_muted_until = 0.0
        self._position_muted_until = 0.0
        self._events: list[SimEvent] = []
        self._refuse = dict(config.refuse_commands)
        self._refuse_modes: dict[str, int] = {}  # mode name -> MAV_RESULT for DO_SET_MODE to it (tests)
        self._battery = float(config.battery_percent)
        self._battery_drain: tuple[float, float, float, float] | None = None  # from %, to %, since, over s
        self._last_write: float | None = None
        self._send_gap_max = 0.0  # longest time between two packets sent while the link was up
        self._disconnect = False
        self._signing_key: bytes | None = None
        self.refusals = Refusals()  # what signing refused: unsigned or wrongly signed messages
        self._set_signing_key(None if config.signing_key is None else bytes(config.signing_key))
        self._reset_state()

    def _reset_state(self) -> None:
        c = self.config
        self._t_boot = time.monotonic()
        self._pos = np.array(c.start_ned, dtype=float)
        self._vel = np.zeros(3)
        self._ground_z = float(c.start_ned[2])
        self._armed = False
        self._armed_on_ground_since: float | None = None
        self._mode = "AUTO.LOITER" if c.autopilot == "px4" else "STABILIZE"
        self._hold_point = self._pos.copy()
        self._offboard_sp: np.ndarray | None = None  # last OFFBOARD position setpoint (NED)
        self._guided_target: np.ndarray | None = None
        self._takeoff_z: float | None = None  # target z (NED) of a takeoff in progress
        self._rtl_phase = "climb"
        self._speed_limit = c.speed
        self._setpoint_times: deque[float] = deque(maxlen=16384)  # 13 min at 20 Hz: long bench windows
        # Everything sent before this instant has been read: the offboard-loss failsafe judges the
        # setpoint stream up to here, not up to `now`. A real autopilot has a processor of its own;
        # this thread shares one with the agents, and a stall of its own is not the stream's gap.
        self._listened_at: float | None = None
        self._setpoints_received = 0
        self._last_setpoint_ned: np.ndarray | None = None
        self._commands_from: set = set()
        self._streams = self._default_streams()
        self._stream_due: dict[int, float] = {}
        self._oneshots: list[int] = []

    def _default_streams(self) -> dict[int, float]:
        c = self.config
        if c.streams_on_request:
            return {}  # ArduPilot: nothing but the heartbeat until asked
        streams = {32: 1.0 / c.telemetry_hz, 33: 1.0 / c.telemetry_hz, 245: 0.5, 1: 1.0}
        if c.extra_stream_hz > 0:
            streams[30] = 1.0 / c.extra_stream_hz
        return streams

    # ---------------------------------------------------------------- lifecycle

    def start(self) -> SimVehicle:
        """Open the socket (errors raise SimError here, not on the thread) and start the simulation thread."""
        if self._thread is not None:
            return self
        try:
            if self._scheme == "tcpin":
                sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                sock.bind((self._host, self._port))
                sock.listen(4)
            else:
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                if self._scheme == "udpin":
                    sock.bind((self._host, self._port))
                else:
                    sock.bind((self._host, 0))
                    self._udp_dest = (socket.gethostbyname(self._host), self._port)
            sock.setblocking(False)
        except OSError as exc:
            raise SimError(f"simulated vehicle {self.system_id} cannot open {self.config.url}: {exc}") from None
        self._sock = sock
        if self._scheme != "udpout":
            self._port = sock.getsockname()[1]
        self._stop.clear()
        with self._lock:
            self._reset_state()
            self._events: list[SimEvent] = []
            self._refuse = dict(self.config.refuse_commands)
        self._thread = threading.Thread(target=self._run, name=f"sim-vehicle-{self.system_id}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close every socket. Safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for peer in list(self._peers.values()):
            if peer.sock is not None:
                _close_quietly(peer.sock)
        self._peers.clear()
        if self._sock is not None:
            _close_quietly(self._sock)
            self._sock = None

    def __enter__(self) -> SimVehicle:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---------------------------------------------------------------- what tests and tools read

    @property
    def port(self) -> int:
        """The port of the link: bound port for udpin/tcpin (real one when 0 was asked), peer port for udpout."""
        return self._port

    @property
    def agent_url(self) -> str:
        """The connection string an agent's MavlinkAutopilot should use to reach this vehicle."""
        if self._scheme == "udpout":
            return f"udpin:{self._host}:{self._port}"
        if self._scheme == "udpin":
            return f"udpout:{self._host}:{self._port}"
        return f"tcp:{self._host}:{self._port}"

    @property
    def position_ned(self) -> np.ndarray:
        with self._lock:
            return self._pos.copy()

    @property
    def armed(self) -> bool:
        with self._lock:
            return self._armed

    @property
    def mode(self) -> str:
        with self._lock:
            return self._mode

    @property
    def landed(self) -> bool:
        with self._lock:
            return self._is_landed()

    @property
    def ekf_ready(self) -> bool:
        return time.monotonic() - self._t_boot >= self.config.ekf_ready_after

    @property
    def setpoints_received(self) -> int:
        with self._lock:
            return self._setpoints_received

    @property
    def last_setpoint_ned(self) -> np.ndarray | None:
        with self._lock:
            return None if self._last_setpoint_ned is None else self._last_setpoint_ned.copy()

    def setpoint_rate(self, window: float = 2.0) -> float:
        """Setpoints received per second over the last ``window`` seconds (0 when the stream stopped)."""
        now = time.monotonic()
        with self._lock:
            times = [t for t in self._setpoint_times if now - t <= window]
        if len(times) < 2 or now - times[-1] > 1.0:
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])

    def setpoint_times(self) -> list[float]:
        with self._lock:
            return list(self._setpoint_times)

    def events(self, kind: str | None = None) -> list[SimEvent]:
        with self._lock:
            return [e for e in self._events if kind is None or e.kind == kind]

    def first_event(self, kind: str, **match) -> SimEvent | None:
        for event in self.events(kind):
            if all(event.detail.get(k) == v for k, v in match.items()):
                return event
        return None

    def refuse_command(self, command: int, result: int = 4) -> None:
        """Answer ``command`` with ``result`` (a MAV_RESULT) instead of acting, until ``accept_command``."""
        with self._lock:
            self._refuse[int(command)] = int(result)

    def accept_command(self, command: int) -> None:
        with self._lock:
            self._refuse.pop(int(command), None)
            self._ignore.discard(int(command))

    def ignore_command(self, command: int) -> None:
        """Drop ``command`` without acting or answering (a COMMAND_ACK that never comes), until ``accept_command``."""
        with self._lock:
            self._ignore.add(int(command))

    def drop_link(self, seconds: float) -> None:
        """The radio goes out for ``seconds``: nothing sent, nothing received; the vehicle flies on (and PX4
        runs its offboard-loss failsafe when setpoints stop)."""
        with self._lock:
            self._silent_until = max(self._silent_until, time.monotonic() + float(seconds))
            self._event("link_down", seconds=float(seconds))

    def reboot(self, seconds: float = 1.0) -> None:
        """The autopilot restarts: silent for ``seconds`` (TCP clients dropped, the port closed), then it boots
        afresh where it is, on the ground: disarmed, boot mode, default streams (ArduPilot: none), EKF anew."""
        with self._lock:
            self._boot_at = time.monotonic() + float(seconds)
            self._silent_until = max(self._silent_until, self._boot_at)
            self._event("reboot", seconds=float(seconds))
        self._reboot_sockets = True  # the sim thread closes them: it owns the sockets

    def disconnect(self) -> None:
        """Close every TCP client now (the link drops; the vehicle flies on and takes the next client).
        UDP: forget the peers (the next packet from the agent makes one again)."""
        with self._lock:
            self._event("disconnect")
        self._disconnect = True  # the sim thread closes them: it owns the sockets

    def refuse_mode(self, name: str, result: int = 4) -> None:
        """Answer DO_SET_MODE to ``name`` with ``result`` (a MAV_RESULT), other modes as usual, until
        ``accept_mode``."""
        with self._lock:
            known = PX4_MODE_BY_NAME if self.config.autopilot == "px4" else ARDUCOPTER_MODE_BY_NAME
            if name not in known:
                raise SimError(f"unknown mode {name!r} for {self.config.autopilot}")
            self._refuse_modes[name] = int(result)

    def accept_mode(self, name: str) -> None:
        with self._lock:
            self._refuse_modes.pop(name, None)

    def set_battery(self, percent: float, over: float = 0.0) -> None:
        """The battery drains (or is swapped) to ``percent`` remaining, at once or linearly over ``over`` s."""
        if not 0 <= float(percent) <= 100 or not float(over) >= 0:
            raise SimError(f"battery percent must be in [0, 100] and over >= 0, got {percent!r}, {over!r}")
        with self._lock:
            if over <= 0:
                self._battery, self._battery_drain = float(percent), None
            else:
                self._battery_drain = (self._battery, float(percent), time.monotonic(), float(over))
            self._event("battery", percent=float(percent), over=float(over))

    @property
    def battery_percent(self) -> float:
        with self._lock:
            return self._battery_now()

    def _battery_now(self) -> float:
        if self._battery_drain is not None:
            start, end, t0, over = self._battery_drain
            done = min(1.0, (time.monotonic() - t0) / over)
            self._battery = start + (end - start) * done
            if done >= 1.0:
                self._battery_drain = None
        return self._battery

    def max_send_gap(self, reset: bool = False) -> float:
        """The longest time (s) between two packets the vehicle sent while its link was up: what the link
        could not have heard however well it listens. ``reset`` starts a new window."""
        with self._lock:
            gap = self._send_gap_max
            if self._last_write is not None:
                gap = max(gap, time.monotonic() - self._last_write) if self.link_up else gap
            if reset:
                self._send_gap_max = 0.0
            return gap

    def mute_position(self, seconds: float) -> None:
        """No LOCAL_POSITION_NED / GLOBAL_POSITION_INT for ``seconds`` while heartbeats and command
        ACKs go on (a telemetry stream starved on a loaded link)."""
        with self._lock:
            self._position_muted_until = time.monotonic() + float(seconds)

    def mute_heartbeats(self, seconds: float) -> None:
        """No heartbeat for ``seconds`` while everything else streams on (a loaded PX4 sending late)."""
        with self._lock:
            self._heartbeat_muted_until = time.monotonic() + float(seconds)

    def pilot_mode(self, name: str) -> None:
        """A pilot (RC or ground station) switches the mode, outside the agent's control."""
        with self._lock:
            known = PX4_MODE_BY_NAME if self.config.autopilot == "px4" else ARDUCOPTER_MODE_BY_NAME
            if name not in known:
                raise SimError(f"unknown mode {name!r} for {self.config.autopilot}")
            self._set_mode(name, "pilot")

    def force_disarm(self, why: str = "emergency stop") -> None:
        """Disarm now, in flight too (a kill switch, a crash detector)."""
        with self._lock:
            self._statustext(f"Disarmed: {why}", mavlink2.MAV_SEVERITY_CRITICAL)
            self._disarm(why)

    @property
    def link_up(self) -> bool:
        return time.monotonic() >= self._silent_until

    def status(self) -> dict:
        """A json-able snapshot: identity, link, mode, position."""
        with self._lock:
            return {
                "system_id": self.system_id, "autopilot": self.config.autopilot, "url": self.config.url,
                "agent_url": self.agent_url, "mode": self._mode, "armed": self._armed,
                "landed": self._is_landed(), "ekf_ready": self.ekf_ready,
                "battery_percent": round(self._battery_now(), 1),
                "position_ned": [round(float(v), 3) for v in self._pos],
                "home": list(self._home), "setpoints_received": self._setpoints_received,
                "peers": len(self._peers), "signing": self._signing_key is not None,
                "refused_unsigned": self.refusals.unsigned, "refused_bad_signature": self.refusals.bad_signature,
            }

    # ---------------------------------------------------------------- the thread

    def _run(self) -> None:
        c = self.config
        physics_dt = 1.0 / c.physics_hz
        heartbeat_dt = 1.0 / c.heartbeat_hz
        now = time.monotonic()
        next_physics = now
        next_heartbeat = now
        last_physics = now
        while not self._stop.is_set():
            now = time.monotonic()
            self._outage(now)
            deadlines = [next_physics, next_heartbeat, *self._stream_due.values()]
            timeout = min(max(0.0, min(deadlines) - now), 0.05)
            listened = time.monotonic()
            try:
                self._poll(timeout)
                self._listened_at = listened  # what was queued before `listened` is drained now
            except Exception:  # one bad packet or socket hiccup must not kill the vehicle
                log.exception("simulated vehicle %d: receive failed", self.system_id)
            now = time.monotonic()
            with self._lock:
                try:
                    if now >= next_physics:
                        self._physics(min(now - last_physics, 0.2), now)
                        last_physics = now
                        next_physics = max(next_physics + physics_dt, now - physics_dt)
                    if now >= next_heartbeat:
                        self._send_heartbeat()
                        next_heartbeat = max(next_heartbeat + heartbeat_dt, now - heartbeat_dt)
                    self._send_streams(now)
                except Exception:
                    log.exception("simulated vehicle %d: step failed", self.system_id)

    def _outage(self, now: float) -> None:
        """Carry out a reboot: close the sockets at its start, boot afresh at its end (on this thread); and a
        disconnect."""
        if self._disconnect:
            self._disconnect = False
            for peer in list(self._peers.values()):
                if peer.sock is not None:
                    self._drop_peer(peer)
            if self._scheme != "tcpin":
                self._peers.clear()
        if self._reboot_sockets:
            self._reboot_sockets = False
            with self._lock:
                self._disarm("reboot")  # the motors stop with the autopilot
            for peer in list(self._peers.values()):
                if peer.sock is not None:
                    self._drop_peer(peer)
            if self._scheme == "tcpin" and self._sock is not None:
                _close_quietly(self._sock)  # SITL restarting: connection refused until it is back
                self._sock = None
        if self._boot_at is not None and now >= self._boot_at:
            with self._lock:
                self._boot_at = None
                if self._sock is None:
                    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                    sock.bind((self._host, self._port))
                    sock.listen(4)
                    sock.setblocking(False)
                    self._sock = sock
                x, y = float(self._pos[0]), float(self._pos[1])
                self._reset_state()
                self._last_write = None  # the gap of a reboot is not one the link should have heard across
                self._pos = np.array([x, y, self._ground_z])
                self._hold_point = self._pos.copy()
                self._event("booted")

    def _poll(self, timeout: float) -> None:
        sock = self._sock
        if sock is None:
            self._stop.wait(timeout)
            return
        watched = [sock] + [p.sock for p in self._peers.values() if p.sock is not None]
        readable, _, _ = select.select(watched, [], [], timeout)
        for s in readable:
            if s is sock and self._scheme == "tcpin":
                try:
                    client, address = sock.accept()
                except OSError:
                    continue
                client.settimeout(0.5)  # sendall may block briefly; a stuck client is dropped, not waited for
                client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._peers[address] = self._new_peer(address, client)
                log.info("simulated vehicle %d: TCP client %s connected", self.system_id, address)
                with self._lock:
                    if self.config.new_link_silent:
                        self._streams = self._default_streams()
                        self._stream_due.clear()
                    self._send_heartbeat()  # greet at once instead of up to 1 s later
            elif s is sock:
                while True:
                    try:
                        data, address = sock.recvfrom(65535)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        break
                    peer = self._peers.get(address)
                    if peer is None:
                        if len(self._peers) >= 8:
                            oldest = min(self._peers.values(), key=lambda p: p.last_seen)
                            del self._peers[oldest.address]
                        peer = self._peers[address] = self._new_peer(address)
                        if self._scheme == "udpin":
                            with self._lock:
                                self._send_heartbeat()
                    self._receive(peer, data)
            else:
                peer = next((p for p in self._peers.values() if p.sock is s), None)
                if peer is None:
                    continue
                try:
                    data = s.recv(65535)
                except (BlockingIOError, InterruptedError, TimeoutError):
                    continue
                except OSError:
                    data = b""
                if not data:
                    self._drop_peer(peer)
                    continue
                self._receive(peer, data)

    def _drop_peer(self, peer: _Peer) -> None:
        self._peers.pop(peer.address, None)
        if peer.sock is not None:
            _close_quietly(peer.sock)
        log.info("simulated vehicle %d: client %s gone", self.system_id, peer.address)

    def _receive(self, peer: _Peer, data: bytes) -> None:
        peer.last_seen = time.monotonic()
        if not self.link_up:
            return  # lost on the way (radio out) or nobody there (rebooting)
        try:
            messages = peer.parser.parse_buffer(data) or []
        except mavlink2.MAVError:
            return
        with self._lock:
            for msg in messages:
                kind = msg.get_type()
                if kind == "BAD_DATA":
                    continue
                handler = self._HANDLERS.get(kind)
                if handler is not None:
                    handler(self, msg)

    def _write(self, buf: bytes) -> None:
        sock = self._sock
        if sock is None or not self.link_up:
            self._last_write = None  # silent on purpose: not a gap of the vehicle's making
            return
        now = time.monotonic()
        if self._last_write is not None:
            self._send_gap_max = max(self._send_gap_max, now - self._last_write)
        self._last_write = now
        if self._scheme == "udpout":
            targets = [self._udp_dest]
        elif self._scheme == "udpin":
            targets = [p.address for p in self._peers.values()]
        else:
            for peer in list(self._peers.values()):
                try:
                    peer.sock.sendall(buf)
                except OSError:
                    self._drop_peer(peer)
            return
        for address in targets:
            try:
                sock.sendto(buf, address)
            except OSError:
                pass  # nobody listening yet: UDP just drops it, as on a real radio

    # ---------------------------------------------------------------- outgoing messages

    def _time_boot_ms(self) -> int:
        return int((time.monotonic() - self._t_boot) * 1000) & 0xFFFFFFFF

    def _send_heartbeat(self) -> None:
        if time.monotonic() < self._heartbeat_muted_until:
            return
        if self.config.extra_heartbeats:
            for mav, mav_type in self._noise:
                mav.heartbeat_send(mav_type, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE)
        base_mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self._armed:
            base_mode |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        if self.config.autopilot == "px4":
            main, sub = PX4_MODE_BY_NAME[self._mode]
            custom_mode = (main << 16) | (sub << 24)
            autopilot = mavlink2.MAV_AUTOPILOT_PX4
        else:
            custom_mode = ARDUCOPTER_MODE_BY_NAME[self._mode]
            autopilot = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
        state = mavlink2.MAV_STATE_ACTIVE if self._armed else mavlink2.MAV_STATE_STANDBY
        self._mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, autopilot, base_mode, custom_mode, state)

    def _send_streams(self, now: float) -> None:
        for msg_id in self._oneshots:
            self._send_message(msg_id)
        self._oneshots.clear()
        for msg_id, interval in list(self._streams.items()):
            due = self._stream_due.get(msg_id, now)
            if now >= due:
                self._send_message(msg_id)
                self._stream_due[msg_id] = max(due + interval, now - interval)
            else:
                self._stream_due[msg_id] = due

    def _geodetic(self) -> tuple[float, float, float]:
        lat0, lon0, alt0 = self._home
        n, e, d = self._pos
        lat, lon, alt = pymap3d.ned2geodetic(n, e, d, lat0, lon0, alt0)
        return float(lat), float(lon), float(alt)

    def _send_message(self, msg_id: int) -> None:
        if msg_id in (32, 33) and time.monotonic() < self._position_muted_until:
            return
        t_ms = self._time_boot_ms()
        lat0, lon0, alt0 = self._home
        if msg_id == 32:
            x, y, z = self._pos
            vx, vy, vz = self._vel
            self._mav.local_position_ned_send(t_ms, x, y, z, vx, vy, vz)
        elif msg_id == 33:
            lat, lon, alt = self._geodetic()
            vx, vy, vz = (int(round(v * 100)) for v in self._vel)
            heading = int(math.degrees(math.atan2(self._vel[1], self._vel[0])) % 360 * 100)
            self._mav.global_position_int_send(t_ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
                                               round(-(self._pos[2] - self._ground_z) * 1000), vx, vy, vz, heading)
        elif msg_id == 24:
            lat, lon, alt = self._geodetic()
            speed = int(np.hypot(self._vel[0], self._vel[1]) * 100)
            self._mav.gps_raw_int_send(t_ms * 1000, 3, round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
                                       80, 120, speed, 65535, 12)
        elif msg_id == 193:
            flags = EKF_READY_FLAGS if self.ekf_ready else EKF_BOOT_FLAGS
            self._mav.ekf_status_report_send(flags, 0.05, 0.05, 0.05, 0.02, 0.0)
        elif msg_id == 245:
            self._mav.extended_sys_state_send(mavlink2.MAV_VTOL_STATE_UNDEFINED, self._landed_state())
        elif msg_id == 1:
            pct = self._battery_now()
            sensors = 0x3F | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY  # gyro, accel, mag, pressure, gps; battery
            self._mav.sys_status_send(sensors, sensors, sensors, 250, self._battery_mv(pct), -1, round(pct),
                                      0, 0, 0, 0, 0, 0)
        elif msg_id == 147:
            pct = self._battery_now()
            cells = [self._battery_mv(pct) // 4] * 4 + [65535] * 6
            self._mav.battery_status_send(0, 0, 0, 32767, cells, -1, -1, -1, round(pct))
        elif msg_id == 30:
            self._mav.attitude_send(t_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        elif msg_id == 49:
            self._mav.gps_global_origin_send(round(lat0 * 1e7), round(lon0 * 1e7), round(alt0 * 1000),
                                             int(time.time() * 1e6))
        elif msg_id == 242:
            self._mav.home_position_send(round(lat0 * 1e7), round(lon0 * 1e7), round(alt0 * 1000),
                                         0.0, 0.0, self._ground_z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)

    @staticmethod
    def _battery_mv(pct: float) -> int:
        return int(4 * (3500 + 7 * pct))  # a 4S pack, 14.0 V empty to 16.8 V full

    def _landed_state(self) -> int:
        if self._is_landed():
            return mavlink2.MAV_LANDED_STATE_ON_GROUND
        if _BEHAVIOUR.get(self._mode) == "land" or (_BEHAVIOUR.get(self._mode) == "rtl" and self._rtl_phase == "land"):
            return mavlink2.MAV_LANDED_STATE_LANDING
        if self._takeoff_z is not None:
            return mavlink2.MAV_LANDED_STATE_TAKEOFF
        return mavlink2.MAV_LANDED_STATE_IN_AIR

    def _statustext(self, text: str, severity: int = mavlink2.MAV_SEVERITY_WARNING) -> None:
        self._mav.statustext_send(severity, text.encode()[:50])

    def _ack(self, msg, result: int, why: str | None = None) -> None:
        if why:
            self._statustext(why)
        self._mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        self._event("command", command=int(msg.command), result=int(result), why=why)

    def _event(self, kind: str, **detail) -> None:
        self._events.append(SimEvent(time.monotonic(), kind, detail))

    # ---------------------------------------------------------------- incoming messages

    def _for_me(self, msg) -> bool:
        return msg.target_system in (0, self.system_id)

    def _on_command_long(self, msg) -> None:
        if not self._for_me(msg) or msg.target_component not in (0, 1):
            return
        self._command(msg, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                                         msg.param7])

    def _on_command_int(self, msg) -> None:
        if not self._for_me(msg) or msg.target_component not in (0, 1):
            return
        self._command(msg, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7,
                                         msg.z])

    def _command(self, msg, command: int, p: list[float]) -> None:
        c = self.config
        self._commands_from.add((msg.get_srcSystem(), msg.get_srcComponent()))
        if command in self._ignore:
            self._event("command_ignored", command=int(command))
            return
        if command in self._refuse:
            self._ack(msg, self._refuse[command], f"command {command} refused (simulated)")
            return
        if command == mavlink2.MAV_CMD_DO_SET_MODE:
            self._cmd_set_mode(msg, p)
        elif command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            self._cmd_arm(msg, p)
        elif command == mavlink2.MAV_CMD_NAV_TAKEOFF:
            self._cmd_takeoff(msg, p)
        elif command == mavlink2.MAV_CMD_NAV_LAND:
            self._set_mode("AUTO.LAND" if c.autopilot == "px4" else "LAND", "NAV_LAND")
            self._ack(msg, R.MAV_RESULT_ACCEPTED)
        elif command == mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._set_mode("AUTO.RTL" if c.autopilot == "px4" else "RTL", "NAV_RETURN_TO_LAUNCH")
            self._ack(msg, R.MAV_RESULT_ACCEPTED)
        elif command == mavlink2.MAV_CMD_DO_CHANGE_SPEED:
            if p[1] > 0:
                self._speed_limit = min(float(p[1]), c.speed)
                self._ack(msg, R.MAV_RESULT_ACCEPTED)
            else:
                self._ack(msg, R.MAV_RESULT_DENIED, "DO_CHANGE_SPEED: speed must be > 0")
        elif command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._cmd_message_interval(msg, p)
        elif command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0])
            if msg_id in _STREAMABLE and not (msg_id == 193 and c.autopilot == "px4"):
                self._oneshots.append(msg_id)
                self._ack(msg, R.MAV_RESULT_ACCEPTED)
            else:
                self._ack(msg, R.MAV_RESULT_DENIED)
        else:
            self._ack(msg, R.MAV_RESULT_UNSUPPORTED)

    def _cmd_set_mode(self, msg, p: list[float]) -> None:
        c = self.config
        if not int(p[0]) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._ack(msg, R.MAV_RESULT_UNSUPPORTED, "DO_SET_MODE without custom mode flag")
            return
        if c.autopilot == "px4":
            name = PX4_MODES.get((int(p[1]), int(p[2]) if int(p[1]) == 4 else 0))
            if name is None:
                self._ack(msg, R.MAV_RESULT_DENIED, f"unknown PX4 mode {int(p[1])}/{int(p[2])}")
                return
            if name == "OFFBOARD" and not self._setpoint_stream_alive():
                # What PX4 answers without a prior setpoint stream ("REJECT OFFBOARD").
                self._ack(msg, R.MAV_RESULT_TEMPORARILY_REJECTED, "Switching to Offboard is currently not available")
                return
        else:
            name = ARDUCOPTER_MODES.get(int(p[1]))
            if name is None:
                self._ack(msg, R.MAV_RESULT_DENIED, f"unknown copter mode {int(p[1])}")
                return
        if name in self._refuse_modes:
            self._ack(msg, self._refuse_modes[name], f"mode change to {name} failed (simulated)")
            return
        self._set_mode(name, "DO_SET_MODE", setpoints_before=self._setpoints_received)
        self._ack(msg, R.MAV_RESULT_ACCEPTED)

    def _cmd_arm(self, msg, p: list[float]) -> None:
        c = self.config
        px4 = c.autopilot == "px4"
        if int(p[0]) == 1:
            if self._armed:
                self._ack(msg, R.MAV_RESULT_ACCEPTED)
                return
            if c.refuse_arm_before_ekf and not self.ekf_ready:
                result = R.MAV_RESULT_TEMPORARILY_REJECTED if px4 else R.MAV_RESULT_FAILED
                self._ack(msg, result, "Arming denied: EKF not ready" if px4 else "PreArm: EKF3 not ready")
                return
            if not px4 and self._mode not in ARDUCOPTER_ARMABLE:
                self._ack(msg, R.MAV_RESULT_FAILED, f"Arm: Mode not armable ({self._mode})")
                return
            self._armed = True
            self._armed_on_ground_since = time.monotonic() if self._is_landed() else None
            self._event("armed", mode=self._mode)
            self._ack(msg, R.MAV_RESULT_ACCEPTED)
        else:
            forced = int(p[1]) == 21196
            if self._armed and not self._is_landed() and not forced:
                self._ack(msg, R.MAV_RESULT_DENIED, "Disarming denied: not landed")
                return
            self._disarm("commanded")
            self._ack(msg, R.MAV_RESULT_ACCEPTED)

    def _cmd_takeoff(self, msg, p: list[float]) -> None:
        c = self.config
        if c.autopilot == "px4":
            # PX4 takes off by mode AUTO.TAKEOFF; param7 is AMSL there. Kept simple: relative, NaN = default.
            alt = PX4_TAKEOFF_ALT if not math.isfinite(p[6]) else float(p[6]) - self._home[2]
            if not self._armed:
                self._ack(msg, R.MAV_RESULT_DENIED, "Takeoff denied: disarmed")
                return
            self._takeoff_z = self._ground_z - max(alt, 1.0)
            self._set_mode("AUTO.TAKEOFF", "NAV_TAKEOFF")
            self._ack(msg, R.MAV_RESULT_ACCEPTED)
            return
        alt = float(p[6])
        why = None
        if self._mode != "GUIDED":
            why = f"Takeoff: not in GUIDED ({self._mode})"
        elif not self._armed:
            why = "Takeoff: not armed"
        elif not self._is_landed():
            why = "Takeoff: already flying"
        elif not self.ekf_ready:
            why = "Takeoff: EKF not ready"
        elif not alt > 0:
            why = "Takeoff: altitude must be above home"
        if why:
            self._ack(msg, R.MAV_RESULT_FAILED, why)
            return
        self._takeoff_z = self._ground_z - alt
        self._guided_target = None
        self._armed_on_ground_since = None
        self._event("takeoff", alt=alt)
        self._ack(msg, R.MAV_RESULT_ACCEPTED)

    def _cmd_message_interval(self, msg, p: list[float]) -> None:
        msg_id, interval_us = int(p[0]), float(p[1])
        if msg_id not in _STREAMABLE or (msg_id == 193 and self.config.autopilot == "px4"):
            self._ack(msg, R.MAV_RESULT_DENIED, f"cannot stream message {msg_id}")
            return
        if interval_us < 0:
            self._streams.pop(msg_id, None)
        else:
            default = 1.0 / self.config.telemetry_hz if msg_id in (32, 33, 30) else 1.0 if msg_id in (1, 147) else 0.5
            interval = default if interval_us == 0 else max(interval_us * 1e-6, 1.0 / _MAX_STREAM_HZ)
            self._streams[msg_id] = interval
        self._stream_due.pop(msg_id, None)
        self._ack(msg, R.MAV_RESULT_ACCEPTED)

    def _record_setpoint(self, msg) -> None:
        now = time.monotonic()
        if self._setpoints_received == 0:
            self._event("setpoint_first", mode=self._mode, armed=self._armed)
        self._setpoints_received += 1
        self._setpoint_times.append(now)

    def _on_local_setpoint(self, msg) -> None:
        if not self._for_me(msg):
            return
        self._record_setpoint(msg)
        if msg.type_mask >= 4096:
            self._event("setpoint_rejected", why=f"type_mask {msg.type_mask} has undefined bits")
            return
        if msg.coordinate_frame != mavlink2.MAV_FRAME_LOCAL_NED:
            self._event("setpoint_rejected", why=f"frame {msg.coordinate_frame} not simulated (use LOCAL_NED 1)")
            return
        if msg.type_mask & 0b111:
            return  # position ignored: velocity/acceleration targets are not simulated, the stream still counts
        self._apply_position_target(np.array([msg.x, msg.y, msg.z], dtype=float))

    def _on_global_setpoint(self, msg) -> None:
        if not self._for_me(msg):
            return
        self._record_setpoint(msg)
        if msg.type_mask >= 4096:
            self._event("setpoint_rejected", why=f"type_mask {msg.type_mask} has undefined bits")
            return
        frame = msg.coordinate_frame
        lat0, lon0, alt0 = self._home
        if frame in (mavlink2.MAV_FRAME_GLOBAL_INT, mavlink2.MAV_FRAME_GLOBAL):
            alt = msg.alt
        elif frame in (mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                       mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT):
            alt = alt0 + msg.alt  # flat terrain: terrain altitude = relative altitude
        else:
            self._event("setpoint_rejected", why=f"frame {frame} not a global frame")
            return
        if msg.type_mask & 0b111:
            return
        n, e, d = pymap3d.geodetic2ned(msg.lat_int * 1e-7, msg.lon_int * 1e-7, alt, lat0, lon0, alt0)
        self._apply_position_target(np.array([n, e, d], dtype=float))

    def _apply_position_target(self, target_ned: np.ndarray) -> None:
        self._last_setpoint_ned = target_ned
        behaviour = _BEHAVIOUR.get(self._mode)
        if self.config.autopilot == "px4":
            self._offboard_sp = target_ned  # remembered even before OFFBOARD, as PX4 does
        elif behaviour == "guided" and not self._is_landed():
            self._guided_target = target_ned
            self._takeoff_z = None  # a position target replaces a takeoff in progress (ArduCopter)

    def _on_setup_signing(self, msg) -> None:
        # With a key on, only a message signed with it gets here (the parser drops the rest): as PX4, a
        # key is installed freely while there is none, and replaced or cleared only by who holds it.
        if not self._for_me(msg):
            return
        key = bytes(msg.secret_key)
        if not any(key) and msg.initial_timestamp == 0:
            self._set_signing_key(None)
            self._event("signing", on=False, source=msg.get_srcSystem())
            return
        self._set_signing_key(key)
        self._event("signing", on=True, source=msg.get_srcSystem())

    _HANDLERS = {
        "SETUP_SIGNING": _on_setup_signing,
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "SET_POSITION_TARGET_LOCAL_NED": _on_local_setpoint,
        "SET_POSITION_TARGET_GLOBAL_INT": _on_global_setpoint,
    }

    # ---------------------------------------------------------------- signing

    def _new_peer(self, address, sock: socket.socket | None = None) -> _Peer:
        return _Peer(address, sock, self._signing_key, self.refusals)

    def _set_signing_key(self, key: bytes | None) -> None:
        """Install (or clear) the key: on what the vehicle sends and on every peer's parser."""
        self._signing_key = key
        for mav in [self._mav, *(p.parser for p in self._peers.values())]:
            if key is None:
                mav.signing.secret_key = None
                mav.signing.sign_outgoing = False
                mav.signing.allow_unsigned_callback = None
            else:
                sign(mav, key, self.refusals)

    # ---------------------------------------------------------------- behaviour

    def _setpoint_stream_alive(self) -> bool:
        now = time.monotonic()
        recent = [t for t in self._setpoint_times if now - t <= 1.0]
        return len(recent) >= 2 and now - recent[-1] <= 0.5

    def _is_landed(self) -> bool:
        return bool(self._pos[2] >= self._ground_z - 0.05)

    def _set_mode(self, name: str, why: str, **detail) -> None:
        if name != self._mode:
            self._mode = name
            self._hold_point = self._pos.copy()
            self._rtl_phase = "climb"
            if _BEHAVIOUR.get(name) != "guided":
                self._guided_target = None
            if _BEHAVIOUR.get(name) not in ("guided", "takeoff"):
                self._takeoff_z = None
        self._event("mode", mode=name, why=why, **detail)

    def _disarm(self, why: str) -> None:
        if self._armed:
            self._armed = False
            self._armed_on_ground_since = None
            self._takeoff_z = None
            self._event("disarmed", why=why)

    def _physics(self, dt: float, now: float) -> None:
        c = self.config
        if not self._armed:
            self._vel[:] = 0.0
            return
        behaviour = _BEHAVIOUR.get(self._mode, "hold")
        vertical_speed = c.climb_speed
        if behaviour == "offboard":
            heard_until = now if self._listened_at is None else min(now, self._listened_at)
            if self._setpoint_times and heard_until - self._setpoint_times[-1] > c.offboard_loss_timeout:
                action = c.offboard_loss_action
                self._set_mode("AUTO.LOITER" if action == "hold" else "AUTO.LAND", "offboard loss")
                self._event("failsafe", reason="offboard setpoints lost", action=action)
                self._statustext(f"Failsafe: no offboard, {'hold' if action == 'hold' else 'land'}",
                                 mavlink2.MAV_SEVERITY_CRITICAL)
                return
            target = self._offboard_sp if self._offboard_sp is not None else self._hold_point
        elif behaviour == "guided":
            if self._takeoff_z is not None:
                target = np.array([self._pos[0], self._pos[1], self._takeoff_z])
            elif self._guided_target is not None:
                target = self._guided_target
            else:
                target = self._hold_point
        elif behaviour == "takeoff":
            target = np.array([self._hold_point[0], self._hold_point[1], self._takeoff_z])
            if abs(self._pos[2] - self._takeoff_z) < 0.05:
                self._set_mode("AUTO.LOITER", "takeoff done")
        elif behaviour == "land":
            target = np.array([self._pos[0], self._pos[1], self._ground_z])
            vertical_speed = c.land_speed
        elif behaviour == "rtl":
            target, vertical_speed = self._rtl_target()
        else:
            target = self._hold_point
        was_landed = self._is_landed()
        self._move_toward(target, dt, vertical_speed)
        if self._takeoff_z is not None and abs(self._pos[2] - self._takeoff_z) < 0.05 and behaviour == "guided":
            self._takeoff_z = None
            self._hold_point = self._pos.copy()
            self._event("takeoff_done", z=float(self._pos[2]))
        landed = self._is_landed()
        if landed and not was_landed:
            self._event("landed", mode=self._mode)
            if behaviour in ("land", "rtl"):
                self._disarm("landed")
                return
        if landed:
            if self._armed_on_ground_since is None:
                self._armed_on_ground_since = now
            elif now - self._armed_on_ground_since > c.auto_disarm_after and self._takeoff_z is None:
                self._disarm("auto-disarm: armed on the ground without taking off")
                self._statustext("Disarming: landed too long without takeoff")
        else:
            self._armed_on_ground_since = None

    def _rtl_target(self) -> tuple[np.ndarray, float]:
        c = self.config
        rtl_z = self._ground_z - c.rtl_alt
        home_xy = np.array(self.config.start_ned[:2], dtype=float)
        if self._rtl_phase == "climb":
            if np.hypot(*(self._pos[:2] - home_xy)) < 1.0 or self._pos[2] <= rtl_z + 0.05:
                self._rtl_phase = "return"
            else:
                return np.array([self._pos[0], self._pos[1], rtl_z]), c.climb_speed
        if self._rtl_phase == "return":
            if np.hypot(*(self._pos[:2] - home_xy)) < 0.1:
                self._rtl_phase = "land"
            else:
                return np.array([home_xy[0], home_xy[1], self._pos[2]]), c.climb_speed
        return np.array([home_xy[0], home_xy[1], self._ground_z]), c.land_speed

    def _move_toward(self, target: np.ndarray, dt: float, vertical_speed: float) -> None:
        delta = target - self._pos
        horizontal = float(np.hypot(delta[0], delta[1]))
        max_h = self._speed_limit * dt
        step = np.zeros(3)
        if horizontal > 1e-9:
            step[:2] = delta[:2] * min(1.0, max_h / horizontal)
        step[2] = float(np.clip(delta[2], -vertical_speed * dt, vertical_speed * dt))
        if self._is_landed() and step[2] >= 0:
            step[:2] = 0.0  # no sliding along the ground: it has to lift off first
        new = self._pos + step
        new[2] = min(new[2], self._ground_z)
        self._vel = (new - self._pos) / dt if dt > 0 else np.zeros(3)
        self._pos = new


def _close_quietly(sock: socket.socket) -> None:
    try:
        sock.close()
    except OSError:
        pass


def sim_home(origin: tuple[float, float, float], offset_enu) -> tuple[float, float, float]:
    """The geodetic home of a vehicle placed ``offset_enu`` metres (east, north, up) from ``origin``."""
    lat, lon, alt = pymap3d.enu2geodetic(*[float(v) for v in offset_enu], *origin)
    return float(lat), float(lon), float(alt)


def start_vehicles(count: int, autopilot: str = "px4", *, base_port: int | None = None, host: str = "127.0.0.1",
                   origin: tuple[float, float, float] = DEFAULT_HOME, spacing: float = 0.0,
                   **options) -> list[SimVehicle]:
    """Start ``count`` simulated vehicles on the per-instance SITL ports (or from ``base_port``).

    PX4 instance i: system id i+1, sends to UDP base+i (default 14540+i). ArduPilot instance i: system id
    i+1, serves TCP base+10*i (default 5760+10*i). ``base_port=0`` picks free ports instead (each vehicle
    listens; read ``agent_url``). ``spacing`` puts instance i's home ``i * spacing`` metres
    east of ``origin``, so that vehicles do not start on top of each other. On any failure, the ones
    already started are stopped.
    """
    if count < 1:
        raise SimError(f"need at least one vehicle, got {count}")
    if autopilot not in ("px4", "ardupilot"):
        raise SimError(f"autopilot must be 'px4' or 'ardupilot', got {autopilot!r}")
    vehicles: list[SimVehicle] = []
    try:
        for i in range(count):
            if base_port is None:
                url = None
            elif base_port == 0:  # free ports, for tests: the vehicle listens, agents use SimVehicle.agent_url
                url = f"udpin:{host}:0" if autopilot == "px4" else f"tcpin:{host}:0"
            elif autopilot == "px4":
                url = f"udpout:{host}:{base_port + i}"
            else:
                url = f"tcpin:{host}:{base_port + 10 * i}"
            home = sim_home(origin, (i * spacing, 0.0, 0.0))
            vehicles.append(SimVehicle(autopilot=autopilot, instance=i, url=url, host=host, home=home,
                                       **options).start())
    except BaseException:
        for vehicle in vehicles:
            vehicle.stop()
        raise
    return vehicles

