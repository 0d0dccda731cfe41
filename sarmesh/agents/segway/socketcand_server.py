"""A small socketcand-protocol server (ASCII raw mode) so processes share a simulated CAN bus over TCP.

It speaks what python-can's ``socketcand`` client expects: ``< hi >`` on connect, ``< ok >`` to
``< open ch >`` and ``< rawmode >``, ``< send ID DLC b0 … >`` from clients, ``< frame ID sec.usec HEX >``
and ``< error ID sec.usec >`` to clients. Bus semantics: a frame sent by one client reaches every other
client on the channel and the channel's simulated device, never its sender (like SocketCAN's default).

One named thread runs a selector loop and polls each device for due frames; nothing else touches the
sockets, so no locks guard them. Other threads hand work to the loop with :meth:`call`.
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

from sarmesh.errors import LinkError
from sarmesh.lifetime import Closing

log = logging.getLogger(__name__)

T = TypeVar("T")

# SocketCAN error-frame class bits (linux/can/error.h) carried in the id of ``< error … >``.
CAN_ERR_FLAG = 0x2000_0000
CAN_ERR_BUSOFF = 0x0000_0040
CAN_ERR_RESTARTED = 0x0000_0100

_MAX_TOKEN = 256
# The python-can client reads the ``< ok >`` of rawmode with one recv(); a frame sent right behind it
# could land in the same read and fail its handshake. Frames therefore wait until the client sends its
# first frame, or this long after rawmode for a listen-only client.
_RAWMODE_GRACE_S = 0.3


class BusDevice(Protocol):
    """A simulated node on one channel."""

    def on_frame(self, arbitration_id: int, data: bytes, now_s: float) -> None:
        """A frame some client put on the bus (monotonic time ``now_s``)."""

    def poll(self, now_s: float) -> list[tuple[int, bytes]]:
        """Frames the device transmits now; called at least every ``tick_s``."""


@dataclass
class ServerStats:
    """Counters since start; read with :meth:`SocketcandServer.stats`."""

    connections: int = 0
    frames_from_clients: int = 0
    frames_to_clients: int = 0
    malformed_commands: int = 0
    bus_offs: int = 0


@dataclass
class _Conn:
    sock: socket.socket
    inbuf: bytearray = field(default_factory=bytearray)
    channel: str | None = None
    raw: bool = False
    raw_since_s: float = 0.0
    streaming: bool = False
    bus_off: bool = False
    restart_at_s: float | None = None


def _format_frame(arbitration_id: int, data: bytes, wall_s: float) -> bytes:
    ident = f"{arbitration_id:03X}" if arbitration_id <= 0x7FF else f"{arbitration_id:08X}"
    sec = int(wall_s)
    usec = int((wall_s - sec) * 1e6)
    return f"< frame {ident} {sec}.{usec:06d} {data.hex().upper()} >".encode("ascii")


def _format_error(error_id: int, wall_s: float) -> bytes:
    sec = int(wall_s)
    usec = int((wall_s - sec) * 1e6)
    return f"< error {error_id:08X} {sec}.{usec:06d} >".encode("ascii")


def parse_send(body: str) -> tuple[int, bytes]:
    """Parse the body of ``< send ID DLC b0 … >`` (without brackets); raise ValueError if malformed."""
    parts = body.split()
    if len(parts) < 3 or parts[0] != "send":
        raise ValueError(f"not a send command: {body!r}")
    ident = int(parts[1], 16)
    if ident < 0 or ident > 0x1FFF_FFFF or (len(parts[1]) <= 3 and ident > 0x7FF):
        raise ValueError(f"bad CAN id {parts[1]!r}")
    dlc = int(parts[2], 16)
    payload = bytes(int(b, 16) for b in parts[3:])
    if not 0 <= dlc <= 8 or len(payload) != dlc:
        raise ValueError(f"DLC {parts[2]} does not match {len(payload)} data bytes")
    return ident, payload


class SocketcandServer(Closing):
    """Serve ``devices`` (channel name → device) on ``host:port`` (port 0 picks a free one).

    Context manager; :meth:`close` is idempotent. Raises :class:`LinkError` if it cannot bind.
    """

    def __init__(
        self,
        devices: dict[str, BusDevice],
        host: str = "127.0.0.1",
        port: int = 0,
        tick_s: float = 0.002,
    ) -> None:
        self._devices = dict(devices)
        self._tick_s = tick_s
        self._sel = selectors.DefaultSelector()
        self._conns: dict[int, _Conn] = {}
        self._tasks: list[Callable[[], None]] = []
        self._tasks_lock = threading.Lock()
        self._stats = ServerStats()
        self._closed = threading.Event()
        try:
            self._listener = socket.create_server((host, port), reuse_port=False)
        except OSError as exc:
            raise LinkError(f"socketcand server cannot listen on {host}:{port}: {exc}") from exc
        self._listener.setblocking(False)
        self._sel.register(self._listener, selectors.EVENT_READ, None)
        # A socketpair wakes the loop when another thread queues a task.
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self.host, self.port = self._listener.getsockname()[:2]
        self._thread = threading.Thread(target=self._run, name=f"socketcand-server-{self.port}", daemon=True)
        self._thread.start()

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(self._devices)

    def call(self, fn: Callable[[], T], timeout_s: float = 2.0) -> T:
        """Run ``fn`` on the server thread (so it may touch devices and connections); return its result."""
        if self._closed.is_set():
            raise LinkError("socketcand server is closed")
        fut: Future[T] = Future()

        def task() -> None:
            try:
                fut.set_result(fn())
            except BaseException as exc:
                fut.set_exception(exc)

        with self._tasks_lock:
            self._tasks.append(task)
        try:
            self._wake_w.send(b"x")
        except OSError as exc:
            raise LinkError("socketcand server is closed") from exc
        return fut.result(timeout=timeout_s)

    def stats(self) -> ServerStats:
        return self.call(lambda: ServerStats(**vars(self._stats)))

    def inject_bus_off(self, channel: str, restart_ms: int | None = None) -> int:
        """Put every raw-mode client of ``channel`` bus-off; returns how many.

        Each gets an error frame and then neither sends nor receives. With ``restart_ms`` they recover
        after that delay (like SocketCAN ``restart-ms``, with a "restarted" error frame); without it
        only a reopen (a new connection) recovers, as on a controller without auto-restart.
        """
        self._check_channel(channel)

        def go() -> int:
            wall = time.time()
            hit = 0
            for conn in list(self._conns.values()):
                if conn.channel == channel and conn.raw and not conn.bus_off:
                    self._write(conn, _format_error(CAN_ERR_FLAG | CAN_ERR_BUSOFF, wall))
                    conn.bus_off = True
                    if restart_ms is not None:
                        conn.restart_at_s = time.monotonic() + restart_ms / 1000.0
                    hit += 1
            self._stats.bus_offs += hit
            return hit

        return self.call(go)

    def drop_clients(self, channel: str | None = None) -> int:
        """Close every client connection (of ``channel``, or all); returns how many."""

        def go() -> int:
            victims = [c for c in self._conns.values() if channel is None or c.channel == channel]
            for conn in victims:
                self._drop(conn)
            return len(victims)

        return self.call(go)

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=5.0)
        for conn in list(self._conns.values()):
            self._drop(conn)
        for s in (self._listener, self._wake_r, self._wake_w):
            s.close()
        self._sel.close()

    # ------------------------------------------------------------------------------------------ loop

    def _check_channel(self, channel: str) -> None:
        if channel not in self._devices:
            raise LinkError(f"no simulated channel {channel!r} (have {', '.join(self._devices)})")

    def _run(self) -> None:
        try:
            while not self._closed.is_set():
                for key, _ in self._sel.select(timeout=self._tick_s):
                    if key.data is None:
                        self._accept()
                    elif key.data == "wake":
                        self._drain_wake()
                    else:
                        self._read(key.data)
                self._run_tasks()
                self._pump(time.monotonic())
        except Exception:
            log.exception("socketcand server loop died")
            raise

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, OSError):
            pass

    def _run_tasks(self) -> None:
        with self._tasks_lock:
            tasks, self._tasks = self._tasks, []
        for task in tasks:
            task()

    def _accept(self) -> None:
        try:
            sock, _ = self._listener.accept()
        except BlockingIOError:
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        conn = _Conn(sock)
        self._conns[sock.fileno()] = conn
        self._sel.register(sock, selectors.EVENT_READ, conn)
        self._stats.connections += 1
        self._write(conn, b"< hi >")

    def _drop(self, conn: _Conn) -> None:
        if self._conns.pop(conn.sock.fileno(), None) is None:
            return
        try:
            self._sel.unregister(conn.sock)
        except (KeyError, ValueError):
            pass
        conn.sock.close()

    def _write(self, conn: _Conn, payload: bytes) -> None:
        try:
            # Loopback clients drain fast; a client too slow to take a few frames is dropped rather
            # than allowed to stall the simulated bus for everyone.
            sent = conn.sock.send(payload)
            if sent != len(payload):
                raise BlockingIOError
        except (BlockingIOError, OSError):
            log.warning("socketcand client too slow or gone; dropping it")
            self._drop(conn)

    def _read(self, conn: _Conn) -> None:
        try:
            chunk = conn.sock.recv(65536)
        except BlockingIOError:
            return
        except OSError:
            chunk = b""
        if not chunk:
            self._drop(conn)
            return
        conn.inbuf += chunk
        while True:
            start = conn.inbuf.find(b"<")
            if start < 0:
                if conn.inbuf:
                    self._stats.malformed_commands += 1
                conn.inbuf.clear()
                return
            end = conn.inbuf.find(b">", start)
            if end < 0:
                if len(conn.inbuf) - start > _MAX_TOKEN:
                    self._stats.malformed_commands += 1
                    conn.inbuf.clear()
                else:
                    del conn.inbuf[:start]
                return
            token = bytes(conn.inbuf[start + 1 : end]).decode("ascii", "replace").strip()
            del conn.inbuf[: end + 1]
            self._command(conn, token)
            if conn.sock.fileno() < 0:
                return

    def _command(self, conn: _Conn, token: str) -> None:
        word = token.split(" ", 1)[0]
        if not conn.raw:
            if word == "open":
                channel = token[5:].strip()
                if channel in self._devices and conn.channel is None:
                    conn.channel = channel
                    self._write(conn, b"< ok >")
                else:
                    self._write(conn, b"< error could not open bus >")
            elif word == "rawmode" and conn.channel is not None:
                conn.raw = True
                conn.raw_since_s = time.monotonic()
                self._write(conn, b"< ok >")
            elif word == "echo":
                self._write(conn, b"< echo >")
            else:
                self._stats.malformed_commands += 1
                self._write(conn, b"< error unknown command >")
            return
        if word == "echo":
            self._write(conn, b"< echo >")
            return
        # Never answer a raw-mode client with ``< error text >``: its parser reads that as an error frame.
        try:
            ident, payload = parse_send(token)
        except ValueError as exc:
            self._stats.malformed_commands += 1
            log.debug("malformed socketcand command %r: %s", token, exc)
            return
        conn.streaming = True
        if conn.bus_off:
            return
        self._stats.frames_from_clients += 1
        assert conn.channel is not None
        now = time.monotonic()
        self._devices[conn.channel].on_frame(ident, payload, now)
        self._broadcast(conn.channel, [(ident, payload)], exclude=conn)

    def _broadcast(self, channel: str, frames: list[tuple[int, bytes]], exclude: _Conn | None = None) -> None:
        if not frames:
            return
        wall = time.time()
        payload = b"".join(_format_frame(i, d, wall) for i, d in frames)
        now = time.monotonic()
        for conn in list(self._conns.values()):
            if conn is exclude or conn.channel != channel or not conn.raw or conn.bus_off:
                continue
            if not conn.streaming:
                if now - conn.raw_since_s < _RAWMODE_GRACE_S:
                    continue
                conn.streaming = True
            self._write(conn, payload)
            self._stats.frames_to_clients += len(frames)

    def _pump(self, now: float) -> None:
        for conn in list(self._conns.values()):
            if conn.bus_off and conn.restart_at_s is not None and now >= conn.restart_at_s:
                conn.bus_off = False
                conn.restart_at_s = None
                self._write(conn, _format_error(CAN_ERR_FLAG | CAN_ERR_RESTARTED, time.time()))
        for channel, device in self._devices.items():
            self._broadcast(channel, device.poll(now))
