"""Locomotion contract for the Segway agent: a child process (``sarmesh agent``) driving the RMP 400
simulator (``sim://``: real 0x413 / 0x400-0x407 frames through python-can's socketcand client) and an
observer session here. Pose checks use the agent's telemetry (its wheel-odometry estimate).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import pytest

from sarmesh.agents.common.control.coverage import coverage_fraction
from sarmesh.agents.common.runtime import AgentConfig
from sarmesh.agents.segway.agent import SegwayAgent
from sarmesh.errors import ConfigError, TaskCanceledError, TaskRejectedError
from sarmesh.middleware.registry import Registry, RobotEntry
from sarmesh.middleware.safety import EStopBroadcaster, TeleopPublisher
from sarmesh.middleware.session import Session
from sarmesh.middleware.tasks import TaskClient
from sarmesh.middleware.telemetry import subscribe_telemetry
from sarmesh.procs import ProcessGroup, agent_toml, endpoint, free_port
from sarmesh.schemas import GotoParams, Mode, TaskState, Telemetry
from sarmesh.schemas.geometry import GridSpec
from sarmesh.schemas.tasks import SurveyParams

pytestmark = pytest.mark.integration

ROBOT = "segway-1"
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


@pytest.fixture
def rig(procs: ProcessGroup, mission: str, session_factory: Callable[..., Session]) -> Iterator[Rig]:
    port = free_port()
    cfg = procs.write(
        "segway.toml",
        agent_toml(mission, ROBOT, endpoint(port), [], robot_type="segway", backend="sim://", extra=AGENT_SECTION),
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
    assert frac >= 0.95, frac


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
