"""Body-temperature blobs in a thermal frame.

Accepts a radiometric frame in deg C (float), a 16-bit radiometric frame in centi-kelvin (the common
FLIR Lepton / TLinear format: T = v / 100 − 273.15) or an 8-bit frame with a known linear mapping
(``u8_range_c``: the temperatures that 0 and 255 stand for). Pixels between ``low_c`` and ``high_c``
form blobs; each large enough blob is a victim candidate whose confidence falls off as its mean
temperature leaves the skin range (~30-37 deg C) and rises with its size.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from sarmesh.errors import VisionError
from sarmesh.vision._types import AnyArray, F32Array
from sarmesh.vision.detection import Detection2D
from sarmesh.vision.image_checks import check_image


@dataclass(frozen=True)
class ThermalDetector:
    """Blobs of ``low_c``..``high_c`` of at least ``min_area_px`` pixels."""

    low_c: float = 28.0
    high_c: float = 42.0
    min_area_px: int = 30
    u8_range_c: tuple[float, float] = (0.0, 51.0)
    skin_c: float = 33.5

    def temperatures(self, frame: AnyArray) -> F32Array:
        """The frame in deg C as float32."""
        frame = check_image(frame, name="thermal frame", channels=(1,))
        frame = frame.reshape(frame.shape[0], frame.shape[1])
        if frame.dtype == np.uint8:
            lo, hi = self.u8_range_c
            return np.asarray(frame.astype(np.float32) * np.float32((hi - lo) / 255.0) + np.float32(lo), np.float32)
        if frame.dtype == np.uint16:
            return np.asarray(frame.astype(np.float32) / 100.0 - 273.15, np.float32)
        if frame.dtype.kind == "f":
            return np.asarray(frame, np.float32)
        raise VisionError(f"unsupported thermal frame dtype {frame.dtype}")

    def __call__(self, frame: AnyArray) -> list[Detection2D]:
        t = self.temperatures(frame)
        mask = ((t >= self.low_c) & (t <= self.high_c)).view(np.uint8)
        n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
        out = []
        for k in range(1, n):
            area = int(stats[k, cv2.CC_STAT_AREA])
            if area < self.min_area_px:
                continue
            x, y, w, h = (
                int(stats[k, c]) for c in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT)
            )
            mean_c = float(t[y : y + h, x : x + w][labels[y : y + h, x : x + w] == k].mean())
            temp_score = float(np.exp(-(((mean_c - self.skin_c) / 4.0) ** 2)))
            size_score = min(1.0, area / (4.0 * self.min_area_px))
            out.append(
                Detection2D("thermal", "victim", temp_score * (0.5 + 0.5 * size_score), (x, y, w, h),
                            (float(centroids[k, 0]), float(centroids[k, 1])))
            )  # fmt: skip
        return out
