"""The detection outbox keeps every detection until acknowledged, across a restart and an absent NCC."""

from __future__ import annotations

import threading
from pathlib import Path

from sarmesh.middleware import keys
from sarmesh.middleware.outbox import DetectionOutbox, ack
from sarmesh.middleware.session import Session
from sarmesh.schemas import Detection3D
from sarmesh.schemas.samples import samples
from tests.conftest import wait_routed


def detection(i: int) -> Detection3D:
    base = samples()["Detection3D"]
    assert isinstance(base, Detection3D)
    return base.model_copy(update={"detection_id": f"segway-1-{i}", "seq": i, "stamp_ms": 1000 + i})


def test_pending_until_acked_and_survives_restart(session_pair: tuple[Session, Session], tmp_path: Path) -> None:
    ncc, robot = session_pair
    db = tmp_path / "outbox.db"
    got: dict[str, Detection3D] = {}
    cond = threading.Condition()

    def on_det(d: Detection3D, key: str) -> None:
        with cond:
            got[d.detection_id] = d
            cond.notify_all()

    ncc.subscribe(keys.detections_all(ncc.mission), Detection3D, on_det, check=None)
    wait_routed(robot, ncc)
    with DetectionOutbox(robot, "segway-1", db, resend_initial_s=0.1, resend_max_s=0.2) as box:
        for i in range(5):
            box.put(detection(i))
        box.put(detection(0))  # a resend of the same detection is not stored twice
        assert box.pending() == 5
        with cond:
            assert cond.wait_for(lambda: len(got) == 5, 10)
    # Nothing was acknowledged: a restarted outbox still holds all five and sends them again.
    got.clear()
    with DetectionOutbox(robot, "segway-1", db, resend_initial_s=0.1, resend_max_s=0.2) as box:
        assert box.pending() == 5
        with cond:
            assert cond.wait_for(lambda: len(got) == 5, 10)
        wait_routed(ncc, robot)
        ack(ncc, "segway-1", ["segway-1-0", "segway-1-1", "segway-1-2"])
        assert box.wait_pending(2, 10)
        assert [d.detection_id for d in box.read_all()] == ["segway-1-3", "segway-1-4"]


def test_foreign_ack_is_ignored(session_pair: tuple[Session, Session], tmp_path: Path) -> None:
    ncc, robot = session_pair
    with DetectionOutbox(robot, "segway-1", tmp_path / "o.db", resend_initial_s=0.1) as box:
        box.put(detection(1))
        box.put(detection(2))
        wait_routed(ncc, robot)
        ack(ncc, "segway-2", ["segway-1-1"])  # addressed to another robot's key: must not count
        ack(ncc, "segway-1", ["segway-1-2"])  # sent after it on the same route, so it arrives after it
        assert box.wait_pending(1, 10)
        assert [d.detection_id for d in box.read_all()] == ["segway-1-1"]
