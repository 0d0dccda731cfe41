"""Locomotion contract for the Segway agent: a child process (``sarmesh agent``) driving the RMP 400
simulator (``sim://``: real 0x413 / 0x400-0x407 frames through python-can's socketcand client) and an
observer session here. Pose checks use the agent's telemetry (its wheel-odometry estimate).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Literal

import pytest

from sarmesh.agents.common.control.coverage import coverage_fraction
from sarmesh.agents.common.runtime import AgentConfig
from sarmesh.agents.segway.agent import SegwayAgent
from sarmesh.errors import ConfigError, TaskCanceledError, TaskRejectedError
from sarmesh.middleware import keys
from sarmesh.middleware.registry import Registry, RobotEntry
from sarmesh.middleware.safety import EStopBroadcaster, TeleopPublisher
from sarmesh.middleware.session import Session
from sarmesh.middleware.tasks import TaskClient, now_ms
from sarmesh.middleware.telemetry import subscribe_telemetry
from sarmesh.procs import ProcessGroup, agent_toml, endpoint, free_port
from sarmesh.schemas import GotoParams, Mode, TaskState, Telemetry
from sarmesh.schemas.detections import Detection3D
from sarmesh.schemas.geometry import GridSpec
from sarmesh.schemas.ncc import MapLayerSnapshot
from sarmesh.schemas.robot import Health
from sarmesh.schemas.tasks import SurveyParams
from tests.agents.segway.simproc import SimProcess
from tests.detections import detection3d

pytestmark = pytest.mark.integration

ROBOT = "segway-1"
Frame = Literal["mission", "camera"]
AGENT_SECTION = """
[agent]
turn_counts_per_radps = 446.9
track_width_m = 0.70
max_linear_mps = 1.0
max_angular_radps = 1.0
max_accel_mps2 = 0.8
goal_tolerance_m = 0.05
sweep_width_m = 1.0
control_hz = 50
command_timeout_s = 0.5
max_range_m = 50.0
"""


def still(t: Telemetry) -> bool:
    return abs(t.twist.vx_mps) + abs(t.twist.vy_mps) + abs(t.twist.yaw_rate_radps) < 1e-3


@dataclass
class Rig:
    session: Session
    registry: Registry
    client: TaskClient
    track: list[tuple[float, float]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def wait_telemetry(self, pred: Callable[[Telemetry], bool], timeout_s: float = 10.0) -> Telemetry:
        def matches(robots: dict[str, RobotEntry]) -> bool:
            t = robots[ROBOT].telemetry if ROBOT in robots else None
            return t is not None and pred(t)

        assert self.registry.wait_for(matches, timeout_s), f"{ROBOT} never matched: {self.registry.get(ROBOT)}"
        entry = self.registry.get(ROBOT)
        assert entry is not None and entry.telemetry is not None
        return entry.telemetry


@contextmanager
def start_rig(
    procs: ProcessGroup, mission: str, session_factory: Callable[..., Session], backend: str = "sim://"
) -> Iterator[Rig]:
    port = free_port()
    cfg = procs.write(
        "segway.toml",
        agent_toml(mission, ROBOT, endpoint(port), [], robot_type="segway", backend=backend, extra=AGENT_SECTION),
    )
    child = procs.start(ROBOT, ["agent", "--config", str(cfg)])
    child.wait_for("up on", 30.0)
    session = session_factory(connect=(port,))
    registry = Registry(session)
    rig = Rig(session, registry, TaskClient(session, "ncc"))

    def on_telemetry(t: Telemetry, key: str) -> None:
        with rig.lock:
            rig.track.append((t.pose.x_m, t.pose.y_m))

    sub = subscribe_telemetry(session, on_telemetry, ROBOT)
    try:
        assert registry.wait_for(lambda r: ROBOT in r and r[ROBOT].telemetry is not None, 15.0), child.output()
        yield rig
    finally:
        sub.close()
        registry.close()


@pytest.fixture
def rig(procs: ProcessGroup, mission: str, session_factory: Callable[..., Session]) -> Iterator[Rig]:
    with start_rig(procs, mission, session_factory) as r:
        yield r


def test_advertises_config_limits_and_rejects_goals_outside_them(rig: Rig) -> None:
    entry = rig.registry.get(ROBOT)
    assert entry is not None
    d = entry.descriptor
    assert d.model == "segway-rmp400" and d.has("locomotion.goto") and d.has("survey.area") and d.has("estop")
    with pytest.raises(TaskRejectedError, match="exceeds max_range_m 50"):
        rig.client.submit(ROBOT, GotoParams(x_m=80.0, y_m=0.0))
    with pytest.raises(TaskRejectedError, match="exceeds max_speed_mps 1"):
        rig.client.submit(ROBOT, GotoParams(x_m=1.0, y_m=0.0, speed_mps=2.0))
    with pytest.raises(TaskRejectedError, match="below min_tolerance_m 0.05"):
        rig.client.submit(ROBOT, GotoParams(x_m=1.0, y_m=0.0, tolerance_m=0.01))
    square = GridSpec(origin_x_m=0.0, origin_y_m=0.0, cell_size_m=1.0, width=1, height=1)
    with pytest.raises(TaskRejectedError, match="speed 1.5 m/s exceeds survey speed_mps 1"):
        rig.client.submit(ROBOT, SurveyParams(grid=square, cells=((0, 0),), sweep_width_m=1.0, speed_mps=1.5))
    t = rig.wait_telemetry(lambda t: True)
    assert still(t) and math.hypot(t.pose.x_m, t.pose.y_m) < 0.01


def test_goto_reaches_the_point_within_10_cm(rig: Rig) -> None:
    goal = (1.5, 1.0)
    with rig.client.submit(ROBOT, GotoParams(x_m=goal[0], y_m=goal[1], tolerance_m=0.1), timeout_s=30) as h:
        final = h.wait(35)
    assert final.state == TaskState.SUCCEEDED, final
    t = rig.wait_telemetry(lambda t: still(t) and t.mode == Mode.IDLE)
    assert math.hypot(t.pose.x_m - goal[0], t.pose.y_m - goal[1]) <= 0.1, t.pose
    assert t.link_ok and t.faults == () and 0.0 < t.battery_frac <= 1.0


def test_survey_covers_a_free_rectangle(rig: Rig) -> None:
    grid = GridSpec(origin_x_m=0.5, origin_y_m=-1.0, cell_size_m=1.0, width=3, height=2)
    cells = tuple((r, c) for r in range(2) for c in range(3))
    params = SurveyParams(grid=grid, cells=cells, sweep_width_m=1.0, speed_mps=0.8)
    with rig.client.submit(ROBOT, params, timeout_s=40) as h:
        final = h.wait(45)
        covered = {c for s in h.statuses(0.5) for c in s.covered_cells}
    assert final.state == TaskState.SUCCEEDED, final
    assert len(covered & set(cells)) / len(cells) >= 0.98, covered
    rig.wait_telemetry(still)
    with rig.lock:
        track = list(rig.track)
    # The track as seen in 10 Hz telemetry: a sampled polyline, so a little below the planned path's.
    frac = coverage_fraction(track, 1.0, [(0.5, -1.0), (3.5, -1.0), (3.5, 1.0), (0.5, 1.0)])
    assert frac >= 0.98, frac


def test_deadman_stops_after_teleop_stops(rig: Rig) -> None:
    teleop = TeleopPublisher(rig.session, ROBOT, "operator")
    stop = threading.Event()

    def drive() -> None:
        while not stop.wait(0.1):
            teleop.send(0.5, 0.0)

    driver = threading.Thread(target=drive, name="test-teleop", daemon=True)
    driver.start()
    try:
        moving = rig.wait_telemetry(lambda t: t.mode == Mode.TELEOP and t.twist.vx_mps > 0.3)
    finally:
        stop.set()
        driver.join()
    stopped = rig.wait_telemetry(lambda t: still(t) and t.mode == Mode.IDLE)
    assert stopped.pose.x_m > moving.pose.x_m
    teleop.close()
    # A deadman stop is a halt, not an e-stop: the robot takes new work at once.
    goal = GotoParams(x_m=stopped.pose.x_m - 0.5, y_m=stopped.pose.y_m, tolerance_m=0.1)
    with rig.client.submit(ROBOT, goal, timeout_s=30) as h:
        assert h.wait(35).state == TaskState.SUCCEEDED


def test_estop_stops_cancels_and_recovers(rig: Rig) -> None:
    estop = EStopBroadcaster(rig.session, "operator", repeat_s=0.5)
    try:
        with rig.client.submit(ROBOT, GotoParams(x_m=20.0, y_m=0.0), timeout_s=60) as h:
            rig.wait_telemetry(lambda t: t.mode == Mode.EXECUTING and t.twist.vx_mps > 0.5)
            estop.engage(reason="person in path")
            with pytest.raises(TaskCanceledError, match="e-stop"):
                h.wait(10)
        t = rig.wait_telemetry(lambda t: t.mode == Mode.ESTOPPED and still(t))
        assert t.pose.x_m < 19.0
        with pytest.raises(TaskRejectedError, match="e-stop engaged"):
            rig.client.submit(ROBOT, GotoParams(x_m=0.0, y_m=0.0))
        estop.release(reason="clear")
        rig.wait_telemetry(lambda t: t.mode == Mode.IDLE)
        with rig.client.submit(ROBOT, GotoParams(x_m=t.pose.x_m, y_m=0.5, tolerance_m=0.1), timeout_s=30) as h2:
            assert h2.wait(35).state == TaskState.SUCCEEDED
    finally:
        estop.close()


@pytest.mark.parametrize(
    "agent",
    [
        {"max_linear_mps": 1.0, "max_linear_mpss": 2.0},
        {"max_linear_mps": -1.0},
        {"turn_counts_per_radps": 0.0},
        {"battery_full_v": 60.0, "battery_empty_v": 70.0},
        {"control_hz": "fast"},
    ],
)
def test_bad_agent_section_is_a_config_error(agent: dict[str, object]) -> None:
    cfg = AgentConfig.model_validate({"robot": {"id": ROBOT, "type": "segway", "backend": "sim://"}, "agent": agent})
    with pytest.raises(ConfigError, match=r"segway \[agent\]"):
        SegwayAgent.from_config(cfg)


def test_unknown_backend_scheme_is_a_config_error() -> None:
    cfg = AgentConfig.model_validate({"robot": {"id": ROBOT, "type": "segway", "backend": "mavlink://x"}})
    with pytest.raises(ConfigError, match="scheme must be one of"):
        SegwayAgent.from_config(cfg)


def obstacle(robot: str, ident: str, x: float, y: float, frame: Frame = "mission") -> Detection3D:
    cov = (0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.01)
    return detection3d(
        ident,
        x,
        y,
        robot,
        kind="obstacle",
        label="rubble",
        confidence=0.9,
        frame=frame,
        seq=0,
        covariance_m2=cov,
        sensor="camera.stereo",
    )


def clearance_to_box(p: tuple[float, float], lo: tuple[float, float], hi: tuple[float, float]) -> float:
    dx = max(lo[0] - p[0], 0.0, p[0] - hi[0])
    dy = max(lo[1] - p[1], 0.0, p[1] - hi[1])
    return math.hypot(dx, dy)


def test_goes_around_obstacles_from_vision_and_the_map(rig: Rig, mission: str) -> None:
    # Robot radius 0.40 + margin 0.15: the centre must stay 0.55 m from every obstacle.
    margin = 0.55
    rock = (1.2, 0.05)
    box_lo, box_hi = (2.6, -0.2), (2.8, 0.0)  # one occupied 0.2 m cell of the NCC's occupancy layer
    goal = (4.0, 0.0)
    rig.session.put(keys.detections(mission, "vision-1", "obstacle"), obstacle("vision-1", "d1", *rock))
    # Garbage and out-of-frame input is ignored: a camera-frame "obstacle" on the goal would block it.
    rig.session.put(keys.detections(mission, "vision-1", "obstacle"), obstacle("vision-1", "d2", *goal, "camera"))
    rig.session.zenoh.put(keys.map_layer(mission, "occupancy"), b"\x93garbage")
    grid = GridSpec(origin_x_m=2.0, origin_y_m=-1.0, cell_size_m=0.2, width=10, height=10)
    cells = bytearray(100)
    cells[4 * 10 + 3] = 100  # row 4, col 3: [2.6, 2.8] x [-0.2, 0.0]
    snap = MapLayerSnapshot(layer="occupancy", version=1, stamp_ms=now_ms(), grid=grid, dtype="int8", data=bytes(cells))
    rig.session.put(keys.map_layer(mission, "occupancy"), snap)
    with rig.client.submit(ROBOT, GotoParams(x_m=goal[0], y_m=goal[1], tolerance_m=0.1), timeout_s=40) as h:
        final = h.wait(45)
    assert final.state == TaskState.SUCCEEDED, final
    t = rig.wait_telemetry(lambda t: still(t) and t.mode == Mode.IDLE)
    assert math.hypot(t.pose.x_m - goal[0], t.pose.y_m - goal[1]) <= 0.1, t.pose
    with rig.lock:
        track = list(rig.track)
    assert max(abs(y) for _, y in track) > 0.4, "never left the straight line: obstacles were not seen"
    assert min(math.dist(p, rock) for p in track) >= margin, min(math.dist(p, rock) for p in track)
    assert min(clearance_to_box(p, box_lo, box_hi) for p in track) >= margin


@pytest.fixture
def sim() -> Iterator[SimProcess]:
    proc = SimProcess()
    try:
        yield proc
    finally:
        proc.close()


def test_recovers_after_a_bus_off(
    sim: SimProcess, procs: ProcessGroup, mission: str, session_factory: Callable[..., Session]
) -> None:
    with start_rig(procs, mission, session_factory, backend=sim.url()) as rig:
        rig.wait_telemetry(lambda t: t.link_ok and t.faults == ())
        assert sim.control("busoff can0")["bus_off_clients"] == 1
        fault = rig.wait_telemetry(lambda t: "link.bus_off" in t.faults)
        assert fault.health != Health.OK
        rig.wait_telemetry(lambda t: t.link_ok and t.faults == () and t.health == Health.OK)
        start = rig.wait_telemetry(still)
        goal = (start.pose.x_m + 1.0, start.pose.y_m + 0.5)
        with rig.client.submit(ROBOT, GotoParams(x_m=goal[0], y_m=goal[1], tolerance_m=0.1), timeout_s=30) as h:
            assert h.wait(35).state == TaskState.SUCCEEDED
        t = rig.wait_telemetry(lambda t: still(t) and t.mode == Mode.IDLE)
        assert math.hypot(t.pose.x_m - goal[0], t.pose.y_m - goal[1]) <= 0.1, t.pose
        # Odometry carried on across the reopen (software offset): the simulator's ground truth agrees.
        truth = sim.control("state")["can0"]
        assert math.hypot(truth["x_m"] - goal[0], truth["y_m"] - goal[1]) <= 0.15, truth
