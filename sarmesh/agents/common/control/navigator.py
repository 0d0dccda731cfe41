"""Follows a path with pure pursuit; stops and re-plans when obstacles block the way ahead."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

from sarmesh.agents.common.control.avoidance import ObstacleMap, first_blocked, replan_around
from sarmesh.agents.common.control.pose import Point, Pose2D
from sarmesh.agents.common.control.pure_pursuit import PurePursuit, PursuitLimits
from sarmesh.errors import PlanningError

log = logging.getLogger(__name__)


class NavState(StrEnum):
    DRIVING = "driving"
    REPLANNED = "replanned"
    ARRIVED = "arrived"
    FAILED = "failed"


@dataclass(frozen=True)
class NavCommand:
    """What to send to the base now (m/s, rad/s CCW) and why."""

    linear_mps: float
    angular_radps: float
    state: NavState
    progress_frac: float
    message: str = ""


class Navigator:
    """Drive ``path`` with ``limits``; check ``check_ahead_m`` of it against ``obstacles`` each step."""

    def __init__(
        self,
        path: Sequence[Point],
        limits: PursuitLimits | None = None,
        obstacles: ObstacleMap | None = None,
        check_ahead_m: float = 1.5,
    ) -> None:
        self.limits = limits or PursuitLimits()
        self.obstacles = obstacles
        self.check_ahead_m = check_ahead_m
        self._pursuit = PurePursuit(path, self.limits)
        self._total_m = max(self._pursuit.length_m, 1e-9)
        self._done_m = 0.0
        self._checked_version = -1
        self.replans = 0
        self.dropped_waypoints = 0
        self.failed: str | None = None

    @property
    def path(self) -> list[Point]:
        return self._pursuit.path

    def step(self, pose: Pose2D, dt_s: float) -> NavCommand:
        if self.failed is not None:
            return NavCommand(0.0, 0.0, NavState.FAILED, self._progress(0.0), self.failed)
        if self.obstacles is not None and not self._pursuit.done:
            blocked = first_blocked(
                self.obstacles, pose.xy, self._pursuit.path, self._pursuit.segment_index, self.check_ahead_m
            )
            if blocked is not None:
                # Stop this step; drive the detour from the next one.
                try:
                    new_path, dropped = replan_around(self.obstacles, pose.xy, self._pursuit.path, blocked)
                except PlanningError as exc:
                    self.failed = f"blocked and no way around: {exc}"
                    log.warning("navigator: %s", self.failed)
                    return NavCommand(0.0, 0.0, NavState.FAILED, self._progress(0.0), self.failed)
                self._done_m += self._pursuit.step(pose, 0.0).progress_m
                self._pursuit = PurePursuit(new_path, self.limits)
                self.replans += 1
                self.dropped_waypoints += dropped
                return NavCommand(
                    0.0, 0.0, NavState.REPLANNED, self._progress(0.0), f"re-planned around obstacle ({dropped} dropped)"
                )
        cmd = self._pursuit.step(pose, dt_s)
        if cmd.done:
            return NavCommand(0.0, 0.0, NavState.ARRIVED, 1.0)
        return NavCommand(cmd.linear_mps, cmd.angular_radps, NavState.DRIVING, self._progress(cmd.progress_m))

    def _progress(self, current_m: float) -> float:
        return min(1.0, (self._done_m + current_m) / (self._done_m + self._total_m))
