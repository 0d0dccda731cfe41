"""Read occupancy images (PNG/PGM, ROS map_server convention) into a nav_msgs-style occupancy layer.

Pixel value v (0..255, grey) gives occupancy probability p = (255 − v) / 255: p > ``occupied_thresh`` →
100, p < ``free_thresh`` → 0, otherwise −1 (unknown). The image's top row is the north edge, so rows are
flipped into the south-up mission grid.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from sarmesh.errors import ConfigError


def occupancy_from_pixels(
    grey: npt.NDArray[np.uint8], occupied_thresh: float = 0.65, free_thresh: float = 0.196
) -> npt.NDArray[np.int8]:
    """Occupancy layer (−1 unknown, 0 free, 100 occupied), south-up, from a top-down grey image."""
    if grey.ndim != 2 or grey.size == 0:
        raise ConfigError(f"occupancy image must be a non-empty 2-D grey image, got shape {grey.shape}")
    if not 0.0 <= free_thresh < occupied_thresh <= 1.0:
        raise ConfigError(f"need 0 <= free_thresh < occupied_thresh <= 1, got {free_thresh}, {occupied_thresh}")
    p = (255.0 - grey.astype(np.float64)) / 255.0
    occ = np.full(grey.shape, -1, dtype=np.int8)
    occ[p > occupied_thresh] = 100
    occ[p < free_thresh] = 0
    return np.ascontiguousarray(occ[::-1])


def read_occupancy_png(
    path: str | Path, occupied_thresh: float = 0.65, free_thresh: float = 0.196
) -> npt.NDArray[np.int8]:
    """Load an image file with OpenCV and convert it with :func:`occupancy_from_pixels`."""
    import cv2

    data = np.fromfile(str(path), dtype=np.uint8) if Path(path).is_file() else None
    if data is None:
        raise ConfigError(f"occupancy image {path}: no such file")
    img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ConfigError(f"occupancy image {path}: OpenCV cannot decode it (not an image?)")
    return occupancy_from_pixels(np.asarray(img, dtype=np.uint8), occupied_thresh, free_thresh)
