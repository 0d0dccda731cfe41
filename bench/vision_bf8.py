"""Border following on a rendered 640x480 mask with 8 objects: the paper's BF8 in pure Python against
cv2.findContours (Suzuki-Abe, C++) on the same mask; both give identical borders."""

from __future__ import annotations

import statistics
import time

import cv2
import numpy as np

from sarmesh.vision.border_following import borders_bf4, borders_bf8, find_borders
from sarmesh.vision.scene import random_scene, render, stereo_cameras


def _median(fn, mask: np.ndarray, repeats: int) -> float:  # type: ignore[no-untyped-def]
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn(mask)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main() -> None:
    cv2.setNumThreads(1)
    left, _ = stereo_cameras()
    img = render(left, random_scene(8, seed=1)).image
    mask = np.where(img[:, :, 0] < 128, 255, 0).astype(np.uint8)
    a, b = borders_bf8(mask), find_borders(mask)
    assert sorted(x.tobytes() for x in a) == sorted(x.tobytes() for x in b)
    n_px = sum(len(x) for x in a)
    t_py = _median(borders_bf8, mask, 30)
    t_py4 = _median(borders_bf4, mask, 30)
    t_cv = _median(find_borders, mask, 300)
    print(f"border following, 640x480 mask, {len(a)} objects, {n_px} border pixels, one core")
    print(f"  BF8 pure Python     {t_py * 1e3:8.3f} ms  ({t_py / len(a) * 1e3:.3f} ms per object)")
    print(f"  BF4 pure Python     {t_py4 * 1e3:8.3f} ms")
    print(f"  cv2.findContours    {t_cv * 1e3:8.3f} ms")
    print(f"  speed-up of the vectorised path over pure-Python BF8: {t_py / t_cv:.1f}x (identical borders)")


if __name__ == "__main__":
    main()
