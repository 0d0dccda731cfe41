"""Capabilities, not robots: one abstract class per capability, a narrow hook per backend.

The base class owns the public behaviour (limit checks against the advertised spec, the task kinds it
serves); a backend fills the protected ``_hook``. An agent composes the capabilities its robot has and
the runtime advertises their specs and serves their task kinds. Hooks run on the task's own thread and
must return promptly once ``ctx.cancelled`` is set.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping

from sarmesh.middleware.tasks import ConcurrencyPolicy, TaskContext, TaskKind
from sarmesh.schemas.geometry import Pose
from sarmesh.schemas.robot import (
    CameraCapability,
    Capability,
    EStopCapability,
    FlightCapability,
    GotoCapability,
    PayloadCapability,
    SurveyCapability,
    VelocityCapability,
)
from sarmesh.schemas.tasks import (
    CaptureParams,
    DropParams,
    GotoParams,
    LandParams,
    ReturnHomeParams,
    SurveyParams,
    TakeoffParams,
    TaskRequest,
    VelocityParams,
)

PoseSource = Callable[[], Pose]


class CapabilityImpl(ABC):
    """Common shape: an advertised spec and the task kinds served."""

    spec: Capability

    def task_kinds(self) -> Mapping[str, TaskKind]:
        """Task kind → how to run it. Capabilities without tasks (e-stop) serve none."""
        return {}


class Goto(CapabilityImpl):
    """``locomotion.goto``: drive or fly to a mission-frame point."""

    def __init__(self, spec: GotoCapability, pose: PoseSource) -> None:
        self.spec: GotoCapability = spec
        self._pose = pose

    def validate(self, req: TaskRequest) -> str | None:
        """Reject goals beyond the advertised range, speed or tolerance."""
        p = req.params
        assert isinstance(p, GotoParams)
        here = self._pose()
        dist = math.hypot(p.x_m - here.x_m, p.y_m - here.y_m)
        if dist > self.spec.max_range_m:
            return f"goal {dist:.1f} m away exceeds max_range_m {self.spec.max_range_m:g}"
        if p.speed_mps is not None and p.speed_mps > self.spec.max_speed_mps:
            return f"speed {p.speed_mps:g} m/s exceeds max_speed_mps {self.spec.max_speed_mps:g}"
        if p.tolerance_m < self.spec.min_tolerance_m:
            return f"tolerance {p.tolerance_m:g} m is below min_tolerance_m {self.spec.min_tolerance_m:g}"
        return None

    def run(self, ctx: TaskContext) -> None:
        """Drive to the goal; raise a TaskError on failure."""
        assert isinstance(ctx.params, GotoParams)
        self._goto(ctx, ctx.params)

    @abstractmethod
    def _goto(self, ctx: TaskContext, params: GotoParams) -> None:
        """Backend hook: reach ``params`` within its tolerance, honouring ``ctx.cancelled``."""

    def task_kinds(self) -> Mapping[str, TaskKind]:
        return {"locomotion.goto": TaskKind(self.run, self.validate, group="motion", policy=ConcurrencyPolicy.PREEMPT)}


class Velocity(CapabilityImpl):
    """``locomotion.velocity``: direct commands that always expire."""

    def __init__(self, spec: VelocityCapability) -> None:
        self.spec: VelocityCapability = spec

    def clamp(self, linear_mps: float, angular_radps: float, climb_mps: float = 0.0) -> tuple[float, float, float]:
        """Limit a command to the advertised maxima."""
        s = self.spec
        return (
            max(-s.max_linear_mps, min(s.max_linear_mps, linear_mps)),
            max(-s.max_angular_radps, min(s.max_angular_radps, angular_radps)),
            max(-s.max_climb_mps, min(s.max_climb_mps, climb_mps)),
        )

    def validate(self, req: TaskRequest) -> str | None:
        """Reject commands beyond the advertised limits instead of silently clamping them."""
        p = req.params
        assert isinstance(p, VelocityParams)
        if abs(p.linear_mps) > self.spec.max_linear_mps:
            return f"linear {p.linear_mps:g} m/s exceeds max_linear_mps {self.spec.max_linear_mps:g}"
        if abs(p.angular_radps) > self.spec.max_angular_radps:
            return f"angular {p.angular_radps:g} rad/s exceeds max_angular_radps {self.spec.max_angular_radps:g}"
        return None

    def command(self, linear_mps: float, angular_radps: float, climb_mps: float = 0.0) -> None:
        """Apply one command (clamped); the caller renews it or stops."""
        self._command(*self.clamp(linear_mps, angular_radps, climb_mps))

    def run(self, ctx: TaskContext) -> None:
        """Hold the velocity for the task's duration, then stop."""
        p = ctx.params
        assert isinstance(p, VelocityParams)
        try:
            self.command(p.linear_mps, p.angular_radps, p.climb_mps)
            ctx.sleep(p.duration_s)
        finally:
            self._command(0.0, 0.0, 0.0)

    @abstractmethod
    def _command(self, linear_mps: float, angular_radps: float, climb_mps: float) -> None:
        """Backend hook: set the velocity now (non-blocking)."""

    def task_kinds(self) -> Mapping[str, TaskKind]:
        return {
            "locomotion.velocity": TaskKind(self.run, self.validate, group="motion", policy=ConcurrencyPolicy.PREEMPT)
        }


class Flight(CapabilityImpl):
    """``flight``: take off, land, return home."""

    def __init__(self, spec: FlightCapability) -> None:
        self.spec: FlightCapability = spec

    def validate(self, req: TaskRequest) -> str | None:
        """Reject takeoffs above the advertised ceiling."""
        p = req.params
        if isinstance(p, TakeoffParams) and p.altitude_m > self.spec.max_altitude_m:
            return f"altitude {p.altitude_m:g} m exceeds max_altitude_m {self.spec.max_altitude_m:g}"
        return None

    def run(self, ctx: TaskContext) -> None:
        """Dispatch to the hook for the task kind."""
        p = ctx.params
        if isinstance(p, TakeoffParams):
            self._takeoff(ctx, p.altitude_m)
        elif isinstance(p, LandParams):
            self._land(ctx)
        elif isinstance(p, ReturnHomeParams):
            self._return_home(ctx)

    @abstractmethod
    def _takeoff(self, ctx: TaskContext, altitude_m: float) -> None: ...
    @abstractmethod
    def _land(self, ctx: TaskContext) -> None: ...
    @abstractmethod
    def _return_home(self, ctx: TaskContext) -> None: ...

    def task_kinds(self) -> Mapping[str, TaskKind]:
        kind = TaskKind(self.run, self.validate, group="motion", policy=ConcurrencyPolicy.PREEMPT)
        return {"flight.takeoff": kind, "flight.land": kind, "flight.return_home": kind}


class ReturnHome(CapabilityImpl):
    """``flight.return_home`` for a ground robot: drive back to where it started."""

    def __init__(self, goto: Goto, home: Pose) -> None:
        self._goto = goto
        self.home = home
        self.spec = goto.spec

    def run(self, ctx: TaskContext) -> None:
        """Drive home through the goto hook."""
        self._goto._goto(ctx, GotoParams(x_m=self.home.x_m, y_m=self.home.y_m, tolerance_m=0.5))

    def task_kinds(self) -> Mapping[str, TaskKind]:
        return {"flight.return_home": TaskKind(self.run, group="motion", policy=ConcurrencyPolicy.PREEMPT)}


class Survey(CapabilityImpl):
    """``survey.area``: cover an assigned area; the robot plans its own path inside it."""

    def __init__(self, spec: SurveyCapability) -> None:
        self.spec: SurveyCapability = spec

    def validate(self, req: TaskRequest) -> str | None:
        """Reject altitudes outside the advertised band (aircraft) and empty areas."""
        p = req.params
        assert isinstance(p, SurveyParams)
        if p.altitude_m is not None and self.spec.max_altitude_m > 0:
            lo, hi = self.spec.min_altitude_m, self.spec.max_altitude_m
            if not lo <= p.altitude_m <= hi:
                return f"altitude {p.altitude_m:g} m outside [{lo:g}, {hi:g}] m"
        return None

    def run(self, ctx: TaskContext) -> None:
        """Cover the area; feedback carries progress and covered cells."""
        assert isinstance(ctx.params, SurveyParams)
        self._survey(ctx, ctx.params)

    @abstractmethod
    def _survey(self, ctx: TaskContext, params: SurveyParams) -> None:
        """Backend hook: sweep the area, report progress with ``ctx.feedback``."""

    def task_kinds(self) -> Mapping[str, TaskKind]:
        # A newer assignment replaces the old one: preempt.
        return {"survey.area": TaskKind(self.run, self.validate, group="motion", policy=ConcurrencyPolicy.PREEMPT)}


class Camera(CapabilityImpl):
    """``camera.*``: capture images on request (detections flow separately from the vision worker)."""

    def __init__(self, spec: CameraCapability) -> None:
        self.spec: CameraCapability = spec

    def run(self, ctx: TaskContext) -> None:
        """Capture ``count`` images ``interval_s`` apart."""
        p = ctx.params
        assert isinstance(p, CaptureParams)
        for i in range(p.count):
            ctx.check()
            self._capture(ctx, i)
            ctx.feedback((i + 1) / p.count, f"image {i + 1}/{p.count}")
            if i + 1 < p.count and not ctx.sleep(p.interval_s):
                ctx.check()

    @abstractmethod
    def _capture(self, ctx: TaskContext, index: int) -> None: ...

    def task_kinds(self) -> Mapping[str, TaskKind]:
        return {"camera.capture": TaskKind(self.run, group=self.spec.name, policy=ConcurrencyPolicy.REJECT)}


class PayloadDrop(CapabilityImpl):
    """``payload.drop``: release one payload where the robot is (``spec.count`` of them on board).

    The base class counts what is left and refuses once empty; a release the backend could not confirm
    still counts as used, because a payload that may have fallen must never be reported as on board."""

    def __init__(self, spec: PayloadCapability) -> None:
        self.spec: PayloadCapability = spec
        self._released = 0
        self._sent = False

    @property
    def remaining(self) -> int:
        """Payloads still on board."""
        return max(0, self.spec.count - self._released)

    def validate(self, req: TaskRequest) -> str | None:
        """Refuse when nothing is left on board."""
        if self.remaining == 0:
            return f"no payload left on board (all {self.spec.count} released)"
        return None

    def run(self, ctx: TaskContext) -> None:
        """Release one payload; feedback says where and how many remain."""
        assert isinstance(ctx.params, DropParams)
        index = self._released + 1
        self._sent = False
        try:
            where = self._release(ctx, index)
        finally:
            if self._sent:
                self._released += 1
        ctx.feedback(1.0, f"payload {index}/{self.spec.count} released {where}; {self.remaining} left")

    def mark_sent(self) -> None:
        """For the hook: the release command is about to go out (from here on the payload counts as used)."""
        self._sent = True

    @abstractmethod
    def _release(self, ctx: TaskContext, index: int) -> str:
        """Backend hook: check it is safe, call :meth:`mark_sent` right before the actuator command,
        release payload ``index`` and return where it happened (text). Raise a TaskError otherwise."""

    def task_kinds(self) -> Mapping[str, TaskKind]:
        return {"payload.drop": TaskKind(self.run, self.validate, group="payload", policy=ConcurrencyPolicy.REJECT)}


class EStop(CapabilityImpl):
    """``estop``: what the robot does when stopped. Latched by the runtime; the hook must not block."""

    def __init__(self, spec: EStopCapability) -> None:
        self.spec: EStopCapability = spec

    def engage(self) -> None:
        """Stop now (called from a Zenoh thread: the hook must only command, never wait)."""
        self._engage()

    def release(self) -> None:
        """The e-stop was released: the robot may accept new work (it stays halted until given some)."""
        self._release()

    @abstractmethod
    def _engage(self) -> None: ...

    def _release(self) -> None:
        """Backend hook for release; the default keeps nothing latched below the runtime."""


class CallbackEStop(EStop):
    """An e-stop whose hooks are the agent's own methods, so an agent needs no class of its own for it."""

    def __init__(
        self, spec: EStopCapability, engage: Callable[[], None], release: Callable[[], None] | None = None
    ) -> None:
        super().__init__(spec)
        self._on_engage, self._on_release = engage, release

    def _engage(self) -> None:
        self._on_engage()

    def _release(self) -> None:
        if self._on_release is not None:
            self._on_release()
