"""Multi-process: kinematic agents in their own processes, an observer session here, loopback only.

Covers join/leave (killed and frozen), the task lifecycle end to end, cancel, reject, duplicate ids,
e-stop, the teleop deadman, and garbage on every key.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest

from sarmesh.errors import TaskCanceledError, TaskRejectedError
from sarmesh.middleware import keys
from sarmesh.middleware.registry import FleetEvent, FleetEventKind, Registry, RobotEntry
from sarmesh.middleware.safety import EStopBroadcaster, TeleopPublisher
from sarmesh.middleware.session import Session
from sarmesh.middleware.tasks import TaskClient
from sarmesh.procs import Child, ProcessGroup, agent_toml, endpoint, free_port
from sarmesh.schemas import GotoParams, Mode, TaskState, Telemetry
from sarmesh.schemas.tasks import VelocityParams

pytestmark = pytest.mark.integration


@dataclass
class Fleet:
    session: Session
    registry: Registry
    client: TaskClient
    agents: dict[str, Child]
    ports: dict[str, int]
    events: list[FleetEvent]
    cond: threading.Condition

    def telemetry(self, robot_id: str) -> Telemetry:
        entry = self.registry.get(robot_id)
        assert entry is not None and entry.telemetry is not None
        return entry.telemetry

    def wait_telemetry(self, robot_id: str, pred: Callable[[Telemetry], bool], timeout_s: float = 10.0) -> Telemetry:
        def matches(robots: dict[str, RobotEntry]) -> bool:
            t = robots[robot_id].telemetry if robot_id in robots else None
            return t is not None and pred(t)

        assert self.registry.wait_for(matches, timeout_s), f"{robot_id} never matched: {self.registry.get(robot_id)}"
        return self.telemetry(robot_id)

    def wait_event(self, kind: FleetEventKind, robot_id: str, timeout_s: float) -> FleetEvent:
        with self.cond:
            ok = self.cond.wait_for(
                lambda: any(e.kind == kind and e.robot_id == robot_id for e in self.events), timeout_s
            )
        assert ok, f"no {kind} event for {robot_id} within {timeout_s} s: {self.events}"
        return next(e for e in self.events if e.kind == kind and e.robot_id == robot_id)


def start_agent(procs: ProcessGroup, mission: str, robot_id: str, port: int, backend: str, lease_ms: int) -> Child:
    cfg = procs.write(
        f"{robot_id}.toml", agent_toml(mission, robot_id, endpoint(port), [], backend=backend, lease_ms=lease_ms)
    )
    child = procs.start(robot_id, ["agent", "--config", str(cfg)])
    child.wait_for("up on", 30.0)
    return child


@pytest.fixture
def fleet(procs: ProcessGroup, mission: str, session_factory: Callable[..., Session]) -> Iterator[Fleet]:
    robots = {"rover-1": "kinematic://?x=0&y=0&speed=2", "rover-2": "kinematic://?x=5&y=0&speed=2"}
    ports = {rid: free_port() for rid in robots}
    agents = {rid: start_agent(procs, mission, rid, ports[rid], url, 2000) for rid, url in robots.items()}
    session = session_factory(connect=tuple(ports.values()))
    registry = Registry(session)
    events: list[FleetEvent] = []
    cond = threading.Condition()

    def on_event(e: FleetEvent) -> None:
        with cond:
            events.append(e)
            cond.notify_all()

    registry.on_event(on_event)
    assert registry.wait_for(lambda r: set(robots) <= set(r), 15.0), registry.robots()
    try:
        yield Fleet(session, registry, TaskClient(session, "ncc"), agents, ports, events, cond)
    finally:
        registry.close()


def test_agents_join_with_their_capabilities(fleet: Fleet) -> None:
    ids = [d.robot_id for d in fleet.registry.providers("survey.area")]
    assert ids == ["rover-1", "rover-2"]
    assert fleet.registry.providers("flight") == []
    desc = fleet.registry.get("rover-1")
    assert desc is not None and desc.descriptor.has("estop")
    t = fleet.wait_telemetry("rover-2", lambda t: True)
    assert (t.pose.x_m, t.mode) == (5.0, Mode.IDLE)


def test_killed_agent_leaves(fleet: Fleet) -> None:
    fleet.agents["rover-2"].kill(signal.SIGKILL)
    fleet.wait_event(FleetEventKind.LEFT, "rover-2", 5.0)
    assert "rover-2" not in fleet.registry.robots()
    assert [d.robot_id for d in fleet.registry.providers("locomotion.goto")] == ["rover-1"]


def test_frozen_agent_leaves_after_its_lease(fleet: Fleet) -> None:
    child = fleet.agents["rover-1"]
    child.kill(signal.SIGSTOP)
    try:
        fleet.wait_event(FleetEventKind.LEFT, "rover-1", 2.0 + 6.0)
    finally:
        child.kill(signal.SIGCONT)


def test_goto_lifecycle_end_to_end(fleet: Fleet) -> None:
    with fleet.client.submit("rover-1", GotoParams(x_m=2.0, y_m=1.0, tolerance_m=0.05), timeout_s=30) as h:
        final = h.wait(35)
        states = [s.state for s in h.statuses(0.5)]
    assert final.state == TaskState.SUCCEEDED
    assert states[0] == TaskState.ACCEPTED and states.count(TaskState.SUCCEEDED) == 1
    t = fleet.wait_telemetry("rover-1", lambda t: math.hypot(t.pose.x_m - 2.0, t.pose.y_m - 1.0) < 0.1)
    assert t.mode == Mode.IDLE or t.current_task_id in (None, h.task_id)


def test_reject_cancel_and_duplicate(fleet: Fleet) -> None:
    with pytest.raises(TaskRejectedError, match="exceeds max_range_m"):
        fleet.client.submit("rover-1", GotoParams(x_m=5000.0, y_m=0.0))
    with pytest.raises(TaskRejectedError, match="exceeds max_speed_mps"):
        fleet.client.submit("rover-1", GotoParams(x_m=1.0, y_m=0.0, speed_mps=9.0))
    with fleet.client.submit("rover-2", GotoParams(x_m=60.0, y_m=0.0), task_id="far-1", timeout_s=60) as h:
        fleet.wait_telemetry("rover-2", lambda t: t.mode == Mode.EXECUTING)
        with fleet.client.submit("rover-2", GotoParams(x_m=60.0, y_m=0.0), task_id="far-1") as dup:
            assert dup.ack is not None and dup.ack.duplicate and dup.ack.state == TaskState.RUNNING
        h.cancel("changed plan")
        with pytest.raises(TaskCanceledError, match="changed plan"):
            h.wait(10)
    t = fleet.wait_telemetry("rover-2", lambda t: abs(t.twist.vx_mps) + abs(t.twist.vy_mps) < 1e-9)
    assert t.pose.x_m < 59.0


def test_estop_stops_cancels_and_latches(fleet: Fleet) -> None:
    estop = EStopBroadcaster(fleet.session, "operator", repeat_s=0.5)
    try:
        with fleet.client.submit("rover-1", GotoParams(x_m=0.0, y_m=80.0), timeout_s=60) as h:
            fleet.wait_telemetry("rover-1", lambda t: t.mode == Mode.EXECUTING and t.twist.vy_mps > 0.1)
            estop.engage(reason="person in path")
            with pytest.raises(TaskCanceledError, match="e-stop"):
                h.wait(10)
        for rid in ("rover-1", "rover-2"):
            t = fleet.wait_telemetry(rid, lambda t: t.mode == Mode.ESTOPPED and t.twist.vy_mps == 0.0)
            assert t.twist.vx_mps == 0.0
        with pytest.raises(TaskRejectedError, match="e-stop engaged"):
            fleet.client.submit("rover-2", GotoParams(x_m=6.0, y_m=0.0))
        estop.release(reason="clear")
        fleet.wait_telemetry("rover-2", lambda t: t.mode == Mode.IDLE)
        with fleet.client.submit("rover-2", GotoParams(x_m=6.0, y_m=0.0), timeout_s=30) as h2:
            assert h2.wait(35).state == TaskState.SUCCEEDED
    finally:
        estop.close()


def test_teleop_moves_then_deadman_stops(fleet: Fleet) -> None:
    teleop = TeleopPublisher(fleet.session, "rover-1", "operator")
    stop = threading.Event()

    def drive() -> None:
        while not stop.wait(0.1):
            teleop.send(1.0, 0.0)

    driver = threading.Thread(target=drive, name="test-teleop", daemon=True)
    driver.start()
    try:
        moving = fleet.wait_telemetry("rover-1", lambda t: t.mode == Mode.TELEOP and t.twist.vx_mps > 0.5)
        assert moving.pose.x_m >= 0.0
    finally:
        stop.set()
        driver.join()
    stopped = fleet.wait_telemetry("rover-1", lambda t: t.twist.vx_mps == 0.0 and t.mode == Mode.IDLE)
    assert stopped.pose.x_m > 0.0
    teleop.close()


def test_velocity_task_expires(fleet: Fleet) -> None:
    with fleet.client.submit("rover-2", VelocityParams(linear_mps=0.5, angular_radps=0.0, duration_s=0.5)) as h:
        assert h.wait(10).state == TaskState.SUCCEEDED
    fleet.wait_telemetry("rover-2", lambda t: t.twist.vx_mps == 0.0)


def test_garbage_on_every_key_moves_nothing_and_kills_nothing(fleet: Fleet) -> None:
    m = fleet.session.mission
    before = fleet.wait_telemetry("rover-1", lambda t: True)
    junk = [b"", b"\xc1\xc1", b"\x81\xa1x\x01", b"\x00" * 64]
    targets = [
        keys.teleop(m, "rover-1"),
        keys.estop(m),
        keys.telemetry(m, "rover-1"),
        keys.assignment(m, "rover-1"),
        keys.detections(m, "rover-1", "victim"),
        keys.detection_acks(m, "rover-1"),
        keys.map_layer(m, "occupancy"),
        keys.task_status(m, "rover-1", "nope-1"),
    ]
    for key in targets:
        for payload in junk:
            fleet.session.zenoh.put(key, payload)
    # A well-formed teleop for another robot, sent on rover-1's key, is foreign: it must not move rover-1.
    from sarmesh.schemas.codec import encode
    from sarmesh.schemas.safety import Teleop

    foreign = Teleop(robot_id="rover-2", issuer="x", seq=1, stamp_ms=0, linear_mps=1.0, angular_radps=0.0)
    fleet.session.zenoh.put(keys.teleop(m, "rover-1"), encode(foreign))
    for key in (keys.tasks(m, "rover-1"), keys.descriptor(m, "rover-1")):
        for payload in junk:
            list(fleet.session.zenoh.get(key, payload=payload, timeout=2.0))
    with fleet.client.submit("rover-1", GotoParams(x_m=before.pose.x_m + 0.5, y_m=before.pose.y_m)) as h:
        assert h.wait(30).state == TaskState.SUCCEEDED
    for child in fleet.agents.values():
        assert child.proc.poll() is None, child.output()
    # Every refused payload is counted and logged by the robot (first one per key and reason).
    out = fleet.agents["rover-1"]
    for where in ("teleop", "estop", "tasks"):
        out.wait_for(f"dropped input on sarmesh/{m}/{'robots/rover-1/' if where != 'estop' else ''}{where}", 10)


def test_fleet_cli_prints_the_table(fleet: Fleet) -> None:
    args = [sys.executable, "-m", "sarmesh", "fleet", "--mission", fleet.session.mission, "--expect", "2"]
    for port in fleet.ports.values():
        args += ["--connect", endpoint(port)]
    out = subprocess.run(args, capture_output=True, text=True, timeout=60, check=True).stdout
    assert "rover-1" in out and "rover-2" in out and "survey.area" in out


def test_task_cli_submits_and_waits(fleet: Fleet) -> None:
    args = [
        sys.executable,
        "-m",
        "sarmesh",
        "task",
        "submit",
        "rover-2",
        "locomotion.goto",
        "x_m=5.5",
        "y_m=0.5",
        "--mission",
        fleet.session.mission,
        "--connect",
        endpoint(fleet.ports["rover-2"]),
        "--timeout",
        "30",
    ]
    done = subprocess.run(args, check=False, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "succeeded" in done.stdout
    bad_args = [*args[:7], "x_m=99999", "y_m=0", *args[9:]]
    bad = subprocess.run(bad_args, check=False, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "max_range_m" in bad.stderr
