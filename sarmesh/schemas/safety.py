"""Messages that stop or directly move a robot. Both carry an expiry or a sequence to stay safe."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from sarmesh.schemas.base import Id, Message, NonNegInt, StampMs, Text


class EStop(Message):
    """On ``estop``. ``robot_id`` None means every robot. ``engage=False`` releases a held e-stop."""

    issuer: Id
    seq: NonNegInt
    stamp_ms: StampMs
    engage: bool
    robot_id: Id | None = None
    reason: Text = ""


class Teleop(Message):
    """On ``robots/<id>/teleop``. The robot stops ``expires_ms`` after receipt unless a newer one arrives."""

    robot_id: Id
    issuer: Id
    seq: NonNegInt
    stamp_ms: StampMs
    linear_mps: Annotated[float, Field(ge=-50.0, le=50.0)]
    angular_radps: Annotated[float, Field(ge=-20.0, le=20.0)]
    climb_mps: Annotated[float, Field(ge=-20.0, le=20.0)] = 0.0
    expires_ms: Annotated[int, Field(ge=1, le=500)] = 500
