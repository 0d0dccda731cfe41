"""The key grammar, table-tested: builders, parser, and errors that show the bad character."""

from __future__ import annotations

import re

import pytest

from sarmesh.errors import KeyGrammarError
from sarmesh.middleware import keys

M = "quake-01"


@pytest.mark.parametrize(
    ("built", "expected"),
    [
        (keys.alive(M, "segway-1"), "sarmesh/quake-01/robots/segway-1/alive"),
        (keys.alive_all(M), "sarmesh/quake-01/robots/*/alive"),
        (keys.descriptor(M, "d1"), "sarmesh/quake-01/robots/d1/descriptor"),
        (keys.telemetry(M, "d1"), "sarmesh/quake-01/robots/d1/telemetry"),
        (keys.telemetry_all(M), "sarmesh/quake-01/robots/*/telemetry"),
        (keys.tasks(M, "d1"), "sarmesh/quake-01/robots/d1/tasks"),
        (keys.task_status(M, "d1", "goto-7"), "sarmesh/quake-01/robots/d1/tasks/goto-7"),
        (keys.task_status_all(M), "sarmesh/quake-01/robots/*/tasks/*"),
        (keys.teleop(M, "d1"), "sarmesh/quake-01/robots/d1/teleop"),
        (keys.detections(M, "d1", "victim"), "sarmesh/quake-01/detections/d1/victim"),
        (keys.detections_all(M), "sarmesh/quake-01/detections/*/*"),
        (keys.detections_of_kind(M, "obstacle"), "sarmesh/quake-01/detections/*/obstacle"),
        (keys.detection_acks(M, "d1"), "sarmesh/quake-01/ncc/acks/d1"),
        (keys.assignment(M, "d1"), "sarmesh/quake-01/ncc/assignments/d1"),
        (keys.map_layer(M, "occupancy"), "sarmesh/quake-01/ncc/map/occupancy"),
        (keys.estop(M), "sarmesh/quake-01/estop"),
        (keys.mission_all(M), "sarmesh/quake-01/**"),
    ],
)
def test_builders(built: str, expected: str) -> None:
    assert built == expected


@pytest.mark.parametrize(
    ("key", "kind", "robot", "extra"),
    [
        ("sarmesh/m/robots/r1/alive", "alive", "r1", None),
        ("sarmesh/m/robots/r1/descriptor", "descriptor", "r1", None),
        ("sarmesh/m/robots/r1/telemetry", "telemetry", "r1", None),
        ("sarmesh/m/robots/r1/tasks", "tasks", "r1", None),
        ("sarmesh/m/robots/r1/tasks/t9", "task_status", "r1", "t9"),
        ("sarmesh/m/robots/r1/teleop", "teleop", "r1", None),
        ("sarmesh/m/detections/r1/obstacle", "detections", "r1", "obstacle"),
        ("sarmesh/m/ncc/assignments/r1", "assignment", "r1", None),
        ("sarmesh/m/ncc/acks/r1", "detection_acks", "r1", None),
        ("sarmesh/m/ncc/map/coverage", "map_layer", None, "coverage"),
        ("sarmesh/m/estop", "estop", None, None),
    ],
)
def test_parse_round_trip(key: str, kind: str, robot: str | None, extra: str | None) -> None:
    p = keys.parse(key)
    assert (p.kind, p.mission, p.robot_id) == (kind, "m", robot)
    assert extra in (None, p.task_id, p.detection_kind, p.layer)


@pytest.mark.parametrize(
    ("bad", "shows"),
    [("seg way", "' '"), ("r/1", "'/'"), ("r*", "'*'"), ("-lead", "'-'"), ("é", "'é'"), ("r$1", "'$'")],
)
def test_bad_ids_name_the_character(bad: str, shows: str) -> None:
    with pytest.raises(KeyGrammarError, match=re.escape(f"invalid character {shows}")):
        keys.telemetry(M, bad)


def test_empty_and_long_ids() -> None:
    with pytest.raises(KeyGrammarError, match="empty"):
        keys.alive(M, "")
    with pytest.raises(KeyGrammarError, match="65 characters"):
        keys.alive(M, "a" * 65)
    assert keys.alive(M, "a" * 64).endswith("/alive")


@pytest.mark.parametrize(
    "key",
    [
        "other/m/estop",
        "sarmesh",
        "sarmesh/m/robots/r1",
        "sarmesh/m/robots/r1/unknown",
        "sarmesh/m/detections/r1/cat",
        "sarmesh/m/robots/r 1/alive",
        "sarmesh/m/robots/r1/tasks/t1/extra",
    ],
)
def test_parse_refuses_foreign_keys(key: str) -> None:
    with pytest.raises(KeyGrammarError):
        keys.parse(key)


def test_unknown_detection_kind() -> None:
    with pytest.raises(KeyGrammarError, match="cat"):
        keys.detections(M, "r1", "cat")


def test_grammar_table_lists_every_builder_kind() -> None:
    kinds = {
        keys.parse(
            p.replace("<mission>", "m")
            .replace("<id>", "r")
            .replace("<task_id>", "t")
            .replace("<victim|obstacle>", "victim")
            .replace("<layer>", "occupancy")
        ).kind
        for p, _, _ in keys.GRAMMAR
    }
    assert kinds == {
        "alive",
        "descriptor",
        "telemetry",
        "tasks",
        "task_status",
        "teleop",
        "detections",
        "detection_acks",
        "assignment",
        "map_layer",
        "estop",
    }
