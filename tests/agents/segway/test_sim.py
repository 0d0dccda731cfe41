"""The RMP simulator core, on explicit time: ramp, limits, scales, turn mapping, modes, faults."""

from __future__ import annotations

import math

import pytest

from sarmesh.agents.segway import codec
from sarmesh.agents.segway.codec import ConfigCommand, MotionCommand, OperationalMode
from sarmesh.agents.segway.sim import BaseParams, PowerbaseSim


def drive(sim: PowerbaseSim, cmd: MotionCommand, until_s: float, every_s: float = 0.05) -> None:
    t = sim.now_s
    while t < until_s - 1e-9:
        sim.on_frame(0x413, cmd.encode(), t)
        t = min(until_s, t + every_s)
        sim.advance(t)


def decode_all(frames: list[tuple[int, bytes]]) -> list[codec.Message]:
    return [codec.decode_frame(i, d) for i, d in frames]


def test_hold_then_ramp_to_zero() -> None:
    sim = PowerbaseSim()
    drive(sim, MotionCommand(332, 0), until_s=1.0)
    assert sim.v_mps == pytest.approx(1.0)
    sim.advance(1.0 + 0.35)  # last frame at 0.95 s: still held
    assert sim.v_mps == pytest.approx(1.0)
    sim.advance(1.0 + 0.6)  # hold over at 1.35 s, ramping at the accel limit
    assert 0.0 < sim.v_mps < 1.0
    sim.advance(3.0)
    assert sim.v_mps == 0.0


def test_acceleration_limit_and_velocity_scale() -> None:
    sim = PowerbaseSim(BaseParams(max_accel_mps2=1.0))
    drive(sim, MotionCommand(332, 0), until_s=0.2)
    assert sim.v_mps == pytest.approx(0.2, abs=1e-6)
    sim.on_frame(0x413, MotionCommand(0, 0, ConfigCommand.MAX_VELOCITY_SCALE, 8).encode(), sim.now_s)
    drive(sim, MotionCommand(332, 0), until_s=3.0)
    assert sim.v_mps == pytest.approx(0.5)
    assert sim.state()["velocity_scale"] == 8


def test_turn_mapping_is_a_calibration_parameter() -> None:
    sim = PowerbaseSim(BaseParams(turn_counts_per_radps=500.0))
    drive(sim, MotionCommand(0, 250), until_s=2.0)
    assert sim.w_radps == pytest.approx(0.5)
    wheels = decode_all(sim.status_cycle())[2]
    assert isinstance(wheels, codec.WheelStatus)
    assert wheels.yaw_rate_counts < 0  # the RMP reports clockwise-positive
    assert wheels.yaw_rate_enu_radps == pytest.approx(0.5, abs=0.01)
    assert wheels.right_mps > 0 > wheels.left_mps


def test_cycle_rate_and_frame_set() -> None:
    sim = PowerbaseSim(BaseParams(status_words_every=5))
    frames: list[tuple[int, bytes]] = []
    for k in range(1, 101):
        frames += sim.poll(k * 0.01)
    ids = [i for i, _ in frames]
    assert ids.count(0x400) == 100 and ids.count(0x407) == 100
    assert ids.count(0x680) == 20
    assert ids.count(0x688) == 1
    asm = codec.StatusCycleAssembler()
    cycles = [asm.feed(m) for m in decode_all(frames) if m.arbitration_id in codec.STATUS_CYCLE_IDS]  # type: ignore[arg-type]
    assert sum(c is not None for c in cycles) == 100


def test_odometry_counters_follow_motion() -> None:
    sim = PowerbaseSim()
    drive(sim, MotionCommand(332, 0), until_s=2.0)
    body = decode_all(sim.status_cycle())[4]
    assert isinstance(body, codec.BodyDisplacement)
    assert body.fore_aft_m == pytest.approx(sim.x_m, abs=1e-4)


def test_reset_integrators_respects_ignored_bits() -> None:
    big = 10**8
    sim = PowerbaseSim(BaseParams(initial_counts=(big, big, big, big), reset_ignored=0x08))
    sim.on_frame(0x413, MotionCommand(0, 0, ConfigCommand.RESET_INTEGRATORS, 0x0F).encode(), 0.0)
    disp, body = decode_all(sim.status_cycle())[3:5]
    assert isinstance(disp, codec.WheelDisplacement) and isinstance(body, codec.BodyDisplacement)
    assert (disp.left_counts, disp.right_counts, body.yaw_counts) == (0, 0, 0)
    assert body.fore_aft_counts == big  # the CU ignored this bit, as in the field


def test_estop_stops_and_reports() -> None:
    sim = PowerbaseSim()
    drive(sim, MotionCommand(332, 0), until_s=1.0)
    sim.set_estop(True)
    drive(sim, MotionCommand(332, 0), until_s=2.0)
    assert sim.v_mps == 0.0
    words = sim.status_words()
    assert "estop_switch_open_a" in words.faults and not words.motors_enabled
    power = decode_all(sim.status_cycle())[6]
    assert isinstance(power, codec.PowerStatus) and power.mode is OperationalMode.DISABLED
    sim.set_estop(False)
    drive(sim, MotionCommand(332, 0), until_s=3.0)
    assert sim.v_mps > 0.5


def test_mode_changes_and_power_down() -> None:
    sim = PowerbaseSim()
    sim.on_frame(0x413, MotionCommand(0, 0, ConfigCommand.OPERATIONAL_MODE, 2).encode(), 0.0)
    assert sim.mode is OperationalMode.BALANCE
    assert sim.status_words().word1 & codec.StatusWord1.BALANCE_MODE
    sim.on_frame(0x413, MotionCommand(0, 0, ConfigCommand.BALANCE_LOCKOUT, 1).encode(), 0.0)
    sim.on_frame(0x413, MotionCommand(0, 0, ConfigCommand.OPERATIONAL_MODE, 1).encode(), 0.0)
    sim.on_frame(0x413, MotionCommand(0, 0, ConfigCommand.OPERATIONAL_MODE, 2).encode(), 0.0)
    assert sim.state()["mode"] == "tractor"  # balance locked out
    sim.on_frame(0x413, MotionCommand(0, 0, ConfigCommand.GAIN_SCHEDULE, 2).encode(), 0.0)
    power = decode_all(sim.status_cycle())[6]
    assert isinstance(power, codec.PowerStatus) and power.gain_schedule is codec.GainSchedule.HEAVY
    sim.on_frame(0x412, bytes(8), 0.1)
    assert sim.poll(0.5) == []
    sim.power_on()
    assert sim.poll(0.6)


def test_faults_slip_and_battery() -> None:
    sim = PowerbaseSim()
    sim.set_slip(True)
    drive(sim, MotionCommand(332, 0), until_s=1.5)
    wheels = decode_all(sim.status_cycle())[2]
    assert isinstance(wheels, codec.WheelStatus)
    assert wheels.left_mps > wheels.right_mps * 1.2
    assert "wheel_slip" in sim.status_words().warnings
    full = sim.battery_v
    drive(sim, MotionCommand(332, 0), until_s=5.0)
    assert sim.battery_v < full
    sim.set_battery(64.0)
    assert "low_battery_hazard" in sim.status_words().warnings
    sim.set_battery(59.0)
    assert {"empty_battery_hazard", "battery_empty_a"} <= set(sim.status_words().faults)
    drive(sim, MotionCommand(332, 0), until_s=7.0)
    assert sim.v_mps == 0.0


def test_malformed_commands_never_move_the_base() -> None:
    sim = PowerbaseSim()
    for payload in (bytes(3), bytes.fromhex("0500000000000000"), bytes.fromhex("014C000000630000")):
        sim.on_frame(0x413, payload, 0.0)
    sim.advance(1.0)
    assert sim.counters.malformed == 3
    assert sim.v_mps == 0.0 and math.hypot(sim.x_m, sim.y_m) == 0.0
