"""Validation of images entering the pipeline: every malformed frame becomes a :class:`VisionError`."""

from __future__ import annotations

from typing import Any

import numpy as np

from sarmesh.errors import VisionError
from sarmesh.vision._types import AnyArray

#: The smallest frame the pipeline accepts (a border needs at least a 3x3 neighbourhood).
MIN_SIDE_PX = 3


def check_image(image: Any, *, name: str = "image", channels: tuple[int, ...] | None = None) -> AnyArray:
    """Return ``image`` as an ndarray if it is a usable 2-D (grey) or 3-D (H, W, C) frame.

    Raises :class:`VisionError` naming the problem for None, non-arrays, empty or tiny frames, odd
    shapes, unsupported dtypes, a channel count outside ``channels`` and NaN/inf in float frames.
    """
    if image is None:
        raise VisionError(f"{name} is None (camera returned no frame?)")
    if not isinstance(image, np.ndarray):
        raise VisionError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.ndim not in (2, 3):
        raise VisionError(f"{name} must be 2-D (grey) or 3-D (H, W, C), got shape {image.shape}")
    if image.shape[0] < MIN_SIDE_PX or image.shape[1] < MIN_SIDE_PX:
        raise VisionError(f"{name} is empty or too small: shape {image.shape}")
    n_channels = 1 if image.ndim == 2 else image.shape[2]
    if channels is not None and n_channels not in channels:
        raise VisionError(f"{name} has {n_channels} channel(s), expected one of {channels}")
    if image.dtype.kind == "f":
        if not np.isfinite(image).all():
            raise VisionError(f"{name} contains NaN or infinite values")
    elif image.dtype not in (np.uint8, np.uint16, np.int16):
        raise VisionError(f"{name} has unsupported dtype {image.dtype}")
    return image


def check_pair(left: Any, right: Any, *, channels: tuple[int, ...] | None = None) -> tuple[AnyArray, AnyArray]:
    """Check both frames of a stereo pair and that they have the same shape and dtype."""
    a = check_image(left, name="left image", channels=channels)
    b = check_image(right, name="right image", channels=channels)
    if a.shape != b.shape or a.dtype != b.dtype:
        raise VisionError(f"stereo pair mismatch: left {a.shape} {a.dtype} vs right {b.shape} {b.dtype}")
    return a, b
