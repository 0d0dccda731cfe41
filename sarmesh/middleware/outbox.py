"""The robot's durable detection outbox: every detection is kept on disk until the NCC acknowledges it.

The NCC may be unreachable for minutes. Detections are written to SQLite (WAL) before they are first
sent, re-sent with capped exponential backoff while unacknowledged, and deleted only when a
``DetectionAck`` on ``ncc/acks/<robot_id>`` names them. A restarted agent resumes sending what is left.
"""

from __future__ import annotations

import logging
import sqlite3
import threading
import time
from pathlib import Path

from sarmesh.errors import StoreError
from sarmesh.lifetime import Closing
from sarmesh.middleware import keys
from sarmesh.middleware.session import Session
from sarmesh.schemas.codec import decode, encode
from sarmesh.schemas.detections import Detection3D, DetectionAck

log = logging.getLogger("sarmesh.outbox")


class DetectionOutbox(Closing):
    """Durable, acknowledged delivery of one robot's detections."""

    def __init__(
        self,
        session: Session,
        robot_id: str,
        path: str | Path,
        *,
        resend_initial_s: float = 1.0,
        resend_max_s: float = 10.0,
        batch: int = 200,
    ) -> None:
        self.robot_id = keys.validate_id(robot_id, "robot id")
        self._session = session
        self._lock = threading.Lock()
        self._acks = threading.Condition(self._lock)
        try:
            self._db = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.execute(
                "CREATE TABLE IF NOT EXISTS outbox (detection_id TEXT PRIMARY KEY, kind TEXT NOT NULL,"
                " payload BLOB NOT NULL, created_ms INTEGER NOT NULL, sent_count INTEGER NOT NULL DEFAULT 0)"
            )
        except sqlite3.Error as exc:
            raise StoreError(f"cannot open detection outbox {path}: {exc}") from exc
        self._initial, self._max, self._batch = resend_initial_s, resend_max_s, batch
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.acked = 0
        self._ack_sub = session.subscribe(keys.detection_acks(session.mission, robot_id), DetectionAck, self._on_ack)
        self._thread = threading.Thread(target=self._run, name=f"outbox-{robot_id}", daemon=True)
        self._thread.start()

    def put(self, detection: Detection3D) -> None:
        """Store a detection durably (idempotent on ``detection_id``), then send it soon."""
        if detection.robot_id != self.robot_id:
            raise ValueError(f"detection from {detection.robot_id!r} in the outbox of {self.robot_id!r}")
        payload = encode(detection)
        with self._lock:
            try:
                self._db.execute(
                    "INSERT OR IGNORE INTO outbox (detection_id, kind, payload, created_ms) VALUES (?, ?, ?, ?)",
                    (detection.detection_id, detection.kind, payload, detection.stamp_ms),
                )
            except sqlite3.Error as exc:
                raise StoreError(f"cannot store detection {detection.detection_id}: {exc}") from exc
        self._wake.set()

    def pending(self) -> int:
        """Detections not yet acknowledged."""
        with self._lock:
            row = self._db.execute("SELECT COUNT(*) FROM outbox").fetchone()
        return int(row[0])

    def wait_pending(self, count: int, timeout_s: float) -> bool:
        """Block until at most ``count`` detections are unacknowledged; False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._acks:
            while self._db.execute("SELECT COUNT(*) FROM outbox").fetchone()[0] > count:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._acks.wait(left)
            return True

    def _on_ack(self, ack: DetectionAck, key: str) -> None:
        # Zenoh thread: one short indexed DELETE on a local WAL database.
        with self._lock:
            cur = self._db.executemany("DELETE FROM outbox WHERE detection_id = ?", [(i,) for i in ack.detection_ids])
            self.acked += max(cur.rowcount, 0)
            self._acks.notify_all()

    def _run(self) -> None:
        delay = self._initial
        while not self._stop.is_set():
            with self._lock:
                rows = self._db.execute(
                    "SELECT detection_id, kind, payload, sent_count FROM outbox ORDER BY created_ms LIMIT ?",
                    (self._batch,),
                ).fetchall()
            fresh = False
            for det_id, kind, payload, sent in rows:
                try:
                    self._session.zenoh.put(keys.detections(self._session.mission, self.robot_id, kind), payload)
                except Exception as exc:
                    log.warning("outbox send of %s failed: %s", det_id, exc)
                    break
                fresh = fresh or sent == 0
            if rows:
                with self._lock:
                    self._db.executemany(
                        "UPDATE outbox SET sent_count = sent_count + 1 WHERE detection_id = ?", [(r[0],) for r in rows]
                    )
            # New detections reset the backoff; unacknowledged old ones back off up to the cap.
            delay = self._initial if fresh else min(delay * 2, self._max)
            self._wake.wait(delay if rows else self._max)
            self._wake.clear()

    def read_all(self) -> list[Detection3D]:
        """Every pending detection (for inspection and tests)."""
        with self._lock:
            rows = self._db.execute("SELECT payload FROM outbox ORDER BY created_ms").fetchall()
        return [decode(Detection3D, r[0], "outbox") for r in rows]

    def close(self) -> None:
        """Stop sending and close the database; what is pending stays on disk. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5.0)
        self._ack_sub.close()
        with self._lock:
            self._db.close()


def ack(session: Session, robot_id: str, detection_ids: list[str]) -> None:
    """NCC side: acknowledge stored detections to their robot."""
    for i in range(0, len(detection_ids), 5000):
        session.put(
            keys.detection_acks(session.mission, robot_id),
            DetectionAck(
                robot_id=robot_id,
                detection_ids=tuple(detection_ids[i : i + 5000]),
                stamp_ms=time.time_ns() // 1_000_000,
            ),
        )
