"""Telemetry throughput with validation (target ≥ 50,000 msg/s received and validated by one process).

Sender (this process): ``TelemetryPublisher.publish`` (encode + put, drop when congested) as fast as it
goes. Receiver (another process): the middleware's validating Subscription (decode + key check) counting
what it accepts; rate = accepted / (last − first arrival). Baseline: the same-size raw bytes through plain
Zenoh on the same two sessions, phases alternating. Also: encode+decode rate in one process.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

from bench._mesh import (
    MISSION,
    RAW_TPUT,
    ROBOT,
    SEQ0,
    SINK_STATS,
    BenchChild,
    median,
    quiet_gc,
    router_cfg,
    telemetry,
    verdict,
)
from sarmesh.errors import SarmeshError
from sarmesh.middleware.session import Session
from sarmesh.middleware.telemetry import TelemetryPublisher
from sarmesh.procs import endpoint, free_port
from sarmesh.schemas.codec import decode, encode
from sarmesh.schemas.robot import Telemetry

TARGET_MSG_S = 50_000
PHASE_S = 1.5
PHASES = 3  # of each kind, alternating
POOL = 1000


def _stats(session: Session) -> dict[str, Any]:
    replies = list(session.zenoh.get(SINK_STATS, timeout=2.0))
    for reply in replies:
        if reply.ok is not None:
            result: dict[str, Any] = json.loads(reply.ok.payload.to_bytes())
            return result
    raise SarmeshError("sink did not answer the stats query")


def _phase(session: Session, send: Callable[[int], None], which: str) -> tuple[float, float, int]:
    """Send for PHASE_S; return (sent msg/s, received msg/s, received count)."""
    _stats(session)  # reset the sink's counters
    sent = 0
    t0 = time.perf_counter()
    end = t0 + PHASE_S
    while True:
        # Check the clock every 64 sends: reading it each time would cost a visible share.
        for _ in range(64):
            send(sent % POOL)
            sent += 1
        if time.perf_counter() >= end:
            break
    sent_rate = sent / (time.perf_counter() - t0)
    time.sleep(0.3)  # let the pipeline drain before reading the counts
    got = _stats(session)[which]
    n = int(got["n"])
    span = float(got["last"]) - float(got["first"])
    recv_rate = (n - 1) / span if n > 1 and span > 0 else 0.0
    return sent_rate, recv_rate, n


def main() -> None:
    msgs = [telemetry(ROBOT, SEQ0 + i) for i in range(POOL)]
    payloads = [encode(m) for m in msgs]
    port = free_port()
    with BenchChild("sink", ["sink", "--listen", endpoint(port)]) as sink:
        sink.wait_for("ready")
        with Session(router_cfg(endpoint(free_port()), [endpoint(port)]), MISSION) as session:
            pub = TelemetryPublisher(session, ROBOT)
            raw_pub = session.publisher(RAW_TPUT, drop_when_congested=True)

            def send_typed(i: int) -> None:
                pub.publish(msgs[i])

            def send_raw(i: int) -> None:
                raw_pub.put(payloads[i])

            # Wait until the sink's subscriptions are routed here (a message gets through each path).
            deadline = time.monotonic() + 10.0
            while True:
                send_typed(0)
                send_raw(0)
                time.sleep(0.05)
                try:
                    got = _stats(session)
                except SarmeshError:  # the stats queryable's route may not be here yet either
                    got = {}
                if got and got["typed"]["n"] and got["raw"]["n"]:
                    break
                if time.monotonic() > deadline:
                    raise SarmeshError("sink never received the warm-up messages")
            results: dict[str, list[tuple[float, float, int]]] = {"typed": [], "raw": []}
            for p in range(PHASES):
                order = ("typed", "raw") if p % 2 == 0 else ("raw", "typed")
                for which in order:
                    with quiet_gc():
                        send = send_typed if which == "typed" else send_raw
                        results[which].append(_phase(session, send, which))
            drops = _stats(session)["drops"]
            pub.close()

    reps = 20_000
    t0 = time.perf_counter()
    for i in range(reps):
        decode(Telemetry, encode(msgs[i % POOL]), "k")
    codec_rate = reps / (time.perf_counter() - t0)

    def med(which: str, col: int) -> float:
        return median([r[col] for r in results[which]])

    t_rx, r_rx = med("typed", 1), med("raw", 1)
    print(f"payload {len(payloads[0])} B, {PHASES} phases of {PHASE_S} s each kind (alternating)")
    for which in ("typed", "raw"):
        per = ", ".join(f"{r[1]:,.0f}" for r in results[which])
        print(
            f"{which:5s}: sent {med(which, 0):9,.0f} msg/s  received {med(which, 1):9,.0f} msg/s (median; phases {per})"
        )
    print(f"sink drops (decode/check failures): {drops}")
    print(f"in-process encode+decode: {codec_rate:,.0f} msg/s ({1e6 / codec_rate:.1f} us per message)")
    print(f"ratio typed/raw received: {t_rx / r_rx:.2f}x")
    print(verdict(t_rx >= TARGET_MSG_S, f"validated telemetry {t_rx:,.0f} msg/s, target >= {TARGET_MSG_S:,} msg/s"))


if __name__ == "__main__":
    main()
