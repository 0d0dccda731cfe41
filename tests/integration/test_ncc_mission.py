"""Multi-process mission: an NCC process and kinematic agents on an 8x6 map, loopback only.

One scenario, in phases: every robot gets an assignment and covers; a robot is SIGKILLed and the
survivors get its uncovered remainder; the NCC is SIGKILLed and restarted on the same database and
resumes (versions grow, acknowledged detections kept); coverage reaches 100 %.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest

from sarmesh.errors import QueryTimeoutError
from sarmesh.middleware import keys
from sarmesh.middleware.session import Session
from sarmesh.ncc import grid_layers
from sarmesh.ncc.store import MissionStore
from sarmesh.procs import Child, ProcessGroup, agent_toml, endpoint, free_port, ncc_toml
from sarmesh.schemas.detections import Detection3D, DetectionAck
from sarmesh.schemas.geometry import Cell
from sarmesh.schemas.ncc import CoverageAssignment, MapLayerDelta, MapLayerSnapshot
from tests.detections import detection3d

pytestmark = pytest.mark.integration

W, H = 8, 6
ALL = {(r, c) for r in range(H) for c in range(W)}
ROBOTS = {
    "rover-1": "kinematic://?x=0.5&y=0.5&speed=3",
    "rover-2": "kinematic://?x=7.5&y=0.5&speed=3",
    "rover-3": "kinematic://?x=4.5&y=5.5&speed=3",
}


@dataclass
class Watch:
    """What the test sees on the mesh, with one condition to wait on."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    assignments: list[CoverageAssignment] = field(default_factory=list)
    covered: set[Cell] = field(default_factory=set)
    acked: list[str] = field(default_factory=list)
    events: int = 0
    coverage_version: int = 0
    gap: bool = False

    def on_assignment(self, msg: CoverageAssignment, key: str) -> None:
        with self.cond:
            self.assignments.append(msg)
            self.events += 1
            self.cond.notify_all()

    def on_delta(self, msg: MapLayerDelta, key: str) -> None:
        with self.cond:
            self.covered.update((r, c) for r, c, v in msg.cells if v > 0)
            # A delta applies only on top of exactly its base version; a gap means "query the snapshot".
            if msg.base_version != self.coverage_version and msg.version > self.coverage_version:
                self.gap = True
            self.coverage_version = max(self.coverage_version, msg.version)
            self.events += 1
            self.cond.notify_all()

    def resync(self, session: Session, mission: str) -> None:
        snap = session.query(keys.map_layer(mission, "coverage"), None, MapLayerSnapshot, 5.0)[0]
        arr = grid_layers.snapshot_array(snap)
        with self.cond:
            self.covered.update((int(r), int(c)) for r, c in zip(*np.nonzero(arr), strict=True))
            self.coverage_version = max(self.coverage_version, snap.version)
            self.gap = False
            self.cond.notify_all()

    def on_ack(self, msg: DetectionAck, key: str) -> None:
        with self.cond:
            self.acked.extend(msg.detection_ids)
            self.cond.notify_all()

    def wait(self, what: str, pred: Callable[[], bool], timeout_s: float) -> None:
        with self.cond:
            ok = self.cond.wait_for(pred, timeout_s)
            state = f"covered {len(self.covered)}, assignments {[(a.robot_id, a.version) for a in self.assignments]}"
        assert ok, f"timed out waiting for {what}: {state}"

    def latest(self, robot_id: str) -> CoverageAssignment | None:
        mine = [a for a in self.assignments if a.robot_id == robot_id]
        return max(mine, key=lambda a: a.version) if mine else None

    def plan_with(self, robots: set[str], newer_than: dict[str, int]) -> dict[str, CoverageAssignment] | None:
        """The newest plan that assigns exactly ``robots``, each above the given version."""
        by_plan: dict[str, dict[str, CoverageAssignment]] = {}
        for a in self.assignments:
            by_plan.setdefault(a.plan_id, {})[a.robot_id] = a
        for plan in reversed(list(by_plan.values())):
            if set(plan) == robots and all(plan[r].version > newer_than.get(r, 0) for r in robots):
                return plan
        return None


def _det(det_id: str, x: float, y: float) -> Detection3D:
    return detection3d(det_id, x, y, confidence=0.7)


def test_ncc_mission_survives_robot_and_ncc_loss(
    procs: ProcessGroup, mission: str, session_factory: Callable[..., Session]
) -> None:
    procs.write("area.map", f"type octile\nheight {H}\nwidth {W}\nmap\n" + ("." * W + "\n") * H)
    db = procs.dir / "mission.sqlite"
    ncc_port = free_port()
    cfg = procs.write(
        "ncc.toml",
        ncc_toml(mission, endpoint(ncc_port), str(db)),
    )
    env = {"SARMESH_LOG": "INFO"}

    def start_ncc(name: str) -> Child:
        child = procs.start(name, ["ncc", "--config", str(cfg)], env=env)
        child.wait_for("ncc up", 30.0)
        return child

    ncc = start_ncc("ncc")
    watch = Watch()
    observer = session_factory(connect=(ncc_port,))
    observer.subscribe(keys.assignments_all(mission), CoverageAssignment, watch.on_assignment)
    observer.subscribe(keys.map_layer(mission, "coverage"), MapLayerDelta, watch.on_delta)
    observer.subscribe(keys.detection_acks(mission, "spotter"), DetectionAck, watch.on_ack)
    agents: dict[str, Child] = {}
    for rid, url in ROBOTS.items():
        text = agent_toml(
            mission, rid, endpoint(free_port()), [endpoint(ncc_port)], backend=url, lease_ms=2000
        ).replace("lease_ms = 2000\n", "lease_ms = 2000\nretry_max_ms = 300\n")
        agents[rid] = procs.start(rid, ["agent", "--config", str(procs.write(f"{rid}.toml", text))])
    for child in agents.values():
        child.wait_for("up on", 30.0)

    # 1. Every robot gets an assignment; together they cover the map.
    watch.wait("a plan for all three", lambda: watch.plan_with(set(ROBOTS), {}) is not None, 20.0)
    plan = watch.plan_with(set(ROBOTS), {})
    assert plan is not None
    planned = [set(a.cells) for a in plan.values()]
    assert sum(len(c) for c in planned) == len(set().union(*planned)), "a cell assigned twice"
    # Cells covered before that plan (start cells) reach us as coverage deltas.
    watch.wait("the plan and the coverage to span the map", lambda: set().union(*planned) | watch.covered >= ALL, 5.0)

    # 2. Detections from a test session: stored, clustered, acknowledged.
    for det_id, x, y in (("v-1", 2.0, 2.0), ("v-2", 2.6, 2.3), ("v-3", 6.0, 4.0), ("v-1", 2.0, 2.0)):
        observer.put(keys.detections(mission, "spotter", "victim"), _det(det_id, x, y))
    watch.wait("acks for the detections", lambda: {"v-1", "v-2", "v-3"} <= set(watch.acked), 10.0)

    # 3. Lose a robot mid-mission: the survivors get its uncovered remainder.
    watch.wait("some coverage", lambda: len(watch.covered) >= 8, 20.0)
    with watch.cond:
        before = {rid: a.version for rid in ROBOTS if (a := watch.latest(rid)) is not None}
        covered_at_kill = set(watch.covered)
    agents["rover-3"].kill(signal.SIGKILL)
    survivors = {"rover-1", "rover-2"}
    watch.wait("a re-split among the survivors", lambda: watch.plan_with(survivors, before) is not None, 10.0)
    resplit = watch.plan_with(survivors, before)
    assert resplit is not None
    new_cells = set().union(*(set(a.cells) for a in resplit.values()))
    assert not new_cells & covered_at_kill
    assert not set(resplit["rover-1"].cells) & set(resplit["rover-2"].cells)

    # 4. SIGKILL the NCC and restart it on the same database: it resumes with higher versions.
    watch.wait("more coverage", lambda: len(watch.covered) >= 20, 25.0)
    with watch.cond:
        last = {rid: a.version for rid in survivors if (a := watch.latest(rid)) is not None}
        restart_events = watch.events
    ncc.kill(signal.SIGKILL)
    ncc.proc.wait(5.0)
    ncc = start_ncc("ncc-2")
    # The observer may reconnect after the new NCC published its first plan: ask its queryable, once the
    # route is back (the first delta or assignment from it) and again on every later one.
    resumed: dict[str, int] = {}
    deadline = time.monotonic() + 20.0
    seen = [restart_events]
    while not (resumed.keys() >= survivors and all(resumed[r] > last[r] for r in survivors)):
        with watch.cond:
            assert watch.cond.wait_for(lambda: watch.events > seen[0], max(deadline - time.monotonic(), 0.0)), (
                f"no news from the restarted NCC; last versions {last}, got {resumed}"
            )
            seen[0] = watch.events
        try:
            got = observer.query(keys.assignments_all(mission), None, CoverageAssignment, 2.0)
        except QueryTimeoutError:
            continue
        resumed = {a.robot_id: a.version for a in got}
    with watch.cond:
        acked_v1 = watch.acked.count("v-1")
    observer.put(keys.detections(mission, "spotter", "victim"), _det("v-1", 2.0, 2.0))  # a late resend
    watch.wait("the resend acknowledged again", lambda: watch.acked.count("v-1") > acked_v1, 10.0)

    # 5. Coverage completes.
    deadline = time.monotonic() + 40.0
    while True:
        watch.wait("full coverage", lambda: watch.covered >= ALL or watch.gap, max(deadline - time.monotonic(), 0.0))
        if watch.covered >= ALL:
            break
        watch.resync(observer, mission)
    ncc.wait_for("coverage 100", 10.0)
    assert ncc.stop() == 0

    with MissionStore(db) as store:
        assert store.integrity_ok()
        assert store.detection_count() == 3
        registry = store.rebuild_registry()
        assert len(registry.entities("victim")) == 2
        assert {(r, c) for r, c, *_ in store.coverage()} >= ALL
        versions = {rid: a.version for rid, a in store.latest_assignments().items()}
    assert versions["rover-1"] > last["rover-1"] and versions["rover-2"] > last["rover-2"]
