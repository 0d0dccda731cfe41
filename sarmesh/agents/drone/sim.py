"""MAVLink copter simulator: an ArduCopter-like vehicle speaking real MAVLink v2 over UDP (and TCP).

The simulator is a device, so it imports pymavlink itself (the agent side keeps pymavlink in
``link.py``). It binds a UDP port and answers every peer that sends to it (like SITL behind
``--out udpin:``), optionally also sends to fixed ``--out`` addresses and serves a TCP port. One thread
runs everything: ``select`` on the sockets, then the vehicle model and the telemetry schedule at
``loop_hz``. Behaviour follows ``shared/notes/mavlink.md``; see :mod:`copter_model` for the vehicle.

Run it as a process: ``python -m sarmesh.agents.drone.sim --port 14550 --sysid 1`` (also
``sarmesh sim drone``). It prints ``drone-sim sysid=<k> udp=<host>:<port>`` once it is listening.
"""

from __future__ import annotations

import argparse
import logging
import math
import select
import signal
import socket
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from types import FrameType, TracebackType
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sarmesh.agents.drone.cli import DEFAULT_HOME, add_arguments
from sarmesh.agents.drone.codec import (
    ARM_FORCE_MAGIC,
    GLOBAL_FRAMES,
    IGNORE_POSITION,
    IGNORE_VELOCITY,
    IGNORE_YAW,
    IGNORE_YAW_RATE,
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_TYPE_QUADROTOR,
    CopterMode,
    MavCmd,
    MavFrame,
    MavResult,
    MavState,
    MissionItem,
    MissionResult,
    ModeFlag,
    Severity,
    deg_e7,
    from_deg_e7,
    mm,
)
from sarmesh.agents.drone.copter_model import (
    GUIDED_LIKE,
    CopterModel,
    ItemReachedEvent,
    MissionCurrentEvent,
    TextEvent,
)
from sarmesh.geo import GeoOrigin, wgs84_from_enu

log = logging.getLogger(__name__)


_DEFAULT_STREAMS_S = {1: 1.0, 24: 1.0, 33: 1.0, 42: 1.0}
_STREAMABLE = frozenset({1, 2, 24, 30, 32, 33, 42, 74, 85, 87, 147, 148, 193, 242, 245, 259, 262})
# REQUEST_DATA_STREAM groups as ArduPilot maps them onto messages.
_DATA_STREAM_GROUPS: dict[int, tuple[int, ...]] = {
    1: (),
    2: (1, 24, 42, 87, 85),
    3: (),
    6: (33, 32),
    10: (30,),
    11: (74,),
    12: (147, 193, 245, 2),
}
_MISSION_COMMANDS = frozenset(
    {
        MavCmd.NAV_WAYPOINT,
        MavCmd.NAV_LOITER_UNLIM,
        MavCmd.NAV_RETURN_TO_LAUNCH,
        MavCmd.NAV_LAND,
        MavCmd.NAV_TAKEOFF,
        MavCmd.DO_CHANGE_SPEED,
        MavCmd.DO_SET_HOME,
        MavCmd.CONDITION_YAW,
    }
)
_PEER_TTL_S = 30.0
_SENSORS = 1 | 2 | 4 | 8 | 32 | 1024 | 2048 | 8192 | 16384 | 32768 | 2097152 | 33554432 | 268435456


def _reset_parser(parser: Any) -> None:
    # One UDP datagram carries whole packets: a torn packet must not swallow the next datagram.
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink2.HEADER_LEN_V1 + 2


def _new_parser() -> Any:
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    return parser


@dataclass
class SimStats:
    """Counters the simulator keeps (read them for tests and logs)."""

    packets_rx: int = 0
    malformed: int = 0
    ignored_target: int = 0
    commands: int = 0
    gcs_peers: int = 0


@dataclass
class _Upload:
    partner: tuple[int, int]
    count: int
    items: list[MissionItem] = field(default_factory=list)
    last_request_s: float = 0.0
    retries: int = 0


@dataclass
class _Capture:
    interval_s: float
    remaining: int  # 0 = until IMAGE_STOP_CAPTURE
    next_s: float


class _Writer:
    """File-like sink pymavlink's MAVLink.send writes packed packets into."""

    def __init__(self, sim: CopterSim) -> None:
        self._sim = sim

    def write(self, buf: bytes) -> None:
        self._sim._broadcast(bytes(buf))


class CopterSim:
    """One simulated ArduCopter on a UDP port (``port=0`` picks a free one; see :attr:`address`)."""

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        sysid: int = 1,
        home: GeoOrigin = DEFAULT_HOME,
        params: dict[str, float] | None = None,
        tcp_port: int | None = None,
        out: Sequence[tuple[str, int]] = (),
        loop_hz: float = 100.0,
        seed: int = 0,
        prearm_fail: str | None = None,
        ack_in_progress: bool = False,
    ) -> None:
        all_params = {"SYSID_THISMAV": float(sysid), **(params or {})}
        self.model = CopterModel(home, all_params, seed=seed)
        self.model.prearm_injected = prearm_fail
        self.sysid = sysid
        self.stats = SimStats()
        self._ack_in_progress = ack_in_progress
        self._period = 1.0 / max(1.0, loop_hz)
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._udp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._udp.bind((host, port))
        self._udp.setblocking(False)
        self._tcp: socket.socket | None = None
        if tcp_port is not None:
            self._tcp = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._tcp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._tcp.bind((host, tcp_port))
            self._tcp.listen(4)
            self._tcp.setblocking(False)
        self._tcp_clients: dict[socket.socket, Any] = {}
        self._fixed_out = [(h, p) for h, p in out]
        self._peers: dict[tuple[str, int], float] = {}
        self._parsers: dict[tuple[str, int], Any] = {}
        self._mav = mavlink2.MAVLink(_Writer(self), srcSystem=sysid, srcComponent=1)
        self._boot = time.monotonic()
        self._streams: dict[int, float] = dict(_DEFAULT_STREAMS_S)
        self._due: dict[int, float] = {}
        self._next_heartbeat = 0.0
        self._upload: _Upload | None = None
        self._capture: _Capture | None = None
        self._image_index = 0
        self._pending_acks: list[tuple[int, int, int]] = []
        self._last_mode: tuple[CopterMode, bool] = (self.model.mode, self.model.armed)
        self._last_home = self.model.home
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False

    # ------------------------------------------------------------------ lifetime
    @property
    def address(self) -> tuple[str, int]:
        """The bound UDP (host, port)."""
        host, port = self._udp.getsockname()[:2]
        return str(host), int(port)

    @property
    def tcp_address(self) -> tuple[str, int] | None:
        """The bound TCP (host, port), if serving TCP."""
        if self._tcp is None:
            return None
        host, port = self._tcp.getsockname()[:2]
        return str(host), int(port)

    def start(self) -> CopterSim:
        """Run the simulator on a named background thread."""
        if self._thread is None:
            self._thread = threading.Thread(target=self.run, name=f"drone-sim-{self.sysid}", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop and close the sockets; idempotent."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        if self._closed:
            return
        self._closed = True
        for sock in [self._udp, *([self._tcp] if self._tcp else []), *self._tcp_clients]:
            try:
                sock.close()
            except OSError:
                pass
        self._tcp_clients.clear()

    close = stop

    def __enter__(self) -> CopterSim:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    def run(self) -> None:
        """The simulator loop (blocks until :meth:`stop`)."""
        last = time.monotonic()
        next_tick = last
        while not self._stop.is_set():
            timeout = max(0.0, next_tick - time.monotonic())
            socks: list[socket.socket] = [self._udp, *self._tcp_clients]
            if self._tcp is not None:
                socks.append(self._tcp)
            try:
                readable, _, _ = select.select(socks, [], [], timeout)
            except (OSError, ValueError):
                if self._stop.is_set():
                    break
                raise
            for sock in readable:
                self._on_readable(sock)
            now = time.monotonic()
            if now >= next_tick:
                self._tick(now - last)
                last = now
                next_tick += self._period
                if next_tick < now:
                    next_tick = now + self._period

    # ------------------------------------------------------------------ I/O
    def _broadcast(self, data: bytes) -> None:
        now = time.monotonic()
        for addr in [a for a, seen in self._peers.items() if now - seen > _PEER_TTL_S]:
            del self._peers[addr]
            self._parsers.pop(addr, None)
        targets = set(self._peers) | set(self._fixed_out)
        for addr in targets:
            try:
                self._udp.sendto(data, addr)
            except OSError:
                pass  # the peer went away; UDP has no connection to repair
        for client in list(self._tcp_clients):
            try:
                client.sendall(data)
            except OSError:
                self._drop_tcp(client)

    def _drop_tcp(self, client: socket.socket) -> None:
        self._tcp_clients.pop(client, None)
        try:
            client.close()
        except OSError:
            pass

    def _on_readable(self, sock: socket.socket) -> None:
        if sock is self._tcp:
            try:
                client, _ = sock.accept()
            except OSError:
                return
            client.setblocking(False)
            self._tcp_clients[client] = _new_parser()
            return
        if sock is self._udp:
            for _ in range(64):
                try:
                    data, addr = sock.recvfrom(4096)
                except (BlockingIOError, InterruptedError):
                    return
                except OSError:
                    return
                peer = (str(addr[0]), int(addr[1]))
                if peer not in self._peers:
                    self._next_heartbeat = 0.0  # greet a new GCS at once instead of at the next 1 Hz slot
                self._peers[peer] = time.monotonic()
                self.stats.gcs_peers = len(self._peers)
                parser = self._parsers.get(peer)
                if parser is None:
                    parser = self._parsers[peer] = _new_parser()
                self._feed(parser, data)
                if parser.buf_len() > 0:
                    self.stats.malformed += 1
                    _reset_parser(parser)
            return
        try:
            data = sock.recv(4096)
        except OSError:
            data = b""
        if not data:
            self._drop_tcp(sock)
            return
        self._feed(self._tcp_clients[sock], data)

    def _feed(self, parser: Any, data: bytes) -> None:
        try:
            msgs = parser.parse_buffer(data) or []
        except mavlink2.MAVError:
            self.stats.malformed += 1
            _reset_parser(parser)
            return
        for msg in msgs:
            mtype = msg.get_type()
            if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN_"):
                self.stats.malformed += 1
                continue
            self.stats.packets_rx += 1
            try:
                self._handle(msg)
            except (ValueError, OverflowError, TypeError, KeyError) as exc:
                # A well-framed packet with nonsense fields: count it and keep flying.
                self.stats.malformed += 1
                log.warning("sim %d: dropped %s: %s", self.sysid, mtype, exc)
        self._flush_events()

    # ------------------------------------------------------------------ helpers
    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._boot) * 1000) & 0xFFFFFFFF

    def _for_me(self, target_system: int) -> bool:
        if target_system in (0, self.sysid):
            return True
        self.stats.ignored_target += 1
        return False

    def _text(self, severity: Severity, text: str) -> None:
        self._mav.statustext_send(int(severity), text.encode()[:50])

    def _flush_events(self) -> None:
        events, self.model.events = self.model.events, []
        for ev in events:
            if isinstance(ev, TextEvent):
                self._text(ev.severity, ev.text)
            elif isinstance(ev, ItemReachedEvent):
                self._mav.mission_item_reached_send(ev.seq)
            elif isinstance(ev, MissionCurrentEvent):
                self._send_message(42)

    def _ack(self, command: int, result: MavResult, src: tuple[int, int]) -> None:
        if result == MavResult.ACCEPTED and self._ack_in_progress:
            self._mav.command_ack_send(command, int(MavResult.IN_PROGRESS), 0, 0, src[0], src[1])
            self._pending_acks.append((command, src[0], src[1]))
            return
        self._mav.command_ack_send(command, int(result), 0, 0, src[0], src[1])

    # ------------------------------------------------------------------ dispatch
    def _handle(self, msg: Any) -> None:
        mtype = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mtype == "HEARTBEAT":
            self.model.note_gcs_heartbeat(src[0])
        elif mtype == "COMMAND_LONG":
            if self._for_me(msg.target_system):
                self._command(msg.command, msg, src, is_int=False)
        elif mtype == "COMMAND_INT":
            if self._for_me(msg.target_system):
                self._command(msg.command, msg, src, is_int=True)
        elif mtype == "SET_MODE":
            if self._for_me(msg.target_system):
                ok = msg.base_mode & ModeFlag.CUSTOM_MODE_ENABLED
                result = self.model.set_mode(msg.custom_mode) if ok else MavResult.UNSUPPORTED
                self._flush_events()
                self._mav.command_ack_send(11, int(result), 0, 0, src[0], src[1])
        elif mtype == "SET_POSITION_TARGET_GLOBAL_INT":
            if self._for_me(msg.target_system):
                self._position_target_global(msg)
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_me(msg.target_system):
                self._position_target_local(msg)
        elif mtype.startswith("MISSION_") or mtype == "MISSION_ITEM":
            if self._for_me(getattr(msg, "target_system", 0)):
                self._mission(msg, src)
        elif mtype.startswith("PARAM_"):
            if self._for_me(getattr(msg, "target_system", 0)):
                self._param(msg)
        elif mtype == "REQUEST_DATA_STREAM" and self._for_me(msg.target_system):
            rate = msg.req_message_rate
            groups = _DATA_STREAM_GROUPS if msg.req_stream_id == 0 else {}
            ids = (
                [i for g in groups.values() for i in g]
                if groups
                else list(_DATA_STREAM_GROUPS.get(msg.req_stream_id, ()))
            )
            for mid in ids:
                if msg.start_stop and rate > 0:
                    self._streams[mid] = 1.0 / rate
                else:
                    self._streams.pop(mid, None)

    def _command(self, command: int, msg: Any, src: tuple[int, int], *, is_int: bool) -> None:
        self.stats.commands += 1
        m = self.model
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        if is_int:
            x, y, z, frame = msg.x, msg.y, msg.z, msg.frame
        else:
            x, y, z, frame = msg.param5, msg.param6, msg.param7, int(MavFrame.GLOBAL_RELATIVE_ALT)
        if any(math.isinf(v) for v in [*p, z]) or (command == MavCmd.NAV_TAKEOFF and math.isnan(z)):
            self._ack(command, MavResult.DENIED, src)
            return
        # MAVLink uses NaN for "keep the current value" (e.g. takeoff yaw); none of ours need it kept.
        p = [0.0 if math.isnan(v) else v for v in p]
        result = MavResult.UNSUPPORTED
        after: int | None = None
        if command == MavCmd.COMPONENT_ARM_DISARM:
            force = abs(p[1] - ARM_FORCE_MAGIC) < 0.5
            result = m.arm(force) if p[0] >= 0.5 else m.disarm(force)
        elif command == MavCmd.DO_SET_MODE:
            result = m.set_mode(int(p[1])) if int(p[0]) & 1 else MavResult.UNSUPPORTED
        elif command == MavCmd.NAV_TAKEOFF:
            result = m.takeoff(z)
        elif command == MavCmd.NAV_RETURN_TO_LAUNCH:
            result = m.set_mode(CopterMode.RTL)
        elif command == MavCmd.NAV_LAND:
            result = m.set_mode(CopterMode.LAND)
        elif command == MavCmd.MISSION_START:
            result = m.mission_start(int(p[0]))
        elif command == MavCmd.DO_SET_MISSION_CURRENT:
            result = MavResult.ACCEPTED if m.set_mission_current(int(p[0])) else MavResult.FAILED
        elif command == MavCmd.DO_CHANGE_SPEED:
            m.set_speed(p[1])
            result = MavResult.ACCEPTED
        elif command == MavCmd.DO_SET_HOME:
            if p[0] >= 0.5:
                ok = m.set_home(None)
            else:
                lat, lon = (from_deg_e7(x), from_deg_e7(y)) if is_int else (x, y)
                ok = m.set_home(m.enu_from_global(lat, lon, z, int(MavFrame.GLOBAL)))
            result = MavResult.ACCEPTED if ok else MavResult.FAILED
        elif command == MavCmd.DO_REPOSITION and is_int:
            result = self._reposition(from_deg_e7(x), from_deg_e7(y), z, frame, p[0])
        elif command == MavCmd.DO_GRIPPER:
            result = m.do_gripper(int(p[1]))
        elif command == MavCmd.DO_SET_SERVO:
            result = m.do_set_servo(int(p[0]), int(p[1]))
        elif command == MavCmd.CONDITION_YAW:
            result = self._condition_yaw(p)
        elif command == MavCmd.SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(p[0]), p[1])
        elif command == MavCmd.GET_MESSAGE_INTERVAL:
            mid = int(p[0])
            interval = self._streams.get(mid)
            self._mav.message_interval_send(mid, int(interval * 1e6) if interval else -1)
            result = MavResult.ACCEPTED
        elif command == MavCmd.REQUEST_MESSAGE:
            mid = int(p[0])
            result = self._requestable(mid)
            after = mid if result == MavResult.ACCEPTED else None
        elif command == MavCmd.REQUEST_AUTOPILOT_CAPABILITIES:
            result, after = MavResult.ACCEPTED, 148
        elif command == MavCmd.REQUEST_CAMERA_INFORMATION:
            result, after = MavResult.ACCEPTED, 259
        elif command == MavCmd.IMAGE_START_CAPTURE:
            result = self._start_capture(interval_s=p[1], count=int(p[2]), first_index=int(p[3]))
        elif command == MavCmd.IMAGE_STOP_CAPTURE:
            self._capture = None
            result = MavResult.ACCEPTED
        self._flush_events()
        self._ack(command, result, src)
        if after is not None:
            self._send_message(after)

    def _requestable(self, mid: int) -> MavResult:
        if mid == 242 and self.model.home is None:
            return MavResult.FAILED
        return MavResult.ACCEPTED if mid in _STREAMABLE or mid == 0 else MavResult.UNSUPPORTED

    def _set_interval(self, mid: int, interval_us: float) -> MavResult:
        if mid not in _STREAMABLE:
            return MavResult.FAILED
        if interval_us < 0:
            self._streams.pop(mid, None)
        elif interval_us == 0:
            default = _DEFAULT_STREAMS_S.get(mid)
            if default is None:
                self._streams.pop(mid, None)
            else:
                self._streams[mid] = default
        else:
            self._streams[mid] = max(self._period, interval_us / 1e6)
        self._due.pop(mid, None)
        return MavResult.ACCEPTED

    def _reposition(self, lat: float, lon: float, alt: float, frame: int, speed: float) -> MavResult:
        m = self.model
        if not m.armed or m.landed:
            return MavResult.FAILED
        if m.mode != CopterMode.GUIDED and m.set_mode(CopterMode.GUIDED) != MavResult.ACCEPTED:
            return MavResult.FAILED
        if speed > 0:
            m.set_speed(speed)
        m.set_position_target(m.enu_from_global(lat, lon, alt, frame))
        return MavResult.ACCEPTED

    def _condition_yaw(self, p: list[float]) -> MavResult:
        m = self.model
        if m.mode != CopterMode.GUIDED:
            return MavResult.FAILED
        angle = math.radians(p[0])
        if p[3] >= 0.5:
            angle = m.yaw_ned + (angle if p[2] >= 0 else -angle)
        target = m.target_position() or m.pos
        m.set_position_target(target, yaw_ned=angle)
        return MavResult.ACCEPTED

    # ------------------------------------------------------------------ guidance
    def _position_target_global(self, msg: Any) -> None:
        m = self.model
        mask, frame = msg.type_mask, msg.coordinate_frame
        if frame not in (MavFrame.GLOBAL_INT, MavFrame.GLOBAL_RELATIVE_ALT_INT, MavFrame.GLOBAL_TERRAIN_ALT_INT):
            return
        yaw = None if mask & IGNORE_YAW else msg.yaw
        if not mask & IGNORE_POSITION:
            lat, lon = from_deg_e7(msg.lat_int), from_deg_e7(msg.lon_int)
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0) or not math.isfinite(msg.alt):
                self.stats.malformed += 1
                return
            m.set_position_target(m.enu_from_global(lat, lon, msg.alt, frame), yaw_ned=yaw)
        elif not mask & IGNORE_VELOCITY:
            if not all(math.isfinite(v) for v in (msg.vx, msg.vy, msg.vz)):
                self.stats.malformed += 1
                return
            rate = None if mask & IGNORE_YAW_RATE else msg.yaw_rate
            m.set_velocity_target((msg.vy, msg.vx, -msg.vz), yaw_rate=rate)
        self._send_message(87)

    def _position_target_local(self, msg: Any) -> None:
        m = self.model
        mask, frame = msg.type_mask, msg.coordinate_frame
        if frame not in (MavFrame.LOCAL_NED, MavFrame.LOCAL_OFFSET_NED, MavFrame.BODY_NED, MavFrame.BODY_OFFSET_NED):
            return
        values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
        yaw = None if mask & IGNORE_YAW else msg.yaw
        cy, sy = math.cos(m.yaw_ned), math.sin(m.yaw_ned)
        body = frame in (MavFrame.BODY_NED, MavFrame.BODY_OFFSET_NED)
        if not mask & IGNORE_POSITION:
            if not all(math.isfinite(v) for v in values[:3]):
                self.stats.malformed += 1
                return
            n, e, d = msg.x, msg.y, msg.z
            if body:
                n, e = n * cy - e * sy, n * sy + e * cy
            target = (e, n, -d) if frame == MavFrame.LOCAL_NED else (m.pos[0] + e, m.pos[1] + n, m.pos[2] - d)
            m.set_position_target(target, yaw_ned=yaw)
        elif not mask & IGNORE_VELOCITY:
            if not all(math.isfinite(v) for v in values[3:]):
                self.stats.malformed += 1
                return
            vn, ve, vd = msg.vx, msg.vy, msg.vz
            if body:
                vn, ve = vn * cy - ve * sy, vn * sy + ve * cy
            rate = None if mask & IGNORE_YAW_RATE else msg.yaw_rate
            m.set_velocity_target((ve, vn, -vd), yaw_rate=rate)
        self._send_message(85)

    # ------------------------------------------------------------------ missions
    def _mission(self, msg: Any, src: tuple[int, int]) -> None:
        mtype = msg.get_type()
        mission_type = getattr(msg, "mission_type", 0)
        if mtype == "MISSION_ACK":
            return
        if mission_type != 0:
            # Fence and rally are not simulated: report them empty / unsupported.
            if mtype == "MISSION_REQUEST_LIST":
                self._mav.mission_count_send(src[0], src[1], 0, mission_type)
            elif mtype in ("MISSION_COUNT", "MISSION_CLEAR_ALL"):
                self._mav.mission_ack_send(src[0], src[1], int(MissionResult.UNSUPPORTED), mission_type)
            return
        m = self.model
        if mtype == "MISSION_COUNT":
            if msg.count == 0:
                m.set_mission([])
                self._mav.mission_ack_send(src[0], src[1], int(MissionResult.ACCEPTED), 0)
                return
            if msg.count > 700:
                self._mav.mission_ack_send(src[0], src[1], int(MissionResult.NO_SPACE), 0)
                return
            self._upload = _Upload(partner=src, count=msg.count)
            self._request_next()
        elif mtype in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._mission_item(msg, src, is_int=mtype == "MISSION_ITEM_INT")
        elif mtype == "MISSION_REQUEST_LIST":
            self._mav.mission_count_send(src[0], src[1], len(m.mission), 0)
        elif mtype in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if not 0 <= msg.seq < len(m.mission):
                self._mav.mission_ack_send(src[0], src[1], int(MissionResult.INVALID_SEQUENCE), 0)
                return
            item = m.mission_item(msg.seq)
            args = (item.param1, item.param2, item.param3, item.param4)
            if mtype == "MISSION_REQUEST_INT":
                self._mav.mission_item_int_send(
                    src[0], src[1], msg.seq, item.frame, item.command, int(msg.seq == m.mission_current),
                    int(item.autocontinue), *args, item.x, item.y, item.z, 0,
                )  # fmt: skip
            else:
                frame = item.frame
                x, y = (from_deg_e7(item.x), from_deg_e7(item.y)) if frame in GLOBAL_FRAMES else (item.x, item.y)
                self._mav.mission_item_send(
                    src[0], src[1], msg.seq, frame, item.command, int(msg.seq == m.mission_current),
                    int(item.autocontinue), *args, x, y, item.z, 0,
                )  # fmt: skip
        elif mtype == "MISSION_CLEAR_ALL":
            m.set_mission([])
            self._upload = None
            self._mav.mission_ack_send(src[0], src[1], int(MissionResult.ACCEPTED), 0)
        elif mtype == "MISSION_SET_CURRENT" and m.set_mission_current(msg.seq):
            self._send_message(42)

    def _request_next(self) -> None:
        up = self._upload
        if up is None:
            return
        up.last_request_s = time.monotonic()
        self._mav.mission_request_int_send(up.partner[0], up.partner[1], len(up.items), 0)

    def _mission_item(self, msg: Any, src: tuple[int, int], *, is_int: bool) -> None:
        up = self._upload
        if up is None or src != up.partner:
            return
        if msg.seq != len(up.items):
            return  # a duplicate or early item; the pending request is repeated on timeout
        frame, command = msg.frame, msg.command
        if is_int:
            x, y = int(msg.x), int(msg.y)
        elif frame in GLOBAL_FRAMES:
            x, y = deg_e7(msg.x), deg_e7(msg.y)
        else:
            x, y = int(msg.x), int(msg.y)
        error: MissionResult | int | None = None
        if msg.seq > 0 and command not in _MISSION_COMMANDS:
            error = MissionResult.UNSUPPORTED
        elif msg.seq > 0 and frame not in GLOBAL_FRAMES and frame != MavFrame.MISSION:
            error = MissionResult.UNSUPPORTED_FRAME
        elif frame in GLOBAL_FRAMES and not -900_000_000 <= x <= 900_000_000:
            error = 10  # MAV_MISSION_INVALID_PARAM5_X
        elif frame in GLOBAL_FRAMES and not -1_800_000_000 <= y <= 1_800_000_000:
            error = 11  # MAV_MISSION_INVALID_PARAM6_Y
        elif not all(math.isfinite(v) for v in (msg.param1, msg.param2, msg.param3, msg.param4, msg.z)):
            error = MissionResult.INVALID
        if error is not None:
            self._upload = None
            self._text(Severity.WARNING, f"Mission item {msg.seq} rejected")
            self._mav.mission_ack_send(src[0], src[1], int(error), 0)
            return
        up.items.append(
            MissionItem(
                command=command, frame=frame, param1=msg.param1, param2=msg.param2, param3=msg.param3,
                param4=msg.param4, x=x, y=y, z=msg.z, autocontinue=bool(msg.autocontinue),
            )
        )  # fmt: skip
        up.retries = 0
        if len(up.items) == up.count:
            self.model.set_mission(up.items)
            self._upload = None
            self._mav.mission_ack_send(src[0], src[1], int(MissionResult.ACCEPTED), 0)
        else:
            self._request_next()

    # ------------------------------------------------------------------ parameters
    def _param_value(self, name: str) -> None:
        names = list(self.model.params)
        self._mav.param_value_send(
            name.encode(), self.model.params[name], int(self.model.param_types[name]), len(names), names.index(name)
        )

    def _param(self, msg: Any) -> None:
        mtype = msg.get_type()
        names = list(self.model.params)
        if mtype == "PARAM_REQUEST_LIST":
            for each in names:
                self._param_value(each)
        elif mtype == "PARAM_REQUEST_READ":
            wanted: str | None = msg.param_id if msg.param_index < 0 else None
            if wanted is None and 0 <= msg.param_index < len(names):
                wanted = names[msg.param_index]
            if wanted in self.model.params:
                self._param_value(wanted)
        elif mtype == "PARAM_SET":
            name = msg.param_id
            if name not in self.model.params or not math.isfinite(msg.param_value):
                return  # ArduPilot ignores unknown names: the GCS times out waiting for PARAM_VALUE
            self.model.set_param(name, msg.param_value)
            self._param_value(name)

    # ------------------------------------------------------------------ camera
    def _start_capture(self, *, interval_s: float, count: int, first_index: int) -> MavResult:
        if interval_s < 0 or count < 0:
            return MavResult.DENIED
        if first_index > 0:
            self._image_index = first_index
        if count == 1 or interval_s == 0:
            self._capture_image()
            remaining = count - 1 if count > 1 else 0
            if count <= 1:
                self._capture = None
                return MavResult.ACCEPTED
            self._capture = _Capture(interval_s, remaining, time.monotonic() + interval_s)
        else:
            self._capture = _Capture(interval_s, count, time.monotonic())
        return MavResult.ACCEPTED

    def _quaternion(self) -> list[float]:
        m = self.model
        cr, sr = math.cos(m.roll / 2), math.sin(m.roll / 2)
        cp, sp = math.cos(m.pitch / 2), math.sin(m.pitch / 2)
        cy, sy = math.cos(m.yaw_ned / 2), math.sin(m.yaw_ned / 2)
        return [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]

    def _capture_image(self) -> None:
        lat, lon, alt = self.model.geodetic()
        self._mav.camera_image_captured_send(
            self._boot_ms(), int(time.time() * 1e6), 1, deg_e7(lat), deg_e7(lon), mm(alt),
            mm(self.model.rel_alt()), self._quaternion(), self._image_index, 1, b"",
        )  # fmt: skip
        self._image_index += 1

    def _tick_capture(self, now: float) -> None:
        cap = self._capture
        if cap is None or now < cap.next_s:
            return
        self._capture_image()
        cap.next_s = now + cap.interval_s
        if cap.remaining > 0:
            cap.remaining -= 1
            if cap.remaining == 0:
                self._capture = None

    # ------------------------------------------------------------------ telemetry
    def _heartbeat(self) -> None:
        m = self.model
        base = ModeFlag.CUSTOM_MODE_ENABLED | ModeFlag.STABILIZE_ENABLED | ModeFlag.MANUAL_INPUT_ENABLED
        if m.mode in GUIDED_LIKE:
            base |= ModeFlag.GUIDED_ENABLED
        if m.armed:
            base |= ModeFlag.SAFETY_ARMED
        status = MavState.CRITICAL if m.in_failsafe else MavState.ACTIVE if m.armed else MavState.STANDBY
        self._mav.heartbeat_send(MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA, int(base), int(m.mode), int(status))

    def _send_message(self, mid: int) -> None:
        m = self.model
        t = self._boot_ms()
        mav = self._mav
        if mid == 0:
            self._heartbeat()
        elif mid == 1:
            health = _SENSORS
            if not m.gps_ok:
                health &= ~(32 | 2097152)
            if m.in_failsafe:
                health &= ~33554432
            if m.prearm_failure() is not None:
                health &= ~268435456
            mav.sys_status_send(
                _SENSORS, _SENSORS, health, 200, int(m.voltage_v * 1000), int(m.current_a * 100),
                round(m.remaining_frac * 100), 0, 0, 0, 0, 0, 0,
            )  # fmt: skip
        elif mid == 2:
            mav.system_time_send(int(time.time() * 1e6), t)
        elif mid == 24:
            lat, lon, alt = m.geodetic()
            vn, ve, _ = m.velocity_ned()
            fix = 3 if m.gps_ok else 1
            cog = round(math.degrees(math.atan2(ve, vn)) % 360 * 100)
            mav.gps_raw_int_send(
                int(time.time() * 1e6), fix, deg_e7(lat), deg_e7(lon), mm(alt), 70 if m.gps_ok else 9999,
                120 if m.gps_ok else 9999, round(math.hypot(vn, ve) * 100), cog, 14 if m.gps_ok else 0,
            )  # fmt: skip
        elif mid == 30:
            mav.attitude_send(t, m.roll, m.pitch, m.yaw_ned, 0.0, 0.0, m.yaw_rate_meas)
        elif mid == 32:
            n, e, d = m.local_ned()
            vn, ve, vd = m.velocity_ned()
            mav.local_position_ned_send(t, n, e, d, vn, ve, vd)
        elif mid == 33:
            lat, lon, alt = m.geodetic()
            vn, ve, vd = m.velocity_ned()
            hdg = round(math.degrees(m.yaw_ned) % 360 * 100)
            mav.global_position_int_send(
                t, deg_e7(lat), deg_e7(lon), mm(alt), mm(m.rel_alt()), round(vn * 100), round(ve * 100),
                round(vd * 100), hdg,
            )  # fmt: skip
        elif mid == 42:
            total = max(0, len(m.mission) - 1)
            state = 5 if m.mission_complete else 3 if m.mode == CopterMode.AUTO else 2 if total else 1
            mav.mission_current_send(m.mission_current, total, state, 1 if m.mode == CopterMode.AUTO else 0)
        elif mid == 74:
            vn, ve, vd = m.velocity_ned()
            speed = math.hypot(vn, ve)
            hdg = round(math.degrees(m.yaw_ned) % 360)
            throttle = 0 if not m.armed else 10 if m.landed else 45
            mav.vfr_hud_send(speed, speed, hdg, throttle, m.geodetic(noisy=False)[2], -vd)
        elif mid == 85:
            target = m.target_position() or m.pos
            vel = m.target_velocity() or (0.0, 0.0, 0.0)
            mav.position_target_local_ned_send(
                t, int(MavFrame.LOCAL_NED), 0, target[1], target[0], -target[2], vel[1], vel[0], -vel[2],
                0.0, 0.0, 0.0, m.yaw_ned, 0.0,
            )  # fmt: skip
        elif mid == 87:
            target = m.target_position() or m.pos
            vel = m.target_velocity() or (0.0, 0.0, 0.0)
            lat, lon, _ = wgs84_from_enu(m.origin, *target)
            rel = target[2] - (m.home[2] if m.home else 0.0)
            mav.position_target_global_int_send(
                t, int(MavFrame.GLOBAL_RELATIVE_ALT_INT), 0, deg_e7(lat), deg_e7(lon), rel, vel[1], vel[0],
                -vel[2], 0.0, 0.0, 0.0, m.yaw_ned, 0.0,
            )  # fmt: skip
        elif mid == 147:
            cells = [round(m.voltage_v * 1000 / 3)] * 3 + [65535] * 7
            remaining_s = int((m.p("BATT_CAPACITY") - m.used_mah) / max(0.1, m.current_a) * 3.6)
            mav.battery_status_send(
                0, 1, 1, 32767, cells, int(m.current_a * 100), int(m.used_mah), int(m.used_mah * 0.0444 * 36),
                round(m.remaining_frac * 100), max(0, remaining_s), 0,
            )  # fmt: skip
        elif mid == 148:
            caps = 2 | 4 | 8 | 128 | 256 | 8192
            mav.autopilot_version_send(
                caps, (4 << 24) | (5 << 16) | (7 << 8) | 255, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5741,
                0x5341524D455348 + self.sysid,
            )  # fmt: skip
        elif mid == 193:
            flags = 0x33F if m.gps_ok else (1 | 4 | 128)  # no CONST_POS_MODE once GPS is in
            mav.ekf_status_report_send(flags, 0.05, 0.05, 0.05, 0.05, 0.0)
        elif mid == 242:
            home = m.home_geodetic()
            if home is None or m.home is None:
                return
            hx, hy, hz = m.home
            mav.home_position_send(
                deg_e7(home[0]), deg_e7(home[1]), mm(home[2]), hy, hx, -hz, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0
            )
        elif mid == 245:
            mav.extended_sys_state_send(0, int(m.landed_state))
        elif mid == 259:
            mav.camera_information_send(
                t, list(b"sarmesh".ljust(32, b"\0")), list(b"sim-cam".ljust(32, b"\0")), 1, 4.5, 6.17, 4.55,
                4000, 3000, 0, 2, 0, b"",
            )  # fmt: skip
        elif mid == 262:
            cap = self._capture
            mav.camera_capture_status_send(
                t, 0 if cap is None else 3, 0, cap.interval_s if cap else 0.0, 0, 1024.0, self._image_index
            )

    def _tick(self, dt: float) -> None:
        now = time.monotonic()
        self.model.step(dt)
        if self.model.home != self._last_home:
            self._last_home = self.model.home
            self._send_message(242)  # ArduPilot announces a new home at once
        if (self.model.mode, self.model.armed) != self._last_mode:
            self._last_mode = (self.model.mode, self.model.armed)
            self._heartbeat()  # report mode and arming changes at once rather than at the next 1 Hz slot
        for command, tsys, tcomp in self._pending_acks:
            self._mav.command_ack_send(command, int(MavResult.ACCEPTED), 100, 0, tsys, tcomp)
        self._pending_acks.clear()
        up = self._upload
        if up is not None and now - up.last_request_s > 1.0:
            up.retries += 1
            if up.retries > 5:
                self._text(Severity.WARNING, "Mission upload timeout")
                self._mav.mission_ack_send(up.partner[0], up.partner[1], int(MissionResult.OPERATION_CANCELLED), 0)
                self._upload = None
            else:
                self._request_next()
        self._tick_capture(now)
        self._flush_events()
        if now >= self._next_heartbeat:
            self._heartbeat()
            self._next_heartbeat = now + 1.0
        for mid, interval in list(self._streams.items()):
            due = self._due.get(mid, 0.0)
            if now >= due:
                self._send_message(mid)
                self._due[mid] = now + interval if now - due > interval else due + interval


def run_from_args(args: argparse.Namespace) -> int:
    """Start ``args.count`` simulators and run until SIGINT/SIGTERM."""
    params = dict(args.param)
    if args.gps_lock_s is not None:
        params["SIM_GPS_LOCK_S"] = args.gps_lock_s
    sims: list[CopterSim] = []
    try:
        for i in range(max(1, args.count)):
            home = GeoOrigin(args.home.lat_deg, args.home.lon_deg + i * 5e-5, args.home.alt_m)
            tcp_port = None if args.tcp_port is None else (args.tcp_port + i if args.tcp_port else 0)
            sim = CopterSim(
                host=args.host, port=args.port + i if args.port else 0, sysid=args.sysid + i, home=home,
                params=params, tcp_port=tcp_port, out=args.out, loop_hz=args.loop_hz, seed=args.seed + i,
                prearm_fail=args.prearm_fail, ack_in_progress=args.ack_in_progress,
            )  # fmt: skip
            sims.append(sim)
    except OSError as exc:
        for sim in sims:
            sim.stop()
        print(f"drone-sim: cannot bind: {exc}", file=sys.stderr)
        return 2
    done = threading.Event()

    def _stop(signum: int, frame: FrameType | None) -> None:
        done.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    for sim in sims:
        sim.start()
        host, port = sim.address
        tcp = sim.tcp_address
        extra = f" tcp={tcp[0]}:{tcp[1]}" if tcp else ""
        print(f"drone-sim sysid={sim.sysid} udp={host}:{port}{extra}", flush=True)
    while not done.wait(0.5):
        pass
    for sim in sims:
        sim.stop()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sarmesh.agents.drone.sim``."""
    parser = argparse.ArgumentParser(prog="sarmesh sim drone", description=__doc__.splitlines()[0])
    add_arguments(parser)
    logging.basicConfig(level=logging.WARNING)
    return run_from_args(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
