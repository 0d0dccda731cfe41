"""A Zenoh session with an explicit lifetime and sarmesh's typed publish/subscribe/query helpers."""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable
from typing import Any, TypeVar

import zenoh

from sarmesh.errors import DecodeError, MiddlewareError, QueryTimeoutError, SessionError
from sarmesh.lifetime import Closing
from sarmesh.middleware import keys
from sarmesh.middleware.config import ZenohConfig, zenoh_json
from sarmesh.middleware.stats import DROPS, DropStats
from sarmesh.schemas.base import Message
from sarmesh.schemas.codec import decode, encode

log = logging.getLogger("sarmesh.session")
M = TypeVar("M", bound=Message)

#: Callback invoked with a decoded message and the concrete key it arrived on.
Handler = Callable[[Any, str], None]


def build_zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    """Translate our config into a ``zenoh.Config``; refused keys become :class:`SessionError`."""
    zc = zenoh.Config()
    for key, value in zenoh_json(cfg).items():
        try:
            zc.insert_json5(key, json.dumps(value))
        except Exception as exc:  # zenoh raises ZError for unknown/invalid keys
            raise SessionError(f"zenoh refused config {key}={value!r}: {exc}") from exc
    return zc


class Subscription:
    """A decoding subscriber: garbage is counted and logged, never raised into Zenoh's thread."""

    def __init__(
        self,
        session: Session,
        key_expr: str,
        tp: Any,
        handler: Handler,
        check: Callable[[Any, str], str | None] | None = None,
        drops: DropStats = DROPS,
    ) -> None:
        self._tp = tp
        self._handler = handler
        self._check = check
        self._drops = drops
        self.key_expr = key_expr
        self.received = 0
        self._sub: zenoh.Subscriber[None] | None = session.zenoh.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Runs on a Zenoh thread: decode (microseconds), validate, hand over; never block, never raise.
        key = str(sample.key_expr)
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            msg = decode(self._tp, sample.payload.to_bytes(), key)
            problem = self._check(msg, key) if self._check else None
        except DecodeError as exc:
            self._drops.drop(self.key_expr, "decode", str(exc))
            return
        except Exception as exc:  # a check that fails on odd input must not kill the subscriber
            self._drops.drop(self.key_expr, "check", f"{type(exc).__name__}: {exc}")
            return
        if problem:
            self._drops.drop(self.key_expr, "foreign", f"{key}: {problem}")
            return
        self.received += 1
        try:
            self._handler(msg, key)
        except Exception:
            log.exception("handler for %s raised; message dropped", key)
            self._drops.drop(self.key_expr, "handler", key)

    def close(self) -> None:
        """Undeclare; safe to call twice."""
        sub, self._sub = self._sub, None
        undeclare_quietly(sub)


def undeclare_quietly(thing: Any) -> None:
    """Undeclare a Zenoh entity, tolerating a session that is already closed."""
    if thing is None:
        return
    try:
        thing.undeclare()
    except Exception:
        log.debug("undeclare of %r after session close", thing)


def robot_matches_key(msg: Any, key: str) -> str | None:
    """A check for per-robot keys: the payload's ``robot_id`` must be the one in the key."""
    parsed = keys.parse(key)
    rid = getattr(msg, "robot_id", None)
    if parsed.robot_id is not None and rid != parsed.robot_id:
        return f"payload robot_id {rid!r} differs from key robot {parsed.robot_id!r}"
    return None


class Session(Closing):
    """Owns one ``zenoh.Session``. Use as a context manager; ``close()`` may be called twice."""

    def __init__(self, cfg: ZenohConfig, mission: str) -> None:
        self.cfg = cfg
        self.mission = keys.validate_id(mission, "mission id")
        self._lock = threading.Lock()
        self._closed = False
        self._owned: list[Any] = []
        try:
            self._z = zenoh.open(build_zenoh_config(cfg))
        except SessionError:
            raise
        except Exception as exc:
            raise SessionError(f"cannot open zenoh session ({cfg.mode}, listen {list(cfg.listen)}): {exc}") from exc

    @property
    def zenoh(self) -> zenoh.Session:
        """The raw session, for declarations the helpers do not cover."""
        if self._closed:
            raise SessionError("session is closed")
        return self._z

    @property
    def zid(self) -> str:
        """This node's Zenoh id."""
        return str(self.zenoh.info.zid())

    def own(self, thing: Any) -> Any:
        """Close ``thing`` (anything with close() or undeclare()) when the session closes."""
        with self._lock:
            self._owned.append(thing)
        return thing

    def publisher(
        self, key_expr: str, *, express: bool = False, priority: Any = None, drop_when_congested: bool = True
    ) -> Any:
        """Declare a publisher owned by this session."""
        kwargs: dict[str, Any] = {
            "congestion_control": zenoh.CongestionControl.DROP
            if drop_when_congested
            else zenoh.CongestionControl.BLOCK,
            "express": express,
        }
        if priority is not None:
            kwargs["priority"] = priority
        pub = self.zenoh.declare_publisher(key_expr, **kwargs)
        return self.own(pub)

    def put(self, key_expr: str, message: Message, **kwargs: Any) -> None:
        """Encode and put one message."""
        self.zenoh.put(key_expr, encode(message), **kwargs)

    def subscribe(
        self,
        key_expr: str,
        tp: Any,
        handler: Handler,
        *,
        check: Callable[[Any, str], str | None] | None = robot_matches_key,
        drops: DropStats = DROPS,
    ) -> Subscription:
        """Subscribe with decoding and validation; ``handler(msg, key)`` runs on a Zenoh thread (don't block)."""
        return self.own(Subscription(self, key_expr, tp, handler, check, drops))  # type: ignore[no-any-return]

    def query(self, selector: str, payload: Message | None, reply_type: Any, timeout_s: float) -> list[Any]:
        """Send a query and decode every OK reply; raise :class:`QueryTimeoutError` when none came."""
        body = encode(payload) if payload is not None else None
        replies: list[Any] = []
        errors: list[str] = []
        try:
            for reply in self.zenoh.get(selector, payload=body, timeout=timeout_s):
                if reply.ok is not None:
                    key = str(reply.ok.key_expr)
                    try:
                        replies.append(decode(reply_type, reply.ok.payload.to_bytes(), key))
                    except DecodeError as exc:
                        DROPS.drop(selector, "reply-decode", str(exc))
                        errors.append(str(exc))
                elif reply.err is not None:
                    errors.append(reply.err.payload.to_string())
        except Exception as exc:
            raise MiddlewareError(f"query {selector} failed: {exc}") from exc
        if not replies:
            detail = f": {'; '.join(errors)}" if errors else ""
            raise QueryTimeoutError(f"no valid reply to {selector} within {timeout_s:.2f} s{detail}")
        return replies

    def close(self) -> None:
        """Undeclare everything owned, then close the session. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            owned, self._owned = self._owned, []
        for thing in reversed(owned):
            try:
                closer = getattr(thing, "close", None) or thing.undeclare
                closer()
            except Exception:
                log.debug("closing %r failed during session close", thing, exc_info=True)
        try:
            self._z.close()
        except Exception:
            log.debug("zenoh close failed", exc_info=True)


def open_session(cfg: ZenohConfig, mission: str) -> Session:
    """Open a session; raise :class:`SessionError` when Zenoh refuses the config or cannot listen."""
    return Session(cfg, mission)
