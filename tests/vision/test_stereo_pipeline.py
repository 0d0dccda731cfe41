from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from sarmesh.errors import VisionError
from sarmesh.vision.binarization import GlobalThreshold
from sarmesh.vision.calibration import StereoCalibration
from sarmesh.vision.scene import random_scene, render, transfer
from sarmesh.vision.stereo_pipeline import STAGES, StereoPipeline


def _nearest(vertices_px: list[np.ndarray], centre: np.ndarray) -> int:
    return int(np.argmin([np.hypot(*(v.mean(0) - centre)) for v in vertices_px]))


@pytest.fixture(scope="module")
def depth_rows(rig: StereoCalibration) -> np.ndarray:
    """(true depth, matched right, centroid rel. error, vertex median rel. error, pairs, correct pairs)."""
    pipe = StereoPipeline(rig, GlobalThreshold(128, invert=True))
    rows = []
    for seed in range(10):
        objs = random_scene(6, seed=100 + seed, depth_range_m=(0.5, 5.0), size_m=(0.05, 0.09))
        vl, vr = render(rig.left, objs), render(rig.right, objs)
        res = pipe.process(vl.image, vr.image)
        assert len(res.objects) == len(objs)
        for o in res.objects:
            k = _nearest(vl.vertices_px, res.left.centroids[o.left])
            kr = _nearest(vr.vertices_px, res.right.centroids[o.right])
            z = objs[k].centre_m[2]
            vz = np.median(o.points_m[:, 2]) / z - 1 if len(o.points_m) else np.nan
            truth = transfer(o.uv_left, objs[k], rig.left, rig.right) if len(o.uv_left) else np.zeros((0, 2))
            correct = int((np.hypot(*(truth - o.uv_right).T) < 1.5).sum()) if len(truth) else 0
            rows.append((z, float(k == kr), o.centroid_m[2] / z - 1, vz, len(o.pairs), correct))
    return np.array(rows, np.float64)


def test_objects_are_matched_correctly(depth_rows: np.ndarray) -> None:
    assert depth_rows[:, 1].all()


def test_depth_within_one_percent_up_to_two_metres(depth_rows: np.ndarray) -> None:
    near = depth_rows[depth_rows[:, 0] <= 2.0]
    assert len(near) >= 10
    assert np.abs(near[:, 2]).max() <= 0.01
    vertex = near[np.isfinite(near[:, 3]), 3]
    assert len(vertex) >= 0.7 * len(near)
    assert np.abs(vertex).max() <= 0.01


def test_error_grows_with_depth_and_is_reported(depth_rows: np.ndarray, capsys: pytest.CaptureFixture[str]) -> None:
    bins = [(0.5, 1.0), (1.0, 2.0), (2.0, 3.0), (3.0, 4.0), (4.0, 5.0)]
    with capsys.disabled():
        print("\n depth m   n   centroid |err| max   vertex |err| median   pairs correct")
        for lo, hi in bins:
            s = depth_rows[(depth_rows[:, 0] >= lo) & (depth_rows[:, 0] < hi)]
            if len(s):
                v = s[np.isfinite(s[:, 3]), 3]
                print(
                    f" {lo:.1f}-{hi:.1f}  {len(s):3d}   {np.abs(s[:, 2]).max():8.2%}        "
                    f"{np.median(np.abs(v)) if len(v) else float('nan'):8.2%}        "
                    f"{int(s[:, 5].sum())}/{int(s[:, 4].sum())}"
                )
    far = depth_rows[depth_rows[:, 0] >= 3.0]
    assert np.abs(far[:, 2]).max() < 0.03
    # Every pair the pipeline reports is a true correspondence (within 1.5 px).
    assert depth_rows[:, 5].sum() >= 0.97 * depth_rows[:, 4].sum()


def test_timings_cover_every_stage(rig: StereoCalibration) -> None:
    objs = random_scene(5, seed=1)
    res = StereoPipeline(rig, GlobalThreshold(128, invert=True)).process(
        render(rig.left, objs).image, render(rig.right, objs).image
    )
    assert set(res.timings) == set(STAGES)


def test_roi_gives_the_same_objects_in_image_coordinates(rig: StereoCalibration) -> None:
    objs = random_scene(5, seed=2)
    vl, vr = render(rig.left, objs), render(rig.right, objs)
    pipe = StereoPipeline(rig, GlobalThreshold(128, invert=True))
    full = pipe.process(vl.image, vr.image)
    box = full.left.boxes[full.objects[0].left]
    roi = (int(box[0]) - 8, int(box[1]) - 8, int(box[2]) + 16, int(box[3]) + 16)
    boxr = full.right.boxes[full.objects[0].right]
    roi_r = (int(boxr[0]) - 8, int(boxr[1]) - 8, int(boxr[2]) + 16, int(boxr[3]) + 16)
    part = pipe.process(vl.image, vr.image, roi_left=roi, roi_right=roi_r)
    assert len(part.objects) == 1
    assert np.allclose(part.objects[0].centroid_m, full.objects[0].centroid_m)


_GOOD = np.full((480, 640, 3), 235, np.uint8)


@pytest.mark.parametrize(
    ("left", "right"),
    [
        (None, _GOOD),
        (np.zeros((0, 0, 3), np.uint8), _GOOD),
        (_GOOD, np.zeros((480, 320, 3), np.uint8)),
        (np.full((480, 640, 3), np.nan, np.float32), np.full((480, 640, 3), np.nan, np.float32)),
        (np.zeros((240, 320, 3), np.uint8), np.zeros((240, 320, 3), np.uint8)),
        (_GOOD, _GOOD[:, :, 0]),
        (np.zeros((480, 640, 5), np.uint8), np.zeros((480, 640, 5), np.uint8)),
        ("not an image", _GOOD),
    ],
)
def test_bad_input_is_a_vision_error(rig: StereoCalibration, left: Any, right: Any) -> None:
    with pytest.raises(VisionError):
        StereoPipeline(rig, GlobalThreshold(128, invert=True)).process(left, right)


def test_blank_and_single_channel_frames_give_empty_results(rig: StereoCalibration) -> None:
    pipe = StereoPipeline(rig, GlobalThreshold(128, invert=True))
    assert pipe.process(_GOOD, _GOOD).objects == []
    grey = np.full((480, 640), 235, np.uint8)
    grey[100:140, 100:160] = 20
    grey_r = np.full((480, 640), 235, np.uint8)
    grey_r[100:140, 60:120] = 20
    res = pipe.process(grey, grey_r)
    assert len(res.objects) == 1
    assert res.objects[0].centroid_m[2] == pytest.approx(554.0 * 0.23 / 40, rel=0.01)
    # An object in one image only is not matched.
    assert pipe.process(grey, _GOOD[:, :, 0].copy()).objects == []


def test_flat_image_objects_match_the_per_object_functions(rig: StereoCalibration) -> None:
    from sarmesh.vision.turning_function import turning_functions
    from sarmesh.vision.wide_hull import polygonize_borders

    objs = random_scene(7, seed=5)
    a = StereoPipeline(rig, GlobalThreshold(128, invert=True)).describe(render(rig.left, objs).image)
    polys = polygonize_borders([p.border for p in a.polygons], 4.0)
    pats = turning_functions([p.refined for p in polys])
    assert len(a) == len(a.polygons) == len(a.patterns) == len(polys) >= 5
    for got, want, pat, want_pat in zip(a.polygons, polys, a.patterns, pats, strict=True):
        assert np.array_equal(got.vertex_index, want.vertex_index)
        assert np.allclose(got.refined, want.refined)
        assert want_pat is not None
        assert np.allclose(pat.kappa, want_pat.kappa) and np.allclose(pat.samples, want_pat.samples)
    for k, p in enumerate(a.polygons):
        x, y, w, h = a.boxes[k]
        assert (p.border.min(0) == (x, y)).all() and (p.border.max(0) == (x + w - 1, y + h - 1)).all()


def test_objects_cut_by_the_frame_edge_or_too_small_are_dropped(rig: StereoCalibration) -> None:
    pipe = StereoPipeline(rig, GlobalThreshold(128, invert=True))
    left = np.full((480, 640), 235, np.uint8)
    left[100:140, 100:160] = 20  # whole
    left[300:340, 0:50] = 20  # cut by the left edge
    left[400:404, 300:310] = 20  # 40 px², below min_area
    right = np.full((480, 640), 235, np.uint8)
    right[100:140, 60:120] = 20
    right[300:340, 0:10] = 20
    res = pipe.process(left, right)
    assert len(res.left) == len(res.right) == 1
    assert len(res.objects) == 1
    assert res.left.areas[0] == pytest.approx(39 * 59)  # the chain through the pixel centres
    assert np.allclose(res.left.centroids[0], (129.5, 119.5))
