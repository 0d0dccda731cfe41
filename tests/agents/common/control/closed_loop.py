"""Closed loop on explicit time: controller → 0x413 bytes → simulated base → status bytes → odometry."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from sarmesh.agents.common.control.odometry import DifferentialOdometry
from sarmesh.agents.common.control.pose import Point, Pose2D
from sarmesh.agents.segway import codec
from sarmesh.agents.segway.sim import BaseParams, PowerbaseSim

CONTROL_DT_S = 0.02  # 50 Hz


@dataclass
class Run:
    sim: PowerbaseSim
    estimate: Pose2D
    elapsed_s: float
    finished: bool
    track: list[Point] = field(default_factory=list)
    commands: list[tuple[float, float]] = field(default_factory=list)

    @property
    def truth(self) -> Point:
        return (self.sim.x_m, self.sim.y_m)


def run_closed_loop(
    controller: Callable[[Pose2D, float], tuple[float, float, bool]],
    t_max_s: float = 120.0,
    params: BaseParams | None = None,
    use_base_yaw: bool = True,
) -> Run:
    """Step ``controller(pose, dt) -> (linear, angular, done)`` at 50 Hz against a simulated RMP."""
    p = params or BaseParams(initial_counts=(10**7,) * 4)
    sim = PowerbaseSim(p)
    asm = codec.StatusCycleAssembler()
    odo = DifferentialOdometry(p.track_width_m)
    sim.on_frame(0x413, codec.encode_config(codec.ConfigCommand.RESET_INTEGRATORS, 0x0F), 0.0)
    t = 0.0
    pose = odo.pose
    run = Run(sim, pose, 0.0, False, [(0.0, 0.0)])
    while t < t_max_s:
        for _ in range(2):
            t += 0.01
            for aid, data in sim.poll(t + 1e-9):
                if aid not in codec.STATUS_CYCLE_IDS:
                    continue
                msg = codec.decode_frame(aid, data)
                cycle = asm.feed(msg)  # type: ignore[arg-type]
                if cycle is not None:
                    yaw = cycle.body_displacement.yaw_enu_rad if use_base_yaw else None
                    pose = odo.update(cycle.wheel_displacement.left_m, cycle.wheel_displacement.right_m, yaw)
        linear, angular, done = controller(pose, CONTROL_DT_S)
        if done:
            run.finished = True
            break
        run.commands.append((linear, angular))
        sim.on_frame(0x413, codec.encode_motion(linear, angular), t)
        run.track.append((sim.x_m, sim.y_m))
    run.estimate, run.elapsed_s = pose, t
    return run
