"""The Segway agent as deployed: CPU share of the agent process while it drives a survey through Zenoh,
and the p99 jitter of its 50 Hz control loop with and without CPU load.

CPU: ``sarmesh agent`` (a child process, router on loopback) on the RMP 400 simulator in its own
process (``socketcand://``); a survey is submitted over Zenoh from this process. Baselines from the
same run: the same agent idle (telemetry, 20 Hz resend, 2 × 100 Hz status decode, no driving), and the
simulator's own share. Target: driving < 15 % of one core. Process CPU from /proc/<pid>/stat.

Jitter: an in-process agent (``sim://``) drives a path; the control thread records how late each
tick woke (s). Unloaded vs. with one busy-looping process per core as load.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from bench._mesh import percentile, verdict
from sarmesh.middleware.config import ZenohConfig
from sarmesh.middleware.session import open_session
from sarmesh.middleware.tasks import TaskClient
from sarmesh.procs import ProcessGroup, agent_toml, endpoint, free_port
from sarmesh.schemas.geometry import GridSpec
from sarmesh.schemas.tasks import SurveyParams

TARGET_CPU = 0.15
WINDOW_S = 6.0
TICKS = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid`` (all threads)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS


def share(pids: list[int], seconds: float) -> list[float]:
    before = [cpu_s(p) for p in pids]
    t0 = time.monotonic()
    time.sleep(seconds)
    dt = time.monotonic() - t0
    return [(cpu_s(p) - b) / dt for p, b in zip(pids, before, strict=True)]


def start_sim() -> tuple[subprocess.Popen[str], int]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "sarmesh.agents.segway.sim", "--port", "0"], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None
    hello = json.loads(proc.stdout.readline())
    return proc, int(hello["port"])


def cpu_bench() -> bool:
    sim, sim_port = start_sim()
    mission = f"b{os.getpid()}"
    try:
        with ProcessGroup() as procs:
            port = free_port()
            backend = f"socketcand://127.0.0.1:{sim_port}/can0,can1"
            extra = "\n[agent]\nmax_linear_mps = 1.0\nsweep_width_m = 1.0\nmax_range_m = 100.0\n"
            cfg = procs.write(
                "segway.toml",
                agent_toml(mission, "seg-b", endpoint(port), [], robot_type="segway", backend=backend, extra=extra),
            )
            child = procs.start("seg-b", ["agent", "--config", str(cfg)])
            child.wait_for("up on", 30.0)
            zc = ZenohConfig(
                mode="router",
                listen=(endpoint(free_port()),),
                connect=(endpoint(port),),
                multicast=False,
                lease_ms=3000,
            )
            with open_session(zc, mission) as session:
                client = TaskClient(session, "bench")
                time.sleep(1.0)  # let the link settle after its connect burst
                idle_agent, idle_sim = share([child.proc.pid, sim.pid], WINDOW_S)
                grid = GridSpec(origin_x_m=0.0, origin_y_m=-4.0, cell_size_m=1.0, width=8, height=8)
                cells = tuple((r, c) for r in range(8) for c in range(8))
                params = SurveyParams(grid=grid, cells=cells, sweep_width_m=1.0, speed_mps=1.0)
                with client.submit("seg-b", params, timeout_s=120) as handle:
                    time.sleep(1.0)
                    drive_agent, drive_sim = share([child.proc.pid, sim.pid], WINDOW_S)
                    state = handle.state
                    progress = max((st.progress_frac for st in handle.statuses(0.0)), default=0.0)
                    handle.cancel()
                print(f"survey during the window: state {state.value}, progress {progress:.0%}")
    finally:
        sim.terminate()
        sim.wait(5.0)
        if sim.stdout is not None:
            sim.stdout.close()
    ok = drive_agent < TARGET_CPU
    print(f"agent CPU while driving a survey: {drive_agent:.1%} of one core (target < {TARGET_CPU:.0%})")
    print(f"baseline, same agent idle:        {idle_agent:.1%}   -> driving / idle = {drive_agent / idle_agent:.2f}x")
    print(
        f"simulator process (driving/idle): {drive_sim:.1%} / {idle_sim:.1%}   "
        f"-> agent / simulator = {drive_agent / max(drive_sim, 1e-9):.2f}x"
    )
    print(verdict(ok, f"segway agent CPU {drive_agent:.1%} < {TARGET_CPU:.0%}"))
    return ok


def burn() -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def jitter_run(load: bool) -> list[float]:
    from sarmesh.agents.segway.agent import SegwayAgent

    burners = [burn() for _ in range(os.cpu_count() or 1)] if load else []
    try:
        with SegwayAgent("jit", "sim://") as agent:
            ctl = agent.control_loop
            nav = agent.navigator([(4.0, 0.0), (4.0, 1.0), (0.0, 1.0), (0.0, 2.0), (4.0, 2.0)], agent.limits(1.0, 0.05))
            job = ctl.start(nav)
            job.done.wait(WINDOW_S)
            ctl.cancel(job)
            return list(ctl.lateness_s)
    finally:
        for b in burners:
            b.kill()
            b.wait()


def jitter_bench() -> None:
    quiet = jitter_run(load=False)
    loaded = jitter_run(load=True)
    for name, lat in (("unloaded", quiet), (f"loaded ({os.cpu_count()} busy procs)", loaded)):
        print(
            f"50 Hz control loop {name}: ticks {len(lat)}, lateness p50 {percentile(lat, 0.5) * 1e3:.2f} ms, "
            f"p99 {percentile(lat, 0.99) * 1e3:.2f} ms, max {max(lat) * 1e3:.2f} ms"
        )
    ratio = percentile(loaded, 0.99) / max(percentile(quiet, 0.99), 1e-6)
    print(
        f"loaded / unloaded p99 = {ratio:.1f}x; p99 under load as a fraction of the 20 ms period: "
        f"{percentile(loaded, 0.99) / 0.02:.0%}"
    )


def main() -> None:
    cpu_bench()
    jitter_bench()


if __name__ == "__main__":
    main()
