from __future__ import annotations

from typing import Any

import pytest

from sarmesh.errors import CommandRejectedError
from sarmesh.ncc.victim_registry import MalformedDetectionError, UnknownEntityError, VictimRegistry
from tests.ncc.detections import det


def test_duplicates_from_two_robots_merge_within_gate() -> None:
    reg = VictimRegistry(gate_m=3.0)
    a = reg.ingest(det("a", 10.0, 10.0, robot="ugv1"))
    b = reg.ingest(det("b", 11.5, 10.5, robot="uav1", label="thermal", stamp_ms=5000))
    assert a == b
    ent = reg.entity(a)
    assert ent.robots == {"ugv1", "uav1"} and ent.labels == {"person": 1, "thermal": 1}
    assert ent.first_seen_ms == 1000 and ent.last_seen_ms == 5000
    assert 10.0 < ent.mean_m[0] < 11.5
    assert ent.covariance_m2[0] < 0.25  # fused: tighter than one detection


def test_gate_and_class_keep_things_apart() -> None:
    reg = VictimRegistry(gate_m=3.0)
    v = reg.ingest(det("v", 0.0, 0.0))
    far = reg.ingest(det("far", 3.5, 0.0))
    obstacle = reg.ingest(det("o", 0.5, 0.0, kind="obstacle", label="rubble"))
    assert len({v, far, obstacle}) == 3


def test_gate_must_be_below_five_metres() -> None:
    with pytest.raises(ValueError, match="gate_m"):
        VictimRegistry(gate_m=5.0)


def test_idempotent_ingest() -> None:
    reg = VictimRegistry()
    reg.ingest(det("a", 0, 0))
    reg.ingest(det("a", 0, 0))
    assert len(reg.entity_of("a").members) == 1


def test_moving_mean_triggers_cluster_merge_and_unmerge_restores() -> None:
    reg = VictimRegistry(gate_m=3.0)
    e1 = reg.ingest(det("a", 0.0, 0.0))
    e2 = reg.ingest(det("b", 4.0, 0.0))
    assert e1 != e2
    # A detection in between pulls e2 towards e1 until their means are within the gate.
    reg.ingest(det("c", 2.2, 0.0))
    assert len(reg) == 2  # joined b; b's mean moved to 3.1 m from a
    reg.ingest(det("c2", 1.8, 0.0))  # joins b again: b's mean is now 2.67 m from a → auto-merge
    assert len(reg) == 1
    merge = reg.merges()[-1]
    assert merge.by == "auto"
    kept, absorbed = reg.unmerge(merge.merge_id)
    assert {kept, absorbed} == {e1, e2}
    members = {reg.entity(kept).members[0], *reg.entity(absorbed).members}
    assert members >= {"a", "b"}
    assert reg.merges()[-1].undone
    # After an undo the two stay apart even when new detections arrive between them.
    reg.ingest(det("d", 2.0, 0.0))
    assert len(reg) == 2
    with pytest.raises(CommandRejectedError, match="already undone"):
        reg.unmerge(merge.merge_id)


def test_operator_merge_detach_and_states() -> None:
    reg = VictimRegistry()
    a = reg.ingest(det("a", 0, 0))
    b = reg.ingest(det("b", 20, 0))
    rec = reg.merge(a, b)
    assert reg.entity(a).members == ["a", "b"]
    reg.unmerge(rec.merge_id)
    assert reg.entity(b).members == ["b"]
    new = reg.detach("b") if len(reg.entity(b).members) > 1 else None
    assert new is None
    reg.ingest(det("c", 0.5, 0))
    solo = reg.detach("c")
    assert reg.entity(solo).members == ["c"]
    reg.set_state(a, "confirmed")
    reg.set_state(a, "rescued")
    with pytest.raises(CommandRejectedError, match="cannot go"):
        reg.set_state(a, "unconfirmed")
    with pytest.raises(CommandRejectedError, match="unknown state"):
        reg.set_state(a, "alive")
    with pytest.raises(UnknownEntityError):
        reg.set_state("v999", "confirmed")
    with pytest.raises(CommandRejectedError, match="obstacle"):
        reg.merge(a, reg.ingest(det("o", 50, 0, kind="obstacle")))


@pytest.mark.parametrize(
    ("over", "match"),
    [
        ({"kind": "ghost"}, "kind"),
        ({"confidence": 1.5}, "confidence"),
        ({"position_m": (float("nan"), 0.0, 0.0)}, "position_m"),
        ({"covariance_m2": (1.0,) * 8}, "covariance"),
        ({"covariance_m2": (1.0, 2.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)}, "symmetric"),
        ({"covariance_m2": (-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)}, "semi-definite"),
        ({"frame": "camera"}, "frame"),
        ({"detection_id": ""}, "detection_id"),
    ],
)
def test_malformed_detections_are_rejected_and_counted(over: dict[str, Any], match: str) -> None:
    reg = VictimRegistry()
    reg.ingest(det("ok", 0, 0))
    with pytest.raises(MalformedDetectionError, match=match):
        reg.ingest(det("bad", 1, 1, **over))
    assert reg.rejected == 1 and len(reg) == 1 and "bad" not in reg
