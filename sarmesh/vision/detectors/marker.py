"""Colour/shape markers: segmentation by per-channel colour ranges (the paper's), then a shape check by
turning distance to a template outline (e.g. an orange triangle marks a victim)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sarmesh.vision._types import AnyArray
from sarmesh.vision.binarization import ChannelRanges
from sarmesh.vision.border_following import find_borders
from sarmesh.vision.detection import Detection2D, Kind
from sarmesh.vision.scene import shape_outline
from sarmesh.vision.turning_function import turning_distances, turning_function, turning_functions
from sarmesh.vision.wide_hull import polygonize_borders


@dataclass
class MarkerDetector:
    """Objects whose colour lies in ``low``..``high`` (BGR) and, if ``shape`` is set, look like it."""

    low: tuple[int, int, int]
    high: tuple[int, int, int]
    shape: str | None = None
    kind: Kind = "victim"
    min_area_px: int = 40
    max_shape_distance: float = 0.15
    eps_px: float = 3.0
    _ranges: ChannelRanges = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._ranges = ChannelRanges(self.low, self.high)
        self._template = turning_function(shape_outline(self.shape)) if self.shape else None

    def __call__(self, image: AnyArray) -> list[Detection2D]:
        mask = self._ranges(image)
        borders = [b for b in find_borders(mask, nested=False) if len(b) >= 8]
        if not borders:
            return []
        polys = polygonize_borders(borders, self.eps_px)
        pats = turning_functions([p.refined for p in polys])
        out = []
        for b, pat in zip(borders, pats, strict=True):
            x0, y0 = b.min(0)
            x1, y1 = b.max(0)
            nb = np.roll(b, -1, 0).astype(np.float64)
            area = float(abs((b[:, 0] * nb[:, 1] - nb[:, 0] * b[:, 1]).sum()) / 2)
            if area < self.min_area_px:
                continue
            conf = 0.9
            if self._template is not None:
                if pat is None:
                    continue
                d = float(turning_distances([self._template], [pat]).distance[0, 0])
                if d > self.max_shape_distance:
                    continue
                conf = float(np.exp(-d / 0.05))
            c = b.mean(0)
            out.append(
                Detection2D(
                    "marker",
                    self.kind,
                    conf,
                    (int(x0), int(y0), int(x1 - x0 + 1), int(y1 - y0 + 1)),
                    (float(c[0]), float(c[1])),
                )
            )
        return out
