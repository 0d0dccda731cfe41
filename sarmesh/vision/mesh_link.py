"""The vision worker on the mesh: the robot's latest pose from its telemetry, detections into its outbox.

A same-robot worker joins as a Zenoh ``client`` of its robot's router. It subscribes to that robot's
telemetry and keeps the latest pose (one lock, no waiting inside the Zenoh callback); every
Detection3D goes into a durable :class:`~sarmesh.middleware.outbox.DetectionOutbox`, which re-sends
until the NCC acknowledges, so detections made while the NCC is unreachable are not lost.
"""

from __future__ import annotations

import bisect
import math
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from sarmesh.lifetime import Closing
from sarmesh.middleware import config as cfgmod
from sarmesh.middleware.outbox import DetectionOutbox
from sarmesh.middleware.session import Session, Subscription, open_session
from sarmesh.middleware.telemetry import subscribe_telemetry
from sarmesh.schemas.detections import Detection3D
from sarmesh.schemas.geometry import Pose
from sarmesh.schemas.robot import Telemetry


class VisionFile(BaseModel):
    """A vision config file: ``[vision]`` and, to publish on the mesh, ``[mission]`` and ``[zenoh]``.

    Other tables (``[robot]``, ``[agent]``) are ignored, so the worker can read its robot's own file.
    """

    model_config = ConfigDict(frozen=True, extra="ignore")

    vision: dict[str, Any] = Field(default_factory=dict)
    mission: cfgmod.MissionSection | None = None
    zenoh: cfgmod.ZenohConfig | None = None


def load_vision_file(path: str | Path, overrides: tuple[str, ...] = ()) -> VisionFile:
    """Read ``path`` with the usual layering (file < ``SARMESH_*`` environment < overrides)."""
    return cfgmod.load(VisionFile, path, overrides=overrides)


def _lerp_angle(a: float, b: float, w: float) -> float:
    return a + w * math.atan2(math.sin(b - a), math.cos(b - a))


def interpolate_pose(a: Pose, b: Pose, w: float) -> Pose:
    """The pose a fraction ``w`` (0..1) of the way from ``a`` to ``b`` (angles the short way round)."""
    return Pose(
        x_m=a.x_m + w * (b.x_m - a.x_m),
        y_m=a.y_m + w * (b.y_m - a.y_m),
        z_m=a.z_m + w * (b.z_m - a.z_m),
        roll_rad=_lerp_angle(a.roll_rad, b.roll_rad, w),
        pitch_rad=_lerp_angle(a.pitch_rad, b.pitch_rad, w),
        yaw_rad=_lerp_angle(a.yaw_rad, b.yaw_rad, w),
    )


class PoseTracker:
    """The latest pose of one robot from its telemetry, thread-safe; stale after ``max_age_s``.

    It also keeps the last ``history`` poses by the robot's stamp, so a frame can be given the pose at
    its capture time (:meth:`at`): on a drone at 10 m/s, the latest 10 Hz pose can be a metre off."""

    #: How far past the newest pose :meth:`at` still answers (ms): about one telemetry period at 10 Hz.
    HOLD_MS = 150

    def __init__(self, max_age_s: float = 2.0, history: int = 256) -> None:
        self.max_age_s = max_age_s
        self._history: deque[tuple[int, Pose]] = deque(maxlen=history)
        self._lock = threading.Lock()
        self._first = threading.Event()
        self._pose: Pose | None = None
        self._at = 0.0
        self._stamp_ms = -1
        self.samples = 0

    def on_telemetry(self, telemetry: Telemetry, key: str) -> None:
        """Zenoh callback: store the pose (samples older than the one held are ignored)."""
        with self._lock:
            if telemetry.stamp_ms < self._stamp_ms:
                return
            self._pose, self._stamp_ms, self._at = telemetry.pose, telemetry.stamp_ms, time.monotonic()
            if not self._history or telemetry.stamp_ms > self._history[-1][0]:
                self._history.append((telemetry.stamp_ms, telemetry.pose))
            self.samples += 1
        self._first.set()

    def at(self, stamp_ms: int) -> Pose | None:
        """The pose at ``stamp_ms`` (robot clock, ms since epoch), interpolated between the telemetry
        samples around it; None outside the history (older, or more than :attr:`HOLD_MS` newer)."""
        with self._lock:
            hist = list(self._history)
        if not hist:
            return None
        stamps = [s for s, _ in hist]
        i = bisect.bisect_left(stamps, stamp_ms)
        if i == len(hist):
            return hist[-1][1] if stamp_ms - stamps[-1] <= self.HOLD_MS else None
        if stamps[i] == stamp_ms:
            return hist[i][1]
        if i == 0:
            return None
        (s0, p0), (s1, p1) = hist[i - 1], hist[i]
        return interpolate_pose(p0, p1, (stamp_ms - s0) / (s1 - s0))

    def latest(self) -> Pose | None:
        """The newest pose, or None when there is none or it is older than ``max_age_s`` (by receipt)."""
        with self._lock:
            if self._pose is None or time.monotonic() - self._at > self.max_age_s:
                return None
            return self._pose

    def wait_first(self, timeout_s: float) -> bool:
        """Block until a first pose arrived; False on timeout."""
        return self._first.wait(timeout_s)


class MeshLink(Closing):
    """One session as a client of the robot's router, its telemetry subscription and its outbox."""

    def __init__(
        self,
        zenoh_cfg: cfgmod.ZenohConfig,
        mission: str,
        robot_id: str,
        outbox_db: str | Path,
        *,
        pose_max_age_s: float = 2.0,
    ) -> None:
        self.poses = PoseTracker(pose_max_age_s)
        self.session: Session = open_session(zenoh_cfg, mission)
        self._closed = False
        try:
            self._telemetry: Subscription = subscribe_telemetry(self.session, self.poses.on_telemetry, robot_id)
            self.outbox = DetectionOutbox(self.session, robot_id, outbox_db)
        except BaseException:
            self.session.close()
            raise

    def sink(self, detection: Detection3D) -> None:
        """Store ``detection`` durably; the outbox sends it (worker thread, never a Zenoh one)."""
        self.outbox.put(detection)

    def close(self) -> None:
        """Close the outbox (pending detections stay on disk), then the session. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self.outbox.close()
            self._telemetry.close()
        finally:
            self.session.close()
