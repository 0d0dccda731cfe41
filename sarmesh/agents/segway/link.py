"""python-can link to a Segway RMP 200 (one powerbase) or RMP 400 (two powerbases on two buses).

The only sarmesh module that imports ``can``. Chosen by URL:

- ``socketcan://can0`` or ``socketcan://can0,can1`` (RMP 400: front, rear)
- ``socketcand://127.0.0.1:29536/can0,can1`` (a socketcand daemon, or ``sarmesh sim segway``)
- ``virtual://name[,name2]`` (python-can's in-process bus; something else must play the RMP)
- ``sim://`` (RMP 400) / ``sim://rmp200``: starts an in-process simulator served over loopback
  socketcand, so even this path goes through the real frames and the real python-can client.

Threads: one ``segway-rx-<channel>`` per bus owns that bus (connect, integrator reset, discard first
cycles, decode, bus-off / silence detection, reopen with capped exponential backoff) and one
``segway-tx`` resends the current command to every bus at 20 Hz (and at once on a new command). A
command not renewed by the client within ``command_timeout_s`` is replaced by zero (software stop);
the CU itself ramps to zero ~0.4 s after its last frame. Listeners run on the rx threads and must
not block.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can

from sarmesh.agents.segway import codec
from sarmesh.agents.segway.codec import (
    CommandOutOfRangeError,
    ConfigCommand,
    MalformedFrameError,
    MotionCommand,
    ResetIntegrators,
    StatusCycle,
    StatusCycleAssembler,
    StatusWords,
    UnknownFrameError,
)
from sarmesh.errors import CommandRejectedError, ConfigError, LinkError, LinkTimeoutError
from sarmesh.lifetime import Closing
from sarmesh.middleware.backends import BackendURL, parse_url

log = logging.getLogger(__name__)

_INT32 = 1 << 32
_BUS_OFF_CLASS = 0x40  # CAN_ERR_BUSOFF in the id of a SocketCAN error frame
_ECHO_GRACE_S = 0.3


@dataclass(frozen=True)
class LinkConfig:
    """Link tuning. Speeds in m/s, rates in rad/s (CCW positive), times in seconds."""

    turn_counts_per_radps: float = codec.DEFAULT_TURN_COUNTS_PER_RADPS
    max_linear_mps: float = codec.MAX_SPEED_MPS
    max_angular_radps: float = codec.TURN_LIMIT_COUNTS / codec.DEFAULT_TURN_COUNTS_PER_RADPS
    resend_hz: float = 20.0
    command_timeout_s: float = 0.5
    status_timeout_s: float = 0.5
    discard_cycles: int = 3
    reset_integrators: bool = True
    ready_timeout_s: float = 5.0
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 2.0
    # A jump larger than this between two cycles (≈ 20 m/s) is an integrator reset or a rebooted
    # base, not motion: it is absorbed into the software offset instead of moving the robot.
    max_step_m: float = 0.2
    recv_timeout_s: float = 0.05

    def __post_init__(self) -> None:
        turn_limit = codec.TURN_LIMIT_COUNTS / abs(self.turn_counts_per_radps or math.nan)
        if not 0 < self.max_linear_mps <= codec.MAX_SPEED_MPS + 1e-9:
            raise ConfigError(f"max_linear_mps {self.max_linear_mps} outside (0, {codec.MAX_SPEED_MPS:.2f}]")
        if not 0 < self.max_angular_radps <= turn_limit + 1e-9:
            raise ConfigError(f"max_angular_radps {self.max_angular_radps} outside (0, {turn_limit:.2f}]")
        if self.resend_hz < 4.0 or self.command_timeout_s <= 0 or self.status_timeout_s <= 0:
            raise ConfigError(f"unusable link timing: {self}")


@dataclass(frozen=True)
class Odometry:
    """Wheel odometry since connect, averaged over the ready powerbases.

    Displacements in m, ``yaw_rad`` the RMP's integrated yaw converted to CCW-positive (not wrapped),
    speeds in m/s and rad/s (CCW positive). ``stamp_s`` is ``time.monotonic()`` at reception.
    """

    stamp_s: float
    left_m: float
    right_m: float
    fore_aft_m: float
    yaw_rad: float
    left_mps: float
    right_mps: float
    yaw_rate_radps: float
    bases_ready: int

    @property
    def linear_mps(self) -> float:
        return 0.5 * (self.left_mps + self.right_mps)


@dataclass(frozen=True)
class BaseState:
    """What one powerbase last reported."""

    channel: str
    connected: bool
    ready: bool
    status_age_s: float
    cycle: StatusCycle | None
    status_words: StatusWords | None
    faults: tuple[str, ...]
    warnings: tuple[str, ...]

    @property
    def battery_v(self) -> float | None:
        return None if self.cycle is None else self.cycle.power.base_battery_v


@dataclass(frozen=True)
class LinkStats:
    """Counters since the link was opened."""

    frames_rx: int = 0
    cycles: int = 0
    incomplete_cycles: int = 0
    malformed_frames: int = 0
    unknown_ids: int = 0
    error_frames: int = 0
    bus_offs: int = 0
    reconnects: int = 0
    connect_failures: int = 0
    commands_sent: int = 0
    send_failures: int = 0
    software_stops: int = 0
    rejected_commands: int = 0
    foreign_commands: int = 0
    odometry_discontinuities: int = 0


@dataclass(frozen=True)
class LinkState:
    """A consistent snapshot: odometry, every base, counters, and whether commands are latched off."""

    odometry: Odometry | None
    bases: tuple[BaseState, ...]
    stats: LinkStats
    estopped: bool
    command: tuple[float, float]

    @property
    def link_ok(self) -> bool:
        return bool(self.bases) and all(b.ready for b in self.bases)

    @property
    def faults(self) -> tuple[str, ...]:
        out: list[str] = []
        for b in self.bases:
            out += [f"{b.channel}.{f}" for f in b.faults]
            if not b.ready:
                out.append(f"{b.channel}.link_down")
        return tuple(out)

    @property
    def warnings(self) -> tuple[str, ...]:
        return tuple(f"{b.channel}.{w}" for b in self.bases for w in b.warnings)

    @property
    def battery_v(self) -> float | None:
        volts = [v for v in (b.battery_v for b in self.bases) if v is not None]
        return min(volts) if volts else None


@dataclass(frozen=True)
class _BusSpec:
    interface: str
    channel: str
    host: str = ""
    port: int = 0


class _ReopenError(Exception):
    """Internal: the rx thread must close and reopen its bus."""


@dataclass
class _Base:
    spec: _BusSpec
    bus: can.BusABC | None = None
    send_lock: threading.Lock = field(default_factory=threading.Lock)
    assembler: StatusCycleAssembler = field(default_factory=StatusCycleAssembler)
    connected: bool = False
    ready: bool = False
    broken: str | None = None
    cycles_since_connect: int = 0
    prev_raw: tuple[int, int, int, int] | None = None
    last_status_s: float = 0.0
    cycle: StatusCycle | None = None
    status_words: StatusWords | None = None
    echo_mismatch_since: float | None = None
    ever_ready: bool = False
    thread: threading.Thread | None = None


def _wrap32(delta: int) -> int:
    return (delta + (1 << 31)) % _INT32 - (1 << 31)


def _split_channels(text: str, url: str) -> list[str]:
    channels = [c for c in text.strip("/").split(",") if c]
    if not 1 <= len(channels) <= 2:
        raise ConfigError(f"segway URL {url!r} needs one channel (RMP 200) or two (RMP 400), got {channels}")
    return channels


def bus_specs(url: BackendURL) -> list[_BusSpec]:
    """The buses a URL names (not for ``sim://``, which makes its own)."""
    netloc = url.raw.split("://", 1)[1].split("/", 1)[0].split("?", 1)[0]
    if url.scheme in {"socketcan", "virtual"}:
        return [_BusSpec(url.scheme, c) for c in _split_channels(netloc or url.path, url.raw)]
    if url.scheme == "socketcand":
        if not url.host or url.port is None:
            raise ConfigError(f"segway URL {url.raw!r} needs host:port, e.g. socketcand://127.0.0.1:29536/can0")
        return [_BusSpec("socketcand", c, url.host, url.port) for c in _split_channels(url.path, url.raw)]
    raise ConfigError(f"segway link does not handle scheme {url.scheme!r} in {url.raw!r}")


class SegwayLink(Closing):
    """Commands and odometry for one RMP over CAN; see the module docstring for URLs and threads.

    Opening blocks until every powerbase reports (or raises :class:`LinkTimeoutError`). Context
    manager; :meth:`close` stops the robot, is idempotent, and may be called from any thread.
    """

    def __init__(
        self,
        url: str | BackendURL,
        config: LinkConfig | None = None,
        *,
        wait_ready: bool = True,
    ) -> None:
        self.config = config or LinkConfig()
        self.url = url if isinstance(url, BackendURL) else parse_url(url)
        self._closed = threading.Event()
        self._close_lock = threading.Lock()
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._wake_tx = threading.Event()
        self._stats: dict[str, int] = dict.fromkeys(LinkStats.__dataclass_fields__, 0)
        self._listeners: list[Callable[[Odometry], None]] = []
        self._velocity = 0
        self._turn = 0
        self._last_client_s = time.monotonic()
        self._estopped = False
        self._configs: deque[tuple[ConfigCommand, int]] = deque()
        self._odo_counts = [0.0, 0.0, 0.0, 0.0]
        self._odometry: Odometry | None = None
        self._simulator: Any = None
        specs = self._start_simulator() if self.url.scheme == "sim" else bus_specs(self.url)
        self._bases = [_Base(spec) for spec in specs]
        for base in self._bases:
            base.thread = threading.Thread(
                target=self._rx_loop, args=(base,), name=f"segway-rx-{base.spec.channel}", daemon=True
            )
            base.thread.start()
        self._tx = threading.Thread(target=self._tx_loop, name="segway-tx", daemon=True)
        self._tx.start()
        if wait_ready:
            try:
                self.wait_until(lambda s: s.link_ok, self.config.ready_timeout_s, what="every powerbase ready")
            except BaseException:
                self.close()
                raise

    def _start_simulator(self) -> list[_BusSpec]:
        from sarmesh.agents.segway.sim import BaseParams, SimulatorService

        model = (self.url.host or "rmp400").lower()
        if model not in {"rmp200", "rmp400"}:
            raise ConfigError(f"sim URL {self.url.raw!r}: model must be rmp200 or rmp400")
        q = self.url.query
        try:
            params = BaseParams(
                turn_counts_per_radps=float(q.get("turn_counts_per_radps", self.config.turn_counts_per_radps)),
                initial_counts=(int(q.get("initial_counts", "0")),) * 4,
                reset_ignored=int(q.get("reset_ignored", "0"), 0),
            )
        except ValueError as exc:
            raise ConfigError(f"sim URL {self.url.raw!r}: {exc}") from exc
        self._simulator = SimulatorService(bases=1 if model == "rmp200" else 2, port=0, params=params)
        svc = self._simulator
        return [_BusSpec("socketcand", ch, svc.host, svc.port) for ch in svc.bases]

    # -------------------------------------------------------------------------------------- public

    @property
    def simulator(self) -> Any:
        """The in-process :class:`~sarmesh.agents.segway.sim.SimulatorService` of a ``sim://`` link."""
        return self._simulator

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(b.spec.channel for b in self._bases)

    def command(self, linear_mps: float, angular_radps: float) -> None:
        """Drive at ``linear_mps`` forward and ``angular_radps`` CCW; must be renewed within 0.5 s.

        Raises :class:`CommandOutOfRangeError` (nothing changes) for non-finite or out-of-limit values,
        :class:`CommandRejectedError` while the e-stop is latched, :class:`LinkError` after close.
        """
        cfg = self.config
        try:
            if not (math.isfinite(linear_mps) and math.isfinite(angular_radps)):
                raise CommandOutOfRangeError(f"command ({linear_mps!r}, {angular_radps!r}) is not finite")
            if abs(linear_mps) > cfg.max_linear_mps:
                raise CommandOutOfRangeError(f"linear {linear_mps} m/s outside ±{cfg.max_linear_mps} m/s")
            if abs(angular_radps) > cfg.max_angular_radps:
                raise CommandOutOfRangeError(
                    f"angular {angular_radps} rad/s outside ±{cfg.max_angular_radps:.3f} rad/s"
                )
            velocity = codec.velocity_counts(linear_mps, clamp=True)
            turn = codec.turn_counts(angular_radps, counts_per_radps=cfg.turn_counts_per_radps, clamp=True)
        except CommandOutOfRangeError:
            self._bump("rejected_commands")
            raise
        with self._lock:
            self._check_open()
            if self._estopped:
                self._stats["rejected_commands"] += 1
                raise CommandRejectedError("e-stop is latched: call release_estop() before commanding motion")
            self._velocity, self._turn = velocity, turn
            self._last_client_s = time.monotonic()
        self._wake_tx.set()

    def stop(self) -> None:
        """Command zero motion now (does not latch)."""
        with self._lock:
            self._velocity = self._turn = 0
            self._last_client_s = time.monotonic()
        self._wake_tx.set()

    def estop(self) -> None:
        """Command zero now and refuse motion until :meth:`release_estop`."""
        with self._lock:
            self._estopped = True
            self._velocity = self._turn = 0
            self._changed.notify_all()
        self._wake_tx.set()

    def release_estop(self) -> None:
        with self._lock:
            self._estopped = False
            self._changed.notify_all()

    def configure(self, command: ConfigCommand, param: int) -> None:
        """Queue a configuration command; it rides with the next 0x413 to every base."""
        MotionCommand(0, 0, command, param)  # validates, raises CommandOutOfRangeError
        with self._lock:
            self._check_open()
            self._configs.append((ConfigCommand(command), param))
        self._wake_tx.set()

    def set_max_velocity_scale(self, fraction: float) -> None:
        self.configure(ConfigCommand.MAX_VELOCITY_SCALE, codec.scale_param(fraction))

    def set_max_acceleration_scale(self, fraction: float) -> None:
        self.configure(ConfigCommand.MAX_ACCELERATION_SCALE, codec.scale_param(fraction))

    def set_max_turn_scale(self, fraction: float) -> None:
        self.configure(ConfigCommand.MAX_TURN_SCALE, codec.scale_param(fraction))

    def set_operational_mode(self, mode: codec.RequestedMode) -> None:
        self.configure(ConfigCommand.OPERATIONAL_MODE, int(mode))

    def shutdown_bases(self) -> None:
        """Send 0x412 (power down) to every base."""
        msg = can.Message(arbitration_id=codec.ID_SHUTDOWN, data=codec.Shutdown().encode(), is_extended_id=False)
        for base in self._bases:
            self._send(base, msg)

    def add_listener(self, fn: Callable[[Odometry], None]) -> None:
        """Call ``fn`` on the rx thread for every odometry update (~100 Hz per base); keep it short."""
        with self._lock:
            self._listeners.append(fn)

    def remove_listener(self, fn: Callable[[Odometry], None]) -> None:
        with self._lock:
            self._listeners.remove(fn)

    def odometry(self) -> Odometry:
        """Latest odometry; raises :class:`LinkError` before the first synchronised cycle."""
        with self._lock:
            if self._odometry is None:
                raise LinkError(f"no odometry yet from {self.url.raw}")
            return self._odometry

    def state(self) -> LinkState:
        with self._lock:
            return self._snapshot()

    def stats(self) -> LinkStats:
        with self._lock:
            return LinkStats(**self._stats)

    def wait_until(
        self, predicate: Callable[[LinkState], bool], timeout_s: float, what: str = "condition"
    ) -> LinkState:
        """Block until ``predicate(state)`` holds (re-checked on every update); raise LinkTimeoutError."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while True:
                snap = self._snapshot()
                if predicate(snap):
                    return snap
                left = deadline - time.monotonic()
                if left <= 0:
                    raise LinkTimeoutError(
                        f"segway link {self.url.raw}: no {what} within {timeout_s} s "
                        f"(faults {snap.faults}, stats {snap.stats})"
                    )
                if self._closed.is_set():
                    raise LinkError(f"segway link {self.url.raw} closed while waiting for {what}")
                self._changed.wait(min(left, 0.25))

    def close(self) -> None:
        with self._close_lock:
            if self._closed.is_set():
                return
            self._closed.set()
        stop = can.Message(arbitration_id=codec.ID_COMMAND, data=MotionCommand(0, 0).encode(), is_extended_id=False)
        for base in self._bases:
            self._send(base, stop)
        self._wake_tx.set()
        with self._changed:
            self._changed.notify_all()
        me = threading.current_thread()
        for t in [self._tx, *(b.thread for b in self._bases)]:
            if t is not None and t is not me and t.is_alive():
                t.join(timeout=2.0)
        for base in self._bases:
            self._close_bus(base)
        if self._simulator is not None:
            self._simulator.close()

    # -------------------------------------------------------------------------------------- internals

    def _check_open(self) -> None:
        if self._closed.is_set():
            raise LinkError(f"segway link {self.url.raw} is closed")

    def _bump(self, key: str, n: int = 1) -> int:
        with self._lock:
            self._stats[key] += n
            return self._stats[key]

    def _count_bad(self, key: str, detail: str) -> None:
        n = self._bump(key)
        # Log the 1st, 2nd, 4th, 8th, … occurrence so a babbling node cannot flood the log.
        if n & (n - 1) == 0:
            log.warning("segway %s #%d: %s", key.replace("_", " "), n, detail)

    def _snapshot(self) -> LinkState:
        now = time.monotonic()
        bases = []
        for b in self._bases:
            words = b.status_words
            warnings = list(words.warnings) if words else []
            if b.echo_mismatch_since is not None and now - b.echo_mismatch_since > _ECHO_GRACE_S:
                warnings.append("commands_ignored")
            bases.append(
                BaseState(
                    channel=b.spec.channel,
                    connected=b.connected,
                    ready=b.ready,
                    status_age_s=now - b.last_status_s if b.last_status_s else math.inf,
                    cycle=b.cycle,
                    status_words=words,
                    faults=words.faults if words else (),
                    warnings=tuple(warnings),
                )
            )
        cfg = self.config
        command = (
            self._velocity / codec.VELOCITY_COUNTS_PER_MPS,
            self._turn / cfg.turn_counts_per_radps,
        )
        return LinkState(self._odometry, tuple(bases), LinkStats(**self._stats), self._estopped, command)

    def _send(self, base: _Base, msg: can.Message) -> bool:
        bus = base.bus
        if bus is None or not base.connected:
            return False
        try:
            with base.send_lock:
                bus.send(msg, timeout=0.05)
        except (can.CanError, OSError, ValueError) as exc:
            self._bump("send_failures")
            base.broken = f"send failed: {exc}"
            return False
        return True

    def _tx_loop(self) -> None:
        period = 1.0 / self.config.resend_hz
        while not self._closed.is_set():
            self._wake_tx.wait(period)
            self._wake_tx.clear()
            if self._closed.is_set():
                return
            with self._lock:
                now = time.monotonic()
                if (self._velocity or self._turn) and now - self._last_client_s > self.config.command_timeout_s:
                    self._velocity = self._turn = 0
                    self._stats["software_stops"] += 1
                    log.warning("segway: no client command for %.2f s, stopping", now - self._last_client_s)
                    self._changed.notify_all()
                config, param = self._configs.popleft() if self._configs else (ConfigCommand.NONE, 0)
                payload = MotionCommand(self._velocity, self._turn, config, param).encode()
            msg = can.Message(arbitration_id=codec.ID_COMMAND, data=payload, is_extended_id=False)
            sent = sum(self._send(base, msg) for base in self._bases)
            if sent:
                self._bump("commands_sent", sent)

    # ---- rx side: each base's thread owns its bus

    def _rx_loop(self, base: _Base) -> None:
        cfg = self.config
        delay = cfg.backoff_initial_s
        while not self._closed.is_set():
            try:
                self._connect(base)
            except LinkError as exc:
                self._bump("connect_failures")
                log.warning("segway %s: %s; retrying in %.2f s", base.spec.channel, exc, delay)
                self._closed.wait(delay)
                delay = min(delay * 2.0, cfg.backoff_max_s)
                continue
            try:
                self._receive(base)
            except _ReopenError as exc:
                if not self._closed.is_set():
                    log.warning("segway %s: %s; reopening", base.spec.channel, exc)
            finally:
                was_ready = base.ready
                self._close_bus(base)
                with self._changed:
                    self._changed.notify_all()
            if self._closed.is_set():
                return
            self._bump("reconnects")
            if was_ready:
                delay = cfg.backoff_initial_s
            self._closed.wait(delay)
            delay = min(delay * 2.0, cfg.backoff_max_s)

    def _open_bus(self, spec: _BusSpec) -> can.BusABC:
        try:
            if spec.interface == "socketcand":
                # python-can's socketcand client retries a refused connect for 10 s in a tight loop;
                # probing first keeps our own backoff in charge.
                with socket.create_connection((spec.host, spec.port), timeout=1.0):
                    pass
                return can.Bus(
                    interface="socketcand", channel=spec.channel, host=spec.host, port=spec.port, tcp_tune=True
                )
            return can.Bus(interface=spec.interface, channel=spec.channel)
        except (can.CanError, OSError, ValueError) as exc:
            raise LinkError(f"cannot open {spec.interface} bus {spec.channel!r}: {exc}") from exc

    def _connect(self, base: _Base) -> None:
        bus = self._open_bus(base.spec)
        with self._lock:
            base.bus = bus
            base.connected = True
            base.ready = False
            base.broken = None
            base.cycles_since_connect = 0
            base.assembler = StatusCycleAssembler()
            base.last_status_s = time.monotonic()
            first = not base.ever_ready
            velocity, turn = self._velocity, self._turn
        if first and self.config.reset_integrators:
            reset = MotionCommand(velocity, turn, ConfigCommand.RESET_INTEGRATORS, int(ResetIntegrators.ALL))
            msg = can.Message(arbitration_id=codec.ID_COMMAND, data=reset.encode(), is_extended_id=False)
            # Idempotent, and a lost reset would leave the field's huge initial odometry: send thrice.
            for _ in range(3):
                self._send(base, msg)
        log.info("segway %s: connected (%s)", base.spec.channel, base.spec.interface)

    def _close_bus(self, base: _Base) -> None:
        with self._lock:
            bus, base.bus = base.bus, None
            base.connected = base.ready = False
            base.echo_mismatch_since = None
        if bus is not None:
            with base.send_lock:
                try:
                    bus.shutdown()
                except (can.CanError, OSError) as exc:
                    log.debug("segway %s: shutdown: %s", base.spec.channel, exc)

    def _receive(self, base: _Base) -> None:
        cfg = self.config
        bus = base.bus
        assert bus is not None
        while not self._closed.is_set():
            if base.broken:
                raise _ReopenError(base.broken)
            try:
                msg = bus.recv(timeout=cfg.recv_timeout_s)
            except (can.CanError, OSError, ValueError) as exc:
                raise _ReopenError(f"receive failed: {exc}") from exc
            now = time.monotonic()
            if now - base.last_status_s > cfg.status_timeout_s:
                raise _ReopenError(f"no status for {now - base.last_status_s:.2f} s")
            if getattr(bus, "state", can.BusState.ACTIVE) == can.BusState.ERROR:
                self._bump("bus_offs")
                raise _ReopenError("bus state ERROR")
            if msg is None:
                continue
            self._bump("frames_rx")
            if msg.is_error_frame:
                self._bump("error_frames")
                if msg.arbitration_id & _BUS_OFF_CLASS:
                    self._bump("bus_offs")
                    raise _ReopenError("bus-off error frame")
                continue
            self._handle_frame(base, msg, now)

    def _handle_frame(self, base: _Base, msg: can.Message, now: float) -> None:
        if msg.is_extended_id or msg.is_remote_frame or msg.is_fd:
            self._count_bad("unknown_ids", f"{base.spec.channel}: non-RMP frame {msg}")
            return
        try:
            decoded = codec.decode_frame(msg.arbitration_id, bytes(msg.data))
        except UnknownFrameError as exc:
            self._count_bad("unknown_ids", f"{base.spec.channel}: {exc}")
            return
        except MalformedFrameError as exc:
            self._count_bad("malformed_frames", f"{base.spec.channel}: {exc}")
            return
        if isinstance(decoded, MotionCommand | codec.Shutdown):
            self._count_bad("foreign_commands", f"{base.spec.channel}: another node commands the base: {decoded}")
            return
        if isinstance(decoded, StatusWords):
            with self._changed:
                base.status_words = decoded
                self._changed.notify_all()
            return
        if isinstance(decoded, codec.Heartbeat):
            return
        before = base.assembler.incomplete
        cycle = base.assembler.feed(decoded)
        if base.assembler.incomplete != before:
            self._bump("incomplete_cycles")
        if cycle is not None:
            self._on_cycle(base, cycle, now)

    def _on_cycle(self, base: _Base, cycle: StatusCycle, now: float) -> None:
        raw = (
            cycle.wheel_displacement.left_counts,
            cycle.wheel_displacement.right_counts,
            cycle.body_displacement.fore_aft_counts,
            cycle.body_displacement.yaw_counts,
        )
        max_step = (
            self.config.max_step_m * codec.DISPLACEMENT_COUNTS_PER_M,
            self.config.max_step_m * codec.DISPLACEMENT_COUNTS_PER_M,
            self.config.max_step_m * codec.DISPLACEMENT_COUNTS_PER_M,
            codec.YAW_COUNTS_PER_REV / 8,
        )
        listeners: list[Callable[[Odometry], None]] = []
        with self._changed:
            self._stats["cycles"] += 1
            base.last_status_s = now
            base.cycle = cycle
            self._track_echo(base, cycle, now)
            base.cycles_since_connect += 1
            if not base.ready:
                # The first cycles after connect predate the integrator reset; the next one sets the
                # software offset so odometry continues where it was (zero on first connect).
                if base.cycles_since_connect > self.config.discard_cycles:
                    base.prev_raw = raw
                    base.ready = base.ever_ready = True
                    log.info("segway %s: synchronised", base.spec.channel)
                self._changed.notify_all()
                if not base.ready:
                    return
            prev = base.prev_raw or raw
            base.prev_raw = raw
            ready = sum(1 for b in self._bases if b.ready) or 1
            for i in range(4):
                delta = _wrap32(raw[i] - prev[i])
                if abs(delta) > max_step[i]:
                    self._stats["odometry_discontinuities"] += 1
                    log.warning("segway %s: odometry jump of %d counts absorbed", base.spec.channel, delta)
                    delta = 0
                self._odo_counts[i] += delta / ready
            self._odometry = self._make_odometry(now, ready)
            odometry = self._odometry
            listeners = list(self._listeners)
            self._changed.notify_all()
        for fn in listeners:
            try:
                fn(odometry)
            except Exception:
                log.exception("segway odometry listener failed")

    def _track_echo(self, base: _Base, cycle: StatusCycle, now: float) -> None:
        # A base powered before the computer may ignore commands: its echo then never matches.
        matches = (cycle.echo.velocity_counts, cycle.echo.turn_counts) == (self._velocity, self._turn)
        if matches:
            base.echo_mismatch_since = None
        elif base.echo_mismatch_since is None:
            base.echo_mismatch_since = now

    def _make_odometry(self, now: float, ready: int) -> Odometry:
        cycles = [b.cycle for b in self._bases if b.ready and b.cycle is not None]
        n = len(cycles) or 1
        c = self._odo_counts
        return Odometry(
            stamp_s=now,
            left_m=c[0] / codec.DISPLACEMENT_COUNTS_PER_M,
            right_m=c[1] / codec.DISPLACEMENT_COUNTS_PER_M,
            fore_aft_m=c[2] / codec.DISPLACEMENT_COUNTS_PER_M,
            yaw_rad=-c[3] * 2.0 * math.pi / codec.YAW_COUNTS_PER_REV,
            left_mps=sum(x.wheels.left_mps for x in cycles) / n,
            right_mps=sum(x.wheels.right_mps for x in cycles) / n,
            yaw_rate_radps=sum(x.wheels.yaw_rate_enu_radps for x in cycles) / n,
            bases_ready=ready,
        )


def open_link(url: str, config: LinkConfig | None = None) -> SegwayLink:
    """Open a link by URL (same as the constructor; kept for symmetry with the backend registry)."""
    return SegwayLink(url, config)


__all__ = [
    "BaseState",
    "LinkConfig",
    "LinkState",
    "LinkStats",
    "Odometry",
    "SegwayLink",
    "open_link",
]
