"""Join latency (agent session open → observer Registry JOINED; target ≤ 0.5 s median) and leave detection
(SIGSTOP'd agent → LEFT; target ≤ lease + 0.5 s), plus SIGKILL and clean shutdown.

Each agent is ``sarmesh agent`` (kinematic robot) in a fresh process, stamping the wall clock right
before and after its session opens; the observer (router, as the NCC runs) stamps the wall clock when
the Registry's listener gets the event (same machine, same clock). Baseline, same run and interleaved:
a process that opens the same kind of session and declares one plain liveliness token, seen by a plain
liveliness subscriber (no descriptor fetch).
"""

from __future__ import annotations

import signal
import threading
import time
from dataclasses import dataclass, field

import zenoh

from bench._mesh import MISSION, BenchChild, median, percentile, router_cfg, verdict
from sarmesh.agents.common.runtime import AgentConfig
from sarmesh.middleware import config as cfgmod
from sarmesh.middleware.registry import FleetEvent, FleetEventKind, Registry
from sarmesh.middleware.session import Session
from sarmesh.procs import ProcessGroup, agent_toml, endpoint, free_port

TARGET_JOIN_S = 0.5
LEAVE_SLACK_S = 0.5
TRIALS = 10  # of each kind (agent, token), interleaved
#: How each trial ends: the first two freeze, the next two are killed, the rest shut down cleanly.
ENDINGS = ("stop", "stop", "kill", "kill") + ("term",) * (TRIALS - 4)
TOKEN_PREFIX = "bench/token"


@dataclass
class Events:
    """Wall-clock times (s) at which the observer saw each id join and leave."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    joined: dict[str, float] = field(default_factory=dict)
    left: dict[str, float] = field(default_factory=dict)

    def record(self, table: dict[str, float], rid: str) -> None:
        now = time.time()
        with self.cond:
            table.setdefault(rid, now)
            self.cond.notify_all()

    def wait(self, table: dict[str, float], rid: str, timeout_s: float) -> float | None:
        with self.cond:
            self.cond.wait_for(lambda: rid in table, timeout_s)
            return table.get(rid)


@dataclass
class Trial:
    """One join (and its leave) as measured."""

    kind: str
    ending: str
    join_from_start_s: float | None = None
    join_from_open_s: float | None = None
    leave_s: float | None = None


def _run_trial(
    kind: str, i: int, ending: str, obs_ep: str, group: ProcessGroup, events: Events, lease_s: float
) -> Trial:
    rid = f"{kind}-{i}"
    listen = endpoint(free_port())
    if kind == "agent":
        cfg = group.write(f"{rid}.toml", agent_toml(MISSION, rid, listen, [obs_ep], backend="kinematic://"))
        argv = ["agent", "--config", str(cfg)]
    else:
        argv = ["token", "--listen", listen, "--connect", obs_ep, "--key", f"{TOKEN_PREFIX}/{rid}"]
    trial = Trial(kind, ending)
    with BenchChild(rid, argv) as child:
        t_start = child.stamp("open_start")
        t_open = child.stamp("open_done")
        child.wait_for("up ")
        seen = events.wait(events.joined, rid, 5.0)
        if seen is not None:
            trial.join_from_start_s = seen - t_start
            trial.join_from_open_s = seen - t_open
        sig = {"stop": signal.SIGSTOP, "kill": signal.SIGKILL, "term": signal.SIGTERM}[ending]
        t_sig = time.time()
        child.signal(sig)
        gone = events.wait(events.left, rid, lease_s + 5.0)
        if gone is not None:
            trial.leave_s = gone - t_sig
    return trial


def _summary(label: str, values: list[float | None]) -> str:
    got = [v for v in values if v is not None]
    missed = len(values) - len(got)
    if not got:
        return f"{label}: no events (missed {missed})"
    return (
        f"{label}: median {median(got) * 1000:7.1f} ms  p99 {percentile(got, 0.99) * 1000:7.1f} ms  "
        f"max {max(got) * 1000:7.1f} ms  (n={len(got)}, missed {missed})"
    )


def main() -> None:
    obs_ep = endpoint(free_port())
    events = Events()
    with ProcessGroup() as group, Session(router_cfg(obs_ep), MISSION) as session:
        # The lease the agents run with, read from the very config they load.
        probe = group.write("probe.toml", agent_toml(MISSION, "probe", obs_ep, [], backend="kinematic://"))
        lease_s = cfgmod.load(AgentConfig, probe).zenoh.lease_ms / 1000.0

        def on_fleet(ev: FleetEvent) -> None:
            if ev.kind == FleetEventKind.JOINED:
                events.record(events.joined, ev.robot_id)
            elif ev.kind == FleetEventKind.LEFT:
                events.record(events.left, ev.robot_id)

        def on_token(sample: zenoh.Sample) -> None:
            rid = str(sample.key_expr).rsplit("/", 1)[-1]
            table = events.joined if sample.kind == zenoh.SampleKind.PUT else events.left
            events.record(table, rid)

        with Registry(session) as registry:
            registry.on_event(on_fleet)
            token_sub = session.zenoh.liveliness().declare_subscriber(f"{TOKEN_PREFIX}/*", on_token, history=True)
            session.own(token_sub)
            trials: list[Trial] = []
            t0 = time.monotonic()
            for i, ending in enumerate(ENDINGS):
                order = ("agent", "token") if i % 2 == 0 else ("token", "agent")
                for kind in order:
                    trials.append(_run_trial(kind, i, ending, obs_ep, group, events, lease_s))
            elapsed = time.monotonic() - t0

    def pick(kind: str, ending: str | None = None) -> list[Trial]:
        return [t for t in trials if t.kind == kind and (ending is None or t.ending == ending)]

    print(f"{TRIALS} agent + {TRIALS} token trials interleaved, lease {lease_s * 1000:.0f} ms, {elapsed:.1f} s")
    agent_join = [t.join_from_start_s for t in pick("agent")]
    token_join = [t.join_from_start_s for t in pick("token")]
    print(_summary("join, agent (open start -> Registry JOINED) ", agent_join))
    print(_summary("join, agent (open done  -> Registry JOINED) ", [t.join_from_open_s for t in pick("agent")]))
    print(_summary("join, token (open start -> liveliness PUT)  ", token_join))
    print(_summary("join, token (open done  -> liveliness PUT)  ", [t.join_from_open_s for t in pick("token")]))
    for ending, what in (("stop", "SIGSTOP"), ("kill", "SIGKILL"), ("term", "SIGTERM")):
        print(_summary(f"leave, agent {what} -> Registry LEFT       ", [t.leave_s for t in pick("agent", ending)]))
        print(_summary(f"leave, token {what} -> liveliness DELETE   ", [t.leave_s for t in pick("token", ending)]))

    a_ok = [v for v in agent_join if v is not None]
    b_ok = [v for v in token_join if v is not None]
    if a_ok and b_ok:
        print(f"ratio of join medians agent/token: {median(a_ok) / median(b_ok):.2f}x")
    join_med = median(a_ok) if a_ok else float("inf")
    frozen = [t.leave_s for t in pick("agent", "stop")]
    worst_frozen = max((v if v is not None else float("inf")) for v in frozen)
    limit = lease_s + LEAVE_SLACK_S
    print(verdict(len(a_ok) == TRIALS and join_med <= TARGET_JOIN_S, f"join median {join_med:.3f} s, target <= 0.5 s"))
    print(verdict(worst_frozen <= limit, f"frozen leave worst {worst_frozen:.3f} s, target <= {limit:.1f} s"))


if __name__ == "__main__":
    main()
