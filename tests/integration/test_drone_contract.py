"""Flight contract for the drone agent: ``sarmesh agent`` child processes flying the ArduCopter-like
simulator over real MAVLink (in-process ``sim://`` behind loopback UDP, or a separate
``sarmesh sim drone`` process where the test must kill the autopilot or drain its battery), and an
observer session here.

Positions come from the agent's telemetry (mission-frame ENU converted from the autopilot's WGS84).
The simulator runs ArduCopter's own speed parameters turned up, so the whole file stays short.
"""

from __future__ import annotations

import contextlib
import math
import re
import socket
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import pytest

from sarmesh.agents.common.control.coverage import coverage_fraction
from sarmesh.agents.common.runtime import AgentConfig
from sarmesh.agents.drone.agent import DroneAgent, DroneAgentConfig
from sarmesh.agents.drone.link import MavlinkLink
from sarmesh.errors import ConfigError, TaskCanceledError, TaskFailedError, TaskRejectedError
from sarmesh.geo import GeoOrigin, enu_from_wgs84, wgs84_from_enu
from sarmesh.middleware import keys
from sarmesh.middleware.registry import Registry, RobotEntry
from sarmesh.middleware.safety import EStopBroadcaster, TeleopPublisher
from sarmesh.middleware.session import Session, open_session
from sarmesh.middleware.tasks import TaskClient
from sarmesh.middleware.telemetry import subscribe_telemetry
from sarmesh.procs import Child, ProcessGroup, agent_toml, endpoint, free_port
from sarmesh.schemas import GotoParams, Mode, TaskState, Telemetry
from sarmesh.schemas.geometry import GridSpec, Polygon
from sarmesh.schemas.robot import EStopCapability, PayloadCapability, Platform
from sarmesh.schemas.tasks import CaptureParams, DropParams, ReturnHomeParams, SurveyParams, TakeoffParams
from tests.conftest import loopback

pytestmark = pytest.mark.integration

ROBOT = "drone-1"
HOME = GeoOrigin(-35.363261, 149.165230, 584.0)
# The mission origin sits 40 m west and 25 m south of the launch point, so frame conversion is exercised.
_olat, _olon, _ = wgs84_from_enu(HOME, -40.0, -25.0, 0.0)
ORIGIN = GeoOrigin(_olat, _olon, HOME.alt_m)
HOME_XY = enu_from_wgs84(ORIGIN, HOME.lat_deg, HOME.lon_deg, HOME.alt_m)[:2]

# ArduCopter's parameters with larger values: fast, but flown by the same controllers.
FAST = {
    "WPNAV_SPEED": 2000,
    "WPNAV_SPEED_UP": 1000,
    "WPNAV_SPEED_DN": 1000,
    "WPNAV_ACCEL": 2000,
    "LAND_SPEED": 200,
    "LAND_ALT_LOW": 100,
    "RTL_LOIT_TIME": 0,
    "RTL_ALT": 1000,
    "PSC_POSXY_P": 4.0,
    "PSC_POSZ_P": 4.0,
}
HFOV_DEG = 69.0
AGENT_SECTION = f"""
[agent]
link_timeout_s = 1.5
connect_timeout_s = 15.0
max_speed_mps = 20.0
max_climb_mps = 10.0
goal_tolerance_m = 0.3
camera_hfov_deg = {HFOV_DEG}
sweep_overlap_frac = 0.2
survey_altitude_m = 10.0
estop_action = "brake_hold"
return_reserve_frac = 0.25
payload_count = 2
payload_max_altitude_m = 8.0
payload_max_speed_mps = 1.0
"""


def sim_url(**query: object) -> str:
    params = {**FAST, **{k.removeprefix("param_"): v for k, v in query.items() if k.startswith("param_")}}
    parts = [f"home={HOME.lat_deg},{HOME.lon_deg},{HOME.alt_m}", "gps_lock_s=0.3"]
    parts += [f"{k}={v}" for k, v in query.items() if not k.startswith("param_")]
    parts += [f"param.{k}={v}" for k, v in params.items()]
    return "sim://?" + "&".join(parts)


def footprint(alt_m: float) -> float:
    return 2.0 * alt_m * math.tan(math.radians(HFOV_DEG) / 2.0)


def speed(t: Telemetry) -> float:
    return math.sqrt(t.twist.vx_mps**2 + t.twist.vy_mps**2 + t.twist.vz_mps**2)


@dataclass
class Rig:
    child: Child
    session: Session
    registry: Registry
    client: TaskClient
    port: int
    track: list[tuple[float, float, float]] = field(default_factory=list)
    modes: list[Mode] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def wait_telemetry(self, pred: Callable[[Telemetry], bool], timeout_s: float = 15.0) -> Telemetry:
        def matches(robots: dict[str, RobotEntry]) -> bool:
            t = robots[ROBOT].telemetry if ROBOT in robots else None
            return t is not None and pred(t)

        assert self.registry.wait_for(matches, timeout_s), f"never matched: {self.registry.get(ROBOT)}"
        entry = self.registry.get(ROBOT)
        assert entry is not None and entry.telemetry is not None
        return entry.telemetry

    def recorded(self) -> tuple[list[tuple[float, float, float]], list[Mode]]:
        with self.lock:
            track, modes = list(self.track), list(self.modes)
            self.track.clear()
            self.modes.clear()
        return track, modes


@contextlib.contextmanager
def open_rig(procs: ProcessGroup, mission: str, backend: str, extra: str = AGENT_SECTION) -> Iterator[Rig]:
    """An agent child on its own router port, an observer router connected to it, telemetry recorded."""
    port = free_port()
    text = agent_toml(mission, ROBOT, endpoint(port), [], robot_type="drone", backend=backend, extra=extra)
    text = text.replace(
        f'[mission]\nid = "{mission}"\n',
        f'[mission]\nid = "{mission}"\norigin_lat_deg = {ORIGIN.lat_deg!r}\norigin_lon_deg = {ORIGIN.lon_deg!r}\n'
        f"origin_alt_m = {ORIGIN.alt_m!r}\n",
    )
    cfg = procs.write(f"{ROBOT}-{port}.toml", text)
    child = procs.start(ROBOT, ["agent", "--config", str(cfg)])
    child.wait_for("up on", 30.0)
    session = open_session(loopback(free_port(), (port,)), mission)
    registry = Registry(session)
    rig = Rig(child, session, registry, TaskClient(session, "ncc"), port)

    def on_telemetry(t: Telemetry, key: str) -> None:
        with rig.lock:
            rig.track.append((t.pose.x_m, t.pose.y_m, t.pose.z_m))
            rig.modes.append(t.mode)

    sub = subscribe_telemetry(session, on_telemetry, ROBOT)
    try:
        assert registry.wait_for(lambda r: ROBOT in r and r[ROBOT].telemetry is not None, 15.0), child.output()
        yield rig
    finally:
        sub.close()
        registry.close()
        session.close()


@pytest.fixture(scope="module")
def flight() -> Iterator[Rig]:
    """One drone for the flight sequence (take off, goto, survey, camera, e-stop, return home)."""
    import uuid

    with ProcessGroup() as procs, open_rig(procs, f"t{uuid.uuid4().hex[:10]}", sim_url(param_GRIP_ENABLE=1)) as rig:
        yield rig


def ready(t: Telemetry) -> bool:
    return t.link_ok and t.faults == () and t.battery_frac > 0.9


def test_descriptor_and_telemetry_in_the_mission_frame(flight: Rig) -> None:
    entry = flight.registry.get(ROBOT)
    assert entry is not None
    d = entry.descriptor
    assert d.platform == Platform.AIR and d.model == "arducopter"
    for cap in ("flight", "locomotion.goto", "locomotion.velocity", "survey.area", "camera.mono", "estop"):
        assert d.has(cap), cap
    assert d.capability("payload.drop") == PayloadCapability(count=2)
    assert d.capability("estop") == EStopCapability(action="brake_hold")
    survey = d.capability("survey.area")
    assert survey is not None and survey.name == "survey.area"
    assert survey.sweep_width_m == pytest.approx(0.8 * footprint(10.0))
    t = flight.wait_telemetry(ready)
    assert math.dist((t.pose.x_m, t.pose.y_m), HOME_XY) < 0.05 and abs(t.pose.z_m) < 0.05, t.pose
    assert t.mode == Mode.IDLE and t.health.value == "ok"
    with pytest.raises(TaskRejectedError, match="exceeds max_altitude_m"):
        flight.client.submit(ROBOT, TakeoffParams(altitude_m=500.0))
    far = Polygon(vertices_m=((5000.0, 0.0), (5100.0, 0.0), (5100.0, 100.0)))
    with pytest.raises(TaskRejectedError, match="beyond max_range_m 2000"):
        flight.client.submit(ROBOT, SurveyParams(polygon=far, sweep_width_m=10.0))
    with pytest.raises(TaskRejectedError, match=r"altitude 1 m outside \[2, 120\]"):
        flight.client.submit(ROBOT, GotoParams(x_m=HOME_XY[0], y_m=HOME_XY[1], z_m=1.0, tolerance_m=1.0))


def airborne(rig: Rig, alt_m: float = 10.0) -> None:
    """Precondition for tests that fly: in the air (a take-off if an earlier test left it landed)."""
    # The autopilot may still be acquiring a 3D fix (sim start, or after a reboot in an earlier test).
    t = rig.wait_telemetry(lambda t: not any("GPS" in f for f in t.faults))
    if t.pose.z_m < 1.0:
        with rig.client.submit(ROBOT, TakeoffParams(altitude_m=alt_m), timeout_s=30) as h:
            assert h.wait(35).state == TaskState.SUCCEEDED


def test_takeoff_to_10_m(flight: Rig) -> None:
    with flight.client.submit(ROBOT, TakeoffParams(altitude_m=10.0), timeout_s=30) as h:
        final = h.wait(35)
    assert final.state == TaskState.SUCCEEDED, final
    t = flight.wait_telemetry(lambda t: speed(t) < 0.3)
    assert abs(t.pose.z_m - 10.0) <= 0.5, t.pose
    assert math.dist((t.pose.x_m, t.pose.y_m), HOME_XY) < 0.5, t.pose


def test_survey_covers_the_polygon_with_the_camera_footprint(flight: Rig) -> None:
    airborne(flight)
    alt = 8.0
    x0, y0 = HOME_XY[0] + 2.0, HOME_XY[1] + 2.0
    square = ((x0, y0), (x0 + 20.0, y0), (x0 + 20.0, y0 + 12.0), (x0, y0 + 12.0))
    params = SurveyParams(polygon=Polygon(vertices_m=square), sweep_width_m=50.0, altitude_m=alt)
    flight.recorded()
    # The NCC that assigns it becomes unreachable at once; the drone flies the whole survey anyway and
    # an observer re-attaches later by resubmitting the same task id (an idempotent duplicate).
    ncc = open_session(loopback(free_port(), (flight.port,)), flight.session.mission)
    try:
        with Registry(ncc) as ncc_view:
            assert ncc_view.wait_for(lambda r: ROBOT in r, 10.0)  # routed: the robot's queryables are reachable
        with TaskClient(ncc, "ncc").submit(ROBOT, params, timeout_s=60) as first:
            task_id = first.task_id
    finally:
        ncc.close()
    with flight.client.submit(ROBOT, params, task_id=task_id, timeout_s=60) as h:
        assert h.ack is not None and h.ack.duplicate
        final = h.wait(65)
        messages = [s.message for s in h.statuses(0.2)]
    assert final.state == TaskState.SUCCEEDED, final
    track, _ = flight.recorded()
    at_alt = [(x, y) for x, y, z in track if abs(z - alt) < 0.5]
    frac = coverage_fraction(at_alt, footprint(alt), list(square))
    assert frac >= 0.98, (frac, messages[-3:])
    assert any("of the polygon under the camera" in m for m in messages), messages


def test_survey_of_grid_cells_reports_each_covered_cell_once(flight: Rig) -> None:
    airborne(flight)
    t = flight.wait_telemetry(lambda t: True)
    grid = GridSpec(origin_x_m=t.pose.x_m - 2.0, origin_y_m=t.pose.y_m - 4.0, cell_size_m=4.0, width=4, height=2)
    cells = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (1, 3))
    params = SurveyParams(grid=grid, cells=cells, sweep_width_m=50.0, altitude_m=8.0)
    with flight.client.submit(ROBOT, params, timeout_s=60) as h:
        final = h.wait(65)
        covered = [c for s in h.statuses(0.2) for c in s.covered_cells]
    assert final.state == TaskState.SUCCEEDED, final
    assert sorted(covered) == sorted(cells), covered


def test_a_newer_survey_preempts_the_running_one_and_flies(flight: Rig) -> None:
    """What the NCC does on every re-plan: the new assignment replaces the old one mid-flight."""
    airborne(flight)
    t = flight.wait_telemetry(lambda t: True)
    grid = GridSpec(origin_x_m=t.pose.x_m - 8.0, origin_y_m=t.pose.y_m - 8.0, cell_size_m=4.0, width=4, height=4)
    old = SurveyParams(grid=grid, cells=tuple((r, c) for r in range(4) for c in range(4)), sweep_width_m=50.0)
    new = SurveyParams(grid=grid, cells=((0, 0), (0, 1)), sweep_width_m=50.0, assignment_version=2)
    with flight.client.submit(ROBOT, old, timeout_s=60) as first:
        flight.wait_telemetry(lambda t: speed(t) > 1.0)
        with flight.client.submit(ROBOT, new, timeout_s=60) as second:
            with pytest.raises(TaskCanceledError, match="preempted"):
                first.wait(10)
            assert second.wait(65).state == TaskState.SUCCEEDED


def test_goto_reaches_a_point_within_1_m(flight: Rig) -> None:
    airborne(flight)
    t = flight.wait_telemetry(lambda t: True)
    goal = (t.pose.x_m + 12.0, t.pose.y_m - 9.0, 12.0)
    params = GotoParams(x_m=goal[0], y_m=goal[1], z_m=goal[2], tolerance_m=1.0)
    with flight.client.submit(ROBOT, params, timeout_s=30) as h:
        final = h.wait(35)
    assert final.state == TaskState.SUCCEEDED, final
    t = flight.wait_telemetry(lambda t: speed(t) < 0.2)
    assert math.dist((t.pose.x_m, t.pose.y_m, t.pose.z_m), goal) <= 1.0, t.pose


def test_teleop_flies_along_the_heading_and_the_deadman_brakes(flight: Rig) -> None:
    airborne(flight)
    start = flight.wait_telemetry(lambda t: speed(t) < 0.3)
    teleop = TeleopPublisher(flight.session, ROBOT, "operator")
    stop = threading.Event()

    def drive() -> None:
        while not stop.wait(0.1):
            teleop.send(4.0, 0.0, 1.0)

    driver = threading.Thread(target=drive, name="test-teleop", daemon=True)
    driver.start()
    try:
        moving = flight.wait_telemetry(lambda t: t.mode == Mode.TELEOP and speed(t) > 3.0)
    finally:
        stop.set()
        driver.join()
        teleop.close()
    # Forward is the heading (yaw CCW from east) and climb is up.
    heading = math.atan2(moving.twist.vy_mps, moving.twist.vx_mps)
    assert abs(math.atan2(math.sin(heading - moving.pose.yaw_rad), math.cos(heading - moving.pose.yaw_rad))) < 0.2
    assert moving.twist.vz_mps > 0.5
    held = flight.wait_telemetry(lambda t: t.mode == Mode.IDLE and t.note.startswith("BRAKE") and speed(t) < 0.1)
    assert math.dist((held.pose.x_m, held.pose.y_m), (start.pose.x_m, start.pose.y_m)) > 1.0
    assert held.pose.z_m > start.pose.z_m


def test_camera_capture_tags_images_with_the_mission_position(flight: Rig) -> None:
    with flight.client.submit(ROBOT, CaptureParams(camera="camera.mono", count=2, interval_s=0.1), timeout_s=20) as h:
        final = h.wait(25)
        messages = [s.message for s in h.statuses(0.2)]
    assert final.state == TaskState.SUCCEEDED, final
    images = [m for m in messages if re.match(r"image \d+ at \(", m)]
    assert len(images) == 2, messages
    t = flight.wait_telemetry(lambda t: True)
    for m in images:
        x, y, z = (float(v) for v in m.split("(", 1)[1].split(")", 1)[0].split(","))
        assert math.dist((x, y, z), (t.pose.x_m, t.pose.y_m, t.pose.z_m)) < 1.0, (m, t.pose)


def test_payload_drop_only_low_and_slow_then_counts_down_to_empty(flight: Rig) -> None:
    airborne(flight)  # 10 m: above payload_max_altitude_m 8
    too_high = pytest.raises(TaskFailedError, match="higher than payload_max_altitude_m 8: descend first")
    with flight.client.submit(ROBOT, DropParams(), timeout_s=10) as h, too_high:
        h.wait(15)
    here = flight.wait_telemetry(lambda t: True)
    low = GotoParams(x_m=here.pose.x_m + 3.0, y_m=here.pose.y_m, z_m=5.0, tolerance_m=0.3)
    with flight.client.submit(ROBOT, low, timeout_s=30) as h:
        assert h.wait(35).state == TaskState.SUCCEEDED
    hover = flight.wait_telemetry(lambda t: speed(t) < 0.3)
    released = []
    for _ in range(2):  # the refused drop above did not use a payload
        with flight.client.submit(ROBOT, DropParams(), timeout_s=10) as h:
            final = h.wait(15)
            messages = [s.message for s in h.statuses(0.2)]
        assert final.state == TaskState.SUCCEEDED, (final, messages)
        released += [m for m in messages if m.startswith("payload ")]
    assert released[0].startswith("payload 1/2 released at (") and released[-1].endswith("; 0 left"), released
    # The autopilot's own word that the gripper opened, and the place in the mission frame.
    assert all("(Gripper load released)" in m for m in released), released
    x, y = (float(v) for v in released[0].split("(", 1)[1].split(")", 1)[0].split(","))
    assert math.dist((x, y), (hover.pose.x_m, hover.pose.y_m)) < 0.5, (released[0], hover.pose)
    with pytest.raises(TaskRejectedError, match=r"no payload left on board \(all 2 released\)"):
        flight.client.submit(ROBOT, DropParams())
    # Back to 10 m, where the next test expects the drone.
    back = GotoParams(x_m=hover.pose.x_m, y_m=hover.pose.y_m, z_m=10.0, tolerance_m=0.3)
    with flight.client.submit(ROBOT, back, timeout_s=30) as h:
        assert h.wait(35).state == TaskState.SUCCEEDED


def test_estop_brakes_and_holds_and_cancels_the_task(flight: Rig) -> None:
    airborne(flight)
    estop = EStopBroadcaster(flight.session, "operator", repeat_s=0.5)
    try:
        far = GotoParams(x_m=HOME_XY[0] + 200.0, y_m=HOME_XY[1], z_m=10.0, tolerance_m=1.0)
        with flight.client.submit(ROBOT, far, timeout_s=60) as h:
            flight.wait_telemetry(lambda t: t.mode == Mode.EXECUTING and speed(t) > 5.0)
            estop.engage(reason="person below")
            with pytest.raises(TaskCanceledError, match="e-stop"):
                h.wait(10)
        held = flight.wait_telemetry(lambda t: t.mode == Mode.ESTOPPED and speed(t) < 0.1)
        assert held.note.startswith("BRAKE") and held.pose.z_m > 8.0, held
        assert held.pose.x_m < HOME_XY[0] + 150.0
        with pytest.raises(TaskRejectedError, match="e-stop engaged"):
            flight.client.submit(ROBOT, GotoParams(x_m=0.0, y_m=0.0, tolerance_m=1.0))
        estop.release(reason="clear")
        after = flight.wait_telemetry(lambda t: t.mode == Mode.IDLE)
        assert math.dist((after.pose.x_m, after.pose.y_m), (held.pose.x_m, held.pose.y_m)) < 0.5
    finally:
        estop.close()


def test_return_home_flies_back_and_lands(flight: Rig) -> None:
    airborne(flight)
    flight.recorded()
    with flight.client.submit(ROBOT, ReturnHomeParams(), timeout_s=60) as h:
        final = h.wait(65)
    assert final.state == TaskState.SUCCEEDED, final
    t = flight.wait_telemetry(lambda t: t.mode == Mode.IDLE and speed(t) < 0.05)
    _, modes = flight.recorded()
    assert Mode.RETURNING in modes
    assert math.dist((t.pose.x_m, t.pose.y_m), HOME_XY) < 1.0 and t.pose.z_m < 0.2, t.pose
    assert "disarmed" in t.note


def test_garbage_from_zenoh_neither_crashes_nor_moves_the_drone(flight: Rig) -> None:
    before = flight.wait_telemetry(lambda t: "disarmed" in t.note)
    mission = flight.session.mission
    z = flight.session.zenoh
    for key in (keys.teleop(mission, ROBOT), keys.estop(mission)):
        z.put(key, b"\xc1\x00garbage")
        z.put(key, b"\x81\xa4kind\xa5boom")  # msgpack, but not a valid message
    replies = list(z.get(keys.tasks(mission, ROBOT), payload=b"\xff\xfe", timeout=5.0))
    assert replies and all(r.err is not None for r in replies)
    after = flight.wait_telemetry(lambda t: t.seq > before.seq + 5)
    assert after.mode == Mode.IDLE and after.link_ok and "disarmed" in after.note
    assert (
        math.dist((after.pose.x_m, after.pose.y_m, after.pose.z_m), (before.pose.x_m, before.pose.y_m, before.pose.z_m))
        < 0.05
    )
    with flight.client.submit(ROBOT, CaptureParams(camera="camera.mono"), timeout_s=10) as h:
        assert h.wait(15).state == TaskState.SUCCEEDED  # still serving tasks


def test_prearm_failure_refuses_takeoff_with_the_autopilot_reason(procs: ProcessGroup, mission: str) -> None:
    backend = sim_url(prearm_fail="Compass not calibrated")
    with open_rig(procs, mission, backend) as rig:
        rig.wait_telemetry(lambda t: "pre-arm checks failing" in t.faults and "no 3D GPS fix" not in t.faults)
        h = rig.client.submit(ROBOT, TakeoffParams(altitude_m=10.0), timeout_s=20)
        with h, pytest.raises(TaskFailedError, match="PreArm: Compass not calibrated"):
            h.wait(25)
        with pytest.raises(TaskRejectedError, match="PreArm: Compass not calibrated"):
            rig.client.submit(ROBOT, TakeoffParams(altitude_m=10.0))
        t = rig.wait_telemetry(lambda t: "PreArm: Compass not calibrated" in t.faults)
        assert t.pose.z_m < 0.05 and "disarmed" in t.note, t


def start_sim(procs: ProcessGroup, name: str, port: int) -> Child:
    """``sarmesh sim drone`` on a fixed loopback UDP port (so a restart comes back on the same one)."""
    argv = ["sim", "drone", "--port", str(port), "--gps-lock-s", "0.3"]
    argv.append(f"--home={HOME.lat_deg},{HOME.lon_deg},{HOME.alt_m}")
    for pname, value in FAST.items():
        argv += ["--param", f"{pname}={value}"]
    sim = procs.start(name, argv)
    sim.wait_for("udp=", 20.0)
    return sim


def test_battery_reserve_fails_the_task_and_returns_home_to_land(procs: ProcessGroup, mission: str) -> None:
    port = free_port(socket.SOCK_DGRAM)
    start_sim(procs, "sim", port)
    with open_rig(procs, mission, f"udp://127.0.0.1:{port}") as rig:
        rig.wait_telemetry(lambda t: t.link_ok and t.faults == ())
        far = GotoParams(x_m=HOME_XY[0] + 400.0, y_m=HOME_XY[1] + 100.0, z_m=10.0, tolerance_m=1.0)
        # A second ground station (not the agent's GCS id) drains the simulated pack to 25 % mid-flight.
        with MavlinkLink(f"udp://127.0.0.1:{port}", source_system=254) as gcs:
            gcs.wait_connected(10.0)
            h = rig.client.submit(ROBOT, far, timeout_s=60)
            rig.wait_telemetry(lambda t: t.mode == Mode.EXECUTING and t.pose.z_m > 9.0)
            gcs.set_param("SIM_BATT_REM", 25.0)
        with h, pytest.raises(TaskFailedError, match="reserve: returning home"):
            h.wait(30)
        rig.wait_telemetry(lambda t: t.mode == Mode.RETURNING)
        t = rig.wait_telemetry(lambda t: t.mode != Mode.RETURNING and "disarmed" in t.note, 40.0)
        assert math.dist((t.pose.x_m, t.pose.y_m), HOME_XY) < 1.5 and t.pose.z_m < 0.2, t.pose
        assert t.battery_frac <= 0.25
        with pytest.raises(TaskRejectedError, match="reserve"):
            rig.client.submit(ROBOT, TakeoffParams(altitude_m=5.0))


def test_autopilot_link_loss_and_recovery_then_a_landing_estop(procs: ProcessGroup, mission: str) -> None:
    """Kill and restart the autopilot; the agent reports the loss, rewrites the failsafes, flies again.
    This agent is configured with ``estop_action = "land"`` (one process for both, to keep the file short)."""
    port = free_port(socket.SOCK_DGRAM)
    sim = start_sim(procs, "sim", port)
    landing = AGENT_SECTION.replace('estop_action = "brake_hold"', 'estop_action = "land"')
    with open_rig(procs, mission, f"udp://127.0.0.1:{port}", landing) as rig:
        rig.wait_telemetry(lambda t: t.link_ok and t.faults == ())
        sim.kill()
        lost = rig.wait_telemetry(lambda t: not t.link_ok)
        assert lost.mode == Mode.FAULT and "autopilot link lost" in lost.faults
        with pytest.raises(TaskRejectedError, match="autopilot link down"):
            rig.client.submit(ROBOT, TakeoffParams(altitude_m=5.0))
        start_sim(procs, "sim-again", port)
        # The restarted autopilot needs its GPS fix again (the link's last GPS report is the old one's).
        with MavlinkLink(f"udp://127.0.0.1:{port}", source_system=254) as gcs:
            gcs.wait_for(lambda s: s.gps_ok and s.home is not None, 10.0, "GPS fix after restart")
        rig.wait_telemetry(lambda t: t.link_ok and t.faults == (), 20.0)
        assert rig.child.output().count("failsafes written") >= 2, rig.child.output()
        with rig.client.submit(ROBOT, TakeoffParams(altitude_m=3.0), timeout_s=20) as h:
            assert h.wait(25).state == TaskState.SUCCEEDED
        entry = rig.registry.get(ROBOT)
        assert entry is not None and entry.descriptor.capability("estop") == EStopCapability(action="land")
        estop = EStopBroadcaster(rig.session, "operator", repeat_s=0.5)
        try:
            estop.engage(ROBOT, reason="land now")
            down = rig.wait_telemetry(lambda t: t.mode == Mode.ESTOPPED and t.note == "LAND disarmed", 20.0)
            assert down.pose.z_m < 0.2, down.pose
        finally:
            estop.close()
        assert rig.child.stop() == 0  # before the simulator, so its last brake command gets an answer


@pytest.mark.parametrize(
    "agent",
    [
        {"max_speed_mps": 5.0, "max_sped_mps": 2.0},
        {"max_speed_mps": -1.0},
        {"estop_action": "explode"},
        {"min_altitude_m": 50.0, "max_altitude_m": 40.0},
        {"return_reserve_frac": 1.5},
        {"battery_low_volt": 10.0, "battery_critical_volt": 10.5},
        {"camera_hfov_deg": "wide"},
    ],
)
def test_bad_agent_section_is_a_config_error(agent: dict[str, object]) -> None:
    cfg = AgentConfig.model_validate({"robot": {"id": ROBOT, "type": "drone", "backend": "sim://"}, "agent": agent})
    with pytest.raises(ConfigError, match=r"drone \[agent\]"):
        DroneAgent.from_config(cfg)


def test_unknown_backend_scheme_is_a_config_error() -> None:
    cfg = AgentConfig.model_validate({"robot": {"id": ROBOT, "type": "drone", "backend": "socketcan://can0"}})
    with pytest.raises(ConfigError, match="scheme must be one of"):
        DroneAgent.from_config(cfg)


def test_defaults_write_sar_failsafes() -> None:
    params = DroneAgentConfig().failsafes().params()
    assert params["FS_GCS_ENABLE"] == 1 and params["BATT_FS_LOW_ACT"] == 2 and params["BATT_FS_CRT_ACT"] == 1
    assert params["SYSID_MYGCS"] == 255
