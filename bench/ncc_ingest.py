"""Detection ingest into the registry + mission store (SQLite WAL), batches of 100, vs raw SQLite inserts.

Workload: 20,000 detections from 4 robots around 400 victims/obstacles (σ = 0.7 m), so most detections
merge into existing entities, as in a real mission with repeated passes. The baseline is the same rows
inserted by plain ``executemany`` in one transaction per batch, no validation, no registry, same run.
"""

from __future__ import annotations

import sqlite3
import tempfile
import time
from pathlib import Path

import numpy as np

from sarmesh.ncc.mission import mission_from_grid
from sarmesh.ncc.mission_state import MissionState
from sarmesh.ncc.store import MissionStore
from sarmesh.ncc.victim_registry import DetectionRecord, VictimRegistry

N = 20_000
BATCH = 100
COV = (0.5, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.5)


def workload() -> list[DetectionRecord]:
    rng = np.random.default_rng(1)
    truth = rng.uniform(0, 500, size=(400, 2))
    kinds = rng.random(400) < 0.7
    out = []
    for i in range(N):
        t = int(rng.integers(400))
        x, y = truth[t] + rng.normal(0, 0.7, 2)
        out.append(
            DetectionRecord(
                detection_id=f"d{i}",
                robot_id=f"r{i % 4}",
                seq=i,
                stamp_ms=1000 + i,
                kind="victim" if kinds[t] else "obstacle",
                label="person",
                confidence=0.7,
                position_m=(float(x), float(y), 0.0),
                covariance_m2=COV,
                sensor="camera.stereo",
            )
        )
    return out


def raw_sqlite(dets: list[DetectionRecord], path: Path) -> float:
    db = sqlite3.connect(str(path), isolation_level=None)
    db.execute("PRAGMA journal_mode=WAL")
    db.execute("PRAGMA synchronous=FULL")
    db.execute("CREATE TABLE d (id TEXT PRIMARY KEY, robot TEXT, x REAL, y REAL, z REAL)")
    t0 = time.perf_counter()
    for i in range(0, len(dets), BATCH):
        db.execute("BEGIN")
        db.executemany(
            "INSERT OR IGNORE INTO d VALUES (?,?,?,?,?)",
            [(d.detection_id, d.robot_id, *d.position_m) for d in dets[i : i + BATCH]],
        )
        db.execute("COMMIT")
    dt = time.perf_counter() - t0
    db.close()
    return len(dets) / dt


def ours(dets: list[DetectionRecord], path: Path, synchronous: str) -> tuple[float, int]:
    mission = mission_from_grid("b", np.zeros((10, 10), dtype=np.int8), 50.0)
    with MissionStore(path, synchronous=synchronous) as store:  # type: ignore[arg-type]
        st = MissionState(mission, store)
        t0 = time.perf_counter()
        for i in range(0, len(dets), BATCH):
            st.ingest_detections(dets[i : i + BATCH])
        dt = time.perf_counter() - t0
        return len(dets) / dt, len(st.registry)


def main() -> None:
    dets = workload()
    with tempfile.TemporaryDirectory() as tmp:
        base = raw_sqlite(dets, Path(tmp) / "raw.db")
        reg = VictimRegistry()
        t0 = time.perf_counter()
        reg.ingest_many(dets)
        reg_rate = len(dets) / (time.perf_counter() - t0)
        print(f"registry alone: {reg_rate:,.0f} detections/s -> {len(reg)} entities")
        print(f"raw SQLite executemany baseline (FULL): {base:,.0f} rows/s")
        for sync in ("FULL", "NORMAL"):
            rate, ents = ours(dets, Path(tmp) / f"ours-{sync}.db", sync)
            print(
                f"registry + store (synchronous={sync}): {rate:,.0f} detections/s "
                f"(target >= 5,000: ratio {rate / 5000:.2f}; vs raw SQLite {rate / base:.2f}), {ents} entities"
            )


if __name__ == "__main__":
    main()
