from __future__ import annotations

import argparse
import json
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from sarmesh.errors import ConfigError, LinkError, UnknownBackendError
from sarmesh.schemas.codec import decode, encode
from sarmesh.schemas.detections import Detection3D
from sarmesh.schemas.geometry import Pose
from sarmesh.vision import cli
from sarmesh.vision.calibration import StereoCalibration, save_calibration
from sarmesh.vision.scene import random_scene, render
from sarmesh.vision.sources import StereoFrame, SyntheticSource, open_source
from sarmesh.vision.worker import VisionWorker, collect, config_from_dict


def _config(**kw: object) -> dict[str, object]:
    base: dict[str, object] = {"robot_id": "seg1", "source": "synthetic://scene?objects=5&seed=3&victims=2&frames=3"}
    base.update(kw)
    return base


def test_synthetic_worker_publishes_valid_detections_in_the_mission_frame() -> None:
    got: list[Detection3D] = []
    pose = Pose(x_m=100.0, y_m=50.0, z_m=0.0, yaw_rad=np.pi / 2)
    cfg = config_from_dict(_config(mount={"z_m": 0.5}))
    with VisionWorker(cfg, got.append, pose_provider=lambda: pose) as w:
        out = collect(w, 10)
        assert w.counts["frames"] == 3
    assert out == got
    kinds = {(d.label, d.sensor) for d in got}
    assert ("object", "camera.stereo") in kinds and ("thermal", "camera.thermal") in kinds
    assert sum(d.label == "thermal" for d in got) == 2 * 3
    for d in got:
        assert decode(Detection3D, encode(d)) == d
        assert d.frame == "mission"
        # Facing north from (100, 50): everything seen is north of the robot, within 6 m.
        assert 50.0 < d.position_m[1] < 56.0 and abs(d.position_m[0] - 100.0) < 3.0
    assert len({d.detection_id for d in got}) == len(got)


def test_people_in_the_synthetic_scene_become_victims_where_they_stand() -> None:
    got: list[Detection3D] = []
    pose = Pose(x_m=0.0, y_m=0.0, z_m=0.0, yaw_rad=0.0)  # facing +x (east)
    source = "synthetic://scene?objects=3&seed=3&victims=0&people=2&frames=1"
    cfg = config_from_dict(_config(source=source, detectors=["people"], mount={"z_m": 1.5}))
    with VisionWorker(cfg, got.append, pose_provider=lambda: pose) as w:
        collect(w, 5)
        truth = w.source.objects if isinstance(w.source, SyntheticSource) else []
    people = sorted((d for d in got if d.label == "person"), key=lambda d: d.position_m[1])
    standing = [o for o in truth if o.kind == "person"]
    assert len(people) == len(standing) == 2
    for d, o in zip(people, sorted(standing, key=lambda o: -o.centre_m[0]), strict=True):
        # Camera z (forward) is mission x; camera x (right) is mission -y.
        assert d.kind == "victim" and d.position_m[0] == pytest.approx(o.centre_m[2], rel=0.03)
        assert d.position_m[1] == pytest.approx(-o.centre_m[0], abs=0.1)


def test_without_a_pose_detections_stay_in_the_camera_frame() -> None:
    got: list[Detection3D] = []
    src = open_source("synthetic://scene?objects=3&seed=1&frames=1")
    assert isinstance(src, SyntheticSource)
    src.pose = None  # type: ignore[assignment]  # a source that has lost its pose
    w = VisionWorker(config_from_dict(_config()), got.append, source=src)
    collect(w, 1)
    w.close()
    w.close()
    assert got and all(d.frame == "camera" for d in got)
    assert w.counts["no_pose"] == len(got)


class _BadFrames:
    calibration: StereoCalibration | None = None

    def __init__(self, calib: StereoCalibration) -> None:
        self.calibration = calib
        good = render(calib.left, random_scene(3, seed=2)).image
        good_r = render(calib.right, random_scene(3, seed=2)).image
        self.frames = [
            StereoFrame(None, None, 1),  # type: ignore[arg-type]
            StereoFrame(np.zeros((0, 0, 3), np.uint8), good_r, 2),
            StereoFrame(good, good_r[:, :320], 3),
            StereoFrame(np.full((480, 640, 3), np.nan, np.float32), np.full((480, 640, 3), np.nan, np.float32), 4),
            StereoFrame(good[:, :, 0], good_r, 5),
            StereoFrame(np.zeros((240, 320, 3), np.uint8), np.zeros((240, 320, 3), np.uint8), 6),
            StereoFrame(good, good_r, 7),
        ]

    def read(self) -> StereoFrame | None:
        return self.frames.pop(0) if self.frames else None

    def close(self) -> None:
        pass


def test_bad_frames_are_counted_and_the_worker_goes_on(rig: StereoCalibration) -> None:
    got: list[Detection3D] = []
    w = VisionWorker(config_from_dict(_config(detectors=["shape"])), got.append, source=_BadFrames(rig))  # type: ignore[arg-type]
    done = threading.Event()

    def body() -> None:
        w.run()
        done.set()

    t = threading.Thread(target=body, name="test-vision")
    t.start()
    assert done.wait(30)
    t.join()
    assert w.counts["frames"] == 7 and w.counts["frames_bad"] == 6
    assert len(got) == 3


def test_a_failing_sink_does_not_stop_the_worker() -> None:
    def sink(d: Detection3D) -> None:
        raise RuntimeError("zenoh down")

    w = VisionWorker(config_from_dict(_config()), sink)
    collect(w, 2)
    w.close()
    assert w.counts["frames"] == 2 and w.counts["sink_error"] > 0


def test_file_source_reads_image_pairs(tmp_path: Path, rig: StereoCalibration) -> None:
    objs = random_scene(4, seed=5)
    for k in range(2):
        cv2.imwrite(str(tmp_path / f"left_{k}.png"), render(rig.left, objs).image)
        cv2.imwrite(str(tmp_path / f"right_{k}.png"), render(rig.right, objs).image)
    (tmp_path / "left_2.png").write_bytes(b"not a png")
    (tmp_path / "right_2.png").write_bytes(b"not a png")
    save_calibration(tmp_path / "rig.json", rig)
    got: list[Detection3D] = []
    cfg = config_from_dict(
        _config(
            source=f"file://{tmp_path}?left=left_*.png&right=right_*.png",
            calibration=str(tmp_path / "rig.json"),
            detectors=["shape"],
            frame="camera",
        )
    )
    with VisionWorker(cfg, got.append) as w:
        w.run()
        assert w.counts["frames"] == 3 and w.counts["frames_bad"] == 1
    assert len(got) == 2 * 4


@pytest.mark.parametrize(
    ("doc", "error"),
    [
        ({"robot_id": "a"}, ConfigError),
        ({"robot_id": "a", "source": "synthetic://", "colour": 1}, ConfigError),
        ({"robot_id": "a", "source": "synthetic://", "detectors": ["xray"]}, ConfigError),
        ({"robot_id": "a", "source": "synthetic://", "detectors": ["marker"]}, ConfigError),
        ({"robot_id": "a", "source": "synthetic://", "mount": {"height": 1}}, ConfigError),
    ],
)
def test_bad_configs(doc: dict[str, object], error: type[Exception]) -> None:
    with pytest.raises(error):
        config_from_dict(doc)


def test_unknown_camera_scheme_and_missing_files() -> None:
    with pytest.raises(UnknownBackendError):
        open_source("rtsp://camera")
    with pytest.raises(ConfigError):
        open_source("file:///nonexistent-dir?left=*.png&right=*.png")
    with pytest.raises(LinkError, match="cannot open camera /dev/sarmesh-no-such-camera"):
        open_source("v4l2:///dev/sarmesh-no-such-camera")  # one camera: a mono source


def test_cli_run_and_calibrate(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    cli.add_commands(parser.add_subparsers(dest="cmd"))
    conf = tmp_path / "v.toml"
    conf.write_text(
        '[vision]\nrobot_id = "seg1"\nsource = "synthetic://scene?objects=3&seed=1"\ndetectors = ["shape"]\n'
    )
    args = parser.parse_args(["vision", "run", "--config", str(conf), "--frames", "1"])
    assert args.func(args) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert len(lines) == 3 and all(x["robot_id"] == "seg1" for x in lines)
    out = tmp_path / "rig.json"
    args = parser.parse_args(["vision", "calibrate", "--f-px", "554", "--out", str(out)])
    assert args.func(args) == 0 and out.exists()
    args = parser.parse_args(
        ["vision", "calibrate", "--left", str(tmp_path / "none*.png"), "--right", "x", "--out", str(out)]
    )
    assert args.func(args) == 2
    conf.write_text("[vision]\nrobot_id = 3\n")
    args = parser.parse_args(["vision", "run", "--config", str(conf)])
    assert args.func(args) == 1
