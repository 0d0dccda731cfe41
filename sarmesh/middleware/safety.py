"""E-stop broadcast/listen and teleop with a deadman: the messages that stop or directly move a robot."""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable

import zenoh

from sarmesh.errors import SessionError
from sarmesh.middleware import keys
from sarmesh.middleware.session import Session, Subscription, undeclare_quietly
from sarmesh.middleware.stats import DROPS
from sarmesh.schemas.codec import encode
from sarmesh.schemas.safety import EStop, Teleop

log = logging.getLogger("sarmesh.safety")


def _now_ms() -> int:
    return time.time_ns() // 1_000_000


class EStopBroadcaster:
    """Sends e-stops express at real-time priority, and repeats an engaged one so late joiners stop too."""

    def __init__(self, session: Session, issuer: str, *, repeat_s: float = 1.0) -> None:
        self.issuer = keys.validate_id(issuer, "issuer id")
        self._pub = session.zenoh.declare_publisher(
            keys.estop(session.mission),
            express=True,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        # Seq starts at the wall clock so a restarted issuer is never mistaken for a replay.
        self._seq = itertools.count(_now_ms())
        self._lock = threading.Lock()
        self._engaged: dict[str | None, EStop] = {}
        self._stop = threading.Event()
        self._repeat_s = repeat_s
        self._thread = threading.Thread(target=self._repeat, name="sarmesh-estop-repeat", daemon=True)
        self._thread.start()

    def _send(self, engage: bool, robot_id: str | None, reason: str) -> EStop:
        msg = EStop(
            issuer=self.issuer,
            seq=next(self._seq),
            stamp_ms=_now_ms(),
            engage=engage,
            robot_id=robot_id,
            reason=reason,
        )
        self._pub.put(encode(msg))
        return msg

    def engage(self, robot_id: str | None = None, reason: str = "") -> EStop:
        """Stop one robot, or every robot when ``robot_id`` is None."""
        with self._lock:
            msg = self._send(True, robot_id, reason)
            self._engaged[robot_id] = msg
        return msg

    def release(self, robot_id: str | None = None, reason: str = "") -> EStop:
        """Release an e-stop this issuer engaged (robots stay stopped until given new work)."""
        with self._lock:
            self._engaged.pop(robot_id, None)
            return self._send(False, robot_id, reason)

    def _repeat(self) -> None:
        while not self._stop.wait(self._repeat_s):
            with self._lock:
                for robot_id, msg in list(self._engaged.items()):
                    try:
                        self._send(True, robot_id, msg.reason)
                    except Exception as exc:
                        log.warning("e-stop repeat failed: %s", exc)

    def close(self) -> None:
        """Stop repeating and undeclare. Engaged robots stay stopped. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        undeclare_quietly(self._pub)


class EStopListener:
    """Delivers e-stops meant for ``robot_id`` (or all robots) to ``on_estop`` on Zenoh's thread.

    ``on_estop`` must not block: it should latch a flag and command a stop. Replays (same issuer, seq not
    newer than the last seen) are dropped.
    """

    def __init__(self, session: Session, robot_id: str | None, on_estop: Callable[[EStop], None]) -> None:
        self.robot_id = robot_id
        self._on_estop = on_estop
        self._last_seq: dict[str, int] = {}
        self._lock = threading.Lock()
        self._sub = session.subscribe(keys.estop(session.mission), EStop, self._handle, check=None)

    def _handle(self, msg: EStop, key: str) -> None:
        if msg.robot_id is not None and self.robot_id is not None and msg.robot_id != self.robot_id:
            return
        with self._lock:
            last = self._last_seq.get(msg.issuer, -1)
            if msg.seq < last:
                DROPS.drop(key, "replay", f"e-stop seq {msg.seq} from {msg.issuer} after {last}")
                return
            self._last_seq[msg.issuer] = msg.seq
        self._on_estop(msg)

    def close(self) -> None:
        """Undeclare. Idempotent."""
        self._sub.close()


class TeleopPublisher:
    """Sends teleop commands to one robot; each one expires on the robot unless renewed."""

    def __init__(self, session: Session, robot_id: str, issuer: str) -> None:
        self.robot_id = keys.validate_id(robot_id, "robot id")
        self.issuer = keys.validate_id(issuer, "issuer id")
        self._pub: zenoh.Publisher | None = session.zenoh.declare_publisher(
            keys.teleop(session.mission, robot_id), express=True, priority=zenoh.Priority.INTERACTIVE_HIGH
        )
        self._seq = itertools.count(_now_ms())

    def send(self, linear_mps: float, angular_radps: float, climb_mps: float = 0.0, expires_ms: int = 500) -> Teleop:
        """Send one command (validated before it leaves)."""
        msg = Teleop(
            robot_id=self.robot_id,
            issuer=self.issuer,
            seq=next(self._seq),
            stamp_ms=_now_ms(),
            linear_mps=linear_mps,
            angular_radps=angular_radps,
            climb_mps=climb_mps,
            expires_ms=expires_ms,
        )
        if self._pub is None:
            raise SessionError("teleop publisher is closed")
        self._pub.put(encode(msg))
        return msg

    def close(self) -> None:
        """Undeclare. Idempotent."""
        pub, self._pub = self._pub, None
        undeclare_quietly(pub)


class Deadman:
    """Holds the latest valid teleop command and says when it has expired (robot side).

    Expiry is measured on this robot's monotonic clock from receipt, never from the sender's stamp, so
    clock skew cannot extend it.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cmd: Teleop | None = None
        self._expires_at = 0.0
        self._last_seq: dict[str, int] = {}

    def accept(self, msg: Teleop) -> bool:
        """Take a command unless it is older than one already seen from its issuer."""
        with self._lock:
            if msg.seq <= self._last_seq.get(msg.issuer, -1):
                return False
            self._last_seq[msg.issuer] = msg.seq
            self._cmd = msg
            self._expires_at = time.monotonic() + msg.expires_ms / 1000.0
            return True

    def current(self) -> Teleop | None:
        """The live command, or None once it has expired."""
        with self._lock:
            if self._cmd is None or time.monotonic() >= self._expires_at:
                return None
            return self._cmd

    def clear(self) -> None:
        """Forget the current command (e-stop)."""
        with self._lock:
            self._cmd = None


def subscribe_teleop(session: Session, robot_id: str, handler: Callable[[Teleop, str], None]) -> Subscription:
    """Decoded teleop for one robot; garbage and commands for other robots are dropped and counted."""
    return session.subscribe(keys.teleop(session.mission, robot_id), Teleop, handler)
