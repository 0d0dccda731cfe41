"""The paper's stereo pipeline end to end: binarize → borders → polygons → patterns (each image), then
object matching → homologous vertex pairing → least-squares triangulation.

:class:`StereoPipeline` keeps its binarization buffers between frames, and can work on a region of
interest of each image (a view, not a copy) when a tracker predicts where the objects are. Each call
returns per-stage timings shaped like the paper's Table 1.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from sarmesh.errors import VisionError
from sarmesh.vision._types import AnyArray, F64Array, I32Array, U8Array
from sarmesh.vision.binarization import Binarizer
from sarmesh.vision.border_following import find_borders
from sarmesh.vision.calibration import StereoCalibration
from sarmesh.vision.image_checks import check_image, check_pair
from sarmesh.vision.object_matching import ObjectMatch, match_objects
from sarmesh.vision.rig_geometry import RigGeometry
from sarmesh.vision.turning_function import (
    TurningFunction,
    shift_candidates_many,
    turning_function,
    turning_functions,
)
from sarmesh.vision.vertex_pairing import pair_vertices_many
from sarmesh.vision.wide_hull import PolygonalBorder, polygonize_borders

#: Stage names in the order of the paper's Table 1.
STAGES = (
    "segment_left", "borders_left", "patterns_left",
    "segment_right", "borders_right", "patterns_right",
    "matching", "pairing", "triangulation",
)  # fmt: skip

Roi = tuple[int, int, int, int]  # x, y, width, height (px)


@dataclass(frozen=True)
class StereoConfig:
    """Pipeline parameters (px unless stated). Defaults are the paper's ε = 4 and 5 % tolerance."""

    eps_px: float = 4.0
    tol_arc: float = 0.05
    tol_turn: float = 0.05
    min_area_px: float = 60.0
    epipolar_tol_px: float = 4.0
    pair_epipolar_tol_px: float = 1.5
    pair_depth_tol: float = 0.05
    min_pairs: int = 3
    depth_range_m: tuple[float, float] = (0.2, 50.0)
    max_shape_distance: float = 0.6
    sigma_px: float = 0.5


@dataclass(frozen=True)
class ImageObjects:
    """The objects of one image: polygons, patterns, centroids (n, 2) px, areas (n,) px², boxes (n, 4)."""

    polygons: list[PolygonalBorder]
    patterns: list[TurningFunction]
    centroids: F64Array
    areas: F64Array
    boxes: npt.NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.polygons)


@dataclass(frozen=True)
class StereoObject:
    """One object seen in both images, located in 3D (left camera frame, m)."""

    left: int
    right: int
    shape_distance: float
    pairs: npt.NDArray[np.int64]
    uv_left: F64Array
    uv_right: F64Array
    points_m: F64Array
    centroid_m: F64Array
    centroid_cov_m2: F64Array


@dataclass
class StereoResult:
    """Everything one stereo pair produced, plus seconds spent per stage (:data:`STAGES`)."""

    left: ImageObjects
    right: ImageObjects
    objects: list[StereoObject]
    timings: dict[str, float] = field(default_factory=dict)


def _shoelace(borders: Sequence[I32Array]) -> tuple[F64Array, F64Array]:
    """Areas (px²) and centroids (px) of the border polygons, vectorised over all borders."""
    lengths = np.array([len(b) for b in borders])
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    p = np.concatenate(borders).astype(np.float64)
    nxt = np.arange(len(p)) + 1
    nxt[np.cumsum(lengths) - 1] = starts
    q = p[nxt]
    cross = p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]
    a2 = np.add.reduceat(cross, starts)
    cx = np.add.reduceat((p[:, 0] + q[:, 0]) * cross, starts)
    cy = np.add.reduceat((p[:, 1] + q[:, 1]) * cross, starts)
    safe = np.where(np.abs(a2) > 1e-12, a2, 1.0)
    return np.abs(a2) / 2, np.stack([cx / (3 * safe), cy / (3 * safe)], 1)


def _along_many(polygons: Sequence[F64Array], lams: Sequence[F64Array], at: F64Array) -> F64Array:
    """Points (K, 2) along closed polygons: ``at = k + λ`` asks for normalised arc length λ on polygon k."""
    xs, ys, ks = [], [], []
    for k, (v, lam) in enumerate(zip(polygons, lams, strict=True)):
        ks.append(np.concatenate([lam, [1.0 - 1e-12]]) + k)
        xs.append(np.concatenate([v[:, 0], v[:1, 0]]))
        ys.append(np.concatenate([v[:, 1], v[:1, 1]]))
    knots = np.concatenate(ks)
    return np.stack([np.interp(at, knots, np.concatenate(xs)), np.interp(at, knots, np.concatenate(ys))], 1)


@dataclass(frozen=True)
class _Segmented:
    """One image after binarization and border following: whole objects' borders and their statistics."""

    borders: list[I32Array]
    areas: F64Array
    centroids: F64Array
    mins: npt.NDArray[np.int32]
    maxs: npt.NDArray[np.int32]


def _no_objects() -> _Segmented:
    return _Segmented([], np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2), np.int32), np.zeros((0, 2), np.int32))


def _empty_objects() -> ImageObjects:
    return ImageObjects([], [], np.zeros((0, 2)), np.zeros(0), np.zeros((0, 4), np.int64))


class StereoPipeline:
    """Runs the pipeline on stereo pairs from a calibrated rig (the images need not be rectified)."""

    def __init__(self, calib: StereoCalibration, binarizer: Binarizer, config: StereoConfig | None = None) -> None:
        self.calib = calib
        self.binarizer = binarizer
        self.config = config or StereoConfig()
        self.rig = RigGeometry(calib)
        self._masks: dict[int, U8Array] = {}

    # -- one image ------------------------------------------------------------------------------

    def describe(
        self, image: AnyArray, *, roi: Roi | None = None, side: int = 0, timings: dict[str, float] | None = None
    ) -> ImageObjects:
        """Binarize, follow borders, polygonize and compute patterns for one image (or its ``roi``)."""
        seg = self._segment(image, roi, side, timings)
        t0 = time.perf_counter()
        (out,) = self._shapes([seg])
        if timings is not None:
            timings[f"patterns_{'left' if side == 0 else 'right'}"] = time.perf_counter() - t0
        return out

    def _segment(self, image: AnyArray, roi: Roi | None, side: int, timings: dict[str, float] | None) -> _Segmented:
        """Binarize and follow the borders of one image; keep whole objects of at least ``min_area_px``."""
        cfg = self.config
        image = check_image(image, channels=(1, 3))
        h, w = image.shape[:2]
        x0, y0 = 0, 0
        if roi is not None:
            x0, y0, rw, rh = (max(0, int(v)) for v in roi)
            x1, y1 = min(w, x0 + rw), min(h, y0 + rh)
            if x1 - x0 < 3 or y1 - y0 < 3:
                return _no_objects()
            image = image[y0:y1, x0:x1]
        t0 = time.perf_counter()
        mask = self._mask_buffer(side, image.shape[:2])
        mask = self.binarizer(image, out=mask)
        t1 = time.perf_counter()
        borders = find_borders(mask, nested=False)
        seg = _no_objects()
        hh, ww = mask.shape
        # n chain pixels enclose at most n²/(2π) px² (isoperimetric bound, steps <= √2 px): shorter
        # borders cannot reach min_area and are dropped before any per-border work.
        min_len = int(np.sqrt(2 * np.pi * cfg.min_area_px))
        kept, stats = [], []
        for bd in borders:
            if len(bd) < min_len:
                continue
            x, y, bw, bh = cv2.boundingRect(bd)
            # Objects cut by the frame edge look different in the two views: skip them.
            if x <= 0 or y <= 0 or x + bw >= ww or y + bh >= hh:
                continue
            m = cv2.moments(bd)
            if m["m00"] < cfg.min_area_px:
                continue
            kept.append(bd)
            stats.append((m["m00"], m["m10"] / m["m00"], m["m01"] / m["m00"], x, y, x + bw - 1, y + bh - 1))
        if kept:
            st = np.array(stats)
            mins = st[:, 3:5].astype(np.int32)
            maxs = st[:, 5:7].astype(np.int32)
            seg = _Segmented(kept, st[:, 0], st[:, 1:3], mins, maxs)
            if roi is not None:
                offset = np.array([x0, y0], np.int32)
                seg = _Segmented(
                    [b + offset for b in kept], seg.areas, seg.centroids + offset, mins + offset, maxs + offset
                )
        if timings is not None:
            name = "left" if side == 0 else "right"
            timings[f"segment_{name}"] = t1 - t0
            timings[f"borders_{name}"] = time.perf_counter() - t1
        return seg

    def _shapes(self, segs: Sequence[_Segmented]) -> list[ImageObjects]:
        """Polygons and patterns of the borders of several images, in one vectorised pass over all of them."""
        all_borders = [b for s in segs for b in s.borders]
        if not all_borders:
            return [_empty_objects() for _ in segs]
        polygons = polygonize_borders(all_borders, self.config.eps_px)
        patterns = turning_functions([p.refined for p in polygons])
        out = []
        start = 0
        for s in segs:
            n = len(s.borders)
            polys, pats = polygons[start : start + n], patterns[start : start + n]
            start += n
            kept_pats: list[TurningFunction] = []
            kept = []
            for k, (poly, pat) in enumerate(zip(polys, pats, strict=True)):
                pattern = pat
                if pattern is None:
                    try:
                        pattern = turning_function(poly.vertices)
                    except VisionError:
                        continue  # a sliver with fewer than three distinct vertices
                kept_pats.append(pattern)
                kept.append(k)
            if not kept:
                out.append(_empty_objects())
                continue
            boxes = np.hstack([s.mins, s.maxs - s.mins + 1]).astype(np.int64)
            out.append(ImageObjects([polys[k] for k in kept], kept_pats, s.centroids[kept], s.areas[kept], boxes[kept]))
        return out

    def _mask_buffer(self, side: int, shape: tuple[int, ...]) -> U8Array:
        buf = self._masks.get(side)
        if buf is None or buf.shape != shape:
            buf = np.empty(shape, np.uint8)
            self._masks[side] = buf
        return buf

    # -- the pair -------------------------------------------------------------------------------

    def process(
        self, left: AnyArray, right: AnyArray, *, roi_left: Roi | None = None, roi_right: Roi | None = None
    ) -> StereoResult:
        """Find every object seen in both images and triangulate its homologous vertices and centroid."""
        left, right = check_pair(left, right, channels=(1, 3))
        if left.shape[:2] != (self.calib.left.height, self.calib.left.width):
            raise VisionError(
                f"frame is {left.shape[1]}x{left.shape[0]} but the calibration is for "
                f"{self.calib.left.width}x{self.calib.left.height}"
            )
        timings: dict[str, float] = {}
        sa = self._segment(left, roi_left, 0, timings)
        sb = self._segment(right, roi_right, 1, timings)
        t0 = time.perf_counter()
        a, b = self._shapes([sa, sb])
        t_shapes = time.perf_counter() - t0
        # Both images' patterns come from one batch; each side is charged by its share of border pixels.
        na = sum(len(x) for x in sa.borders)
        nb = sum(len(x) for x in sb.borders)
        share = na / (na + nb) if na + nb else 0.5
        timings["patterns_left"] = t_shapes * share
        timings["patterns_right"] = t_shapes * (1.0 - share)
        t0 = time.perf_counter()
        cfg = self.config
        matches = match_objects(
            self.calib, a.patterns, b.patterns, a.centroids, b.centroids,
            epipolar_tol_px=cfg.epipolar_tol_px, depth_range_m=cfg.depth_range_m,
            max_distance=cfg.max_shape_distance, rig=self.rig,
        )  # fmt: skip
        t1 = time.perf_counter()
        paired = self._pair_all(a, b, matches)
        t2 = time.perf_counter()
        objects = self._triangulate(a, b, paired)
        t3 = time.perf_counter()
        timings.update(matching=t1 - t0, pairing=t2 - t1, triangulation=t3 - t2)
        return StereoResult(a, b, objects, timings)

    def _pair_all(
        self, a: ImageObjects, b: ImageObjects, matches: list[ObjectMatch]
    ) -> list[tuple[ObjectMatch, npt.NDArray[np.int64], F64Array, F64Array]]:
        """Homologous vertices of every matched object, each at the start shift the geometry confirms.

        A symmetric shape (square, hexagon, star) has several equally good start shifts; for every
        local minimum of D(t) near the best, 16 points spread along the right polygon are mapped onto
        the left one and the shift whose probe pairs lie closest to their epipolar lines wins. All
        candidates of all objects are scored in one vectorised pass.
        """
        if not matches:
            return []
        cfg = self.config
        pas = [a.patterns[m.left] for m in matches]
        pbs = [b.patterns[m.right] for m in matches]
        vas = [a.polygons[m.left].refined[p.vertex_ids] for m, p in zip(matches, pas, strict=True)]
        vbs = [b.polygons[m.right].refined[p.vertex_ids] for m, p in zip(matches, pbs, strict=True)]
        k_idx, shifts, offsets = shift_candidates_many(pas, pbs)
        n_probe = 16
        probe = np.arange(n_probe) / n_probe
        qb = (k_idx[:, None] + probe[None, :]).reshape(-1)
        qa = (k_idx[:, None] + (probe[None, :] + shifts[:, None]) % 1.0).reshape(-1)
        uv_b = _along_many(vbs, [p.lam for p in pbs], qb)
        uv_a = _along_many(vas, [p.lam for p in pas], qa)
        err = np.median(self.rig.epipolar_paired(uv_a, uv_b).reshape(-1, n_probe), axis=1)
        order = np.lexsort((err, k_idx))
        first = order[np.searchsorted(k_idx[order], np.arange(len(matches)))]
        all_pairs = pair_vertices_many(
            pas, pbs, shifts[first], offsets[first], tol_arc=cfg.tol_arc, tol_turn=cfg.tol_turn
        )
        return [
            (m, pairs, vas[k][pairs[:, 0]], vbs[k][pairs[:, 1]])
            for k, (m, pairs) in enumerate(zip(matches, all_pairs, strict=True))
        ]

    def _triangulate(
        self,
        a: ImageObjects,
        b: ImageObjects,
        paired: list[tuple[ObjectMatch, npt.NDArray[np.int64], F64Array, F64Array]],
    ) -> list[StereoObject]:
        if not paired:
            return []
        cfg = self.config
        ca = np.stack([a.centroids[m.left] for m, *_ in paired])
        cb = np.stack([b.centroids[m.right] for m, *_ in paired])
        counts = [len(p[1]) for p in paired]
        all_a = np.concatenate([p[2] for p in paired]) if sum(counts) else np.zeros((0, 2))
        all_b = np.concatenate([p[3] for p in paired]) if sum(counts) else np.zeros((0, 2))
        # Centroids and vertices in one batch: the per-call overhead dominates at this size.
        both = self.rig.triangulate(np.vstack([ca, all_a]), np.vstack([cb, all_b]))
        centres, pts = both[: len(ca)], both[len(ca) :]
        covs = self.rig.covariance(centres, cfg.sigma_px)
        # Reject pairs off the epipolar line or far from the object's depth (a wrong vertex pairing).
        epi = self.rig.epipolar_paired(all_a, all_b)
        owner_depth = np.repeat(centres[:, 2], counts)
        good = (epi <= cfg.pair_epipolar_tol_px) & (np.abs(pts[:, 2] - owner_depth) <= cfg.pair_depth_tol * owner_depth)
        out = []
        start = 0
        for k, ((m, pairs, uv_a, uv_b), n) in enumerate(zip(paired, counts, strict=True)):
            g = good[start : start + n]
            start += n
            if g.sum() < cfg.min_pairs:
                g = np.zeros_like(g)  # too few consistent pairs: the vertex pairing is not trustworthy
            out.append(
                StereoObject(
                    m.left,
                    m.right,
                    m.distance,
                    pairs[g],
                    uv_a[g],
                    uv_b[g],
                    pts[start - n : start][g],
                    centres[k],
                    covs[k],
                )
            )
        return out
