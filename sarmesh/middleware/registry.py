"""Capability registry: robots announce themselves; the NCC and tools see the live fleet.

Agent side, :class:`Announcer`: a liveliness token on ``robots/<id>/alive`` and a queryable on
``robots/<id>/descriptor``. Observer side, :class:`Registry`: a liveliness subscriber (with history, so
robots already present are seen), descriptor fetches on a named worker thread, join/leave events, and
lookups by capability. The NCC dispatches by capability, never by robot type.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import zenoh

from sarmesh.errors import KeyGrammarError, MiddlewareError, QueryTimeoutError
from sarmesh.lifetime import Closing
from sarmesh.middleware import keys
from sarmesh.middleware.session import Session, undeclare_quietly
from sarmesh.middleware.stats import DROPS
from sarmesh.schemas.codec import encode
from sarmesh.schemas.robot import RobotDescriptor, Telemetry

log = logging.getLogger("sarmesh.registry")


class Announcer(Closing):
    """Makes one robot visible: liveliness token plus descriptor queryable. Close to leave at once."""

    def __init__(self, session: Session, descriptor: RobotDescriptor) -> None:
        self._session = session
        self._lock = threading.Lock()
        self._descriptor = descriptor
        self._payload = encode(descriptor)
        mission = session.mission
        self._key = keys.descriptor(mission, descriptor.robot_id)
        # Queryable before token: whoever sees the token can fetch the descriptor at once.
        self._queryable = session.zenoh.declare_queryable(self._key, self._on_query)
        self._token = session.zenoh.liveliness().declare_token(keys.alive(mission, descriptor.robot_id))
        self._closed = False

    @property
    def descriptor(self) -> RobotDescriptor:
        """The descriptor currently served."""
        return self._descriptor

    def update(self, descriptor: RobotDescriptor) -> None:
        """Serve a new descriptor (same robot id) from now on."""
        if descriptor.robot_id != self._descriptor.robot_id:
            raise MiddlewareError("an Announcer serves one robot id; open another for a different robot")
        with self._lock:
            self._descriptor, self._payload = descriptor, encode(descriptor)

    def _on_query(self, query: zenoh.Query) -> None:
        # Reply with pre-encoded bytes: nothing here can block.
        with self._lock:
            payload = self._payload
        try:
            query.reply(self._key, payload)
        except Exception as exc:
            DROPS.drop(self._key, "reply", str(exc))

    def close(self) -> None:
        """Withdraw the token (observers see the robot leave at once) and the queryable. Idempotent."""
        if self._closed:
            return
        self._closed = True
        undeclare_quietly(self._token)
        undeclare_quietly(self._queryable)


class FleetEventKind(StrEnum):
    """What happened to a robot in the registry."""

    JOINED = "joined"
    UPDATED = "updated"
    LEFT = "left"


@dataclass(frozen=True)
class FleetEvent:
    """A join (descriptor fetched), an update (new boot or descriptor), or a leave (token gone)."""

    kind: FleetEventKind
    robot_id: str
    descriptor: RobotDescriptor | None
    monotonic_s: float


@dataclass
class RobotEntry:
    """What the registry knows of one live robot."""

    descriptor: RobotDescriptor
    joined_monotonic_s: float
    telemetry: Telemetry | None = None
    telemetry_monotonic_s: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)


FleetListener = Callable[[FleetEvent], None]


class Registry(Closing):
    """The live fleet of one mission, as seen from this node.

    Listeners run on the registry's worker thread, never on a Zenoh thread, so they may block briefly.
    """

    def __init__(
        self,
        session: Session,
        *,
        track_telemetry: bool = True,
        fetch_timeout_s: float = 1.0,
        max_fetch_attempts: int = 6,
    ) -> None:
        self._session = session
        self._mission = session.mission
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._robots: dict[str, RobotEntry] = {}
        self._alive: set[str] = set()
        self._listeners: list[FleetListener] = []
        self._work: queue.Queue[tuple[str, str, int] | None] = queue.Queue()
        self._fetch_timeout_s = fetch_timeout_s
        self._max_attempts = max_fetch_attempts
        self._closed = False
        self._worker = threading.Thread(target=self._run, name="sarmesh-registry", daemon=True)
        self._worker.start()
        self._live_sub = session.zenoh.liveliness().declare_subscriber(
            keys.alive_all(self._mission), self._on_liveliness, history=True
        )
        self._tel_sub = (
            session.subscribe(keys.telemetry_all(self._mission), Telemetry, self._on_telemetry)
            if track_telemetry
            else None
        )

    # --- Zenoh callbacks: parse, enqueue, return -------------------------------------------------
    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            robot_id = keys.parse(key).robot_id
        except KeyGrammarError as exc:
            DROPS.drop("registry/alive", "key", str(exc))
            return
        if robot_id is None:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self._work.put(("alive", robot_id, 0))
        else:
            self._work.put(("gone", robot_id, 0))

    def _on_telemetry(self, msg: Telemetry, key: str) -> None:
        with self._lock:
            entry = self._robots.get(msg.robot_id)
            if entry is not None and (entry.telemetry is None or msg.stamp_ms >= entry.telemetry.stamp_ms):
                entry.telemetry = msg
                entry.telemetry_monotonic_s = time.monotonic()
                self._changed.notify_all()

    # --- worker thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            item = self._work.get()
            if item is None:
                return
            what, robot_id, attempt = item
            try:
                if what == "alive":
                    with self._lock:
                        self._alive.add(robot_id)
                    self._fetch(robot_id, attempt)
                elif what == "retry":
                    self._fetch(robot_id, attempt)
                else:
                    self._leave(robot_id)
            except Exception:
                log.exception("registry worker failed on %s %s", what, robot_id)

    def _fetch(self, robot_id: str, attempt: int) -> None:
        with self._lock:
            if robot_id not in self._alive or self._closed:
                return
        try:
            replies = self._session.query(
                keys.descriptor(self._mission, robot_id), None, RobotDescriptor, self._fetch_timeout_s
            )
        except (QueryTimeoutError, MiddlewareError) as exc:
            if attempt + 1 < self._max_attempts:
                # Capped backoff on a thread of our own; the token may have outrun the queryable's route.
                delay = min(0.005 * 4**attempt, 1.0)
                threading.Timer(delay, self._work.put, args=(("retry", robot_id, attempt + 1),)).start()
            else:
                DROPS.drop("registry/descriptor", "unreachable", f"{robot_id}: {exc}")
            return
        desc = next((d for d in replies if d.robot_id == robot_id), None)
        if desc is None:
            DROPS.drop("registry/descriptor", "foreign", f"descriptor for {robot_id} names another robot")
            return
        with self._lock:
            if robot_id not in self._alive:
                return
            old = self._robots.get(robot_id)
            if old is not None and old.descriptor == desc:
                return
            self._robots[robot_id] = RobotEntry(
                descriptor=desc,
                joined_monotonic_s=time.monotonic() if old is None else old.joined_monotonic_s,
                telemetry=None if old is None else old.telemetry,
            )
            self._changed.notify_all()
        kind = FleetEventKind.JOINED if old is None else FleetEventKind.UPDATED
        self._emit(FleetEvent(kind, robot_id, desc, time.monotonic()))

    def _leave(self, robot_id: str) -> None:
        with self._lock:
            self._alive.discard(robot_id)
            entry = self._robots.pop(robot_id, None)
            self._changed.notify_all()
        if entry is not None:
            self._emit(FleetEvent(FleetEventKind.LEFT, robot_id, entry.descriptor, time.monotonic()))

    def _emit(self, event: FleetEvent) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for listener in listeners:
            try:
                listener(event)
            except Exception:
                log.exception("fleet listener raised on %s", event)

    # --- public API ------------------------------------------------------------------------------
    def on_event(self, listener: FleetListener, *, replay: bool = True) -> None:
        """Call ``listener`` for every join/update/leave; with ``replay``, first for every robot present."""
        with self._lock:
            self._listeners.append(listener)
            present = [(rid, e.descriptor) for rid, e in self._robots.items()]
        if replay:
            now = time.monotonic()
            for rid, desc in present:
                listener(FleetEvent(FleetEventKind.JOINED, rid, desc, now))

    def robots(self) -> dict[str, RobotEntry]:
        """A snapshot of every live robot with a known descriptor."""
        with self._lock:
            return dict(self._robots)

    def get(self, robot_id: str) -> RobotEntry | None:
        """One robot's entry, or None when it is not (or no longer) live."""
        with self._lock:
            return self._robots.get(robot_id)

    def providers(self, capability: str) -> list[RobotDescriptor]:
        """Descriptors of live robots that advertise ``capability``, sorted by robot id."""
        with self._lock:
            found = [e.descriptor for e in self._robots.values() if e.descriptor.has(capability)]
        return sorted(found, key=lambda d: d.robot_id)

    def wait_for(self, predicate: Callable[[dict[str, RobotEntry]], bool], timeout_s: float) -> bool:
        """Block until ``predicate(robots)`` holds or the timeout passes; return whether it held.

        Re-evaluated on every join, leave and telemetry sample.
        """
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not predicate(dict(self._robots)):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(left)
            return True

    def close(self) -> None:
        """Stop the worker and undeclare the subscribers. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        undeclare_quietly(self._live_sub)
        if self._tel_sub is not None:
            self._tel_sub.close()
        self._work.put(None)
        self._worker.join(timeout=2.0)
