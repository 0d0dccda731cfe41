"""``virtual://``: python-can's in-process bus, with the simulator core bridged onto it by this test."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator

import can
import pytest

from sarmesh.agents.segway.link import LinkConfig, SegwayLink
from sarmesh.agents.segway.sim import PowerbaseSim


@pytest.fixture
def virtual_rmp() -> Iterator[tuple[str, PowerbaseSim]]:
    channel = f"rmp-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=channel)
    sim = PowerbaseSim(now_s=time.monotonic())
    stop = threading.Event()

    def bridge() -> None:
        while not stop.is_set():
            msg = bus.recv(timeout=0.002)
            now = time.monotonic()
            if msg is not None:
                sim.on_frame(msg.arbitration_id, bytes(msg.data), now)
            for aid, data in sim.poll(now):
                bus.send(can.Message(arbitration_id=aid, data=data, is_extended_id=False))

    thread = threading.Thread(target=bridge, name="virtual-rmp", daemon=True)
    thread.start()
    try:
        yield channel, sim
    finally:
        stop.set()
        thread.join(timeout=5.0)
        bus.shutdown()


def test_virtual_bus_drive(virtual_rmp: tuple[str, PowerbaseSim]) -> None:
    channel, sim = virtual_rmp
    with SegwayLink(f"virtual://{channel}", LinkConfig(command_timeout_s=30.0)) as link:
        link.command(0.6, 0.0)
        link.wait_until(lambda s: s.odometry is not None and s.odometry.fore_aft_m > 0.3, 10.0, what="driving")
        link.stop()
        state = link.wait_until(lambda s: s.odometry is not None and s.odometry.linear_mps == 0.0, 10.0, what="stopped")
        assert state.odometry is not None
        assert state.odometry.fore_aft_m == pytest.approx(sim.x_m, abs=0.05)
