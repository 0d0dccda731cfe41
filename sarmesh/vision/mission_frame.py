"""Camera frame → mission frame, from the robot's pose (telemetry) and the camera's mount on the robot.

Frames: camera = OpenCV (x right, y down, z forward); body = x forward, y left, z up; mission = local
ENU (x east, y north, z up). The body's attitude is ``Rz(yaw) Ry(pitch) Rx(roll)`` in the mission frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sarmesh.schemas.geometry import Pose
from sarmesh.vision._types import F64Array
from sarmesh.vision.scene import rotation_xyz

#: Camera axes in the body frame for a camera looking along the body's x axis.
BODY_FROM_FORWARD_CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class CameraMount:
    """Where the (left) camera sits on the robot (m, body frame) and how it is turned from looking forward
    (rad; ``pitch_rad = pi/2`` looks straight down)."""

    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0

    def rotation(self) -> F64Array:
        """Camera axes in the body frame."""
        return np.asarray(
            rotation_xyz(self.roll_rad, self.pitch_rad, self.yaw_rad) @ BODY_FROM_FORWARD_CAMERA, np.float64
        )

    def offset(self) -> F64Array:
        """Camera centre in the body frame (m)."""
        return np.array([self.x_m, self.y_m, self.z_m])


def pose_rotation(pose: Pose) -> F64Array:
    """Body axes in the mission frame."""
    return rotation_xyz(pose.roll_rad, pose.pitch_rad, pose.yaw_rad)


def camera_to_mission(
    pose: Pose, mount: CameraMount, points_m: F64Array, covariances_m2: F64Array | None = None
) -> tuple[F64Array, F64Array | None]:
    """Mission-frame points (N, 3) and covariances (N, 3, 3) of camera-frame ones."""
    R = pose_rotation(pose) @ mount.rotation()
    t = pose_rotation(pose) @ mount.offset() + np.array([pose.x_m, pose.y_m, pose.z_m])
    pts = np.asarray(points_m, np.float64).reshape(-1, 3) @ R.T + t
    if covariances_m2 is None:
        return pts, None
    return pts, np.asarray(R @ np.asarray(covariances_m2, np.float64) @ R.T, np.float64)


def camera_pose(pose: Pose, mount: CameraMount) -> tuple[F64Array, F64Array]:
    """``(R, t)`` taking mission points into this camera's frame (``X_cam = R @ X + t``)."""
    R_wc = pose_rotation(pose) @ mount.rotation()
    c = pose_rotation(pose) @ mount.offset() + np.array([pose.x_m, pose.y_m, pose.z_m])
    return np.asarray(R_wc.T, np.float64), np.asarray(-R_wc.T @ c, np.float64)
