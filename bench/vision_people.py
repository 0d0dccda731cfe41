"""People located in 3D: depth error of the HOG boxes' centres (baseline) against the boxes' pixels matched
in the other image (box_disparity), and the time that matching adds to the detector's.

One standing person silhouette (1.76 m) per 640x480 stereo pair (230 mm baseline, f = 554 px), at random
depths of 4-9 m and across the view, light sensor noise. Also: how often the detector misses the person in
one of the two images, and how many of those the one-image epipolar search still locates.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from sarmesh.vision.calibration import stereo_from_parameters
from sarmesh.vision.detection import locate_stereo
from sarmesh.vision.detectors.people import PeopleDetector
from sarmesh.vision.scene import SceneObject, render

SCENES = 60


def main() -> None:
    rig = stereo_from_parameters(554.0, 0.230, 640, 480)
    det = PeopleDetector()
    rng = np.random.default_rng(0)
    box_err, pix_err, t_detect, t_locate, t_refine = [], [], [], [], []
    one_sided = one_sided_found = missed = 0
    for k in range(SCENES):
        z = float(rng.uniform(4.0, 9.0))
        x = float(rng.uniform(-0.35, 0.35)) * z
        person = [SceneObject("person", (x, 0.3, z), 0.88, colour_bgr=(60, 50, 45))]
        vl = render(rig.left, person, noise_sigma=3.0, seed=2 * k)
        vr = render(rig.right, person, noise_sigma=3.0, seed=2 * k + 1)
        t0 = time.perf_counter()
        left, right = det(vl.image), det(vr.image)
        t_detect.append(time.perf_counter() - t0)
        if not left:
            missed += 1
            continue
        t0 = time.perf_counter()
        plain = locate_stereo(rig, left, right)
        t_locate.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        refined = locate_stereo(rig, left, right, images=(vl.image, vr.image))
        t_refine.append(time.perf_counter() - t0)
        if not right:
            one_sided += 1
            one_sided_found += int(bool(refined))
        if plain:
            box_err.append(abs(plain[0].position_m[2] - z) / z)
        if plain and refined:
            pix_err.append(abs(refined[0].position_m[2] - z) / z)
    print(f"people at 4-9 m, {SCENES} stereo pairs: missed in the left image {missed}")
    print(
        f"  depth error, box centres (baseline): median {statistics.median(box_err) * 100:.2f} %, "
        f"worst {max(box_err) * 100:.2f} %"
    )
    print(
        f"  depth error, box pixels matched:     median {statistics.median(pix_err) * 100:.2f} %, "
        f"worst {max(pix_err) * 100:.2f} % "
        f"(ratio of medians {statistics.median(pix_err) / statistics.median(box_err):.3f})"
    )
    print(f"  missed in the right image only: {one_sided}, located there by the epipolar search: {one_sided_found}")
    print(
        f"  time per pair: HOG on both images {statistics.median(t_detect) * 1000:.1f} ms, locating by boxes "
        f"{statistics.median(t_locate) * 1000:.2f} ms, by pixels {statistics.median(t_refine) * 1000:.2f} ms "
        f"(ratio to HOG {statistics.median(t_refine) / statistics.median(t_detect):.3f})"
    )


if __name__ == "__main__":
    main()
