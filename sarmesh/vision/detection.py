"""Detections: 2D hits from the detectors, located in 3D by stereo, converted to Detection3D at the edge."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from sarmesh.errors import VisionError
from sarmesh.schemas.detections import Detection3D
from sarmesh.vision._types import AnyArray, F64Array
from sarmesh.vision.box_disparity import match_box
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
    images: tuple[AnyArray, AnyArray] | None = None,
) -> list[CameraDetection]:
    """Pair left and right hits of the same label on epipolar lines (greedy by box similarity), triangulate.

    With ``images`` (the left and right frames the hits came from), each pair's right point is where the
    left box's pixels correlate best near the right hit (:mod:`box_disparity`), not the right box's centre:
    for detectors whose boxes sit on a coarse grid (HOG), that is the difference between a depth off by
    tens of per cent and one off by a few. A left hit the detector missed in the right image is then
    looked for there along its epipolar line (the depths of ``depth_range_m``), and kept only where one
    place clearly correlates best."""
    pairs: list[tuple[int, int]] = []
    cl = np.array([d.centre_px for d in left], np.float64).reshape(-1, 2)
    cr = np.array([d.centre_px for d in right], np.float64).reshape(-1, 2)
    if left and right:
        epi = epipolar_distances(calib, cl, cr)
        depth = pair_depths(calib, cl, cr)
        size_l = np.array([d.box_px[2] * d.box_px[3] for d in left], np.float64)
        size_r = np.array([d.box_px[2] * d.box_px[3] for d in right], np.float64)
        ratio = np.abs(np.log(np.maximum(size_l[:, None], 1) / np.maximum(size_r[None, :], 1)))
        same = np.array([[a.label == b.label for b in right] for a in left])
        with np.errstate(invalid="ignore"):
            ok = (
                same
                & (epi <= epipolar_tol_px)
                & (depth >= depth_range_m[0])
                & (depth <= depth_range_m[1])
                & (ratio < 0.7)
            )
        cost = np.where(ok, epi / epipolar_tol_px + ratio, np.inf)
        while np.isfinite(cost).any():
            flat = int(np.argmin(cost))
            i, j = flat // cost.shape[1], flat % cost.shape[1]
            pairs.append((i, j))
            cost[i, :] = np.inf
            cost[:, j] = np.inf
    found: list[tuple[int, F64Array, float]] = []  # left hit, right point, confidence
    for i, j in pairs:
        point = cr[j]
        if images is not None:
            w, h = right[j].box_px[2:]
            hit = match_box(
                images[0], images[1], left[i].box_px, left[i].centre_px, right[j].centre_px, (w / 2, h / 10)
            )
            if hit is not None and _on_epipolar(calib, cl[i], hit, epipolar_tol_px):
                point = np.array(hit[:2])
        found.append((i, point, float(min(left[i].confidence, right[j].confidence))))
    if images is not None:
        paired = {i for i, _ in pairs}
        # What the pairs found is not where a missed object is (two people look alike).
        taken = [
            (float(pt[0]) - right[j].box_px[2] / 2, float(pt[0]) + right[j].box_px[2] / 2)
            for (_, j), (_, pt, _) in zip(pairs, found, strict=True)
        ]
        for i in (i for i in range(len(left)) if i not in paired):
            point = _search_epipolar(calib, images, left[i], depth_range_m, epipolar_tol_px, taken)
            if point is not None:
                found.append((i, point, left[i].confidence))
    if not found:
        return []
    X = triangulate(calib.left, calib.right, cl[[f[0] for f in found]], np.array([f[1] for f in found]))
    C = covariance(calib.left, calib.right, X, sigma_px)
    out = []
    for k, (i, _, conf) in enumerate(found):
        a = left[i]
        if depth_range_m[0] <= X[k][2] <= depth_range_m[1]:
            out.append(CameraDetection(a.label, a.kind, conf, X[k], C[k], sensor, a.box_px))
    return out


_UNIQUE = 0.1  # a one-image hit's best correlation must beat any other place along its line by this


def _on_epipolar(calib: StereoCalibration, uv_left: F64Array, hit: tuple[float, float, float], tol: float) -> bool:
    return bool(epipolar_distances(calib, uv_left.reshape(1, 2), np.array([hit[:2]]))[0, 0] <= tol)


def _search_epipolar(
    calib: StereoCalibration,
    images: tuple[AnyArray, AnyArray],
    hit: Detection2D,
    depth_range_m: tuple[float, float],
    tol: float,
    taken_u: Sequence[tuple[float, float]],
) -> F64Array | None:
    """The right-image point of a left hit found by its pixels alone, on the segment of its epipolar line
    that the depth range projects to (clipped to the image), outside the ``taken_u`` columns."""
    ray = np.append(calib.left.normalised(np.array([hit.centre_px]))[0], 1.0)
    # Far depths all project within a pixel of the point at infinity: 10 km stands in for an open range.
    near, far = depth_range_m[0], min(depth_range_m[1], 1e4)
    world = (np.stack([ray * near, ray * far]) - calib.left.t) @ calib.left.R  # left camera frame -> world
    ends = calib.right.project(world)
    if not np.isfinite(ends).all():
        return None
    h, w = images[1].shape[:2]
    ends = np.clip(ends, [0.0, 0.0], [w - 1.0, h - 1.0])
    mid = ends.mean(axis=0)
    half = np.abs(ends[1] - ends[0]) / 2.0
    found = match_box(
        images[0],
        images[1],
        hit.box_px,
        hit.centre_px,
        (float(mid[0]), float(mid[1])),
        (float(half[0]) + tol, float(half[1]) + tol),
        unique=_UNIQUE,
        taken_u=taken_u,
    )
    if found is None or not _on_epipolar(calib, np.asarray(hit.centre_px, np.float64), found, tol):
        return None
    return np.array(found[:2])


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
