"""Fixtures: the RMP simulator as a separate process on a free loopback port, with its console."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.agents.segway.simproc import SimProcess

__all__ = ["SimProcess"]


@pytest.fixture
def sim_process() -> Iterator[SimProcess]:
    sim = SimProcess("--initial-counts", "100000000", "--reset-ignored", "0x08")
    try:
        yield sim
    finally:
        sim.close()
