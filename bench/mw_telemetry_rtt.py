"""Typed telemetry round trip between two processes vs raw Zenoh bytes of the same size (target ≤ 1.3×).

Typed: TelemetryPublisher.publish (encode + put) → echo process's validating Subscription (decode +
key check) → TelemetryPublisher.publish back → our Subscription (decode + check) → handler.
Raw: the same payload bytes through plain ``declare_publisher``/``declare_subscriber`` on the same two
sessions. Blocks alternate typed/raw (ABBA) so machine noise lands on both.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable

import zenoh

from bench._mesh import (
    PING_MISSION,
    PONG_MISSION,
    RAW_PING,
    RAW_PONG,
    ROBOT,
    SEQ0,
    BenchChild,
    median,
    percentile,
    quiet_gc,
    router_cfg,
    telemetry,
    verdict,
    wait_until,
)
from sarmesh.middleware import keys
from sarmesh.middleware.session import Session
from sarmesh.middleware.telemetry import TelemetryPublisher
from sarmesh.procs import endpoint, free_port
from sarmesh.schemas.codec import decode, encode
from sarmesh.schemas.robot import Telemetry

TARGET_RATIO = 1.3
BLOCKS = 16
ROUNDS = 250
TIMEOUT_S = 1.0


def _round_trips(send: Callable[[int], None], replies: queue.SimpleQueue[int], seqs: range) -> tuple[list[float], int]:
    """Time ``send(seq)`` → the matching reply, in µs; returns (samples, lost)."""
    out: list[float] = []
    lost = 0
    for seq in seqs:
        t0 = time.perf_counter_ns()
        send(seq)
        try:
            while replies.get(timeout=TIMEOUT_S) != seq:
                pass  # a late reply to an earlier, timed-out round
        except queue.Empty:
            lost += 1
            continue
        out.append((time.perf_counter_ns() - t0) / 1000.0)
    return out, lost


def main() -> None:
    port = free_port()
    n = BLOCKS * ROUNDS
    typed_msgs = [telemetry(ROBOT, SEQ0 + i) for i in range(n + 200)]
    raw_payloads = [encode(m) for m in typed_msgs]
    sizes = {len(p) for p in raw_payloads}
    with BenchChild("echo", ["echo", "--listen", endpoint(port)]) as echo:
        echo.wait_for("ready")
        with Session(router_cfg(endpoint(free_port()), [endpoint(port)]), PING_MISSION) as session:
            typed_q: queue.SimpleQueue[int] = queue.SimpleQueue()
            raw_q: queue.SimpleQueue[int] = queue.SimpleQueue()
            ping = TelemetryPublisher(session, ROBOT)

            def on_typed(msg: Telemetry, key: str) -> None:
                typed_q.put(msg.seq)

            def on_raw(sample: zenoh.Sample) -> None:
                data = sample.payload.to_bytes()
                # A dict lookup (sub-µs) instead of parsing, so the raw side pays no codec cost.
                raw_q.put(raw_index[data])

            raw_index = {p: SEQ0 + i for i, p in enumerate(raw_payloads)}
            session.subscribe(keys.telemetry(PONG_MISSION, ROBOT), Telemetry, on_typed)
            session.own(session.zenoh.declare_subscriber(RAW_PONG, on_raw))
            raw_pub = session.publisher(RAW_PING, drop_when_congested=True)

            def send_typed(seq: int) -> None:
                ping.publish(typed_msgs[seq - SEQ0])

            def send_raw(seq: int) -> None:
                raw_pub.put(raw_payloads[seq - SEQ0])

            # Routes settle after the declarations travel; warm up both paths until each answers.
            warm = iter(range(SEQ0 + n, SEQ0 + n + 200))

            def answered(send: Callable[[int], None], q: queue.SimpleQueue[int]) -> bool:
                seq = next(warm)
                send(seq)
                try:
                    return q.get(timeout=0.1) == seq
                except queue.Empty:
                    return False

            wait_until(lambda: answered(send_typed, typed_q), 10.0, "typed echo")
            wait_until(lambda: answered(send_raw, raw_q), 10.0, "raw echo")
            for _ in range(50):
                answered(send_typed, typed_q)
                answered(send_raw, raw_q)

            typed: list[float] = []
            raw: list[float] = []
            lost_t = lost_r = 0
            t_start = time.monotonic()
            for b in range(BLOCKS):
                seqs = range(SEQ0 + b * ROUNDS, SEQ0 + (b + 1) * ROUNDS)
                order = ("typed", "raw") if b % 4 in (0, 3) else ("raw", "typed")
                for which in order:
                    with quiet_gc():
                        if which == "typed":
                            s, lost = _round_trips(send_typed, typed_q, seqs)
                            typed += s
                            lost_t += lost
                        else:
                            s, lost = _round_trips(send_raw, raw_q, seqs)
                            raw += s
                            lost_r += lost
            elapsed = time.monotonic() - t_start
            ping.close()

    # In-process cost of what the typed path adds per round trip: 2 × (encode + decode).
    m = typed_msgs[0]
    reps = 5000
    t0 = time.perf_counter_ns()
    for _ in range(reps):
        decode(Telemetry, encode(m))
    codec_us = 2 * (time.perf_counter_ns() - t0) / reps / 1000.0

    t_med, r_med = median(typed), median(raw)
    ratio = t_med / r_med
    print(f"payload {sorted(sizes)} B, {BLOCKS} blocks x {ROUNDS} rounds each (ABBA), {elapsed:.1f} s")
    for label, vals, med, lost in (("typed telemetry", typed, t_med, lost_t), ("raw bytes", raw, r_med, lost_r)):
        p99 = percentile(vals, 0.99)
        print(f"{label + ' RTT:':21s}median {med:8.1f} us  p99 {p99:8.1f} us  (n={len(vals)}, lost {lost})")
    print(f"typed - raw median: {t_med - r_med:.1f} us; in-process 2x(encode+decode): {codec_us:.1f} us")
    print(
        f"ratio of medians typed/raw: {ratio:.2f}x (p99 ratio {percentile(typed, 0.99) / percentile(raw, 0.99):.2f}x)"
    )
    print(verdict(ratio <= TARGET_RATIO, f"typed/raw median ratio {ratio:.2f}x, target <= {TARGET_RATIO}x"))


if __name__ == "__main__":
    main()
