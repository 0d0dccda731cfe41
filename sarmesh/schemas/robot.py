"""What a robot is (descriptor with capabilities and limits) and how it is doing (telemetry)."""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Literal

from pydantic import Field, model_validator

from sarmesh.schemas.base import Frac, Id, Message, NonNegInt, StampMs, Text, Value
from sarmesh.schemas.geometry import Pose, Twist

PosFloat = Annotated[float, Field(gt=0.0)]

#: Every capability name the registry knows, in the order DESIGN.md lists them.
CAPABILITY_NAMES: tuple[str, ...] = (
    "locomotion.goto",
    "locomotion.velocity",
    "flight",
    "survey.area",
    "camera.stereo",
    "camera.mono",
    "camera.thermal",
    "sensor.gas",
    "payload.drop",
    "estop",
)


class Platform(StrEnum):
    """How a robot moves through the map; selects which traversability layer applies."""

    GROUND = "ground"
    AIR = "air"


class GotoCapability(Value):
    """Drive or fly to a point in the mission frame."""

    name: Literal["locomotion.goto"] = "locomotion.goto"
    max_speed_mps: PosFloat
    min_tolerance_m: PosFloat
    max_range_m: PosFloat = Field(description="farthest goal accepted from the current pose")


class VelocityCapability(Value):
    """Direct velocity commands (teleop); every command expires."""

    name: Literal["locomotion.velocity"] = "locomotion.velocity"
    max_linear_mps: PosFloat
    max_angular_radps: PosFloat
    max_climb_mps: float = Field(0.0, ge=0.0)


class FlightCapability(Value):
    """Take off, land, return home."""

    name: Literal["flight"] = "flight"
    max_altitude_m: PosFloat
    max_climb_mps: PosFloat


class SurveyCapability(Value):
    """Cover an assigned area; the NCC sizes shares by ``speed_mps * sweep_width_m``."""

    name: Literal["survey.area"] = "survey.area"
    speed_mps: PosFloat
    sweep_width_m: PosFloat
    platform: Platform
    min_altitude_m: float = Field(0.0, ge=0.0)
    max_altitude_m: float = Field(0.0, ge=0.0)


class CameraCapability(Value):
    """A camera: stereo, mono or thermal."""

    name: Literal["camera.stereo", "camera.mono", "camera.thermal"]
    width_px: Annotated[int, Field(ge=1, le=20_000)]
    height_px: Annotated[int, Field(ge=1, le=20_000)]
    hfov_deg: Annotated[float, Field(gt=0.0, lt=360.0)]
    baseline_m: float = Field(0.0, ge=0.0, description="stereo baseline; 0 for mono/thermal")


class GasCapability(Value):
    """A gas sensor."""

    name: Literal["sensor.gas"] = "sensor.gas"
    gases: tuple[Annotated[str, Field(max_length=32)], ...]


class PayloadCapability(Value):
    """Drop a payload (first-aid kit, radio relay)."""

    name: Literal["payload.drop"] = "payload.drop"
    count: NonNegInt


class EStopCapability(Value):
    """What the robot does on e-stop: stop the wheels, brake and hold (air), or land."""

    name: Literal["estop"] = "estop"
    action: Literal["stop", "brake_hold", "land"]


Capability = Annotated[
    GotoCapability
    | VelocityCapability
    | FlightCapability
    | SurveyCapability
    | CameraCapability
    | GasCapability
    | PayloadCapability
    | EStopCapability,
    Field(discriminator="name"),
]


class RobotDescriptor(Message):
    """Served on ``robots/<id>/descriptor``. ``boot_id`` changes on every agent start."""

    robot_id: Id
    boot_id: Id
    platform: Platform
    model: Annotated[str, Field(max_length=64)]
    capabilities: Annotated[tuple[Capability, ...], Field(max_length=32)]
    endurance_s: PosFloat
    stamp_ms: StampMs

    @model_validator(mode="after")
    def _unique_capabilities(self) -> RobotDescriptor:
        names = [c.name for c in self.capabilities]
        if len(names) != len(set(names)):
            raise ValueError(f"capability listed twice: {sorted(names)}")
        return self

    def capability(self, name: str) -> Capability | None:
        """The capability called ``name``, or None when the robot lacks it."""
        return next((c for c in self.capabilities if c.name == name), None)

    def has(self, name: str) -> bool:
        """True when the robot advertises ``name``."""
        return self.capability(name) is not None


class Mode(StrEnum):
    """What the robot is doing right now."""

    IDLE = "idle"
    EXECUTING = "executing"
    TELEOP = "teleop"
    ESTOPPED = "estopped"
    RETURNING = "returning"
    FAULT = "fault"


class Health(StrEnum):
    """Coarse health; ``faults`` names the reasons."""

    OK = "ok"
    DEGRADED = "degraded"
    FAULT = "fault"


class Telemetry(Message):
    """Published on ``robots/<id>/telemetry`` (10 Hz by default)."""

    robot_id: Id
    seq: NonNegInt
    stamp_ms: StampMs
    pose: Pose
    twist: Twist
    battery_frac: Frac
    mode: Mode
    health: Health
    faults: Annotated[tuple[Annotated[str, Field(max_length=64)], ...], Field(max_length=32)] = ()
    current_task_id: Id | None = None
    link_ok: bool = True
    note: Text = ""
