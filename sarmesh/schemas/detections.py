"""Victims and obstacles seen by a robot, in 3D."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from sarmesh.schemas.base import Frac, Id, Message, NonNegInt, StampMs
from sarmesh.schemas.geometry import Point3

DetectionKind = Literal["victim", "obstacle"]


class Detection3D(Message):
    """Published on ``detections/<robot_id>/<kind>``.

    ``detection_id`` is unique per robot (the NCC keys detections by robot and id) and stable on resend.
    """

    detection_id: Id
    robot_id: Id
    seq: NonNegInt
    stamp_ms: StampMs
    kind: DetectionKind
    label: Annotated[str, Field(min_length=1, max_length=64)]
    confidence: Frac
    frame: Literal["mission", "camera"]
    position_m: Point3
    covariance_m2: Annotated[tuple[float, ...], Field(min_length=9, max_length=9)]
    sensor: Literal["camera.stereo", "camera.mono", "camera.thermal", "sensor.gas"]

    @model_validator(mode="after")
    def _covariance_is_psd_diagonal(self) -> Detection3D:
        c = self.covariance_m2
        if c[0] < 0 or c[4] < 0 or c[8] < 0:
            raise ValueError("covariance diagonal must be non-negative")
        if abs(c[1] - c[3]) > 1e-6 * (1 + abs(c[1])) or abs(c[2] - c[6]) > 1e-6 * (1 + abs(c[2])):
            raise ValueError("covariance must be symmetric")
        return self


class DetectionAck(Message):
    """NCC → robot on ``ncc/acks/<robot_id>``: these detections are stored; the outbox may drop them."""

    robot_id: Id
    detection_ids: Annotated[tuple[Id, ...], Field(max_length=10_000)]
    stamp_ms: StampMs
