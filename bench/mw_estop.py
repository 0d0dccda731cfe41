"""E-stop latency: engage → the robot's telemetry shows it stopped and latched (DESIGN: ≤ 100 ms).

A kinematic agent in its own process drives at 1.5 m/s publishing telemetry at 100 Hz. We engage the
e-stop and time until the first telemetry sample with mode ``estopped`` and zero velocity. Baseline,
same run: the time until the first telemetry sample of any kind after the same instant, i.e. the
observation floor set by the 100 Hz telemetry (both instants fall just after a sample, so the floor is
about one period: a stop seen in the first sample after engage shows as ≈ 1.0×).
"""

from __future__ import annotations

import statistics
import threading
import time

from sarmesh.middleware.config import ZenohConfig
from sarmesh.middleware.safety import EStopBroadcaster
from sarmesh.middleware.session import open_session
from sarmesh.middleware.telemetry import subscribe_telemetry
from sarmesh.procs import ProcessGroup, agent_toml, endpoint, free_port
from sarmesh.schemas.robot import Mode, Telemetry
from sarmesh.schemas.tasks import VelocityParams

TRIALS = 15
TARGET_S = 0.100


def main() -> None:
    port, mine = free_port(), free_port()
    with ProcessGroup() as group:
        cfg = group.write(
            "r.toml",
            agent_toml("bench", "rover-1", endpoint(port), [], backend="kinematic://?speed=2").replace(
                'backend = "kinematic://?speed=2"\n', 'backend = "kinematic://?speed=2"\ntelemetry_hz = 100\n'
            ),
        )
        group.start("rover-1", ["agent", "--config", str(cfg)]).wait_for("up on", 30)
        zcfg = ZenohConfig(listen=(endpoint(mine),), connect=(endpoint(port),), multicast=False)
        with open_session(zcfg, "bench") as session:
            cond = threading.Condition()
            latest: list[tuple[float, Telemetry]] = []

            def on_tel(t: Telemetry, key: str) -> None:
                with cond:
                    latest.append((time.perf_counter(), t))
                    cond.notify_all()

            subscribe_telemetry(session, on_tel, "rover-1")
            from sarmesh.middleware.tasks import TaskClient

            client = TaskClient(session, "bench")
            estop = EStopBroadcaster(session, "bench", repeat_s=30.0)

            def first_after(t0: float, stopped: bool = False) -> float:
                with cond:
                    ok = cond.wait_for(
                        lambda: any(
                            ts >= t0 and (not stopped or (t.mode == Mode.ESTOPPED and t.twist.vx_mps == 0.0))
                            for ts, t in latest
                        ),
                        5.0,
                    )
                    if not ok:
                        raise TimeoutError("no matching telemetry")
                    return next(
                        ts
                        for ts, t in latest
                        if ts >= t0 and (not stopped or (t.mode == Mode.ESTOPPED and t.twist.vx_mps == 0.0))
                    )

            with cond:
                cond.wait_for(lambda: bool(latest), 10.0)
            stops, floors = [], []
            for _ in range(TRIALS):
                estop.release()
                with cond:
                    cond.wait_for(lambda: latest[-1][1].mode != Mode.ESTOPPED, 5.0)
                handle = client.submit("rover-1", VelocityParams(linear_mps=1.5, angular_radps=0.0, duration_s=5.0))
                with cond:
                    cond.wait_for(lambda: latest[-1][1].twist.vx_mps > 1.0 or latest[-1][1].twist.vy_mps > 1.0, 5.0)
                t0 = time.perf_counter()
                floors.append(first_after(t0) - t0)
                t1 = time.perf_counter()
                estop.engage(reason="bench")
                stops.append(first_after(t1, stopped=True) - t1)
                handle.close()
            estop.release()
            estop.close()
    med, worst = statistics.median(stops), max(stops)
    floor = statistics.median(floors)
    print(
        f"e-stop engage -> telemetry stopped+latched: median {med * 1e3:6.1f} ms  max {worst * 1e3:6.1f} ms"
        f"  (n={TRIALS})"
    )
    print(f"baseline: next telemetry sample at 100 Hz:   median {floor * 1e3:6.1f} ms")
    print(f"ratio of medians stop/floor: {med / floor:.2f}x")
    print(f"{'PASS' if worst <= TARGET_S else 'FAIL'}: worst e-stop {worst * 1e3:.1f} ms, target <= 100 ms")


if __name__ == "__main__":
    main()
