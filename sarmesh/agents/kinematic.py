"""A kinematic robot: a unicycle integrated in software, the middleware's own test double.

It stands where python-can's ``virtual`` bus stands: a real agent with real capabilities on a real
session, whose "hardware" is a 50 Hz integrator. The foundation demo and the middleware integration
tests use it; the Segway and drone agents replace it with their protocol links.
URL: ``kinematic://?x=0&y=0&yaw=0&speed=1.5&drain=0.0005`` (start pose m/rad, max speed m/s, battery/s).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence

from sarmesh.errors import ConfigError, TaskFailedError
from sarmesh.middleware.backends import parse_url
from sarmesh.middleware.capabilities import CallbackEStop, CapabilityImpl, Goto, ReturnHome, Survey, Velocity
from sarmesh.middleware.tasks import TaskContext
from sarmesh.schemas.geometry import Cell, Pose, Twist
from sarmesh.schemas.robot import (
    EStopCapability,
    GotoCapability,
    Platform,
    SurveyCapability,
    VelocityCapability,
)
from sarmesh.schemas.tasks import GotoParams, SurveyParams

from .common.runtime import AgentConfig, RobotAgent, RobotState

_HZ = 50.0


class _Body:
    """Unicycle state and its integrator thread. Commands are (v, w); each one expires after 0.5 s."""

    def __init__(self, x: float, y: float, yaw: float, drain_per_s: float) -> None:
        self.lock = threading.Lock()
        self.x, self.y, self.yaw = x, y, yaw
        self.v = self.w = 0.0
        self.battery = 1.0
        self._drain = drain_per_s
        self._cmd_until = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="kinematic-body", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def command(self, v: float, w: float) -> None:
        with self.lock:
            self.v, self.w = v, w
            self._cmd_until = time.monotonic() + 0.5

    def halt(self) -> None:
        with self.lock:
            self.v = self.w = 0.0
            self._cmd_until = 0.0

    def _run(self) -> None:
        dt = 1.0 / _HZ
        while not self._stop.wait(dt):
            with self.lock:
                if time.monotonic() > self._cmd_until:
                    self.v = self.w = 0.0
                self.yaw = math.atan2(math.sin(self.yaw + self.w * dt), math.cos(self.yaw + self.w * dt))
                self.x += self.v * math.cos(self.yaw) * dt
                self.y += self.v * math.sin(self.yaw) * dt
                self.battery = max(0.0, self.battery - self._drain * dt * (1.0 + abs(self.v)))

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)


def _drive_to(body: _Body, ctx: TaskContext, x: float, y: float, tol: float, vmax: float, wmax: float) -> None:
    """Turn toward the goal and drive; a proportional law, re-commanded at 50 Hz until within ``tol``."""
    while True:
        with body.lock:
            dx, dy, yaw = x - body.x, y - body.y, body.yaw
        dist = math.hypot(dx, dy)
        if dist <= tol:
            body.halt()
            return
        err = math.atan2(math.sin(math.atan2(dy, dx) - yaw), math.cos(math.atan2(dy, dx) - yaw))
        w = max(-wmax, min(wmax, 3.0 * err))
        v = 0.0 if abs(err) > 0.6 else min(vmax, 1.5 * dist) * math.cos(err)
        body.command(v, w)
        if not ctx.sleep(1.0 / _HZ):
            body.halt()
            ctx.check()


class _Goto(Goto):
    def __init__(self, spec: GotoCapability, body: _Body, wmax: float) -> None:
        super().__init__(spec, lambda: Pose(x_m=body.x, y_m=body.y, z_m=0.0, yaw_rad=body.yaw))
        self._body, self._wmax = body, wmax

    def _goto(self, ctx: TaskContext, params: GotoParams) -> None:
        vmax = params.speed_mps or self.spec.max_speed_mps
        _drive_to(self._body, ctx, params.x_m, params.y_m, params.tolerance_m, vmax, self._wmax)
        ctx.feedback(1.0, "arrived")


class _Velocity(Velocity):
    def __init__(self, spec: VelocityCapability, body: _Body) -> None:
        super().__init__(spec)
        self._body = body

    def _command(self, linear_mps: float, angular_radps: float, climb_mps: float) -> None:
        self._body.command(linear_mps, angular_radps)


def serpentine(cells: Sequence[Cell]) -> list[Cell]:
    """Visit order: rows bottom to top, alternating direction (a boustrophedon over grid cells)."""
    rows: dict[int, list[int]] = {}
    for r, c in cells:
        rows.setdefault(r, []).append(c)
    order: list[Cell] = []
    for i, r in enumerate(sorted(rows)):
        cols = sorted(rows[r], reverse=bool(i % 2))
        order.extend((r, c) for c in cols)
    return order


class _Survey(Survey):
    def __init__(self, spec: SurveyCapability, body: _Body, wmax: float) -> None:
        super().__init__(spec)
        self._body, self._wmax = body, wmax

    def _survey(self, ctx: TaskContext, params: SurveyParams) -> None:
        if params.grid is None:
            raise TaskFailedError(ctx.task_id, "the kinematic robot surveys grid cells only")
        grid = params.grid
        order = serpentine(params.cells)
        vmax = params.speed_mps or self.spec.speed_mps
        done: list[Cell] = []
        for i, cell in enumerate(order):
            x, y = grid.cell_center(*cell)
            _drive_to(self._body, ctx, x, y, max(0.2, grid.cell_size_m * 0.3), vmax, self._wmax)
            done.append(cell)
            if len(done) >= 8 or i + 1 == len(order):
                ctx.feedback((i + 1) / len(order), f"{i + 1}/{len(order)} cells", tuple(done))
                done = []


class KinematicAgent(RobotAgent):
    """A ground robot with goto, velocity, survey and e-stop, integrated in software."""

    platform = Platform.GROUND
    model = "kinematic-unicycle"

    def __init__(self, robot_id: str, url: str = "kinematic://") -> None:
        super().__init__(robot_id)
        q = parse_url(url).query
        try:
            x, y, yaw = float(q.get("x", 0)), float(q.get("y", 0)), float(q.get("yaw", 0))
            vmax, drain = float(q.get("speed", 1.5)), float(q.get("drain", 0.0005))
        except ValueError as exc:
            raise ConfigError(f"kinematic backend URL {url!r}: {exc}") from exc
        if not all(math.isfinite(v) for v in (x, y, yaw, vmax, drain)) or vmax <= 0:
            raise ConfigError(f"kinematic backend URL {url!r} has non-finite or non-positive values")
        self.body = _Body(x, y, yaw, drain)
        self.home = Pose(x_m=x, y_m=y, z_m=0.0, yaw_rad=yaw)
        wmax = 2.0
        goto = _Goto(GotoCapability(max_speed_mps=vmax, min_tolerance_m=0.02, max_range_m=1000.0), self.body, wmax)
        self._caps: list[CapabilityImpl] = [
            goto,
            _Velocity(VelocityCapability(max_linear_mps=vmax, max_angular_radps=wmax), self.body),
            _Survey(SurveyCapability(speed_mps=vmax, sweep_width_m=1.0, platform=Platform.GROUND), self.body, wmax),
            ReturnHome(goto, self.home),
            CallbackEStop(EStopCapability(action="stop"), self.body.halt),
        ]

    @classmethod
    def from_config(cls, cfg: AgentConfig) -> KinematicAgent:
        """Build from an agent config (``[robot] backend = "kinematic://..."``)."""
        return cls(cfg.robot.id, cfg.robot.backend)

    def capabilities(self) -> Sequence[CapabilityImpl]:
        return self._caps

    def state(self) -> RobotState:
        b = self.body
        with b.lock:
            pose = Pose(x_m=b.x, y_m=b.y, z_m=0.0, yaw_rad=b.yaw)
            twist = Twist(vx_mps=b.v * math.cos(b.yaw), vy_mps=b.v * math.sin(b.yaw), yaw_rate_radps=b.w)
            battery = b.battery
        return RobotState(pose=pose, twist=twist, battery_frac=battery)

    def halt(self) -> None:
        self.body.halt()

    def start(self) -> None:
        self.body.start()

    def close(self) -> None:
        self.body.close()
