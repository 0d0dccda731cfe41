"""The one task lifecycle: submitted → accepted | rejected → feedback… → exactly one terminal state."""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Literal

from pydantic import Field, model_validator

from sarmesh.schemas.base import Frac, Id, Message, NonNegInt, StampMs, Text, Value
from sarmesh.schemas.geometry import Cell, GridSpec, Point2, Polygon

Speed = Annotated[float, Field(gt=0.0, le=100.0)]
Altitude = Annotated[float, Field(ge=0.0, le=10_000.0)]


class GotoParams(Value):
    """Go to a mission-frame point; ``z_m`` is altitude above home for aircraft, ignored on the ground."""

    kind: Literal["locomotion.goto"] = "locomotion.goto"
    x_m: float
    y_m: float
    z_m: Altitude | None = None
    tolerance_m: Annotated[float, Field(gt=0.0, le=100.0)] = 0.1
    speed_mps: Speed | None = None


class VelocityParams(Value):
    """Hold a velocity for at most ``duration_s``, then stop."""

    kind: Literal["locomotion.velocity"] = "locomotion.velocity"
    linear_mps: float
    angular_radps: float
    climb_mps: float = 0.0
    duration_s: Annotated[float, Field(gt=0.0, le=10.0)]


class TakeoffParams(Value):
    """Arm and climb to ``altitude_m`` above home."""

    kind: Literal["flight.takeoff"] = "flight.takeoff"
    altitude_m: Annotated[float, Field(gt=0.0, le=10_000.0)]


class LandParams(Value):
    """Land where the aircraft is."""

    kind: Literal["flight.land"] = "flight.land"


class ReturnHomeParams(Value):
    """Return to the launch point (and land, for aircraft)."""

    kind: Literal["flight.return_home"] = "flight.return_home"


class SurveyParams(Value):
    """Cover an area given as a polygon or as grid cells; the robot plans its own path inside it."""

    kind: Literal["survey.area"] = "survey.area"
    polygon: Polygon | None = None
    grid: GridSpec | None = None
    cells: Annotated[tuple[Cell, ...], Field(max_length=1_000_000)] = ()
    path_hint_m: Annotated[tuple[Point2, ...], Field(max_length=100_000)] = ()
    sweep_width_m: Annotated[float, Field(gt=0.0, le=1000.0)]
    speed_mps: Speed | None = None
    altitude_m: Altitude | None = None
    assignment_version: NonNegInt = 0
    plan_id: Id | None = None

    @model_validator(mode="after")
    def _one_area(self) -> SurveyParams:
        by_cells = self.grid is not None and len(self.cells) > 0
        if (self.polygon is not None) == by_cells:
            raise ValueError("give exactly one area: a polygon, or a grid with at least one cell")
        if self.grid is not None:
            bad = [c for c in self.cells if c[0] >= self.grid.height or c[1] >= self.grid.width]
            if bad:
                raise ValueError(f"cells outside the {self.grid.height}x{self.grid.width} grid: {bad[:3]}")
        return self


class CaptureParams(Value):
    """Take ``count`` images ``interval_s`` apart with the named camera."""

    kind: Literal["camera.capture"] = "camera.capture"
    camera: Literal["camera.stereo", "camera.mono", "camera.thermal"]
    count: Annotated[int, Field(ge=1, le=10_000)] = 1
    interval_s: Annotated[float, Field(ge=0.0, le=3600.0)] = 0.0


class DropParams(Value):
    """Release one payload where the robot is."""

    kind: Literal["payload.drop"] = "payload.drop"


class SampleParams(Value):
    """Read a sensor for ``duration_s``."""

    kind: Literal["sensor.sample"] = "sensor.sample"
    sensor: Literal["sensor.gas"] = "sensor.gas"
    duration_s: Annotated[float, Field(gt=0.0, le=3600.0)]


TaskParams = Annotated[
    GotoParams
    | VelocityParams
    | TakeoffParams
    | LandParams
    | ReturnHomeParams
    | SurveyParams
    | CaptureParams
    | DropParams
    | SampleParams,
    Field(discriminator="kind"),
]

#: The capabilities a task kind can run on (any one suffices); dispatchers check a robot's descriptor.
REQUIRED_CAPABILITY: dict[str, tuple[str, ...]] = {
    "locomotion.goto": ("locomotion.goto",),
    "locomotion.velocity": ("locomotion.velocity",),
    "flight.takeoff": ("flight",),
    "flight.land": ("flight",),
    # An aircraft returns home by flight; a ground robot drives home with its goto.
    "flight.return_home": ("flight", "locomotion.goto"),
    "survey.area": ("survey.area",),
    "camera.capture": ("camera.mono",),
    "payload.drop": ("payload.drop",),
    "sensor.sample": ("sensor.gas",),
}


def required_capability(params: TaskParams) -> tuple[str, ...]:
    """The capabilities ``params`` can run on, any one of them (a capture needs the named camera)."""
    if isinstance(params, CaptureParams):
        return (params.camera,)
    return REQUIRED_CAPABILITY[params.kind]


class TaskRequest(Message):
    """Sent as a query on ``robots/<id>/tasks``. Resubmitting the same ``task_id`` is idempotent."""

    op: Literal["submit"] = "submit"
    task_id: Id
    robot_id: Id
    issuer: Id
    stamp_ms: StampMs
    timeout_s: Annotated[float, Field(gt=0.0, le=7 * 24 * 3600.0)]
    params: TaskParams


class TaskCancel(Message):
    """Sent as a query on ``robots/<id>/tasks`` to cancel a running task."""

    op: Literal["cancel"] = "cancel"
    task_id: Id
    issuer: Id
    reason: Text = ""


TaskCommand = Annotated[TaskRequest | TaskCancel, Field(discriminator="op")]


class TaskState(StrEnum):
    """Lifecycle states; the last four are terminal and exactly one of them ends every accepted task."""

    SUBMITTED = "submitted"
    ACCEPTED = "accepted"
    REJECTED = "rejected"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELED = "canceled"
    TIMED_OUT = "timed_out"

    @property
    def terminal(self) -> bool:
        """True for a state no task ever leaves."""
        return self in _TERMINAL


_TERMINAL = frozenset(
    {TaskState.REJECTED, TaskState.SUCCEEDED, TaskState.FAILED, TaskState.CANCELED, TaskState.TIMED_OUT}
)


class TaskAck(Message):
    """The reply to a TaskRequest or TaskCancel: accepted, or rejected with a reason."""

    task_id: Id
    robot_id: Id
    accepted: bool
    state: TaskState
    reason: Text = ""
    duplicate: bool = False


class TaskStatus(Message):
    """Published on ``robots/<id>/tasks/<task_id>``: feedback, then exactly one terminal status."""

    task_id: Id
    robot_id: Id
    seq: NonNegInt
    stamp_ms: StampMs
    state: TaskState
    progress_frac: Frac = 0.0
    message: Text = ""
    covered_cells: Annotated[tuple[Cell, ...], Field(max_length=100_000)] = ()
