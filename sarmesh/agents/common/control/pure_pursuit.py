"""Regulated pure pursuit for a differential / skid-steer base (or a drone's horizontal motion).

Steers toward the point one look-ahead distance along the path (curvature ``2·y / L²`` in the body
frame). Speed is regulated: capped by the limits, slowed for curvature so the turn-rate limit holds,
slowed near the goal so the base can stop within its deceleration, and rate-limited by the
acceleration limit. A heading error beyond ``rotate_in_place_rad`` turns in place first, which a
skid-steer base can do; waypoints where the path turns sharper than ``corner_angle_rad`` (and any the
caller lists in ``stops``) are reached and turned on rather than cut. Done when within
``goal_tolerance_m`` of the last waypoint.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from sarmesh.agents.common.control.pose import Point, Pose2D
from sarmesh.errors import PlanningError


@dataclass(frozen=True)
class PursuitLimits:
    """Speeds in m/s, rates in rad/s, accelerations per second, distances in m."""

    max_speed_mps: float = 0.8
    min_speed_mps: float = 0.05
    max_angular_radps: float = 1.0
    min_angular_radps: float = 0.25
    max_accel_mps2: float = 0.8
    lookahead_m: float = 0.6
    min_lookahead_m: float = 0.25
    goal_tolerance_m: float = 0.05
    rotate_in_place_rad: float = 1.0
    aligned_rad: float = 0.08
    heading_gain: float = 2.0
    # Waypoints turning sharper than this are driven to (within corner_tolerance_m) and turned on,
    # not cut: a coverage path's lane ends must be reached or the swath misses the corners.
    corner_angle_rad: float = 0.75
    corner_tolerance_m: float = 0.08

    def __post_init__(self) -> None:
        if not (
            0.0 < self.min_speed_mps <= self.max_speed_mps
            and self.max_angular_radps > 0.0
            and self.max_accel_mps2 > 0.0
            and 0.0 < self.min_lookahead_m <= self.lookahead_m
            and self.goal_tolerance_m > 0.0
        ):
            raise ValueError(f"inconsistent pursuit limits: {self}")


@dataclass(frozen=True)
class PursuitCommand:
    linear_mps: float
    angular_radps: float
    done: bool
    distance_to_goal_m: float
    progress_m: float


class PurePursuit:
    """Tracks ``path`` (waypoints in m); call :meth:`step` at the control rate."""

    def __init__(self, path: Sequence[Point], limits: PursuitLimits | None = None, stops: Iterable[int] = ()) -> None:
        if not path:
            raise PlanningError("cannot follow an empty path")
        for p in path:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                raise PlanningError(f"path waypoint {p} is not finite")
        self.path: list[Point] = [tuple(p) for p in path]  # type: ignore[misc]
        self.limits = limits or PursuitLimits()
        self._seg = 0  # index of the segment end we are on: path[_seg-1] → path[_seg]
        self._origin: Point | None = None
        self._v = 0.0
        self._rotating = False
        self._turn_on_corner = False
        self._cum = [0.0]
        for a, b in itertools.pairwise(self.path):
            self._cum.append(self._cum[-1] + math.dist(a, b))
        self._sharp = [False] * len(self.path)
        for i in range(1, len(self.path) - 1):
            self._sharp[i] = self._turn_is_sharp(self.path[i - 1], self.path[i], self.path[i + 1])
        # Waypoints the caller needs reached, not cut (a detour's vertices hug an obstacle's margin).
        self.stops = frozenset(i for i in stops if 0 <= i < len(self.path) - 1)
        for i in self.stops:
            self._sharp[i] = True
        self.done = False

    def _turn_is_sharp(self, a: Point, b: Point, c: Point) -> bool:
        turn = math.atan2(c[1] - b[1], c[0] - b[0]) - math.atan2(b[1] - a[1], b[0] - a[0])
        return abs(math.remainder(turn, 2.0 * math.pi)) > self.limits.corner_angle_rad

    @property
    def segment_index(self) -> int:
        """Index of the waypoint currently being approached."""
        return self._seg

    @property
    def length_m(self) -> float:
        return self._cum[-1]

    def _segment(self, i: int) -> tuple[Point, Point]:
        a = self.path[i - 1] if i > 0 else (self._origin or self.path[0])
        return a, self.path[i]

    def _advance(self, p: Point) -> None:
        # Move to later segments while the projection is past the current segment's end.
        while self._seg < len(self.path) - 1:
            a, b = self._segment(self._seg)
            dx, dy = b[0] - a[0], b[1] - a[1]
            l2 = dx * dx + dy * dy
            t = 1.0 if l2 == 0.0 else ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2
            reach = self.limits.corner_tolerance_m if self._sharp[self._seg] else self.limits.min_lookahead_m
            if t < 1.0 and math.dist(p, b) > reach:
                return
            # Turn on a corner until aligned with the next leg, or the leg starts off-line.
            self._turn_on_corner = self._sharp[self._seg]
            self._seg += 1

    def _lookahead_point(self, p: Point, lookahead: float) -> Point:
        for i in range(self._seg, len(self.path)):
            a, b = self._segment(i)
            # Farthest intersection of the circle around p with segment a→b.
            dx, dy = b[0] - a[0], b[1] - a[1]
            fx, fy = a[0] - p[0], a[1] - p[1]
            qa = dx * dx + dy * dy
            if qa == 0.0:
                continue
            qb = 2.0 * (fx * dx + fy * dy)
            qc = fx * fx + fy * fy - lookahead * lookahead
            disc = qb * qb - 4.0 * qa * qc
            if disc >= 0.0:
                t = (-qb + math.sqrt(disc)) / (2.0 * qa)
                if 0.0 <= t <= 1.0:
                    return (a[0] + t * dx, a[1] + t * dy)
            if math.dist(p, b) > lookahead or self._sharp[i]:
                return b
        return self.path[-1]

    def _distance_to_stop(self, p: Point) -> float:
        """Path distance (m) to the next waypoint the base must stop on (a sharp corner or the goal)."""
        stop = next((i for i in range(self._seg, len(self.path)) if self._sharp[i]), len(self.path) - 1)
        return self._cum[stop] - self._cum[self._seg] + math.dist(p, self.path[self._seg])

    def step(self, pose: Pose2D, dt_s: float) -> PursuitCommand:
        """Command (m/s, rad/s) for the current pose; ``dt_s`` since the previous step."""
        lim = self.limits
        if self._origin is None:
            self._origin = pose.xy
            # The approach to the first waypoint is a corner too (a coverage path's first lane start).
            far = len(self.path) > 1 and math.dist(self._origin, self.path[0]) > self.limits.corner_tolerance_m
            self._sharp[0] = 0 in self.stops or (far and self._turn_is_sharp(self._origin, self.path[0], self.path[1]))
        p = pose.xy
        goal = self.path[-1]
        self._advance(p)
        d_goal = math.dist(p, goal)
        progress = max(0.0, self._cum[self._seg] - math.dist(p, self.path[self._seg]))
        if self.done or (self._seg >= len(self.path) - 1 and d_goal <= lim.goal_tolerance_m):
            self.done = True
            self._v = 0.0
            return PursuitCommand(0.0, 0.0, True, d_goal, self.length_m)
        # Shorter look-ahead at low speed tracks tightly; longer at speed damps oscillation.
        scaled = lim.lookahead_m * (0.5 + self._v / lim.max_speed_mps)
        lookahead = max(lim.min_lookahead_m, min(lim.lookahead_m, scaled))
        target = self._lookahead_point(p, lookahead)
        lx, ly = pose.to_local(target)
        heading_err = math.atan2(ly, lx)
        # Hysteresis: once turning in place, finish the turn, or the lane starts off-line.
        if self._turn_on_corner:
            self._turn_on_corner = False
            self._rotating = abs(heading_err) > lim.aligned_rad
        else:
            self._rotating = abs(heading_err) > (lim.aligned_rad if self._rotating else lim.rotate_in_place_rad)
        if self._rotating:
            self._v = 0.0
            rate = max(lim.min_angular_radps, min(lim.max_angular_radps, lim.heading_gain * abs(heading_err)))
            w = math.copysign(rate, heading_err)
            return PursuitCommand(0.0, w, False, d_goal, progress)
        dist = math.hypot(lx, ly)
        curvature = 2.0 * ly / (dist * dist) if dist > 1e-6 else 0.0
        v = lim.max_speed_mps
        if abs(curvature) > 1e-9:
            v = min(v, lim.max_angular_radps / abs(curvature))
        # Stop within the deceleration limit, and creep the last centimetres.
        remaining = self._distance_to_stop(p)
        v = min(v, math.sqrt(2.0 * lim.max_accel_mps2 * max(0.0, remaining - 0.5 * lim.goal_tolerance_m)))
        v = max(v, lim.min_speed_mps)
        dv = lim.max_accel_mps2 * max(dt_s, 0.0)
        v = min(v, self._v + dv)
        self._v = v
        w = max(-lim.max_angular_radps, min(lim.max_angular_radps, v * curvature))
        return PursuitCommand(v, w, False, d_goal, progress)
