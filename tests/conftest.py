"""Shared fixtures: loopback Zenoh sessions on free ports, multicast off, closed by the fixture."""

from __future__ import annotations

import uuid
from collections.abc import Callable, Iterator
from typing import Literal

import pytest
from hypothesis import settings

from sarmesh.middleware.config import ZenohConfig
from sarmesh.middleware.session import Session, open_session
from sarmesh.procs import ProcessGroup, endpoint, free_port

# The same examples on every run, so CI is repeatable; widen locally with --hypothesis-seed=random.
settings.register_profile("sarmesh", derandomize=True, database=None)
settings.load_profile("sarmesh")


def loopback(
    listen_port: int, connect: tuple[int, ...] = (), mode: Literal["router", "peer", "client"] = "router"
) -> ZenohConfig:
    """A router on one loopback port, connecting to others; never multicast."""
    return ZenohConfig(
        mode=mode,
        listen=(endpoint(listen_port),) if mode != "client" else (),
        connect=tuple(endpoint(p) for p in connect),
        multicast=False,
        lease_ms=2000,
    )


@pytest.fixture
def mission() -> str:
    """A mission id unique to the test, so stray traffic from another test never matches."""
    return f"t{uuid.uuid4().hex[:10]}"


@pytest.fixture
def session_pair(mission: str) -> Iterator[tuple[Session, Session]]:
    """Two routers joined over loopback: (observer, robot)."""
    pa, pb = free_port(), free_port()
    a = open_session(loopback(pa), mission)
    b = open_session(loopback(pb, (pa,)), mission)
    try:
        yield a, b
    finally:
        b.close()
        a.close()


@pytest.fixture
def procs() -> Iterator[ProcessGroup]:
    """Child processes stopped (SIGTERM, then SIGKILL) when the test ends."""
    with ProcessGroup() as group:
        yield group


@pytest.fixture
def session_factory(mission: str) -> Iterator[Callable[..., Session]]:
    """Open extra sessions for a test; all are closed at the end."""
    opened: list[Session] = []

    def make(
        listen_port: int | None = None,
        connect: tuple[int, ...] = (),
        mode: Literal["router", "peer", "client"] = "router",
    ) -> Session:
        s = open_session(loopback(listen_port or free_port(), connect, mode), mission)
        opened.append(s)
        return s

    try:
        yield make
    finally:
        for s in reversed(opened):
            s.close()


def wait_routed(observer: Session, declarer: Session, timeout_s: float = 10.0) -> None:
    """Block until ``observer`` sees a token that ``declarer`` declares now.

    Declarations travel in order over a link, so everything ``declarer`` declared before this call is
    routed to ``observer`` once the token arrives. Event-based: no polling.
    """
    import threading

    import zenoh

    seen = threading.Event()
    key = f"sarmesh-test/route/{uuid.uuid4().hex}"
    sub = observer.zenoh.liveliness().declare_subscriber(
        key, lambda s: seen.set() if s.kind == zenoh.SampleKind.PUT else None, history=True
    )
    token = declarer.zenoh.liveliness().declare_token(key)
    try:
        if not seen.wait(timeout_s):
            raise TimeoutError(f"no route from {declarer.zid} to {observer.zid} within {timeout_s} s")
    finally:
        token.undeclare()
        sub.undeclare()
