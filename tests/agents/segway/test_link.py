"""The python-can link against the RMP simulator in a separate process, over loopback socketcand."""

from __future__ import annotations

import math
import socket

import can
import pytest

from sarmesh.agents.segway import codec
from sarmesh.agents.segway.link import LinkConfig, LinkState, SegwayLink
from sarmesh.errors import CommandRejectedError, ConfigError, LinkError, LinkTimeoutError
from sarmesh.middleware import backends
from tests.agents.segway.simproc import SimProcess

pytestmark = pytest.mark.integration

LONG_HOLD = LinkConfig(command_timeout_s=30.0)


def echo(state: LinkState, channel: str) -> tuple[int, int] | None:
    for base in state.bases:
        if base.channel == channel and base.cycle is not None:
            return base.cycle.echo.velocity_counts, base.cycle.echo.turn_counts
    return None


def test_drive_rmp400_same_command_to_both_bases_averaged_odometry(sim_process: SimProcess) -> None:
    with SegwayLink(sim_process.url(), LONG_HOLD) as link:
        start = link.odometry()
        # Huge power-up integrators (and a reset the CU half-ignores) still start odometry at zero.
        assert abs(start.fore_aft_m) < 0.01 and abs(start.left_m) < 0.01 and start.bases_ready == 2
        link.command(0.5, 0.0)
        state = link.wait_until(
            lambda s: s.odometry is not None and s.odometry.fore_aft_m > 1.0, 15.0, what="1 m driven"
        )
        assert echo(state, "can0") == echo(state, "can1") == (166, 0)
        truth = sim_process.control("state")
        for ch in ("can0", "can1"):
            assert truth[ch]["echo_velocity_counts"] == 166
        assert state.odometry is not None
        assert state.odometry.fore_aft_m == pytest.approx(truth["can0"]["x_m"], abs=0.1)
        link.stop()
        link.wait_until(lambda s: s.odometry is not None and abs(s.odometry.linear_mps) < 1e-6, 10.0, what="stop")
        assert link.stats().odometry_discontinuities == 0
        assert link.stats().malformed_frames == 0


def test_turn_is_ccw_positive_in_odometry(sim_process: SimProcess) -> None:
    with SegwayLink(sim_process.url("can0"), LONG_HOLD) as link:
        link.command(0.0, 0.5)
        state = link.wait_until(lambda s: s.odometry is not None and s.odometry.yaw_rad > 0.3, 15.0, what="turn")
        assert state.odometry is not None and state.odometry.yaw_rate_radps > 0
        assert sim_process.control("state")["can0"]["w_radps"] > 0


def test_software_stop_after_client_silence(sim_process: SimProcess) -> None:
    with SegwayLink(sim_process.url(), LinkConfig(command_timeout_s=0.5)) as link:
        link.command(0.4, 0.0)
        link.wait_until(lambda s: echo(s, "can0") == (133, 0), 5.0, what="command echoed")
        state = link.wait_until(
            lambda s: s.stats.software_stops >= 1 and echo(s, "can0") == echo(s, "can1") == (0, 0),
            5.0,
            what="software stop",
        )
        assert state.command == (0.0, 0.0)
        # The link kept talking: the bases got zero commands, not silence.
        assert state.link_ok and state.stats.commands_sent > 4


def test_rmp_ramps_to_zero_without_commands(sim_process: SimProcess) -> None:
    bus = can.Bus(interface="socketcand", channel="can0", host=sim_process.host, port=sim_process.port)
    try:
        bus.send(can.Message(arbitration_id=0x413, data=codec.encode_motion(1.0, 0.0), is_extended_id=False))
        seen_moving = False
        for _ in range(5000):  # bounded: ~100 cycles/s, this is many seconds of frames
            msg = bus.recv(timeout=2.0)
            assert msg is not None, "simulator went silent"
            if msg.arbitration_id != 0x402:
                continue
            wheels = codec.decode_frame(0x402, bytes(msg.data))
            assert isinstance(wheels, codec.WheelStatus)
            if wheels.left_velocity_counts > 0:
                seen_moving = True
            elif seen_moving:
                break
        else:
            pytest.fail("base never ramped back to zero")
        assert seen_moving
        # Zero counts on the wire is "below 1/332 m/s": the simulator may still be finishing its ramp.
        # Let its own 100 Hz frames pace the wait until it reports a standstill.
        for _ in range(300):
            if sim_process.control("state")["can0"]["v_mps"] == 0.0:
                break
            assert bus.recv(timeout=2.0) is not None, "simulator went silent"
        else:
            pytest.fail(f"base still moving: {sim_process.control('state')['can0']}")
    finally:
        bus.shutdown()


def test_bus_off_recovery(sim_process: SimProcess) -> None:
    with SegwayLink(sim_process.url(), LONG_HOLD) as link:
        assert sim_process.control("busoff can0")["bus_off_clients"] == 1
        state = link.wait_until(
            lambda s: s.stats.bus_offs >= 1 and s.stats.reconnects >= 1 and s.link_ok, 10.0, what="recovery"
        )
        assert state.stats.error_frames >= 1
        link.command(0.3, 0.0)
        link.wait_until(lambda s: echo(s, "can0") == echo(s, "can1") == (100, 0), 5.0, what="commands after bus-off")


def test_malformed_frames_and_unknown_ids_are_counted(sim_process: SimProcess) -> None:
    with SegwayLink(sim_process.url("can0"), LONG_HOLD) as link:
        rogue = can.Bus(interface="socketcand", channel="can0", host=sim_process.host, port=sim_process.port)
        try:
            bad = [
                can.Message(arbitration_id=0x402, data=bytes(3), is_extended_id=False),
                can.Message(arbitration_id=0x406, data=bytes.fromhex("0007000000000000"), is_extended_id=False),
                can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False),
                can.Message(arbitration_id=0x1ABCDE, data=bytes(8), is_extended_id=True),
                can.Message(arbitration_id=0x413, data=bytes(8), is_extended_id=False),
            ]
            for msg in bad:
                rogue.send(msg)
            state = link.wait_until(
                lambda s: s.stats.malformed_frames >= 2 and s.stats.unknown_ids >= 2 and s.stats.foreign_commands >= 1,
                5.0,
                what="bad frames counted",
            )
            assert state.link_ok
            assert state.odometry is not None and abs(state.odometry.fore_aft_m) < 0.01
        finally:
            rogue.shutdown()


def test_limits_estop_and_close(sim_process: SimProcess) -> None:
    link = SegwayLink(sim_process.url("can0"), LinkConfig(max_linear_mps=1.0, command_timeout_s=30.0))
    with pytest.raises(codec.CommandOutOfRangeError, match="outside"):
        link.command(1.5, 0.0)
    with pytest.raises(codec.CommandOutOfRangeError, match="finite"):
        link.command(math.nan, 0.0)
    link.command(0.3, 0.0)
    link.wait_until(lambda s: echo(s, "can0") == (100, 0), 5.0, what="moving")
    link.estop()
    with pytest.raises(CommandRejectedError, match="e-stop"):
        link.command(0.3, 0.0)
    link.wait_until(lambda s: echo(s, "can0") == (0, 0), 5.0, what="e-stop zero")
    link.release_estop()
    link.command(0.1, 0.0)
    assert link.stats().rejected_commands == 3
    sim_process.control("estop on can0")
    state = link.wait_until(lambda s: "can0.estop_switch_open_a" in s.faults, 5.0, what="E-stop switch fault")
    assert state.bases[0].status_words is not None and not state.bases[0].status_words.motors_enabled
    link.close()
    link.close()
    with pytest.raises(LinkError, match="closed"):
        link.command(0.0, 0.0)
    # close() sent zero before leaving
    assert sim_process.control("state")["can0"]["echo_velocity_counts"] == 0


def test_simulator_restart_reconnects_with_backoff() -> None:
    sim = SimProcess()
    try:
        port = sim.port
        link = SegwayLink(sim.url("can0"), LinkConfig(backoff_max_s=0.4))
        try:
            sim.close()
            link.wait_until(lambda s: not s.link_ok, 5.0, what="link down")
            sim = SimProcess(port=port)
            state = link.wait_until(lambda s: s.link_ok, 15.0, what="link back")
            assert state.stats.reconnects >= 1
        finally:
            link.close()
    finally:
        sim.close()


def test_no_server_raises_timeout() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(LinkTimeoutError, match="ready"):
        SegwayLink(f"socketcand://127.0.0.1:{port}/can0", LinkConfig(ready_timeout_s=0.5))


def test_in_process_sim_url_and_backend_registry() -> None:
    import sarmesh.agents.segway  # noqa: F401  (registers the schemes)

    cls, _ = backends.load("segway", "sim://rmp200")
    assert cls is SegwayLink
    with cls("sim://rmp200") as link:
        assert link.channels == ("can0",)
        assert link.state().link_ok
    with pytest.raises(ConfigError, match="model"):
        SegwayLink("sim://rmp999")
    with pytest.raises(ConfigError, match="channel"):
        SegwayLink("socketcan://a,b,c")
    with pytest.raises(ConfigError, match="host:port"):
        SegwayLink("socketcand:///can0")
