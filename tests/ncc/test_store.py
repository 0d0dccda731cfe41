from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sarmesh.errors import StoreError
from sarmesh.ncc.coverage_planner import PlannerRobot
from sarmesh.ncc.mission import mission_from_grid
from sarmesh.ncc.mission_state import MissionState, is_newer
from sarmesh.ncc.store import MissionStore
from tests.ncc.detections import det

ROOT = Path(__file__).resolve().parents[2]


def test_wal_mode_and_idempotent_detections(tmp_path: Path) -> None:
    with MissionStore(tmp_path / "m.db") as store:
        assert store.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        ids = store.add_detections([det("a", 0, 0), det("b", 1, 0), det("a", 0, 0), det("bad", 0, 0, kind="x")])
        assert ids == ["a", "b", "a"]
        assert store.add_detections([det("a", 0, 0)]) == ["a"]
        assert store.detection_count() == 2
    store.close()  # idempotent
    with pytest.raises(StoreError, match="closed"):
        store.detection_count()


def test_registry_rebuild_reproduces_ids_and_operator_actions(tmp_path: Path) -> None:
    path = tmp_path / "m.db"
    mission = mission_from_grid("t", np.zeros((10, 10), dtype=np.int8), 1.0)
    with MissionStore(path) as store:
        st = MissionState(mission, store)
        st.ingest_detections([det("a", 0, 0), det("b", 4, 0), det("o", 40, 0, kind="obstacle")])
        st.ingest_detections([det("c", 2.2, 0), det("c2", 1.8, 0)])  # auto-merge
        merge_id = st.registry.merges()[-1].merge_id
        st.unmerge(merge_id, "alice")
        target = st.registry.entity_of("a").entity_id
        st.set_entity_state(target, "confirmed", "alice")
        st.ingest_detections([det("d", 2.0, 0)])
        live = {e.entity_id: (sorted(e.members), e.state) for e in st.registry.entities()}
    with MissionStore(path) as store:
        again = MissionState(mission, store)
        rebuilt = {e.entity_id: (sorted(e.members), e.state) for e in again.registry.entities()}
        assert rebuilt == live
        assert [a[2] for a in store.operator_actions()] == ["unmerge", "set_state"]


def test_versions_survive_restart_and_never_go_back(tmp_path: Path) -> None:
    path = tmp_path / "m.db"
    mission = mission_from_grid("t", np.zeros((20, 20), dtype=np.int8), 1.0)
    with MissionStore(path) as store:
        st = MissionState(mission, store)
        st.join(PlannerRobot("a", "ground", (0, 0), 1.0, 1.0))
        out = st.join(PlannerRobot("b", "ground", (19, 19), 1.0, 1.0))
        assert {a.robot_id: a.version for a in out} == {"a": 2, "b": 1}
        st.mark_covered("a", [(0, 0), (0, 1)], "camera.mono")
        st.on_pose("b", 1000, 19.5, 19.5, footprint_m=1.0)
        with pytest.raises(Exception, match="unknown robot"):
            st.lost("zz")
        plan_id = out[0].plan_id
    with MissionStore(path) as store:
        st = MissionState(mission, store)
        assert st.versions == {"a": 2, "b": 1}
        assert st.covered[0, 1] and st.covered[19, 19]
        st.join(PlannerRobot("a", "ground", (0, 0), 1.0, 1.0))
        st.join(PlannerRobot("b", "ground", (19, 19), 1.0, 1.0))
        after = st.lost("b")
        assert after[0].robot_id == "a" and after[0].version == 5
        assert after[0].plan_id != plan_id
        assert len(after[0].cells) == 400 - 3  # only the uncovered cells, all to the survivor
    assert is_newer(None, 1) and is_newer(3, 4) and not is_newer(4, 4) and not is_newer(5, 4)


def _kill_and_check(tmp_path: Path, prefix: str, lines: int) -> set[str]:
    path = tmp_path / "crash.db"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.ncc.crash_writer", str(path), prefix],
        stdout=subprocess.PIPE,
        cwd=ROOT,
        env=env,
        text=True,
    )
    acked: set[str] = set()
    try:
        assert proc.stdout is not None
        for _ in range(lines):
            line = proc.stdout.readline()
            assert line, "writer died early"
            acked.update(line.split())
        proc.send_signal(signal.SIGKILL)  # mid-write: the writer never stops between batches
    finally:
        proc.kill()
        proc.wait(timeout=30)
        if proc.stdout is not None:
            proc.stdout.close()
    return acked


def test_sigkill_mid_write_loses_nothing_acknowledged(tmp_path: Path) -> None:
    everything: set[str] = set()
    for round_, lines in enumerate((3, 11, 27)):
        acked = _kill_and_check(tmp_path, f"run{round_}", lines)
        everything |= acked
        with MissionStore(tmp_path / "crash.db") as store:
            assert store.integrity_ok()
            stored = {d.detection_id for d in store.detections()}
            assert everything <= stored, f"lost {len(everything - stored)} acknowledged detections"
            # Resume: re-sent (unacknowledged or not) detections are deduplicated.
            again = store.add_detections([det(i, 0, 0) for i in sorted(acked)[:20]])
            assert len(again) == 20
            assert store.detection_count() == len(stored)
            assert store.rebuild_registry() is not None
