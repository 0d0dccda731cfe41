"""MAVLink link: COMMAND_LONG → COMMAND_ACK round trip and sustained telemetry, against the copter simulator.

The simulator runs in its own process on loopback. Baselines measured in the same run:

- a raw UDP echo round trip to another process (the floor any request/reply over loopback pays);
- a bare pymavlink round trip (pack COMMAND_LONG, send, parse until the ACK) without the link's threads.

Telemetry: six messages requested at a rate with SET_MESSAGE_INTERVAL; the benchmark reports messages
received per second against the rate requested, and the link's CPU time as a share of one core.
"""

from __future__ import annotations

import select
import signal
import socket
import statistics
import subprocess
import sys
import time
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sarmesh.agents.drone.codec import MavCmd
from sarmesh.agents.drone.link import MavlinkLink

_ECHO = """
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
while True:
    data, addr = s.recvfrom(2048)
    s.sendto(data, addr)
"""

_STREAMS = (33, 32, 30, 1, 74, 147)  # GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE, SYS_STATUS, VFR_HUD, BATTERY


def _spawn(cmd: list[str]) -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], 20.0)
    line = proc.stdout.readline() if ready else ""
    if not line:
        proc.kill()
        raise SystemExit(f"child did not start: {cmd}")
    return proc, line.strip()


def _stop(proc: subprocess.Popen[str]) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)
    if proc.stdout is not None:
        proc.stdout.close()


def _summary(samples_s: list[float]) -> tuple[float, float]:
    ordered = sorted(samples_s)
    p99 = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]
    return statistics.median(ordered) * 1e6, p99 * 1e6


def _udp_echo_rtts(port: int, n: int) -> list[float]:
    out = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(2.0)
        payload = bytes(41)  # the size of a MAVLink 2 COMMAND_LONG
        for _ in range(n):
            t0 = time.perf_counter()
            s.sendto(payload, ("127.0.0.1", port))
            s.recvfrom(2048)
            out.append(time.perf_counter() - t0)
    return out


def _bare_pymavlink_rtts(port: int, n: int) -> list[float]:
    out = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(2.0)
        mav: Any = mavlink2.MAVLink(None, srcSystem=254, srcComponent=190)
        parser: Any = mavlink2.MAVLink(None)
        for i in range(n):
            msg = mav.command_long_encode(1, 1, MavCmd.SET_MESSAGE_INTERVAL, 0, 2, -1, 0, 0, 0, 0, 0)
            t0 = time.perf_counter()
            s.sendto(bytes(msg.pack(mav)), ("127.0.0.1", port))
            got = False
            while not got:
                data, _ = s.recvfrom(4096)
                for m in parser.parse_buffer(data) or []:
                    got = got or (m.get_type() == "COMMAND_ACK" and m.command == MavCmd.SET_MESSAGE_INTERVAL)
            out.append(time.perf_counter() - t0)
            if i == 0:
                out.clear()  # the first one also registers us as a peer
    return out


def _telemetry(link: MavlinkLink, rate_hz: float, seconds: float) -> tuple[float, float, float]:
    for mid in _STREAMS:
        link.set_message_interval(mid, rate_hz)
    time.sleep(1.0)  # let the new rates settle before measuring
    rx0, cpu0, t0 = link.stats.packets_rx, time.process_time(), time.perf_counter()
    time.sleep(seconds)
    rx1, cpu1, t1 = link.stats.packets_rx, time.process_time(), time.perf_counter()
    requested = rate_hz * len(_STREAMS)
    got = (rx1 - rx0) / (t1 - t0)
    return requested, got, (cpu1 - cpu0) / (t1 - t0)


def main() -> None:
    n = 400
    echo, line = _spawn([sys.executable, "-c", _ECHO])
    sim, sim_line = _spawn(
        [sys.executable, "-m", "sarmesh.agents.drone.sim", "--port", "0", "--gps-lock-s", "0.2", "--loop-hz", "400"]
    )
    try:
        echo_port = int(line)
        sim_port = int(sim_line.split("udp=")[1].split()[0].rsplit(":", 1)[1])
        udp = _summary(_udp_echo_rtts(echo_port, n))
        bare = _summary(_bare_pymavlink_rtts(sim_port, n))
        with MavlinkLink(f"udp://127.0.0.1:{sim_port}", streams_hz={}) as link:
            link.wait_connected(10)
            rtts = []
            for _ in range(n + 1):
                t0 = time.perf_counter()
                link.command_long(MavCmd.SET_MESSAGE_INTERVAL, (2, -1))
                rtts.append(time.perf_counter() - t0)
            cmd = _summary(rtts[1:])
            print(f"raw UDP echo RTT (process to process):     median {udp[0]:7.1f} us   p99 {udp[1]:7.1f} us")
            print(f"bare pymavlink COMMAND_LONG->ACK RTT:       median {bare[0]:7.1f} us   p99 {bare[1]:7.1f} us")
            print(f"MavlinkLink.command_long ->ACK RTT:         median {cmd[0]:7.1f} us   p99 {cmd[1]:7.1f} us")
            print(f"ratio link / raw UDP echo (median):         {cmd[0] / udp[0]:.1f}x")
            print(f"ratio link / bare pymavlink (median):       {cmd[0] / bare[0]:.2f}x")
            for rate in (10.0, 50.0, 200.0):
                requested, got, cpu = _telemetry(link, rate, 3.0)
                print(
                    f"telemetry {len(_STREAMS)} msgs x {rate:5.0f} Hz: requested {requested:6.0f}/s  "
                    f"received {got:7.1f}/s  ratio {got / requested:.2f}  link CPU {cpu * 100:5.1f} % of a core"
                )
            stats = link.stats
            print(f"link counters: malformed {stats.malformed}, foreign {stats.foreign_system}, rx {stats.packets_rx}")
    finally:
        _stop(sim)
        _stop(echo)


if __name__ == "__main__":
    main()
