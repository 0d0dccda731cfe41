"""Moving-mono stereo (the drone): two frames from one camera taken a known displacement apart.

The robot's poses at the two instants (telemetry) and the camera mount give both camera poses; the
second is re-expressed relative to the first, and the pair goes through the same stereo pipeline
(matching uses the general epipolar geometry, so no rectification is needed). Points come back in
the first camera's frame and, via :func:`mission_points`, in the mission frame. Precision grows with
the displacement, as the paper notes.
"""

from __future__ import annotations

import numpy as np

from sarmesh.errors import VisionError
from sarmesh.schemas.geometry import Pose
from sarmesh.vision._types import AnyArray, F64Array
from sarmesh.vision.binarization import Binarizer
from sarmesh.vision.calibration import StereoCalibration
from sarmesh.vision.camera import PinholeCamera
from sarmesh.vision.mission_frame import CameraMount, camera_pose
from sarmesh.vision.stereo_pipeline import StereoConfig, StereoPipeline, StereoResult


def relative_rig(first: PinholeCamera, second: PinholeCamera) -> StereoCalibration:
    """The two views as a stereo rig in the first camera's frame."""
    R = second.R @ first.R.T
    t = second.t - R @ first.t
    if np.linalg.norm(t) < 1e-3:
        raise VisionError(f"camera moved only {np.linalg.norm(t) * 1000:.1f} mm between the frames; need a baseline")
    a = PinholeCamera(first.K, np.eye(3), np.zeros(3), first.width, first.height, first.dist)
    b = PinholeCamera(second.K, R, t, second.width, second.height, second.dist)
    return StereoCalibration(a, b)


class MovingMonoStereo:
    """Triangulates objects from two frames of one calibrated camera at two known robot poses."""

    def __init__(
        self, camera: PinholeCamera, mount: CameraMount, binarizer: Binarizer, config: StereoConfig | None = None
    ) -> None:
        self.camera = camera
        self.mount = mount
        self.binarizer = binarizer
        self.config = config or StereoConfig()

    def camera_at(self, pose: Pose) -> PinholeCamera:
        """The camera (mission-frame pose) when the robot is at ``pose``."""
        R, t = camera_pose(pose, self.mount)
        return PinholeCamera(self.camera.K, R, t, self.camera.width, self.camera.height, self.camera.dist)

    def process(
        self, first: AnyArray, pose_first: Pose, second: AnyArray, pose_second: Pose
    ) -> tuple[StereoResult, PinholeCamera]:
        """The pipeline result (first camera's frame) and the first camera, for :func:`mission_points`."""
        cam_a, cam_b = self.camera_at(pose_first), self.camera_at(pose_second)
        return self.process_rig(first, second, relative_rig(cam_a, cam_b)), cam_a

    def process_rig(self, first: AnyArray, second: AnyArray, rig: StereoCalibration) -> StereoResult:
        """The pipeline on two frames whose rig (:func:`relative_rig` of their cameras) is already known."""
        return StereoPipeline(rig, self.binarizer, self.config).process(first, second)


def mission_points(camera: PinholeCamera, points_m: F64Array) -> F64Array:
    """Camera-frame points (N, 3) of ``camera`` in the frame its pose is expressed in."""
    return np.asarray((np.asarray(points_m, np.float64) - camera.t) @ camera.R, np.float64)
