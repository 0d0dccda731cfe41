"""Multi-host: three network namespaces in a line, A — B — C, joined by veth pairs the test creates.

A robot in A can only reach the robot in B; the operator in C can only reach B. Both robots run in
router mode (Zenoh 1.9+ peers never relay), so B forwards: the operator sees and tasks the robot in A
through B. Links are explicit endpoints on the namespaces' own veth pairs, so nothing reaches the host's
network. Root only (CI is root); the namespaces are removed at the end.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import uuid
from collections.abc import Iterator

import pytest

from sarmesh.procs import ProcessGroup

pytestmark = [pytest.mark.integration, pytest.mark.netns]

NEEDS = "needs root and iproute2 to create network namespaces"


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@pytest.fixture
def line() -> Iterator[dict[str, str]]:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip(NEEDS)
    tag = uuid.uuid4().hex[:6]
    ns = {k: f"sm{tag}{k}" for k in "abc"}
    made: list[str] = []
    try:
        for name in ns.values():
            _ip("netns", "add", name)
            made.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        # a0 <-> b0 on 10.77.1.0/24, b1 <-> c0 on 10.77.2.0/24
        _ip("link", "add", f"va{tag}", "netns", ns["a"], "type", "veth", "peer", f"vb{tag}", "netns", ns["b"])
        _ip("link", "add", f"wb{tag}", "netns", ns["b"], "type", "veth", "peer", f"wc{tag}", "netns", ns["c"])
        for n, dev, addr in (
            ("a", f"va{tag}", "10.77.1.1/24"),
            ("b", f"vb{tag}", "10.77.1.2/24"),
            ("b", f"wb{tag}", "10.77.2.2/24"),
            ("c", f"wc{tag}", "10.77.2.3/24"),
        ):
            _ip("-n", ns[n], "addr", "add", addr, "dev", dev)
            _ip("-n", ns[n], "link", "set", dev, "up")
        yield ns
    finally:
        for name in made:
            subprocess.run(["ip", "netns", "del", name], check=False, capture_output=True)


def _agent_toml(robot_id: str, listen: str, connect: str, x: float) -> str:
    return (
        '[mission]\nid = "relay"\n\n'
        f'[zenoh]\nmode = "router"\nlisten = ["{listen}"]\nconnect = [{connect}]\nmulticast = false\n'
        "lease_ms = 2000\nretry_max_ms = 300\n\n"
        f'[robot]\nid = "{robot_id}"\ntype = "kinematic"\nbackend = "kinematic://?x={x}&y=0&speed=2"\n'
    )


def test_router_in_the_middle_relays_between_namespaces(line: dict[str, str], procs: ProcessGroup) -> None:
    # Routed links by explicit endpoints: A dials B; the operator in C dials B. A and C share no link.
    a = procs.write("a.toml", _agent_toml("far-robot", "tcp/10.77.1.1:7447", '"tcp/10.77.1.2:7447"', 0.0))
    b = procs.write("b.toml", _agent_toml("relay-robot", "tcp/0.0.0.0:7447", "", 5.0))
    for ns, cfg, name in ((line["b"], b, "relay-robot"), (line["a"], a, "far-robot")):
        procs.start(name, ["agent", "--config", str(cfg)], prefix=["ip", "netns", "exec", ns])
    for child in procs.children:
        child.wait_for("up on", 30)
    # The operator in C reaches the far robot only through the relay robot's router.
    # The operator is a peer: a peer in the middle would not relay between two others, only a router does.
    peer = ["--mission", "relay", "--connect", "tcp/10.77.2.2:7447", "--set", "zenoh.mode=peer"]
    fleet = procs.start(
        "fleet", ["fleet", "--expect", "2", "--wait", "20", *peer], prefix=["ip", "netns", "exec", line["c"]]
    )
    assert fleet.proc.wait(60) == 0, fleet.output()
    out = fleet.output()
    assert "far-robot" in out and "relay-robot" in out, out
    task = procs.start(
        "task",
        ["task", "submit", "far-robot", "locomotion.goto", "x_m=1.0", "y_m=0.5", "--timeout", "30", *peer],
        prefix=["ip", "netns", "exec", line["c"]],
    )
    assert task.proc.wait(90) == 0, task.output()
    assert "succeeded" in task.output()
