"""The mission store: one SQLite database in WAL mode.

Durability contract: a call that returns has committed. Callers acknowledge to robots (DetectionAck)
only after ``add_detections`` returned, so a SIGKILL at any moment loses nothing acknowledged; an
unacknowledged detection is re-sent by the robot's outbox and deduplicated by ``detection_id``
(``INSERT OR IGNORE``). ``synchronous=FULL`` by default also survives power loss; ``NORMAL`` survives a
process kill (the WAL is in the OS page cache) and is faster.

Registry replay: detections and registry operations (merge, unmerge, detach, state changes) share one
monotonic ``ord`` sequence; :meth:`MissionStore.rebuild_registry` replays them in that order, which
reproduces the registry (entity and merge ids included) exactly.

Not thread-safe: own it from one thread (the NCC's store thread), or guard it with a lock.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from sarmesh.errors import StoreError
from sarmesh.lifetime import Closing
from sarmesh.ncc.grid_geometry import Cell
from sarmesh.ncc.victim_registry import DetectionRecord, MalformedDetectionError, VictimRegistry

SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS detections (
    detection_id TEXT PRIMARY KEY, ord INTEGER NOT NULL UNIQUE, robot_id TEXT NOT NULL, seq INTEGER NOT NULL,
    stamp_ms INTEGER NOT NULL, received_ms INTEGER NOT NULL, kind TEXT NOT NULL, label TEXT NOT NULL,
    confidence REAL NOT NULL, x_m REAL NOT NULL, y_m REAL NOT NULL, z_m REAL NOT NULL,
    covariance TEXT NOT NULL, sensor TEXT NOT NULL, frame TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS registry_ops (
    ord INTEGER PRIMARY KEY, stamp_ms INTEGER NOT NULL, op TEXT NOT NULL, args TEXT NOT NULL, actor TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS tasks (
    task_id TEXT PRIMARY KEY, robot_id TEXT NOT NULL, kind TEXT NOT NULL, state TEXT NOT NULL,
    created_ms INTEGER NOT NULL, updated_ms INTEGER NOT NULL, params TEXT NOT NULL, message TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS assignments (
    robot_id TEXT NOT NULL, version INTEGER NOT NULL, plan_id TEXT NOT NULL, stamp_ms INTEGER NOT NULL,
    cells TEXT NOT NULL, path TEXT NOT NULL, PRIMARY KEY (robot_id, version));
CREATE TABLE IF NOT EXISTS coverage (
    row INTEGER NOT NULL, col INTEGER NOT NULL, stamp_ms INTEGER NOT NULL, robot_id TEXT NOT NULL,
    sensor TEXT NOT NULL, PRIMARY KEY (row, col));
CREATE TABLE IF NOT EXISTS tracks (
    robot_id TEXT NOT NULL, stamp_ms INTEGER NOT NULL, x_m REAL NOT NULL, y_m REAL NOT NULL, z_m REAL NOT NULL,
    yaw_rad REAL NOT NULL, PRIMARY KEY (robot_id, stamp_ms));
CREATE TABLE IF NOT EXISTS operator_actions (
    id INTEGER PRIMARY KEY AUTOINCREMENT, stamp_ms INTEGER NOT NULL, operator TEXT NOT NULL,
    action TEXT NOT NULL, args TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY AUTOINCREMENT, stamp_ms INTEGER NOT NULL, level TEXT NOT NULL, source TEXT NOT NULL,
    message TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS panel_sessions (
    token_sha256 TEXT PRIMARY KEY, operator TEXT NOT NULL, csrf TEXT NOT NULL, expires_ms INTEGER NOT NULL);
"""

RegistryOp = Literal["merge", "unmerge", "detach", "set_state"]


def _now_ms() -> int:
    return int(time.time() * 1000)


@dataclass(frozen=True)
class StoredAssignment:
    """The latest stored assignment of one robot."""

    robot_id: str
    version: int
    plan_id: str
    stamp_ms: int
    cells: tuple[Cell, ...]
    path: tuple[Cell, ...]


class MissionStore(Closing):
    """SQLite mission database. Use as a context manager; ``close()`` is idempotent."""

    def __init__(self, path: str | Path, synchronous: Literal["FULL", "NORMAL"] = "FULL") -> None:
        self.path = Path(path)
        if synchronous not in ("FULL", "NORMAL"):
            raise StoreError(f"synchronous must be FULL or NORMAL, got {synchronous!r}")
        try:
            self._db: sqlite3.Connection | None = sqlite3.connect(
                str(self.path), isolation_level=None, check_same_thread=False
            )
            db = self._db
            mode = db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise StoreError(f"{self.path}: cannot switch to WAL mode (got {mode!r})")
            db.execute(f"PRAGMA synchronous={synchronous}")
            db.execute("PRAGMA foreign_keys=ON")
            db.execute("PRAGMA busy_timeout=5000")
            db.executescript(_SCHEMA)
            row = db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
            if row is None:
                db.execute("INSERT INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
            elif int(row[0]) != SCHEMA_VERSION:
                raise StoreError(f"{self.path}: schema version {row[0]}, this sarmesh writes {SCHEMA_VERSION}")
            top = db.execute(
                "SELECT MAX(m) FROM (SELECT MAX(ord) AS m FROM detections UNION ALL SELECT MAX(ord) FROM registry_ops)"
            ).fetchone()[0]
        except sqlite3.Error as exc:
            raise StoreError(f"cannot open mission store {self.path}: {exc}") from exc
        self._ord = int(top or 0)
        self._lock = threading.Lock()

    # -- lifetime ------------------------------------------------------------------------------------
    def close(self) -> None:
        """Close the database (idempotent)."""
        db, self._db = self._db, None
        if db is not None:
            db.close()

    @property
    def db(self) -> sqlite3.Connection:
        if self._db is None:
            raise StoreError(f"mission store {self.path} is closed")
        return self._db

    def _tx(self, sql: str, rows: Iterable[Sequence[Any]]) -> int:
        """Run ``sql`` for every row in one committed transaction; returns rows changed."""
        db = self.db
        try:
            db.execute("BEGIN IMMEDIATE")
            cur = db.executemany(sql, rows)
            db.execute("COMMIT")
        except sqlite3.Error as exc:
            if db.in_transaction:
                db.execute("ROLLBACK")
            raise StoreError(f"mission store write failed: {exc}") from exc
        return cur.rowcount

    # -- detections and registry ---------------------------------------------------------------------
    def add_detections(self, dets: Sequence[DetectionRecord], received_ms: int | None = None) -> list[str]:
        """Validate and durably insert a batch; returns the ids now stored (new or already there).

        Malformed detections are skipped (not stored, not returned, so never acknowledged). Returning
        means committed: acknowledge exactly the returned ids.
        """
        with self._lock:
            now = received_ms if received_ms is not None else _now_ms()
            good: list[DetectionRecord] = []
            for d in dets:
                try:
                    d.validate()
                except MalformedDetectionError:
                    continue
                good.append(d)
            if not good:
                return []
            db = self.db
            ids = [d.detection_id for d in good]
            known: set[str] = set()
            for i in range(0, len(ids), 500):
                chunk = ids[i : i + 500]
                q = f"SELECT detection_id FROM detections WHERE detection_id IN ({','.join('?' * len(chunk))})"
                known.update(r[0] for r in db.execute(q, chunk))
            rows = []
            seen: set[str] = set()
            next_ord = self._ord
            for d in good:
                if d.detection_id in known or d.detection_id in seen:
                    continue
                seen.add(d.detection_id)
                next_ord += 1
                rows.append(
                    (
                        d.detection_id,
                        next_ord,
                        d.robot_id,
                        d.seq,
                        d.stamp_ms,
                        now,
                        d.kind,
                        d.label,
                        d.confidence,
                        d.position_m[0],
                        d.position_m[1],
                        d.position_m[2],
                        json.dumps(list(d.covariance_m2)),
                        d.sensor,
                        d.frame,
                    )
                )
            if rows:
                self._tx("INSERT OR IGNORE INTO detections VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)", rows)
                self._ord = next_ord
            return ids

    def has_detection(self, detection_id: str) -> bool:
        """Whether ``detection_id`` is stored."""
        return self.db.execute("SELECT 1 FROM detections WHERE detection_id=?", (detection_id,)).fetchone() is not None

    def detection_count(self) -> int:
        """Stored detections."""
        return int(self.db.execute("SELECT COUNT(*) FROM detections").fetchone()[0])

    def detections(self) -> Iterator[DetectionRecord]:
        """All detections in ingestion order."""
        for row in self.db.execute(
            "SELECT detection_id, robot_id, seq, stamp_ms, kind, label, confidence, x_m, y_m, z_m, covariance, "
            "sensor, frame FROM detections ORDER BY ord"
        ):
            yield _det_from_row(row)

    def add_registry_op(self, op: RegistryOp, args: dict[str, Any], actor: str, stamp_ms: int | None = None) -> None:
        """Record an operator/registry operation (after it succeeded on the live registry)."""
        with self._lock:
            self._ord += 1
            self._tx(
                "INSERT INTO registry_ops VALUES (?,?,?,?,?)",
                [(self._ord, stamp_ms or _now_ms(), op, json.dumps(args, sort_keys=True), actor)],
            )

    def rebuild_registry(self, gate_m: float = 3.0) -> VictimRegistry:
        """Replay detections and registry operations in commit order into a fresh registry."""
        reg = VictimRegistry(gate_m=gate_m)
        rows = self.db.execute(
            "SELECT ord, 'det', detection_id, robot_id, seq, stamp_ms, kind, label, confidence, x_m, y_m, z_m, "
            "covariance, sensor, frame FROM detections "
            "UNION ALL SELECT ord, 'op', op, args, actor, NULL, NULL, NULL, NULL, NULL, NULL, NULL, NULL, NULL, NULL "
            "FROM registry_ops ORDER BY 1"
        )
        for row in rows:
            if row[1] == "det":
                reg.ingest(_det_from_row(row[2:]))
                continue
            op, args = row[2], json.loads(row[3])
            if op == "merge":
                reg.merge(args["kept"], args["absorbed"], by=row[4])
            elif op == "unmerge":
                reg.unmerge(args["merge_id"])
            elif op == "detach":
                reg.detach(args["detection_id"])
            elif op == "set_state":
                reg.set_state(args["entity_id"], args["state"])
            else:
                raise StoreError(f"unknown registry op {op!r} at ord {row[0]}")
        return reg

    # -- tasks, assignments, coverage, tracks --------------------------------------------------------
    def upsert_task(
        self,
        task_id: str,
        robot_id: str,
        kind: str,
        state: str,
        params: dict[str, Any] | None = None,
        message: str = "",
        stamp_ms: int | None = None,
    ) -> None:
        """Create or update a task row (latest state wins)."""
        now = stamp_ms or _now_ms()
        self._tx(
            "INSERT INTO tasks VALUES (?,?,?,?,?,?,?,?) ON CONFLICT(task_id) DO UPDATE SET "
            "state=excluded.state, updated_ms=excluded.updated_ms, message=excluded.message",
            [(task_id, robot_id, kind, state, now, now, json.dumps(params or {}, sort_keys=True), message)],
        )

    def tasks(self) -> list[dict[str, Any]]:
        """All tasks as dicts."""
        cur = self.db.execute(
            "SELECT task_id, robot_id, kind, state, created_ms, updated_ms, params, message FROM tasks"
        )
        cols = [c[0] for c in cur.description]
        return [dict(zip(cols, r, strict=True)) for r in cur]

    def add_assignment(
        self,
        robot_id: str,
        version: int,
        plan_id: str,
        cells: Sequence[Cell],
        path: Sequence[Cell],
        stamp_ms: int | None = None,
    ) -> None:
        """Store an assignment; a (robot, version) pair is written once (a stale duplicate is an error)."""
        try:
            self._tx(
                "INSERT INTO assignments VALUES (?,?,?,?,?,?)",
                [(robot_id, version, plan_id, stamp_ms or _now_ms(), json.dumps(list(cells)), json.dumps(list(path)))],
            )
        except StoreError as exc:
            raise StoreError(f"assignment {robot_id} v{version}: {exc}") from exc

    def latest_assignments(self) -> dict[str, StoredAssignment]:
        """Each robot's newest assignment."""
        out = {}
        for row in self.db.execute(
            "SELECT a.robot_id, a.version, a.plan_id, a.stamp_ms, a.cells, a.path FROM assignments a "
            "JOIN (SELECT robot_id, MAX(version) v FROM assignments GROUP BY robot_id) m "
            "ON a.robot_id=m.robot_id AND a.version=m.v"
        ):
            out[row[0]] = StoredAssignment(
                row[0],
                row[1],
                row[2],
                row[3],
                tuple((int(r), int(c)) for r, c in json.loads(row[4])),
                tuple((int(r), int(c)) for r, c in json.loads(row[5])),
            )
        return out

    def add_coverage(self, cells: Iterable[Cell], robot_id: str, sensor: str, stamp_ms: int | None = None) -> int:
        """Mark cells covered (first coverage wins); returns how many were new."""
        now = stamp_ms or _now_ms()
        return self._tx(
            "INSERT OR IGNORE INTO coverage VALUES (?,?,?,?,?)", [(r, c, now, robot_id, sensor) for r, c in cells]
        )

    def coverage(self) -> list[tuple[int, int, int, str, str]]:
        """(row, col, stamp_ms, robot_id, sensor) of every covered cell."""
        return [tuple(r) for r in self.db.execute("SELECT row, col, stamp_ms, robot_id, sensor FROM coverage")]

    def add_track_points(self, robot_id: str, points: Iterable[tuple[int, float, float, float, float]]) -> None:
        """Append (stamp_ms, x_m, y_m, z_m, yaw_rad) pose samples; a repeated stamp is ignored."""
        self._tx("INSERT OR IGNORE INTO tracks VALUES (?,?,?,?,?,?)", [(robot_id, *p) for p in points])

    def tracks(self) -> dict[str, list[tuple[int, float, float, float, float]]]:
        """Pose samples per robot, oldest first."""
        out: dict[str, list[tuple[int, float, float, float, float]]] = {}
        for row in self.db.execute(
            "SELECT robot_id, stamp_ms, x_m, y_m, z_m, yaw_rad FROM tracks ORDER BY robot_id, stamp_ms"
        ):
            out.setdefault(row[0], []).append((row[1], row[2], row[3], row[4], row[5]))
        return out

    # -- operator actions and events -----------------------------------------------------------------
    def add_operator_action(
        self, operator: str, action: str, args: dict[str, Any], stamp_ms: int | None = None
    ) -> None:
        """Audit log of what an operator did."""
        self._tx(
            "INSERT INTO operator_actions (stamp_ms, operator, action, args) VALUES (?,?,?,?)",
            [(stamp_ms or _now_ms(), operator, action, json.dumps(args, sort_keys=True))],
        )

    def operator_actions(self) -> list[tuple[int, str, str, dict[str, Any]]]:
        """(stamp_ms, operator, action, args), oldest first."""
        return [
            (r[0], r[1], r[2], json.loads(r[3]))
            for r in self.db.execute("SELECT stamp_ms, operator, action, args FROM operator_actions ORDER BY id")
        ]

    def add_event(self, level: str, source: str, message: str, stamp_ms: int | None = None) -> None:
        """Mission event log (robot lost, re-plan, bad input, ...)."""
        self._tx(
            "INSERT INTO events (stamp_ms, level, source, message) VALUES (?,?,?,?)",
            [(stamp_ms or _now_ms(), level, source, message)],
        )

    def events(self) -> list[tuple[int, str, str, str]]:
        """(stamp_ms, level, source, message), oldest first."""
        return [tuple(r) for r in self.db.execute("SELECT stamp_ms, level, source, message FROM events ORDER BY id")]

    def integrity_ok(self) -> bool:
        """``PRAGMA integrity_check`` says ok."""
        return bool(self.db.execute("PRAGMA integrity_check").fetchone()[0] == "ok")


def _det_from_row(row: Sequence[Any]) -> DetectionRecord:
    return DetectionRecord(
        detection_id=row[0],
        robot_id=row[1],
        seq=int(row[2]),
        stamp_ms=int(row[3]),
        kind=row[4],
        label=row[5],
        confidence=float(row[6]),
        position_m=(float(row[7]), float(row[8]), float(row[9])),
        covariance_m2=tuple(float(v) for v in json.loads(row[10])),
        sensor=row[11],
        frame=row[12],
    )
