"""The Zenoh-facing NCC in-process: real sessions on loopback, real registry/tasks, a real SQLite store.

The robots here are built from the middleware's own pieces (Announcer, TaskServer, a Survey capability,
TelemetryPublisher) so a test decides exactly when a robot reports its cells covered.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from sarmesh.errors import ConfigError, ProtocolError
from sarmesh.middleware import keys
from sarmesh.middleware.capabilities import Survey
from sarmesh.middleware.registry import Announcer
from sarmesh.middleware.session import Session
from sarmesh.middleware.tasks import TaskContext, TaskServer
from sarmesh.middleware.telemetry import TelemetryPublisher
from sarmesh.ncc import grid_layers
from sarmesh.ncc.mission import MissionDefinition, mission_from_grid
from sarmesh.ncc.mission_state import MissionState
from sarmesh.ncc.service import NccOptions, NccService, build_mission, load_config
from sarmesh.ncc.store import MissionStore
from sarmesh.procs import free_port
from sarmesh.schemas.codec import decode, encode
from sarmesh.schemas.detections import Detection3D, DetectionAck
from sarmesh.schemas.geometry import Cell, Pose, Twist
from sarmesh.schemas.ncc import CoverageAssignment, MapLayerDelta, MapLayerSnapshot
from sarmesh.schemas.robot import (
    GotoCapability,
    Health,
    Mode,
    Platform,
    RobotDescriptor,
    SurveyCapability,
    Telemetry,
)
from sarmesh.schemas.tasks import SurveyParams, TaskRequest
from tests.conftest import wait_routed
from tests.detections import detection3d

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
OPTIONS = NccOptions(join_wait_s=0.5, map_flush_s=0.05, ack_timeout_s=1.0, dispatch_retry_max_s=0.5)


def _now() -> int:
    return time.time_ns() // 1_000_000


class _HeldSurvey(Survey):
    """Sweeps nothing by itself: it waits until the test calls ``ScriptedRobot.cover``."""

    def __init__(self, robot: ScriptedRobot, spec: SurveyCapability) -> None:
        super().__init__(spec)
        self.robot = robot

    def validate(self, req: TaskRequest) -> str | None:
        return self.robot.reject_reason or super().validate(req)

    def _survey(self, ctx: TaskContext, params: SurveyParams) -> None:
        while True:
            with self.robot.cond:
                self.robot.running = ctx
                self.robot.cond.notify_all()
                while not self.robot.orders and not ctx.cancelled.is_set():
                    self.robot.cond.wait(0.05)
                order = self.robot.orders.pop(0) if self.robot.orders else None
            ctx.check()
            if order is None:
                continue
            cells, finish = order
            ctx.feedback(0.5, "scripted", tuple(cells) if cells is not None else params.cells)
            if finish:
                return


class ScriptedRobot:
    """A robot on its own session: descriptor, task server, one telemetry sample on demand."""

    def __init__(
        self,
        session: Session,
        robot_id: str,
        x_m: float,
        y_m: float,
        *,
        platform: Platform = Platform.GROUND,
        survey: bool = True,
        reject_reason: str | None = None,
    ) -> None:
        self.session, self.robot_id = session, robot_id
        self.cond = threading.Condition()
        self.requests: list[SurveyParams] = []
        self.orders: list[tuple[list[Cell] | None, bool]] = []
        self.running: TaskContext | None = None
        self.reject_reason = reject_reason
        spec = SurveyCapability(speed_mps=1.0, sweep_width_m=1.0, platform=platform)
        caps: list[object] = [GotoCapability(max_speed_mps=1.0, min_tolerance_m=0.1, max_range_m=100.0)]
        kinds = {}
        if survey:
            caps.append(spec)
            impl = _HeldSurvey(self, spec)
            kinds = dict(impl.task_kinds())
            inner = kinds["survey.area"]
            kinds["survey.area"] = type(inner)(
                self._recording(inner.handler), inner.validate, inner.group, inner.policy
            )
        self.tel = TelemetryPublisher(session, robot_id)
        self.pose(x_m, y_m)
        self.server = TaskServer(session, robot_id, kinds)
        desc = RobotDescriptor(
            robot_id=robot_id,
            boot_id=uuid.uuid4().hex[:8],
            platform=platform,
            model="scripted",
            capabilities=tuple(caps),
            endurance_s=3600.0,
            stamp_ms=_now(),
        )
        self.announcer = Announcer(session, desc)
        self._seq = 0

    def _recording(self, handler: Callable[[TaskContext], None]) -> Callable[[TaskContext], None]:
        def run(ctx: TaskContext) -> None:
            assert isinstance(ctx.params, SurveyParams)
            with self.cond:
                self.requests.append(ctx.params)
                self.cond.notify_all()
            handler(ctx)

        return run

    def pose(self, x_m: float, y_m: float) -> None:
        self._seq = getattr(self, "_seq", 0) + 1
        self.tel.publish(
            Telemetry(
                robot_id=self.robot_id,
                seq=self._seq,
                stamp_ms=_now() + self._seq,
                pose=Pose(x_m=x_m, y_m=y_m, z_m=0.0, yaw_rad=0.0),
                twist=Twist(vx_mps=0.0, vy_mps=0.0, yaw_rate_radps=0.0),
                battery_frac=1.0,
                mode=Mode.IDLE,
                health=Health.OK,
            )
        )

    def wait_request(self, count: int = 1, timeout_s: float = 10.0) -> SurveyParams:
        with self.cond:
            assert self.cond.wait_for(lambda: len(self.requests) >= count, timeout_s), (
                f"{self.robot_id}: {len(self.requests)} survey requests, wanted {count}"
            )
            return self.requests[count - 1]

    def wait_version(self, version: int, timeout_s: float = 10.0) -> SurveyParams:
        """The survey request carrying assignment ``version``, once its handler runs."""
        with self.cond:
            assert self.cond.wait_for(lambda: any(r.assignment_version == version for r in self.requests), timeout_s), (
                f"{self.robot_id}: versions {[r.assignment_version for r in self.requests]}, wanted {version}"
            )
            return next(r for r in self.requests if r.assignment_version == version)

    def cover(self, cells: list[Cell] | None = None, finish: bool = False) -> None:
        """Report ``cells`` (default: the whole current area) covered; ``finish`` ends the task."""
        with self.cond:
            self.orders.append((cells, finish))
            self.cond.notify_all()

    def leave(self) -> None:
        self.announcer.close()
        self.server.close()
        self.tel.close()


class Rig:
    def __init__(
        self,
        mission_id: str,
        factory: Callable[..., Session],
        tmp: Path,
        mission: MissionDefinition,
        options: NccOptions = OPTIONS,
    ) -> None:
        self.mission_id, self.factory, self.tmp, self.mission = mission_id, factory, tmp, mission
        self.options = options
        self.port = free_port()
        self.ncc_session = factory(self.port)
        self.db = tmp / "mission.sqlite"
        self.store = MissionStore(self.db, "NORMAL")
        self.service = NccService(self.ncc_session, mission, self.store, options=options)
        self.robots: list[ScriptedRobot] = []

    def robot(self, robot_id: str, x_m: float, y_m: float, **kw: object) -> ScriptedRobot:
        session = self.factory(connect=(self.port,))
        wait_routed(self.ncc_session, session)  # so the first pose reaches the NCC before the robot announces
        r = ScriptedRobot(session, robot_id, x_m, y_m, **kw)  # type: ignore[arg-type]
        self.robots.append(r)
        return r

    def restart(self) -> None:
        self.service.close()
        self.store.close()
        self.store = MissionStore(self.db, "NORMAL")
        self.service = NccService(self.ncc_session, self.mission, self.store, options=self.options)

    def close(self) -> None:
        for r in self.robots:
            r.leave()
        self.service.close()
        self.store.close()


def small_mission(ground_blocked: bool = False) -> MissionDefinition:
    occ = np.zeros((4, 6), dtype=np.int8)
    occ[1, 2] = 100
    gb = np.ones((4, 6), dtype=bool) if ground_blocked else None
    return mission_from_grid("small", occ, 1.0, ground_blocked=gb)


@pytest.fixture
def rig(mission: str, session_factory: Callable[..., Session], tmp_path: Path) -> Iterator[Rig]:
    r = Rig(mission, session_factory, tmp_path, small_mission())
    try:
        yield r
    finally:
        r.close()


def coverable(m: MissionDefinition) -> set[Cell]:
    return {(int(r), int(c)) for r, c in zip(*np.nonzero(m.coverable()), strict=True)}


# --- assignments, dispatch, coverage -----------------------------------------------------------------
def test_surveyors_get_versioned_assignments_that_cover_the_area(rig: Rig) -> None:
    seen: list[CoverageAssignment] = []
    cond = threading.Condition()
    watcher = rig.factory(connect=(rig.port,))

    def on_assignment(msg: CoverageAssignment, key: str) -> None:
        with cond:
            seen.append(msg)
            cond.notify_all()

    watcher.subscribe(keys.assignments_all(rig.mission_id), CoverageAssignment, on_assignment)
    a = rig.robot("alpha", 0.5, 0.5)
    first = a.wait_request()
    assert first.assignment_version == 1 and first.grid is not None and set(first.cells) == coverable(rig.mission)
    b = rig.robot("bravo", 5.5, 3.5)
    pb = b.wait_request()
    pa = a.wait_request(2)
    assert (pa.assignment_version, pb.assignment_version) == (2, 1)
    assert pa.plan_id == pb.plan_id
    assert not set(pa.cells) & set(pb.cells)
    assert set(pa.cells) | set(pb.cells) == coverable(rig.mission)
    assert len(pa.path_hint_m) >= len(pa.cells)
    with cond:
        assert cond.wait_for(lambda: {(m.robot_id, m.version) for m in seen} >= {("alpha", 2), ("bravo", 1)}, 10)
    a.cover(finish=True)
    b.cover(finish=True)
    assert rig.service.wait_for(lambda s: s.remaining() == 0, 10.0), rig.service.stats()
    assert rig.service.wait_for(
        lambda s: sorted(t["state"] for t in s.store.tasks()) == ["canceled", "succeeded", "succeeded"], 10.0
    ), rig.store.tasks()


def test_robot_without_survey_capability_gets_no_task(rig: Rig) -> None:
    walker = rig.robot("walker", 1.5, 1.5, survey=False)
    assert rig.service.wait_for(lambda s: rig.service.stats().get("robots_without_survey") == 1, 10.0)
    surveyor = rig.robot("surveyor", 0.5, 0.5)
    surveyor.wait_request()
    assert rig.service.stats().get("robots_without_survey") == 1
    assert walker.requests == []
    assert rig.service.call(lambda s: sorted(s.fleet)) == ["surveyor"]


def test_lost_robot_uncovered_cells_go_to_the_survivor(rig: Rig) -> None:
    a, b = rig.robot("alpha", 0.5, 0.5), rig.robot("bravo", 5.5, 3.5)
    assert rig.service.wait_for(lambda s: set(s.fleet) == {"alpha", "bravo"} and s.plan is not None, 10.0)
    assert rig.service.wait_for(lambda s: len(s.plan.robots) == 2 if s.plan else False, 10.0)
    pb = b.wait_request(len(b.requests) or 1)
    done = sorted(pb.cells)[:3]
    b.cover(done)
    assert rig.service.wait_for(lambda s: all(s.covered[c] for c in done), 10.0)
    # Alpha's two-robot share has reached its handler (it starts once the preempted one-robot task ended).
    before = a.wait_version(rig.service.call(lambda s: s.versions["alpha"]))
    n = len(a.requests)
    b.leave()
    after = a.wait_request(n + 1)
    assert after.assignment_version > before.assignment_version
    assert set(after.cells) == coverable(rig.mission) - set(done)


def test_restart_on_the_same_store_resumes_coverage_and_versions(rig: Rig) -> None:
    a = rig.robot("alpha", 0.5, 0.5)
    p1 = a.wait_request()
    a.cover([(0, 0), (0, 1)])
    assert rig.service.wait_for(lambda s: s.remaining() == len(coverable(rig.mission)) - 2, 10.0)
    n = len(a.requests)
    rig.restart()
    p2 = a.wait_request(n + 1)
    assert p2.assignment_version > p1.assignment_version
    assert set(p2.cells) == coverable(rig.mission) - {(0, 0), (0, 1)}


def test_robot_that_rejects_its_survey_hands_its_cells_to_the_others(rig: Rig) -> None:
    good = rig.robot("good", 0.5, 0.5)
    good.wait_request()
    rig.robot("grumpy", 5.5, 3.5, reject_reason="payload bay open")
    assert rig.service.wait_for(lambda s: "grumpy" not in s.fleet and s.versions.get("good", 0) >= 3, 10.0), (
        rig.service.stats()
    )
    last = good.wait_request(3)
    assert set(last.cells) == coverable(rig.mission)
    assert rig.service.stats()["tasks_rejected"] == 1


def test_a_benched_robot_gets_a_share_again_once_it_accepts(
    mission: str, session_factory: Callable[..., Session], tmp_path: Path
) -> None:
    r = Rig(mission, session_factory, tmp_path, small_mission(), OPTIONS.model_copy(update={"bench_s": 0.3}))
    try:
        good = r.robot("good", 0.5, 0.5)
        good.wait_request()
        late = r.robot("late", 5.5, 3.5, reject_reason="no 3D GPS fix yet")
        assert r.service.wait_for(lambda s: r.service.stats().get("robots_benched", 0) >= 1, 10.0)
        late.reject_reason = None  # the fix arrived
        assert r.service.wait_for(lambda s: "late" in s.fleet, 10.0), r.service.stats()
        assert late.wait_request().cells
    finally:
        r.close()


def test_fleet_that_cannot_cover_leaves_the_mission_untouched(
    mission: str, session_factory: Callable[..., Session], tmp_path: Path
) -> None:
    r = Rig(mission, session_factory, tmp_path, small_mission(ground_blocked=True))
    try:
        ground = r.robot("rover", 0.5, 0.5)
        assert r.service.wait_for(lambda s: r.service.stats().get("plan_failures", 0) >= 1, 10.0)
        stats = r.service.stats()
        assert stats.get("plan_failures", 0) >= 1 and "robots_joined" not in stats
        assert r.service.call(lambda s: (dict(s.versions), dict(s.fleet))) == ({}, {})
        assert ground.requests == []
        air = r.robot("copter", 0.5, 0.5, platform=Platform.AIR)
        assert set(air.wait_request().cells) == coverable(r.mission)
    finally:
        r.close()


def test_telemetry_from_unknown_robot_is_counted_and_ignored(rig: Rig) -> None:
    stranger = rig.factory(connect=(rig.port,))
    pub = TelemetryPublisher(stranger, "ghost")
    a = rig.robot("alpha", 0.5, 0.5)
    a.wait_request()
    for i in range(3):
        pub.publish(
            Telemetry(
                robot_id="ghost",
                seq=i,
                stamp_ms=_now(),
                pose=Pose(x_m=3.5, y_m=3.5, z_m=0.0, yaw_rad=0.0),
                twist=Twist(vx_mps=0.0, vy_mps=0.0, yaw_rate_radps=0.0),
                battery_frac=1.0,
                mode=Mode.IDLE,
                health=Health.OK,
            )
        )
    assert rig.service.wait_for(lambda s: rig.service.stats().get("telemetry_not_in_fleet", 0) >= 3, 10.0)
    assert rig.service.call(lambda s: (bool(s.covered[3, 3]), sorted(s.fleet))) == (False, ["alpha"])


# --- detections --------------------------------------------------------------------------------------
def _det(robot: str, det_id: str, x: float, y: float, frame: str = "mission") -> Detection3D:
    cov = (0.1, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.1)
    return detection3d(det_id, x, y, robot, frame=frame, sensor="camera.stereo", covariance_m2=cov)


def test_detections_are_stored_deduplicated_and_acked_after_commit(rig: Rig) -> None:
    s1 = rig.factory(connect=(rig.port,))
    acks: dict[str, list[str]] = {"r1": [], "r2": []}
    cond = threading.Condition()

    def on_ack(msg: DetectionAck, key: str) -> None:
        with cond:
            acks[msg.robot_id].extend(msg.detection_ids)
            cond.notify_all()

    for rid in acks:
        s1.subscribe(keys.detection_acks(rig.mission_id, rid), DetectionAck, on_ack)
    wait_routed(rig.ncc_session, s1)
    wait_routed(s1, rig.ncc_session)
    put = s1.put
    put(keys.detections(rig.mission_id, "r1", "victim"), _det("r1", "r1-a", 2.0, 2.0))
    put(keys.detections(rig.mission_id, "r2", "victim"), _det("r2", "r2-a", 2.5, 2.2))  # same victim
    put(keys.detections(rig.mission_id, "r1", "victim"), _det("r1", "r1-a", 2.0, 2.0))  # resend
    put(keys.detections(rig.mission_id, "r1", "victim"), _det("r1", "r1-cam", 1.0, 1.0, "camera"))  # malformed
    put(keys.detections(rig.mission_id, "r1", "victim"), _det("r2", "r2-forged", 9.0, 9.0))  # foreign key
    s1.zenoh.put(keys.detections(rig.mission_id, "r1", "victim"), b"\xc1garbage")
    # Robots number detections themselves: r2 reusing r1's id is a different detection, stored and acked.
    put(keys.detections(rig.mission_id, "r2", "victim"), _det("r2", "r1-a", 20.0, 20.0))
    put(keys.detections(rig.mission_id, "r1", "victim"), _det("r1", "r1-last", 30.0, 30.0))
    with cond:
        assert cond.wait_for(lambda: "r1-last" in acks["r1"] and {"r2-a", "r1-a"} <= set(acks["r2"]), 10.0), acks
    assert "r1-a" in acks["r1"] and "r1-cam" not in acks["r1"]
    n = acks["r1"].count("r1-a")
    put(keys.detections(rig.mission_id, "r1", "victim"), _det("r1", "r1-a", 2.0, 2.0))  # a later resend
    with cond:
        assert cond.wait_for(lambda: acks["r1"].count("r1-a") > n, 10.0), acks
    assert "r2-forged" not in acks["r2"] and "r2-forged" not in acks["r1"]
    assert rig.store.detection_count() == 4
    assert rig.service.call(lambda s: len(s.registry.entities("victim"))) == 3
    assert rig.service.stats()["detections_malformed"] == 1
    # What was acknowledged survives a restart.
    rig.restart()
    assert rig.service.call(lambda s: sorted(d for e in s.registry.entities() for d in e.members)) == [
        "r1/r1-a",
        "r1/r1-last",
        "r2/r1-a",
        "r2/r2-a",
    ]


# --- map layers --------------------------------------------------------------------------------------
def test_map_layer_snapshots_and_coverage_deltas(rig: Rig) -> None:
    client = rig.factory(connect=(rig.port,))
    deltas: list[MapLayerDelta] = []
    cond = threading.Condition()

    def on_delta(msg: MapLayerDelta, key: str) -> None:
        with cond:
            deltas.append(msg)
            cond.notify_all()

    client.subscribe(keys.map_layer(rig.mission_id, "coverage"), MapLayerDelta, on_delta)
    wait_routed(rig.ncc_session, client)
    snaps = {s.layer: s for s in client.query(keys.map_all(rig.mission_id), None, MapLayerSnapshot, 5.0)}
    assert set(snaps) == {"occupancy", "search", "traversable_ground", "traversable_air", "coverage", "assignment"}
    occ = grid_layers.snapshot_array(snaps["occupancy"])
    assert occ.dtype == np.int8 and occ[1, 2] == 100 and occ.shape == (4, 6)
    cov = grid_layers.snapshot_array(snaps["coverage"])
    version = snaps["coverage"].version
    assert version == 0 and not cov.any()
    a = rig.robot("alpha", 0.5, 0.5)
    a.wait_request()
    a.cover([(3, 5), (2, 5)])
    with cond:
        assert cond.wait_for(lambda: sum(len(d.cells) for d in deltas) >= 2, 10.0)
        got = list(deltas)
    for d in got:
        version = grid_layers.apply_delta(cov, version, d)
    fresh = client.query(keys.map_layer(rig.mission_id, "coverage"), None, MapLayerSnapshot, 5.0)[0]
    assert version == fresh.version
    assert np.array_equal(cov, grid_layers.snapshot_array(fresh))
    assert cov[3, 5] == 1 and cov[2, 5] == 1
    owner = grid_layers.snapshot_array(
        client.query(keys.map_layer(rig.mission_id, "assignment"), None, MapLayerSnapshot, 5.0)[0]
    )
    assert {(int(r), int(c)) for r, c in zip(*np.nonzero(owner == 0), strict=True)} == coverable(rig.mission)
    mine = client.query(keys.assignment(rig.mission_id, "alpha"), None, CoverageAssignment, 5.0)[0]
    assert mine.version == 1


def test_grid_layers_round_trip_and_gap_detection() -> None:
    m = small_mission()
    snap = grid_layers.snapshot("occupancy", 3, 1, m.grid, m.occupancy, "int8")
    back = decode(MapLayerSnapshot, encode(snap), "t")
    assert np.array_equal(grid_layers.snapshot_array(back), m.occupancy)
    arr = np.zeros((4, 6), dtype=np.uint8)
    after = arr.copy()
    after[0, 1] = 1
    d = grid_layers.delta("coverage", 0, 1, 1, grid_layers.changed_cells(arr, after))
    assert grid_layers.apply_delta(arr, 0, d) == 1 and np.array_equal(arr, after)
    assert grid_layers.apply_delta(arr, 1, d) == 1  # already included
    with pytest.raises(ProtocolError, match="does not apply"):
        grid_layers.apply_delta(arr, 5, grid_layers.delta("coverage", 6, 7, 1, []))
    with pytest.raises(ProtocolError, match="shape"):
        grid_layers.snapshot("coverage", 0, 1, m.grid, np.zeros((2, 2)), "uint8")


# --- configuration -----------------------------------------------------------------------------------
def test_deploy_config_loads_with_zenoh_and_mission_sections() -> None:
    cfg, base = load_config(DEPLOY / "ncc.toml")
    assert cfg.mission.id == "quarry" and cfg.mission.origin_lat_deg == pytest.approx(47.37)
    assert cfg.zenoh.mode == "router" and cfg.store.synchronous == "FULL"
    m = build_mission(cfg, base)
    assert m.origin is not None and m.coverable().any()
    cfg2, _ = load_config(DEPLOY / "ncc.toml", ["mission.id=other", "zenoh.multicast=false"])
    assert (cfg2.mission.id, cfg2.zenoh.multicast) == ("other", False)


def test_bad_config_is_a_clear_error(tmp_path: Path) -> None:
    p = tmp_path / "ncc.toml"
    p.write_text('[mission]\narea = "x.map"\ncolour = "red"\n[store]\npath = "m.sqlite"\n')
    with pytest.raises(ConfigError, match="colour"):
        load_config(p)
    p.write_text('[mission]\narea = "missing.map"\n[store]\npath = "m.sqlite"\n')
    cfg, base = load_config(p)
    with pytest.raises(ConfigError, match="missing.map"):
        build_mission(cfg, base)


def test_mission_state_footprint_cells(tmp_path: Path) -> None:
    m = small_mission()
    with MissionStore(tmp_path / "m.sqlite") as store:
        s = MissionState(m, store)
        assert s.footprint_cells(0.5, 0.5, 1.0) == [(0, 0)]
        assert sorted(s.footprint_cells(1.0, 1.0, 1.0)) == [(0, 0), (0, 1), (1, 0), (1, 1)]
        assert s.footprint_cells(float("nan"), 0.0, 1.0) == []
        assert s.mark_footprint("r", 0.5, 0.5, 1.0, "track") == 1
        assert s.remaining() == len(coverable(m)) - 1
