"""50 Hz control-loop jitter (p99) and the CPU share of a process driving the simulated RMP 400.

Jitter: the control block (odometry + pure pursuit) on a deadline-scheduled 50 Hz loop, against a
bare ``time.sleep(0.02)`` loop doing nothing, same run. CPU: a process driving over loopback socketcand
through ``SegwayLink`` at 50 Hz, against a bare python-can socketcand client just receiving the same
frames; the simulator runs in its own process and is reported separately.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time

from sarmesh.agents.common.control.odometry import DifferentialOdometry
from sarmesh.agents.common.control.pose import Pose2D
from sarmesh.agents.common.control.pure_pursuit import PurePursuit

PERIOD_S = 0.02


def percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def sleep_loop(seconds: float) -> list[float]:
    periods = []
    last = time.perf_counter()
    end = last + seconds
    while last < end:
        time.sleep(PERIOD_S)
        now = time.perf_counter()
        periods.append(now - last)
        last = now
    return periods


def control_loop(seconds: float) -> list[float]:
    odo = DifferentialOdometry(0.7)
    pp = PurePursuit([(50.0, 0.0), (50.0, 50.0)])
    wake = []
    start = time.perf_counter()
    deadline = start
    left = right = 0.0
    while deadline - start < seconds:
        deadline += PERIOD_S
        delay = deadline - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        wake.append(time.perf_counter() - deadline)
        left += 0.01
        right += 0.011
        pose = odo.update(left, right)
        pp.step(Pose2D(pose.x_m, pose.y_m, pose.yaw_rad), PERIOD_S)
    return wake


def proc_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def drive_cpu(url: str, seconds: float) -> tuple[float, float, int, list[float]]:
    from sarmesh.agents.segway.link import LinkConfig, SegwayLink

    with SegwayLink(url, LinkConfig()) as link:
        side = 2.0
        square = [(side, 0.0), (side, side), (0.0, side), (0.0, 0.0)] * 20
        pp = PurePursuit(square)
        odo = DifferentialOdometry(0.7)
        c0, t0 = time.process_time(), time.perf_counter()
        deadline = t0
        wake: list[float] = []
        while deadline - t0 < seconds:
            deadline += PERIOD_S
            delay = deadline - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            wake.append(time.perf_counter() - deadline)
            o = link.odometry()
            pose = odo.update(o.left_m, o.right_m, o.yaw_rad)
            cmd = pp.step(pose, PERIOD_S)
            link.command(cmd.linear_mps, cmd.angular_radps)
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        driven = link.odometry().fore_aft_m
        frames = link.stats().frames_rx
    return cpu / wall, driven, frames, wake


def raw_cpu(host: str, port: int, seconds: float) -> float:
    import can

    buses = [can.Bus(interface="socketcand", channel=ch, host=host, port=port) for ch in ("can0", "can1")]
    try:
        for b in buses:  # a client's first frame starts the stream (see socketcand_server)
            b.send(can.Message(arbitration_id=0x413, data=bytes(8), is_extended_id=False))
        c0, t0 = time.process_time(), time.perf_counter()
        n = 0
        while time.perf_counter() - t0 < seconds:
            for b in buses:
                while b.recv(timeout=0.0) is not None:
                    n += 1
            time.sleep(0.002)
        return (time.process_time() - c0) / (time.perf_counter() - t0)
    finally:
        for b in buses:
            b.shutdown()


def main() -> None:
    secs = float(os.environ.get("BENCH_SECONDS", "5"))
    base: list[float] = []
    ours: list[float] = []
    for _ in range(5):  # interleaved chunks so both loops see the same machine noise
        base += [abs(p - PERIOD_S) for p in sleep_loop(secs / 5)]
        ours += control_loop(secs / 5)
    print(
        f"50 Hz jitter, control block, deadline loop: p50 {statistics.median(ours) * 1e3:.3f} ms  "
        f"p99 {percentile(ours, 0.99) * 1e3:.3f} ms  max {max(ours) * 1e3:.3f} ms"
    )
    print(
        f"50 Hz jitter, bare time.sleep(0.02) loop:    p50 {statistics.median(base) * 1e3:.3f} ms  "
        f"p99 {percentile(base, 0.99) * 1e3:.3f} ms  max {max(base) * 1e3:.3f} ms"
    )
    print(f"ratio p99 ours/baseline: {percentile(ours, 0.99) / max(percentile(base, 0.99), 1e-9):.2f}")

    sim = subprocess.Popen(
        [sys.executable, "-m", "sarmesh.agents.segway.sim", "--port", "0", "--bases", "2"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert sim.stdout is not None
        hello = json.loads(sim.stdout.readline())
        host, port = hello["host"], hello["port"]
        sim_c0, sim_t0 = proc_cpu_s(sim.pid), time.perf_counter()
        share, driven, frames, wake = drive_cpu(f"socketcand://{host}:{port}/can0,can1", 2 * secs)
        sim_share = (proc_cpu_s(sim.pid) - sim_c0) / (time.perf_counter() - sim_t0)
        raw = raw_cpu(host, port, 2 * secs)
    finally:
        sim.terminate()
        sim.wait(timeout=10)
    print(
        f"CPU, driving RMP 400 at 50 Hz via SegwayLink: {share * 100:.1f} % of one core "
        f"({driven:.1f} m driven, {frames} frames)"
    )
    print(
        f"50 Hz jitter while driving through the link (rx/tx threads busy): p99 {percentile(wake, 0.99) * 1e3:.3f} ms"
    )
    print(f"CPU, bare python-can socketcand client receiving the same frames: {raw * 100:.1f} %")
    print(f"CPU, simulator process (2 bases, 100 Hz cycles): {sim_share * 100:.1f} %")
    print(
        f"ratio CPU ours/bare client: {share / max(raw, 1e-9):.2f}   target < 15 %: "
        f"{'met' if share < 0.15 else 'NOT met'}"
    )


if __name__ == "__main__":
    main()
