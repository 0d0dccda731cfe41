"""Detections: 2D hits from the detectors, located in 3D by stereo, converted to Detection3D at the edge."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from sarmesh.errors import VisionError
from sarmesh.schemas.detections import Detection3D
from sarmesh.vision._types import F64Array
from sarmesh.vision.calibration import StereoCalibration
from sarmesh.vision.object_matching import epipolar_distances, pair_depths
from sarmesh.vision.triangulation import covariance, triangulate

Kind = Literal["victim", "obstacle"]
Sensor = Literal["camera.stereo", "camera.mono", "camera.thermal"]


@dataclass(frozen=True)
class Detection2D:
    """A detector's hit in one image: class, confidence 0..1, box ``(x, y, w, h)`` and centre (px)."""

    label: str
    kind: Kind
    confidence: float
    box_px: tuple[int, int, int, int]
    centre_px: tuple[float, float]


@dataclass(frozen=True)
class CameraDetection:
    """A located detection in the (left) camera frame: position (m) and its 3x3 covariance (m²)."""

    label: str
    kind: Kind
    confidence: float
    position_m: F64Array
    covariance_m2: F64Array
    sensor: Sensor
    box_px: tuple[int, int, int, int]


#: Where the worker sends detections (the middleware's outbox ``put``, a publisher, ``list.append``...).
DetectionSink = Callable[[Detection3D], None]


def locate_stereo(
    calib: StereoCalibration,
    left: Sequence[Detection2D],
    right: Sequence[Detection2D],
    *,
    sensor: Sensor = "camera.stereo",
    epipolar_tol_px: float = 6.0,
    depth_range_m: tuple[float, float] = (0.2, 60.0),
    sigma_px: float = 1.0,
) -> list[CameraDetection]:
    """Pair left and right hits of the same label on epipolar lines (greedy by box similarity), triangulate."""
    if not left or not right:
        return []
    cl = np.array([d.centre_px for d in left], np.float64)
    cr = np.array([d.centre_px for d in right], np.float64)
    epi = epipolar_distances(calib, cl, cr)
    depth = pair_depths(calib, cl, cr)
    size_l = np.array([d.box_px[2] * d.box_px[3] for d in left], np.float64)
    size_r = np.array([d.box_px[2] * d.box_px[3] for d in right], np.float64)
    ratio = np.abs(np.log(np.maximum(size_l[:, None], 1) / np.maximum(size_r[None, :], 1)))
    same = np.array([[a.label == b.label for b in right] for a in left])
    with np.errstate(invalid="ignore"):
        ok = same & (epi <= epipolar_tol_px) & (depth >= depth_range_m[0]) & (depth <= depth_range_m[1]) & (ratio < 0.7)
    cost = np.where(ok, epi / epipolar_tol_px + ratio, np.inf)
    pairs = []
    while np.isfinite(cost).any():
        flat = int(np.argmin(cost))
        i, j = flat // cost.shape[1], flat % cost.shape[1]
        pairs.append((i, j))
        cost[i, :] = np.inf
        cost[:, j] = np.inf
    if not pairs:
        return []
    X = triangulate(calib.left, calib.right, cl[[p[0] for p in pairs]], cr[[p[1] for p in pairs]])
    C = covariance(calib.left, calib.right, X, sigma_px)
    out = []
    for k, (i, j) in enumerate(pairs):
        a = left[i]
        out.append(
            CameraDetection(
                a.label, a.kind, float(min(a.confidence, right[j].confidence)), X[k], C[k], sensor, a.box_px
            )
        )
    return out


def to_detection3d(
    det: CameraDetection,
    *,
    detection_id: str,
    robot_id: str,
    seq: int,
    stamp_ms: int,
    frame: Literal["mission", "camera"] = "camera",
    position_m: F64Array | None = None,
    covariance_m2: F64Array | None = None,
) -> Detection3D:
    """The wire message for ``det`` (optionally with a position/covariance already in the mission frame)."""
    p = det.position_m if position_m is None else position_m
    c = det.covariance_m2 if covariance_m2 is None else covariance_m2
    c = 0.5 * (c + c.T)  # exact symmetry for the schema's check
    if not (np.isfinite(p).all() and np.isfinite(c).all()):
        raise VisionError(f"detection {detection_id} has a non-finite position or covariance")
    return Detection3D(
        detection_id=detection_id, robot_id=robot_id, seq=seq, stamp_ms=stamp_ms, kind=det.kind,
        label=det.label, confidence=float(np.clip(det.confidence, 0.0, 1.0)), frame=frame,
        position_m=(float(p[0]), float(p[1]), float(p[2])),
        covariance_m2=tuple(float(v) for v in c.reshape(9)), sensor=det.sensor,
    )  # fmt: skip


SinkFactory = Callable[[dict[str, object]], DetectionSink]
