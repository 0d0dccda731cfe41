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
from sarmesh.vision.object_matching import ObjectMatch, match_objects_with_curves
from sarmesh.vision.rig_geometry import RigGeometry
from sarmesh.vision.turning_function import (
    TurningFunction,
    candidates_from_curves,
    turning_function,
    turning_functions_flat,
)
from sarmesh.vision.vertex_pairing import pair_vertices_flat
from sarmesh.vision.wide_hull import PolygonalBorder, polygonize_borders_flat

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


@dataclass(frozen=True)
class _Knots:
    """Closed polygons on one axis for :func:`_along`: polygon k's vertex at arc length λ sits at k + λ,
    its first vertex again just below k + 1. ``vertices`` (V, 2) and ``starts`` (K,) are the polygons
    concatenated."""

    x: F64Array
    u: F64Array
    v: F64Array
    vertices: F64Array
    starts: npt.NDArray[np.int64]

    @staticmethod
    def of(polygons: Sequence[F64Array], lams: Sequence[F64Array]) -> _Knots:
        k = len(polygons)
        counts = np.fromiter((len(p) for p in polygons), np.int64, k)
        verts = np.concatenate(polygons)
        ends = np.cumsum(counts)
        starts = ends - counts
        owner = np.repeat(np.arange(k), counts)
        pos = np.arange(len(verts)) + owner
        x = np.empty(len(verts) + k)
        uv = np.empty((len(verts) + k, 2))
        x[pos] = np.concatenate(lams) + owner
        uv[pos] = verts
        closing = ends + np.arange(k)
        x[closing] = (1.0 - 1e-12) + np.arange(k)
        uv[closing] = verts[starts]
        return _Knots(x, uv[:, 0].copy(), uv[:, 1].copy(), verts, starts)


def _along(knots: _Knots, at: F64Array) -> F64Array:
    out = np.empty((len(at), 2))
    out[:, 0] = np.interp(at, knots.x, knots.u)
    out[:, 1] = np.interp(at, knots.x, knots.v)
    return out


def _pattern_vertices(poly: PolygonalBorder, pattern: TurningFunction) -> F64Array:
    """The refined polygon vertices the pattern was computed from (degenerate edges dropped)."""
    if len(pattern.vertex_ids) == len(poly.refined):
        return poly.refined
    return poly.refined[pattern.vertex_ids]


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
        layers = [k for k, s in enumerate(segs) for _ in s.borders]
        polygons, refined, counts = polygonize_borders_flat(all_borders, self.config.eps_px, layers=layers)
        patterns = turning_functions_flat(refined, counts)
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
        matches, curves = match_objects_with_curves(
            self.calib, a.patterns, b.patterns, a.centroids, b.centroids,
            epipolar_tol_px=cfg.epipolar_tol_px, depth_range_m=cfg.depth_range_m,
            max_distance=cfg.max_shape_distance, rig=self.rig,
        )  # fmt: skip
        t1 = time.perf_counter()
        objects: list[StereoObject] = []
        t2 = t3 = t1
        if matches:
            paired = self._pair_all(a, b, matches, curves)
            t2 = time.perf_counter()
            objects = self._triangulate(a, b, paired)
            t3 = time.perf_counter()
        timings.update(matching=t1 - t0, pairing=t2 - t1, triangulation=t3 - t2)
        return StereoResult(a, b, objects, timings)

    def _pair_all(self, a: ImageObjects, b: ImageObjects, matches: list[ObjectMatch], curves: F64Array) -> _Paired:
        """Homologous vertices of every matched object, each at the start shift the geometry confirms.

        A symmetric shape (square, hexagon, star) has several equally good start shifts; for every
        local minimum of D(t) (the matching's curves) near the best, 16 points spread along the right
        polygon are mapped onto the left one and the shift whose probe pairs lie closest to their
        epipolar lines wins. All candidates of all objects are scored in one vectorised pass.
        """
        cfg = self.config
        pas = [a.patterns[m.left] for m in matches]
        pbs = [b.patterns[m.right] for m in matches]
        polys_a = [_pattern_vertices(a.polygons[m.left], p) for m, p in zip(matches, pas, strict=True)]
        polys_b = [_pattern_vertices(b.polygons[m.right], p) for m, p in zip(matches, pbs, strict=True)]
        k_idx, shifts, offsets = candidates_from_curves(curves, np.array([m.offset for m in matches]))
        n_cand = np.bincount(k_idx, minlength=len(matches))
        if n_cand.max() > 1:
            # Only objects with several candidate shifts need the geometric check.
            multi = n_cand[k_idx] > 1
            km, sm = k_idx[multi], shifts[multi]
            ka = _Knots.of(polys_a, [p.lam for p in pas])
            kb = _Knots.of(polys_b, [p.lam for p in pbs])
            n_probe = 16
            probe = np.arange(n_probe) / n_probe
            qb = (km[:, None] + probe[None, :]).reshape(-1)
            qa = (km[:, None] + (probe[None, :] + sm[:, None]) % 1.0).reshape(-1)
            # The median of the 16 probe distances (the middle two after a sort: np.median is slower).
            dist = np.sort(self.rig.epipolar_paired(_along(ka, qa), _along(kb, qb)).reshape(-1, n_probe), axis=1)
            err = np.zeros(len(k_idx))
            err[multi] = 0.5 * (dist[:, n_probe // 2 - 1] + dist[:, n_probe // 2])
            order = np.lexsort((err, k_idx))
            first = order[np.searchsorted(k_idx[order], np.arange(len(matches)))]
        else:
            first = np.arange(len(matches))  # one candidate each, in match order
        count_a = np.fromiter((len(v) for v in polys_a), np.int64, len(polys_a))
        count_b = np.fromiter((len(v) for v in polys_b), np.int64, len(polys_b))
        owner, ia, jb = pair_vertices_flat(
            np.concatenate([p.lam for p in pas]), np.concatenate([p.kappa for p in pas]), count_a,
            np.concatenate([p.lam for p in pbs]), np.concatenate([p.kappa for p in pbs]), count_b,
            shifts[first], offsets[first], tol_arc=cfg.tol_arc, tol_turn=cfg.tol_turn,
        )  # fmt: skip
        start_a = np.cumsum(count_a) - count_a
        start_b = np.cumsum(count_b) - count_b
        uv_a = np.concatenate(polys_a)[start_a[owner] + ia]
        uv_b = np.concatenate(polys_b)[start_b[owner] + jb]
        return _Paired(matches, owner, np.stack([ia, jb], 1), uv_a, uv_b)

    def _triangulate(self, a: ImageObjects, b: ImageObjects, paired: _Paired) -> list[StereoObject]:
        cfg = self.config
        matches = paired.matches
        left = np.fromiter((m.left for m in matches), np.int64, len(matches))
        right = np.fromiter((m.right for m in matches), np.int64, len(matches))
        nc = len(matches)
        # Centroids and vertices in one batch: the per-call overhead dominates at this size.
        both = self.rig.triangulate(
            np.concatenate([a.centroids[left], paired.uv_a]), np.concatenate([b.centroids[right], paired.uv_b])
        )
        centres, pts = both[:nc], both[nc:]
        covs = self.rig.covariance(centres, cfg.sigma_px)
        # Reject pairs off the epipolar line or far from the object's depth (a wrong vertex pairing).
        epi = self.rig.epipolar_paired(paired.uv_a, paired.uv_b)
        owner_depth = centres[paired.owner, 2]
        good = (epi <= cfg.pair_epipolar_tol_px) & (np.abs(pts[:, 2] - owner_depth) <= cfg.pair_depth_tol * owner_depth)
        # Too few consistent pairs: that object's vertex pairing is not trustworthy, keep none.
        enough = np.bincount(paired.owner[good], minlength=nc) >= cfg.min_pairs
        good &= enough[paired.owner]
        pairs, uv_a, uv_b, pts = paired.pairs[good], paired.uv_a[good], paired.uv_b[good], pts[good]
        cuts = np.searchsorted(paired.owner[good], np.arange(nc + 1)).tolist()
        out = []
        for k, m in enumerate(matches):
            s, e = cuts[k], cuts[k + 1]
            sl = slice(s, e)
            out.append(
                StereoObject(m.left, m.right, m.distance, pairs[sl], uv_a[sl], uv_b[sl], pts[sl], centres[k], covs[k])
            )
        return out


@dataclass(frozen=True)
class _Paired:
    """Homologous vertices of all matched objects: owner (P,) = index into ``matches``, ordered by owner;
    vertex index pairs (P, 2); their pixels in each image (P, 2)."""

    matches: list[ObjectMatch]
    owner: npt.NDArray[np.int64]
    pairs: npt.NDArray[np.int64]
    uv_a: F64Array
    uv_b: F64Array
