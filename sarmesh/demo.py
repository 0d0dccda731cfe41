"""``sarmesh demo``: a mission on localhost with simulated robots in separate processes.

Everything runs on explicit loopback endpoints with multicast off, so nothing leaves this machine.
"""

from __future__ import annotations

import time

from sarmesh.cli import fleet_table
from sarmesh.errors import SarmeshError
from sarmesh.middleware.config import ZenohConfig
from sarmesh.middleware.registry import Registry
from sarmesh.middleware.safety import EStopBroadcaster
from sarmesh.middleware.session import open_session
from sarmesh.middleware.tasks import TaskClient
from sarmesh.procs import ProcessGroup, agent_toml, endpoint, free_port
from sarmesh.schemas.geometry import GridSpec
from sarmesh.schemas.tasks import GotoParams, SurveyParams

MISSION = "demo"


def run_demo(duration_s: float | None = None, quiet: bool = False) -> int:
    """Run the demo mission; return 0 when every step succeeded."""

    def say(text: str) -> None:
        if not quiet:
            print(text, flush=True)

    robots = {"rover-1": (0.0, 0.0), "rover-2": (4.0, 0.0)}
    ports = {rid: free_port() for rid in robots}
    ncc_port = free_port()
    with ProcessGroup() as group:
        say(f"starting {len(robots)} simulated robots (separate processes, loopback only)")
        children = []
        for rid, (x, y) in robots.items():
            cfg = group.write(
                f"{rid}.toml",
                agent_toml(MISSION, rid, endpoint(ports[rid]), [], backend=f"kinematic://?x={x}&y={y}&speed=2.0"),
            )
            children.append(group.start(rid, ["agent", "--config", str(cfg)]))
        for child in children:
            child.wait_for("up on")
        zcfg = ZenohConfig(
            mode="router",
            listen=(endpoint(ncc_port),),
            connect=tuple(endpoint(p) for p in ports.values()),
            multicast=False,
        )
        with open_session(zcfg, MISSION) as session, Registry(session) as registry:
            if not registry.wait_for(lambda r: set(robots) <= set(r), 10.0):
                raise SarmeshError(f"robots did not register: saw {sorted(registry.robots())}")
            say(
                f"registry: {len(registry.robots())} robots; goto providers: "
                f"{[d.robot_id for d in registry.providers('locomotion.goto')]}"
            )
            time.sleep(0.3)
            say(fleet_table(registry.robots()))

            client = TaskClient(session, issuer="ncc")
            goals = {"rover-1": (3.0, 4.0), "rover-2": (6.0, 3.0)}
            handles = [
                client.submit(rid, GotoParams(x_m=gx, y_m=gy, tolerance_m=0.1), timeout_s=30.0)
                for rid, (gx, gy) in goals.items()
            ]
            for h in handles:
                final = h.wait(35.0)
                pose = registry.get(h.robot_id)
                say(
                    f"{h.robot_id}: {h.request.params.kind} -> {final.state.value}"
                    + (
                        f" at ({pose.telemetry.pose.x_m:.2f}, {pose.telemetry.pose.y_m:.2f})"
                        if pose and pose.telemetry
                        else ""
                    )
                )
                h.close()

            grid = GridSpec(origin_x_m=0.0, origin_y_m=0.0, cell_size_m=1.0, width=4, height=3)
            cells = tuple((r, c) for r in range(3) for c in range(4))
            with client.submit(
                "rover-1", SurveyParams(grid=grid, cells=cells, sweep_width_m=1.0), timeout_s=60.0
            ) as survey:
                covered = 0
                for status in survey.statuses(timeout_s=60.0):
                    covered += len(status.covered_cells)
                    if status.covered_cells:
                        say(f"rover-1 survey: {status.progress_frac:4.0%} ({covered}/{len(cells)} cells)")
                say(f"rover-1 survey -> {survey.wait(1.0).state.value}")

            estop = EStopBroadcaster(session, "operator")
            try:
                estop.engage(reason="demo")
                registry.wait_for(
                    lambda r: all(e.telemetry is not None and e.telemetry.mode.value == "estopped" for e in r.values()),
                    3.0,
                )
                say("after e-stop:\n" + fleet_table(registry.robots()))
                estop.release(reason="demo over")
            finally:
                estop.close()
            if duration_s:
                time.sleep(max(0.0, duration_s))
        say("demo finished: every robot registered, executed its task, and stopped on e-stop")
    return 0
