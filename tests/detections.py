"""Detection3D messages as robots publish them, for tests that feed the mesh."""

from __future__ import annotations

import time
from typing import Any

from sarmesh.schemas.detections import Detection3D

COV = (0.2, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.2)


def detection3d(det_id: str, x: float, y: float, robot: str = "spotter", **over: Any) -> Detection3D:
    """A victim (person, thermal camera) at mission-frame (x, y, 0) seen now; ``over`` replaces any field."""
    fields: dict[str, Any] = {
        "detection_id": det_id,
        "robot_id": robot,
        "seq": 1,
        "stamp_ms": time.time_ns() // 1_000_000,
        "kind": "victim",
        "label": "person",
        "confidence": 0.8,
        "frame": "mission",
        "position_m": (x, y, 0.0),
        "covariance_m2": COV,
        "sensor": "camera.thermal",
    }
    fields.update(over)
    return Detection3D(**fields)
