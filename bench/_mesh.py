"""Shared pieces of the middleware benchmarks: loopback configs, child processes, statistics.

Run as ``python -m bench._mesh <role> ...`` it is the far end of a benchmark, in its own process:

- ``echo``: typed telemetry echo (``sarmesh/ping/...`` → ``sarmesh/pong/...``) and a raw bytes echo;
- ``tasks``: a TaskServer whose task finishes at once, and a plain queryable replying pre-encoded bytes;
- ``sink``: a validating telemetry subscriber and a raw one that count, with a stats queryable;
- ``agent``: ``sarmesh agent`` with wall-clock stamps printed around the session open;
- ``token``: a session that declares one plain liveliness token, stamps printed the same way.

Every role listens as a router on an explicit loopback endpoint, multicast off, prints ``ready`` (or
``up``) once declared, and runs until SIGTERM.
"""

from __future__ import annotations

import argparse
import gc
import json
import signal
import statistics
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import zenoh

from sarmesh.errors import SarmeshError
from sarmesh.middleware import keys
from sarmesh.middleware.config import ZenohConfig
from sarmesh.middleware.session import Session
from sarmesh.middleware.stats import DROPS
from sarmesh.procs import Child
from sarmesh.schemas.codec import encode
from sarmesh.schemas.geometry import Pose, Twist
from sarmesh.schemas.robot import Health, Mode, Telemetry
from sarmesh.schemas.tasks import GotoParams, TaskAck, TaskRequest, TaskState

ROOT = Path(__file__).resolve().parent.parent
MISSION = "bench"
ROBOT = "r1"
#: Echo keys: two missions so the echo can republish the same robot's message through the real helpers
#: (key robot id = payload robot id) without hearing its own publication.
PING_MISSION, PONG_MISSION = "ping", "pong"
RAW_PING, RAW_PONG = "bench/raw/ping", "bench/raw/pong"
RAW_QUERY = "bench/raw/query"
RAW_TPUT = "bench/raw/tput"
SINK_STATS = "bench/sink/stats"
#: Seq numbers start here so every message encodes to the same size (msgpack uint32).
SEQ0 = 100_000


def router_cfg(listen: str, connect: Sequence[str] = (), lease_ms: int = 3000) -> ZenohConfig:
    """The project's robot/NCC config on loopback: router mode, one explicit endpoint, no multicast."""
    return ZenohConfig(mode="router", listen=(listen,), connect=tuple(connect), multicast=False, lease_ms=lease_ms)


def telemetry(robot_id: str, seq: int) -> Telemetry:
    """A realistic Telemetry message (about 330 bytes encoded)."""
    return Telemetry(
        robot_id=robot_id,
        seq=seq,
        stamp_ms=1_765_000_000_000 + seq,
        pose=Pose(x_m=3.5, y_m=-1.25, z_m=0.0, yaw_rad=1.5708),
        twist=Twist(vx_mps=0.0, vy_mps=0.8, yaw_rate_radps=0.0),
        battery_frac=0.82,
        mode=Mode.EXECUTING,
        health=Health.OK,
        current_task_id="survey-7",
    )


def task_request(robot_id: str, task_id: str) -> TaskRequest:
    """A goto request like the one TaskClient.submit sends (for sizing the raw baseline)."""
    return TaskRequest(
        task_id=task_id,
        robot_id=robot_id,
        issuer="bench",
        stamp_ms=1_765_000_000_000,
        timeout_s=600.0,
        params=GotoParams(x_m=1.0, y_m=2.0),
    )


def task_ack(robot_id: str, task_id: str) -> TaskAck:
    """The accepted ack a TaskServer replies with."""
    return TaskAck(task_id=task_id, robot_id=robot_id, accepted=True, state=TaskState.ACCEPTED)


# --- statistics ----------------------------------------------------------------------------------
def percentile(values: Sequence[float], q: float) -> float:
    """The ``q``-quantile (0..1) by nearest rank."""
    ordered = sorted(values)
    if not ordered:
        raise ValueError("no values")
    idx = min(len(ordered) - 1, max(0, round(q * (len(ordered) - 1))))
    return ordered[idx]


def median(values: Sequence[float]) -> float:
    """The median."""
    return float(statistics.median(values))


def verdict(ok: bool, text: str) -> str:
    """The closing line every benchmark prints."""
    return f"{'PASS' if ok else 'FAIL'}: {text}"


@contextmanager
def quiet_gc() -> Iterator[None]:
    """Collect before a timed block so one side does not pay for the other's garbage."""
    gc.collect()
    yield


# --- child processes -----------------------------------------------------------------------------
class BenchChild(Child):
    """``python -m bench._mesh <argv>``: a :class:`sarmesh.procs.Child` that also reads printed stamps."""

    def __init__(self, name: str, argv: Sequence[str]) -> None:
        super().__init__(name, argv, module="bench._mesh", cwd=ROOT)

    def stamp(self, prefix: str, timeout_s: float = 20.0) -> float:
        """The wall-clock time (s) printed as ``<prefix> <time>``."""
        line = self.wait_for(prefix + " ", timeout_s)
        return float(line[line.index(prefix + " ") :].split()[1])

    def signal(self, sig: int) -> None:
        """Send ``sig`` to the child."""
        self.kill(sig)


def wait_until(probe: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Call ``probe`` (which itself waits briefly) until it is true; raise if ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while not probe():
        if time.monotonic() > deadline:
            raise SarmeshError(f"timed out after {timeout_s:g} s waiting for {what}")


# --- child roles ---------------------------------------------------------------------------------
def _stop_event() -> threading.Event:
    stop = threading.Event()

    def handler(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def _serve_until_stopped(stop: threading.Event) -> None:
    print("ready", flush=True)
    while not stop.wait(0.5):
        pass


def role_echo(listen: str) -> None:
    """Echo typed telemetry ping → pong through the middleware helpers, and raw bytes through plain Zenoh."""
    from sarmesh.middleware.telemetry import TelemetryPublisher

    stop = _stop_event()
    with Session(router_cfg(listen), PONG_MISSION) as session:
        pong = TelemetryPublisher(session, ROBOT)

        def on_typed(msg: Telemetry, key: str) -> None:
            pong.publish(msg)

        session.subscribe(keys.telemetry(PING_MISSION, ROBOT), Telemetry, on_typed)
        raw_pub = session.publisher(RAW_PONG, drop_when_congested=True)

        def on_raw(sample: zenoh.Sample) -> None:
            raw_pub.put(sample.payload.to_bytes())

        session.own(session.zenoh.declare_subscriber(RAW_PING, on_raw))
        try:
            _serve_until_stopped(stop)
        finally:
            pong.close()


def role_tasks(listen: str) -> None:
    """A TaskServer whose goto succeeds at once, and a plain queryable replying a same-size ack."""
    from sarmesh.middleware.tasks import ConcurrencyPolicy, TaskContext, TaskKind, TaskServer

    def done(ctx: TaskContext) -> None:
        return None

    stop = _stop_event()
    raw_reply = encode(task_ack(ROBOT, "goto-0123456789ab"))
    with Session(router_cfg(listen), MISSION) as session:

        def on_query(query: zenoh.Query) -> None:
            query.reply(RAW_QUERY, raw_reply)

        session.own(session.zenoh.declare_queryable(RAW_QUERY, on_query))
        kinds = {"locomotion.goto": TaskKind(handler=done, policy=ConcurrencyPolicy.PARALLEL)}
        with TaskServer(session, ROBOT, kinds):
            _serve_until_stopped(stop)


class _Counter:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.n = 0
        self.first = 0.0
        self.last = 0.0

    def hit(self) -> None:
        now = time.monotonic()
        with self.lock:
            if self.n == 0:
                self.first = now
            self.n += 1
            self.last = now

    def take(self) -> dict[str, float]:
        with self.lock:
            out = {"n": self.n, "first": self.first, "last": self.last}
            self.n, self.first, self.last = 0, 0.0, 0.0
        return out


def role_sink(listen: str) -> None:
    """Count validated telemetry and raw bytes; ``bench/sink/stats`` replies the counts and resets them."""
    stop = _stop_event()
    typed, raw = _Counter(), _Counter()
    with Session(router_cfg(listen), MISSION) as session:

        def on_typed(msg: Telemetry, key: str) -> None:
            typed.hit()

        def on_raw(sample: zenoh.Sample) -> None:
            sample.payload.to_bytes()
            raw.hit()

        def on_stats(query: zenoh.Query) -> None:
            body = {"typed": typed.take(), "raw": raw.take(), "drops": DROPS.total()}
            query.reply(SINK_STATS, json.dumps(body).encode())

        session.subscribe(keys.telemetry(MISSION, ROBOT), Telemetry, on_typed)
        session.own(session.zenoh.declare_subscriber(RAW_TPUT, on_raw))
        session.own(session.zenoh.declare_queryable(SINK_STATS, on_stats))
        _serve_until_stopped(stop)


def role_agent(config: str) -> None:
    """``sarmesh agent``, printing ``open_start``/``open_done``/``up`` wall-clock stamps (s since epoch)."""
    from sarmesh.agents.common.runtime import AgentConfig, AgentRuntime
    from sarmesh.middleware import backends
    from sarmesh.middleware import config as cfgmod

    cfg = cfgmod.load(AgentConfig, config)
    agent = backends.resolve("agent", cfg.robot.type).from_config(cfg)
    stop = _stop_event()
    with agent:
        print(f"open_start {time.time():.6f}", flush=True)
        with Session(cfg.zenoh, cfg.mission.id) as session:
            print(f"open_done {time.time():.6f}", flush=True)
            runtime = AgentRuntime(
                agent, session, telemetry_hz=cfg.robot.telemetry_hz, endurance_s=cfg.robot.endurance_s
            )
            print(f"up {time.time():.6f}", flush=True)
            try:
                while not stop.wait(0.5):
                    pass
            finally:
                runtime.close()


def role_token(listen: str, connect: str, key: str) -> None:
    """Open a session like an agent's and declare one plain liveliness token; stamps as in ``agent``."""
    stop = _stop_event()
    print(f"open_start {time.time():.6f}", flush=True)
    with Session(router_cfg(listen, [connect]), MISSION) as session:
        print(f"open_done {time.time():.6f}", flush=True)
        token = session.zenoh.liveliness().declare_token(key)
        print(f"up {time.time():.6f}", flush=True)
        try:
            while not stop.wait(0.5):
                pass
        finally:
            token.undeclare()


def main(argv: Sequence[str] | None = None) -> int:
    """Run one far-end role (see the module docstring)."""
    p = argparse.ArgumentParser(prog="python -m bench._mesh")
    sub = p.add_subparsers(dest="role", required=True)
    for role in ("echo", "tasks", "sink"):
        sub.add_parser(role).add_argument("--listen", required=True)
    sub.add_parser("agent").add_argument("--config", required=True)
    tok = sub.add_parser("token")
    tok.add_argument("--listen", required=True)
    tok.add_argument("--connect", required=True)
    tok.add_argument("--key", required=True)
    args = p.parse_args(argv)
    if args.role == "echo":
        role_echo(args.listen)
    elif args.role == "tasks":
        role_tasks(args.listen)
    elif args.role == "sink":
        role_sink(args.listen)
    elif args.role == "agent":
        role_agent(args.config)
    else:
        role_token(args.listen, args.connect, args.key)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
