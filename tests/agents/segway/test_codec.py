"""Codec: hand-computed frames, the real log frames from the field notes, round trips, bad input."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sarmesh.agents.segway import codec
from sarmesh.agents.segway.codec import (
    CommandOutOfRangeError,
    ConfigCommand,
    MalformedFrameError,
    MotionCommand,
    OperationalMode,
    UnknownFrameError,
)
from sarmesh.errors import CommandRejectedError, ProtocolError

# --- real frames captured on an RMP in tractor mode, standing still (shared/notes/segway-rmp.md)


def test_real_0x406_frame() -> None:
    power = codec.decode_frame(0x406, bytes.fromhex("00 01 00 00 01 8D 01 30"))
    assert isinstance(power, codec.PowerStatus)
    assert power.mode is OperationalMode.TRACTOR
    assert power.gain_schedule is codec.GainSchedule.LIGHT
    assert power.ui_battery_counts == 0x018D
    assert power.ui_battery_v == pytest.approx(6.3625)
    assert power.base_battery_v == 76.0
    assert power.encode() == bytes.fromhex("00010000018D0130")


def test_real_0x680_frame() -> None:
    words = codec.decode_frame(0x680, bytes.fromhex("00 05 00 80 00 00 3E 57"))
    assert isinstance(words, codec.StatusWords)
    assert words.hardware_mode == 1
    assert words.motors_enabled
    assert words.faults == ()
    assert words.warnings == ()
    assert words.spare == 0x3E57
    assert words.encode() == bytes.fromhex("0005008000003E57")


def test_real_0x403_low_word_first_counter() -> None:
    disp = codec.decode_frame(0x403, bytes.fromhex("BF8FFFFF00000000"))
    assert isinstance(disp, codec.WheelDisplacement)
    assert disp.left_counts == -16497
    assert disp.left_m == pytest.approx(-0.4967, abs=1e-4)
    assert disp.right_counts == 0
    assert disp.encode() == bytes.fromhex("BF8FFFFF00000000")


# --- hand-computed frames


def test_command_frame_bytes() -> None:
    # 1 m/s = 332 = 0x014C; turn -100 = 0xFF9C; no config.
    assert MotionCommand(332, -100).encode() == bytes.fromhex("014CFF9C00000000")
    assert codec.encode_motion(1.0, 0.0) == bytes.fromhex("014C000000000000")
    # -0.5 m/s = -166 = 0xFF5A
    assert codec.encode_motion(-0.5, 0.0) == bytes.fromhex("FF5A000000000000")


@pytest.mark.parametrize(
    ("command", "param", "hex_tail"),
    [
        (ConfigCommand.MAX_VELOCITY_SCALE, 16, "000A0010"),
        (ConfigCommand.MAX_ACCELERATION_SCALE, 8, "000B0008"),
        (ConfigCommand.MAX_TURN_SCALE, 0, "000C0000"),
        (ConfigCommand.GAIN_SCHEDULE, 2, "000D0002"),
        (ConfigCommand.CURRENT_LIMIT_SCALE, 256, "000E0100"),
        (ConfigCommand.BALANCE_LOCKOUT, 1, "000F0001"),
        (ConfigCommand.OPERATIONAL_MODE, 3, "00100003"),
        (ConfigCommand.RESET_INTEGRATORS, 0x0F, "0032000F"),
    ],
)
def test_every_config_command(command: ConfigCommand, param: int, hex_tail: str) -> None:
    frame = codec.encode_config(command, param, velocity=332, turn=0)
    assert frame == bytes.fromhex("014C0000" + hex_tail)
    decoded = MotionCommand.decode(frame)
    assert (decoded.config_id, decoded.config_param, decoded.velocity_counts) == (command, param, 332)


@pytest.mark.parametrize(
    ("command", "param"),
    [
        (ConfigCommand.MAX_VELOCITY_SCALE, 17),
        (ConfigCommand.GAIN_SCHEDULE, 3),
        (ConfigCommand.CURRENT_LIMIT_SCALE, 257),
        (ConfigCommand.BALANCE_LOCKOUT, 2),
        (ConfigCommand.OPERATIONAL_MODE, 0),
        (ConfigCommand.OPERATIONAL_MODE, 4),
        (ConfigCommand.RESET_INTEGRATORS, 0),
        (ConfigCommand.RESET_INTEGRATORS, 0x10),
        (ConfigCommand.NONE, 1),
    ],
)
def test_config_parameter_out_of_range(command: ConfigCommand, param: int) -> None:
    with pytest.raises(CommandOutOfRangeError, match=command.name):
        codec.encode_config(command, param)


def test_unknown_config_id_rejected() -> None:
    with pytest.raises(CommandOutOfRangeError, match="unknown configuration command id 17"):
        MotionCommand(0, 0, 17, 0)  # type: ignore[arg-type]
    with pytest.raises(MalformedFrameError):
        MotionCommand.decode(bytes.fromhex("0000000000110000"))


def test_shutdown_frame() -> None:
    assert codec.encode_frame(codec.Shutdown()) == (0x412, bytes(8))
    assert isinstance(codec.decode_frame(0x412, bytes(8)), codec.Shutdown)


def test_status_frames_hand_computed() -> None:
    # pitch 1 deg = 7.8 → 8 counts; roll -2 deg → -16 = 0xFFF0
    att = codec.decode_frame(0x401, bytes.fromhex("00080000FFF00000"))
    assert isinstance(att, codec.AttitudeStatus)
    assert att.pitch_rad == pytest.approx(math.radians(8 / 7.8))
    assert att.roll_rad == pytest.approx(math.radians(-16 / 7.8))
    # left 332 (1 m/s), right -166, yaw rate 78 counts = 10 deg/s clockwise → -10 deg/s ENU, frame 7
    wheels = codec.decode_frame(0x402, bytes.fromhex("014CFF5A004E0007"))
    assert isinstance(wheels, codec.WheelStatus)
    assert (wheels.left_mps, wheels.right_mps) == (1.0, -0.5)
    assert wheels.yaw_rate_enu_radps == pytest.approx(-math.radians(10.0))
    assert wheels.servo_frames == 7
    # fore/aft 33215 counts = 1 m = 0x000081BF: low word 0x81BF first, then high word 0x0000
    body = codec.decode_frame(0x404, bytes.fromhex("81BF0000B7FC0001"))
    assert isinstance(body, codec.BodyDisplacement)
    assert body.fore_aft_counts == 33215
    assert body.fore_aft_m == 1.0
    # yaw 0x0001B7FC = 112636 counts ≈ 1 rev clockwise → about -2π ENU
    assert body.yaw_counts == 0x0001B7FC
    assert body.yaw_enu_rad == pytest.approx(-2 * math.pi * 112636 / 112644)
    torque = codec.decode_frame(0x405, bytes.fromhex("0446FBBA00000000"))
    assert isinstance(torque, codec.MotorTorque)
    assert (torque.left_nm, torque.right_nm) == (1.0, -1.0)
    echo = codec.decode_frame(0x407, bytes.fromhex("014CFC0000000000"))
    assert echo == codec.CommandEcho(332, -1024)
    fw = codec.decode_frame(0x400, bytes.fromhex("0D3A000000000000"))
    assert fw == codec.FirmwareStatus(0x0D3A)


def test_status_word_names() -> None:
    words = codec.StatusWords(0x0004, 0x1000 | 0x4000 | 0x0040 | 0x0080, 0x0202 | 0x0008)
    assert words.faults == ("system_integrity_fault", "estop_switch_open_a", "estop_switch_open_b")
    assert words.warnings == ("wheel_slip", "low_battery_hazard", "max_velocity_exceeded_a")
    assert words.estop_open
    assert codec.StatusWords(0, 0, 0x0200).estop_open


def test_yaw_sign_negated_for_enu() -> None:
    cw = codec.WheelStatus(0, 0, 78, 0)
    assert cw.yaw_rate_enu_radps < 0
    assert codec.BodyDisplacement(0, -1000).yaw_enu_rad > 0


# --- conversions and limits


def test_velocity_and_turn_limits() -> None:
    assert codec.velocity_counts(codec.MAX_SPEED_MPS) == 1176
    with pytest.raises(CommandOutOfRangeError, match="outside"):
        codec.velocity_counts(3.6)
    assert codec.velocity_counts(-9.0, clamp=True) == -1176
    for bad in (math.nan, math.inf):
        with pytest.raises(CommandOutOfRangeError, match="finite"):
            codec.velocity_counts(bad, clamp=True)
        with pytest.raises(CommandOutOfRangeError, match="finite"):
            codec.turn_counts(bad, clamp=True)
    assert codec.turn_counts(1.0, counts_per_radps=1024.0) == 1024
    assert codec.turn_counts(1.0, counts_per_radps=-100.0) == -100
    with pytest.raises(CommandOutOfRangeError):
        codec.turn_counts(1.1, counts_per_radps=1024.0)
    with pytest.raises(CommandOutOfRangeError, match="calibration"):
        codec.turn_counts(0.1, counts_per_radps=0.0)
    with pytest.raises(CommandOutOfRangeError):
        MotionCommand(1177, 0)
    with pytest.raises(CommandOutOfRangeError):
        MotionCommand(0, -1025)
    assert codec.scale_param(1.0) == 16
    assert codec.scale_param(0.5) == 8
    with pytest.raises(CommandOutOfRangeError):
        codec.scale_param(1.5)


def test_errors_are_in_the_tree() -> None:
    assert issubclass(MalformedFrameError, ProtocolError)
    assert issubclass(MalformedFrameError, ValueError)
    assert issubclass(UnknownFrameError, MalformedFrameError)
    assert issubclass(CommandOutOfRangeError, CommandRejectedError)


@pytest.mark.parametrize("aid", [0x400, 0x401, 0x402, 0x403, 0x404, 0x405, 0x406, 0x407, 0x680, 0x413])
@pytest.mark.parametrize("length", [0, 3, 7, 9])
def test_wrong_dlc_rejected(aid: int, length: int) -> None:
    with pytest.raises(MalformedFrameError, match=f"0x{aid:03X}"):
        codec.decode_frame(aid, bytes(length))


def test_unknown_id_and_bad_enums() -> None:
    with pytest.raises(UnknownFrameError, match="0x123"):
        codec.decode_frame(0x123, bytes(8))
    with pytest.raises(MalformedFrameError, match="0x406"):
        codec.decode_frame(0x406, bytes.fromhex("0007000000000000"))  # mode 7
    with pytest.raises(MalformedFrameError, match="0x406"):
        codec.decode_frame(0x406, bytes.fromhex("0001000900000000"))  # gain 9
    with pytest.raises(MalformedFrameError):
        codec.decode_frame(0x413, bytes.fromhex("0500000000000000"))  # velocity 1280 > 1176
    with pytest.raises(MalformedFrameError):
        codec.decode_frame(0x688, bytes(9))


# --- round trips

int16 = st.integers(-0x8000, 0x7FFF)
uint16 = st.integers(0, 0xFFFF)
int32 = st.integers(-(1 << 31), (1 << 31) - 1)

messages = st.one_of(
    st.builds(codec.FirmwareStatus, uint16, st.tuples(uint16, uint16, uint16)),
    st.builds(codec.AttitudeStatus, int16, int16, int16, int16),
    st.builds(codec.WheelStatus, int16, int16, int16, uint16),
    st.builds(codec.WheelDisplacement, int32, int32),
    st.builds(codec.BodyDisplacement, int32, int32),
    st.builds(codec.MotorTorque, int16, int16),
    st.builds(codec.PowerStatus, st.sampled_from(OperationalMode), st.sampled_from(codec.GainSchedule), uint16, uint16),
    st.builds(codec.CommandEcho, int16, int16),
    st.builds(codec.StatusWords, uint16, uint16, uint16, uint16),
    st.builds(codec.Heartbeat, st.binary(max_size=8)),
    st.builds(MotionCommand, st.integers(-1176, 1176), st.integers(-1024, 1024)),
    st.sampled_from(
        [MotionCommand(5, 6, c, hi) for c, (_, hi) in codec._CONFIG_RANGES.items() if c != ConfigCommand.NONE]
    ),
)


@settings(max_examples=150, deadline=None)
@given(messages)
def test_every_field_round_trips(message: codec.Message) -> None:
    aid, payload = codec.encode_frame(message)
    assert codec.decode_frame(aid, payload) == message


@settings(max_examples=100, deadline=None)
@given(st.integers(0x400, 0x413), st.binary(min_size=0, max_size=12))
def test_garbage_never_escapes_the_error_tree(aid: int, data: bytes) -> None:
    try:
        codec.decode_frame(aid, data)
    except MalformedFrameError:
        pass


def test_out_of_range_slot_values_refuse_to_encode() -> None:
    with pytest.raises(CommandOutOfRangeError):
        codec.WheelStatus(40000, 0, 0, 0).encode()
    with pytest.raises(CommandOutOfRangeError):
        codec.WheelDisplacement(1 << 31, 0).encode()


def test_status_cycle_assembler() -> None:
    asm = codec.StatusCycleAssembler()
    parts: list[codec.StatusMessage] = [
        codec.FirmwareStatus(1),
        codec.AttitudeStatus(0, 0, 0, 0),
        codec.WheelStatus(0, 0, 0, 1),
        codec.WheelDisplacement(10, 20),
        codec.BodyDisplacement(15, 0),
        codec.MotorTorque(0, 0),
        codec.PowerStatus(OperationalMode.TRACTOR, codec.GainSchedule.LIGHT, 397, 304),
        codec.CommandEcho(0, 0),
    ]
    assert asm.feed(parts[3]) is None  # mid-cycle start is ignored
    results = [asm.feed(p) for p in parts]
    assert results[:-1] == [None] * 7
    cycle = results[-1]
    assert cycle is not None and cycle.wheel_displacement.right_counts == 20
    # A cycle missing 0x404 is dropped and counted, not mixed into the next.
    for p in parts:
        if not isinstance(p, codec.BodyDisplacement):
            assert asm.feed(p) is None
    assert asm.incomplete == 1
    # A restart at 0x400 mid-cycle counts the abandoned one.
    asm.feed(parts[0])
    asm.feed(parts[1])
    asm.feed(parts[0])
    assert asm.incomplete == 2
