"""The vision worker in moving-mono mode: one downward camera on a drone flying over a ground scene.

The synthetic-ground source renders what the camera sees from each pose the test flies; the worker pairs
frames a baseline apart and triangulates. Detections must land on the objects of the scene in the
mission frame, and bad frames, missing poses and short baselines must be counted, never crash it.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from sarmesh.errors import ConfigError
from sarmesh.middleware.backends import parse_url as open_source_url
from sarmesh.schemas.detections import Detection3D
from sarmesh.schemas.geometry import Pose
from sarmesh.schemas.robot import Telemetry
from sarmesh.schemas.samples import samples
from sarmesh.vision.camera import PinholeCamera
from sarmesh.vision.mesh_link import PoseTracker
from sarmesh.vision.mission_frame import CameraMount, camera_pose
from sarmesh.vision.scene import render
from sarmesh.vision.sources import GroundSceneSource, MonoFrame, _MonoSource, open_source
from sarmesh.vision.worker import VisionWorker, collect, config_from_dict

SCENE = "synthetic-ground://scene?objects=8&victims=3&seed=2&area=0,0,40,30&fps=0"
DOWN = {"pitch_rad": math.pi / 2}


def _mono(**kw: object) -> dict[str, object]:
    doc: dict[str, object] = {
        "robot_id": "drone-1", "source": SCENE, "mode": "moving_mono", "detectors": ["shape", "thermal"],
        "mount": DOWN, "min_baseline_m": 1.4, "min_area_px": 30,
    }  # fmt: skip
    doc.update(kw)
    return doc


class _Flight:
    """Poses along three lanes over the scene at 18 m, 1.5 m apart: the camera's track."""

    def __init__(self) -> None:
        self.poses = [
            Pose(x_m=-4.0 + 1.5 * k, y_m=y, z_m=18.0, yaw_rad=0.02) for y in (6.0, 15.0, 24.0) for k in range(33)
        ]
        self.i = 0

    def now(self) -> Pose | None:
        return self.poses[min(self.i, len(self.poses) - 1)]

    def fly(self, worker: VisionWorker) -> Iterator[list[Detection3D] | None]:
        for i in range(len(self.poses)):
            self.i = i
            yield worker.step()


def test_detections_land_on_the_ground_objects_in_the_mission_frame() -> None:
    got: list[Detection3D] = []
    flight = _Flight()
    src = open_source(SCENE)
    assert isinstance(src, GroundSceneSource)
    with VisionWorker(config_from_dict(_mono()), got.append, pose_provider=flight.now, source=src) as w:
        for _ in flight.fly(w):
            pass
        counts = dict(w.counts)
    # Three lanes of 33 frames; the first frame of each lane pairs with the previous lane's last one, far away
    # in time but not beyond max_pair_gap_s, so every frame after the very first completes a pair.
    assert counts["frames"] == 99 and counts["pairs"] == 98, counts
    truth = src.objects
    centres = [o.centroid_m() for o in truth]
    seen: set[int] = set()
    for d in got:
        assert d.frame == "mission" and d.robot_id == "drone-1"
        p = np.array(d.position_m)
        k = int(np.argmin([np.linalg.norm(c - p) for c in centres]))
        err = p - centres[k]
        # 18 m up with a 1.5 m baseline: centimetres across, a decimetre in height.
        assert np.hypot(err[0], err[1]) < 0.15 and abs(err[2]) < 0.3, (d, truth[k])
        if d.sensor == "camera.thermal":
            assert truth[k].temperature_c > 30.0, "a thermal victim on a cold object"
            assert d.kind == "victim"
        seen.add(k)
        # The covariance is the stereo geometry's: depth (mission z here) is the worst-known axis.
        cov = np.array(d.covariance_m2).reshape(3, 3)
        assert cov[2, 2] >= max(cov[0, 0], cov[1, 1])
    # Every object under the lanes' swaths is seen: the camera covers y in lane +-10 m at 18 m up.
    assert seen == set(range(len(truth))), (seen, [o.centre_m for o in truth])
    victims = {k for k, o in enumerate(truth) if o.temperature_c > 30.0}
    warm = {
        int(np.argmin([np.linalg.norm(c - np.array(d.position_m)) for c in centres]))
        for d in got
        if d.sensor == "camera.thermal"
    }
    assert warm == victims


def test_short_baselines_stale_frames_and_missing_poses_are_counted_not_paired() -> None:
    got: list[Detection3D] = []
    pose: list[Pose | None] = [None]
    src = open_source(SCENE)
    cfg = config_from_dict(_mono(min_baseline_m=2.0))
    with VisionWorker(cfg, got.append, pose_provider=lambda: pose[0], source=src) as w:
        collect(w, 2)
        assert w.counts["no_pose"] == 2
        pose[0] = Pose(x_m=10.0, y_m=15.0, z_m=18.0, yaw_rad=0.0)
        collect(w, 3)  # hovering: the camera does not move, no baseline
        assert w.counts["baseline_short"] == 2 and w.counts["pairs"] == 0
        pose[0] = Pose(x_m=12.5, y_m=15.0, z_m=18.0, yaw_rad=0.0)
        collect(w, 1)
        assert w.counts["pairs"] == 1
    assert got and all(d.frame == "mission" for d in got)


class _Frames(_MonoSource):
    def __init__(self, frames: list[MonoFrame]) -> None:
        self.frames = list(frames)

    def read(self) -> MonoFrame | None:
        return self.frames.pop(0) if self.frames else None


def test_bad_mono_frames_are_counted_and_skipped() -> None:
    pose = Pose(x_m=0.0, y_m=0.0, z_m=10.0, yaw_rad=0.0)
    good = np.full((480, 640, 3), 235, np.uint8)
    nan = np.full((480, 640), np.nan, np.float32)
    frames = [
        MonoFrame(None, 1, pose=pose),  # type: ignore[arg-type]
        MonoFrame(np.zeros((0, 0), np.uint8), 2, pose=pose),
        MonoFrame(nan, 3, pose=pose),
        MonoFrame(good, 4, pose=pose),
        MonoFrame(good[:, :, :2], 5, pose=pose),  # two channels
    ]
    got: list[Detection3D] = []
    cfg = config_from_dict(_mono(source="synthetic-ground://scene?fps=0"))
    src = _Frames(frames)
    src.camera = GroundSceneSource(open_source_url("synthetic-ground://s?fps=0")).camera
    with VisionWorker(cfg, got.append, source=src) as w:
        assert collect(w, 10) == []
        assert w.counts["frames"] == 5 and w.counts["frames_bad"] == 4


def test_camera_intrinsics_come_from_the_source_or_a_calibration_file() -> None:
    with pytest.raises(ConfigError, match="needs a calibration file"):
        VisionWorker(config_from_dict(_mono()), lambda d: None, source=_Frames([]))


@pytest.mark.parametrize(
    ("doc", "match"),
    [
        (_mono(source="synthetic://scene?frames=1"), "moving_mono needs a one-camera source"),
        ({**_mono(), "mode": "stereo"}, "has one camera: set mode = 'moving_mono'"),
    ],
)
def test_mode_and_source_must_agree(doc: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        VisionWorker(config_from_dict(doc), lambda d: None)


@pytest.mark.parametrize(
    ("doc", "match"),
    [
        (_mono(mode="sideways"), "mode must be"),
        (_mono(min_baseline_m=0), "min_baseline_m must be"),
        (_mono(max_pair_gap_s="soon"), "max_pair_gap_s must be"),
        (_mono(frame="camera"), "moving_mono needs frame = 'mission'"),
    ],
)
def test_bad_moving_mono_configs(doc: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        config_from_dict(doc)


def test_bad_ground_scene_urls() -> None:
    for url in ("synthetic-ground://s?area=1,2,3", "synthetic-ground://s?fps=x", "synthetic-ground://s?area=5,5,1,1"):
        with pytest.raises(ConfigError):
            open_source(url)


def _telemetry(stamp_ms: int, x: float, yaw: float) -> Telemetry:
    t = samples()["Telemetry"]
    assert isinstance(t, Telemetry)
    return t.model_copy(update={"stamp_ms": stamp_ms, "pose": Pose(x_m=x, y_m=1.0, z_m=20.0, yaw_rad=yaw)})


def test_pose_at_a_frame_time_interpolates_between_telemetry_samples() -> None:
    tracker = PoseTracker()
    assert tracker.at(1000) is None
    tracker.on_telemetry(_telemetry(1000, 0.0, math.pi - 0.1), "k")
    tracker.on_telemetry(_telemetry(1100, 1.0, -math.pi + 0.1), "k")  # across the +-pi seam
    tracker.on_telemetry(_telemetry(1050, 9.0, 0.0), "k")  # late and out of order: ignored
    mid = tracker.at(1025)
    assert mid is not None and mid.x_m == pytest.approx(0.25)
    assert abs(math.atan2(math.sin(mid.yaw_rad), math.cos(mid.yaw_rad))) == pytest.approx(math.pi - 0.05)
    exact = tracker.at(1100)
    assert exact is not None and exact.x_m == 1.0
    assert tracker.at(999) is None  # before the history
    held = tracker.at(1100 + PoseTracker.HOLD_MS)
    assert held is not None and held.x_m == 1.0
    assert tracker.at(1101 + PoseTracker.HOLD_MS) is None


@pytest.mark.parametrize("name", ["vision-drone.toml", "vision-mesh.toml", "vision-synthetic.toml"])
def test_shipped_vision_configs_are_valid(name: str) -> None:
    from pathlib import Path

    from sarmesh.vision.mesh_link import load_vision_file

    doc = load_vision_file(Path(__file__).resolve().parents[2] / "deploy" / name)
    cfg = config_from_dict(dict(doc.vision))
    with VisionWorker(cfg, lambda d: None) as w:
        assert (w.mono is not None) == (cfg.mode == "moving_mono")


def test_scene_centroid_is_the_outline_area_centroid() -> None:
    from sarmesh.vision.scene import SceneObject

    flat = (math.pi, 0.0)
    for kind in ("square", "hexagon", "disc", "cross"):  # point-symmetric: the centroid is the origin
        o = SceneObject(kind, (3.0, -2.0, 0.0), 0.8, spin_rad=0.4, tilt_rad=flat)
        assert np.allclose(o.centroid_m(), o.centre_m, atol=1e-9)
    ell = SceneObject("ell", (3.0, -2.0, 0.0), 0.8, spin_rad=0.4, tilt_rad=flat)
    c = ell.centroid_m()
    assert abs(c[2]) < 1e-9 and np.linalg.norm(c[:2] - np.array([3.0, -2.0])) > 0.05
    # The mean of a dense fill of the outline agrees (rasterised on a 1 mm grid in the ground plane).
    import cv2

    v = ell.vertices_m()[:, :2]
    lo = v.min(0)
    mask = np.zeros((3000, 3000), np.uint8)
    cv2.fillPoly(mask, [np.round((v - lo) * 1000).astype(np.int32)], 1)
    ys, xs = np.nonzero(mask)
    assert np.allclose(np.array([xs.mean(), ys.mean()]) / 1000 + lo, c[:2], atol=0.003)


class _LateCamera(_MonoSource):
    """A downward camera on a drone flying east at 8 m/s, 10 frames a second, whose frames carry no pose and
    are stamped ``late_ms`` after their exposure (as a USB camera's host timestamp is)."""

    SPEED = 8.0

    def __init__(self, late_ms: int) -> None:
        ground = GroundSceneSource(open_source_url("synthetic-ground://s?objects=8&seed=4&area=0,0,40,30&fps=0"))
        self.camera, self.objects, self.late_ms = ground.camera, ground.objects, late_ms
        self.mount = CameraMount(**DOWN)
        self.k = 0

    @classmethod
    def pose(cls, t_ms: float) -> Pose:
        return Pose(x_m=-4.0 + cls.SPEED * t_ms / 1000.0, y_m=15.0, z_m=18.0, yaw_rad=0.0)

    def read(self) -> MonoFrame | None:
        if self.k >= 60:
            return None
        exposed_ms = 1_000_000 + 100 * self.k
        self.k += 1
        R, t = camera_pose(self.pose(exposed_ms - 1_000_000), self.mount)
        assert self.camera is not None
        c = self.camera
        image = render(PinholeCamera(c.K, R, t, c.width, c.height), self.objects).image
        return MonoFrame(image, exposed_ms + self.late_ms)


@pytest.mark.parametrize(("compensate", "limit_m"), [(True, 0.15), (False, None)])
def test_camera_latency_is_taken_off_the_stamp_before_the_pose_lookup(compensate: bool, limit_m: float | None) -> None:
    late = 120
    tracker = PoseTracker(history=512)
    for k in range(140):  # 20 Hz telemetry along the same flight, stamped on the robot's clock
        ms = 1_000_000 + 50 * k
        t = samples()["Telemetry"]
        assert isinstance(t, Telemetry)
        tracker.on_telemetry(t.model_copy(update={"stamp_ms": ms, "pose": _LateCamera.pose(ms - 1_000_000)}), "k")
    src = _LateCamera(late)
    got: list[Detection3D] = []
    cfg = config_from_dict(_mono(camera_latency_ms=late if compensate else 0, detectors=["shape"]))
    with VisionWorker(cfg, got.append, pose_at=tracker.at, source=src) as w:
        collect(w, 100)
    centres = [o.centroid_m() for o in src.objects]
    errors = [min(float(np.hypot(*(np.array(d.position_m) - c)[:2])) for c in centres) for d in got]
    assert errors, "no detections"
    if limit_m is not None:
        assert max(errors) < limit_m
    else:
        # Uncompensated, every pose is the one 120 ms later: about 8 m/s x 0.12 s = 0.96 m along the track.
        assert 0.7 < float(np.median(errors)) < 1.2
