"""Drone agent CPU share while flying a survey (target < 15 % of one core, to fit a Pi companion).

Three processes on loopback: the copter simulator (``sarmesh sim drone``, ArduCopter's default speeds),
the agent (``sarmesh agent``, MAVLink over UDP to the simulator, a Zenoh router) and this one (an
observer that tasks the drone and counts its telemetry). CPU time is read from ``/proc/<pid>/stat``
over the survey only. Baseline in the same run: the simulator process, which runs the vehicle model
and streams the same MAVLink telemetry the agent parses, i.e. the far end of the same traffic.
"""

from __future__ import annotations

import math
import os
import socket
import threading
import time
import uuid

from sarmesh.agents.common.control.coverage import coverage_fraction
from sarmesh.agents.drone.cli import DEFAULT_HOME
from sarmesh.middleware.config import ZenohConfig
from sarmesh.middleware.registry import Registry, RobotEntry
from sarmesh.middleware.session import open_session
from sarmesh.middleware.tasks import TaskClient
from sarmesh.middleware.telemetry import subscribe_telemetry
from sarmesh.procs import ProcessGroup, agent_toml, endpoint, free_port
from sarmesh.schemas import TaskState, Telemetry
from sarmesh.schemas.geometry import Polygon
from sarmesh.schemas.tasks import SurveyParams, TakeoffParams

ROBOT = "drone-bench"
TARGET_SHARE = 0.15
ALT_M = 10.0
HFOV_DEG = 69.0
_TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICK


def main() -> None:
    mission = f"b{uuid.uuid4().hex[:8]}"
    sim_port, zport = free_port(socket.SOCK_DGRAM), free_port()
    with ProcessGroup() as procs:
        sim = procs.start(
            "sim", ["sim", "drone", "--port", str(sim_port), "--gps-lock-s", "0.5", "--param", "RTL_LOIT_TIME=0"]
        )
        sim.wait_for("udp=", 20.0)
        extra = f"\n[agent]\ncamera_hfov_deg = {HFOV_DEG}\nsurvey_altitude_m = {ALT_M}\nconnect_timeout_s = 15.0\n"
        text = agent_toml(
            mission, ROBOT, endpoint(zport), [], robot_type="drone", backend=f"udp://127.0.0.1:{sim_port}", extra=extra
        )
        # The mission frame anchored at the simulator's home, so the polygon lies around the launch point.
        anchor = f"origin_lat_deg = {DEFAULT_HOME.lat_deg}\norigin_lon_deg = {DEFAULT_HOME.lon_deg}\n"
        cfg = procs.write("drone.toml", text.replace("\n[zenoh]", anchor + "\n[zenoh]", 1))
        agent = procs.start("agent", ["agent", "--config", str(cfg)])
        agent.wait_for("up on", 30.0)
        zcfg = ZenohConfig(mode="client", connect=(endpoint(zport),), multicast=False)
        with open_session(zcfg, mission) as session:
            registry = Registry(session)
            client = TaskClient(session, "bench")
            lock = threading.Lock()
            samples: list[Telemetry] = []

            def on_telemetry(t: Telemetry, key: str) -> None:
                with lock:
                    samples.append(t)

            sub = subscribe_telemetry(session, on_telemetry, ROBOT)
            try:

                def ready(r: dict[str, RobotEntry]) -> bool:
                    t = r[ROBOT].telemetry if ROBOT in r else None
                    return t is not None and t.faults == ()

                ok = registry.wait_for(ready, 30.0)
                if not ok:
                    raise SystemExit(f"drone never became ready:\n{agent.output()[-2000:]}")
                client.run(ROBOT, TakeoffParams(altitude_m=ALT_M), timeout_s=60)
                polygon = ((5.0, 5.0), (65.0, 5.0), (65.0, 35.0), (5.0, 35.0))
                params = SurveyParams(polygon=Polygon(vertices_m=polygon), sweep_width_m=100.0, altitude_m=ALT_M)
                with lock:
                    samples.clear()
                a0, s0, w0 = cpu_s(agent.proc.pid), cpu_s(sim.proc.pid), time.monotonic()
                final = client.run(ROBOT, params, timeout_s=120)
                a1, s1, w1 = cpu_s(agent.proc.pid), cpu_s(sim.proc.pid), time.monotonic()
            finally:
                sub.close()
                registry.close()
    with lock:
        track = [(t.pose.x_m, t.pose.y_m) for t in samples]
        n = len(samples)
    wall = w1 - w0
    agent_share, sim_share = (a1 - a0) / wall, (s1 - s0) / wall
    footprint = 2.0 * ALT_M * math.tan(math.radians(HFOV_DEG) / 2.0)
    frac = coverage_fraction(track, footprint, list(polygon))
    print(f"survey: {final.state.value} in {wall:.1f} s, 60 x 30 m at {ALT_M:g} m")
    print(f"telemetry received: {n / wall:.1f} Hz (10 Hz configured); coverage from telemetry track {frac:.1%}")
    print(f"agent CPU     : {agent_share:6.1%} of one core ({a1 - a0:.2f} s)")
    print(f"simulator CPU : {sim_share:6.1%} of one core ({s1 - s0:.2f} s)  [baseline]")
    ratio = agent_share / sim_share if sim_share > 0 else math.inf
    print(f"ratio agent / simulator: {ratio:.2f}x")
    verdict = "PASS" if final.state == TaskState.SUCCEEDED and agent_share < TARGET_SHARE else "FAIL"
    print(f"{verdict}: agent CPU {agent_share:.1%} {'<' if agent_share < TARGET_SHARE else '>='} {TARGET_SHARE:.0%}")


if __name__ == "__main__":
    main()
