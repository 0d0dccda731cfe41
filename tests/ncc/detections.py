"""Detection factories for NCC tests."""

from __future__ import annotations

from typing import Any

from sarmesh.ncc.victim_registry import DetectionRecord

COV = (0.25, 0.0, 0.0, 0.0, 0.25, 0.0, 0.0, 0.0, 0.25)


def det(
    did: str,
    x: float,
    y: float,
    robot: str = "r1",
    kind: str = "victim",
    label: str = "person",
    stamp_ms: int = 1000,
    **over: Any,
) -> DetectionRecord:
    fields: dict[str, object] = dict(
        detection_id=did,
        robot_id=robot,
        seq=0,
        stamp_ms=stamp_ms,
        kind=kind,
        label=label,
        confidence=0.8,
        position_m=(x, y, 0.0),
        covariance_m2=COV,
        sensor="camera.stereo",
    )
    fields.update(over)
    return DetectionRecord(**fields)  # type: ignore[arg-type]
