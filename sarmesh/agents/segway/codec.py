"""Segway RMP 200/400 CAN protocol: pure functions and frozen values over frame payloads.

Every payload is four 16-bit big-endian slots (DLC 8). 32-bit counters are sent low word first.
Values keep the integer counts the wire carries, so encode/decode round trips are exact; properties
convert to SI units (m, m/s, rad, rad/s, V, Nm). The RMP reports yaw clockwise-positive; every
``*_enu_*`` property is negated to the mission frame's counter-clockwise-positive convention.
Facts: ``shared/notes/segway-rmp.md``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag
from typing import ClassVar, TypeAlias

from sarmesh.errors import CommandRejectedError, ProtocolError

# Arbitration ids (standard 11-bit).
ID_STATUS_FIRST = 0x400
ID_FIRMWARE = 0x400
ID_ATTITUDE = 0x401
ID_WHEELS = 0x402
ID_WHEEL_DISPLACEMENT = 0x403
ID_BODY_DISPLACEMENT = 0x404
ID_TORQUE = 0x405
ID_POWER = 0x406
ID_COMMAND_ECHO = 0x407
ID_STATUS_LAST = 0x407
ID_SHUTDOWN = 0x412
ID_COMMAND = 0x413
ID_STATUS_WORDS = 0x680
ID_HEARTBEAT = 0x688

STATUS_CYCLE_IDS = tuple(range(ID_STATUS_FIRST, ID_STATUS_LAST + 1))
KNOWN_IDS = frozenset((*STATUS_CYCLE_IDS, ID_SHUTDOWN, ID_COMMAND, ID_STATUS_WORDS, ID_HEARTBEAT))

# Scaling (counts per unit), RMP 200/400.
VELOCITY_COUNTS_PER_MPS = 332
VELOCITY_LIMIT_COUNTS = 1176
TURN_LIMIT_COUNTS = 1024
ANGLE_COUNTS_PER_DEG = 7.8
DISPLACEMENT_COUNTS_PER_M = 33215
YAW_COUNTS_PER_REV = 112644
TORQUE_COUNTS_PER_NM = 1094
SCALE_FULL = 16  # max velocity / acceleration / turn scale: 16 = 1.0
CURRENT_LIMIT_FULL = 256

MAX_SPEED_MPS = VELOCITY_LIMIT_COUNTS / VELOCITY_COUNTS_PER_MPS
# The drivers disagree on turn scaling; this default matches the yaw-rate report scale (7.8 counts per
# deg/s). It is a calibration parameter everywhere it is used.
DEFAULT_TURN_COUNTS_PER_RADPS = ANGLE_COUNTS_PER_DEG * 180.0 / math.pi

_SLOTS_S = struct.Struct(">hhhh")
_SLOTS_U = struct.Struct(">HHHH")
_FRAME_LEN = 8


class MalformedFrameError(ProtocolError, ValueError):
    """A CAN frame has the wrong length, an out-of-range field, or an id this codec does not know."""


class UnknownFrameError(MalformedFrameError):
    """A frame's arbitration id is not part of the RMP 200/400 protocol."""


class CommandOutOfRangeError(CommandRejectedError, ValueError):
    """A command or configuration value is outside what the RMP accepts; nothing was encoded."""


class ConfigCommand(IntEnum):
    """Configuration command ids carried in slot 2 of 0x413."""

    NONE = 0
    MAX_VELOCITY_SCALE = 10
    MAX_ACCELERATION_SCALE = 11
    MAX_TURN_SCALE = 12
    GAIN_SCHEDULE = 13
    CURRENT_LIMIT_SCALE = 14
    BALANCE_LOCKOUT = 15
    OPERATIONAL_MODE = 16
    RESET_INTEGRATORS = 50


class GainSchedule(IntEnum):
    LIGHT = 0
    TALL = 1
    HEAVY = 2


class RequestedMode(IntEnum):
    """Parameter of :attr:`ConfigCommand.OPERATIONAL_MODE`."""

    TRACTOR = 1
    BALANCE = 2
    POWER_DOWN = 3


class OperationalMode(IntEnum):
    """Mode reported in 0x406 slot 0 (and the hardware mode of 0x680)."""

    DISABLED = 0
    TRACTOR = 1
    BALANCE = 2


class ResetIntegrators(IntFlag):
    RIGHT_WHEEL = 0x01
    LEFT_WHEEL = 0x02
    YAW = 0x04
    FORE_AFT = 0x08
    ALL = 0x0F


class StatusWord1(IntFlag):
    SAFETY_SHUTDOWN_1 = 0x0001
    SAFETY_SHUTDOWN_2 = 0x0004
    DISABLE_RESPONSE = 0x0008
    SPEED_LIMIT_4MPH = 0x0010
    SPEED_LIMIT_0MPH = 0x0020
    SYSTEM_INTEGRITY_FAULT = 0x0040
    MOTORS_ENABLED = 0x0080
    BALANCE_MODE = 0x0100
    YAW_TRANSIENT = 0x0200
    EMPTY_BATTERY_HAZARD = 0x0400
    WHEEL_SLIP = 0x1000
    MOTOR_FEEDBACK_FAULT = 0x2000
    LOW_BATTERY_HAZARD = 0x4000


class StatusWord2(IntFlag):
    """One side (A) of status word 2; side B is the same bits shifted left by 8."""

    PITCH_LIMIT = 0x01
    ESTOP_SWITCH_OPEN = 0x02
    POSITION_ERROR_LIMIT = 0x04
    MAX_VELOCITY_EXCEEDED = 0x08
    BATTERY_EMPTY = 0x10
    BATTERY_TEMPERATURE = 0x20
    ROLL_LIMIT = 0x40
    LOW_BUS_VOLTAGE = 0x80


_WORD1_FAULTS = (
    StatusWord1.SAFETY_SHUTDOWN_1
    | StatusWord1.SAFETY_SHUTDOWN_2
    | StatusWord1.DISABLE_RESPONSE
    | StatusWord1.SYSTEM_INTEGRITY_FAULT
    | StatusWord1.EMPTY_BATTERY_HAZARD
    | StatusWord1.MOTOR_FEEDBACK_FAULT
)
_WORD1_WARNINGS = (
    StatusWord1.SPEED_LIMIT_4MPH
    | StatusWord1.SPEED_LIMIT_0MPH
    | StatusWord1.YAW_TRANSIENT
    | StatusWord1.WHEEL_SLIP
    | StatusWord1.LOW_BATTERY_HAZARD
)
_WORD2_WARNINGS = StatusWord2.MAX_VELOCITY_EXCEEDED


def _flag_names(value: int, flags: type[IntFlag], mask: int, suffix: str = "") -> tuple[str, ...]:
    return tuple(f"{f.name.lower()}{suffix}" for f in flags if f.name and f.value & mask and value & f.value == f.value)


def _check_len(arbitration_id: int, data: bytes) -> None:
    if len(data) != _FRAME_LEN:
        raise MalformedFrameError(f"frame 0x{arbitration_id:03X} has DLC {len(data)}, expected 8: {data.hex()}")


def _int32_low_first(low: int, high: int) -> int:
    value = (high << 16) | low
    return value - (1 << 32) if value & 0x8000_0000 else value


def _split_int32(value: int, what: str) -> tuple[int, int]:
    if not -(1 << 31) <= value < (1 << 31):
        raise CommandOutOfRangeError(f"{what} {value} does not fit a signed 32-bit counter")
    raw = value & 0xFFFF_FFFF
    return raw & 0xFFFF, raw >> 16


def _check_int16(value: int, what: str) -> None:
    if not -0x8000 <= value <= 0x7FFF:
        raise CommandOutOfRangeError(f"{what} {value} does not fit a signed 16-bit slot")


def _check_uint16(value: int, what: str) -> None:
    if not 0 <= value <= 0xFFFF:
        raise CommandOutOfRangeError(f"{what} {value} does not fit an unsigned 16-bit slot")


# --------------------------------------------------------------------------------------------------
# Commands (UI → CU)

_CONFIG_RANGES: dict[ConfigCommand, tuple[int, int]] = {
    ConfigCommand.NONE: (0, 0),
    ConfigCommand.MAX_VELOCITY_SCALE: (0, SCALE_FULL),
    ConfigCommand.MAX_ACCELERATION_SCALE: (0, SCALE_FULL),
    ConfigCommand.MAX_TURN_SCALE: (0, SCALE_FULL),
    ConfigCommand.GAIN_SCHEDULE: (GainSchedule.LIGHT, GainSchedule.HEAVY),
    ConfigCommand.CURRENT_LIMIT_SCALE: (0, CURRENT_LIMIT_FULL),
    ConfigCommand.BALANCE_LOCKOUT: (0, 1),
    ConfigCommand.OPERATIONAL_MODE: (RequestedMode.TRACTOR, RequestedMode.POWER_DOWN),
    ConfigCommand.RESET_INTEGRATORS: (1, int(ResetIntegrators.ALL)),
}


@dataclass(frozen=True)
class MotionCommand:
    """Frame 0x413: velocity and turn counts, plus the configuration command riding with them."""

    arbitration_id: ClassVar[int] = ID_COMMAND

    velocity_counts: int
    turn_counts: int
    config_id: ConfigCommand = ConfigCommand.NONE
    config_param: int = 0

    def __post_init__(self) -> None:
        if not -VELOCITY_LIMIT_COUNTS <= self.velocity_counts <= VELOCITY_LIMIT_COUNTS:
            raise CommandOutOfRangeError(
                f"velocity {self.velocity_counts} counts outside ±{VELOCITY_LIMIT_COUNTS} (±{MAX_SPEED_MPS:.2f} m/s)"
            )
        if not -TURN_LIMIT_COUNTS <= self.turn_counts <= TURN_LIMIT_COUNTS:
            raise CommandOutOfRangeError(f"turn {self.turn_counts} counts outside ±{TURN_LIMIT_COUNTS}")
        try:
            config = ConfigCommand(self.config_id)
        except ValueError as exc:
            raise CommandOutOfRangeError(f"unknown configuration command id {self.config_id}") from exc
        object.__setattr__(self, "config_id", config)
        low, high = _CONFIG_RANGES[config]
        if not low <= self.config_param <= high:
            raise CommandOutOfRangeError(f"parameter {self.config_param} of {config.name} outside [{low}, {high}]")

    @property
    def velocity_mps(self) -> float:
        return self.velocity_counts / VELOCITY_COUNTS_PER_MPS

    def encode(self) -> bytes:
        return _SLOTS_U.pack(
            self.velocity_counts & 0xFFFF, self.turn_counts & 0xFFFF, int(self.config_id), self.config_param
        )

    @classmethod
    def decode(cls, data: bytes) -> MotionCommand:
        _check_len(ID_COMMAND, data)
        velocity, turn, _, _ = _SLOTS_S.unpack(data)
        _, _, config_id, param = _SLOTS_U.unpack(data)
        try:
            return cls(velocity, turn, config_id, param)
        except CommandOutOfRangeError as exc:
            raise MalformedFrameError(f"frame 0x413 {data.hex()}: {exc}") from exc


@dataclass(frozen=True)
class Shutdown:
    """Frame 0x412: power the base down. The payload is ignored by the CU; we send zeros."""

    arbitration_id: ClassVar[int] = ID_SHUTDOWN

    def encode(self) -> bytes:
        return bytes(_FRAME_LEN)

    @classmethod
    def decode(cls, data: bytes) -> Shutdown:
        if len(data) > _FRAME_LEN:
            raise MalformedFrameError(f"frame 0x412 longer than 8 bytes: {data.hex()}")
        return cls()


def velocity_counts(linear_mps: float, *, clamp: bool = False) -> int:
    """Counts for a forward speed in m/s; out of ±3.54 m/s raises unless ``clamp``. NaN always raises."""
    if not math.isfinite(linear_mps):
        raise CommandOutOfRangeError(f"velocity {linear_mps!r} m/s is not a finite number")
    counts = round(linear_mps * VELOCITY_COUNTS_PER_MPS)
    if abs(counts) > VELOCITY_LIMIT_COUNTS:
        if not clamp:
            raise CommandOutOfRangeError(
                f"velocity {linear_mps} m/s outside ±{MAX_SPEED_MPS:.2f} m/s ({VELOCITY_LIMIT_COUNTS} counts)"
            )
        counts = max(-VELOCITY_LIMIT_COUNTS, min(VELOCITY_LIMIT_COUNTS, counts))
    return counts


def turn_counts(
    angular_radps: float, *, counts_per_radps: float = DEFAULT_TURN_COUNTS_PER_RADPS, clamp: bool = False
) -> int:
    """Turn counts for a CCW-positive yaw rate in rad/s through the turn calibration.

    ``counts_per_radps`` is signed: a negative calibration flips the sign for a base whose positive turn
    is clockwise. Out of ±1024 counts raises unless ``clamp``. NaN always raises.
    """
    if not math.isfinite(angular_radps):
        raise CommandOutOfRangeError(f"turn rate {angular_radps!r} rad/s is not a finite number")
    if not math.isfinite(counts_per_radps) or counts_per_radps == 0.0:
        raise CommandOutOfRangeError(f"turn calibration {counts_per_radps!r} counts per rad/s is unusable")
    counts = round(angular_radps * counts_per_radps)
    if abs(counts) > TURN_LIMIT_COUNTS:
        if not clamp:
            limit = TURN_LIMIT_COUNTS / abs(counts_per_radps)
            raise CommandOutOfRangeError(f"turn rate {angular_radps} rad/s outside ±{limit:.2f} rad/s")
        counts = max(-TURN_LIMIT_COUNTS, min(TURN_LIMIT_COUNTS, counts))
    return counts


def encode_motion(
    linear_mps: float, angular_radps: float, counts_per_radps: float = DEFAULT_TURN_COUNTS_PER_RADPS
) -> bytes:
    """0x413 payload for a speed (m/s) and a CCW yaw rate (rad/s); raises on anything out of range."""
    turn = turn_counts(angular_radps, counts_per_radps=counts_per_radps)
    return MotionCommand(velocity_counts(linear_mps), turn).encode()


def encode_config(command: ConfigCommand, param: int, velocity: int = 0, turn: int = 0) -> bytes:
    """0x413 payload carrying a configuration command with the current velocity and turn counts."""
    return MotionCommand(velocity, turn, command, param).encode()


def scale_param(fraction: float) -> int:
    """A 0..1 scale as the 0..16 parameter of commands 10, 11 and 12 (rounded down, like the drivers)."""
    if not math.isfinite(fraction) or not 0.0 <= fraction <= 1.0:
        raise CommandOutOfRangeError(f"scale {fraction!r} outside [0, 1]")
    return int(fraction * SCALE_FULL)


# --------------------------------------------------------------------------------------------------
# Status (CU → UI)


@dataclass(frozen=True)
class FirmwareStatus:
    """0x400: firmware build id; the rest of the frame is not documented and is kept raw."""

    arbitration_id: ClassVar[int] = ID_FIRMWARE

    build_id: int
    spare: tuple[int, int, int] = (0, 0, 0)

    def encode(self) -> bytes:
        for v in (self.build_id, *self.spare):
            _check_uint16(v, "0x400 slot")
        return _SLOTS_U.pack(self.build_id, *self.spare)

    @classmethod
    def decode(cls, data: bytes) -> FirmwareStatus:
        _check_len(ID_FIRMWARE, data)
        build, s1, s2, s3 = _SLOTS_U.unpack(data)
        return cls(build, (s1, s2, s3))


@dataclass(frozen=True)
class AttitudeStatus:
    """0x401: pitch, pitch rate, roll, roll rate in counts (7.8 per degree or degree/s)."""

    arbitration_id: ClassVar[int] = ID_ATTITUDE

    pitch_counts: int
    pitch_rate_counts: int
    roll_counts: int
    roll_rate_counts: int

    @property
    def pitch_rad(self) -> float:
        return math.radians(self.pitch_counts / ANGLE_COUNTS_PER_DEG)

    @property
    def pitch_rate_radps(self) -> float:
        return math.radians(self.pitch_rate_counts / ANGLE_COUNTS_PER_DEG)

    @property
    def roll_rad(self) -> float:
        return math.radians(self.roll_counts / ANGLE_COUNTS_PER_DEG)

    @property
    def roll_rate_radps(self) -> float:
        return math.radians(self.roll_rate_counts / ANGLE_COUNTS_PER_DEG)

    def encode(self) -> bytes:
        values = (self.pitch_counts, self.pitch_rate_counts, self.roll_counts, self.roll_rate_counts)
        for v in values:
            _check_int16(v, "0x401 slot")
        return _SLOTS_S.pack(*values)

    @classmethod
    def decode(cls, data: bytes) -> AttitudeStatus:
        _check_len(ID_ATTITUDE, data)
        return cls(*_SLOTS_S.unpack(data))


@dataclass(frozen=True)
class WheelStatus:
    """0x402: wheel velocities (332 counts per m/s), yaw rate (7.8 counts per deg/s, CW+), servo frames."""

    arbitration_id: ClassVar[int] = ID_WHEELS

    left_velocity_counts: int
    right_velocity_counts: int
    yaw_rate_counts: int
    servo_frames: int

    @property
    def left_mps(self) -> float:
        return self.left_velocity_counts / VELOCITY_COUNTS_PER_MPS

    @property
    def right_mps(self) -> float:
        return self.right_velocity_counts / VELOCITY_COUNTS_PER_MPS

    @property
    def yaw_rate_enu_radps(self) -> float:
        """Counter-clockwise-positive yaw rate (the RMP reports clockwise-positive)."""
        return -math.radians(self.yaw_rate_counts / ANGLE_COUNTS_PER_DEG)

    def encode(self) -> bytes:
        for v in (self.left_velocity_counts, self.right_velocity_counts, self.yaw_rate_counts):
            _check_int16(v, "0x402 slot")
        _check_uint16(self.servo_frames, "0x402 servo frames")
        return struct.pack(
            ">hhhH",
            self.left_velocity_counts,
            self.right_velocity_counts,
            self.yaw_rate_counts,
            self.servo_frames,
        )

    @classmethod
    def decode(cls, data: bytes) -> WheelStatus:
        _check_len(ID_WHEELS, data)
        return cls(*struct.unpack(">hhhH", data))


@dataclass(frozen=True)
class WheelDisplacement:
    """0x403: integrated left and right wheel displacement, int32 counts (33215 per m), low word first."""

    arbitration_id: ClassVar[int] = ID_WHEEL_DISPLACEMENT

    left_counts: int
    right_counts: int

    @property
    def left_m(self) -> float:
        return self.left_counts / DISPLACEMENT_COUNTS_PER_M

    @property
    def right_m(self) -> float:
        return self.right_counts / DISPLACEMENT_COUNTS_PER_M

    def encode(self) -> bytes:
        return _SLOTS_U.pack(*_split_int32(self.left_counts, "left"), *_split_int32(self.right_counts, "right"))

    @classmethod
    def decode(cls, data: bytes) -> WheelDisplacement:
        _check_len(ID_WHEEL_DISPLACEMENT, data)
        s0, s1, s2, s3 = _SLOTS_U.unpack(data)
        return cls(_int32_low_first(s0, s1), _int32_low_first(s2, s3))


@dataclass(frozen=True)
class BodyDisplacement:
    """0x404: fore/aft displacement (33215 counts per m) and yaw displacement (112644 counts per rev, CW+)."""

    arbitration_id: ClassVar[int] = ID_BODY_DISPLACEMENT

    fore_aft_counts: int
    yaw_counts: int

    @property
    def fore_aft_m(self) -> float:
        return self.fore_aft_counts / DISPLACEMENT_COUNTS_PER_M

    @property
    def yaw_enu_rad(self) -> float:
        """Counter-clockwise-positive integrated yaw, not wrapped."""
        return -self.yaw_counts * (2.0 * math.pi) / YAW_COUNTS_PER_REV

    def encode(self) -> bytes:
        return _SLOTS_U.pack(*_split_int32(self.fore_aft_counts, "fore/aft"), *_split_int32(self.yaw_counts, "yaw"))

    @classmethod
    def decode(cls, data: bytes) -> BodyDisplacement:
        _check_len(ID_BODY_DISPLACEMENT, data)
        s0, s1, s2, s3 = _SLOTS_U.unpack(data)
        return cls(_int32_low_first(s0, s1), _int32_low_first(s2, s3))


@dataclass(frozen=True)
class MotorTorque:
    """0x405: left and right motor torque (1094 counts per Nm)."""

    arbitration_id: ClassVar[int] = ID_TORQUE

    left_counts: int
    right_counts: int

    @property
    def left_nm(self) -> float:
        return self.left_counts / TORQUE_COUNTS_PER_NM

    @property
    def right_nm(self) -> float:
        return self.right_counts / TORQUE_COUNTS_PER_NM

    def encode(self) -> bytes:
        _check_int16(self.left_counts, "left torque")
        _check_int16(self.right_counts, "right torque")
        return _SLOTS_S.pack(self.left_counts, self.right_counts, 0, 0)

    @classmethod
    def decode(cls, data: bytes) -> MotorTorque:
        _check_len(ID_TORQUE, data)
        left, right, _, _ = _SLOTS_S.unpack(data)
        return cls(left, right)


@dataclass(frozen=True)
class PowerStatus:
    """0x406: operational mode, gain schedule, UI battery (1.4 V + 0.0125 V/count), base battery (V/4)."""

    arbitration_id: ClassVar[int] = ID_POWER

    mode: OperationalMode
    gain_schedule: GainSchedule
    ui_battery_counts: int
    base_battery_counts: int

    @property
    def ui_battery_v(self) -> float:
        return 1.4 + 0.0125 * self.ui_battery_counts

    @property
    def base_battery_v(self) -> float:
        return self.base_battery_counts / 4.0

    def encode(self) -> bytes:
        _check_uint16(self.ui_battery_counts, "UI battery")
        _check_uint16(self.base_battery_counts, "base battery")
        return _SLOTS_U.pack(int(self.mode), int(self.gain_schedule), self.ui_battery_counts, self.base_battery_counts)

    @classmethod
    def decode(cls, data: bytes) -> PowerStatus:
        _check_len(ID_POWER, data)
        mode, gain, ui, base = _SLOTS_U.unpack(data)
        try:
            return cls(OperationalMode(mode), GainSchedule(gain), ui, base)
        except ValueError as exc:
            raise MalformedFrameError(f"frame 0x406 {data.hex()}: {exc}") from exc


@dataclass(frozen=True)
class CommandEcho:
    """0x407: the velocity and turn counts the CU last received."""

    arbitration_id: ClassVar[int] = ID_COMMAND_ECHO

    velocity_counts: int
    turn_counts: int

    def encode(self) -> bytes:
        _check_int16(self.velocity_counts, "echoed velocity")
        _check_int16(self.turn_counts, "echoed turn")
        return _SLOTS_S.pack(self.velocity_counts, self.turn_counts, 0, 0)

    @classmethod
    def decode(cls, data: bytes) -> CommandEcho:
        _check_len(ID_COMMAND_ECHO, data)
        velocity, turn, _, _ = _SLOTS_S.unpack(data)
        return cls(velocity, turn)


@dataclass(frozen=True)
class StatusWords:
    """0x680: hardware mode (``byte1 & 0x03``), status word 1, status word 2 (side A low byte, B high)."""

    arbitration_id: ClassVar[int] = ID_STATUS_WORDS

    mode_slot: int
    word1: int
    word2: int
    spare: int = 0

    @property
    def hardware_mode(self) -> int:
        return self.mode_slot & 0x03

    @property
    def motors_enabled(self) -> bool:
        return bool(self.word1 & StatusWord1.MOTORS_ENABLED)

    @property
    def estop_open(self) -> bool:
        return bool(self.word2 & (StatusWord2.ESTOP_SWITCH_OPEN | StatusWord2.ESTOP_SWITCH_OPEN << 8))

    @property
    def faults(self) -> tuple[str, ...]:
        """Names of the set bits that stop the base, side suffix ``_a`` / ``_b`` for word 2."""
        fault2 = ~int(_WORD2_WARNINGS) & 0xFF
        return (
            _flag_names(self.word1, StatusWord1, int(_WORD1_FAULTS))
            + _flag_names(self.word2 & 0xFF, StatusWord2, fault2, "_a")
            + _flag_names(self.word2 >> 8, StatusWord2, fault2, "_b")
        )

    @property
    def warnings(self) -> tuple[str, ...]:
        """Names of the set bits that limit or warn but leave the base running."""
        return (
            _flag_names(self.word1, StatusWord1, int(_WORD1_WARNINGS))
            + _flag_names(self.word2 & 0xFF, StatusWord2, int(_WORD2_WARNINGS), "_a")
            + _flag_names(self.word2 >> 8, StatusWord2, int(_WORD2_WARNINGS), "_b")
        )

    def encode(self) -> bytes:
        for v in (self.mode_slot, self.word1, self.word2, self.spare):
            _check_uint16(v, "0x680 slot")
        return _SLOTS_U.pack(self.mode_slot, self.word1, self.word2, self.spare)

    @classmethod
    def decode(cls, data: bytes) -> StatusWords:
        _check_len(ID_STATUS_WORDS, data)
        return cls(*_SLOTS_U.unpack(data))


@dataclass(frozen=True)
class Heartbeat:
    """0x688: the UI heartbeat; its payload is not documented and is kept raw (0..8 bytes)."""

    arbitration_id: ClassVar[int] = ID_HEARTBEAT

    payload: bytes = b""

    def encode(self) -> bytes:
        if len(self.payload) > _FRAME_LEN:
            raise CommandOutOfRangeError(f"heartbeat payload longer than 8 bytes: {self.payload.hex()}")
        return self.payload

    @classmethod
    def decode(cls, data: bytes) -> Heartbeat:
        if len(data) > _FRAME_LEN:
            raise MalformedFrameError(f"frame 0x688 longer than 8 bytes: {data.hex()}")
        return cls(bytes(data))


StatusMessage: TypeAlias = (
    FirmwareStatus
    | AttitudeStatus
    | WheelStatus
    | WheelDisplacement
    | BodyDisplacement
    | MotorTorque
    | PowerStatus
    | CommandEcho
    | StatusWords
    | Heartbeat
)
Message: TypeAlias = StatusMessage | MotionCommand | Shutdown

_DECODERS: dict[int, Callable[[bytes], Message]] = {
    ID_FIRMWARE: FirmwareStatus.decode,
    ID_ATTITUDE: AttitudeStatus.decode,
    ID_WHEELS: WheelStatus.decode,
    ID_WHEEL_DISPLACEMENT: WheelDisplacement.decode,
    ID_BODY_DISPLACEMENT: BodyDisplacement.decode,
    ID_TORQUE: MotorTorque.decode,
    ID_POWER: PowerStatus.decode,
    ID_COMMAND_ECHO: CommandEcho.decode,
    ID_STATUS_WORDS: StatusWords.decode,
    ID_HEARTBEAT: Heartbeat.decode,
    ID_COMMAND: MotionCommand.decode,
    ID_SHUTDOWN: Shutdown.decode,
}


def decode_frame(arbitration_id: int, data: bytes) -> Message:
    """Decode one frame by id; raises :class:`UnknownFrameError` or :class:`MalformedFrameError`."""
    decoder = _DECODERS.get(arbitration_id)
    if decoder is None:
        raise UnknownFrameError(f"unknown RMP frame id 0x{arbitration_id:03X} ({bytes(data).hex()})")
    return decoder(bytes(data))


def encode_frame(message: Message) -> tuple[int, bytes]:
    """``(arbitration_id, payload)`` for any protocol value."""
    return message.arbitration_id, message.encode()


# --------------------------------------------------------------------------------------------------
# Status cycle assembly


@dataclass(frozen=True)
class StatusCycle:
    """One complete 0x400–0x407 cycle from one powerbase."""

    firmware: FirmwareStatus
    attitude: AttitudeStatus
    wheels: WheelStatus
    wheel_displacement: WheelDisplacement
    body_displacement: BodyDisplacement
    torque: MotorTorque
    power: PowerStatus
    echo: CommandEcho


@dataclass
class StatusCycleAssembler:
    """Collects status frames into :class:`StatusCycle` values (pure state; one per powerbase).

    A cycle starts at 0x400 and completes at 0x407 when 0x401–0x406 were all seen since; a cycle that
    loses a frame is dropped (counted in ``incomplete``) rather than mixed with the next one.
    """

    incomplete: int = 0
    _parts: dict[int, StatusMessage] = field(default_factory=dict)

    def feed(self, message: StatusMessage) -> StatusCycle | None:
        aid = message.arbitration_id
        if aid == ID_FIRMWARE:
            if self._parts:
                self.incomplete += 1
            self._parts = {aid: message}
            return None
        if aid not in STATUS_CYCLE_IDS or not self._parts:
            return None
        self._parts[aid] = message
        if aid != ID_STATUS_LAST:
            return None
        parts, self._parts = self._parts, {}
        if len(parts) != len(STATUS_CYCLE_IDS):
            self.incomplete += 1
            return None
        return StatusCycle(
            firmware=parts[ID_FIRMWARE],  # type: ignore[arg-type]
            attitude=parts[ID_ATTITUDE],  # type: ignore[arg-type]
            wheels=parts[ID_WHEELS],  # type: ignore[arg-type]
            wheel_displacement=parts[ID_WHEEL_DISPLACEMENT],  # type: ignore[arg-type]
            body_displacement=parts[ID_BODY_DISPLACEMENT],  # type: ignore[arg-type]
            torque=parts[ID_TORQUE],  # type: ignore[arg-type]
            power=parts[ID_POWER],  # type: ignore[arg-type]
            echo=parts[ID_COMMAND_ECHO],  # type: ignore[arg-type]
        )
