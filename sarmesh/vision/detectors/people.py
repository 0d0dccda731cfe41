"""People by OpenCV's HOG + linear SVM pedestrian detector (Dalal & Triggs).

Needs an OpenCV build that still has ``cv2.HOGDescriptor``: opencv-python-headless 4.x (the project
pins it) - the 5.x headless wheels moved HOG and the cascades to contrib. ~100 ms per 640x480 frame
on one core, so the worker runs it on a slower cadence than the shape pipeline.
"""

from __future__ import annotations

import cv2
import numpy as np

from sarmesh.errors import BackendLoadError
from sarmesh.vision._types import AnyArray
from sarmesh.vision.detection import Detection2D
from sarmesh.vision.image_checks import check_image


class PeopleDetector:
    """Full-body people (≥ 64x128 px) as victim hits; confidence is the SVM margin squashed to 0..1."""

    def __init__(self, *, min_margin: float = 0.3, scale: float = 1.05) -> None:
        if not hasattr(cv2, "HOGDescriptor"):
            raise BackendLoadError("this OpenCV build has no HOGDescriptor (use opencv-python-headless 4.x)")
        self._hog = cv2.HOGDescriptor()
        self._hog.setSVMDetector(np.asarray(cv2.HOGDescriptor.getDefaultPeopleDetector(), np.float32))
        self.min_margin = min_margin
        self.scale = scale

    def __call__(self, image: AnyArray) -> list[Detection2D]:
        image = check_image(image, channels=(1, 3))
        if image.shape[0] < 128 or image.shape[1] < 64:
            return []
        boxes, weights = self._hog.detectMultiScale(image, winStride=(8, 8), padding=(8, 8), scale=self.scale)
        out = []
        for (x, y, w, h), m in zip(np.asarray(boxes).reshape(-1, 4), np.asarray(weights).reshape(-1), strict=True):
            if m < self.min_margin:
                continue
            conf = float(1.0 / (1.0 + np.exp(-2.0 * (m - 0.5))))
            out.append(
                Detection2D("person", "victim", conf, (int(x), int(y), int(w), int(h)), (x + w / 2.0, y + h / 2.0))
            )
        return out
