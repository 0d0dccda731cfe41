from __future__ import annotations

import numpy as np
import pytest

from sarmesh.errors import VisionError
from sarmesh.vision.box_disparity import match_box
from sarmesh.vision.calibration import StereoCalibration
from sarmesh.vision.detection import locate_stereo, to_detection3d
from sarmesh.vision.detectors.marker import MarkerDetector
from sarmesh.vision.detectors.people import PeopleDetector
from sarmesh.vision.detectors.thermal import ThermalDetector
from sarmesh.vision.scene import SceneObject, render, thermal_to_u8


def _scene() -> list[SceneObject]:
    return [
        SceneObject("disc", (0.2, 0.1, 2.0), 0.15, temperature_c=35.0),
        SceneObject("triangle", (-0.4, 0.0, 1.5), 0.08, colour_bgr=(0, 120, 255)),
        SceneObject("square", (0.5, -0.3, 3.0), 0.1, colour_bgr=(0, 120, 255), temperature_c=60.0),
    ]


def test_thermal_blob_located_in_3d_with_covariance(rig: StereoCalibration) -> None:
    vl, vr = render(rig.left, _scene()), render(rig.right, _scene())
    det = ThermalDetector()
    left, right = det(vl.thermal_c), det(vr.thermal_c)
    assert [d.label for d in left] == ["thermal"]  # the 60 deg C square is not a body
    (hit,) = locate_stereo(rig, left, right, sensor="camera.thermal")
    assert hit.kind == "victim" and 0.5 < hit.confidence <= 1.0
    assert np.allclose(hit.position_m, [0.2, 0.1, 2.0], atol=0.02)
    sd = np.sqrt(np.diag(hit.covariance_m2))
    assert sd[2] > sd[0] > 0  # depth is the uncertain direction
    msg = to_detection3d(hit, detection_id="r1-1", robot_id="r1", seq=1, stamp_ms=5)
    assert msg.sensor == "camera.thermal" and msg.frame == "camera"


@pytest.mark.parametrize("encoding", ["u8", "centikelvin"])
def test_thermal_encodings(rig: StereoCalibration, encoding: str) -> None:
    t = render(rig.left, _scene()).thermal_c
    frame = thermal_to_u8(t) if encoding == "u8" else np.round((t + 273.15) * 100).astype(np.uint16)
    hits = ThermalDetector()(frame)
    assert len(hits) == 1 and hits[0].box_px[2] > 60


def test_thermal_bad_frames() -> None:
    det = ThermalDetector()
    with pytest.raises(VisionError):
        det(np.full((10, 10), np.nan, np.float32))
    with pytest.raises(VisionError):
        det(np.zeros((10, 10, 3), np.uint8))
    assert det(np.full((50, 50), 20.0, np.float32)) == []


def test_marker_by_colour_and_shape(rig: StereoCalibration) -> None:
    vl, vr = render(rig.left, _scene()), render(rig.right, _scene())
    orange = MarkerDetector((0, 80, 200), (60, 180, 255), shape="triangle")
    left, right = orange(vl.image), orange(vr.image)
    assert len(left) == 1  # the orange square has the wrong shape
    (hit,) = locate_stereo(rig, left, right)
    assert hit.position_m[2] == pytest.approx(1.5, rel=0.01)
    any_shape = MarkerDetector((0, 80, 200), (60, 180, 255))
    assert len(any_shape(vl.image)) == 2


def test_people_detector_runs_and_is_quiet_on_empty_scenes(rig: StereoCalibration) -> None:
    det = PeopleDetector()
    assert det(render(rig.left, _scene()).image) == []
    assert det(np.zeros((60, 40, 3), np.uint8)) == []
    with pytest.raises(VisionError):
        det(np.zeros((0, 0), np.uint8))


@pytest.mark.parametrize(("x_m", "z_m"), [(-0.8, 4.0), (0.6, 5.0), (0.0, 6.0), (0.6, 8.0)])
def test_people_detector_locates_a_standing_person(rig: StereoCalibration, x_m: float, z_m: float) -> None:
    person = [SceneObject("person", (x_m, 0.3, z_m), 0.88, colour_bgr=(60, 50, 45))]
    vl, vr = render(rig.left, person, noise_sigma=3.0), render(rig.right, person, noise_sigma=3.0, seed=1)
    det = PeopleDetector()
    left, right = det(vl.image), det(vr.image)
    assert len(left) == 1 and len(right) == 1
    (hit,) = locate_stereo(rig, left, right, images=(vl.image, vr.image))
    assert hit.label == "person" and hit.kind == "victim" and hit.confidence > 0.5
    # The boxes' centres alone put it up to ~20 % off in depth (HOG's 8 px stride); the boxes' pixels do not.
    assert hit.position_m[2] == pytest.approx(z_m, rel=0.02)
    assert hit.position_m[0] == pytest.approx(x_m, abs=0.05)


def test_box_match_needs_texture_and_room(rig: StereoCalibration) -> None:
    flat = np.full((480, 640, 3), 200, np.uint8)
    assert match_box(flat, flat, (100, 100, 60, 120), (130.0, 160.0), (120.0, 160.0), (30.0, 12.0)) is None
    scene = render(rig.left, [SceneObject("person", (0.0, 0.3, 5.0), 0.88)]).image
    corner = match_box(scene, scene, (630, 470, 40, 40), (635.0, 475.0), (630.0, 475.0), (5.0, 5.0))
    assert corner is None  # 10x10 px of the box are inside the image
    with pytest.raises(VisionError, match="differ in size"):
        match_box(scene, scene[:, :320], (100, 100, 60, 120), (130.0, 160.0), (120.0, 160.0), (30.0, 12.0))
    hit = match_box(scene, scene, (270, 140, 100, 200), (320.0, 240.0), (326.0, 243.0), (20.0, 8.0))
    assert hit is not None
    u, v, score = hit
    assert (u, v) == pytest.approx((320.0, 240.0), abs=0.3) and score > 0.99  # the same image: zero disparity


def test_a_person_missed_in_the_right_image_is_found_there_by_its_pixels(rig: StereoCalibration) -> None:
    person = [SceneObject("person", (0.6, 0.3, 5.0), 0.88, colour_bgr=(60, 50, 45))]
    vl, vr = render(rig.left, person, noise_sigma=3.0), render(rig.right, person, noise_sigma=3.0, seed=1)
    left = PeopleDetector()(vl.image)
    assert locate_stereo(rig, left, []) == []  # boxes alone need a hit in both images
    (hit,) = locate_stereo(rig, left, [], images=(vl.image, vr.image))
    assert hit.position_m[2] == pytest.approx(5.0, rel=0.02)
    # Nothing like the box in the right image: no guess.
    blank = np.full_like(vr.image, 235)
    assert locate_stereo(rig, left, [], images=(vl.image, blank)) == []
