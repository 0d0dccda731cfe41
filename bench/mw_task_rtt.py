"""Task submit → accepted round trip to a TaskServer in another process (target: median ≤ 2 ms).

Typed: ``TaskClient.submit`` (declare the status subscriber, encode the TaskRequest, query, the server's
worker thread decodes and accepts, reply TaskAck, decode) until it returns the handle.
Baseline: a plain ``session.get`` with a same-size payload to a plain queryable in the same far process
that replies same-size bytes from its callback. Blocks alternate (ABBA) so noise lands on both.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from bench._mesh import (
    MISSION,
    RAW_QUERY,
    ROBOT,
    BenchChild,
    median,
    percentile,
    quiet_gc,
    router_cfg,
    task_ack,
    task_request,
    verdict,
)
from sarmesh.errors import SarmeshError
from sarmesh.middleware.session import Session
from sarmesh.middleware.tasks import TaskClient
from sarmesh.procs import endpoint, free_port
from sarmesh.schemas.codec import encode
from sarmesh.schemas.tasks import GotoParams

TARGET_MEDIAN_MS = 2.0
BLOCKS = 12
ROUNDS = 50


def _time(op: Callable[[], None], rounds: int) -> list[float]:
    out: list[float] = []
    for _ in range(rounds):
        t0 = time.perf_counter_ns()
        op()
        out.append((time.perf_counter_ns() - t0) / 1e6)
    return out


def main() -> None:
    port = free_port()
    params = GotoParams(x_m=1.0, y_m=2.0)
    # Same sizes as what submit sends and the server replies (ids as long as new_task_id makes).
    raw_request = encode(task_request(ROBOT, "goto-0123456789ab"))
    raw_reply_size = len(encode(task_ack(ROBOT, "goto-0123456789ab")))
    with BenchChild("tasks", ["tasks", "--listen", endpoint(port)]) as server:
        server.wait_for("ready")
        with Session(router_cfg(endpoint(free_port()), [endpoint(port)]), MISSION) as session:
            client = TaskClient(session, "bench", ack_timeout_s=2.0)

            def typed() -> None:
                client.submit(ROBOT, params).close()

            def raw() -> None:
                replies = list(session.zenoh.get(RAW_QUERY, payload=raw_request, timeout=2.0))
                if not replies or replies[0].ok is None:
                    raise SarmeshError("raw query got no reply")

            # The first queries may race the queryables' route declarations: retry until both answer.
            deadline = time.monotonic() + 10.0
            while True:
                try:
                    typed()
                    raw()
                    break
                except SarmeshError:
                    if time.monotonic() > deadline:
                        raise
            for _ in range(20):
                typed()
                raw()

            t_ms: list[float] = []
            r_ms: list[float] = []
            t_start = time.monotonic()
            for b in range(BLOCKS):
                order = (typed, raw) if b % 4 in (0, 3) else (raw, typed)
                for op in order:
                    with quiet_gc():
                        (t_ms if op is typed else r_ms).extend(_time(op, ROUNDS))
            elapsed = time.monotonic() - t_start

    t_med, r_med = median(t_ms), median(r_ms)
    print(f"request {len(raw_request)} B, reply {raw_reply_size} B, {BLOCKS} blocks x {ROUNDS} (ABBA), {elapsed:.1f} s")
    print(
        f"TaskClient.submit -> accepted: median {t_med:6.3f} ms  p99 {percentile(t_ms, 0.99):6.3f} ms  (n={len(t_ms)})"
    )
    print(
        f"raw session.get -> reply:      median {r_med:6.3f} ms  p99 {percentile(r_ms, 0.99):6.3f} ms  (n={len(r_ms)})"
    )
    print(f"ratio of medians submit/raw: {t_med / r_med:.2f}x")
    print(verdict(t_med <= TARGET_MEDIAN_MS, f"submit median {t_med:.3f} ms, target <= {TARGET_MEDIAN_MS} ms"))


if __name__ == "__main__":
    main()
