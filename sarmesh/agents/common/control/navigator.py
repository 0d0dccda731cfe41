"""Follows a path with pure pursuit; stops and re-plans when obstacles block the way ahead."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from enum import StrEnum

from sarmesh.agents.common.control.avoidance import ObstacleMap, first_blocked, replan_around
from sarmesh.agents.common.control.pose import Point, Pose2D
from sarmesh.agents.common.control.pure_pursuit import PurePursuit, PursuitLimits
from sarmesh.errors import PlanningError

log = logging.getLogger(__name__)
_MAX_REPLANS_IN_ROW = 10


class NavState(StrEnum):
    DRIVING = "driving"
    BLOCKED = "blocked"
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
    """Drive ``path`` with ``limits``; check ``check_ahead_m`` of it against ``obstacles`` each step.

    When the path ahead is blocked a moving base is first commanded to stop (``BLOCKED``); the A*
    detour is planned on the next step, so a slow search never runs while the last motion command is
    still being resent. Detour vertices are driven to, not cut: cutting a corner of a detour is
    cutting toward the obstacle it goes around. ``stops`` are waypoint indices to reach exactly.
    """

    def __init__(
        self,
        path: Sequence[Point],
        limits: PursuitLimits | None = None,
        obstacles: ObstacleMap | None = None,
        check_ahead_m: float = 1.5,
        stops: Iterable[int] = (),
    ) -> None:
        self.limits = limits or PursuitLimits()
        self.obstacles = obstacles
        self.check_ahead_m = check_ahead_m
        self._pursuit = PurePursuit(path, self.limits, stops)
        self._total_m = max(self._pursuit.length_m, 1e-9)
        self._done_m = 0.0
        self._moving = False
        self._replans_in_row = 0
        self.replans = 0
        self.dropped_waypoints = 0
        self.failed: str | None = None

    @property
    def path(self) -> list[Point]:
        return self._pursuit.path

    def step(self, pose: Pose2D, dt_s: float) -> NavCommand:
        cmd = self._step(pose, dt_s)
        self._moving = cmd.linear_mps != 0.0 or cmd.angular_radps != 0.0
        return cmd

    def _step(self, pose: Pose2D, dt_s: float) -> NavCommand:
        if self.failed is not None:
            return NavCommand(0.0, 0.0, NavState.FAILED, self._progress(0.0), self.failed)
        if self.obstacles is not None and not self._pursuit.done:
            blocked = first_blocked(
                self.obstacles, pose.xy, self._pursuit.path, self._pursuit.segment_index, self.check_ahead_m
            )
            if blocked is not None:
                if self._moving:
                    return NavCommand(0.0, 0.0, NavState.BLOCKED, self._progress(0.0), "path ahead blocked: stopping")
                self._replans_in_row += 1
                if self._replans_in_row > _MAX_REPLANS_IN_ROW:
                    self.failed = f"every detour was blocked at once ({_MAX_REPLANS_IN_ROW} in a row)"
                    log.warning("navigator: %s", self.failed)
                    return NavCommand(0.0, 0.0, NavState.FAILED, self._progress(0.0), self.failed)
                return self._replan(pose, blocked)
        self._replans_in_row = 0
        cmd = self._pursuit.step(pose, dt_s)
        if cmd.done:
            return NavCommand(0.0, 0.0, NavState.ARRIVED, 1.0)
        return NavCommand(cmd.linear_mps, cmd.angular_radps, NavState.DRIVING, self._progress(cmd.progress_m))

    def _replan(self, pose: Pose2D, blocked: int) -> NavCommand:
        assert self.obstacles is not None
        old = self._pursuit
        try:
            new_path, dropped = replan_around(self.obstacles, pose.xy, old.path, blocked)
        except PlanningError as exc:
            self.failed = f"blocked and no way around: {exc}"
            log.warning("navigator: %s", self.failed)
            return NavCommand(0.0, 0.0, NavState.FAILED, self._progress(0.0), self.failed)
        # new_path = detour vertices, then old.path[rejoin:] (rejoin = the first waypoint kept).
        rejoin = blocked + dropped
        detour = len(new_path) - (len(old.path) - rejoin)
        stops = set(range(detour))
        stops.update(i - rejoin + detour for i in old.stops if i >= rejoin)
        self._done_m += old.step(pose, 0.0).progress_m
        self._pursuit = PurePursuit(new_path, self.limits, stops)
        self.replans += 1
        self.dropped_waypoints += dropped
        return NavCommand(
            0.0, 0.0, NavState.REPLANNED, self._progress(0.0), f"re-planned around obstacle ({dropped} dropped)"
        )

    def _progress(self, current_m: float) -> float:
        return min(1.0, (self._done_m + current_m) / (self._done_m + self._total_m))
