"""The access-control builder: structure, and which subject may originate what (checked with Zenoh's own
key-expression intersection, so wildcards cannot hide a hole)."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import pytest
import zenoh
from pydantic import BaseModel, ConfigDict

from sarmesh.errors import ConfigError
from sarmesh.middleware import config as cfgmod
from sarmesh.middleware import keys
from sarmesh.middleware.config import ZenohConfig
from sarmesh.middleware.session import build_zenoh_config
from sarmesh.security import acl

M = "quarry"
ROBOTS = ["seg1", "seg2", "drone_1"]


def policy(**kw: Any) -> dict[str, Any]:
    return acl.build_access_control(M, ncc="ncc", robots=ROBOTS, operators=["op1"], **kw)


def allowed(p: dict[str, Any], subject: str, message: str, flow: str = "ingress") -> list[str]:
    """Key expressions on which ``subject`` may do ``message`` in ``flow``."""
    rules = {r["id"]: r for r in p["rules"]}
    (pol,) = [x for x in p["policies"] if subject in x["subjects"]]
    out: list[str] = []
    for rid in pol["rules"]:
        r = rules[rid]
        if message in r["messages"] and flow in r["flows"] and r["permission"] == "allow":
            out += r["key_exprs"]
    return out


def hits(exprs: list[str], key: str) -> bool:
    k = zenoh.KeyExpr(key)
    return any(zenoh.KeyExpr(e).intersects(k) for e in exprs)


def test_structure_is_closed_and_default_deny() -> None:
    p = policy()
    assert p["enabled"] is True and p["default_permission"] == "deny"
    rule_ids = [r["id"] for r in p["rules"]]
    subject_ids = [s["id"] for s in p["subjects"]]
    assert len(set(rule_ids)) == len(rule_ids) and len(set(subject_ids)) == len(subject_ids)
    assert subject_ids == ["ncc:ncc", "robot:seg1", "robot:seg2", "robot:drone_1", "operator:op1"]
    for s in p["subjects"]:
        assert set(s) == {"id", "cert_common_names"} and s["cert_common_names"] == [s["id"].split(":")[1]]
    assert [x["subjects"] for x in p["policies"]] == [[s] for s in subject_ids]
    for x in p["policies"]:
        assert set(x["rules"]) <= set(rule_ids)
    for r in p["rules"]:
        assert r["permission"] == "allow" and set(r["messages"]) <= set(acl.MESSAGES) and r["key_exprs"]
        assert set(r["flows"]) <= {"ingress", "egress"}
        for e in r["key_exprs"]:
            assert zenoh.KeyExpr(e).intersects(zenoh.KeyExpr(keys.mission_all(M)))
            assert e.startswith(f"sarmesh/{M}/")  # nothing outside the mission
    assert not any("delete" in r["messages"] for r in p["rules"] if r["flows"] == ["ingress"])


def test_zenoh_accepts_the_policy() -> None:
    build_zenoh_config(ZenohConfig(multicast=False, access_control=policy(relays=["seg1"])))


@pytest.mark.parametrize("robot", ROBOTS)
def test_a_robot_originates_only_under_its_own_prefixes(robot: str) -> None:
    p = policy()
    sid = acl.subject_id("robot", robot)
    own = (f"sarmesh/{M}/robots/{robot}/", f"sarmesh/{M}/detections/{robot}/")
    exact = {
        "put": {
            keys.telemetry(M, robot),
            keys.task_status_all(M, robot),
            *(keys.detections(M, robot, k) for k in keys.DETECTION_KINDS),
        },
        "declare_queryable": {keys.descriptor(M, robot), keys.tasks(M, robot)},
        "reply": {keys.descriptor(M, robot), keys.tasks(M, robot)},
        "liveliness_token": {keys.alive(M, robot)},
    }
    for message, expected in exact.items():
        got = allowed(p, sid, message)
        assert set(got) == expected
        assert all(e.startswith(own) for e in got)
    puts = allowed(p, sid, "put")
    for key in [keys.estop(M), keys.teleop(M, robot), keys.assignment(M, robot), keys.map_layer(M, "coverage")]:
        assert not hits(puts, key), key
    for other in (r for r in ROBOTS if r != robot):
        for key in [keys.telemetry(M, other), keys.detections(M, other, "victim"), keys.task_status(M, other, "t")]:
            assert not hits(puts, key), key
        assert not hits(allowed(p, sid, "liveliness_token"), keys.alive(M, other))
        assert not hits(allowed(p, sid, "declare_queryable"), keys.tasks(M, other))
    # A robot may read but never command: no task queries, to itself or anyone.
    queries = allowed(p, sid, "query")
    assert not any(hits(queries, keys.tasks(M, r)) for r in ROBOTS)
    assert hits(queries, keys.map_layer(M, "occupancy")) and hits(queries, keys.descriptor(M, "seg2"))
    assert allowed(p, sid, "delete") == []


def test_only_the_ncc_commands_and_operators_may_stop() -> None:
    p = policy()
    ncc = acl.subject_id("ncc", "ncc")
    op = acl.subject_id("operator", "op1")
    for r in ROBOTS:
        assert hits(allowed(p, ncc, "query"), keys.tasks(M, r))
        assert hits(allowed(p, ncc, "put"), keys.assignment(M, r))
        assert hits(allowed(p, ncc, "put"), keys.teleop(M, r))
        assert hits(allowed(p, op, "put"), keys.teleop(M, r))
        assert not hits(allowed(p, ncc, "put"), keys.telemetry(M, r))  # the NCC cannot speak for a robot
        assert not hits(allowed(p, op, "query"), keys.tasks(M, r))
    assert hits(allowed(p, ncc, "put"), keys.estop(M)) and hits(allowed(p, op, "put"), keys.estop(M))
    assert set(allowed(p, op, "put")) == {keys.estop(M), *(keys.teleop(M, r) for r in ROBOTS)}
    assert allowed(p, op, "declare_queryable") == [] and allowed(p, op, "liveliness_token") == []
    for sid in (ncc, op, acl.subject_id("robot", "seg1")):
        # Everyone may subscribe to the mission and be sent anything of it (egress is open inside it).
        assert allowed(p, sid, "declare_subscriber") == [keys.mission_all(M)]
        for message in acl.MESSAGES:
            assert allowed(p, sid, message, "egress") == [keys.mission_all(M)]


def test_a_relay_carries_every_role_and_others_do_not_change() -> None:
    plain, relayed = policy(), policy(relays=["seg1"])
    relay = acl.subject_id("robot", "seg1")
    for r in ROBOTS:
        assert hits(allowed(relayed, relay, "put"), keys.telemetry(M, r))
        assert hits(allowed(relayed, relay, "liveliness_token"), keys.alive(M, r))
        assert hits(allowed(relayed, relay, "query"), keys.tasks(M, r))
    assert hits(allowed(relayed, relay, "put"), keys.estop(M))
    for sid in (acl.subject_id("robot", "seg2"), acl.subject_id("ncc", "ncc"), acl.subject_id("operator", "op1")):
        for message in acl.MESSAGES:
            assert allowed(relayed, sid, message) == allowed(plain, sid, message)


@pytest.mark.parametrize(
    ("kw", "why"),
    [
        ({"robots": ["seg1", "seg1"]}, "'seg1' is both robot and robot"),
        ({"robots": ["ncc"]}, "'ncc' is both ncc and robot"),
        ({"robots": ["seg1"], "operators": ["seg1"]}, "'seg1' is both robot and operator"),
        ({"robots": ["seg/1"]}, "robot id 'seg/1' has invalid character '/'"),
        ({"robots": []}, "at least one robot"),
        ({"robots": ["seg1"], "relays": ["seg9"]}, "relays \\['seg9'\\] are not robots"),
        ({"robots": ["seg1"], "ncc": "ca"}, "reserved"),
        ({"robots": ["seg1", "seg2"], "revoked": ["seg2", "seg9"]}, "\\['seg2'\\] revoked"),
        ({"robots": ["seg1"], "operators": ["op1"], "revoked": ["op1"]}, "\\['op1'\\] revoked"),
    ],
)
def test_bad_inputs_are_config_errors(kw: dict[str, Any], why: str) -> None:
    with pytest.raises(ConfigError, match=why):
        acl.build_access_control(M, **kw)
    with pytest.raises(ConfigError, match="mission id"):
        acl.build_access_control("bad mission", robots=["seg1"])


class _Node(BaseModel):
    model_config = ConfigDict(extra="allow")
    zenoh: ZenohConfig


def test_toml_form_loads_through_the_config_layer(tmp_path: Path) -> None:
    p = policy(relays=["seg2"])
    text = acl.to_toml(p)
    assert tomllib.loads(text) == {"zenoh": {"access_control": p}}
    node = tmp_path / "seg1.toml"
    node.write_text('[zenoh]\nmode = "router"\nmulticast = false\n\n' + text)
    # A [zenoh] table followed by the generated [zenoh.access_control] tables is one valid config.
    loaded = cfgmod.load(_Node, node)
    assert loaded.zenoh.access_control == p
    build_zenoh_config(loaded.zenoh)
