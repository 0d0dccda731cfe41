"""Binarization: separate objects of interest from the background (the paper's segmentation step).

Every binarizer maps an 8-bit grey or BGR frame to a mask of 0 and 255 (OpenCV's convention). Each
keeps its scratch and output buffers between calls, so a steady stream of same-sized frames
allocates nothing per frame; pass ``out=`` to choose the output buffer yourself.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np

from sarmesh.errors import VisionError
from sarmesh.vision._types import U8Array
from sarmesh.vision.image_checks import check_image


class Binarizer(Protocol):
    """Anything that turns a frame into a 0/255 mask of the same height and width."""

    def __call__(self, image: U8Array, out: U8Array | None = None) -> U8Array: ...


def _buffer(cache: dict[tuple[int, ...], U8Array], shape: tuple[int, ...]) -> U8Array:
    buf = cache.get(shape)
    if buf is None:
        buf = np.empty(shape, np.uint8)
        cache[shape] = buf
    return buf


def _check_u8(image: U8Array) -> U8Array:
    image = check_image(image, channels=(1, 3))
    if image.dtype != np.uint8:
        raise VisionError(f"binarization needs an 8-bit frame, got {image.dtype}")
    return image


def _out(out: U8Array | None, cache: dict[tuple[int, ...], U8Array], hw: tuple[int, int]) -> U8Array:
    if out is None:
        return _buffer(cache, (hw[0], hw[1], 1))[:, :, 0]
    if out.shape != hw or out.dtype != np.uint8:
        raise VisionError(f"out buffer must be uint8 {hw}, got {out.dtype} {out.shape}")
    return out


@dataclass
class _Scratch:
    buffers: dict[tuple[int, ...], U8Array] = field(default_factory=dict)

    def grey(self, image: U8Array, channel: int | None) -> U8Array:
        """One 8-bit plane of ``image``: itself if grey, one channel (the paper's speed-up) or the luma."""
        if image.ndim == 2 or image.shape[2] == 1:
            return image.reshape(image.shape[0], image.shape[1])
        dst = _buffer(self.buffers, (image.shape[0], image.shape[1]))
        if channel is None:
            return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY, dst=dst)  # type: ignore[return-value]
        if not 0 <= channel < image.shape[2]:
            raise VisionError(f"channel {channel} out of range for a {image.shape[2]}-channel frame")
        return cv2.extractChannel(image, channel, dst=dst)  # type: ignore[return-value]


class GlobalThreshold:
    """Pixels brighter than ``level`` are objects (darker ones with ``invert``).

    ``channel`` reads a single BGR channel instead of the luma (the paper's one-channel reading).
    """

    def __init__(self, level: int, *, invert: bool = False, channel: int | None = None) -> None:
        if not 0 <= level <= 255:
            raise VisionError(f"threshold level must be 0..255, got {level}")
        self.level = level
        self.invert = invert
        self.channel = channel
        self._scratch = _Scratch()

    def __call__(self, image: U8Array, out: U8Array | None = None) -> U8Array:
        image = _check_u8(image)
        grey = self._scratch.grey(image, self.channel)
        dst = _out(out, self._scratch.buffers, grey.shape)
        mode = cv2.THRESH_BINARY_INV if self.invert else cv2.THRESH_BINARY
        cv2.threshold(grey, self.level, 255, mode, dst=dst)
        return dst


class ChannelRanges:
    """Objects are pixels whose every channel lies in ``[low[c], high[c]]`` (inclusive), as ``cv2.inRange``."""

    def __init__(self, low: tuple[int, ...], high: tuple[int, ...]) -> None:
        if len(low) != len(high) or not 1 <= len(low) <= 4:
            raise VisionError(f"channel ranges need matching low/high of 1..4 channels, got {low} {high}")
        if any(not 0 <= lo <= hi <= 255 for lo, hi in zip(low, high, strict=True)):
            raise VisionError(f"channel ranges must satisfy 0 <= low <= high <= 255, got {low} {high}")
        self.low = np.array(low, np.uint8)
        self.high = np.array(high, np.uint8)
        self._scratch = _Scratch()

    def __call__(self, image: U8Array, out: U8Array | None = None) -> U8Array:
        image = _check_u8(image)
        n = 1 if image.ndim == 2 else image.shape[2]
        if n != len(self.low):
            raise VisionError(f"channel ranges are for {len(self.low)} channel(s), frame has {n}")
        dst = _out(out, self._scratch.buffers, (image.shape[0], image.shape[1]))
        cv2.inRange(image, self.low, self.high, dst=dst)
        return dst


class OtsuThreshold:
    """Global threshold chosen per frame by Otsu's method (bimodal histograms under changing light)."""

    def __init__(self, *, invert: bool = False, channel: int | None = None) -> None:
        self.invert = invert
        self.channel = channel
        self.last_level = 0.0
        self._scratch = _Scratch()

    def __call__(self, image: U8Array, out: U8Array | None = None) -> U8Array:
        image = _check_u8(image)
        grey = self._scratch.grey(image, self.channel)
        dst = _out(out, self._scratch.buffers, grey.shape)
        mode = (cv2.THRESH_BINARY_INV if self.invert else cv2.THRESH_BINARY) | cv2.THRESH_OTSU
        self.last_level, _ = cv2.threshold(grey, 0, 255, mode, dst=dst)
        return dst


class AdaptiveThreshold:
    """Local-mean threshold over a ``block_px`` window minus ``offset`` (uneven light, shadows)."""

    def __init__(
        self, block_px: int = 31, offset: float = 10.0, *, invert: bool = False, channel: int | None = None
    ) -> None:
        if block_px < 3 or block_px % 2 == 0:
            raise VisionError(f"adaptive block must be an odd number >= 3, got {block_px}")
        self.block_px = block_px
        self.offset = offset
        self.invert = invert
        self.channel = channel
        self._scratch = _Scratch()

    def __call__(self, image: U8Array, out: U8Array | None = None) -> U8Array:
        image = _check_u8(image)
        grey = self._scratch.grey(image, self.channel)
        dst = _out(out, self._scratch.buffers, grey.shape)
        mode = cv2.THRESH_BINARY_INV if self.invert else cv2.THRESH_BINARY
        cv2.adaptiveThreshold(grey, 255, cv2.ADAPTIVE_THRESH_MEAN_C, mode, self.block_px, self.offset, dst=dst)
        return dst
