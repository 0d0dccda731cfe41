"""The key grammar: the one place key expressions are built and parsed. A public API.

Every key lives under ``sarmesh/<mission>/``. Ids (mission, robot, task, layer, detection kind) are
validated on the way in, with errors that show the offending character.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

from sarmesh.errors import KeyGrammarError
from sarmesh.schemas.base import ID_RE

PREFIX = "sarmesh"
DETECTION_KINDS = ("victim", "obstacle")


def validate_id(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a valid id; raise :class:`KeyGrammarError` naming the bad character."""
    if not isinstance(value, str):
        raise KeyGrammarError(f"{what} must be a string, got {type(value).__name__}")
    if ID_RE.fullmatch(value):
        return value
    if not value:
        raise KeyGrammarError(f"{what} is empty")
    if len(value) > 64:
        raise KeyGrammarError(f"{what} {value!r} is {len(value)} characters, limit 64")
    for i, ch in enumerate(value):
        ok = ch.isascii() and (ch.isalnum() or (i > 0 and ch in "_-"))
        if not ok:
            raise KeyGrammarError(f"{what} {value!r} has invalid character {ch!r} at position {i}")
    raise KeyGrammarError(f"{what} {value!r} is invalid")  # pragma: no cover - unreachable by construction


def _root(mission: str) -> str:
    return f"{PREFIX}/{validate_id(mission, 'mission id')}"


def _robot(mission: str, robot_id: str) -> str:
    return f"{_root(mission)}/robots/{validate_id(robot_id, 'robot id')}"


def mission_all(mission: str) -> str:
    """Every key of a mission (for tools and access-control rules)."""
    return f"{_root(mission)}/**"


def alive(mission: str, robot_id: str) -> str:
    """Liveliness token of one robot."""
    return f"{_robot(mission, robot_id)}/alive"


def alive_all(mission: str) -> str:
    """Liveliness tokens of every robot."""
    return f"{_root(mission)}/robots/*/alive"


def descriptor(mission: str, robot_id: str) -> str:
    """Queryable serving the robot's RobotDescriptor."""
    return f"{_robot(mission, robot_id)}/descriptor"


def telemetry(mission: str, robot_id: str) -> str:
    """Telemetry of one robot."""
    return f"{_robot(mission, robot_id)}/telemetry"


def telemetry_all(mission: str) -> str:
    """Telemetry of every robot."""
    return f"{_root(mission)}/robots/*/telemetry"


def tasks(mission: str, robot_id: str) -> str:
    """Queryable taking TaskRequest / TaskCancel, replying TaskAck."""
    return f"{_robot(mission, robot_id)}/tasks"


def task_status(mission: str, robot_id: str, task_id: str) -> str:
    """TaskStatus stream of one task."""
    return f"{tasks(mission, robot_id)}/{validate_id(task_id, 'task id')}"


def task_status_all(mission: str, robot_id: str = "*") -> str:
    """TaskStatus of every task of one robot (or of every robot with the default)."""
    robot = "*" if robot_id == "*" else validate_id(robot_id, "robot id")
    return f"{_root(mission)}/robots/{robot}/tasks/*"


def teleop(mission: str, robot_id: str) -> str:
    """Teleop velocity commands for one robot."""
    return f"{_robot(mission, robot_id)}/teleop"


def detections(mission: str, robot_id: str, kind: str) -> str:
    """Detection3D of one kind from one robot."""
    if kind not in DETECTION_KINDS:
        raise KeyGrammarError(f"detection kind {kind!r} is not one of {DETECTION_KINDS}")
    return f"{_root(mission)}/detections/{validate_id(robot_id, 'robot id')}/{kind}"


def detections_all(mission: str) -> str:
    """Every detection of every robot."""
    return f"{_root(mission)}/detections/*/*"


def detections_of_kind(mission: str, kind: str) -> str:
    """Detections of one kind (``victim`` or ``obstacle``) from every robot."""
    if kind not in DETECTION_KINDS:
        raise KeyGrammarError(f"detection kind {kind!r} is not one of {DETECTION_KINDS}")
    return f"{_root(mission)}/detections/*/{kind}"


def detection_acks(mission: str, robot_id: str) -> str:
    """NCC → robot: which detections are stored."""
    return f"{_root(mission)}/ncc/acks/{validate_id(robot_id, 'robot id')}"


def assignment(mission: str, robot_id: str) -> str:
    """NCC → robot: the robot's current CoverageAssignment."""
    return f"{_root(mission)}/ncc/assignments/{validate_id(robot_id, 'robot id')}"


def assignments_all(mission: str) -> str:
    """Every robot's assignment."""
    return f"{_root(mission)}/ncc/assignments/*"


def map_layer(mission: str, layer: str) -> str:
    """A map layer: snapshots by query, deltas by subscription."""
    return f"{_root(mission)}/ncc/map/{validate_id(layer, 'map layer')}"


def map_all(mission: str) -> str:
    """Every map layer."""
    return f"{_root(mission)}/ncc/map/*"


def estop(mission: str) -> str:
    """Mission-wide e-stop channel (express, real-time priority)."""
    return f"{_root(mission)}/estop"


@dataclass(frozen=True)
class ParsedKey:
    """What a concrete key addresses. ``kind`` is the grammar row's name."""

    kind: str
    mission: str
    robot_id: str | None = None
    task_id: str | None = None
    detection_kind: str | None = None
    layer: str | None = None


@lru_cache(maxsize=4096)
def parse(key: str) -> ParsedKey:
    """Parse a concrete key back into its parts; raise :class:`KeyGrammarError` for anything else.

    Cached: subscribers parse the key of every sample, and a fleet uses a bounded set of keys.
    """
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != PREFIX:
        raise KeyGrammarError(f"key {key!r} is not under '{PREFIX}/<mission>/'")
    mission = validate_id(parts[1], "mission id")
    rest = parts[2:]
    try:
        match rest:
            case ["robots", rid, "alive" | "descriptor" | "telemetry" | "tasks" | "teleop" as what]:
                return ParsedKey(what, mission, robot_id=validate_id(rid, "robot id"))
            case ["robots", rid, "tasks", tid]:
                return ParsedKey(
                    "task_status",
                    mission,
                    robot_id=validate_id(rid, "robot id"),
                    task_id=validate_id(tid, "task id"),
                )
            case ["detections", rid, dkind] if dkind in DETECTION_KINDS:
                return ParsedKey("detections", mission, robot_id=validate_id(rid, "robot id"), detection_kind=dkind)
            case ["ncc", "assignments", rid]:
                return ParsedKey("assignment", mission, robot_id=validate_id(rid, "robot id"))
            case ["ncc", "acks", rid]:
                return ParsedKey("detection_acks", mission, robot_id=validate_id(rid, "robot id"))
            case ["ncc", "map", layer]:
                return ParsedKey("map_layer", mission, layer=validate_id(layer, "map layer"))
            case ["estop"]:
                return ParsedKey("estop", mission)
    except KeyGrammarError as exc:
        raise KeyGrammarError(f"key {key!r}: {exc}") from exc
    raise KeyGrammarError(f"key {key!r} matches no row of the sarmesh key grammar")


#: (pattern, kind, payload) rows, as `sarmesh keys` prints them and docs/protocol.md documents them.
GRAMMAR: tuple[tuple[str, str, str], ...] = (
    ("sarmesh/<mission>/robots/<id>/alive", "liveliness token", "-"),
    ("sarmesh/<mission>/robots/<id>/descriptor", "queryable (robot)", "RobotDescriptor"),
    ("sarmesh/<mission>/robots/<id>/telemetry", "publisher (robot)", "Telemetry"),
    ("sarmesh/<mission>/robots/<id>/tasks", "queryable (robot)", "TaskRequest | TaskCancel -> TaskAck"),
    ("sarmesh/<mission>/robots/<id>/tasks/<task_id>", "publisher (robot)", "TaskStatus"),
    ("sarmesh/<mission>/robots/<id>/teleop", "subscriber (robot)", "Teleop"),
    ("sarmesh/<mission>/detections/<id>/<victim|obstacle>", "publisher (robot)", "Detection3D"),
    ("sarmesh/<mission>/ncc/acks/<id>", "publisher (NCC)", "DetectionAck"),
    ("sarmesh/<mission>/ncc/assignments/<id>", "publisher (NCC)", "CoverageAssignment"),
    ("sarmesh/<mission>/ncc/map/<layer>", "queryable + publisher (NCC)", "MapLayerSnapshot / MapLayerDelta"),
    ("sarmesh/<mission>/estop", "publisher (NCC, operators), express", "EStop"),
)
