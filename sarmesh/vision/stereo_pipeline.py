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
from functools import cached_property

import numpy as np
import numpy.typing as npt

from sarmesh.errors import VisionError
from sarmesh.vision._types import AnyArray, F64Array, I32Array, U8Array
from sarmesh.vision.binarization import Binarizer
from sarmesh.vision.border_following import find_borders
from sarmesh.vision.calibration import StereoCalibration
from sarmesh.vision.image_checks import check_image, check_pair
from sarmesh.vision.object_matching import SampleMatches, match_samples
from sarmesh.vision.rig_geometry import RigGeometry
from sarmesh.vision.turning_function import (
    N_SAMPLES,
    FlatTurning,
    TurningFunction,
    turning_flat,
    turning_function,
)
from sarmesh.vision.vertex_pairing import assign_greedy, vertex_candidates_flat
from sarmesh.vision.wide_hull import FlatBorders, FlatPolygons, PolygonalBorder, polygonize_flat

#: Stage names in the order of the paper's Table 1.
STAGES = (
    "segment_left", "borders_left", "patterns_left",
    "segment_right", "borders_right", "patterns_right",
    "matching", "pairing", "triangulation",
)  # fmt: skip

Roi = tuple[int, int, int, int]  # x, y, width, height (px)


@dataclass(frozen=True)
class StereoConfig:
    """Pipeline parameters (px unless stated). Defaults are the paper's ε = 4 and 5 % arc-length tolerance.

    ``tol_turn`` (rad) is wider than the paper's ±0.05: κ at a vertex is the heading of the edge leaving
    it, and on 640×480 renders a true vertex pair differs by up to 0.05 rad in 5 % of cases and 0.10 rad
    in 1 % (λ: 0.004 and 0.007), so ±0.05 dropped one true pair in twenty. The stereo geometry (each
    pair on its epipolar line within ``pair_epipolar_tol_px`` and at the object's depth within
    ``pair_depth_tol``) then chooses among the candidates the windows allow.
    """

    eps_px: float = 4.0
    tol_arc: float = 0.05
    tol_turn: float = 0.15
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
    """The objects of one image: centroids (n, 2) px, areas (n,) px², boxes (n, 4) (x, y, w, h), and
    their polygons and patterns, kept as flat arrays (the per-object views are built on first use).

    Flat layout: object k's border is ``border_points[border_starts[k]:][:border_lengths[k]]``; its
    polygon vertices are rows ``vertex_starts[k]:][:vertex_counts[k]`` of ``vertex_index``,
    ``vertices`` and ``refined``; its pattern's vertices are rows ``pattern_starts[k]:][:pattern_counts[k]]``
    of ``lam``, ``kappa``, ``pattern_uv`` (the refined vertices the pattern was computed from) and
    ``pattern_ids`` (their indices into the polygon; None: all of them), its samples row k of
    ``samples`` (n, N) and their ``np.fft.rfft`` row k of ``spectra``.
    """

    centroids: F64Array
    areas: F64Array
    boxes: npt.NDArray[np.int64]
    border_points: I32Array
    border_starts: npt.NDArray[np.int64]
    border_lengths: npt.NDArray[np.int64]
    vertex_index: npt.NDArray[np.int64]
    vertices: F64Array
    refined: F64Array
    vertex_starts: npt.NDArray[np.int64]
    vertex_counts: npt.NDArray[np.int64]
    lam: F64Array
    kappa: F64Array
    pattern_uv: F64Array
    pattern_starts: npt.NDArray[np.int64]
    pattern_counts: npt.NDArray[np.int64]
    pattern_ids: npt.NDArray[np.int64] | None
    samples: F64Array
    spectra: npt.NDArray[np.complex128]
    perimeters: F64Array

    def __len__(self) -> int:
        return len(self.centroids)

    @cached_property
    def polygons(self) -> list[PolygonalBorder]:
        """Each object's border and polygon."""
        out = []
        for bs, bn, vs, vn in zip(
            self.border_starts.tolist(), self.border_lengths.tolist(),
            self.vertex_starts.tolist(), self.vertex_counts.tolist(), strict=True,
        ):  # fmt: skip
            v = slice(vs, vs + vn)
            border = self.border_points[bs : bs + bn]
            out.append(PolygonalBorder(border, self.vertex_index[v], self.vertices[v], self.refined[v]))
        return out

    @cached_property
    def patterns(self) -> list[TurningFunction]:
        """Each object's curvature pattern."""
        out = []
        per = self.perimeters.tolist()
        ids = self.pattern_ids
        if ids is None:
            ids = np.arange(len(self.lam)) - self.pattern_starts.repeat(self.pattern_counts)
        for k, (s, c) in enumerate(zip(self.pattern_starts.tolist(), self.pattern_counts.tolist(), strict=True)):
            v = slice(s, s + c)
            out.append(TurningFunction(self.lam[v], self.kappa[v], self.samples[k], per[k], ids[v]))
        return out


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


#: Where the shift check probes each right polygon: 16 points spread evenly along its arc length.
_PROBE = np.arange(16) / 16


@dataclass(frozen=True)
class _Knots:
    """Closed polygons on one axis for :func:`_along`: polygon k's vertex at arc length λ sits at k + λ,
    its first vertex again just below k + 1."""

    x: F64Array
    u: F64Array
    v: F64Array

    @staticmethod
    def of(verts: F64Array, lam: F64Array, counts: npt.NDArray[np.int64]) -> _Knots:
        k = len(counts)
        ends = counts.cumsum()
        starts = ends - counts
        owner = np.arange(k).repeat(counts)
        pos = np.arange(len(verts)) + owner
        x = np.empty(len(verts) + k)
        uv = np.empty((len(verts) + k, 2))
        x[pos] = lam + owner
        uv[pos] = verts
        closing = ends + np.arange(k)
        x[closing] = (1.0 - 1e-12) + np.arange(k)
        uv[closing] = verts[starts]
        return _Knots(x, uv[:, 0].copy(), uv[:, 1].copy())


def _along(knots: _Knots, at: F64Array) -> F64Array:
    out = np.empty((len(at), 2))
    out[:, 0] = np.interp(at, knots.x, knots.u)
    out[:, 1] = np.interp(at, knots.x, knots.v)
    return out


def _ranges(starts: npt.NDArray[np.int64], counts: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """The indices starts[0] .. starts[0]+counts[0]-1, starts[1] .., concatenated."""
    ends = counts.cumsum()
    return np.asarray(np.arange(int(ends[-1]) if len(ends) else 0) + np.repeat(starts - (ends - counts), counts))


@dataclass(frozen=True)
class _Found:
    """One image's outer borders straight from border following, its mask shape and ROI offset."""

    borders: list[I32Array]
    shape: tuple[int, int]
    offset: tuple[int, int] | None


@dataclass(frozen=True)
class _Segmented:
    """Several images' whole objects after border following: borders (one array each, image by image,
    and all concatenated in ``points`` with ``lengths``), ``per_image`` border counts, and each
    object's statistics."""

    borders: list[I32Array]
    points: I32Array
    lengths: npt.NDArray[np.int64]
    per_image: npt.NDArray[np.int64]
    areas: F64Array
    centroids: F64Array
    mins: npt.NDArray[np.int64]
    maxs: npt.NDArray[np.int64]


def _border_stats(points: I32Array, lengths: npt.NDArray[np.int64]) -> tuple[F64Array, F64Array, I32Array, I32Array]:
    """Area (px², as ``cv2.moments`` of the chain), centroid (x, y), and bounding box min and max corners
    of each closed chain in ``points``, from one pass over all of them (Green's theorem)."""
    ends = lengths.cumsum()
    starts = ends - lengths
    n = len(points)
    # x, y and each point's successor along its chain (wrapping per chain) as contiguous int64 rows:
    # every product and the per-chain sums (along the long axis) run over contiguous memory.
    c = np.empty((4, n), np.int64)
    c[:2] = points.T
    c[2:, :-1] = c[:2, 1:]
    c[2:, ends - 1] = c[:2, starts]
    x, y, nx, ny = c
    terms = np.empty((3, n), np.int64)
    cross = terms[0]
    np.multiply(x, ny, out=cross)
    cross -= nx * y
    np.add(x, nx, out=terms[1])
    terms[1] *= cross
    np.add(y, ny, out=terms[2])
    terms[2] *= cross
    sums = np.add.reduceat(terms, starts, axis=1).astype(np.float64)  # exact: integers far below 2^53
    area2 = sums[0]
    with np.errstate(invalid="ignore", divide="ignore"):
        centroids = np.ascontiguousarray((sums[1:] / (3.0 * area2)).T)
    return np.abs(area2) * 0.5, centroids, np.minimum.reduceat(points, starts), np.maximum.reduceat(points, starts)


def _empty_objects(n_samples: int = N_SAMPLES) -> ImageObjects:
    e64 = np.zeros(0, np.int64)
    z2 = np.zeros((0, 2))
    return ImageObjects(
        np.zeros((0, 2)), np.zeros(0), np.zeros((0, 4), np.int64), np.zeros((0, 2), np.int32), e64, e64,
        e64, z2, z2, e64, e64, np.zeros(0), np.zeros(0), z2, e64, e64, None,
        np.zeros((0, n_samples)), np.zeros((0, n_samples // 2 + 1), np.complex128), np.zeros(0),
    )  # fmt: skip


class StereoPipeline:
    """Runs the pipeline on stereo pairs from a calibrated rig (the images need not be rectified)."""

    def __init__(self, calib: StereoCalibration, binarizer: Binarizer, config: StereoConfig | None = None) -> None:
        self.calib = calib
        self.binarizer = binarizer
        self.config = config or StereoConfig()
        self.rig = RigGeometry(calib)
        self._masks: dict[tuple[int, ...], U8Array] = {}

    # -- one image ------------------------------------------------------------------------------

    def describe(
        self, image: AnyArray, *, roi: Roi | None = None, side: int = 0, timings: dict[str, float] | None = None
    ) -> ImageObjects:
        """Binarize, follow borders, polygonize and compute patterns for one image (or its ``roi``)."""
        name = "left" if side == 0 else "right"
        found = self._segment(image, roi, name, timings)
        t0 = time.perf_counter()
        seg = self._objects([found])
        t1 = time.perf_counter()
        (out,) = self._shapes(seg)
        if timings is not None:
            timings[f"borders_{name}"] += t1 - t0
            timings[f"patterns_{name}"] = time.perf_counter() - t1
        return out

    def _segment(self, image: AnyArray, roi: Roi | None, name: str, timings: dict[str, float] | None) -> _Found:
        """Binarize one image (or its ``roi``) and follow its outer borders."""
        image = check_image(image, channels=(1, 3))
        h, w = image.shape[:2]
        offset = None
        if roi is not None:
            x0, y0, rw, rh = (max(0, int(v)) for v in roi)
            x1, y1 = min(w, x0 + rw), min(h, y0 + rh)
            if x1 - x0 < 3 or y1 - y0 < 3:
                if timings is not None:
                    timings[f"segment_{name}"] = timings[f"borders_{name}"] = 0.0
                return _Found([], (3, 3), None)
            image = image[y0:y1, x0:x1]
            offset = (x0, y0)
        t0 = time.perf_counter()
        mask = self._mask_buffer(image.shape[:2])
        mask = self.binarizer(image, out=mask)
        t1 = time.perf_counter()
        borders = find_borders(mask, nested=False)
        if timings is not None:
            timings[f"segment_{name}"] = t1 - t0
            timings[f"borders_{name}"] = time.perf_counter() - t1
        return _Found(borders, (int(mask.shape[0]), int(mask.shape[1])), offset)

    def _objects(self, found: Sequence[_Found]) -> _Segmented:
        """The borders of whole objects (not cut by the frame edge) of at least ``min_area_px``, of
        every image in ``found``, with their statistics from one vectorised pass over all of them."""
        cfg = self.config
        # n chain pixels enclose at most n²/(2π) px² (isoperimetric bound, steps <= √2 px): shorter
        # borders cannot reach min_area and are dropped before any per-border work.
        min_len = int(np.sqrt(2 * np.pi * cfg.min_area_px))
        kept = [[b for b in f.borders if len(b) >= min_len] for f in found]
        per_image = np.fromiter((len(k) for k in kept), np.int64, len(kept))
        borders = [b for k in kept for b in k]
        if not borders:
            e64 = np.zeros(0, np.int64)
            z2 = np.zeros((0, 2), np.int64)
            return _Segmented([], np.zeros((0, 2), np.int32), e64, per_image, np.zeros(0), np.zeros((0, 2)), z2, z2)
        lengths = np.fromiter((len(b) for b in borders), np.int64, len(borders))
        points = np.concatenate(borders)
        areas, centroids, mins, maxs = _border_stats(points, lengths)
        # Objects cut by the frame edge look different in the two views: skip them.
        if len(found) == 1 or all(f.shape == found[0].shape for f in found):
            hh, ww = found[0].shape
            keep = np.asarray((mins[:, 0] > 0) & (mins[:, 1] > 0) & (maxs[:, 0] < ww - 1) & (maxs[:, 1] < hh - 1))
        else:
            size = np.repeat(np.array([f.shape[::-1] for f in found], np.int64), per_image, axis=0)
            keep = np.asarray((mins > 0).all(axis=1) & (maxs < size - 1).all(axis=1))
        np.logical_and(keep, areas >= cfg.min_area_px, out=keep)
        if not keep.all():
            image = np.repeat(np.arange(len(found)), per_image)
            per_image = np.bincount(image[keep], minlength=len(found))
            borders = [b for b, k in zip(borders, keep.tolist(), strict=True) if k]
            points = points[keep.repeat(lengths)]
            lengths, areas, centroids, mins, maxs = lengths[keep], areas[keep], centroids[keep], mins[keep], maxs[keep]
        lo, hi = mins.astype(np.int64), maxs.astype(np.int64)
        if any(f.offset is not None for f in found):
            # ROI coordinates back to image coordinates.
            offs = np.array([f.offset or (0, 0) for f in found], np.int32)
            per_border = offs.repeat(per_image, axis=0)
            borders = [b + o for b, o in zip(borders, per_border, strict=True)]
            points = points + per_border.repeat(lengths, axis=0)
            centroids = centroids + per_border
            lo, hi = lo + per_border.astype(np.int64), hi + per_border.astype(np.int64)
        return _Segmented(borders, points, lengths, per_image, areas, centroids, lo, hi)

    def _shapes(self, seg: _Segmented) -> list[ImageObjects]:
        """Polygons and patterns of the objects of several images, in one vectorised pass over all of them."""
        borders = seg.borders
        per_image = seg.per_image
        if not borders:
            return [_empty_objects() for _ in per_image]
        lengths = seg.lengths
        offsets = lengths.cumsum() - lengths
        flat = FlatBorders(seg.points, offsets, lengths, np.repeat(np.arange(len(per_image)), per_image))
        fp = polygonize_flat(flat, borders, self.config.eps_px)
        vstarts = fp.counts.cumsum() - fp.counts
        nb = len(borders)
        three = fp.counts >= 3
        if three.all():
            ft = turning_flat(fp.refined, fp.counts)
        else:
            ft = turning_flat(fp.refined[three.repeat(fp.counts)], fp.counts[three])
        if three.all() and ft.good.all():
            # The common case: every polygon has its pattern, computed from all its refined vertices.
            keep = np.ones(nb, np.bool_)
            lam, kappa, pattern_uv, pcounts, ids = ft.lam, ft.kappa, fp.refined, fp.counts, None
            samples, perimeters = ft.samples, ft.perimeter
        else:
            keep, lam, kappa, pattern_uv, pcounts, ids, samples, perimeters = self._patterns_slow(fp, ft, three)
        spectra = np.fft.rfft(samples, axis=1)
        # Split the batch by image: borders, polygons and patterns are all in image order.
        out = []
        b0 = p0 = 0
        vcum = np.concatenate([[0], fp.counts.cumsum()])
        pcum = np.concatenate([[0], pcounts.cumsum()])
        vcum_l, pcum_l, offs_l, ends_l = vcum.tolist(), pcum.tolist(), offsets.tolist(), (offsets + lengths).tolist()
        boxes = np.empty((nb, 4), np.int64)
        boxes[:, :2] = seg.mins
        boxes[:, 2:] = seg.maxs - seg.mins + 1
        every = bool(keep.all())
        for nbi in per_image.tolist():
            bsel: slice | npt.NDArray[np.intp]
            if every:
                # Every border has its pattern (the usual case): each image's objects are one slice.
                nk = nbi
                bsel = slice(b0, b0 + nbi)
            else:
                kb = keep[b0 : b0 + nbi]
                nk = int(kb.sum())
                bsel = kb.nonzero()[0] + b0
            if nk == 0:
                out.append(_empty_objects(samples.shape[1]))
                b0 += nbi
                continue
            v_lo, v_hi = vcum_l[b0], vcum_l[b0 + nbi]
            q_lo, q_hi = pcum_l[p0], pcum_l[p0 + nk]
            pt_lo = offs_l[b0]
            pt_hi = ends_l[b0 + nbi - 1]
            pstart = pcum[p0 : p0 + nk] - q_lo
            out.append(
                ImageObjects(
                    seg.centroids[bsel], seg.areas[bsel], boxes[bsel],
                    seg.points[pt_lo:pt_hi], offsets[bsel] - pt_lo, lengths[bsel],
                    fp.index[v_lo:v_hi], fp.vertices[v_lo:v_hi], fp.refined[v_lo:v_hi],
                    vstarts[bsel] - v_lo, fp.counts[bsel],
                    lam[q_lo:q_hi], kappa[q_lo:q_hi], pattern_uv[q_lo:q_hi], pstart, pcounts[p0 : p0 + nk],
                    None if ids is None else ids[q_lo:q_hi],
                    samples[p0 : p0 + nk], spectra[p0 : p0 + nk], perimeters[p0 : p0 + nk],
                )
            )  # fmt: skip
            b0 += nbi
            p0 += nk
        return out

    @staticmethod
    def _patterns_slow(
        fp: FlatPolygons, ft: FlatTurning, three: npt.NDArray[np.bool_]
    ) -> tuple[
        npt.NDArray[np.bool_], F64Array, F64Array, F64Array, npt.NDArray[np.int64], npt.NDArray[np.int64],
        F64Array, F64Array,
    ]:  # fmt: skip
        """Patterns when some polygons are slivers (< 3 vertices) or degenerate: those get the exact
        per-polygon :func:`turning_function` of their refined (else pixel) vertices, or are dropped."""
        vcum = np.concatenate([[0], fp.counts.cumsum()]).tolist()
        tcum = np.concatenate([[0], fp.counts[three].cumsum()]).tolist()
        keep = np.zeros(len(fp.counts), np.bool_)
        lam, kappa, uv, counts, ids, samples, per = [], [], [], [], [], [], []
        t = 0
        for k, ok3 in enumerate(three.tolist()):
            s, e = vcum[k], vcum[k + 1]
            refined = fp.refined[s:e]
            pattern: TurningFunction | None = None
            if ok3:
                if ft.good[t]:
                    a, b = tcum[t], tcum[t + 1]
                    pattern = TurningFunction(
                        ft.lam[a:b], ft.kappa[a:b], ft.samples[t], float(ft.perimeter[t]), np.arange(e - s)
                    )
                t += 1
            if pattern is None:
                for verts in (refined, fp.vertices[s:e]):
                    try:
                        pattern = turning_function(verts)
                        break
                    except VisionError:
                        continue  # a sliver with fewer than three distinct vertices, or not simple
            if pattern is None:
                continue
            keep[k] = True
            lam.append(pattern.lam)
            kappa.append(pattern.kappa)
            uv.append(refined[pattern.vertex_ids])
            counts.append(len(pattern.lam))
            ids.append(pattern.vertex_ids)
            samples.append(pattern.samples)
            per.append(pattern.perimeter)
        if not counts:
            e64 = np.zeros(0, np.int64)
            z = np.zeros(0)
            return keep, z, z, np.zeros((0, 2)), e64, e64, np.zeros((0, N_SAMPLES)), z
        return (
            keep, np.concatenate(lam), np.concatenate(kappa), np.concatenate(uv), np.asarray(counts, np.int64),
            np.concatenate(ids), np.stack(samples), np.asarray(per),
        )  # fmt: skip

    def _mask_buffer(self, shape: tuple[int, ...]) -> U8Array:
        # One buffer serves both images: each mask is consumed by border following before the next.
        buf = self._masks.get(shape)
        if buf is None:
            buf = np.empty(shape, np.uint8)
            self._masks[shape] = buf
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
        fa = self._segment(left, roi_left, "left", timings)
        fb = self._segment(right, roi_right, "right", timings)
        t0 = time.perf_counter()
        seg = self._objects([fa, fb])
        t1 = time.perf_counter()
        a, b = self._shapes(seg)
        t2 = time.perf_counter()
        # Both images' objects, polygons and patterns come from one batch; each side is charged by its
        # share of border pixels.
        na = int(seg.lengths[: seg.per_image[0]].sum())
        nb = len(seg.points) - na
        share = na / (na + nb) if na + nb else 0.5
        timings["borders_left"] += (t1 - t0) * share
        timings["borders_right"] += (t1 - t0) * (1.0 - share)
        timings["patterns_left"] = (t2 - t1) * share
        timings["patterns_right"] = (t2 - t1) * (1.0 - share)
        t0 = time.perf_counter()
        cfg = self.config
        matches = match_samples(
            self.calib, a.samples, b.samples, a.centroids, b.centroids,
            epipolar_tol_px=cfg.epipolar_tol_px, depth_range_m=cfg.depth_range_m,
            max_distance=cfg.max_shape_distance, rig=self.rig, left_spectra=a.spectra, right_spectra=b.spectra,
        )  # fmt: skip
        t1 = time.perf_counter()
        objects: list[StereoObject] = []
        t2 = t3 = t1
        if len(matches):
            paired = self._pair_all(a, b, matches)
            t2 = time.perf_counter()
            objects = self._triangulate(a, b, paired)
            t3 = time.perf_counter()
        timings.update(matching=t1 - t0, pairing=t2 - t1, triangulation=t3 - t2)
        return StereoResult(a, b, objects, timings)

    def _pair_all(self, a: ImageObjects, b: ImageObjects, matches: SampleMatches) -> _Paired:
        """Homologous vertices of every matched object, each at the start shift the geometry confirms.

        A symmetric shape (square, hexagon, star) has several equally good start shifts; for every
        local minimum of D(t) (the matching's curves) near the best, 16 points spread along the right
        polygon are mapped onto the left one and the shift whose probe pairs lie closest to their
        epipolar lines wins. All candidates of all objects are scored in one vectorised pass.

        At that shift, the vertex combinations within the λ and κ windows are triangulated (with the
        centroids, in one batch) and only those on their epipolar line and at the object's depth may
        pair, the closest to their line first; so the "pairing" stage includes the vertices'
        triangulation and "triangulation" only the centroid covariances.
        """
        cfg = self.config
        k = len(matches)
        count_a = a.pattern_counts[matches.left]
        count_b = b.pattern_counts[matches.right]
        rows_a = _ranges(a.pattern_starts[matches.left], count_a)
        rows_b = _ranges(b.pattern_starts[matches.right], count_b)
        lam_a, uv_all_a = a.lam[rows_a], a.pattern_uv[rows_a]
        lam_b, uv_all_b = b.lam[rows_b], b.pattern_uv[rows_b]
        k_idx, shifts, offsets = matches.cand_match, matches.cand_shift, matches.cand_offset
        if len(k_idx) > k:
            # Only objects with several candidate shifts need the geometric check.
            n_cand = np.bincount(k_idx, minlength=k)
            multi = n_cand[k_idx] > 1
            km, sm = k_idx[multi], shifts[multi]
            ka = _Knots.of(uv_all_a, lam_a, count_a)
            kb = _Knots.of(uv_all_b, lam_b, count_b)
            n_probe = len(_PROBE)
            probe = _PROBE
            qb = (km[:, None] + probe[None, :]).reshape(-1)
            qa = (km[:, None] + (probe[None, :] + sm[:, None]) % 1.0).reshape(-1)
            # The median of the 16 probe distances (the middle two after a sort: np.median is slower).
            dist = self.rig.epipolar_paired(_along(ka, qa), _along(kb, qb)).reshape(-1, n_probe)
            dist.sort(axis=1)
            err = np.zeros(len(k_idx))
            err[multi] = 0.5 * (dist[:, n_probe // 2 - 1] + dist[:, n_probe // 2])
            order = np.lexsort((err, k_idx))
            first = order[k_idx[order].searchsorted(np.arange(k))]
            shifts, offsets = shifts[first], offsets[first]
        cands = vertex_candidates_flat(
            lam_a, a.kappa[rows_a], count_a, lam_b, b.kappa[rows_b], count_b,
            shifts, offsets, tol_arc=cfg.tol_arc, tol_turn=cfg.tol_turn,
        )  # fmt: skip
        start_a = count_a.cumsum() - count_a
        start_b = count_b.cumsum() - count_b
        uv_a = uv_all_a[start_a[cands.pair] + cands.ia]
        uv_b = uv_all_b[start_b[cands.pair] + cands.jb]
        # Centroids and candidate vertices in one batch: the per-call overhead dominates at this size.
        nc = len(matches)
        both = self.rig.triangulate(
            np.concatenate([a.centroids[matches.left], uv_a]),
            np.concatenate([b.centroids[matches.right], uv_b]),
            strict=False,
        )
        centres, pts = both[:nc], both[nc:]
        # The geometry decides among the candidates the patterns allow: a pair must lie on its epipolar
        # line and near the object's depth (else it is a wrong vertex), and the closer to its line the
        # better, so a wrong candidate inside the tolerance windows cannot take a vertex from the right one.
        epi = self.rig.epipolar_paired(uv_a, uv_b)
        owner_depth = centres[cands.pair, 2]
        with np.errstate(invalid="ignore"):
            near = np.abs(pts[:, 2] - owner_depth) <= cfg.pair_depth_tol * owner_depth
        fit = (epi <= cfg.pair_epipolar_tol_px) & near
        extra = np.where(fit, (epi / cfg.pair_epipolar_tol_px) ** 2, np.inf)
        pick = assign_greedy(cands, extra)
        pairs = np.empty((len(pick), 2), np.int64)
        pairs[:, 0] = cands.ia[pick]
        pairs[:, 1] = cands.jb[pick]
        return _Paired(matches, cands.pair[pick], pairs, uv_a[pick], uv_b[pick], pts[pick], centres)

    def _triangulate(self, a: ImageObjects, b: ImageObjects, paired: _Paired) -> list[StereoObject]:
        cfg = self.config
        matches = paired.matches
        nc = len(matches)
        centres = paired.centres
        if not np.isfinite(centres).all():
            raise VisionError("degenerate triangulation (rays parallel: zero baseline or points at infinity)")
        covs = self.rig.covariance(centres, cfg.sigma_px)
        # Too few consistent pairs: that object's vertex pairing is not trustworthy, keep none.
        enough = np.bincount(paired.owner, minlength=nc) >= cfg.min_pairs
        good = enough[paired.owner]
        pairs, uv_a, uv_b, pts = paired.pairs[good], paired.uv_a[good], paired.uv_b[good], paired.points_m[good]
        cuts = paired.owner[good].searchsorted(np.arange(nc + 1)).tolist()
        out = []
        for k, (i, j, d) in enumerate(
            zip(matches.left.tolist(), matches.right.tolist(), matches.distance.tolist(), strict=True)
        ):
            sl = slice(cuts[k], cuts[k + 1])
            out.append(StereoObject(i, j, d, pairs[sl], uv_a[sl], uv_b[sl], pts[sl], centres[k], covs[k]))
        return out


@dataclass(frozen=True)
class _Paired:
    """Homologous vertices of all matched objects: owner (P,) = index into ``matches``, ordered by owner;
    vertex index pairs (P, 2); their pixels in each image (P, 2) and 3D points (P, 3) (m, left camera
    frame); and each match's centroid triangulated (K, 3) (NaN if degenerate)."""

    matches: SampleMatches
    owner: npt.NDArray[np.int64]
    pairs: npt.NDArray[np.int64]
    uv_a: F64Array
    uv_b: F64Array
    points_m: F64Array
    centres: F64Array
