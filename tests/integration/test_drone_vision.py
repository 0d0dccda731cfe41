"""Multi-process: moving-mono stereo from the drone's camera, end to end.

The drone agent flies a survey over the simulated autopilot; a vision worker beside it (a Zenoh client of
the drone's router, as on the companion computer) takes the drone's poses from its telemetry, renders what
its downward camera sees of a ground scene, pairs frames a baseline apart and publishes victims and
obstacles in the mission frame through its outbox. The observer here plays the NCC.

What this cannot show: the synthetic camera renders from the same telemetry pose the worker triangulates
with, so a pose lag on real hardware (camera clock vs autopilot) is not exercised here; PoseTracker.at
(frame-time interpolation) is unit-tested instead.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

import numpy as np
import pytest

from sarmesh.middleware import keys
from sarmesh.middleware.backends import parse_url
from sarmesh.middleware.outbox import ack
from sarmesh.middleware.session import Session
from sarmesh.procs import ProcessGroup, endpoint
from sarmesh.schemas import TaskState
from sarmesh.schemas.detections import Detection3D
from sarmesh.schemas.geometry import Polygon
from sarmesh.schemas.tasks import SurveyParams
from sarmesh.vision.sources import GroundSceneSource
from tests.integration.test_drone_contract import HOME_XY, ROBOT, open_rig, ready, sim_url

pytestmark = pytest.mark.integration

X0, Y0 = HOME_XY[0] + 5.0, HOME_XY[1] + 5.0
AREA = (X0, Y0, X0 + 36.0, Y0 + 24.0)
SCENE = "synthetic-ground://scene?objects=6&victims=2&seed=4&fps=4&area=" + ",".join(f"{v:.3f}" for v in AREA)
ALT_M = 15.0


def _worker_toml(mission: str, router_port: int, outbox: str) -> str:
    return (
        f'[mission]\nid = "{mission}"\n\n'
        f'[zenoh]\nmode = "client"\nconnect = ["{endpoint(router_port)}"]\nmulticast = false\nlease_ms = 2000\n\n'
        f'[vision]\nrobot_id = "{ROBOT}"\nsource = "{SCENE}"\nmode = "moving_mono"\n'
        f'detectors = ["shape", "thermal"]\nframe = "mission"\noutbox_db = "{outbox}"\n'
        f"pose_wait_s = 20\ndrain_timeout_s = 20\nmin_baseline_m = 1.5\nmin_area_px = 30\n\n"
        f"[vision.mount]\npitch_rad = {math.pi / 2!r}\n"
    )


def test_drone_survey_finds_the_ground_victims_by_moving_mono_stereo(
    procs: ProcessGroup, mission: str, session_factory: Callable[..., Session]
) -> None:
    with open_rig(procs, mission, sim_url()) as rig:
        rig.wait_telemetry(ready)
        outbox = procs.dir / "drone-outbox.sqlite"
        cfg = procs.write("vision.toml", _worker_toml(mission, rig.port, str(outbox)))
        worker = procs.start("vision", ["vision", "run", "--config", str(cfg)])
        worker.wait_for("outbox", 30.0)

        got: dict[str, Detection3D] = {}
        cond = threading.Condition()

        def on_detection(d: Detection3D, key: str) -> None:
            with cond:
                got[d.detection_id] = d
                cond.notify_all()

        observer = session_factory(connect=(rig.port,))
        observer.subscribe(keys.detections_all(mission), Detection3D, on_detection)

        x0, y0, x1, y1 = AREA
        square = ((x0, y0), (x1, y0), (x1, y1), (x0, y1))
        params = SurveyParams(polygon=Polygon(vertices_m=square), sweep_width_m=50.0, altitude_m=ALT_M, speed_mps=6.0)
        with rig.client.submit(ROBOT, params, timeout_s=120) as h:
            final = h.wait(125)
        assert final.state == TaskState.SUCCEEDED, final
        worker.stop()

    truth = GroundSceneSource(parse_url(SCENE)).objects
    centres = [o.centroid_m() for o in truth]
    with cond:
        dets = list(got.values())
    assert dets, worker.output()
    seen: dict[int, list[float]] = {}
    for d in dets:
        assert d.robot_id == ROBOT and d.frame == "mission"
        p = np.array(d.position_m)
        k = int(np.argmin([np.linalg.norm(c - p) for c in centres]))
        err = p - centres[k]
        seen.setdefault(k, []).append(float(np.hypot(err[0], err[1])))
        if d.kind == "victim":
            assert truth[k].temperature_c > 30.0, d
    victims = {k for k, o in enumerate(truth) if o.temperature_c > 30.0}
    found_victims = {
        int(np.argmin([np.linalg.norm(c - np.array(d.position_m)) for c in centres]))
        for d in dets
        if d.kind == "victim"
    }
    assert found_victims == victims, (found_victims, victims)
    assert set(seen) == set(range(len(truth))), seen
    # Metres off would mean poses and frames disagree; the median error is what the NCC's clustering sees.
    for k, errs in seen.items():
        assert float(np.median(errs)) < 0.5, (k, sorted(errs))
    ack(observer, ROBOT, sorted(got))
