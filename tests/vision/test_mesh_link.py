from __future__ import annotations

import argparse
import threading
from pathlib import Path

import pytest

from sarmesh.errors import ConfigError
from sarmesh.schemas.geometry import Pose, Twist
from sarmesh.schemas.robot import Health, Mode, Telemetry
from sarmesh.vision import cli
from sarmesh.vision.mesh_link import PoseTracker, load_vision_file
from sarmesh.vision.worker import config_from_dict


def _telemetry(x: float, stamp_ms: int) -> Telemetry:
    return Telemetry(
        robot_id="r1", seq=stamp_ms, stamp_ms=stamp_ms, pose=Pose(x_m=x, y_m=0.0, z_m=0.0, yaw_rad=0.0),
        twist=Twist(vx_mps=0.0, vy_mps=0.0, yaw_rate_radps=0.0), battery_frac=1.0, mode=Mode.IDLE, health=Health.OK,
    )  # fmt: skip


def test_pose_tracker_keeps_the_newest_pose_from_any_thread() -> None:
    poses = PoseTracker(max_age_s=60.0)
    assert poses.latest() is None and not poses.wait_first(0.0)
    threads = [
        threading.Thread(target=poses.on_telemetry, args=(_telemetry(float(k), 1000 + k), "key"), name=f"t{k}")
        for k in range(20)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert poses.wait_first(0.0)
    got = poses.latest()
    assert got is not None and got.x_m == 19.0
    poses.on_telemetry(_telemetry(-5.0, 10), "key")  # an old sample arriving late changes nothing
    assert poses.latest() == got and poses.samples == 20


def test_a_stale_pose_is_not_used() -> None:
    poses = PoseTracker(max_age_s=-1.0)  # everything is older than this
    poses.on_telemetry(_telemetry(1.0, 1), "key")
    assert poses.latest() is None


def test_vision_file_layers_and_mesh_keys(tmp_path: Path) -> None:
    conf = tmp_path / "v.toml"
    conf.write_text(
        '[mission]\nid = "m1"\n[zenoh]\nmode = "client"\nconnect = ["tcp/127.0.0.1:7447"]\nmulticast = false\n'
        '[robot]\nid = "r1"\n[vision]\nrobot_id = "r1"\nsource = "synthetic://"\noutbox_db = "x.sqlite"\n'
    )
    f = load_vision_file(conf, ("vision.pose_wait_s=3",))
    assert f.zenoh is not None and f.zenoh.mode == "client" and f.mission is not None and f.mission.id == "m1"
    cfg = config_from_dict(f.vision)
    assert cfg.outbox_db == "x.sqlite" and cfg.pose_wait_s == 3
    with pytest.raises(ConfigError):
        config_from_dict({**f.vision, "pose_wait_s": "soon"})
    conf.write_text('[zenoh]\nmode = "sometimes"\n[vision]\nrobot_id = "r1"\nsource = "synthetic://"\n')
    with pytest.raises(ConfigError):
        load_vision_file(conf)


@pytest.mark.parametrize(
    "text",
    [
        # [zenoh] without [mission]: which mission would it join?
        '[zenoh]\nmode = "client"\n[vision]\nrobot_id = "r1"\nsource = "synthetic://scene?frames=1"\n'
        'outbox_db = "OUTBOX"\n',
        # on the mesh without an outbox file
        '[mission]\nid = "m1"\n[zenoh]\nmode = "client"\n[vision]\nrobot_id = "r1"\n'
        'source = "synthetic://scene?frames=1"\n',
        # an invalid [zenoh] table
        '[mission]\nid = "m1"\n[zenoh]\nmode = "client"\nconnect = ["nowhere"]\n[vision]\nrobot_id = "r1"\n'
        'source = "synthetic://scene?frames=1"\noutbox_db = "OUTBOX"\n',
    ],
)
def test_cli_refuses_incomplete_mesh_configs(tmp_path: Path, text: str) -> None:
    parser = argparse.ArgumentParser()
    cli.add_commands(parser.add_subparsers(dest="cmd"))
    conf = tmp_path / "v.toml"
    conf.write_text(text.replace("OUTBOX", str(tmp_path / "o.sqlite")))
    args = parser.parse_args(["vision", "run", "--config", str(conf)])
    assert args.func(args) == 1
    assert not (tmp_path / "o.sqlite").exists()
