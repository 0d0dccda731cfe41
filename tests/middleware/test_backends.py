"""Backends by URL: lazy, with separate errors for unknown and failed-to-load."""

from __future__ import annotations

import pytest

from sarmesh.agents.kinematic import KinematicAgent
from sarmesh.errors import BackendLoadError, ConfigError, UnknownBackendError
from sarmesh.middleware import backends


def test_parse_url() -> None:
    u = backends.parse_url("serial:///dev/ttyAMA0?baud=57600")
    assert (u.scheme, u.path, u.query) == ("serial", "/dev/ttyAMA0", {"baud": "57600"})
    u = backends.parse_url("socketcand://127.0.0.1:29536/can0")
    assert (u.host, u.port, u.path) == ("127.0.0.1", 29536, "/can0")
    with pytest.raises(ConfigError, match="no scheme"):
        backends.parse_url("/dev/ttyUSB0")
    with pytest.raises(ConfigError, match="bad port"):
        backends.parse_url("udp://host:notaport")


def test_resolve_builtin_agent() -> None:
    assert backends.resolve("agent", "kinematic") is KinematicAgent


def test_unknown_and_broken_backends_are_different_errors() -> None:
    with pytest.raises(UnknownBackendError, match="'warp'"):
        backends.load("agent", "warp://x")
    backends.register("testfamily", "broken", "sarmesh.no_such_module:Thing")
    with pytest.raises(BackendLoadError, match="failed to load"):
        backends.load("testfamily", "broken://")
    with pytest.raises(ConfigError, match="module:Class"):
        backends.register("testfamily", "bad", "no-colon")
