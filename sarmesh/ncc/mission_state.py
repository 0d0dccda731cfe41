"""The NCC's mission state: fleet, coverage progress, plan, versioned assignments, registry, store.

This is the seam the Zenoh-facing NCC service drives; it holds no network code. Feed it fleet events
(:meth:`MissionState.join`, :meth:`MissionState.lost`), poses and covered cells, and detections; publish
the :class:`Assignment` values it returns. Everything that must survive a restart goes through the
:class:`~sarmesh.ncc.store.MissionStore` before a method returns, and a new ``MissionState`` over the same
store resumes: coverage, tracks, registry and assignment versions (so a robot never sees a version go
backwards, and rejects anything not newer than what it holds — see :func:`is_newer`).
"""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from sarmesh.errors import CommandRejectedError, PlanningError
from sarmesh.ncc.coverage_planner import CoveragePlan, PlannerRobot, plan_coverage
from sarmesh.ncc.grid_geometry import Cell
from sarmesh.ncc.mission import MissionDefinition
from sarmesh.ncc.store import MissionStore
from sarmesh.ncc.victim_registry import DetectionRecord, VictimRegistry


@dataclass(frozen=True)
class Assignment:
    """One robot's area (grid cells) and path hint; ``version`` grows by one per robot per re-plan."""

    robot_id: str
    plan_id: str
    version: int
    stamp_ms: int
    cells: tuple[Cell, ...]
    path: tuple[Cell, ...]


def is_newer(current_version: int | None, incoming_version: int) -> bool:
    """What a robot checks before following an assignment: only a strictly newer version replaces its own."""
    return current_version is None or incoming_version > current_version


def _now_ms() -> int:
    return int(time.time() * 1000)


class MissionState:
    """Mission model + planner + store. Single-threaded: call it from one NCC thread."""

    def __init__(
        self, mission: MissionDefinition, store: MissionStore, gate_m: float = 3.0, replan_budget_s: float | None = None
    ) -> None:
        self.mission = mission
        self.replan_budget_s = replan_budget_s
        self.store = store
        self.registry: VictimRegistry = store.rebuild_registry(gate_m)
        self.covered = np.zeros(mission.grid.shape, dtype=bool)
        self.covered_by = np.full(mission.grid.shape, -1, dtype=np.int32)
        self._robot_index: dict[str, int] = {}
        for r, c, _, robot, _ in store.coverage():
            if mission.grid.contains((r, c)):
                self.covered[r, c] = True
                self.covered_by[r, c] = self._index(robot)
        latest = store.latest_assignments()
        self.versions: dict[str, int] = {rid: a.version for rid, a in latest.items()}
        self.assignments: dict[str, Assignment] = {
            rid: Assignment(rid, a.plan_id, a.version, a.stamp_ms, a.cells, a.path) for rid, a in latest.items()
        }
        self.fleet: dict[str, PlannerRobot] = {}
        self.plan: CoveragePlan | None = None
        self.plan_seq = 0

    def _index(self, robot_id: str) -> int:
        return self._robot_index.setdefault(robot_id, len(self._robot_index))

    # -- progress ------------------------------------------------------------------------------------
    def remaining(self) -> int:
        """Searchable cells not covered yet."""
        return int((self.mission.coverable() & ~self.covered).sum())

    def covered_fraction(self) -> float:
        """Share of the searchable cells covered so far."""
        cov = self.mission.coverable()
        return float((self.covered & cov).sum()) / max(int(cov.sum()), 1)

    def mark_covered(self, robot_id: str, cells: Iterable[Cell], sensor: str, stamp_ms: int | None = None) -> int:
        """Record cells a robot searched (from task feedback ``covered_cells``); returns how many were new."""
        grid = self.mission.grid
        new = [c for c in cells if grid.contains(c) and not self.covered[c]]
        if not new:
            return 0
        self.store.add_coverage(new, robot_id, sensor, stamp_ms)
        idx = self._index(robot_id)
        for c in new:
            self.covered[c] = True
            self.covered_by[c] = idx
        return len(new)

    def on_pose(
        self,
        robot_id: str,
        stamp_ms: int,
        x_m: float,
        y_m: float,
        z_m: float = 0.0,
        yaw_rad: float = 0.0,
        footprint_m: float | None = None,
        sensor: str = "track",
    ) -> int:
        """Record a telemetry pose in the track; with ``footprint_m`` also mark the cells it sweeps as covered."""
        self.record_track(robot_id, stamp_ms, x_m, y_m, z_m, yaw_rad)
        if footprint_m is None or footprint_m <= 0:
            return 0
        return self.mark_footprint(robot_id, x_m, y_m, footprint_m, sensor, stamp_ms)

    def record_track(
        self, robot_id: str, stamp_ms: int, x_m: float, y_m: float, z_m: float = 0.0, yaw_rad: float = 0.0
    ) -> None:
        """Append one pose (m, rad) to the robot's stored track."""
        if not all(math.isfinite(v) for v in (x_m, y_m, z_m, yaw_rad)):
            raise CommandRejectedError(f"pose from {robot_id} is not finite: {(x_m, y_m, z_m, yaw_rad)}")
        self.store.add_track_points(robot_id, [(stamp_ms, x_m, y_m, z_m, yaw_rad)])

    def footprint_cells(self, x_m: float, y_m: float, footprint_m: float) -> list[Cell]:
        """Grid cells whose centre lies inside the square ``footprint_m`` wide centred on ``(x_m, y_m)``."""
        if not (math.isfinite(x_m) and math.isfinite(y_m)) or footprint_m <= 0:
            return []
        grid = self.mission.grid
        rad = footprint_m / 2.0
        r0, c0 = grid.cell_of(x_m - rad, y_m - rad)
        r1, c1 = grid.cell_of(x_m + rad, y_m + rad)
        cells = []
        for r in range(max(r0, 0), min(r1, grid.height - 1) + 1):
            for c in range(max(c0, 0), min(c1, grid.width - 1) + 1):
                cx, cy = grid.centre_of((r, c))
                if abs(cx - x_m) <= rad and abs(cy - y_m) <= rad:
                    cells.append((r, c))
        return cells

    def mark_footprint(
        self, robot_id: str, x_m: float, y_m: float, footprint_m: float, sensor: str, stamp_ms: int | None = None
    ) -> int:
        """Mark the cells a square sensor footprint ``footprint_m`` wide sweeps at a pose; returns how many are new."""
        return self.mark_covered(robot_id, self.footprint_cells(x_m, y_m, footprint_m), sensor, stamp_ms)

    # -- detections ----------------------------------------------------------------------------------
    def ingest_detections(self, dets: Sequence[DetectionRecord]) -> list[str]:
        """Store (committed) then cluster; returns the ids to acknowledge. Malformed ones are dropped."""
        ids = self.store.add_detections(dets)
        ok = set(ids)
        for d in dets:
            if d.detection_id in ok and d.detection_id not in self.registry:
                self.registry.ingest(d)
        return ids

    # -- operator actions on the registry (logged, replayed on restart) ------------------------------
    def set_entity_state(self, entity_id: str, state: str, operator: str) -> None:
        """Operator: confirm / dismiss / mark rescued."""
        self.registry.set_state(entity_id, state)
        self.store.add_registry_op("set_state", {"entity_id": entity_id, "state": state}, operator)
        self.store.add_operator_action(operator, "set_state", {"entity_id": entity_id, "state": state})

    def merge_entities(self, kept: str, absorbed: str, operator: str) -> str:
        """Operator: merge two entities; returns the merge id (for unmerge)."""
        rec = self.registry.merge(kept, absorbed, by=operator)
        self.store.add_registry_op("merge", {"kept": kept, "absorbed": absorbed}, operator)
        self.store.add_operator_action(operator, "merge", {"kept": kept, "absorbed": absorbed})
        return rec.merge_id

    def unmerge(self, merge_id: str, operator: str) -> None:
        """Operator: undo a (possibly automatic) merge."""
        self.registry.unmerge(merge_id)
        self.store.add_registry_op("unmerge", {"merge_id": merge_id}, operator)
        self.store.add_operator_action(operator, "unmerge", {"merge_id": merge_id})

    def detach(self, detection_id: str, operator: str) -> str:
        """Operator: move a detection out of its entity into a new one."""
        new = self.registry.detach(detection_id)
        self.store.add_registry_op("detach", {"detection_id": detection_id}, operator)
        self.store.add_operator_action(operator, "detach", {"detection_id": detection_id})
        return new

    # -- fleet and planning --------------------------------------------------------------------------
    def join(self, robot: PlannerRobot) -> list[Assignment]:
        """A robot able to survey joined (or came back): re-split the uncovered area including it."""
        previous = self.fleet.get(robot.robot_id)
        self.fleet[robot.robot_id] = robot
        if self.remaining() == 0:
            # Nothing left to search: the robot is in the fleet, with nothing to do.
            self.store.add_event("info", "fleet", f"{robot.robot_id} joined ({robot.platform}); area already covered")
            return []
        try:
            out = self.replan(f"{robot.robot_id} joined")
        except PlanningError:
            # Leave the running mission as it was.
            if previous is None:
                del self.fleet[robot.robot_id]
            else:
                self.fleet[robot.robot_id] = previous
            raise
        self.store.add_event("info", "fleet", f"{robot.robot_id} joined ({robot.platform})")
        return out

    def lost(self, robot_id: str, why: str = "lost") -> list[Assignment]:
        """A robot leaves the plan (liveliness gone, or ``why`` else: benched after a canceled or failed
        survey): re-split what is not covered yet among the others."""
        if robot_id not in self.fleet:
            raise CommandRejectedError(f"unknown robot {robot_id!r}; fleet: {sorted(self.fleet)}")
        del self.fleet[robot_id]
        self.store.add_event("warning", "fleet", f"{robot_id} {why}")
        if not self.fleet:
            self.plan = None
            return []
        if self.remaining() == 0:
            return []
        return self.replan(f"{robot_id} {why}")

    def update_position(self, robot_id: str, cell: Cell) -> None:
        """Keep a fleet member's current cell fresh (from telemetry) so re-plans start where it is."""
        r = self.fleet.get(robot_id)
        if r is None:
            raise CommandRejectedError(f"unknown robot {robot_id!r}")
        self.fleet[robot_id] = PlannerRobot(r.robot_id, r.platform, cell, r.speed_mps, r.sweep_width_m, r.endurance_s)

    def replan(self, reason: str = "operator request") -> list[Assignment]:
        """Plan the uncovered cells for the current fleet and issue new versions. The old plan stays on failure."""
        if not self.fleet:
            raise PlanningError("no robot in the fleet")
        # The plan being replaced lets survivors keep their own uncovered cells and share out only the orphans
        # (the drop-out re-plan the planner benchmark measures); a newcomer makes it a full re-split.
        plan = plan_coverage(
            self.mission,
            list(self.fleet.values()),
            covered=self.covered,
            previous=self.plan,
            budget_s=self.replan_budget_s if self.plan is not None else None,
        )
        self.plan_seq += 1
        plan_id = f"plan-{self.plan_seq}-{uuid.uuid4().hex[:8]}"
        now = _now_ms()
        out = []
        for rp in plan.robots:
            version = self.versions.get(rp.robot_id, 0) + 1
            self.store.add_assignment(rp.robot_id, version, plan_id, rp.cells, rp.path, now)
            self.versions[rp.robot_id] = version
            a = Assignment(rp.robot_id, plan_id, version, now, rp.cells, rp.path)
            self.assignments[rp.robot_id] = a
            out.append(a)
        self.plan = plan
        self.store.add_event(
            "info",
            "planner",
            f"{plan_id}: {reason}; {len(out)} robots, makespan {plan.makespan_s:.0f} s "
            f"(bound {plan.lower_bound_s:.0f} s), {len(plan.unreachable)} unreachable, {len(plan.left_over)} left over",
        )
        return out

    def coverage_mask(self) -> npt.NDArray[np.bool_]:
        """Copy of the covered layer."""
        return self.covered.copy()
