"""RMP 200-class powerbase simulator speaking the real CAN frames, and the ``sarmesh sim segway`` service.

:class:`PowerbaseSim` is pure state advanced by explicit monotonic time: it takes 0x413 / 0x412 payloads
and produces the 0x400–0x407 cycle at 100 Hz, 0x680 status words and the 0x688 heartbeat. It models a
skid-steer base (acceleration limits, the max velocity / acceleration / turn scales, the turn mapping
as a calibration parameter), the CU's ~400 ms command hold then ramp to zero, battery drain, E-stop,
mode changes, power-down, and injectable faults (wheel slip, low battery). Bus-off is a transport
fault and lives in :mod:`.socketcand_server`.

:class:`SimulatorService` serves one base per channel (``can0``, ``can1`` for an RMP 400) over the
socketcand protocol, so other processes join with python-can's ``socketcand`` interface.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from sarmesh.agents.segway import codec
from sarmesh.agents.segway.codec import (
    ConfigCommand,
    GainSchedule,
    MalformedFrameError,
    MotionCommand,
    OperationalMode,
    RequestedMode,
    ResetIntegrators,
    StatusWord1,
    StatusWord2,
)
from sarmesh.agents.segway.socketcand_server import SocketcandServer
from sarmesh.errors import ConfigError, LinkError
from sarmesh.lifetime import Closing

log = logging.getLogger(__name__)

_TWO_PI = 2.0 * math.pi
_INT32 = 1 << 32


def _wrap_int32(value: float) -> int:
    counts = round(value) % _INT32
    return counts - _INT32 if counts >= 1 << 31 else counts


def _clamp16(value: float) -> int:
    return max(-0x8000, min(0x7FFF, round(value)))


def _approach(current: float, target: float, max_step: float) -> float:
    if target > current:
        return min(target, current + max_step)
    return max(target, current - max_step)


@dataclass(frozen=True)
class BaseParams:
    """Physical and protocol parameters of one simulated powerbase (SI units)."""

    # Effective wheel track of a skid-steer base: larger than the geometric one because the wheels
    # slide sideways in a turn. Odometry must be calibrated with the same value.
    track_width_m: float = 0.70
    max_accel_mps2: float = 1.5
    max_yaw_accel_radps2: float = 4.0
    estop_decel_mps2: float = 4.0
    turn_counts_per_radps: float = codec.DEFAULT_TURN_COUNTS_PER_RADPS
    hold_s: float = 0.4
    cycle_period_s: float = 0.01
    status_words_every: int = 5
    heartbeat_period_s: float = 1.0
    firmware_build: int = 0x0D3A
    ui_battery_counts: int = 397
    battery_full_v: float = 76.0
    battery_low_v: float = 66.0
    battery_empty_v: float = 60.0
    drain_idle_v_per_s: float = 0.0005
    drain_moving_v_per_m: float = 0.002
    slip_ratio: float = 0.3
    # Integrator values at power-up, and the reset bits the CU silently ignores (field problem: the
    # reset does not always clear all four), so the link's software offsets are exercised.
    initial_counts: tuple[int, int, int, int] = (0, 0, 0, 0)
    reset_ignored: int = 0

    def __post_init__(self) -> None:
        if self.track_width_m <= 0 or self.cycle_period_s <= 0 or self.turn_counts_per_radps == 0:
            raise ConfigError(f"unusable simulator parameters: {self}")


@dataclass
class SimCounters:
    frames_in: int = 0
    commands: int = 0
    malformed: int = 0
    ignored: int = 0


@dataclass
class PowerbaseSim:
    """One powerbase; ``now_s`` is any monotonic clock (seconds) shared by every call."""

    params: BaseParams = field(default_factory=BaseParams)
    now_s: float = 0.0
    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        p = self.params
        self.counters = SimCounters()
        self.powered = True
        self.mode = OperationalMode.TRACTOR
        self.gain = GainSchedule.LIGHT
        self.velocity_scale = codec.SCALE_FULL
        self.accel_scale = codec.SCALE_FULL
        self.turn_scale = codec.SCALE_FULL
        self.current_limit = codec.CURRENT_LIMIT_FULL
        self.balance_lockout = 0
        self.estop = False
        self.slip = False
        self.battery_v = p.battery_full_v
        self.v_mps = 0.0
        self.w_radps = 0.0
        self.accel_mps2 = 0.0
        self.last_command: MotionCommand = MotionCommand(0, 0)
        self.last_command_s = -math.inf
        left, right, fore_aft, yaw = p.initial_counts
        self.left_m = left / codec.DISPLACEMENT_COUNTS_PER_M
        self.right_m = right / codec.DISPLACEMENT_COUNTS_PER_M
        self.fore_aft_m = fore_aft / codec.DISPLACEMENT_COUNTS_PER_M
        self.yaw_cw_rev = yaw / codec.YAW_COUNTS_PER_REV
        self.servo_frames = 0
        self._next_cycle_s = self.now_s
        self._cycles = 0
        self._next_heartbeat_s = self.now_s
        self._heartbeats = 0

    # ---------------------------------------------------------------------------------------- input

    def on_frame(self, arbitration_id: int, data: bytes, now_s: float) -> None:
        """Apply a frame from the bus; malformed commands are counted and ignored (never moved on)."""
        self.advance(now_s)
        self.counters.frames_in += 1
        if not self.powered:
            return
        if arbitration_id == codec.ID_SHUTDOWN:
            self._power_down()
            return
        if arbitration_id != codec.ID_COMMAND:
            self.counters.ignored += 1
            return
        try:
            cmd = MotionCommand.decode(data)
        except MalformedFrameError as exc:
            self.counters.malformed += 1
            log.debug("simulated RMP ignores %s", exc)
            return
        self.counters.commands += 1
        self.last_command = cmd
        self.last_command_s = now_s
        self._configure(cmd.config_id, cmd.config_param)

    def _configure(self, command: ConfigCommand, param: int) -> None:
        if command == ConfigCommand.MAX_VELOCITY_SCALE:
            self.velocity_scale = param
        elif command == ConfigCommand.MAX_ACCELERATION_SCALE:
            self.accel_scale = param
        elif command == ConfigCommand.MAX_TURN_SCALE:
            self.turn_scale = param
        elif command == ConfigCommand.GAIN_SCHEDULE:
            self.gain = GainSchedule(param)
        elif command == ConfigCommand.CURRENT_LIMIT_SCALE:
            self.current_limit = param
        elif command == ConfigCommand.BALANCE_LOCKOUT:
            self.balance_lockout = param
        elif command == ConfigCommand.OPERATIONAL_MODE:
            if param == RequestedMode.POWER_DOWN:
                self._power_down()
            elif param == RequestedMode.BALANCE and self.balance_lockout:
                log.info("simulated RMP: balance mode locked out")
            else:
                self.mode = OperationalMode(param)
        elif command == ConfigCommand.RESET_INTEGRATORS:
            bits = param & ~self.params.reset_ignored
            if bits & ResetIntegrators.LEFT_WHEEL:
                self.left_m = 0.0
            if bits & ResetIntegrators.RIGHT_WHEEL:
                self.right_m = 0.0
            if bits & ResetIntegrators.FORE_AFT:
                self.fore_aft_m = 0.0
            if bits & ResetIntegrators.YAW:
                self.yaw_cw_rev = 0.0

    def _power_down(self) -> None:
        self.powered = False
        self.v_mps = self.w_radps = self.accel_mps2 = 0.0

    # ------------------------------------------------------------------------------- fault control

    def set_estop(self, engaged: bool) -> None:
        self.estop = engaged

    def set_slip(self, slipping: bool) -> None:
        self.slip = slipping

    def set_battery(self, volts: float) -> None:
        self.battery_v = volts

    def power_on(self) -> None:
        if not self.powered:
            self.powered = True
            self.mode = OperationalMode.TRACTOR
            self._next_cycle_s = self.now_s

    @property
    def motors_enabled(self) -> bool:
        return (
            self.powered
            and not self.estop
            and self.battery_v > self.params.battery_empty_v
            and self.mode != OperationalMode.DISABLED
        )

    # -------------------------------------------------------------------------------------- physics

    def advance(self, now_s: float) -> None:
        """Integrate the base up to ``now_s`` (earlier times are ignored)."""
        dt = now_s - self.now_s
        if dt <= 0.0:
            return
        # Sub-steps keep the ramp and the pose integration accurate if the caller is late.
        steps = max(1, math.ceil(dt / 0.005))
        h = dt / steps
        start = self.now_s
        for k in range(1, steps + 1):
            self._step(h)
            self.now_s = start + k * h
        self.now_s = now_s

    def _targets(self) -> tuple[float, float]:
        if not self.motors_enabled or self.now_s - self.last_command_s > self.params.hold_s:
            return 0.0, 0.0
        cmd = self.last_command
        v = cmd.velocity_counts / codec.VELOCITY_COUNTS_PER_MPS * self.velocity_scale / codec.SCALE_FULL
        w = cmd.turn_counts / self.params.turn_counts_per_radps * self.turn_scale / codec.SCALE_FULL
        return v, w

    def _step(self, h: float) -> None:
        p = self.params
        v_target, w_target = self._targets()
        if self.motors_enabled:
            scale = max(self.accel_scale, 1) / codec.SCALE_FULL
            dv_max, dw_max = p.max_accel_mps2 * scale * h, p.max_yaw_accel_radps2 * scale * h
        else:
            dv_max = p.estop_decel_mps2 * h
            dw_max = p.max_yaw_accel_radps2 * 2.0 * h
        v_old = self.v_mps
        self.v_mps = _approach(self.v_mps, v_target, dv_max)
        self.w_radps = _approach(self.w_radps, w_target, dw_max)
        self.accel_mps2 = (self.v_mps - v_old) / h
        v, w = 0.5 * (v_old + self.v_mps), self.w_radps
        heading = self.yaw_rad + 0.5 * w * h
        self.x_m += v * math.cos(heading) * h
        self.y_m += v * math.sin(heading) * h
        self.yaw_rad = math.remainder(self.yaw_rad + w * h, _TWO_PI)
        left, right = self.wheel_speeds()
        self.left_m += left * h
        self.right_m += right * h
        self.fore_aft_m += v * h
        self.yaw_cw_rev -= w * h / _TWO_PI
        self.battery_v -= p.drain_idle_v_per_s * h + p.drain_moving_v_per_m * abs(v) * h

    def wheel_speeds(self) -> tuple[float, float]:
        """Reported left/right wheel speeds (m/s); a slipping left wheel spins faster than the ground."""
        half = 0.5 * self.params.track_width_m * self.w_radps
        left, right = self.v_mps - half, self.v_mps + half
        if self.slip:
            left *= 1.0 + self.params.slip_ratio
        return left, right

    # --------------------------------------------------------------------------------------- output

    def poll(self, now_s: float) -> list[tuple[int, bytes]]:
        """Frames due by ``now_s``: at most one status cycle (a late caller gets no burst)."""
        self.advance(now_s)
        if not self.powered:
            return []
        frames: list[tuple[int, bytes]] = []
        if now_s >= self._next_cycle_s:
            period = self.params.cycle_period_s
            self._next_cycle_s += period
            if self._next_cycle_s <= now_s - period:
                self._next_cycle_s = now_s + period
            frames.extend(self.status_cycle())
            self._cycles += 1
            if self._cycles % self.params.status_words_every == 0:
                frames.append(codec.encode_frame(self.status_words()))
        if now_s >= self._next_heartbeat_s:
            self._next_heartbeat_s = now_s + self.params.heartbeat_period_s
            self._heartbeats = (self._heartbeats + 1) & 0xFFFF
            frames.append(codec.encode_frame(codec.Heartbeat(self._heartbeats.to_bytes(2, "big") + bytes(6))))
        return frames

    def status_cycle(self) -> list[tuple[int, bytes]]:
        """The eight 0x400–0x407 frames describing the current state."""
        self.servo_frames = (self.servo_frames + 1) & 0xFFFF
        left, right = self.wheel_speeds()
        yaw_rate_cw_dps = -math.degrees(self.w_radps)
        torque = _clamp16(self.accel_mps2 * 12.0 * codec.TORQUE_COUNTS_PER_NM)
        mode = self.mode if self.motors_enabled else OperationalMode.DISABLED
        messages: list[codec.Message] = [
            codec.FirmwareStatus(self.params.firmware_build),
            codec.AttitudeStatus(0, 0, 0, 0),
            codec.WheelStatus(
                _clamp16(left * codec.VELOCITY_COUNTS_PER_MPS),
                _clamp16(right * codec.VELOCITY_COUNTS_PER_MPS),
                _clamp16(yaw_rate_cw_dps * codec.ANGLE_COUNTS_PER_DEG),
                self.servo_frames,
            ),
            codec.WheelDisplacement(
                _wrap_int32(self.left_m * codec.DISPLACEMENT_COUNTS_PER_M),
                _wrap_int32(self.right_m * codec.DISPLACEMENT_COUNTS_PER_M),
            ),
            codec.BodyDisplacement(
                _wrap_int32(self.fore_aft_m * codec.DISPLACEMENT_COUNTS_PER_M),
                _wrap_int32(self.yaw_cw_rev * codec.YAW_COUNTS_PER_REV),
            ),
            codec.MotorTorque(torque, torque),
            codec.PowerStatus(
                mode,
                self.gain,
                self.params.ui_battery_counts,
                max(0, min(0xFFFF, round(self.battery_v * 4.0))),
            ),
            codec.CommandEcho(self.last_command.velocity_counts, self.last_command.turn_counts),
        ]
        return [codec.encode_frame(m) for m in messages]

    def status_words(self) -> codec.StatusWords:
        p = self.params
        word1 = 0
        if self.motors_enabled:
            word1 |= StatusWord1.MOTORS_ENABLED
        if self.mode == OperationalMode.BALANCE:
            word1 |= StatusWord1.BALANCE_MODE
        if self.slip:
            word1 |= StatusWord1.WHEEL_SLIP
        if self.battery_v <= p.battery_low_v:
            word1 |= StatusWord1.LOW_BATTERY_HAZARD
        word2 = 0
        if self.battery_v <= p.battery_empty_v:
            word1 |= StatusWord1.EMPTY_BATTERY_HAZARD
            word2 |= StatusWord2.BATTERY_EMPTY | StatusWord2.BATTERY_EMPTY << 8
        if self.estop:
            word2 |= StatusWord2.ESTOP_SWITCH_OPEN | StatusWord2.ESTOP_SWITCH_OPEN << 8
        hardware_mode = int(self.mode) if self.motors_enabled else 0
        return codec.StatusWords(0x0004 | hardware_mode, int(word1), int(word2), 0x3E57)

    def state(self) -> dict[str, Any]:
        """Ground truth and settings as plain JSON-able values (for tests and the control console)."""
        return {
            "x_m": self.x_m,
            "y_m": self.y_m,
            "yaw_rad": self.yaw_rad,
            "v_mps": self.v_mps,
            "w_radps": self.w_radps,
            "battery_v": self.battery_v,
            "mode": self.mode.name.lower(),
            "powered": self.powered,
            "estop": self.estop,
            "slip": self.slip,
            "motors_enabled": self.motors_enabled,
            "velocity_scale": self.velocity_scale,
            "echo_velocity_counts": self.last_command.velocity_counts,
            "echo_turn_counts": self.last_command.turn_counts,
            **{f"counter_{k}": v for k, v in asdict(self.counters).items()},
        }


# ------------------------------------------------------------------------------------------ service


class SimulatorService(Closing):
    """Simulated powerbases served over socketcand on ``host:port`` (0 = a free port).

    ``bases`` = 1 (RMP 200) or 2 (RMP 400, channels ``can0`` front and ``can1`` rear). Context manager;
    :meth:`close` is idempotent. All device access runs on the server thread through :meth:`control`.
    """

    def __init__(
        self,
        bases: int = 2,
        host: str = "127.0.0.1",
        port: int = 0,
        params: BaseParams | None = None,
        channels: Sequence[str] | None = None,
    ) -> None:
        names = list(channels) if channels else [f"can{i}" for i in range(bases)]
        if len(names) != bases or not 1 <= bases <= 4:
            raise ConfigError(f"{bases} bases need as many channel names, got {names}")
        now = time.monotonic()
        self.bases = {name: PowerbaseSim(params or BaseParams(), now_s=now) for name in names}
        self.server = SocketcandServer(dict(self.bases), host=host, port=port)

    @property
    def port(self) -> int:
        return int(self.server.port)

    @property
    def host(self) -> str:
        return str(self.server.host)

    def url(self, *channels: str) -> str:
        """A ``socketcand://`` link URL for ``channels`` (default: every channel)."""
        chosen = channels or tuple(self.bases)
        return f"socketcand://{self.host}:{self.port}/{','.join(chosen)}"

    def close(self) -> None:
        self.server.close()

    def control(self, line: str) -> dict[str, Any]:
        """Run one console command (see :data:`CONSOLE_HELP`); returns a JSON-able reply."""
        words = line.split()
        if not words:
            raise ConfigError("empty simulator command")
        cmd, args = words[0], words[1:]
        if cmd == "busoff":
            channel = args[0] if args else next(iter(self.bases))
            restart = int(args[1]) if len(args) > 1 else None
            return {"bus_off_clients": self.server.inject_bus_off(channel, restart)}
        if cmd == "drop":
            return {"dropped": self.server.drop_clients(args[0] if args else None)}
        if cmd == "stats":
            return {"server": asdict(self.server.stats())}
        targets = self._targets(args[1:] if cmd in {"estop", "slip", "battery"} else args)
        value = args[0] if args else ""

        def apply() -> dict[str, Any]:
            for base in targets:
                if cmd == "estop":
                    base.set_estop(_on_off(value))
                elif cmd == "slip":
                    base.set_slip(_on_off(value))
                elif cmd == "battery":
                    base.set_battery(float(value))
                elif cmd == "poweron":
                    base.power_on()
                elif cmd != "state":
                    raise ConfigError(f"unknown simulator command {line!r}")
            return {name: base.state() for name, base in self.bases.items()}

        return self.server.call(apply)

    def _targets(self, args: list[str]) -> list[PowerbaseSim]:
        if not args:
            return list(self.bases.values())
        missing = [a for a in args if a not in self.bases]
        if missing:
            raise ConfigError(f"no simulated channel {missing} (have {list(self.bases)})")
        return [self.bases[a] for a in args]


CONSOLE_HELP = """commands (one per line on stdin, one JSON reply per line on stdout):
  state                       ground truth of every base
  estop on|off [channel…]     E-stop switch
  slip on|off [channel…]      left-wheel slip fault
  battery VOLTS [channel…]    set base battery voltage (e.g. 64 = low battery hazard)
  poweron [channel…]          power a base back on after 0x412 / mode 3
  busoff [channel] [restart_ms]  put that channel's clients bus-off
  drop [channel]              close client connections
  stats                       socketcand server counters
  quit"""


def _on_off(value: str) -> bool:
    if value not in {"on", "off"}:
        raise ConfigError(f"expected on|off, got {value!r}")
    return value == "on"


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog="sarmesh sim segway", description=__doc__)
    p.add_argument("--host", default="127.0.0.1", help="address to serve socketcand on (default loopback)")
    p.add_argument("--port", type=int, default=29536, help="TCP port (0 = pick a free one)")
    p.add_argument("--bases", type=int, default=2, choices=(1, 2), help="1 = RMP 200, 2 = RMP 400")
    p.add_argument(
        "--turn-counts-per-radps",
        type=float,
        default=codec.DEFAULT_TURN_COUNTS_PER_RADPS,
        help="turn command calibration (signed)",
    )
    p.add_argument("--track-width-m", type=float, default=BaseParams.track_width_m)
    p.add_argument("--max-accel-mps2", type=float, default=BaseParams.max_accel_mps2)
    p.add_argument(
        "--initial-counts",
        type=int,
        default=0,
        help="power-up value of every odometry integrator (the field's 'huge initial odometry')",
    )
    p.add_argument("--reset-ignored", type=lambda s: int(s, 0), default=0, help="reset-integrator bits the CU ignores")
    p.add_argument("--console", action="store_true", help="read control commands from stdin")
    return p


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT/SIGTERM (or ``quit`` / end of input with ``--console``)."""
    params = BaseParams(
        turn_counts_per_radps=args.turn_counts_per_radps,
        track_width_m=args.track_width_m,
        max_accel_mps2=args.max_accel_mps2,
        initial_counts=(args.initial_counts,) * 4,
        reset_ignored=args.reset_ignored,
    )
    try:
        service = SimulatorService(bases=args.bases, host=args.host, port=args.port, params=params)
    except LinkError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    with service:
        print(
            json.dumps({"listening": service.url(), "host": service.host, "port": service.port}),
            flush=True,
        )
        if args.console:
            threading.Thread(target=_console, args=(service, stop), name="rmp-sim-console", daemon=True).start()
        stop.wait()
    return 0


def _console(service: SimulatorService, stop: threading.Event) -> None:
    for line in sys.stdin:
        text = line.strip()
        if not text:
            continue
        if text == "quit":
            break
        if text == "help":
            reply: dict[str, Any] = {"help": CONSOLE_HELP}
        else:
            try:
                reply = {"ok": True, **service.control(text)}
            except (ConfigError, LinkError, ValueError, IndexError) as exc:
                reply = {"ok": False, "error": str(exc)}
        print(json.dumps(reply), flush=True)
    stop.set()


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
