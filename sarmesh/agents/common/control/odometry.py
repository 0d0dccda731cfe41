"""Dead reckoning from cumulative wheel displacements of a differential or skid-steer base."""

from __future__ import annotations

import math

from sarmesh.agents.common.control.pose import Pose2D, wrap_angle


class DifferentialOdometry:
    """Integrates cumulative left/right wheel displacement (m) into a mission-frame pose.

    ``track_width_m`` is the *effective* track: on a skid-steer base the wheels slide sideways in a
    turn, so it is calibrated (spin in place, compare wheel travel to the turned angle) and is larger
    than the geometric track. When the base has its own yaw integrator (the RMP's, from its gyros),
    pass it as ``yaw_rad`` and the heading comes from it, which is far better on skid-steer; wheels
    then only give distance. Midpoint integration per update; exact for constant curvature to
    second order in the step.
    """

    def __init__(self, track_width_m: float, start: Pose2D | None = None) -> None:
        if not track_width_m > 0.0:
            raise ValueError(f"track width must be positive, got {track_width_m!r} m")
        self.track_width_m = track_width_m
        self._pose = start or Pose2D()
        self._heading = self._pose.yaw_rad  # unwrapped
        self._prev: tuple[float, float, float | None] | None = None
        self.distance_m = 0.0
        self.turned_rad = 0.0

    @property
    def pose(self) -> Pose2D:
        return self._pose

    def set_pose(self, pose: Pose2D) -> None:
        """Move the estimate (after an absolute fix) without disturbing the wheel references."""
        self._pose = pose
        self._heading = pose.yaw_rad

    def update(self, left_m: float, right_m: float, yaw_rad: float | None = None) -> Pose2D:
        """Fold in new cumulative displacements (and the base's cumulative CCW yaw, if it has one)."""
        for value in (left_m, right_m, yaw_rad if yaw_rad is not None else 0.0):
            if not math.isfinite(value):
                raise ValueError(f"odometry input is not finite: {left_m!r}, {right_m!r}, {yaw_rad!r}")
        if self._prev is None:
            self._prev = (left_m, right_m, yaw_rad)
            return self._pose
        pl, pr, pyaw = self._prev
        self._prev = (left_m, right_m, yaw_rad)
        dl, dr = left_m - pl, right_m - pr
        ds = 0.5 * (dl + dr)
        has_yaw = yaw_rad is not None and pyaw is not None
        dth = yaw_rad - pyaw if has_yaw else (dr - dl) / self.track_width_m  # type: ignore[operator]
        mid = self._heading + 0.5 * dth
        self._heading += dth
        self.distance_m += abs(ds)
        self.turned_rad += abs(dth)
        self._pose = Pose2D(
            self._pose.x_m + ds * math.cos(mid),
            self._pose.y_m + ds * math.sin(mid),
            wrap_angle(self._heading),
        )
        return self._pose
