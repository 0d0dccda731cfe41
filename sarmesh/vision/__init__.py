"""The Vision-Ware: the paper's shape-based 3D stereo pipeline, calibration, detectors and the vision worker.

Importing this package is cheap (no OpenCV): it only registers the camera backends by URL scheme.
"""

from sarmesh.middleware import backends as _backends

_backends.register("camera", "synthetic", "sarmesh.vision.sources:SyntheticSource")
_backends.register("camera", "file", "sarmesh.vision.sources:FileSource")
_backends.register("camera", "v4l2", "sarmesh.vision.sources:open_v4l2")
_backends.register("camera", "synthetic-ground", "sarmesh.vision.sources:GroundSceneSource")
