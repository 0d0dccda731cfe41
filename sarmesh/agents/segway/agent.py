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
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Annotated, Any

from pydantic import Field, ValidationError, model_validator

from sarmesh.agents.common.control.boustrophedon import Grid, boustrophedon_cells, boustrophedon_polygon
from sarmesh.agents.common.control.coverage import cells_covered
from sarmesh.agents.common.control.navigator import Navigator, NavState
from sarmesh.agents.common.control.odometry import DifferentialOdometry
from sarmesh.agents.common.control.pose import Point, Pose2D
from sarmesh.agents.common.control.pure_pursuit import PursuitLimits
from sarmesh.agents.common.runtime import AgentConfig, RobotAgent, RobotState
from sarmesh.errors import ConfigError, LinkError, PlanningError, SarmeshError, TaskFailedError
from sarmesh.middleware import backends
from sarmesh.middleware.capabilities import CapabilityImpl, EStop, Goto, ReturnHome, Survey, Velocity
from sarmesh.middleware.config import Section
from sarmesh.middleware.tasks import TaskContext
from sarmesh.schemas.geometry import Cell, Pose, Twist
from sarmesh.schemas.robot import (
    EStopCapability,
    GotoCapability,
    Health,
    Platform,
    SurveyCapability,
    VelocityCapability,
)
from sarmesh.schemas.tasks import GotoParams, SurveyParams

if TYPE_CHECKING:
    from sarmesh.agents.segway.link import Odometry, SegwayLink

log = logging.getLogger(__name__)

PosFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]

# A latched link e-stop is released by a motion request only this long after it was engaged: longer
# than the teleop deadman (0.5 s) and its 20 Hz loop, so a command fetched just before the e-stop
# arrived can never undo it; anything later was admitted by the runtime after its release.
_ESTOP_RELEASE_GUARD_S = 1.0
_FEEDBACK_PERIOD_S = 0.5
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
    obstacle_margin_m: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = 0.15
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
        self._thread = threading.Thread(target=self._run, name=f"segway-control-{robot_id}", daemon=True)
        self._thread.start()

    def follow(self, ctx: TaskContext, nav: Navigator, on_tick: Callable[[_Job], None] | None = None) -> _Job:
        """Drive ``nav`` until it arrives; raise TaskCanceledError / TaskFailedError otherwise."""
        job = _Job(nav, track=[self._pose().xy])
        with self._lock:
            self._job = job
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
        nav = Navigator([(params.x_m, params.y_m)], a.limits(params.speed_mps, tol))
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
        nav = Navigator(path, a.limits(params.speed_mps, a.cfg.goal_tolerance_m))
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


class _SegwayEStop(EStop):
    def __init__(self, agent: SegwayAgent) -> None:
        super().__init__(EStopCapability(action="stop"))
        self._agent = agent

    def _engage(self) -> None:
        self._agent.estop()


class SegwayAgent(RobotAgent):
    """A Segway RMP 400 (or 200) with goto, velocity, survey, return-home and e-stop."""

    platform = Platform.GROUND

    def __init__(self, robot_id: str, url: str, cfg: SegwayAgentConfig | None = None) -> None:
        super().__init__(robot_id)
        self.cfg = cfg or SegwayAgentConfig()
        self.url = backends.parse_url(url)
        self.model = "segway-rmp200" if (self.url.scheme == "sim" and self.url.host == "rmp200") else "segway-rmp400"
        self._lock = threading.Lock()
        self.odometry = DifferentialOdometry(self.cfg.track_width_m)
        self._last_odo: Odometry | None = None
        self._link: SegwayLink | None = None
        self._controller: _Controller | None = None
        self._estop_at: float | None = None
        self._closed = False
        c = self.cfg
        self.home = Pose(x_m=0.0, y_m=0.0, z_m=0.0, yaw_rad=0.0)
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
            _SegwayEStop(self),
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

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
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
        )

    def controller_for(self, ctx: TaskContext) -> _Controller:
        """The control thread, once a latched link e-stop has gone stale and been released.

        The runtime admits a task only after its own e-stop is released, but a repeating broadcaster
        re-engages the link up to then, so wait out the guard here (cancelable) instead of failing.
        """
        while True:
            try:
                self._release_stale_estop(ctx.task_id)
                break
            except TaskFailedError:
                if not ctx.sleep(0.1):
                    ctx.check()
        if self._controller is None:
            raise TaskFailedError(ctx.task_id, "segway agent is not started")
        return self._controller

    def _release_stale_estop(self, what: str) -> None:
        link = self.link()
        with self._lock:
            at = self._estop_at
            if at is not None and time.monotonic() - at < _ESTOP_RELEASE_GUARD_S:
                raise TaskFailedError(what, "e-stop engaged moments ago")
            self._estop_at = None
        if at is not None:
            link.release_estop()

    def drive(self, linear_mps: float, angular_radps: float) -> None:
        """Direct velocity (m/s, rad/s CCW); the link zeroes it if not renewed within command_timeout_s."""
        link = self.link()
        if linear_mps == 0.0 and angular_radps == 0.0:
            link.stop()
            return
        try:
            self._release_stale_estop("teleop")
        except TaskFailedError:
            log.warning("segway: velocity command dropped, e-stop engaged moments ago")
            return
        link.command(linear_mps, angular_radps)

    def estop(self) -> None:
        """Latch the link's e-stop (zero now, motion refused); non-blocking."""
        with self._lock:
            self._estop_at = time.monotonic()
        if self._controller is not None:
            self._controller.cancel()
        if self._link is not None:
            self._link.estop()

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
