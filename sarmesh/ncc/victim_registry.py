"""Victim / obstacle registry: detections from all robots and passes clustered into entities.

Class-gated spatial clustering: a detection joins the nearest entity of the same ``kind`` whose mean
lies within ``gate_m`` (default 3 m, must be below 5 m — the DARPA SubT scoring radius) in the
horizontal plane; otherwise it founds a new entity. When an entity's mean moves within the gate of
another of its kind, the two merge (unless an operator split them before). Every merge is recorded with
the members each side had, so :meth:`VictimRegistry.unmerge` restores both. Mean and covariance are the
information-weighted fusion of the members' positions and covariances (mission frame, metres).

Deterministic: the same detections and operator actions in the same order give the same entity ids,
which is how the mission store rebuilds the registry after a restart.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from sarmesh.errors import CommandRejectedError, ProtocolError, SarmeshError

Kind = Literal["victim", "obstacle"]
KINDS: tuple[Kind, ...] = ("victim", "obstacle")
State = Literal["unconfirmed", "confirmed", "dismissed", "rescued"]
STATES: tuple[State, ...] = ("unconfirmed", "confirmed", "dismissed", "rescued")
_TRANSITIONS: dict[State, frozenset[State]] = {
    "unconfirmed": frozenset({"confirmed", "dismissed"}),
    "confirmed": frozenset({"rescued", "dismissed", "unconfirmed"}),
    "dismissed": frozenset({"unconfirmed", "confirmed"}),
    "rescued": frozenset({"confirmed"}),
}
_MIN_VAR_M2 = 0.01  # 10 cm floor: repeated correlated detections must not shrink the covariance to zero
_FLOOR = np.eye(3) * _MIN_VAR_M2


class MalformedDetectionError(ProtocolError):
    """A detection failed validation (bad id, kind, confidence, position or covariance)."""


class UnknownEntityError(SarmeshError, KeyError):
    """No entity, merge or detection with that id."""


@dataclass(frozen=True)
class DetectionRecord:
    """A detection in the mission frame (mirrors schemas.Detection3D; convert at the edge with :func:`from_message`)."""

    detection_id: str
    robot_id: str
    seq: int
    stamp_ms: int
    kind: str
    label: str
    confidence: float
    position_m: tuple[float, float, float]
    covariance_m2: tuple[float, ...]
    sensor: str
    frame: str = "mission"

    def validate(self) -> None:
        """Raise MalformedDetectionError naming the bad field."""

        def bad(why: str) -> MalformedDetectionError:
            return MalformedDetectionError(f"detection {self.detection_id!r} from {self.robot_id!r}: {why}")

        if not self.detection_id or not isinstance(self.detection_id, str):
            raise bad("detection_id must be a non-empty string")
        if not self.robot_id:
            raise bad("robot_id must be non-empty")
        if self.kind not in KINDS:
            raise bad(f"kind must be one of {KINDS}, got {self.kind!r}")
        if self.frame != "mission":
            raise bad(
                "frame must be 'mission' at the NCC (camera-frame detections are the robot's to transform), "
                f"got {self.frame!r}"
            )
        if not (isinstance(self.confidence, int | float) and 0.0 <= self.confidence <= 1.0):
            raise bad(f"confidence must be in 0..1, got {self.confidence!r}")
        if len(self.position_m) != 3 or not all(
            isinstance(v, int | float) and math.isfinite(v) for v in self.position_m
        ):
            raise bad(f"position_m must be 3 finite numbers, got {self.position_m!r}")
        if len(self.covariance_m2) != 9 or not all(
            isinstance(v, int | float) and math.isfinite(v) for v in self.covariance_m2
        ):
            raise bad("covariance_m2 must be 9 finite numbers (3x3 row-major)")
        cov = np.asarray(self.covariance_m2, dtype=np.float64).reshape(3, 3)
        if not np.allclose(cov, cov.T, atol=1e-9):
            raise bad("covariance_m2 is not symmetric")
        if np.linalg.eigvalsh(cov).min() < -1e-12:
            raise bad("covariance_m2 is not positive semi-definite")


def from_message(msg: Any) -> DetectionRecord:
    """Convert a schemas.Detection3D (or anything with its fields) into a :class:`DetectionRecord`."""
    try:
        return DetectionRecord(
            detection_id=str(msg.detection_id),
            robot_id=str(msg.robot_id),
            seq=int(msg.seq),
            stamp_ms=int(msg.stamp_ms),
            kind=str(msg.kind),
            label=str(msg.label),
            confidence=float(msg.confidence),
            position_m=tuple(float(v) for v in msg.position_m),  # type: ignore[arg-type]
            covariance_m2=tuple(float(v) for v in msg.covariance_m2),
            sensor=str(msg.sensor),
            frame=str(getattr(msg, "frame", "mission")),
        )
    except (AttributeError, TypeError, ValueError) as exc:
        raise MalformedDetectionError(f"not a detection: {exc}") from exc


@dataclass
class Entity:
    """One victim or obstacle: fused position, who saw it, when, and its operator state."""

    entity_id: str
    kind: str
    members: list[str] = field(default_factory=list)
    state: State = "unconfirmed"
    mean_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    covariance_m2: tuple[float, ...] = (0.0,) * 9
    labels: dict[str, int] = field(default_factory=dict)
    robots: set[str] = field(default_factory=set)
    sensors: set[str] = field(default_factory=set)
    first_seen_ms: int = 0
    last_seen_ms: int = 0
    confidence: float = 0.0
    info: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros((3, 3)), repr=False)
    info_vec: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(3), repr=False)


@dataclass(frozen=True)
class MergeRecord:
    """Entity ``absorbed`` merged into ``kept``, with each side's members at that moment."""

    merge_id: str
    kept: str
    absorbed: str
    kept_members: tuple[str, ...]
    absorbed_members: tuple[str, ...]
    absorbed_state: State
    by: str
    undone: bool = False


class VictimRegistry:
    """Entities from detections. Not thread-safe: the NCC feeds it from one thread."""

    def __init__(self, gate_m: float = 3.0) -> None:
        if not (0.0 < gate_m < 5.0):
            raise ValueError(f"gate_m must be in (0, 5) m, got {gate_m}")
        self.gate_m = gate_m
        self._entities: dict[str, Entity] = {}
        self._detections: dict[str, DetectionRecord] = {}
        self._owner: dict[str, str] = {}
        self._merges: dict[str, MergeRecord] = {}
        self._merge_order: list[str] = []
        self._apart: set[frozenset[str]] = set()
        self._buckets: dict[tuple[str, int, int], set[str]] = {}
        self._bucket_of: dict[str, tuple[str, int, int]] = {}
        self._next_entity = 1
        self._next_merge = 1
        self.rejected = 0

    # -- queries -------------------------------------------------------------------------------------
    def entities(self, kind: str | None = None) -> list[Entity]:
        """All entities (of ``kind``), in creation order."""
        return [e for e in self._entities.values() if kind is None or e.kind == kind]

    def entity(self, entity_id: str) -> Entity:
        """The entity ``entity_id``; raises UnknownEntityError."""
        try:
            return self._entities[entity_id]
        except KeyError:
            raise UnknownEntityError(f"no entity {entity_id!r}") from None

    def entity_of(self, detection_id: str) -> Entity:
        """The entity a detection belongs to."""
        try:
            return self._entities[self._owner[detection_id]]
        except KeyError:
            raise UnknownEntityError(f"no detection {detection_id!r}") from None

    def merges(self) -> list[MergeRecord]:
        """Merge history, oldest first."""
        return [self._merges[m] for m in self._merge_order]

    def __contains__(self, detection_id: object) -> bool:
        return detection_id in self._detections

    def __len__(self) -> int:
        return len(self._entities)

    # -- ingest --------------------------------------------------------------------------------------
    def ingest(self, det: DetectionRecord) -> str:
        """Add one detection; returns its entity id. Duplicate ``detection_id`` is a no-op (idempotent).

        Raises MalformedDetectionError (and counts it in ``rejected``) leaving the registry unchanged.
        """
        if det.detection_id in self._detections:
            return self._owner[det.detection_id]
        try:
            det.validate()
        except MalformedDetectionError:
            self.rejected += 1
            raise
        self._detections[det.detection_id] = det
        target = self._nearest(det.kind, det.position_m[0], det.position_m[1], exclude=None)
        if target is None:
            ent = Entity(entity_id=f"{det.kind[0]}{self._next_entity}", kind=det.kind)
            self._next_entity += 1
            self._entities[ent.entity_id] = ent
        else:
            ent = self._entities[target]
        ent.members.append(det.detection_id)
        self._owner[det.detection_id] = ent.entity_id
        self._add(ent, det)
        self._auto_merge(ent)
        return self._owner[det.detection_id]

    def ingest_many(self, dets: Iterable[DetectionRecord]) -> list[str]:
        """Ingest in order; malformed ones are skipped (counted in ``rejected``). Returns accepted ids."""
        ok = []
        for d in dets:
            try:
                self.ingest(d)
            except MalformedDetectionError:
                continue
            ok.append(d.detection_id)
        return ok

    # -- operator actions ----------------------------------------------------------------------------
    def set_state(self, entity_id: str, state: str) -> None:
        """Operator: move an entity to ``state`` (unconfirmed, confirmed, dismissed, rescued)."""
        ent = self.entity(entity_id)
        if state not in STATES:
            raise CommandRejectedError(f"unknown state {state!r}; one of {STATES}")
        new = state  # narrowed to State by the check above
        if new != ent.state and new not in _TRANSITIONS[ent.state]:
            raise CommandRejectedError(f"entity {entity_id}: cannot go from {ent.state} to {new}")
        ent.state = new

    def merge(self, kept: str, absorbed: str, by: str = "operator") -> MergeRecord:
        """Operator (or auto): merge entity ``absorbed`` into ``kept``; same kind only."""
        a, b = self.entity(kept), self.entity(absorbed)
        if a is b:
            raise CommandRejectedError(f"cannot merge {kept} with itself")
        if a.kind != b.kind:
            raise CommandRejectedError(f"cannot merge a {a.kind} ({kept}) with a {b.kind} ({absorbed})")
        rec = MergeRecord(
            merge_id=f"m{self._next_merge}",
            kept=kept,
            absorbed=absorbed,
            kept_members=tuple(a.members),
            absorbed_members=tuple(b.members),
            absorbed_state=b.state,
            by=by,
        )
        self._next_merge += 1
        self._merges[rec.merge_id] = rec
        self._merge_order.append(rec.merge_id)
        self._apart.discard(frozenset((kept, absorbed)))
        for d in b.members:
            self._owner[d] = kept
        a.members.extend(b.members)
        if _RANK[b.state] > _RANK[a.state]:
            a.state = b.state
        self._unbucket(absorbed)
        del self._entities[absorbed]
        self._refresh(a)
        return rec

    def unmerge(self, merge_id: str) -> tuple[str, str]:
        """Undo a merge: the absorbed entity comes back with its members and state; they stay apart."""
        rec = self._merges.get(merge_id)
        if rec is None:
            raise UnknownEntityError(f"no merge {merge_id!r}")
        if rec.undone:
            raise CommandRejectedError(f"merge {merge_id} was already undone")
        kept = self._entities.get(rec.kept)
        if kept is None:
            raise CommandRejectedError(f"merge {merge_id}: entity {rec.kept} was merged away since; undo that first")
        if rec.absorbed in self._entities:
            raise CommandRejectedError(f"merge {merge_id}: entity id {rec.absorbed} is in use again")
        moving = [d for d in rec.absorbed_members if self._owner.get(d) == rec.kept]
        moved = set(moving)
        kept.members = [d for d in kept.members if d not in moved]
        back = Entity(entity_id=rec.absorbed, kind=kept.kind, members=moving, state=rec.absorbed_state)
        self._entities[back.entity_id] = back
        for d in moving:
            self._owner[d] = back.entity_id
        self._merges[merge_id] = MergeRecord(**{**rec.__dict__, "undone": True})
        self._apart.add(frozenset((rec.kept, rec.absorbed)))
        self._refresh(kept)
        self._refresh(back)
        return rec.kept, rec.absorbed

    def detach(self, detection_id: str) -> str:
        """Operator: take one detection out of its entity into a new entity of its own; returns the new id."""
        ent = self.entity_of(detection_id)
        if len(ent.members) == 1:
            raise CommandRejectedError(f"detection {detection_id} is already alone in {ent.entity_id}")
        ent.members.remove(detection_id)
        new = Entity(entity_id=f"{ent.kind[0]}{self._next_entity}", kind=ent.kind, members=[detection_id])
        self._next_entity += 1
        self._entities[new.entity_id] = new
        self._owner[detection_id] = new.entity_id
        self._apart.add(frozenset((ent.entity_id, new.entity_id)))
        self._refresh(ent)
        self._refresh(new)
        return new.entity_id

    # -- internals -----------------------------------------------------------------------------------
    def _key(self, kind: str, x: float, y: float) -> tuple[str, int, int]:
        return (kind, math.floor(x / self.gate_m), math.floor(y / self.gate_m))

    def _unbucket(self, entity_id: str) -> None:
        key = self._bucket_of.pop(entity_id, None)
        if key is not None:
            self._buckets[key].discard(entity_id)

    def _nearest(self, kind: str, x: float, y: float, exclude: str | None) -> str | None:
        kk, bx, by = self._key(kind, x, y)
        best, best_d = None, self.gate_m
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for eid in self._buckets.get((kk, bx + dx, by + dy), ()):
                    if eid == exclude:
                        continue
                    if exclude is not None and frozenset((eid, exclude)) in self._apart:
                        continue
                    e = self._entities[eid]
                    d = math.hypot(e.mean_m[0] - x, e.mean_m[1] - y)
                    if d < best_d or (d == best_d and best is not None and eid < best):
                        best, best_d = eid, d
        return best

    def _auto_merge(self, ent: Entity) -> None:
        while True:
            other = self._nearest(ent.kind, ent.mean_m[0], ent.mean_m[1], exclude=ent.entity_id)
            if other is None:
                return
            older, newer = sorted((ent.entity_id, other), key=_id_order)
            self.merge(older, newer, by="auto")
            ent = self._entities[older]

    def _add(self, ent: Entity, d: DetectionRecord) -> None:
        """Fold one new member into the entity's running sums (O(1) per detection)."""
        inv = np.linalg.inv(np.asarray(d.covariance_m2, dtype=np.float64).reshape(3, 3) + _FLOOR)
        ent.info = ent.info + inv
        ent.info_vec = ent.info_vec + inv @ np.asarray(d.position_m, dtype=np.float64)
        ent.labels[d.label] = ent.labels.get(d.label, 0) + 1
        ent.robots.add(d.robot_id)
        ent.sensors.add(d.sensor)
        first = len(ent.members) == 1
        ent.first_seen_ms = d.stamp_ms if first else min(ent.first_seen_ms, d.stamp_ms)
        ent.last_seen_ms = d.stamp_ms if first else max(ent.last_seen_ms, d.stamp_ms)
        ent.confidence = 1.0 - (1.0 - (0.0 if first else ent.confidence)) * (1.0 - d.confidence)
        self._place(ent)

    def _refresh(self, ent: Entity) -> None:
        """Recompute everything from the members (after merges and splits)."""
        ent.info, ent.info_vec = np.zeros((3, 3)), np.zeros(3)
        ent.labels, ent.robots, ent.sensors, ent.confidence = {}, set(), set(), 0.0
        members = list(ent.members)
        if not members:
            self._unbucket(ent.entity_id)
            return
        ent.members = []
        for d in members:
            ent.members.append(d)
            self._add(ent, self._detections[d])

    def _place(self, ent: Entity) -> None:
        cov = np.linalg.inv(ent.info)
        mean = cov @ ent.info_vec
        ent.mean_m = (float(mean[0]), float(mean[1]), float(mean[2]))
        ent.covariance_m2 = tuple(float(v) for v in cov.ravel())
        self._unbucket(ent.entity_id)
        key = self._key(ent.kind, ent.mean_m[0], ent.mean_m[1])
        self._buckets.setdefault(key, set()).add(ent.entity_id)
        self._bucket_of[ent.entity_id] = key


_RANK: dict[State, int] = {"dismissed": 0, "unconfirmed": 1, "confirmed": 2, "rescued": 3}


def _id_order(entity_id: str) -> tuple[int, str]:
    digits = "".join(ch for ch in entity_id if ch.isdigit())
    return (int(digits) if digits else 0, entity_id)
