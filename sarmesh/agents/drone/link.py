"""MAVLink link to one autopilot: the only agent-side module that imports pymavlink.

``MavlinkLink(url)`` opens a transport chosen by URL and talks to the vehicle as a GCS/companion:

* ``udp://host:port`` — send to a vehicle listening there (it answers to our address);
* ``udpin://0.0.0.0:port`` — listen; answer the most recent sender;
* ``tcp://host:port`` — TCP client;
* ``serial:///dev/ttyAMA0?baud=57600`` — raw serial line (POSIX termios, no pyserial needed);
* ``sim://?sysid=1&home=lat,lon,alt&gps_lock_s=1&param.WPNAV_SPEED=1500`` — an in-process copter
  simulator on a free loopback port, owned and stopped by the link.

Query options on any URL: ``source_system``, ``source_component``, ``target_system``.

Threads: ``mavlink-rx`` receives, decodes, updates the vehicle state and wakes waiters; it reopens a
failed transport with capped exponential backoff. ``mavlink-keepalive`` sends our HEARTBEAT at 1 Hz,
detects link loss (no vehicle heartbeat for ``link_timeout_s``) and re-requests telemetry streams
after every (re)connection or vehicle reboot. Callers block only in their own thread, on waiters with
timeouts. Packets with bad CRC or framing and messages from other system ids are counted and dropped.

Every failure raises from :mod:`sarmesh.errors`: :class:`LinkTimeoutError` when the vehicle does not
answer, :class:`CommandRejectedError` (with the autopilot's latest STATUSTEXT) when it refuses,
:class:`LinkError` when the transport fails, :class:`ConfigError` for a bad URL.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import queue
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sarmesh.agents.drone.codec import (
    ARM_FORCE_MAGIC,
    EKF_CONST_POS_MODE,
    EKF_POSITION_OK,
    GLOBAL_FRAMES,
    MAV_AUTOPILOT_INVALID,
    MAV_COMP_ID_AUTOPILOT1,
    MAV_COMP_ID_MISSIONPLANNER,
    MAV_TYPE_GCS,
    TYPE_MASK_POSITION,
    TYPE_MASK_POSITION_YAW,
    TYPE_MASK_VELOCITY,
    TYPE_MASK_VELOCITY_YAW_RATE,
    CopterMode,
    FailsafeConfig,
    LandedState,
    MavCmd,
    MavFrame,
    MavResult,
    MavState,
    MissionItem,
    MissionResult,
    ModeFlag,
    ParamType,
    command_name,
    copter_mode,
    deg_e7,
    from_deg_e7,
    mission_result_name,
    mode_name,
    result_name,
)
from sarmesh.errors import CommandRejectedError, ConfigError, LinkError, LinkTimeoutError
from sarmesh.geo import GeoOrigin, wgs84_from_enu
from sarmesh.lifetime import Closing
from sarmesh.middleware.backends import BackendURL, parse_url

log = logging.getLogger(__name__)

DEFAULT_STREAMS_HZ: dict[int, float] = {
    33: 10.0,  # GLOBAL_POSITION_INT
    32: 10.0,  # LOCAL_POSITION_NED
    30: 10.0,  # ATTITUDE
    24: 2.0,  # GPS_RAW_INT
    1: 2.0,  # SYS_STATUS
    147: 1.0,  # BATTERY_STATUS
    245: 2.0,  # EXTENDED_SYS_STATE
    193: 1.0,  # EKF_STATUS_REPORT
    42: 1.0,  # MISSION_CURRENT
    242: 0.5,  # HOME_POSITION
}
"""Telemetry requested with SET_MESSAGE_INTERVAL after every connection (message id → Hz)."""

_BOOT_REQUESTS = (148, 242, 245)  # AUTOPILOT_VERSION, HOME_POSITION, EXTENDED_SYS_STATE, once per connection
_TIMESTAMPED = frozenset({"GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "SYSTEM_TIME"})
_SYS_STATUS_AHRS = 2097152
_SYS_STATUS_PREARM = 268435456
_SYS_STATUS_GPS = 32


# ---------------------------------------------------------------------------- values


@dataclass(frozen=True)
class GlobalPosition:
    """GLOBAL_POSITION_INT: WGS84 degrees, altitude AMSL and above home (m), NED velocity (m/s)."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    rel_alt_m: float
    vn_mps: float
    ve_mps: float
    vd_mps: float
    heading_deg: float | None


@dataclass(frozen=True)
class LocalPosition:
    """LOCAL_POSITION_NED: metres from the EKF origin and m/s, north-east-down."""

    north_m: float
    east_m: float
    down_m: float
    vn_mps: float
    ve_mps: float
    vd_mps: float


@dataclass(frozen=True)
class Attitude:
    """ATTITUDE: roll, pitch, yaw (heading CW from north) in radians; yaw rate in rad/s."""

    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    yaw_rate_radps: float


@dataclass(frozen=True)
class Battery:
    """Battery from SYS_STATUS / BATTERY_STATUS; None where the autopilot reports "unknown"."""

    voltage_v: float | None
    current_a: float | None
    remaining_frac: float | None
    consumed_mah: float | None


@dataclass(frozen=True)
class Home:
    """HOME_POSITION: WGS84 degrees and altitude AMSL (m)."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float


@dataclass(frozen=True)
class VehicleState:
    """A snapshot of what the link knows about the vehicle (stamps are ``time.monotonic()`` seconds)."""

    link_ok: bool
    system_id: int | None
    armed: bool
    mode: int | None
    mode_name: str
    system_status: int
    position: GlobalPosition | None
    local: LocalPosition | None
    attitude: Attitude | None
    battery: Battery | None
    gps_fix_type: int
    satellites: int
    gps_ok: bool
    ekf_ok: bool
    prearm_ok: bool | None
    landed_state: int
    home: Home | None
    mission_seq: int
    mission_total: int
    last_heartbeat_s: float | None
    updated_s: float

    @property
    def in_air(self) -> bool:
        """True when EXTENDED_SYS_STATE says airborne (or taking off / landing)."""
        return self.landed_state in (LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING)


@dataclass(frozen=True)
class LinkStats:
    """Counters since the link was opened."""

    packets_rx: int
    packets_tx: int
    heartbeats_rx: int
    malformed: int
    foreign_system: int
    unknown_message: int
    reconnects: int
    link_losses: int
    vehicle_reboots: int
    stream_requests: int


@dataclass(frozen=True)
class CommandAck:
    """A final COMMAND_ACK."""

    command: int
    result: int
    progress: int
    result_param2: int


@dataclass(frozen=True)
class StatusText:
    """A STATUSTEXT from the vehicle (chunks reassembled)."""

    severity: int
    text: str
    stamp_s: float


@dataclass(frozen=True)
class ImageCaptured:
    """CAMERA_IMAGE_CAPTURED: where the vehicle was when image ``index`` was taken."""

    index: int
    success: bool
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    rel_alt_m: float
    q: tuple[float, float, float, float]
    time_boot_ms: int
    time_utc_us: int
    file_url: str


@dataclass(frozen=True)
class MissionItemReached:
    """MISSION_ITEM_REACHED ``seq`` (mission sequence numbers: 0 is home, our items start at 1)."""

    seq: int


@dataclass(frozen=True)
class ConnectionChanged:
    """The vehicle link came up (``link_ok``) or was lost; ``reason`` says why."""

    link_ok: bool
    reason: str


LinkEvent = StatusText | ImageCaptured | MissionItemReached | ConnectionChanged


E = TypeVar("E")


class EventQueue(Generic[E]):
    """Events of the chosen types delivered by the receive thread; :meth:`get` blocks with a timeout."""

    def __init__(self, kinds: tuple[type[E], ...]) -> None:
        self.kinds = kinds
        self._q: queue.SimpleQueue[E] = queue.SimpleQueue()

    def _offer(self, event: object) -> None:
        if isinstance(event, self.kinds):
            self._q.put(event)

    def get(self, timeout_s: float) -> E:
        """The next event; :class:`LinkTimeoutError` if none arrives within ``timeout_s``."""
        try:
            return self._q.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            names = ", ".join(k.__name__ for k in self.kinds)
            raise LinkTimeoutError(f"no {names} within {timeout_s:.1f}s") from None


# ---------------------------------------------------------------------------- transports


class _Transport:
    """A byte pipe to the vehicle. ``datagram`` transports deliver whole packets per read."""

    datagram = True
    description = ""

    def open(self) -> None:
        raise NotImplementedError

    def recv(self, timeout_s: float) -> bytes | None:
        """Bytes, or None on timeout; raise OSError when the pipe failed."""
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def shutdown(self) -> None:
        """Close for good (also stops anything the transport owns)."""
        self.close()


class _UdpOut(_Transport):
    def __init__(self, host: str, port: int) -> None:
        self.addr = (host, port)
        self.description = f"udp://{host}:{port}"
        self._sock: socket.socket | None = None

    def open(self) -> None:
        infos = socket.getaddrinfo(self.addr[0], self.addr[1], type=socket.SOCK_DGRAM)
        family, _, _, _, sockaddr = infos[0]
        self.addr = (str(sockaddr[0]), int(sockaddr[1]))
        sock = socket.socket(family, socket.SOCK_DGRAM)
        sock.setblocking(False)
        self._sock = sock

    def recv(self, timeout_s: float) -> bytes | None:
        sock = self._sock
        if sock is None:
            raise OSError("transport closed")
        readable, _, _ = select.select([sock], [], [], timeout_s)
        if not readable:
            return None
        try:
            data, _addr = sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return None  # ICMP port-unreachable while the vehicle is down: keep listening
        return data

    def send(self, data: bytes) -> None:
        sock = self._sock
        if sock is None:
            raise OSError("transport closed")
        with contextlib.suppress(ConnectionRefusedError, BlockingIOError):
            sock.sendto(data, self.addr)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    @property
    def local_address(self) -> tuple[str, int]:
        if self._sock is None:
            raise LinkError("transport closed")
        if self._sock.getsockname()[1] == 0:
            self._sock.bind(("", 0))  # an unbound UDP socket gets its port on first send; fix it now
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)


class _UdpIn(_Transport):
    def __init__(self, host: str, port: int) -> None:
        self.bind = (host or "0.0.0.0", port)
        self.description = f"udpin://{self.bind[0]}:{port}"
        self._sock: socket.socket | None = None
        self.peer: tuple[str, int] | None = None

    def open(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(self.bind)
        sock.setblocking(False)
        self._sock = sock

    @property
    def local_address(self) -> tuple[str, int]:
        if self._sock is None:
            raise LinkError("transport closed")
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    def recv(self, timeout_s: float) -> bytes | None:
        sock = self._sock
        if sock is None:
            raise OSError("transport closed")
        readable, _, _ = select.select([sock], [], [], timeout_s)
        if not readable:
            return None
        try:
            data, addr = sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return None
        self.peer = (str(addr[0]), int(addr[1]))
        return data

    def send(self, data: bytes) -> None:
        sock = self._sock
        if sock is None:
            raise OSError("transport closed")
        if self.peer is not None:  # nobody to talk to until the vehicle has sent us something
            with contextlib.suppress(ConnectionRefusedError, BlockingIOError):
                sock.sendto(data, self.peer)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


class _Tcp(_Transport):
    datagram = False

    def __init__(self, host: str, port: int) -> None:
        self.addr = (host, port)
        self.description = f"tcp://{host}:{port}"
        self._sock: socket.socket | None = None

    def open(self) -> None:
        sock = socket.create_connection(self.addr, timeout=2.0)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(None)
        self._sock = sock

    def recv(self, timeout_s: float) -> bytes | None:
        sock = self._sock
        if sock is None:
            raise OSError("transport closed")
        readable, _, _ = select.select([sock], [], [], timeout_s)
        if not readable:
            return None
        data = sock.recv(65536)
        if not data:
            raise ConnectionResetError("vehicle closed the TCP connection")
        return data

    def send(self, data: bytes) -> None:
        sock = self._sock
        if sock is None:
            raise OSError("transport closed")
        sock.sendall(data)

    def close(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.shutdown(socket.SHUT_RDWR)
            self._sock.close()
            self._sock = None


class _Serial(_Transport):
    datagram = False

    def __init__(self, path: str, baud: int) -> None:
        import termios

        speed = getattr(termios, f"B{baud}", None)
        if speed is None:
            raise ConfigError(f"serial baud rate {baud} is not supported by this system's termios")
        self._speed = int(speed)
        self.path = path
        self.description = f"serial://{path}?baud={baud}"
        self._fd: int | None = None

    def open(self) -> None:
        import termios
        import tty

        fd = os.open(self.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            tty.setraw(fd)
            attrs = termios.tcgetattr(fd)
            attrs[4] = attrs[5] = self._speed
            attrs[2] = (attrs[2] | termios.CLOCAL | termios.CREAD) & ~termios.CRTSCTS
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except (termios.error, OSError):
            os.close(fd)
            raise
        self._fd = fd

    def recv(self, timeout_s: float) -> bytes | None:
        fd = self._fd
        if fd is None:
            raise OSError("transport closed")
        readable, _, _ = select.select([fd], [], [], timeout_s)
        if not readable:
            return None
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return None
        if not data:
            raise OSError(f"serial device {self.path} closed")
        return data

    def send(self, data: bytes) -> None:
        fd = self._fd
        if fd is None:
            raise OSError("transport closed")
        view = memoryview(data)
        deadline = time.monotonic() + 1.0
        while view:
            try:
                n = os.write(fd, view)
            except BlockingIOError:
                n = 0
            view = view[n:]
            if view:
                if time.monotonic() > deadline:
                    raise OSError(f"serial device {self.path} stalled")
                select.select([], [fd], [], 0.05)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class _Sim(_UdpOut):
    """An in-process :class:`~sarmesh.agents.drone.sim.CopterSim` behind a loopback UDP transport."""

    def __init__(self, url: BackendURL) -> None:
        from sarmesh.agents.drone.cli import DEFAULT_HOME
        from sarmesh.agents.drone.sim import CopterSim

        q = url.query
        home = DEFAULT_HOME
        if "home" in q:
            try:
                parts = [float(v) for v in q["home"].split(",")]
                home = GeoOrigin(parts[0], parts[1], parts[2] if len(parts) > 2 else 0.0)
            except (ValueError, IndexError) as exc:
                raise ConfigError(f"sim URL {url.raw!r}: home must be 'lat,lon[,alt]'") from exc
        try:
            params = {k.removeprefix("param.").upper(): float(v) for k, v in q.items() if k.startswith("param.")}
            if "gps_lock_s" in q:
                params["SIM_GPS_LOCK_S"] = float(q["gps_lock_s"])
            self.sim = CopterSim(
                port=0,
                sysid=int(q.get("sysid", "1")),
                home=home,
                params=params,
                loop_hz=float(q.get("loop_hz", "100")),
                prearm_fail=q.get("prearm_fail"),
            )
        except (ValueError, KeyError) as exc:
            raise ConfigError(f"sim URL {url.raw!r}: {exc}") from exc
        self.sim.start()
        super().__init__(*self.sim.address)
        self.description = f"sim://{self.sim.address[0]}:{self.sim.address[1]}"

    def shutdown(self) -> None:
        self.close()
        self.sim.stop()


def _transport_for(url: BackendURL) -> _Transport:
    scheme = url.scheme
    if scheme in ("udp", "udpout", "udpin", "tcp") and (url.port is None or (scheme != "udpin" and not url.host)):
        raise ConfigError(f"MAVLink URL {url.raw!r} needs host:port")
    if scheme in ("udp", "udpout"):
        return _UdpOut(url.host, int(url.port or 0))
    if scheme == "udpin":
        return _UdpIn(url.host, int(url.port or 0))
    if scheme == "tcp":
        return _Tcp(url.host, int(url.port or 0))
    if scheme == "serial":
        path = url.path or url.host
        if not path:
            raise ConfigError(f"serial URL {url.raw!r} has no device path")
        try:
            baud = int(url.query.get("baud", "57600"))
        except ValueError as exc:
            raise ConfigError(f"serial URL {url.raw!r}: bad baud rate") from exc
        return _Serial(path, baud)
    if scheme == "sim":
        return _Sim(url)
    raise ConfigError(f"MAVLink URL scheme {scheme!r} in {url.raw!r} is not one of udp, udpin, tcp, serial, sim")


# ---------------------------------------------------------------------------- link


class _Waiter:
    def __init__(self, match: Callable[[Any], bool]) -> None:
        self.match = match
        self.q: queue.SimpleQueue[Any] = queue.SimpleQueue()

    def get(self, timeout_s: float) -> Any | None:
        try:
            return self.q.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return None


class _Backoff:
    """Capped exponential backoff: initial, 2×, 4× ... up to ``cap_s``."""

    def __init__(self, initial_s: float, cap_s: float) -> None:
        self.initial_s, self.cap_s = initial_s, cap_s
        self._next = initial_s

    def next(self) -> float:
        delay = self._next
        self._next = min(self.cap_s, self._next * 2.0)
        return delay

    def reset(self) -> None:
        self._next = self.initial_s


@dataclass
class _Mutable:
    link_ok: bool = False
    system_id: int | None = None
    component_id: int = MAV_COMP_ID_AUTOPILOT1
    armed: bool = False
    mode: int | None = None
    system_status: int = MavState.UNINIT
    position: GlobalPosition | None = None
    local: LocalPosition | None = None
    attitude: Attitude | None = None
    voltage_v: float | None = None
    current_a: float | None = None
    remaining_frac: float | None = None
    consumed_mah: float | None = None
    battery_seen: bool = False
    gps_fix_type: int = 0
    satellites: int = 0
    ekf_flags: int | None = None
    sensors_health: int | None = None
    sensors_present: int = 0
    landed_state: int = LandedState.UNDEFINED
    home: Home | None = None
    mission_seq: int = 0
    mission_total: int = 0
    last_heartbeat_s: float | None = None
    last_boot_ms: int | None = None
    updated_s: float = 0.0
    seen_s: dict[int, float] = field(default_factory=dict)


class MavlinkLink(Closing):
    """One MAVLink vehicle behind a URL. Thread-safe; blocking calls take timeouts; ``close()`` twice is fine.

    The link acts as a GCS (``source_system`` 255 by default, which is what ArduPilot's GCS failsafe
    listens to). ``target_system`` None locks onto the first autopilot heartbeat.
    """

    def __init__(
        self,
        url: str,
        *,
        source_system: int | None = None,
        source_component: int | None = None,
        target_system: int | None = None,
        heartbeat_period_s: float = 1.0,
        link_timeout_s: float = 3.0,
        command_timeout_s: float = 1.0,
        command_retries: int = 3,
        streams_hz: Mapping[int, float] | None = None,
        backoff_initial_s: float = 0.1,
        backoff_max_s: float = 5.0,
    ) -> None:
        parsed = parse_url(url)
        q = parsed.query
        try:
            self.source_system = int(q.get("source_system", source_system if source_system is not None else 255))
            self.source_component = int(q.get("source_component", source_component or MAV_COMP_ID_MISSIONPLANNER))
            wanted = q.get("target_system", target_system)
            self._wanted_target = int(wanted) if wanted is not None else None
        except ValueError as exc:
            raise ConfigError(f"MAVLink URL {url!r}: bad system/component id: {exc}") from exc
        if not 1 <= self.source_system <= 255 or not 0 <= self.source_component <= 255:
            raise ConfigError(f"MAVLink ids out of range in {url!r}")
        self.url = url
        self.heartbeat_period_s = heartbeat_period_s
        self.link_timeout_s = link_timeout_s
        self.command_timeout_s = command_timeout_s
        self.command_retries = max(1, command_retries)
        self.streams_hz = dict(DEFAULT_STREAMS_HZ if streams_hz is None else streams_hz)
        self._backoff = _Backoff(backoff_initial_s, backoff_max_s)
        self._transport = _transport_for(parsed)
        self._mav = mavlink2.MAVLink(self, srcSystem=self.source_system, srcComponent=self.source_component)
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self._tx_lock = threading.Lock()
        self._cv = threading.Condition()
        self._st = _Mutable(system_id=self._wanted_target)
        self._snapshot: VehicleState | None = None
        self._waiters: list[_Waiter] = []
        self._queues: list[EventQueue[Any]] = []
        self._listeners: list[Callable[[LinkEvent], None]] = []
        self._texts: deque[tuple[int, StatusText]] = deque(maxlen=64)
        self._text_seq = 0
        self._text_chunks: dict[int, list[str]] = {}
        self._cmd_locks: dict[int, threading.Lock] = {}
        self._mission_lock = threading.Lock()
        self._param_lock = threading.Lock()
        self._setup_due = False
        self._setup_check_s: float | None = None
        self._setup_retries = 0
        self._counts = dict.fromkeys(
            (
                "packets_rx",
                "packets_tx",
                "heartbeats_rx",
                "malformed",
                "foreign_system",
                "unknown_message",
                "reconnects",
                "link_losses",
                "vehicle_reboots",
                "stream_requests",
            ),
            0,
        )
        self._closed = threading.Event()
        self._transport_ok = False
        self._open_transport(first=True)
        self._rx = threading.Thread(target=self._rx_loop, name="mavlink-rx", daemon=True)
        self._keepalive = threading.Thread(target=self._keepalive_loop, name="mavlink-keepalive", daemon=True)
        self._rx.start()
        self._keepalive.start()

    @classmethod
    def from_url(cls, url: str | BackendURL, **options: Any) -> MavlinkLink:
        """Open a link from a URL string or an already parsed :class:`BackendURL`."""
        return cls(url.raw if isinstance(url, BackendURL) else url, **options)

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        """Stop the threads and close the transport (and an owned simulator); idempotent."""
        if self._closed.is_set():
            return
        self._closed.set()
        for thread in (self._rx, self._keepalive):
            if thread is not threading.current_thread():
                thread.join(timeout=3.0)
        with self._tx_lock:
            self._transport.shutdown()
        with self._cv:
            self._cv.notify_all()

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed.is_set()

    @property
    def transport_description(self) -> str:
        """Where the link talks to (``udp://127.0.0.1:14550``...)."""
        return self._transport.description

    @property
    def local_address(self) -> tuple[str, int] | None:
        """The local UDP (host, port) the link receives on, None for stream transports."""
        t = self._transport
        return t.local_address if isinstance(t, _UdpIn | _UdpOut) else None

    @property
    def simulator(self) -> Any | None:
        """The in-process CopterSim of a ``sim://`` link, else None."""
        t = self._transport
        return t.sim if isinstance(t, _Sim) else None

    # ------------------------------------------------------------------ I/O plumbing
    def write(self, buf: bytes) -> None:
        """pymavlink's MAVLink.send writes packed packets here (called with ``_tx_lock`` held)."""
        self._transport.send(bytes(buf))
        self._counts["packets_tx"] += 1

    def _send(self, msg: Any) -> None:
        if self._closed.is_set():
            raise LinkError(f"MAVLink link {self.url} is closed")
        with self._tx_lock:
            if not self._transport_ok:
                raise LinkError(f"MAVLink transport {self._transport.description} is down (reconnecting)")
            try:
                self._mav.send(msg)
            except OSError as exc:
                raise LinkError(f"MAVLink send on {self._transport.description} failed: {exc}") from exc

    def _open_transport(self, first: bool = False) -> bool:
        with self._tx_lock:
            try:
                self._transport.open()
            except OSError as exc:
                self._transport_ok = False
                if first:
                    log.warning("MAVLink %s: open failed (%s); retrying in the background", self.url, exc)
                return False
            self._transport_ok = True
        return True

    def _rx_loop(self) -> None:
        while not self._closed.is_set():
            if not self._transport_ok:
                if self._closed.wait(self._backoff.next()):
                    break
                if self._open_transport():
                    self._counts["reconnects"] += 1
                continue
            try:
                data = self._transport.recv(0.2)
            except (OSError, ValueError) as exc:
                if self._closed.is_set():
                    break
                log.warning("MAVLink %s: transport failed: %s", self._transport.description, exc)
                with self._tx_lock:
                    self._transport_ok = False
                    self._transport.close()
                self._mark_lost(f"transport failed: {exc}")
                continue
            if data:
                self._receive(data)

    def _receive(self, data: bytes) -> None:
        try:
            msgs = self._parser.parse_buffer(data) or []
        except mavlink2.MAVError:
            msgs = []
            self._counts["malformed"] += 1
            self._reset_parser()
        if self._transport.datagram and self._parser.buf_len() > 0:
            self._counts["malformed"] += 1
            self._reset_parser()
        events: list[LinkEvent] = []
        with self._cv:
            for msg in msgs:
                self._dispatch(msg, events)
            self._snapshot = None
            self._cv.notify_all()
        for event in events:
            self._emit(event)

    def _reset_parser(self) -> None:
        # A UDP datagram holds whole packets; leftovers are a torn packet that must not eat the next one.
        self._parser.buf = bytearray()
        self._parser.buf_index = 0
        self._parser.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _emit(self, event: LinkEvent) -> None:
        with self._cv:
            queues, listeners = list(self._queues), list(self._listeners)
        for q in queues:
            q._offer(event)
        for fn in listeners:
            try:
                fn(event)
            except Exception:  # a listener bug must not kill the receive thread
                log.exception("MAVLink event listener %r failed", fn)

    def _mark_lost(self, reason: str) -> None:
        with self._cv:
            was = self._st.link_ok
            self._st.link_ok = False
            self._snapshot = None
            self._cv.notify_all()
        if was:
            self._counts["link_losses"] += 1
            self._emit(ConnectionChanged(False, reason))

    # ------------------------------------------------------------------ decoding (rx thread, _cv held)
    def _dispatch(self, msg: Any, events: list[LinkEvent]) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._counts["malformed"] += 1
            return
        if mtype.startswith("UNKNOWN_"):
            self._counts["unknown_message"] += 1
            return
        st = self._st
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        now = time.monotonic()
        if st.system_id is None:
            if (
                mtype == "HEARTBEAT"
                and msg.type != MAV_TYPE_GCS
                and msg.autopilot != MAV_AUTOPILOT_INVALID
                and src != self.source_system
            ):
                st.system_id, st.component_id = src, comp
                log.info("MAVLink %s: locked onto system %d component %d", self.url, src, comp)
            else:
                self._counts["foreign_system"] += 1
                return
        if src != st.system_id:
            self._counts["foreign_system"] += 1
            return
        self._counts["packets_rx"] += 1
        st.updated_s = now
        st.seen_s[msg.get_msgId()] = now
        for waiter in self._waiters:
            if waiter.match(msg):
                waiter.q.put(msg)
        if mtype in _TIMESTAMPED:
            boot = int(msg.time_boot_ms)
            if st.last_boot_ms is not None and boot + 1000 < st.last_boot_ms:
                self._counts["vehicle_reboots"] += 1
                self._setup_due = True
                events.append(StatusText(6, "vehicle rebooted (link re-requests telemetry)", now))
            st.last_boot_ms = boot
        handler = getattr(self, f"_on_{mtype.lower()}", None)
        if handler is not None:
            handler(msg, now, comp, events)

    def _on_heartbeat(self, msg: Any, now: float, comp: int, events: list[LinkEvent]) -> None:
        st = self._st
        if comp != st.component_id or msg.type == MAV_TYPE_GCS:
            return
        self._counts["heartbeats_rx"] += 1
        st.armed = bool(msg.base_mode & ModeFlag.SAFETY_ARMED)
        st.mode = int(msg.custom_mode) if msg.base_mode & ModeFlag.CUSTOM_MODE_ENABLED else None
        st.system_status = int(msg.system_status)
        st.last_heartbeat_s = now
        if not st.link_ok:
            st.link_ok = True
            self._setup_due = True
            self._backoff.reset()
            events.append(ConnectionChanged(True, f"heartbeat from system {st.system_id}"))

    def _on_global_position_int(self, msg: Any, now: float, comp: int, events: list[LinkEvent]) -> None:
        hdg = None if msg.hdg == 65535 else msg.hdg / 100.0
        self._st.position = GlobalPosition(
            from_deg_e7(msg.lat),
            from_deg_e7(msg.lon),
            msg.alt / 1000.0,
            msg.relative_alt / 1000.0,
            msg.vx / 100.0,
            msg.vy / 100.0,
            msg.vz / 100.0,
            hdg,
        )

    def _on_local_position_ned(self, msg: Any, now: float, comp: int, events: list[LinkEvent]) -> None:
        self._st.local = LocalPosition(msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)

    def _on_attitude(self, msg: Any, now: float, comp: int, events: list[LinkEvent]) -> None:
        self._st.attitude = Attitude(msg.roll, msg.pitch, msg.yaw, msg.yawspeed)

    def _on_gps_raw_int(self, msg: Any, now: float, comp: int, events: list[LinkEvent]) -> None:
        self._st.gps_fix_type = int(msg.fix_type)
        self._st.satellites = int(msg.satellites_visible)

    def _on_sys_status(self, msg: Any, now: float, comp: int, events: list[LinkEvent]) -> None:
        st = self._st
        st.battery_seen = True
        st.voltage_v = None if msg.voltage_battery == 65535 else msg.voltage_battery / 1000.0
        st.current_a = None if msg.current_battery == -1 else msg.current_battery / 100.0
        if msg.battery_remaining >= 0:
            st.remaining_frac = msg.battery_remaining / 100.0
        st.sensors_present = int(msg.onboard_control_sensors_present)
        st.sensors_health = int(msg.onboard_control_sensors_health)

    def _on_battery_status(self, msg: Any, now: float, comp: int, events: list[LinkEvent]) -> None:
        st = self._st
        if msg.id != 0:
            return
        st.battery_seen = True
        if msg.battery_remaining >= 0:
            st.remaining_frac = msg.battery_remaining / 100.0
        if msg.current_consumed >= 0:
            st.consumed_mah = float(msg.current_consumed)

    def _on_extended_sys_state(self, msg: Any, now: float, comp: int, events: list[LinkEvent]) -> None:
        self._st.landed_state = int(msg.landed_state)

    def _on_ekf_status_report(self, msg: Any, now: float, comp: int, events: list[LinkEvent]) -> None:
        self._st.ekf_flags = int(msg.flags)

    def _on_home_position(self, msg: Any, now: float, comp: int, events: list[LinkEvent]) -> None:
        self._st.home = Home(from_deg_e7(msg.latitude), from_deg_e7(msg.longitude), msg.altitude / 1000.0)

    def _on_mission_current(self, msg: Any, now: float, comp: int, events: list[LinkEvent]) -> None:
        self._st.mission_seq = int(msg.seq)
        self._st.mission_total = int(getattr(msg, "total", 0))

    def _on_mission_item_reached(self, msg: Any, now: float, comp: int, events: list[LinkEvent]) -> None:
        events.append(MissionItemReached(int(msg.seq)))

    def _on_statustext(self, msg: Any, now: float, comp: int, events: list[LinkEvent]) -> None:
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
        text = text.rstrip("\x00")
        chunk_id = int(getattr(msg, "id", 0))
        if chunk_id:
            # MAVLink 2 splits long texts into 50-character chunks sharing an id; the last one is short.
            parts = self._text_chunks.setdefault(chunk_id, [])
            parts.append(text)
            if len(text) >= 50 and len(parts) < 8:
                return
            text = "".join(self._text_chunks.pop(chunk_id))
        self._text_seq += 1
        event = StatusText(int(msg.severity), text, now)
        self._texts.append((self._text_seq, event))
        events.append(event)

    def _on_camera_image_captured(self, msg: Any, now: float, comp: int, events: list[LinkEvent]) -> None:
        url = msg.file_url if isinstance(msg.file_url, str) else bytes(msg.file_url).decode("utf-8", "replace")
        q = tuple(float(v) for v in msg.q)
        events.append(
            ImageCaptured(
                index=int(msg.image_index),
                success=msg.capture_result == 1,
                lat_deg=from_deg_e7(msg.lat),
                lon_deg=from_deg_e7(msg.lon),
                alt_amsl_m=msg.alt / 1000.0,
                rel_alt_m=msg.relative_alt / 1000.0,
                q=(q[0], q[1], q[2], q[3]),
                time_boot_ms=int(msg.time_boot_ms),
                time_utc_us=int(msg.time_utc),
                file_url=url.rstrip("\x00"),
            )
        )

    # ------------------------------------------------------------------ keepalive thread
    def _keepalive_loop(self) -> None:
        next_hb = 0.0
        while not self._closed.wait(0.05):
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + self.heartbeat_period_s
                with contextlib.suppress(LinkError):
                    self._send(self._mav.heartbeat_encode(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MavState.ACTIVE))
            with self._cv:
                last = self._st.last_heartbeat_s
                lost = self._st.link_ok and last is not None and now - last > self.link_timeout_s
            if lost:
                self._mark_lost(f"no heartbeat for {self.link_timeout_s:.1f}s")
            if self._setup_due:
                self._setup_due = False
                self._request_streams(all_streams=True)
                self._setup_check_s = now + 2.0
                self._setup_retries = 0
            elif self._setup_check_s is not None and now >= self._setup_check_s:
                missing = self._request_streams(all_streams=False)
                self._setup_retries += 1
                self._setup_check_s = now + 2.0 if missing and self._setup_retries < 5 else None

    def _request_streams(self, *, all_streams: bool) -> bool:
        """Send SET_MESSAGE_INTERVAL for every (or every still silent) stream; True if any was silent."""
        with self._cv:
            target = self._st.system_id
            comp = self._st.component_id
            seen = dict(self._st.seen_s)
        if target is None:
            return False
        now = time.monotonic()
        missing = False
        for mid, hz in self.streams_hz.items():
            silent = now - seen.get(mid, 0.0) > max(2.5, 2.5 / hz) if hz > 0 else False
            if not all_streams and not silent:
                continue
            missing = missing or silent
            interval = -1.0 if hz <= 0 else 1e6 / hz
            with contextlib.suppress(LinkError):
                self._send(
                    self._mav.command_long_encode(
                        target, comp, MavCmd.SET_MESSAGE_INTERVAL, 0, mid, interval, 0, 0, 0, 0, 0
                    )
                )
                self._counts["stream_requests"] += 1
        if all_streams:
            for mid in _BOOT_REQUESTS:
                with contextlib.suppress(LinkError):
                    self._send(
                        self._mav.command_long_encode(target, comp, MavCmd.REQUEST_MESSAGE, 0, mid, 0, 0, 0, 0, 0, 0)
                    )
        return missing

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> VehicleState:
        """The current vehicle snapshot (cheap; rebuilt only after new telemetry)."""
        with self._cv:
            return self._build_snapshot()

    def _build_snapshot(self) -> VehicleState:
        if self._snapshot is not None:
            return self._snapshot
        st = self._st
        if st.ekf_flags is not None:
            ekf_ok = (st.ekf_flags & EKF_POSITION_OK) == EKF_POSITION_OK and not st.ekf_flags & EKF_CONST_POS_MODE
        else:
            ekf_ok = st.sensors_health is not None and bool(st.sensors_health & _SYS_STATUS_AHRS)
        prearm: bool | None = None
        if st.sensors_health is not None and st.sensors_present & _SYS_STATUS_PREARM:
            prearm = bool(st.sensors_health & _SYS_STATUS_PREARM)
        battery = Battery(st.voltage_v, st.current_a, st.remaining_frac, st.consumed_mah) if st.battery_seen else None
        snap = VehicleState(
            link_ok=st.link_ok,
            system_id=st.system_id,
            armed=st.armed,
            mode=st.mode,
            mode_name=mode_name(st.mode),
            system_status=st.system_status,
            position=st.position,
            local=st.local,
            attitude=st.attitude,
            battery=battery,
            gps_fix_type=st.gps_fix_type,
            satellites=st.satellites,
            gps_ok=st.gps_fix_type >= 3,
            ekf_ok=ekf_ok,
            prearm_ok=prearm,
            landed_state=st.landed_state,
            home=st.home,
            mission_seq=st.mission_seq,
            mission_total=st.mission_total,
            last_heartbeat_s=st.last_heartbeat_s,
            updated_s=st.updated_s,
        )
        self._snapshot = snap
        return snap

    @property
    def stats(self) -> LinkStats:
        """Counters: packets, malformed, foreign system ids, reconnects, link losses, reboots."""
        return LinkStats(**self._counts)

    def wait_for(
        self, predicate: Callable[[VehicleState], bool], timeout_s: float, what: str = "condition"
    ) -> VehicleState:
        """Block until ``predicate(state)`` holds; :class:`LinkTimeoutError` naming ``what`` otherwise."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                snap = self._build_snapshot()
                if predicate(snap):
                    return snap
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._closed.is_set():
                    raise LinkTimeoutError(
                        f"timed out after {timeout_s:.1f}s waiting for {what} "
                        f"(link_ok={snap.link_ok}, mode={snap.mode_name}, armed={snap.armed}, "
                        f"rel_alt={snap.position.rel_alt_m if snap.position else None})"
                    )
                self._cv.wait(remaining)

    def wait_connected(self, timeout_s: float = 10.0) -> VehicleState:
        """Wait for the first vehicle heartbeat."""
        return self.wait_for(lambda s: s.link_ok, timeout_s, f"a heartbeat on {self._transport.description}")

    def add_listener(self, callback: Callable[[LinkEvent], None]) -> Callable[[], None]:
        """Call ``callback(event)`` on the receive thread for every event (it must not block).

        Returns a function that removes the listener.
        """
        with self._cv:
            self._listeners.append(callback)

        def remove() -> None:
            with self._cv, contextlib.suppress(ValueError):
                self._listeners.remove(callback)

        return remove

    @contextlib.contextmanager
    def events(self, *kinds: type[E]) -> Iterator[EventQueue[E]]:
        """Queue of events of the given types (e.g. ``ImageCaptured``) while the block runs."""
        q: EventQueue[E] = EventQueue(tuple(kinds))
        with self._cv:
            self._queues.append(q)
        try:
            yield q
        finally:
            with self._cv:
                self._queues.remove(q)

    def status_texts(self) -> list[StatusText]:
        """The most recent STATUSTEXTs (up to 64), oldest first."""
        with self._cv:
            return [t for _, t in self._texts]

    def text_mark(self) -> int:
        """A mark for :meth:`texts_since`: the sequence number of the newest STATUSTEXT so far."""
        return self._text_mark()

    def texts_since(
        self, mark: int, *, wait_s: float = 0.0, match: Callable[[StatusText], bool] | None = None
    ) -> list[StatusText]:
        """STATUSTEXTs received after ``mark`` (those ``match`` accepts), waiting up to ``wait_s`` for one:
        an autopilot may send its word on a command just after the COMMAND_ACK."""
        deadline = time.monotonic() + wait_s
        with self._cv:
            while True:
                texts = [t for seq, t in self._texts if seq > mark and (match is None or match(t))]
                remaining = deadline - time.monotonic()
                if texts or remaining <= 0:
                    return texts
                self._cv.wait(remaining)

    @contextlib.contextmanager
    def _expect(self, match: Callable[[Any], bool]) -> Iterator[_Waiter]:
        waiter = _Waiter(match)
        with self._cv:
            self._waiters.append(waiter)
        try:
            yield waiter
        finally:
            with self._cv:
                self._waiters.remove(waiter)

    def _target(self) -> tuple[int, int]:
        with self._cv:
            sysid, comp = self._st.system_id, self._st.component_id
        if sysid is None:
            raise LinkTimeoutError(f"no vehicle heartbeat yet on {self._transport.description}")
        return sysid, comp

    def _text_mark(self) -> int:
        with self._cv:
            return self._text_seq

    def _reason_since(self, mark: int, wait_s: float = 0.3) -> str:
        """The most relevant STATUSTEXT since ``mark`` (waiting briefly: it may trail the ACK)."""
        deadline = time.monotonic() + wait_s
        with self._cv:
            while True:
                texts = [t for seq, t in self._texts if seq > mark]
                if texts:
                    severe = [t for t in texts if t.severity <= 4]
                    return (severe or texts)[-1].text
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return "no reason given (no STATUSTEXT)"
                self._cv.wait(remaining)

    # ------------------------------------------------------------------ commands
    def _ack_matcher(self, command: int) -> Callable[[Any], bool]:
        me = self.source_system

        def match(msg: Any) -> bool:
            return (
                msg.get_type() == "COMMAND_ACK"
                and msg.command == command
                and getattr(msg, "target_system", 0) in (0, me)
            )

        return match

    def _run_command(
        self,
        command: int,
        encode: Callable[[int], Any],
        *,
        timeout_s: float | None,
        retries: int | None,
        progress_timeout_s: float,
    ) -> CommandAck:
        name = command_name(command)
        per_try = self.command_timeout_s if timeout_s is None else timeout_s
        tries = self.command_retries if retries is None else max(1, retries)
        lock = self._cmd_locks.setdefault(command, threading.Lock())
        with lock:
            mark = self._text_mark()
            with self._expect(self._ack_matcher(command)) as waiter:
                ack = None
                for attempt in range(tries):
                    self._send(encode(min(attempt, 255)))
                    ack = waiter.get(per_try)
                    if ack is not None:
                        break
                if ack is None:
                    raise LinkTimeoutError(f"{name}: no COMMAND_ACK after {tries} tries of {per_try:.1f}s")
                deadline = time.monotonic() + progress_timeout_s
                while ack.result == MavResult.IN_PROGRESS:
                    nxt = waiter.get(deadline - time.monotonic())
                    if nxt is None:
                        raise LinkTimeoutError(
                            f"{name}: still IN_PROGRESS ({ack.progress}%) after {progress_timeout_s:.1f}s"
                        )
                    ack = nxt
        if ack.result != MavResult.ACCEPTED:
            reason = self._reason_since(mark)
            raise CommandRejectedError(f"{name} {result_name(ack.result)}: {reason}")
        return CommandAck(command, int(ack.result), int(ack.progress), int(getattr(ack, "result_param2", 0)))

    def command_long(
        self,
        command: int,
        params: Sequence[float] = (),
        *,
        target_component: int | None = None,
        timeout_s: float | None = None,
        retries: int | None = None,
        progress_timeout_s: float = 30.0,
    ) -> CommandAck:
        """Send COMMAND_LONG (up to 7 params) and wait for its final COMMAND_ACK.

        Retries with an incremented ``confirmation`` when no ACK comes; waits through IN_PROGRESS.
        Raises :class:`CommandRejectedError` with the vehicle's STATUSTEXT reason for any refusal.
        """
        p = [float(v) for v in params][:7]
        if any(math.isinf(v) for v in p):
            raise CommandRejectedError(f"{command_name(command)}: parameters must be finite or NaN, got {p}")
        p += [0.0] * (7 - len(p))
        sysid, comp = self._target()
        tcomp = comp if target_component is None else target_component
        return self._run_command(
            command,
            lambda conf: self._mav.command_long_encode(sysid, tcomp, command, conf, *p),
            timeout_s=timeout_s,
            retries=retries,
            progress_timeout_s=progress_timeout_s,
        )

    def command_int(
        self,
        command: int,
        params: Sequence[float],
        x: int,
        y: int,
        z: float,
        *,
        frame: int = MavFrame.GLOBAL_RELATIVE_ALT_INT,
        timeout_s: float | None = None,
        retries: int | None = None,
    ) -> CommandAck:
        """Send COMMAND_INT (4 params, x/y as degE7 in global frames, z) and wait for the COMMAND_ACK."""
        p = ([float(v) for v in params] + [0.0] * 4)[:4]
        sysid, comp = self._target()
        return self._run_command(
            command,
            lambda _conf: self._mav.command_int_encode(sysid, comp, frame, command, 0, 0, *p, x, y, z),
            timeout_s=timeout_s,
            retries=retries,
            progress_timeout_s=30.0,
        )

    def set_message_interval(self, message_id: int, rate_hz: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL; ``rate_hz`` <= 0 stops the message. Kept across reconnects."""
        interval = -1.0 if rate_hz <= 0 else 1e6 / rate_hz
        self.command_long(MavCmd.SET_MESSAGE_INTERVAL, (message_id, interval))
        self.streams_hz[message_id] = rate_hz

    def request_message(self, message_id: int, timeout_s: float = 2.0) -> None:
        """MAV_CMD_REQUEST_MESSAGE; waits until the message itself has arrived."""
        with self._expect(lambda m: m.get_msgId() == message_id) as waiter:
            self.command_long(MavCmd.REQUEST_MESSAGE, (message_id,))
            if waiter.get(timeout_s) is None:
                raise LinkTimeoutError(f"message {message_id} requested but not received within {timeout_s:.1f}s")

    # ------------------------------------------------------------------ flight
    def set_mode(self, mode: CopterMode | str | int, timeout_s: float = 3.0) -> VehicleState:
        """MAV_CMD_DO_SET_MODE, confirmed when the vehicle's HEARTBEAT reports the new mode."""
        target = copter_mode(mode)
        self.command_long(MavCmd.DO_SET_MODE, (ModeFlag.CUSTOM_MODE_ENABLED, int(target)))
        return self.wait_for(lambda s: s.mode == target, timeout_s, f"mode {target.name} in HEARTBEAT")

    def arm(self, *, force: bool = False, timeout_s: float = 3.0) -> VehicleState:
        """Arm; pre-arm failures raise :class:`CommandRejectedError` with the autopilot's reason."""
        self.command_long(MavCmd.COMPONENT_ARM_DISARM, (1.0, ARM_FORCE_MAGIC if force else 0.0))
        return self.wait_for(lambda s: s.armed, timeout_s, "armed flag in HEARTBEAT")

    def disarm(self, *, force: bool = False, timeout_s: float = 3.0) -> VehicleState:
        """Disarm (``force`` also in flight: the vehicle falls)."""
        self.command_long(MavCmd.COMPONENT_ARM_DISARM, (0.0, ARM_FORCE_MAGIC if force else 0.0))
        return self.wait_for(lambda s: not s.armed, timeout_s, "disarmed flag in HEARTBEAT")

    def takeoff(self, alt_m: float) -> None:
        """MAV_CMD_NAV_TAKEOFF to ``alt_m`` above home (ArduCopter: GUIDED and armed). Does not wait."""
        if not math.isfinite(alt_m) or alt_m <= 0:
            raise CommandRejectedError(f"takeoff altitude must be a positive number of metres, got {alt_m!r}")
        self.command_long(MavCmd.NAV_TAKEOFF, (0, 0, 0, math.nan, 0, 0, alt_m))

    def _require_guided(self, what: str) -> tuple[int, int]:
        snap = self.state
        if snap.mode != CopterMode.GUIDED or not snap.armed:
            # ArduCopter silently ignores position targets outside GUIDED: refuse loudly instead.
            raise CommandRejectedError(
                f"{what} needs GUIDED and armed; vehicle is {snap.mode_name}, {'armed' if snap.armed else 'disarmed'}"
            )
        return self._target()

    def goto(
        self,
        lat_deg: float,
        lon_deg: float,
        rel_alt_m: float,
        *,
        yaw_rad: float | None = None,
        confirm_timeout_s: float | None = None,
    ) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT (frame 6, type_mask 0x0FF8) to a point, altitude above home.

        ``yaw_rad`` is a heading (CW from north). With ``confirm_timeout_s`` the call waits for the
        vehicle's POSITION_TARGET_GLOBAL_INT echo of this target.
        """
        values = (lat_deg, lon_deg, rel_alt_m, 0.0 if yaw_rad is None else yaw_rad)
        if not all(math.isfinite(v) for v in values) or not (-90 <= lat_deg <= 90 and -180 <= lon_deg <= 180):
            raise CommandRejectedError(f"goto target out of range: {lat_deg}, {lon_deg}, {rel_alt_m} m")
        sysid, comp = self._require_guided("goto")
        lat_i, lon_i = deg_e7(lat_deg), deg_e7(lon_deg)
        mask = TYPE_MASK_POSITION if yaw_rad is None else TYPE_MASK_POSITION_YAW
        msg = self._mav.set_position_target_global_int_encode(
            0, sysid, comp, MavFrame.GLOBAL_RELATIVE_ALT_INT, mask, lat_i, lon_i, rel_alt_m,
            0, 0, 0, 0, 0, 0, 0.0 if yaw_rad is None else yaw_rad, 0,
        )  # fmt: skip
        if confirm_timeout_s is None:
            self._send(msg)
            return

        def echo(m: Any) -> bool:
            return bool(
                m.get_type() == "POSITION_TARGET_GLOBAL_INT"
                and abs(m.lat_int - lat_i) <= 2
                and abs(m.lon_int - lon_i) <= 2
                and abs(m.alt - rel_alt_m) < 0.05
            )

        with self._expect(echo) as waiter:
            self._send(msg)
            if waiter.get(confirm_timeout_s) is None:
                raise LinkTimeoutError(f"goto target not echoed within {confirm_timeout_s:.1f}s")

    def goto_enu(
        self, origin: GeoOrigin, east_m: float, north_m: float, up_m: float, *, yaw_rad: float | None = None
    ) -> None:
        """Go to a mission-frame point (ENU metres from ``origin``); needs the vehicle's HOME_POSITION."""
        home = self.state.home
        if home is None:
            raise LinkTimeoutError("goto_enu needs HOME_POSITION from the vehicle, none received yet")
        lat, lon, alt = wgs84_from_enu(origin, east_m, north_m, up_m)
        self.goto(lat, lon, alt - home.alt_amsl_m, yaw_rad=yaw_rad)

    def set_position_local_ned(
        self, north_m: float, east_m: float, down_m: float, *, yaw_rad: float | None = None
    ) -> None:
        """SET_POSITION_TARGET_LOCAL_NED (frame LOCAL_NED): a point relative to the EKF origin."""
        values = (north_m, east_m, down_m, 0.0 if yaw_rad is None else yaw_rad)
        if not all(math.isfinite(v) for v in values):
            raise CommandRejectedError(f"local target must be finite, got {values}")
        sysid, comp = self._require_guided("local position target")
        mask = TYPE_MASK_POSITION if yaw_rad is None else TYPE_MASK_POSITION_YAW
        self._send(
            self._mav.set_position_target_local_ned_encode(
                0, sysid, comp, MavFrame.LOCAL_NED, mask, north_m, east_m, down_m,
                0, 0, 0, 0, 0, 0, 0.0 if yaw_rad is None else yaw_rad, 0,
            )
        )  # fmt: skip

    def set_velocity_ned(
        self, vn_mps: float, ve_mps: float, vd_mps: float, *, yaw_rate_radps: float | None = None
    ) -> None:
        """A velocity target (NED m/s). ArduCopter stops if no new one arrives within 3 s: resend it."""
        values = (vn_mps, ve_mps, vd_mps, 0.0 if yaw_rate_radps is None else yaw_rate_radps)
        if not all(math.isfinite(v) for v in values):
            raise CommandRejectedError(f"velocity target must be finite, got {values}")
        sysid, comp = self._require_guided("velocity target")
        mask = TYPE_MASK_VELOCITY if yaw_rate_radps is None else TYPE_MASK_VELOCITY_YAW_RATE
        self._send(
            self._mav.set_position_target_local_ned_encode(
                0, sysid, comp, MavFrame.LOCAL_NED, mask, 0, 0, 0, vn_mps, ve_mps, vd_mps,
                0, 0, 0, 0, 0.0 if yaw_rate_radps is None else yaw_rate_radps,
            )
        )  # fmt: skip

    def guided(self) -> VehicleState:
        """Mode GUIDED."""
        return self.set_mode(CopterMode.GUIDED)

    def rtl(self) -> VehicleState:
        """Return to launch (mode RTL: climb to RTL_ALT, fly home, land, disarm)."""
        return self.set_mode(CopterMode.RTL)

    def land(self) -> VehicleState:
        """Land where the vehicle is (mode LAND)."""
        return self.set_mode(CopterMode.LAND)

    def brake(self) -> VehicleState:
        """Stop as fast as possible and hold (mode BRAKE)."""
        return self.set_mode(CopterMode.BRAKE)

    def loiter(self) -> VehicleState:
        """Hold position (mode LOITER)."""
        return self.set_mode(CopterMode.LOITER)

    # ------------------------------------------------------------------ missions
    def _mission_matcher(self, *types: str) -> Callable[[Any], bool]:
        me = self.source_system

        def match(msg: Any) -> bool:
            return (
                msg.get_type() in types
                and getattr(msg, "target_system", 0) in (0, me)
                and getattr(msg, "mission_type", 0) == 0
            )

        return match

    def upload_mission(self, items: Sequence[MissionItem], *, timeout_s: float = 1.5, retries: int = 5) -> None:
        """Replace the vehicle's mission with ``items`` (our seq 1..N; seq 0 is the home placeholder).

        MISSION_COUNT → MISSION_REQUEST_INT(seq) → MISSION_ITEM_INT … → MISSION_ACK, resending on timeouts.
        """
        sysid, comp = self._target()
        home = self.state.home
        placeholder = MissionItem(
            MavCmd.NAV_WAYPOINT,
            frame=MavFrame.GLOBAL_INT,
            x=deg_e7(home.lat_deg) if home else 0,
            y=deg_e7(home.lon_deg) if home else 0,
            z=home.alt_amsl_m if home else 0.0,
        )
        full = [placeholder, *items]
        for i, item in enumerate(full):
            numbers = (item.param1, item.param2, item.param3, item.param4, item.z)
            if not all(math.isfinite(v) for v in numbers):
                raise CommandRejectedError(f"mission item {i} has non-finite parameters: {item}")
        count_msg = self._mav.mission_count_encode(sysid, comp, len(full), 0)
        with self._mission_lock:
            mark = self._text_mark()
            with self._expect(self._mission_matcher("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK")) as w:
                last_sent = count_msg
                self._send(count_msg)
                sent: set[int] = set()
                misses = 0
                while True:
                    msg = w.get(timeout_s)
                    if msg is None:
                        misses += 1
                        if misses > retries:
                            raise LinkTimeoutError(
                                f"mission upload stalled after {len(sent)}/{len(full)} items ({retries} resends)"
                            )
                        self._send(last_sent)
                        continue
                    misses = 0
                    if msg.get_type() == "MISSION_ACK":
                        if msg.type == MissionResult.ACCEPTED and len(sent) == len(full):
                            return
                        if msg.type == MissionResult.ACCEPTED:
                            raise CommandRejectedError(
                                f"mission upload ended early: vehicle accepted after {len(sent)}/{len(full)} items"
                            )
                        reason = self._reason_since(mark, wait_s=0.1)
                        raise CommandRejectedError(
                            f"mission upload rejected: {mission_result_name(msg.type)} ({reason})"
                        )
                    seq = int(msg.seq)
                    if not 0 <= seq < len(full):
                        raise CommandRejectedError(f"vehicle requested mission item {seq} of {len(full)}")
                    last_sent = self._item_message(
                        sysid, comp, seq, full[seq], legacy=msg.get_type() == "MISSION_REQUEST"
                    )
                    self._send(last_sent)
                    sent.add(seq)

    def _item_message(self, sysid: int, comp: int, seq: int, item: MissionItem, *, legacy: bool) -> Any:
        args = (item.param1, item.param2, item.param3, item.param4)
        if legacy:
            x, y = (from_deg_e7(item.x), from_deg_e7(item.y)) if item.frame in GLOBAL_FRAMES else (item.x, item.y)
            return self._mav.mission_item_encode(
                sysid, comp, seq, item.frame, item.command, 0, int(item.autocontinue), *args, x, y, item.z, 0
            )
        return self._mav.mission_item_int_encode(
            sysid, comp, seq, item.frame, item.command, 0, int(item.autocontinue), *args, item.x, item.y, item.z, 0
        )

    def download_mission(self, *, timeout_s: float = 1.5, retries: int = 5) -> tuple[MissionItem, ...]:
        """The vehicle's mission items after home (seq 1..N), as :meth:`upload_mission` takes them."""
        sysid, comp = self._target()
        with self._mission_lock:
            with self._expect(self._mission_matcher("MISSION_COUNT")) as w:
                count_msg = None
                for _ in range(retries):
                    self._send(self._mav.mission_request_list_encode(sysid, comp, 0))
                    count_msg = w.get(timeout_s)
                    if count_msg is not None:
                        break
                if count_msg is None:
                    raise LinkTimeoutError(f"no MISSION_COUNT after {retries} MISSION_REQUEST_LIST")
            count = int(count_msg.count)
            items: list[MissionItem] = []
            with self._expect(self._mission_matcher("MISSION_ITEM_INT", "MISSION_ACK")) as w:
                for seq in range(count):
                    got = None
                    for _ in range(retries):
                        self._send(self._mav.mission_request_int_encode(sysid, comp, seq, 0))
                        deadline = time.monotonic() + timeout_s
                        while got is None and time.monotonic() < deadline:
                            msg = w.get(deadline - time.monotonic())
                            if msg is None:
                                break
                            if msg.get_type() == "MISSION_ACK":
                                raise CommandRejectedError(
                                    f"mission download of item {seq} refused: {mission_result_name(msg.type)}"
                                )
                            if int(msg.seq) == seq:
                                got = msg
                        if got is not None:
                            break
                    if got is None:
                        raise LinkTimeoutError(f"mission item {seq}/{count} not received after {retries} requests")
                    items.append(
                        MissionItem(
                            command=int(got.command), frame=int(got.frame), param1=got.param1, param2=got.param2,
                            param3=got.param3, param4=got.param4, x=int(got.x), y=int(got.y), z=got.z,
                            autocontinue=bool(got.autocontinue),
                        )
                    )  # fmt: skip
            self._send(self._mav.mission_ack_encode(sysid, comp, MissionResult.ACCEPTED, 0))
        return tuple(items[1:])

    def clear_mission(self, timeout_s: float = 1.5, retries: int = 3) -> None:
        """MISSION_CLEAR_ALL, confirmed by MISSION_ACK."""
        sysid, comp = self._target()
        with self._mission_lock, self._expect(self._mission_matcher("MISSION_ACK")) as w:
            for _ in range(retries):
                self._send(self._mav.mission_clear_all_encode(sysid, comp, 0))
                ack = w.get(timeout_s)
                if ack is None:
                    continue
                if ack.type != MissionResult.ACCEPTED:
                    raise CommandRejectedError(f"mission clear rejected: {mission_result_name(ack.type)}")
                return
        raise LinkTimeoutError(f"no MISSION_ACK for MISSION_CLEAR_ALL after {retries} tries")

    def start_mission(self, first_seq: int = 0, last_seq: int = 0) -> None:
        """MAV_CMD_MISSION_START (ArduCopter switches to AUTO itself)."""
        self.command_long(MavCmd.MISSION_START, (first_seq, last_seq))

    def set_current_mission_item(self, seq: int) -> None:
        """MAV_CMD_DO_SET_MISSION_CURRENT."""
        self.command_long(MavCmd.DO_SET_MISSION_CURRENT, (seq,))

    # ------------------------------------------------------------------ camera
    def start_capture(self, *, interval_s: float = 0.0, count: int = 1, target_component: int | None = None) -> None:
        """MAV_CMD_IMAGE_START_CAPTURE; images arrive as :class:`ImageCaptured` events."""
        if interval_s < 0 or count < 0 or not math.isfinite(interval_s):
            raise CommandRejectedError(f"capture interval/count must be >= 0, got {interval_s}, {count}")
        self.command_long(MavCmd.IMAGE_START_CAPTURE, (0, interval_s, count, 0), target_component=target_component)

    def stop_capture(self, *, target_component: int | None = None) -> None:
        """MAV_CMD_IMAGE_STOP_CAPTURE."""
        self.command_long(MavCmd.IMAGE_STOP_CAPTURE, (0,), target_component=target_component)

    # ------------------------------------------------------------------ payload
    def gripper(self, *, release: bool, instance: int = 1) -> None:
        """MAV_CMD_DO_GRIPPER: release (or grab) the payload gripper (ArduPilot: GRIP_ENABLE must be 1)."""
        self.command_long(MavCmd.DO_GRIPPER, (instance, 0 if release else 1))

    def set_servo(self, servo: int, pwm_us: int) -> None:
        """MAV_CMD_DO_SET_SERVO: hold ``pwm_us`` on output SERVO<servo> (a release hook on a plain servo)."""
        if not 1 <= servo <= 16 or not 800 <= pwm_us <= 2200:
            raise CommandRejectedError(f"servo must be 1..16 and PWM 800..2200 us, got {servo}, {pwm_us}")
        self.command_long(MavCmd.DO_SET_SERVO, (servo, pwm_us))

    # ------------------------------------------------------------------ parameters
    @staticmethod
    def _param_id(name: str) -> bytes:
        raw = name.encode("ascii", "strict") if name.isascii() else b""
        if not raw or len(raw) > 16:
            raise CommandRejectedError(f"parameter name must be 1..16 ASCII characters, got {name!r}")
        return raw

    def get_param(self, name: str, *, timeout_s: float = 1.0, retries: int = 3) -> float:
        """PARAM_REQUEST_READ → PARAM_VALUE."""
        pid = self._param_id(name)
        sysid, comp = self._target()
        with self._param_lock, self._expect(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name) as w:
            for _ in range(retries):
                self._send(self._mav.param_request_read_encode(sysid, comp, pid, -1))
                msg = w.get(timeout_s)
                if msg is not None:
                    return float(msg.param_value)
        raise LinkTimeoutError(f"parameter {name}: no PARAM_VALUE after {retries} requests (unknown name?)")

    def set_param(
        self, name: str, value: float, *, param_type: int = ParamType.REAL32, timeout_s: float = 1.0, retries: int = 3
    ) -> float:
        """PARAM_SET confirmed by the PARAM_VALUE echo; the vehicle's stored value is returned.

        Raises :class:`CommandRejectedError` if the vehicle kept a different value.
        """
        pid = self._param_id(name)
        if not math.isfinite(value):
            raise CommandRejectedError(f"parameter {name}: value must be finite, got {value!r}")
        sysid, comp = self._target()
        with self._param_lock, self._expect(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name) as w:
            for _ in range(retries):
                self._send(self._mav.param_set_encode(sysid, comp, pid, float(value), param_type))
                msg = w.get(timeout_s)
                if msg is None:
                    continue
                stored = float(msg.param_value)
                if abs(stored - value) > 1e-4 * max(1.0, abs(value)):
                    raise CommandRejectedError(f"parameter {name}: vehicle kept {stored} (asked {value})")
                return stored
        raise LinkTimeoutError(f"parameter {name}: no PARAM_VALUE after {retries} PARAM_SET (unknown name?)")

    def set_failsafes(self, config: FailsafeConfig) -> dict[str, float]:
        """Write the failsafe parameters explicitly (never trust the autopilot defaults); returns them."""
        return {name: self.set_param(name, value) for name, value in config.params().items()}
