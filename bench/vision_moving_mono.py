"""Moving-mono stereo from a drone's downward camera: error against baseline at 20 m, and time per pair.

Ground scenes of 8 flat objects, 640x480 camera (f = 554 px), two frames a baseline apart along the flight
line (small yaw and altitude changes between them, as a real drone has). Errors are of the object centroids
in the mission frame against the scene's truth. Time per pair is compared with the fixed-rig stereo
pipeline on a 640x480 pair of the same scene size in the same run (the baseline): moving mono also builds
the rig from the two poses for every pair.
"""

from __future__ import annotations

import math
import statistics
import time

import cv2
import numpy as np

from sarmesh.schemas.geometry import Pose
from sarmesh.vision.binarization import GlobalThreshold
from sarmesh.vision.calibration import stereo_from_parameters
from sarmesh.vision.camera import PinholeCamera
from sarmesh.vision.mission_frame import CameraMount
from sarmesh.vision.moving_mono import MovingMonoStereo, mission_points
from sarmesh.vision.scene import ground_scene, intrinsics, random_scene, render
from sarmesh.vision.stereo_pipeline import StereoConfig, StereoPipeline

ALT_M = 20.0
DOWN = CameraMount(pitch_rad=math.pi / 2)


def _errors(mono: MovingMonoStereo, baseline_m: float, seeds: range) -> tuple[list[float], list[float], int, int]:
    horiz, vert, found, total = [], [], 0, 0
    for seed in seeds:
        # A 16 m x 12 m patch: all of it in both views at 20 m up for baselines up to 4 m.
        objs = ground_scene(8, area_m=(-8.0, -6.0, 8.0, 6.0), seed=seed, size_m=(0.6, 1.0), gap_m=0.6)
        centres = [o.centroid_m() for o in objs]
        a = Pose(x_m=-baseline_m / 2, y_m=0.0, z_m=ALT_M, yaw_rad=0.01 * seed)
        b = Pose(x_m=baseline_m / 2, y_m=0.05, z_m=ALT_M + 0.1, yaw_rad=0.01 * seed + 0.02)
        res, cam_a = mono.process(render(mono.camera_at(a), objs).image, a, render(mono.camera_at(b), objs).image, b)
        total += len(objs)
        if not res.objects:
            continue
        pts = mission_points(cam_a, np.stack([o.centroid_m for o in res.objects]))
        for p in pts:
            k = int(np.argmin([np.linalg.norm(c - p) for c in centres]))
            err = p - centres[k]
            horiz.append(float(np.hypot(err[0], err[1])))
            vert.append(abs(float(err[2])))
        found += len(pts)
    return horiz, vert, found, total


def _median_time(fn, repeats: int) -> float:  # type: ignore[no-untyped-def]
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main() -> None:
    cv2.setNumThreads(1)
    cam = PinholeCamera(intrinsics(554.0), np.eye(3), np.zeros(3), 640, 480)
    mono = MovingMonoStereo(cam, DOWN, GlobalThreshold(128, invert=True), StereoConfig(min_area_px=30))
    print(f"moving-mono stereo, downward camera at {ALT_M:g} m, 640x480, f = 554 px, 8 objects x 10 scenes")
    print(f"  {'baseline':>9} {'found':>7} {'horiz median':>13} {'horiz p95':>10} {'height median':>14} {'p95':>7}")
    for baseline in (0.5, 1.0, 2.0, 4.0):
        h, v, found, total = _errors(mono, baseline, range(10))
        if not h:
            print(f"  {baseline:7.1f} m {found:3d}/{total:<3d}  (nothing matched)")
            continue
        print(
            f"  {baseline:7.1f} m {found:3d}/{total:<3d} {statistics.median(h) * 100:10.1f} cm "
            f"{np.percentile(h, 95) * 100:7.1f} cm {statistics.median(v) * 100:11.1f} cm "
            f"{np.percentile(v, 95) * 100:5.1f} cm"
        )
    objs = ground_scene(8, area_m=(-8.0, -6.0, 8.0, 6.0), seed=1, size_m=(0.6, 1.0), gap_m=0.6)
    a = Pose(x_m=-1.0, y_m=0.0, z_m=ALT_M, yaw_rad=0.0)
    b = Pose(x_m=1.0, y_m=0.0, z_m=ALT_M, yaw_rad=0.02)
    ia, ib = render(mono.camera_at(a), objs).image, render(mono.camera_at(b), objs).image
    t_mono = _median_time(lambda: mono.process(ia, a, ib, b), 40)
    rig = stereo_from_parameters(554.0, 0.230, 640, 480)
    scene = random_scene(8, seed=1, camera=rig.left, right=rig.right)
    la, rb = render(rig.left, scene).image, render(rig.right, scene).image
    pipe = StereoPipeline(rig, GlobalThreshold(128, invert=True), StereoConfig())
    t_rig = _median_time(lambda: pipe.process(la, rb), 40)
    print(f"  time per pair: moving mono {t_mono * 1e3:.2f} ms, fixed-rig stereo {t_rig * 1e3:.2f} ms (baseline)")
    print(f"  ratio moving mono / fixed rig: {t_mono / t_rig:.2f}x (the rig is rebuilt from the two poses per pair)")
    latency(mono)


def latency(mono: MovingMonoStereo) -> None:
    """A camera that stamps its frames 120 ms after exposure, on a drone flying at 8 m/s: the pose taken at
    the stamp (baseline) against the pose at stamp minus the latency (``[vision] camera_latency_ms``)."""
    speed, late_s, step_s = 8.0, 0.12, 0.25
    rows: dict[str, list[float]] = {"pose at the stamp (baseline)": [], "pose at stamp - latency": []}
    for seed in range(10):
        objs = ground_scene(8, area_m=(-8.0, -6.0, 8.0, 6.0), seed=seed, size_m=(0.6, 1.0), gap_m=0.6)
        centres = [o.centroid_m() for o in objs]
        at = [Pose(x_m=-1.0 + speed * t, y_m=0.0, z_m=ALT_M, yaw_rad=0.0) for t in (0.0, step_s)]
        late = [Pose(x_m=p.x_m + speed * late_s, y_m=0.0, z_m=ALT_M, yaw_rad=0.0) for p in at]
        images = [render(mono.camera_at(p), objs).image for p in at]
        for name, poses in zip(rows, (late, at), strict=True):
            res, cam_a = mono.process(images[0], poses[0], images[1], poses[1])
            if res.objects:
                for q in mission_points(cam_a, np.stack([o.centroid_m for o in res.objects])):
                    rows[name].append(min(float(np.hypot(*(q - c)[:2])) for c in centres))
    print(f"  camera latency {late_s * 1000:.0f} ms at {speed:g} m/s, {ALT_M:g} m up, 2 m baseline:")
    base = statistics.median(rows["pose at the stamp (baseline)"])
    for name, errs in rows.items():
        med = statistics.median(errs)
        print(f"    {name:<30} horizontal error median {med * 100:6.1f} cm (ratio to baseline {med / base:.3f})")


if __name__ == "__main__":
    main()
