"""Mutual TLS and access control between real Zenoh routers in separate processes, on loopback.

The NCC is a session in the test process; robots are ``tests.security.node`` children. Certificates
come from :mod:`sarmesh.security.certs`, the policy from :mod:`sarmesh.security.acl`, and every
session goes through ``ZenohConfig`` → ``build_zenoh_config``.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh

from sarmesh.errors import KeyGrammarError
from sarmesh.middleware import keys
from sarmesh.middleware.config import TlsConfig, ZenohConfig
from sarmesh.middleware.registry import Registry
from sarmesh.middleware.safety import EStopBroadcaster
from sarmesh.middleware.session import Session, open_session
from sarmesh.middleware.tasks import TaskClient
from sarmesh.procs import Child, free_port
from sarmesh.schemas import GotoParams, Mode, TaskState
from sarmesh.security import acl, certs

ROOT = Path(__file__).resolve().parents[2]
ROBOTS = ("seg1", "seg2", "seg3")


@dataclass(frozen=True)
class Pki:
    mission: Path  # the mission CA and its certificates
    rogue: Path  # another CA that issued a certificate for "seg2"


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    base = tmp_path_factory.mktemp("pki")
    good, rogue = base / "mission", base / "rogue"
    certs.create_ca(good, "any")
    for r in ROBOTS:
        certs.issue(good, "robot", r, ips=["127.0.0.1"])
    certs.issue(good, "ncc", "ncc", ips=["127.0.0.1"])
    certs.create_ca(rogue, "any")
    certs.issue(rogue, "robot", "seg2", ips=["127.0.0.1"])
    return Pki(good, rogue)


def tls(node: str, directory: Path, root: Path | None = None) -> TlsConfig:
    return TlsConfig(
        root_ca_certificate=(root or directory) / certs.CA_CERT,
        certificate=directory / f"{node}.pem",
        private_key=directory / f"{node}.key",
        verify_name_on_connect=True,  # every cert has IP SAN 127.0.0.1; proves the SAN works too
    )


def zcfg(
    port: int | None,
    connect: tuple[int, ...] = (),
    *,
    tls_cfg: TlsConfig | None,
    access: dict[str, Any] | None = None,
    mode: str = "router",
) -> dict[str, Any]:
    return {
        "mode": mode,
        "listen": [f"tls/127.0.0.1:{port}"] if port else [],
        "connect": [f"tls/127.0.0.1:{p}" for p in connect],
        "multicast": False,
        "lease_ms": 2000,
        "tls": tls_cfg.model_dump(mode="json") if tls_cfg else None,
        "access_control": access,
    }


class Ncc:
    """The NCC side: records every sample of the mission in arrival order and acks robots' hellos."""

    def __init__(self, mission: str, cfg: dict[str, Any]) -> None:
        self.mission = mission
        self.session: Session = open_session(ZenohConfig.model_validate(cfg), mission)
        self.samples: list[tuple[str, bytes]] = []
        self._cond = threading.Condition()
        self._sub = self.session.zenoh.declare_subscriber(keys.mission_all(mission), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        key, body = str(sample.key_expr), sample.payload.to_bytes()
        with self._cond:
            self.samples.append((key, body))
            self._cond.notify_all()
        try:
            parsed = keys.parse(key)
        except KeyGrammarError:
            return
        if parsed.kind == "telemetry" and body == b"hello" and parsed.robot_id:
            self.session.zenoh.put(keys.detection_acks(self.mission, parsed.robot_id), b"ack")

    def wait(self, pred: Callable[[list[tuple[str, bytes]]], bool], timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: pred(self.samples), timeout_s)

    def keys_seen(self) -> set[str]:
        with self._cond:
            return {k for k, _ in self.samples}

    def link_identities(self) -> set[str]:
        return {str(link.auth_identifier) for link in self.session.zenoh.info.links()}

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


@pytest.fixture
def nodes() -> Iterator[Callable[[str, dict[str, Any]], Child]]:
    """Start ``tests.security.node`` children; every one is stopped when the test ends."""
    started: list[Child] = []

    def start(name: str, plan: dict[str, Any]) -> Child:
        child = Child(name, [json.dumps(plan)], module="tests.security.node", cwd=ROOT)
        started.append(child)
        return child

    try:
        yield start
    finally:
        for child in reversed(started):
            child.stop()


@pytest.fixture
def ncc_factory() -> Iterator[Callable[[str, dict[str, Any]], Ncc]]:
    opened: list[Ncc] = []

    def make(mission: str, cfg: dict[str, Any]) -> Ncc:
        n = Ncc(mission, cfg)
        opened.append(n)
        return n

    try:
        yield make
    finally:
        for n in reversed(opened):
            n.close()


def test_robot_and_ncc_exchange_over_mutual_tls(
    pki: Pki, mission: str, nodes: Callable[..., Child], ncc_factory: Callable[..., Ncc]
) -> None:
    port = free_port()
    ncc = ncc_factory(mission, zcfg(port, tls_cfg=tls("ncc", pki.mission)))
    robot = nodes(
        "seg1",
        {
            "mission": mission,
            "robot": "seg1",
            "zenoh": zcfg(free_port(), (port,), tls_cfg=tls("seg1", pki.mission)),
            "subscribe": [keys.estop(mission)],
        },
    )
    robot.wait_for("linked", 20)  # its hello reached the NCC and the NCC's ack came back
    assert ncc.wait(lambda s: (keys.telemetry(mission, "seg1"), b"hello") in s, 1.0)
    assert "seg1" in ncc.link_identities()  # the peer is authenticated by its certificate's CN
    ncc.session.zenoh.put(keys.estop(mission), b"halt")
    robot.wait_for(f"got {keys.estop(mission)} halt", 10)


def test_certificate_from_another_ca_never_links(
    pki: Pki, mission: str, nodes: Callable[..., Child], ncc_factory: Callable[..., Ncc]
) -> None:
    port = free_port()
    ncc = ncc_factory(mission, zcfg(port, tls_cfg=tls("ncc", pki.mission)))
    # The intruder trusts the mission CA (ca.pem is public) but its own cert, CN "seg2", is foreign.
    intruder = nodes(
        "intruder",
        {
            "mission": mission,
            "robot": "seg2",
            "zenoh": zcfg(free_port(), (port,), tls_cfg=tls("seg2", pki.rogue, root=pki.mission)),
        },
    )
    good = nodes(
        "seg1",
        {"mission": mission, "robot": "seg1", "zenoh": zcfg(free_port(), (port,), tls_cfg=tls("seg1", pki.mission))},
    )
    intruder.wait_for("open", 20)
    good.wait_for("linked", 20)
    # The intruder keeps retrying its TLS link and saying hello; nothing of it may arrive meanwhile.
    prefix = f"{keys.mission_all(mission)[:-2]}robots/seg2/"
    assert not ncc.wait(lambda s: any(k.startswith(prefix) for k, _ in s), 1.5)
    assert ncc.link_identities() == {"seg1"}
    assert "linked" not in intruder.output()


def test_client_without_a_mission_certificate_is_refused(
    pki: Pki, mission: str, nodes: Callable[..., Child], ncc_factory: Callable[..., Ncc]
) -> None:
    port = free_port()
    ncc_factory(mission, zcfg(port, tls_cfg=tls("ncc", pki.mission)))
    client = {"mission": mission, "zenoh": zcfg(None, (port,), tls_cfg=None, mode="client")}
    foreign = nodes(
        "foreign",
        {**client, "zenoh": zcfg(None, (port,), tls_cfg=tls("seg2", pki.rogue, root=pki.mission), mode="client")},
    )
    bare = nodes("bare", {**client, "root_ca_only": str(pki.mission / certs.CA_CERT)})
    good = nodes("good", {**client, "zenoh": zcfg(None, (port,), tls_cfg=tls("seg3", pki.mission), mode="client")})
    good.wait_for("open", 20)  # the same endpoint takes a client with a mission certificate
    for child in (foreign, bare):
        line = child.wait_for("refused", 20)
        assert "Unable to connect" in line
        assert child.proc.wait(10) == 3


@pytest.mark.parametrize("enforced", [True, False], ids=["acl", "no-acl-baseline"])
def test_access_control_limits_a_robot_to_its_own_prefix(
    pki: Pki, mission: str, nodes: Callable[..., Child], ncc_factory: Callable[..., Ncc], enforced: bool
) -> None:
    policy = acl.build_access_control(mission, ncc="ncc", robots=list(ROBOTS), operators=["op1"])
    access = policy if enforced else None
    port = free_port()
    ncc = ncc_factory(mission, zcfg(port, tls_cfg=tls("ncc", pki.mission), access=access))
    forged = [
        keys.telemetry(mission, "seg2"),  # another robot's prefix
        keys.detections(mission, "seg2", "victim"),
        keys.task_status(mission, "seg2", "t1"),
        keys.estop(mission),  # NCC / operators only
        keys.teleop(mission, "seg1"),  # even its own teleop comes from the NCC
        keys.assignment(mission, "seg1"),  # NCC only
        keys.map_layer(mission, "coverage"),
    ]
    control = keys.detections(mission, "seg1", "victim")
    robot = nodes(
        "seg1",
        {
            "mission": mission,
            "robot": "seg1",
            "zenoh": zcfg(free_port(), (port,), tls_cfg=tls("seg1", pki.mission), access=access),
            "subscribe": [keys.estop(mission)],
            "puts": [[k, "forged"] for k in forged] + [[control, "control"]],
        },
    )
    robot.wait_for("sent", 20)
    # One link, one priority, reliable: samples arrive in put order, so once the control (put last) is
    # here, every forged put that was going to arrive has arrived.
    assert ncc.wait(lambda s: (control, b"control") in s, 10)
    arrived = {k for k, body in ncc.samples if body == b"forged"}
    if enforced:
        assert arrived == set()
    else:
        assert arrived == set(forged)  # the baseline: without the policy the same puts do arrive
    ncc.session.zenoh.put(keys.estop(mission), b"halt")
    robot.wait_for(f"got {keys.estop(mission)} halt", 10)


@pytest.mark.parametrize("revoked", [True, False], ids=["revoked", "baseline"])
def test_a_revoked_robot_links_but_nothing_gets_through(
    pki: Pki, mission: str, nodes: Callable[..., Child], ncc_factory: Callable[..., Ncc], revoked: bool
) -> None:
    """seg2's certificate is still valid, so TLS links; out of the policy, nothing passes either way."""
    robots = ["seg1", "seg3"] if revoked else ["seg1", "seg2", "seg3"]
    policy = acl.build_access_control(mission, ncc="ncc", robots=robots, revoked=["seg2"] if revoked else [])
    port = free_port()
    ncc = ncc_factory(mission, zcfg(port, tls_cfg=tls("ncc", pki.mission), access=policy))
    ok = nodes(
        "seg1",
        {
            "mission": mission,
            "robot": "seg1",
            "zenoh": zcfg(free_port(), (port,), tls_cfg=tls("seg1", pki.mission), access=policy),
            "subscribe": [keys.estop(mission)],
        },
    )
    ok.wait_for("linked", 20)
    own = [keys.telemetry(mission, "seg2"), keys.detections(mission, "seg2", "victim")]
    gone = nodes(
        "seg2",
        {
            "mission": mission,
            "zenoh": zcfg(free_port(), (port,), tls_cfg=tls("seg2", pki.mission), access=policy),
            "subscribe": [keys.estop(mission)],
            "puts": [[k, "mine"] for k in own],
            "repeat_s": 4.0,
        },
    )
    gone.wait_for("sent", 20)
    deadline = time.monotonic() + 10
    while "seg2" not in ncc.link_identities() and time.monotonic() < deadline:
        time.sleep(0.05)  # links are no samples: poll
    assert "seg2" in ncc.link_identities(), "the TLS link is up either way"
    got = f"got {keys.estop(mission)} halt"

    def reached(child: Child) -> bool:
        return any(got in line for line in child.lines)

    # A subscription can reach the NCC after its link does: put until the permitted robots have it (2 s
    # of puts at least, so the other one has had every chance too).
    start = time.monotonic()
    while time.monotonic() - start < 10 and not (
        reached(ok) and (revoked or reached(gone)) and time.monotonic() - start >= 2
    ):
        ncc.session.zenoh.put(keys.estop(mission), b"halt")
        time.sleep(0.1)
    assert reached(ok)
    if revoked:
        assert not reached(gone)  # nothing reaches it
        assert not any(k in own for k in ncc.keys_seen())  # and nothing it kept sending arrived
    else:
        assert reached(gone)  # the baseline: the same node in the policy is reached
        assert ncc.wait(lambda s: {k for k, _ in s} >= set(own), 5)  # and heard


@pytest.mark.parametrize("trusted", [True, False], ids=["relay", "not-a-relay"])
def test_relayed_robot_needs_a_trusted_relay(
    pki: Pki, mission: str, nodes: Callable[..., Child], ncc_factory: Callable[..., Ncc], trusted: bool
) -> None:
    """seg3 reaches the NCC only through seg1's router: the NCC sees seg3's data on seg1's link."""
    policy = acl.build_access_control(mission, ncc="ncc", robots=list(ROBOTS), relays=["seg1"] if trusted else [])
    port, relay_port = free_port(), free_port()
    ncc = ncc_factory(mission, zcfg(port, tls_cfg=tls("ncc", pki.mission), access=policy))
    relay = nodes(
        "seg1",
        {
            "mission": mission,
            "robot": "seg1",
            "zenoh": zcfg(relay_port, (port,), tls_cfg=tls("seg1", pki.mission), access=policy),
        },
    )
    relay.wait_for("linked", 20)
    far = nodes(
        "seg3",
        {
            "mission": mission,
            "robot": "seg3",
            "tries": 8,  # about 3 s of hellos
            "zenoh": zcfg(free_port(), (relay_port,), tls_cfg=tls("seg3", pki.mission), access=policy),
        },
    )
    if trusted:
        far.wait_for("linked", 20)
        assert ncc.wait(lambda s: (keys.telemetry(mission, "seg3"), b"hello") in s, 1.0)
    else:
        far.wait_for("no link", 20)
        assert keys.telemetry(mission, "seg3") not in ncc.keys_seen()
    assert ncc.link_identities() == {"seg1"}


def test_the_fleet_protocol_works_under_the_policy(
    pki: Pki, mission: str, ncc_factory: Callable[..., Ncc], tmp_path: Path
) -> None:
    """A real ``sarmesh agent`` and the NCC's registry, task client and e-stop, all over mTLS + ACL."""
    policy = acl.build_access_control(mission, ncc="ncc", robots=list(ROBOTS))
    port, robot_port = free_port(), free_port()
    t = tls("seg1", pki.mission)
    conf = tmp_path / "seg1.toml"
    conf.write_text(
        f'[mission]\nid = "{mission}"\n\n'
        f'[zenoh]\nmode = "router"\nlisten = ["tls/127.0.0.1:{robot_port}"]\nconnect = ["tls/127.0.0.1:{port}"]\n'
        "multicast = false\nlease_ms = 2000\n\n"
        f'[zenoh.tls]\nroot_ca_certificate = "{t.root_ca_certificate}"\ncertificate = "{t.certificate}"\n'
        f'private_key = "{t.private_key}"\nverify_name_on_connect = true\n\n'
        '[robot]\nid = "seg1"\ntype = "kinematic"\nbackend = "kinematic://?x=0&y=0&speed=2"\n\n' + acl.to_toml(policy)
    )
    ncc = ncc_factory(mission, zcfg(port, tls_cfg=tls("ncc", pki.mission), access=policy))
    with Child("agent", ["agent", "--config", str(conf)], cwd=ROOT) as agent:
        agent.wait_for("up on", 30)
        registry = Registry(ncc.session)  # liveliness + descriptor query + telemetry
        estop = EStopBroadcaster(ncc.session, "ncc", repeat_s=0.5)
        try:
            assert registry.wait_for(lambda r: "seg1" in r and r["seg1"].telemetry is not None, 15)
            with TaskClient(ncc.session, "ncc").submit("seg1", GotoParams(x_m=1.0, y_m=0.0), timeout_s=30) as h:
                assert h.wait(35).state == TaskState.SUCCEEDED  # task query, ack reply, status puts
            estop.engage(reason="test")
            assert registry.wait_for(lambda r: (t := r["seg1"].telemetry) is not None and t.mode == Mode.ESTOPPED, 10)
        finally:
            estop.close()
            registry.close()
