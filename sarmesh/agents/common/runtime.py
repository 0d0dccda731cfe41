"""The agent runtime: wires one robot's capabilities to the mesh.

It announces the robot, serves its task kinds, publishes telemetry, and owns the safety paths: a
latched e-stop (every running task is canceled and the robot halted on delivery), and teleop with a
deadman (the robot halts ``expires_ms`` after the last valid command). Hardware I/O stays in the agent's
link; nothing here blocks a Zenoh callback.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Annotated, Any, Self

from pydantic import Field

from sarmesh.geo import GeoOrigin
from sarmesh.lifetime import Closing
from sarmesh.middleware.capabilities import CapabilityImpl, EStop, Velocity
from sarmesh.middleware.config import MissionSection, Section, ZenohConfig
from sarmesh.middleware.registry import Announcer
from sarmesh.middleware.safety import Deadman, EStopListener, subscribe_teleop
from sarmesh.middleware.session import Session
from sarmesh.middleware.tasks import TaskKind, TaskServer, now_ms
from sarmesh.middleware.telemetry import TelemetryPublisher
from sarmesh.schemas import safety as safety_msgs
from sarmesh.schemas.base import Id
from sarmesh.schemas.geometry import Pose, Twist
from sarmesh.schemas.robot import Health, Mode, Platform, RobotDescriptor, Telemetry
from sarmesh.schemas.tasks import TaskRequest

log = logging.getLogger("sarmesh.agent")


class RobotSection(Section):
    """``[robot]``: who this robot is and which agent implementation drives it."""

    id: Id
    type: Annotated[str, Field(min_length=1, max_length=32)] = "kinematic"
    backend: Annotated[str, Field(min_length=3)] = "sim://"
    telemetry_hz: Annotated[float, Field(gt=0.0, le=100.0)] = 10.0
    endurance_s: Annotated[float, Field(gt=0.0)] = 3600.0


class AgentConfig(Section):
    """An agent's whole config file: ``[mission]``, ``[zenoh]``, ``[robot]`` and the type's ``[agent]``."""

    mission: MissionSection = MissionSection()
    zenoh: ZenohConfig = ZenohConfig()
    robot: RobotSection
    agent: dict[str, Any] = Field(default_factory=dict)

    @property
    def origin(self) -> GeoOrigin:
        """The mission frame's geodetic anchor."""
        m = self.mission
        return GeoOrigin(m.origin_lat_deg, m.origin_lon_deg, m.origin_alt_m)


@dataclass(frozen=True)
class RobotState:
    """What the agent reports each telemetry tick."""

    pose: Pose
    twist: Twist
    battery_frac: float
    health: Health = Health.OK
    faults: tuple[str, ...] = ()
    link_ok: bool = True
    mode: Mode | None = None  # None: let the runtime derive it
    note: str = ""


class RobotAgent(ABC):
    """A robot as a composition of capabilities. Subclasses own their link and control block."""

    platform: Platform
    model: str

    def __init__(self, robot_id: str) -> None:
        self.robot_id = robot_id

    @abstractmethod
    def capabilities(self) -> Sequence[CapabilityImpl]:
        """The capabilities this robot has, each with its advertised spec."""

    @abstractmethod
    def state(self) -> RobotState:
        """A snapshot for telemetry (must not block)."""

    @abstractmethod
    def halt(self) -> None:
        """Stop moving now; non-blocking (called from e-stop and deadman paths)."""

    def start(self) -> None:
        """Open links, start threads. Called before the robot is announced."""

    def attach(self, session: Session) -> None:
        """Called once the session is open, before the robot is announced: subscribe to what the control
        block needs from the mesh (obstacle detections, map layers). Subscriptions belong to ``session``."""

    def close(self) -> None:
        """Release hardware. Idempotent."""

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class _Safety:
    estopped: bool = False
    estop_reason: str = ""
    teleop_active: bool = False
    deadman: Deadman = field(default_factory=Deadman)
    lock: threading.Lock = field(default_factory=threading.Lock)


class AgentRuntime(Closing):
    """Runs one :class:`RobotAgent` on a session until closed."""

    def __init__(self, agent: RobotAgent, session: Session, *, telemetry_hz: float = 10.0, endurance_s: float = 3600.0):
        self.agent = agent
        self.session = session
        self.robot_id = agent.robot_id
        self._safety = _Safety()
        self._stop = threading.Event()
        self._seq = 0
        caps = list(agent.capabilities())
        self._velocity = next((c for c in caps if isinstance(c, Velocity)), None)
        self._estop_caps = [c for c in caps if isinstance(c, EStop)]
        kinds: dict[str, TaskKind] = {}
        for cap in caps:
            kinds.update(cap.task_kinds())
        self.descriptor = RobotDescriptor(
            robot_id=agent.robot_id,
            boot_id=uuid.uuid4().hex[:16],
            platform=agent.platform,
            model=agent.model,
            # Several impls may serve one capability (goto and return-home share locomotion.goto).
            capabilities=tuple(
                {c.spec.name: c.spec for c in reversed(caps)}[n] for n in dict.fromkeys(c.spec.name for c in caps)
            ),
            endurance_s=endurance_s,
            stamp_ms=now_ms(),
        )
        self.tasks = TaskServer(session, self.robot_id, kinds, validate=self._validate)
        self._telemetry = TelemetryPublisher(session, self.robot_id)
        self._estop_listener = EStopListener(session, self.robot_id, self._on_estop)
        self._teleop_sub = subscribe_teleop(session, self.robot_id, self._on_teleop)
        self._period = 1.0 / telemetry_hz
        self._threads = [
            threading.Thread(target=self._telemetry_loop, name=f"telemetry-{self.robot_id}", daemon=True),
            threading.Thread(target=self._teleop_loop, name=f"teleop-{self.robot_id}", daemon=True),
        ]
        for t in self._threads:
            t.start()
        agent.attach(session)
        # Announce last: whoever sees the robot can task it at once.
        self.announcer = Announcer(session, self.descriptor)

    # --- safety ----------------------------------------------------------------------------------
    def _validate(self, req: TaskRequest) -> str | None:
        with self._safety.lock:
            if self._safety.estopped:
                return f"e-stop engaged ({self._safety.estop_reason or 'no reason given'})"
        return None

    def _on_estop(self, msg: safety_msgs.EStop) -> None:
        # Zenoh thread: latch, command the halt, ask tasks to stop. Nothing here waits.
        with self._safety.lock:
            was = self._safety.estopped
            self._safety.estopped = msg.engage
            self._safety.estop_reason = msg.reason
            if msg.engage:
                self._safety.deadman.clear()
        if msg.engage:
            self._halt()
            for cap in self._estop_caps:
                try:
                    cap.engage()
                except Exception:
                    log.exception("e-stop hook failed on %s", self.robot_id)
            if not was:
                log.warning("e-stop engaged by %s: %s", msg.issuer, msg.reason)
            self.tasks.cancel_all(f"e-stop by {msg.issuer}")
        elif was:
            log.warning("e-stop released by %s", msg.issuer)
            for cap in self._estop_caps:
                try:
                    cap.release()
                except Exception:
                    log.exception("e-stop release hook failed on %s", self.robot_id)

    def _halt(self) -> None:
        # A halt (deadman expiry, shutdown) only stops motion; the e-stop hooks run for an e-stop alone,
        # so a robot is never left latched below the runtime by an expired teleop command.
        try:
            self.agent.halt()
        except Exception:
            log.exception("halt failed on %s", self.robot_id)

    def _on_teleop(self, msg: safety_msgs.Teleop, key: str) -> None:
        with self._safety.lock:
            if self._safety.estopped or self._velocity is None:
                return
        self._safety.deadman.accept(msg)

    def _teleop_loop(self) -> None:
        # 20 Hz: applies the live teleop command or halts once it expires (the deadman).
        while not self._stop.wait(0.05):
            cmd = self._safety.deadman.current()
            with self._safety.lock:
                was_active = self._safety.teleop_active
                self._safety.teleop_active = cmd is not None
            if cmd is not None and self._velocity is not None:
                if not was_active:
                    self.tasks.cancel_all("preempted by teleop", group="motion")
                self._velocity.command(cmd.linear_mps, cmd.angular_radps, cmd.climb_mps)
            elif was_active:
                log.info("teleop deadman expired on %s: halting", self.robot_id)
                self._halt()

    # --- telemetry -------------------------------------------------------------------------------
    def telemetry(self) -> Telemetry:
        """Build the telemetry message for now."""
        st = self.agent.state()
        running = self.tasks.running()
        with self._safety.lock:
            estopped, teleop = self._safety.estopped, self._safety.teleop_active
        if estopped:
            mode = Mode.ESTOPPED
        elif st.mode is not None:
            mode = st.mode
        elif teleop:
            mode = Mode.TELEOP
        elif running:
            mode = Mode.EXECUTING
        else:
            mode = Mode.IDLE
        self._seq += 1
        return Telemetry(
            robot_id=self.robot_id,
            seq=self._seq,
            stamp_ms=now_ms(),
            pose=st.pose,
            twist=st.twist,
            battery_frac=min(max(st.battery_frac, 0.0), 1.0),
            mode=mode,
            health=st.health,
            faults=st.faults,
            current_task_id=running[0].task_id if running else None,
            link_ok=st.link_ok,
            note=st.note,
        )

    def _telemetry_loop(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self._telemetry.publish(self.telemetry())
            except Exception:
                log.exception("telemetry tick failed on %s", self.robot_id)
            next_t += self._period
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()
                delay = 0
            self._stop.wait(delay)

    @property
    def estopped(self) -> bool:
        """Whether an e-stop is latched."""
        with self._safety.lock:
            return self._safety.estopped

    def close(self) -> None:
        """Leave the mesh (token first, so observers see it at once), stop tasks and threads. Idempotent."""
        if self._stop.is_set():
            return
        self._stop.set()
        self.announcer.close()
        self.tasks.close()
        self._halt()
        for t in self._threads:
            t.join(timeout=2.0)
        self._estop_listener.close()
        self._teleop_sub.close()
        self._telemetry.close()
