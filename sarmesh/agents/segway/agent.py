"""The Segway RMP agent: capabilities over a :class:`~sarmesh.agents.segway.link.SegwayLink`.

``[robot] backend`` picks the link (``socketcan://can0,can1``, ``socketcand://host:port/can0,can1``,
``sim://`` for an RMP 400, ``sim://rmp200`` for one powerbase); ``[agent]`` holds calibration and
limits (:class:`SegwayAgentConfig`). Pose is dead reckoning from the link's wheel odometry, heading
from the RMP's own yaw integrator. One ``segway-control`` thread runs the active path (pure pursuit
through :class:`~sarmesh.agents.common.control.navigator.Navigator`) at ``control_hz``; task threads
only hand it a path and wait.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import Field, ValidationError, model_validator

from sarmesh.agents.common.control.avoidance import ObstacleMap
from sarmesh.agents.common.control.boustrophedon import Grid, boustrophedon_cells, boustrophedon_polygon
from sarmesh.agents.common.control.coverage import cells_covered
from sarmesh.agents.common.control.navigator import Navigator, NavState
from sarmesh.agents.common.control.obstacle_feed import FeedConfig, ObstacleFeed
from sarmesh.agents.common.control.odometry import DifferentialOdometry
from sarmesh.agents.common.control.pose import Point, Pose2D
from sarmesh.agents.common.control.pure_pursuit import PursuitLimits
from sarmesh.agents.common.runtime import AgentConfig, RobotAgent, RobotState
from sarmesh.errors import (
    CommandRejectedError,
    ConfigError,
    LinkError,
    PlanningError,
    SarmeshError,
    TaskFailedError,
)
from sarmesh.middleware import backends
from sarmesh.middleware.capabilities import CallbackEStop, CapabilityImpl, Goto, ReturnHome, Survey, Velocity
from sarmesh.middleware.config import Section
from sarmesh.middleware.session import Session
from sarmesh.middleware.tasks import TaskContext
from sarmesh.schemas.base import NonNegFloat, PosFloat
from sarmesh.schemas.geometry import Cell, Pose, Twist
from sarmesh.schemas.robot import (
    EStopCapability,
    GotoCapability,
    Health,
    Platform,
    SurveyCapability,
    VelocityCapability,
)
from sarmesh.schemas.tasks import GotoParams, SurveyParams, TaskRequest

if TYPE_CHECKING:
    from sarmesh.agents.segway.link import Odometry, SegwayLink

log = logging.getLogger(__name__)


_FEEDBACK_PERIOD_S = 0.5
# A bus-off is over in ~0.2 s (reopen, resync); telemetry keeps reporting it this long so 10 Hz
# observers and operators see that it happened.
_BUS_OFF_HOLD_S = 2.0
_TRACK_STEP_M = 0.05


class SegwayAgentConfig(Section):
    """``[agent]`` for ``type = "segway"``: calibration (m, counts) and the limits the robot advertises."""

    turn_counts_per_radps: Annotated[float, Field(allow_inf_nan=False)] = 446.9
    track_width_m: PosFloat = 0.70
    max_linear_mps: PosFloat = 1.0
    max_angular_radps: PosFloat = 1.0
    max_accel_mps2: PosFloat = 0.8
    goal_tolerance_m: PosFloat = 0.05
    sweep_width_m: PosFloat = 1.0
    robot_radius_m: PosFloat = 0.40
    obstacle_margin_m: NonNegFloat = 0.15
    # Planned clearance beyond radius + margin: absorbs map discretisation and tracking error, so the
    # driven track (not just the plan) keeps the margin.
    planning_clearance_m: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] = 0.1
    obstacle_resolution_m: Annotated[float, Field(ge=0.02, le=1.0)] = 0.1
    obstacle_check_ahead_m: PosFloat = 1.5
    # Obstacle detections from this robot's own vision only, or from every robot (a shared map).
    obstacle_sources: Literal["own", "all"] = "all"
    obstacle_min_confidence: Annotated[float, Field(ge=0.0, le=1.0)] = 0.3
    # The NCC's occupancy layer ("" = ignore it); cells at or above the threshold (0-100) are obstacles.
    occupancy_layer: Annotated[str, Field(pattern=r"^([a-z][a-z0-9_]{0,31})?$")] = "occupancy"
    occupied_threshold: Annotated[int, Field(ge=1, le=100)] = 50
    start_x_m: Annotated[float, Field(allow_inf_nan=False)] = 0.0
    start_y_m: Annotated[float, Field(allow_inf_nan=False)] = 0.0
    start_yaw_rad: Annotated[float, Field(ge=-math.pi, le=math.pi)] = 0.0
    control_hz: Annotated[float, Field(ge=5.0, le=200.0)] = 50.0
    command_timeout_s: PosFloat = 0.5
    battery_full_v: PosFloat = 76.0
    battery_empty_v: PosFloat = 60.0
    max_range_m: PosFloat = 500.0

    @model_validator(mode="after")
    def _consistent(self) -> SegwayAgentConfig:
        if self.turn_counts_per_radps == 0.0:
            raise ValueError("turn_counts_per_radps must be non-zero")
        if self.battery_empty_v >= self.battery_full_v:
            raise ValueError(
                f"battery_empty_v {self.battery_empty_v} must be below battery_full_v {self.battery_full_v}"
            )
        return self

    @classmethod
    def parse(cls, raw: dict[str, Any]) -> SegwayAgentConfig:
        """Validate an ``[agent]`` table; raise :class:`ConfigError` naming every bad key."""
        try:
            return cls.model_validate(raw)
        except ValidationError as exc:
            raise ConfigError(f"segway [agent] section: {exc}") from exc


@dataclass
class _Job:
    """One path being driven by the control thread."""

    nav: Navigator
    done: threading.Event = field(default_factory=threading.Event)
    failure: str = ""
    progress: float = 0.0
    track: list[Point] = field(default_factory=list)


class _Controller:
    """Runs the active :class:`_Job` on a named thread at ``hz``; commands the link, never blocks it."""

    def __init__(self, link: SegwayLink, pose: Callable[[], Pose2D], hz: float, robot_id: str) -> None:
        self._link = link
        self._pose = pose
        self._period = 1.0 / hz
        self._lock = threading.Lock()
        self._job: _Job | None = None
        self._stop = threading.Event()
        # Lateness (s) of the last ticks that ran a job, for the jitter benchmark and diagnostics.
        self.lateness_s: deque[float] = deque(maxlen=20_000)
        self._thread = threading.Thread(target=self._run, name=f"segway-control-{robot_id}", daemon=True)
        self._thread.start()

    def follow(self, ctx: TaskContext, nav: Navigator, on_tick: Callable[[_Job], None] | None = None) -> _Job:
        """Drive ``nav`` until it arrives; raise TaskCanceledError / TaskFailedError otherwise."""
        job = self.start(nav)
        try:
            while not job.done.wait(_FEEDBACK_PERIOD_S if on_tick else 0.1):
                if ctx.cancelled.is_set():
                    break
                if on_tick is not None:
                    on_tick(job)
        finally:
            self.cancel(job)
        ctx.check()
        if job.failure:
            raise TaskFailedError(ctx.task_id, job.failure)
        return job

    def start(self, nav: Navigator) -> _Job:
        """Make ``nav`` the active job (replacing any) and return it; ``job.done`` is set at the end."""
        job = _Job(nav, track=[self._pose().xy])
        with self._lock:
            self._job = job
        return job

    def cancel(self, job: _Job | None = None) -> None:
        """Drop ``job`` (or whatever runs) and command zero."""
        with self._lock:
            if job is None or self._job is job:
                self._job = None
        self._link.stop()

    def _tick(self, job: _Job, dt: float) -> None:
        pose = self._pose()
        if math.dist(pose.xy, job.track[-1]) >= _TRACK_STEP_M:
            job.track.append(pose.xy)
        cmd = job.nav.step(pose, dt)
        job.progress = cmd.progress_frac
        if cmd.state in (NavState.ARRIVED, NavState.FAILED):
            job.failure = cmd.message if cmd.state == NavState.FAILED else ""
            job.track.append(pose.xy)
            with self._lock:
                if self._job is job:
                    self._job = None
            self._link.stop()
            job.done.set()
            return
        try:
            self._link.command(cmd.linear_mps, cmd.angular_radps)
        except SarmeshError as exc:
            job.failure = f"link refused the command: {exc}"
            with self._lock:
                if self._job is job:
                    self._job = None
            job.done.set()

    def _run(self) -> None:
        next_t = last = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                job = self._job
            now = time.monotonic()
            if job is not None:
                self.lateness_s.append(now - next_t)
                try:
                    self._tick(job, now - last)
                except Exception as exc:  # a control bug must stop the robot, not kill the thread
                    log.exception("segway control step failed")
                    job.failure = f"control step failed: {exc}"
                    self.cancel(job)
                    job.done.set()
            last = now
            next_t += self._period
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t, delay = time.monotonic(), 0.0
            self._stop.wait(delay)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)


class _SegwayGoto(Goto):
    def __init__(self, spec: GotoCapability, agent: SegwayAgent) -> None:
        super().__init__(spec, agent.mission_pose)
        self._agent = agent

    def _goto(self, ctx: TaskContext, params: GotoParams) -> None:
        a = self._agent
        # Aim inside the requested tolerance: the base still rolls a little after the last command.
        tol = max(self.spec.min_tolerance_m, 0.5 * params.tolerance_m)
        nav = a.navigator([(params.x_m, params.y_m)], a.limits(params.speed_mps, tol))
        a.controller_for(ctx).follow(ctx, nav)
        miss = a.pose().distance_to((params.x_m, params.y_m))
        if miss > params.tolerance_m:
            raise TaskFailedError(ctx.task_id, f"stopped {miss:.3f} m from the goal (tolerance {params.tolerance_m} m)")
        ctx.feedback(1.0, f"arrived within {miss:.3f} m")


class _SegwayVelocity(Velocity):
    def __init__(self, spec: VelocityCapability, agent: SegwayAgent) -> None:
        super().__init__(spec)
        self._agent = agent

    def _command(self, linear_mps: float, angular_radps: float, climb_mps: float) -> None:
        self._agent.drive(linear_mps, angular_radps)


class _SegwaySurvey(Survey):
    def __init__(self, spec: SurveyCapability, agent: SegwayAgent) -> None:
        super().__init__(spec)
        self._agent = agent

    def validate(self, req: TaskRequest) -> str | None:
        """The base checks, then the survey speed against the advertised one (rejected, never clamped)."""
        problem = super().validate(req)
        if problem is None:
            p = req.params
            assert isinstance(p, SurveyParams)
            if p.speed_mps is not None and p.speed_mps > self.spec.speed_mps:
                problem = f"speed {p.speed_mps:g} m/s exceeds survey speed_mps {self.spec.speed_mps:g}"
        return problem

    def _survey(self, ctx: TaskContext, params: SurveyParams) -> None:
        a = self._agent
        width = min(params.sweep_width_m, self.spec.sweep_width_m)
        start = a.pose().xy
        grid: Grid | None = None
        cells: list[Cell] = []
        try:
            if params.grid is not None:
                g = params.grid
                grid = Grid(g.origin_x_m, g.origin_y_m, g.cell_size_m, g.width, g.height)
                cells = list(params.cells)
                path = boustrophedon_cells(grid, cells, width, start=start)
            else:
                assert params.polygon is not None
                path = boustrophedon_polygon(list(params.polygon.vertices_m), width, start=start)
        except PlanningError as exc:
            raise TaskFailedError(ctx.task_id, f"no coverage path: {exc}") from exc
        # Reach the first lane start exactly: cutting the approach corner shifts the whole first lane.
        nav = a.navigator(path, a.limits(params.speed_mps, a.cfg.goal_tolerance_m), stops=(0,))
        reported: set[Cell] = set()

        def report(job: _Job, final: bool = False) -> None:
            if grid is None:
                ctx.feedback(job.progress, f"{job.progress:.0%} of {len(path)} waypoints")
                return
            # The swath is the sweep width, so a cell counts once the driven track passes its centre.
            covered = cells_covered(grid, cells, list(job.track), width)
            new = tuple(c for c in covered if c not in reported)
            reported.update(new)
            if new or final:
                ctx.feedback(1.0 if final else job.progress, f"{len(reported)}/{len(cells)} cells", new)

        job = a.controller_for(ctx).follow(ctx, nav, report)
        report(job, final=True)


class SegwayAgent(RobotAgent):
    """A Segway RMP 400 (or 200) with goto, velocity, survey, return-home and e-stop."""

    platform = Platform.GROUND

    def __init__(self, robot_id: str, url: str, cfg: SegwayAgentConfig | None = None) -> None:
        super().__init__(robot_id)
        self.cfg = cfg or SegwayAgentConfig()
        self.url = backends.parse_url(url)
        self.model = "segway-rmp200" if (self.url.scheme == "sim" and self.url.host == "rmp200") else "segway-rmp400"
        self._lock = threading.Lock()
        self._last_odo: Odometry | None = None
        self._link: SegwayLink | None = None
        self._controller: _Controller | None = None
        self._closed = False
        self._bus_offs_seen = 0
        self._bus_off_at: float | None = None
        c = self.cfg
        start = Pose2D(c.start_x_m, c.start_y_m, c.start_yaw_rad)
        self.odometry = DifferentialOdometry(c.track_width_m, start)
        self.home = Pose(x_m=start.x_m, y_m=start.y_m, z_m=0.0, yaw_rad=start.yaw_rad)
        self.obstacles = ObstacleMap(
            c.robot_radius_m + c.obstacle_margin_m, c.obstacle_resolution_m, c.planning_clearance_m
        )
        self.feed = ObstacleFeed(
            self.obstacles,
            FeedConfig(
                robot_id, c.obstacle_sources, c.obstacle_min_confidence, c.occupancy_layer, c.occupied_threshold
            ),
        )
        goto = _SegwayGoto(
            GotoCapability(
                max_speed_mps=c.max_linear_mps, min_tolerance_m=c.goal_tolerance_m, max_range_m=c.max_range_m
            ),
            self,
        )
        self._caps: list[CapabilityImpl] = [
            goto,
            _SegwayVelocity(
                VelocityCapability(max_linear_mps=c.max_linear_mps, max_angular_radps=c.max_angular_radps), self
            ),
            _SegwaySurvey(
                SurveyCapability(speed_mps=c.max_linear_mps, sweep_width_m=c.sweep_width_m, platform=Platform.GROUND),
                self,
            ),
            ReturnHome(goto, self.home),
            CallbackEStop(EStopCapability(action="stop"), self.estop, self.release_estop),
        ]

    @classmethod
    def from_config(cls, cfg: AgentConfig) -> SegwayAgent:
        """Build from an agent config; a bad ``[agent]`` key or value raises :class:`ConfigError`."""
        scheme = backends.parse_url(cfg.robot.backend).scheme
        if scheme not in backends.schemes("segway"):
            raise ConfigError(
                f"segway backend {cfg.robot.backend!r}: scheme must be one of {sorted(backends.schemes('segway'))}"
            )
        return cls(cfg.robot.id, cfg.robot.backend, SegwayAgentConfig.parse(cfg.agent))

    # --- lifetime ---------------------------------------------------------------------------------
    def start(self) -> None:
        """Open the link (blocks until every powerbase reports) and start the control thread."""
        from sarmesh.agents.segway.link import LinkConfig

        c = self.cfg
        link_cfg = LinkConfig(
            turn_counts_per_radps=c.turn_counts_per_radps,
            max_linear_mps=c.max_linear_mps,
            max_angular_radps=c.max_angular_radps,
            command_timeout_s=c.command_timeout_s,
        )
        link_cls, url = backends.load("segway", self.url.raw)
        link: SegwayLink = link_cls(url, link_cfg)
        link.add_listener(self._on_odometry)
        self._link = link
        self._controller = _Controller(link, self.pose, c.control_hz, self.robot_id)

    def attach(self, session: Session) -> None:
        """Feed the obstacle map from the mesh: obstacle detections and the NCC's occupancy layer."""
        self.feed.attach(session)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self.feed.close()
        if self._controller is not None:
            self._controller.close()
        if self._link is not None:
            self._link.close()

    # --- control-block plumbing -------------------------------------------------------------------
    def _on_odometry(self, odo: Odometry) -> None:
        # rx thread, ~100 Hz per base: fold in and return.
        try:
            with self._lock:
                self.odometry.update(odo.left_m, odo.right_m, odo.yaw_rad)
                self._last_odo = odo
        except ValueError:
            log.warning("segway: discarded non-finite odometry %s", odo)

    def pose(self) -> Pose2D:
        """Dead-reckoned pose in the mission frame (m, rad CCW from east)."""
        with self._lock:
            return self.odometry.pose

    def mission_pose(self) -> Pose:
        """:meth:`pose` as the schema value (z = 0)."""
        p = self.pose()
        return Pose(x_m=p.x_m, y_m=p.y_m, z_m=0.0, yaw_rad=p.yaw_rad)

    def link(self) -> SegwayLink:
        if self._link is None:
            raise LinkError(f"segway agent {self.robot_id} is not started")
        return self._link

    def navigator(self, path: Sequence[Point], limits: PursuitLimits, stops: Sequence[int] = ()) -> Navigator:
        """A navigator on ``path`` that stops and re-plans around this agent's obstacle map."""
        return Navigator(path, limits, self.obstacles, self.cfg.obstacle_check_ahead_m, stops)

    def limits(self, speed_mps: float | None, tolerance_m: float) -> PursuitLimits:
        c = self.cfg
        v = min(speed_mps or c.max_linear_mps, c.max_linear_mps)
        return PursuitLimits(
            max_speed_mps=v,
            min_speed_mps=min(0.05, v),
            max_angular_radps=c.max_angular_radps,
            min_angular_radps=min(0.25, c.max_angular_radps),
            max_accel_mps2=c.max_accel_mps2,
            goal_tolerance_m=tolerance_m,
            # Finish turns on lane ends tightly: a residual heading error becomes cross-track error
            # along the whole next lane, and adjacent swaths only just touch.
            aligned_rad=0.04,
        )

    @property
    def control_loop(self) -> _Controller:
        """The ``segway-control`` thread's driver (``start(nav)`` / ``cancel()`` / ``lateness_s``)."""
        if self._controller is None:
            raise LinkError(f"segway agent {self.robot_id} is not started")
        return self._controller

    def controller_for(self, ctx: TaskContext) -> _Controller:
        """The control thread (tasks are admitted by the runtime only while no e-stop is latched)."""
        if self._controller is None:
            raise TaskFailedError(ctx.task_id, "segway agent is not started")
        return self._controller

    def drive(self, linear_mps: float, angular_radps: float) -> None:
        """Direct velocity (m/s, rad/s CCW); the link zeroes it if not renewed within command_timeout_s."""
        link = self.link()
        if linear_mps == 0.0 and angular_radps == 0.0:
            link.stop()
            return
        try:
            link.command(linear_mps, angular_radps)
        except CommandRejectedError as exc:
            # Only possible in the instant between an e-stop's delivery and the runtime's latch.
            log.warning("segway: velocity command dropped: %s", exc)

    def estop(self) -> None:
        """Latch the link's e-stop (zero now, motion refused); non-blocking."""
        if self._controller is not None:
            self._controller.cancel()
        if self._link is not None:
            self._link.estop()

    def release_estop(self) -> None:
        """The runtime released its e-stop: let the link accept motion again (the robot stays still)."""
        if self._link is not None:
            self._link.release_estop()

    # --- RobotAgent ---------------------------------------------------------------------------------
    def capabilities(self) -> Sequence[CapabilityImpl]:
        return self._caps

    def state(self) -> RobotState:
        with self._lock:
            p = self.odometry.pose
            odo = self._last_odo
        if self._link is None:
            return RobotState(
                Pose(x_m=p.x_m, y_m=p.y_m, z_m=0.0, yaw_rad=p.yaw_rad),
                Twist(vx_mps=0.0, vy_mps=0.0, yaw_rate_radps=0.0),
                0.0,
                Health.FAULT,
                (),
                False,
            )
        ls = self._link.state()
        v = 0.0 if odo is None else odo.linear_mps
        w = 0.0 if odo is None else odo.yaw_rate_radps
        volts = ls.battery_v
        c = self.cfg
        battery = 0.0 if volts is None else (volts - c.battery_empty_v) / (c.battery_full_v - c.battery_empty_v)
        faults = ls.faults
        now = time.monotonic()
        if ls.stats.bus_offs > self._bus_offs_seen:
            self._bus_offs_seen, self._bus_off_at = ls.stats.bus_offs, now
        if self._bus_off_at is not None and now - self._bus_off_at < _BUS_OFF_HOLD_S:
            faults = (*faults, "link.bus_off")
        health = Health.OK if ls.link_ok and not faults else (Health.DEGRADED if ls.link_ok else Health.FAULT)
        return RobotState(
            pose=Pose(x_m=p.x_m, y_m=p.y_m, z_m=0.0, yaw_rad=p.yaw_rad),
            twist=Twist(vx_mps=v * math.cos(p.yaw_rad), vy_mps=v * math.sin(p.yaw_rad), yaw_rate_radps=w),
            battery_frac=min(max(battery, 0.0), 1.0),
            health=health,
            faults=faults,
            link_ok=ls.link_ok,
            note=", ".join(ls.warnings)[:500],
        )

    def halt(self) -> None:
        if self._controller is not None:
            self._controller.cancel()
        elif self._link is not None:
            self._link.stop()
