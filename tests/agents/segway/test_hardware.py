"""Against a real RMP: ``SARMESH_TEST_CAN=can0`` (or ``can0,can1`` for an RMP 400). Never moves it."""

from __future__ import annotations

import os

import pytest

from sarmesh.agents.segway.link import LinkConfig, SegwayLink

CHANNELS = os.environ.get("SARMESH_TEST_CAN", "")

pytestmark = [
    pytest.mark.hardware,
    pytest.mark.skipif(not CHANNELS, reason="set SARMESH_TEST_CAN=can0 (or can0,can1) to run against an RMP"),
]


def test_real_base_reports_and_echoes_zero() -> None:
    with SegwayLink(f"socketcan://{CHANNELS}", LinkConfig(ready_timeout_s=5.0)) as link:
        link.stop()
        state = link.wait_until(
            lambda s: all(b.cycle is not None and b.cycle.echo.velocity_counts == 0 for b in s.bases),
            3.0,
            what="zero command echoed by every base",
        )
        assert state.link_ok
        assert state.battery_v is not None and state.battery_v > 0.0
        assert state.stats.malformed_frames == 0
