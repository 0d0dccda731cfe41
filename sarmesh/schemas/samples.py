"""One sample of every message, exported beside its JSON Schema for third-party implementers."""

from __future__ import annotations

from sarmesh.schemas.base import Message
from sarmesh.schemas.detections import Detection3D, DetectionAck
from sarmesh.schemas.geometry import GridSpec, Polygon, Pose, Twist
from sarmesh.schemas.ncc import CoverageAssignment, MapLayerDelta, MapLayerSnapshot
from sarmesh.schemas.robot import (
    CameraCapability,
    EStopCapability,
    FlightCapability,
    GotoCapability,
    Health,
    Mode,
    Platform,
    RobotDescriptor,
    SurveyCapability,
    Telemetry,
    VelocityCapability,
)
from sarmesh.schemas.safety import EStop, Teleop
from sarmesh.schemas.tasks import (
    GotoParams,
    SurveyParams,
    TakeoffParams,
    TaskAck,
    TaskCancel,
    TaskRequest,
    TaskState,
    TaskStatus,
)

_STAMP = 1_765_000_000_000
_GRID = GridSpec(origin_x_m=-10.0, origin_y_m=-10.0, cell_size_m=1.0, width=4, height=3)


def samples() -> dict[str, Message]:
    """Name → sample message. Names are the exported file stems."""
    return {
        "RobotDescriptor": RobotDescriptor(
            robot_id="segway-1",
            boot_id="b7f3a1",
            platform=Platform.GROUND,
            model="segway-rmp400",
            capabilities=(
                GotoCapability(max_speed_mps=1.5, min_tolerance_m=0.05, max_range_m=500.0),
                VelocityCapability(max_linear_mps=1.5, max_angular_radps=1.0),
                SurveyCapability(speed_mps=1.0, sweep_width_m=2.0, platform=Platform.GROUND),
                CameraCapability(name="camera.stereo", width_px=640, height_px=480, hfov_deg=60.0, baseline_m=0.23),
                EStopCapability(action="stop"),
            ),
            endurance_s=7200.0,
            stamp_ms=_STAMP,
        ),
        "RobotDescriptorDrone": RobotDescriptor(
            robot_id="drone-1",
            boot_id="c0ffee",
            platform=Platform.AIR,
            model="arducopter",
            capabilities=(
                GotoCapability(max_speed_mps=8.0, min_tolerance_m=0.5, max_range_m=2000.0),
                FlightCapability(max_altitude_m=120.0, max_climb_mps=2.5),
                SurveyCapability(
                    speed_mps=5.0,
                    sweep_width_m=12.0,
                    platform=Platform.AIR,
                    min_altitude_m=5,
                    max_altitude_m=60,
                ),
                CameraCapability(name="camera.mono", width_px=640, height_px=480, hfov_deg=70.0),
                EStopCapability(action="brake_hold"),
            ),
            endurance_s=1200.0,
            stamp_ms=_STAMP,
        ),
        "Telemetry": Telemetry(
            robot_id="segway-1",
            seq=42,
            stamp_ms=_STAMP,
            pose=Pose(x_m=3.5, y_m=-1.25, z_m=0.0, yaw_rad=1.5708),
            twist=Twist(vx_mps=0.0, vy_mps=0.8, yaw_rate_radps=0.0),
            battery_frac=0.82,
            mode=Mode.EXECUTING,
            health=Health.OK,
            current_task_id="survey-7",
        ),
        "TaskRequestGoto": TaskRequest(
            task_id="goto-1",
            robot_id="segway-1",
            issuer="ncc",
            stamp_ms=_STAMP,
            timeout_s=120.0,
            params=GotoParams(x_m=10.0, y_m=5.0, tolerance_m=0.1),
        ),
        "TaskRequestTakeoff": TaskRequest(
            task_id="takeoff-1",
            robot_id="drone-1",
            issuer="ncc",
            stamp_ms=_STAMP,
            timeout_s=60.0,
            params=TakeoffParams(altitude_m=10.0),
        ),
        "TaskRequestSurvey": TaskRequest(
            task_id="survey-7",
            robot_id="segway-1",
            issuer="ncc",
            stamp_ms=_STAMP,
            timeout_s=3600.0,
            params=SurveyParams(
                grid=_GRID,
                cells=((0, 0), (0, 1), (1, 1)),
                sweep_width_m=1.0,
                assignment_version=3,
                plan_id="p1",
            ),
        ),
        "TaskRequestSurveyPolygon": TaskRequest(
            task_id="survey-8",
            robot_id="drone-1",
            issuer="ncc",
            stamp_ms=_STAMP,
            timeout_s=3600.0,
            params=SurveyParams(
                polygon=Polygon(vertices_m=((0.0, 0.0), (40.0, 0.0), (40.0, 30.0), (0.0, 30.0))),
                sweep_width_m=12.0,
                altitude_m=20.0,
            ),
        ),
        "TaskCancel": TaskCancel(task_id="survey-7", issuer="ncc", reason="operator"),
        "TaskAck": TaskAck(task_id="goto-1", robot_id="segway-1", accepted=True, state=TaskState.ACCEPTED),
        "TaskAckRejected": TaskAck(
            task_id="goto-2",
            robot_id="segway-1",
            accepted=False,
            state=TaskState.REJECTED,
            reason="goal 900.0 m away exceeds max_range_m 500.0",
        ),
        "TaskStatus": TaskStatus(
            task_id="survey-7",
            robot_id="segway-1",
            seq=3,
            stamp_ms=_STAMP,
            state=TaskState.RUNNING,
            progress_frac=0.4,
            covered_cells=((0, 0), (0, 1)),
        ),
        "Detection3D": Detection3D(
            detection_id="segway-1-17",
            robot_id="segway-1",
            seq=17,
            stamp_ms=_STAMP,
            kind="victim",
            label="thermal",
            confidence=0.87,
            frame="mission",
            position_m=(12.4, 7.9, 0.3),
            covariance_m2=(0.04, 0.0, 0.0, 0.0, 0.04, 0.0, 0.0, 0.0, 0.09),
            sensor="camera.stereo",
        ),
        "DetectionAck": DetectionAck(robot_id="segway-1", detection_ids=("segway-1-17",), stamp_ms=_STAMP),
        "CoverageAssignment": CoverageAssignment(
            robot_id="segway-1",
            plan_id="p1",
            version=3,
            stamp_ms=_STAMP,
            grid=_GRID,
            cells=((0, 0), (0, 1), (1, 1)),
            path_hint_m=((-9.5, -9.5), (-8.5, -9.5), (-8.5, -8.5)),
        ),
        "MapLayerSnapshot": MapLayerSnapshot(
            layer="occupancy",
            version=1,
            stamp_ms=_STAMP,
            grid=_GRID,
            dtype="int8",
            data=bytes([0, 0, 100, 0, 0, 0xFF, 0, 0, 0, 0, 100, 0]),
        ),
        "MapLayerDelta": MapLayerDelta(
            layer="coverage", version=2, base_version=1, stamp_ms=_STAMP, cells=((0, 1, 1.0), (1, 1, 1.0))
        ),
        "EStop": EStop(issuer="operator-ana", seq=1, stamp_ms=_STAMP, engage=True, reason="person in path"),
        "Teleop": Teleop(
            robot_id="segway-1",
            issuer="operator-ana",
            seq=9,
            stamp_ms=_STAMP,
            linear_mps=0.5,
            angular_radps=0.1,
        ),
    }
