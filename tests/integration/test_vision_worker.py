"""Multi-process: the vision worker on the mesh, beside a kinematic agent, with an NCC-like observer here.

The worker (a Zenoh client of the agent's router) takes the robot's pose from the agent's telemetry,
puts detections of a synthetic scene in its durable outbox, and keeps re-sending them while nobody
listens; the observer joins late, checks they are where the scene put them in the mission frame, acks
them, and the worker's outbox drains. Loopback only, multicast off, free ports.
"""

from __future__ import annotations

import json
import math
import sqlite3
import threading
from collections.abc import Callable

import numpy as np
import pytest

from sarmesh.middleware import keys
from sarmesh.middleware.backends import parse_url
from sarmesh.middleware.outbox import ack
from sarmesh.middleware.session import Session
from sarmesh.procs import ProcessGroup, agent_toml, endpoint, free_port
from sarmesh.schemas.detections import Detection3D
from sarmesh.schemas.geometry import Pose
from sarmesh.vision.mission_frame import CameraMount, camera_to_mission
from sarmesh.vision.sources import SyntheticSource

pytestmark = pytest.mark.integration

ROBOT = "rover-7"
POSE = Pose(x_m=3.0, y_m=-2.0, z_m=0.0, yaw_rad=0.6)
SCENE = "synthetic://scene?objects=4&seed=5&victims=1"
FRAMES = 3
MOUNT = CameraMount(x_m=0.3, z_m=0.6)


def _worker_toml(mission: str, router_port: int, outbox: str) -> str:
    return (
        f'[mission]\nid = "{mission}"\n\n'
        f'[zenoh]\nmode = "client"\nconnect = ["{endpoint(router_port)}"]\nmulticast = false\nlease_ms = 2000\n\n'
        f'[vision]\nrobot_id = "{ROBOT}"\nsource = "{SCENE}"\ndetectors = ["shape", "thermal"]\n'
        f'frame = "mission"\noutbox_db = "{outbox}"\npose_wait_s = 20\ndrain_timeout_s = 60\n\n'
        f"[vision.mount]\nx_m = {MOUNT.x_m}\nz_m = {MOUNT.z_m}\n"
    )


def test_worker_publishes_mission_frame_detections_through_its_outbox(
    procs: ProcessGroup, mission: str, session_factory: Callable[..., Session]
) -> None:
    port = free_port()
    url = f"kinematic://?x={POSE.x_m}&y={POSE.y_m}&yaw={POSE.yaw_rad}&speed=1"
    agent_cfg = procs.write("agent.toml", agent_toml(mission, ROBOT, endpoint(port), [], backend=url, lease_ms=2000))
    procs.start("agent", ["agent", "--config", str(agent_cfg)]).wait_for("up on", 30.0)

    outbox = procs.dir / "outbox.sqlite"
    worker_cfg = procs.write("vision.toml", _worker_toml(mission, port, str(outbox)))
    worker = procs.start("vision", ["vision", "run", "--config", str(worker_cfg), "--frames", str(FRAMES)])
    # Every frame is processed and stored before anyone listens: the NCC is absent.
    counts = json.loads(worker.wait_for('"frames"', 60.0))
    assert counts["frames"] == FRAMES and counts.get("frames_bad", 0) == 0
    assert counts.get("no_pose", 0) == 0 and counts.get("sink_error", 0) == 0
    n = counts["detections"]
    assert n >= FRAMES * 4

    got: dict[str, Detection3D] = {}
    cond = threading.Condition()

    def on_detection(d: Detection3D, key: str) -> None:
        with cond:
            got[d.detection_id] = d
            cond.notify_all()

    observer = session_factory(connect=(port,))
    observer.subscribe(keys.detections_all(mission), Detection3D, on_detection)
    with cond:
        # The outbox re-sends with capped backoff (10 s cap), so late listeners still get everything.
        assert cond.wait_for(lambda: len(got) >= n, 40.0), f"got {len(got)} of {n}\n{worker.output()}"

    truth = SyntheticSource(parse_url(SCENE)).objects
    centres_cam = np.array([o.centre_m for o in truth])
    # Rendered frames drift by 2 mm per frame along the camera x axis; take the middle frame's truth.
    centres_cam[:, 0] += 0.002 * (FRAMES - 1) / 2
    expected, _ = camera_to_mission(POSE, MOUNT, centres_cam)
    seen_obstacles: set[int] = set()
    seen_victims: set[int] = set()
    for d in got.values():
        assert d.robot_id == ROBOT and d.frame == "mission"
        p = np.array(d.position_m)
        k = int(np.argmin(np.linalg.norm(expected - p, axis=1)))
        err = float(np.linalg.norm(expected[k] - p))
        sigma = math.sqrt(max(d.covariance_m2[0], d.covariance_m2[4], d.covariance_m2[8]))
        # A few cm at 0.8-3 m, and inside the stereo covariance (its largest axis: depth).
        assert err <= min(0.025, 3 * sigma), f"{d.label} at {p}, truth {expected[k]} ({err:.3f} m, sigma {sigma:.3f})"
        (seen_victims if d.kind == "victim" else seen_obstacles).add(k)
        if d.kind == "victim":
            assert truth[k].temperature_c > 30.0
    assert seen_obstacles == set(range(len(truth)))
    assert seen_victims == {k for k, o in enumerate(truth) if o.temperature_c > 30.0}

    ack(observer, ROBOT, sorted(got))
    worker.wait_for("outbox drained", 60.0)
    assert worker.proc.wait(30.0) == 0
    with sqlite3.connect(outbox) as db:
        assert db.execute("SELECT COUNT(*) FROM outbox").fetchone()[0] == 0
