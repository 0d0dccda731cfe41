from __future__ import annotations

import numpy as np
import pytest

from sarmesh.errors import VisionError
from sarmesh.schemas.geometry import Pose
from sarmesh.vision.binarization import GlobalThreshold
from sarmesh.vision.camera import PinholeCamera
from sarmesh.vision.mission_frame import CameraMount, camera_to_mission
from sarmesh.vision.moving_mono import MovingMonoStereo, mission_points, relative_rig
from sarmesh.vision.roi_tracking import RoiPredictor, coarse_rois
from sarmesh.vision.scene import SceneObject, intrinsics, render

DOWN = CameraMount(pitch_rad=np.pi / 2)  # a drone camera looking straight down


def _ground_objects() -> list[SceneObject]:
    # Flat shapes lying on the ground (z = 0, facing up), in the mission frame.
    flat = (np.pi, 0.0)  # tilt so the shape's normal points up (+z)
    return [
        SceneObject("square", (1.0, 0.5, 0.0), 0.35, spin_rad=0.3, tilt_rad=flat),
        SceneObject("triangle", (-0.8, -0.6, 0.0), 0.45, spin_rad=1.0, tilt_rad=flat),
        SceneObject("cross", (0.3, -1.5, 0.0), 0.4, tilt_rad=flat),
    ]


def test_camera_to_mission_forward_and_down() -> None:
    pose = Pose(x_m=10.0, y_m=5.0, z_m=2.0, yaw_rad=np.pi / 2)  # facing north
    fwd = CameraMount(x_m=0.5)
    p, _ = camera_to_mission(pose, fwd, np.array([[0.0, 0.0, 3.0]]))
    assert np.allclose(p[0], [10.0, 5.0 + 0.5 + 3.0, 2.0])
    p, c = camera_to_mission(
        Pose(x_m=0, y_m=0, z_m=20.0, yaw_rad=0.0), DOWN, np.array([[1.0, 0.0, 20.0]]), np.diag([1.0, 2.0, 9.0])[None]
    )
    assert np.allclose(p[0], [0.0, -1.0, 0.0])  # image right = south when facing east, looking down
    assert c is not None and c[0][2, 2] == pytest.approx(9.0)


def test_moving_mono_from_two_drone_poses() -> None:
    cam = PinholeCamera(intrinsics(554.0), np.eye(3), np.zeros(3), 640, 480)
    mono = MovingMonoStereo(cam, DOWN, GlobalThreshold(128, invert=True))
    a = Pose(x_m=0.0, y_m=0.0, z_m=6.0, yaw_rad=0.05)
    b = Pose(x_m=0.6, y_m=0.1, z_m=6.05, yaw_rad=0.08)
    objs = _ground_objects()
    img_a = render(mono.camera_at(a), objs).image
    img_b = render(mono.camera_at(b), objs).image
    res, cam_a = mono.process(img_a, a, img_b, b)
    assert len(res.objects) == 3
    centres = mission_points(cam_a, np.stack([o.centroid_m for o in res.objects]))
    for c in centres:
        truth = min((np.array(o.centre_m) for o in objs), key=lambda t: np.linalg.norm(t - c))
        assert np.linalg.norm(c - truth) < 0.06  # 6 m away with a 0.6 m baseline
    with pytest.raises(VisionError):
        relative_rig(mono.camera_at(a), mono.camera_at(a))


def test_roi_predictor_follows_an_accelerating_object() -> None:
    pred = RoiPredictor()
    assert pred.predict(0.0, (640, 480)) is None
    for k, t in enumerate([0.0, 0.1, 0.2]):
        x = 100 + 200 * t + 0.5 * 400 * t * t
        pred.update(t, (int(x), 200, 30, 30))
        del k
    roi = pred.predict(0.3, (640, 480))
    assert roi is not None
    x_true = 100 + 200 * 0.3 + 0.5 * 400 * 0.09
    assert roi[0] <= x_true and x_true + 30 <= roi[0] + roi[2]
    assert roi[2] < 120  # a window, not the frame


def test_coarse_scan_finds_objects_ten_px_wide() -> None:
    mask = np.zeros((480, 640), np.uint8)
    mask[100:130, 200:260] = 255
    mask[300:312, 500:511] = 255
    rois = coarse_rois(mask, 10)
    assert len(rois) == 2
    for x, y, w, h in rois:
        assert mask[y : y + h, x : x + w].sum() > 0
