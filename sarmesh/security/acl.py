"""The Zenoh ``access_control`` table of a mission, built from the key grammar (:mod:`sarmesh.middleware.keys`).

Every node (robots and NCC alike) loads the same table. Zenoh enforces it on each node separately, per
link, by the certificate CN of the node at the other end of the link: **ingress** rules say what that
neighbour may send to this node, **egress** rules what this node may send to it. Default: deny.

What a neighbour may *originate* (ingress). ``M`` = ``sarmesh/<mission>``, ``R`` = the neighbour's own
robot id, ``r`` = each robot of the mission; anything not listed (``delete``, keys outside ``M``) is denied:

| subject  | message                      | key expressions                                               |
|----------|------------------------------|---------------------------------------------------------------|
| robot R  | put                          | M/robots/R/telemetry, M/robots/R/tasks/*,                     |
|          |                              | M/detections/R/victim, M/detections/R/obstacle                |
| robot R  | declare_queryable, reply     | M/robots/R/descriptor, M/robots/R/tasks                       |
| robot R  | liveliness_token             | M/robots/R/alive                                              |
| NCC      | put                          | M/ncc/assignments/r, M/ncc/acks/r, M/ncc/map/*, M/estop,      |
|          |                              | M/robots/r/teleop                                             |
| NCC      | declare_queryable, reply     | M/ncc/map/*, M/ncc/assignments/*                              |
| NCC      | query (task commands)        | M/robots/r/tasks                                              |
| operator | put                          | M/estop, M/robots/r/teleop                                    |
| everyone | query (reads)                | M/robots/r/descriptor, M/ncc/map/*, M/ncc/assignments/*       |
| everyone | declare_subscriber           | M/**                                                          |
| everyone | declare_liveliness_subscriber, liveliness_query | M/robots/*/alive                           |

Egress to every mission node: every message type on ``M/**`` (what a node may *receive* is not
restricted inside the mission; confidentiality is TLS's job, integrity of origin the ingress rules').

So a robot cannot put under another robot's prefix, answer another robot's task queryable, declare
another robot's presence, command tasks, teleop or e-stop: its neighbours drop it on ingress. Zenoh
drops a denied message silently: the sender's put returns normally, a denied queryable is simply never
found (the query ends with no reply), a denied token never shows up. A node's own rules do not bind its
own applications (they act on links), so the guarantee is the receiving neighbours' ingress check.

Relays. A rule only knows the *last hop*: when robot C's traffic reaches the NCC through robot A, the
NCC sees it arrive on A's link. A robot that forwards for others must therefore be allowed what it
forwards: robots listed as ``relays`` get the union of every role's rights (they are trusted like the
NCC). With no relays every robot needs a direct link to the NCC.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any, Final

from sarmesh.errors import ConfigError, KeyGrammarError
from sarmesh.middleware import keys
from sarmesh.security.certs import validate_node_id

#: Every message type Zenoh 1.10 access control filters.
MESSAGES: Final = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
INGRESS: Final = ["ingress"]


def subject_id(role: str, node_id: str) -> str:
    """The ACL subject (and policy) id of one node."""
    return f"{role}:{node_id}"


def _rule(rule_id: str, messages: Iterable[str], flows: list[str], key_exprs: Iterable[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "messages": list(messages),
        "flows": list(flows),
        "permission": "allow",
        "key_exprs": list(dict.fromkeys(key_exprs)),
    }


def _unique_ids(ncc: str, robots: Sequence[str], operators: Sequence[str]) -> None:
    seen: dict[str, str] = {}
    for role, node_id in [("ncc", ncc), *(("robot", r) for r in robots), *(("operator", o) for o in operators)]:
        validate_node_id(node_id, role)
        if node_id in seen:
            # The CN is the only thing a rule can tell nodes apart by.
            raise ConfigError(f"id {node_id!r} is both {seen[node_id]} and {role}: every certificate CN must be unique")
        seen[node_id] = role


def build_access_control(
    mission: str,
    *,
    ncc: str = "ncc",
    robots: Sequence[str],
    operators: Sequence[str] = (),
    relays: Sequence[str] = (),
    revoked: Iterable[str] = (),
) -> dict[str, Any]:
    """The ``access_control`` dict (for ``ZenohConfig.access_control``) of one mission.

    ``ncc``, ``robots`` and ``operators`` are certificate CNs (node ids); ``relays`` is a subset of
    ``robots`` that may forward for others; ``revoked`` (:func:`sarmesh.security.certs.revoked`) may not
    appear among them: a node left out gets nothing through (default deny), and that is its revocation.
    Raise :class:`ConfigError` for a bad, duplicate or revoked id.
    """
    try:
        keys.validate_id(mission, "mission id")
    except KeyGrammarError as exc:
        raise ConfigError(str(exc)) from exc
    robots, operators, relays = list(robots), list(operators), list(relays)
    if not robots:
        raise ConfigError("a mission needs at least one robot")
    _unique_ids(ncc, robots, operators)
    banned = sorted(set(revoked) & {ncc, *robots, *operators})
    if banned:
        raise ConfigError(f"{banned} revoked: take them out of the mission (a replacement gets a new id)")
    strangers = [r for r in relays if r not in robots]
    if strangers:
        raise ConfigError(f"relays {strangers} are not robots of the mission")

    m = mission
    everything = keys.mission_all(m)
    reads = [*(keys.descriptor(m, r) for r in robots), keys.map_all(m), keys.assignments_all(m)]
    teleops = [keys.teleop(m, r) for r in robots]
    ncc_put = [
        *(keys.assignment(m, r) for r in robots),
        *(keys.detection_acks(m, r) for r in robots),
        keys.map_all(m),
        keys.estop(m),
        *teleops,
    ]
    ncc_serve = [keys.map_all(m), keys.assignments_all(m)]

    def robot_put(r: str) -> list[str]:
        return [
            keys.telemetry(m, r),
            keys.task_status_all(m, r),
            *(keys.detections(m, r, kind) for kind in keys.DETECTION_KINDS),
        ]

    def robot_serve(r: str) -> list[str]:
        return [keys.descriptor(m, r), keys.tasks(m, r)]

    rules = [
        _rule("egress", MESSAGES, ["egress"], [everything]),
        _rule("subscribe", ["declare_subscriber"], INGRESS, [everything]),
        _rule("watch-alive", ["declare_liveliness_subscriber", "liveliness_query"], INGRESS, [keys.alive_all(m)]),
        _rule("read", ["query"], INGRESS, reads),
        _rule("ncc-put", ["put"], INGRESS, ncc_put),
        _rule("ncc-serve", ["declare_queryable", "reply"], INGRESS, ncc_serve),
        _rule("ncc-command", ["query"], INGRESS, [keys.tasks(m, r) for r in robots]),
        _rule("operator-put", ["put"], INGRESS, [keys.estop(m), *teleops]),
    ]
    common = ["egress", "subscribe", "watch-alive", "read"]
    nid = subject_id("ncc", ncc)
    subjects = [{"id": nid, "cert_common_names": [ncc]}]
    policies = [{"id": nid, "subjects": [nid], "rules": [*common, "ncc-put", "ncc-serve", "ncc-command"]}]
    for r in robots:
        rules += [
            _rule(f"robot-put:{r}", ["put"], INGRESS, robot_put(r)),
            _rule(f"robot-serve:{r}", ["declare_queryable", "reply"], INGRESS, robot_serve(r)),
            _rule(f"robot-alive:{r}", ["liveliness_token"], INGRESS, [keys.alive(m, r)]),
        ]
    for r in robots:
        own = [f"robot-put:{r}", f"robot-serve:{r}", f"robot-alive:{r}"]
        if r in relays:
            # Forwarded traffic arrives on the relay's link, so the relay needs every origin's rights.
            own = [f"robot-{what}:{x}" for x in robots for what in ("put", "serve", "alive")]
            own += ["ncc-put", "ncc-serve", "ncc-command", "operator-put"]
        sid = subject_id("robot", r)
        subjects.append({"id": sid, "cert_common_names": [r]})
        policies.append({"id": sid, "subjects": [sid], "rules": [*common, *own]})
    for o in operators:
        sid = subject_id("operator", o)
        subjects.append({"id": sid, "cert_common_names": [o]})
        policies.append({"id": sid, "subjects": [sid], "rules": [*common, "operator-put"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise ConfigError(f"cannot write {value!r} as a TOML value")


def to_toml(acl: dict[str, Any], table: str = "zenoh.access_control") -> str:
    """``acl`` as TOML (a ``[zenoh.access_control]`` table with arrays of tables) to append to a node's config."""
    lines = [f"[{table}]"]
    lists: list[tuple[str, list[dict[str, Any]]]] = []
    for k, v in acl.items():
        if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            lists.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    for k, items in lists:
        for item in items:
            lines += ["", f"[[{table}.{k}]]", *(f"{ik} = {_toml_value(iv)}" for ik, iv in item.items())]
    return "\n".join(lines) + "\n"
