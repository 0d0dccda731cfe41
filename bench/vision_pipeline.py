"""Full stereo pipeline on 640x480 pairs with 5-10 objects, one core: per-stage table (the paper's Table 1)
and the ratio against an OpenCV-only baseline (findContours + approxPolyDP + matchShapes +
triangulatePoints) on the same frames, with the pairing accuracy of both."""

from __future__ import annotations

import dataclasses
import statistics
import time
from typing import Any

import cv2
import numpy as np

from sarmesh.vision.binarization import GlobalThreshold
from sarmesh.vision.calibration import StereoCalibration, stereo_from_parameters
from sarmesh.vision.scene import random_scene, render, transfer
from sarmesh.vision.stereo_pipeline import STAGES, StereoPipeline
from sarmesh.vision.triangulation import triangulate_dlt

PAPER_TABLE1_S = {
    "segment_left": 0.2316,
    "borders_left": 0.0656,
    "patterns_left": 0.1351,
    "segment_right": 0.2309,
    "borders_right": 0.0665,
    "patterns_right": 0.1379,
    "matching": 0.0255,
    "pairing": 0.0248,
    "triangulation": float("nan"),
}  # fmt: skip  (column means of Table 1; the paper does not time triangulation)
PAPER_TOTAL_S = 0.9199
REPEATS = 60


def baseline(calib: StereoCalibration, left: np.ndarray, right: np.ndarray) -> tuple[list[Any], np.ndarray]:
    """OpenCV-only: threshold, findContours, approxPolyDP (ε/2 = 2 px), matchShapes gated by rows,
    vertices paired by index from the topmost vertex, triangulatePoints."""
    polys, cents = [], []
    for img in (left, right):
        grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        _, mask = cv2.threshold(grey, 128, 255, cv2.THRESH_BINARY_INV)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        ps, cs = [], []
        for c in contours:
            m = cv2.moments(c)
            if m["m00"] < 60:
                continue
            p = cv2.approxPolyDP(c, 2.0, True).reshape(-1, 2)
            top = int(np.lexsort((p[:, 0], p[:, 1]))[0])
            ps.append((c, np.roll(p, -top, axis=0).astype(np.float64)))
            cs.append((m["m10"] / m["m00"], m["m01"] / m["m00"]))
        polys.append(ps)
        cents.append(np.array(cs).reshape(-1, 2))
    (pl, pr), (cl, cr) = polys, cents
    cost = np.full((len(pl), len(pr)), np.inf)
    for i, (ci, _) in enumerate(pl):
        for j, (cj, _) in enumerate(pr):
            if abs(cl[i, 1] - cr[j, 1]) <= 4.0 and cl[i, 0] > cr[j, 0]:
                cost[i, j] = cv2.matchShapes(ci, cj, cv2.CONTOURS_MATCH_I1, 0.0)
    pairs = []
    while np.isfinite(cost).any():
        flat = int(np.argmin(cost))
        i, j = flat // cost.shape[1], flat % cost.shape[1]
        pairs.append((i, j))
        cost[i, :] = np.inf
        cost[:, j] = np.inf
    out = []
    all_a, all_b = [], []
    for i, j in pairs:
        va, vb = pl[i][1], pr[j][1]
        n = min(len(va), len(vb))
        out.append((i, j, va[:n], vb[:n]))
        all_a.append(va[:n])
        all_b.append(vb[:n])
    if all_a:
        triangulate_dlt(calib.left, calib.right, np.concatenate(all_a), np.concatenate(all_b))
    return out, cl


def _accuracy(
    calib: StereoCalibration,
    objs: list[Any],
    views: tuple[Any, ...],
    matched: list[tuple[np.ndarray, np.ndarray]],
    by_kind: dict[str, np.ndarray] | None = None,
) -> tuple[int, int, int]:
    """(correct pairs, reported pairs, true vertices of matched objects) for one frame.

    ``by_kind`` (if given) accumulates per shape kind (correct, reported, true vertices of every object
    in the scene paired or not, and those of them recovered: within 3 px of a correct pair's left point)."""
    correct = total = possible = 0
    vl = views[0]
    if by_kind is not None:
        for k, obj in enumerate(objs):
            by_kind.setdefault(obj.kind, np.zeros(4, int))[2] += len(vl.vertices_px[k])
    for ua, ub in matched:
        if len(ua) == 0:
            continue
        k = int(np.argmin([np.hypot(*(v.mean(0) - ua.mean(0))) for v in vl.vertices_px]))
        truth = transfer(ua, objs[k], calib.left, calib.right)
        ok = np.hypot(*(truth - ub).T) < 1.5
        correct += int(ok.sum())
        total += len(ua)
        possible += len(vl.vertices_px[k])
        if by_kind is not None:
            true_v = vl.vertices_px[k]
            near = np.hypot(*(true_v[:, None, :] - ua[ok][None, :, :]).transpose(2, 0, 1)) < 3.0
            by_kind[objs[k].kind] += (int(ok.sum()), len(ua), 0, int(near.any(axis=1).sum()))
    return correct, total, possible


def _split_report(name: str, by_kind: dict[str, np.ndarray]) -> None:
    """Corner shapes (every outline vertex a corner a polygon of width ε can find) and discs (a 48-gon
    rendering of a circle: its vertices turn by 7.5° and are no corners) apart, over every object."""
    corner = sum((v for k, v in by_kind.items() if k != "disc"), np.zeros(4, int))
    disc = by_kind.get("disc", np.zeros(4, int))
    for label, a in (("corner shapes", corner), ("discs", disc)):
        prec = a[0] / a[1] if a[1] else float("nan")
        rec = a[3] / a[2] if a[2] else float("nan")
        print(
            f"    {name:<9} {label:<14}: {a[0]}/{a[1]} pairs correct (precision {prec:.1%}),"
            f" true vertices recovered {a[3]}/{a[2]} ({rec:.1%})"
        )


def main() -> None:
    cv2.setNumThreads(1)
    calib = stereo_from_parameters(554.0, 0.230, 640, 480)
    frames = []
    for seed in range(8):
        objs = random_scene(5 + seed % 6, seed=300 + seed, depth_range_m=(0.8, 3.0))
        frames.append((objs, (render(calib.left, objs), render(calib.right, objs))))
    pipe = StereoPipeline(calib, GlobalThreshold(128, invert=True))
    ours_t, base_t = [], []
    stages: dict[str, list[float]] = {s: [] for s in STAGES}
    acc_ours = np.zeros(3, int)
    acc_base = np.zeros(3, int)
    kinds_ours: dict[str, np.ndarray] = {}
    kinds_base: dict[str, np.ndarray] = {}
    for objs, views in frames:
        left, right = views[0].image, views[1].image
        res = pipe.process(left, right)
        acc_ours += _accuracy(calib, objs, views, [(o.uv_left, o.uv_right) for o in res.objects], kinds_ours)
        bres, _ = baseline(calib, left, right)
        acc_base += _accuracy(calib, objs, views, [(a, b) for _, _, a, b in bres], kinds_base)
        for _ in range(REPEATS):
            t = time.perf_counter()
            r = pipe.process(left, right)
            ours_t.append(time.perf_counter() - t)
            for s in STAGES:
                stages[s].append(r.timings[s])
            t = time.perf_counter()
            baseline(calib, left, right)
            base_t.append(time.perf_counter() - t)
    ours, base = statistics.median(ours_t), statistics.median(base_t)
    print("vision pipeline, one 640x480 stereo pair, 5-10 objects, one core (cv2.setNumThreads(1))")
    print(f"  frames: {len(frames)} x {REPEATS} repeats")
    print(f"  {'stage':<16}{'ours ms':>10}{'paper ms':>11}{'speed-up':>10}")
    for s in STAGES:
        m = statistics.median(stages[s]) * 1e3
        p = PAPER_TABLE1_S[s] * 1e3
        ratio = p / m if np.isfinite(p) else float("nan")
        print(f"  {s:<16}{m:>10.3f}{p:>11.1f}{ratio:>10.0f}")
    total = f"{ours * 1e3:>10.3f}{PAPER_TOTAL_S * 1e3:>11.1f}{PAPER_TOTAL_S / ours:>10.0f}"
    print(f"  {'total (median)':<16}{total}")
    print(f"  target <= 5 ms: {'met' if ours <= 5e-3 else 'NOT met'}")
    print(f"  OpenCV-only baseline median: {base * 1e3:.3f} ms; ours / baseline = {ours / base:.2f}x (target <= 1.5x)")
    for name, a in (("ours", acc_ours), ("baseline", acc_base)):
        prec = a[0] / a[1] if a[1] else float("nan")
        rec = a[0] / a[2] if a[2] else float("nan")
        print(
            f"  pairing {name:<9}: {a[0]}/{a[1]} pairs correct (precision {prec:.1%}),"
            f" recall {rec:.1%} of {a[2]} vertices"
        )
    print("  pairing split (over every object in the scene, paired or not):")
    _split_report("ours", kinds_ours)
    _split_report("baseline", kinds_base)
    robustness(calib, pipe)


def robustness(calib: StereoCalibration, pipe: StereoPipeline) -> None:
    """The same kind of frames with sensor noise (Gaussian, grey levels) and objects tilted up to 0.35 rad
    away from facing the rig: pairing precision and recall, ours against the baseline."""
    print("  robustness (8 frames each; pairs correct / reported, precision, recall of vertices):")
    for noise, tilt in ((0.0, 0.0), (30.0, 0.0), (60.0, 0.0), (0.0, 0.35), (30.0, 0.35)):
        acc = {"ours": np.zeros(3, int), "baseline": np.zeros(3, int)}
        for seed in range(8):
            objs = random_scene(5 + seed % 6, seed=300 + seed, depth_range_m=(0.8, 3.0))
            rng = np.random.default_rng(seed)
            if tilt:
                objs = [
                    dataclasses.replace(o, tilt_rad=(float(rng.uniform(-tilt, tilt)), float(rng.uniform(-tilt, tilt))))
                    for o in objs
                ]
            views = (
                render(calib.left, objs, noise_sigma=noise, seed=2 * seed),
                render(calib.right, objs, noise_sigma=noise, seed=2 * seed + 1),
            )
            res = pipe.process(views[0].image, views[1].image)
            acc["ours"] += _accuracy(calib, objs, views, [(o.uv_left, o.uv_right) for o in res.objects])
            bres, _ = baseline(calib, views[0].image, views[1].image)
            acc["baseline"] += _accuracy(calib, objs, views, [(a, b) for _, _, a, b in bres])
        line = "; ".join(
            f"{name} {a[0]}/{a[1]} {a[0] / max(a[1], 1):.1%} {a[0] / max(a[2], 1):.1%}" for name, a in acc.items()
        )
        print(f"    noise sigma {noise:>4.0f}, tilt <= {tilt:.2f} rad: {line}")


if __name__ == "__main__":
    main()
