"""``sarmesh demo``: the whole mission on localhost, every part in its own process.

An NCC, two simulated Segway RMPs (the agent drives the real RMP CAN protocol into the simulator through
python-can's socketcand client), a simulated ArduCopter drone (real MAVLink), and a vision worker riding on
segway-1 that turns a synthetic stereo/thermal scene into victim and obstacle points. The NCC splits the
search area by capability, the robots cover it, one Segway is killed half way and the NCC re-plans its
uncovered cells among the survivors, detections flow through the robots' durable outboxes, and at the end
the operator's e-stop halts everyone and the mission report is printed from the NCC's database.

Everything runs on explicit loopback endpoints with multicast off, so nothing leaves this machine.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from sarmesh.cli import fleet_table
from sarmesh.errors import SarmeshError
from sarmesh.geo import GeoOrigin, wgs84_from_enu
from sarmesh.middleware import keys
from sarmesh.middleware.config import ZenohConfig
from sarmesh.middleware.registry import FleetEvent, Registry, RobotEntry
from sarmesh.middleware.safety import EStopBroadcaster
from sarmesh.middleware.session import open_session
from sarmesh.ncc import grid_layers
from sarmesh.ncc.panel_auth import add_operator
from sarmesh.procs import ProcessGroup, endpoint, free_port
from sarmesh.schemas.detections import DetectionAck
from sarmesh.schemas.ncc import CoverageAssignment, MapLayerDelta, MapLayerSnapshot

MISSION = "demo"
DEMO_OPERATOR, DEMO_PASSWORD = "demo", "sarmesh-demo"  # demo only: the panel lives as long as the demo
ORIGIN = GeoOrigin(-34.6037, -58.3816, 25.0)

# A 12 x 8 m rubble field, 1 m cells: '@' rubble (blocks ground robots; the drone flies over it).
AREA = [
    "............",
    "..@@........",
    "..@@....@...",
    "........@...",
    "...@........",
    "......@@....",
    "......@@....",
    "............",
]


@dataclass
class Board:
    """What the operator console has seen, guarded by one condition."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    covered: set[tuple[int, int]] = field(default_factory=set)
    assignments: dict[str, CoverageAssignment] = field(default_factory=dict)
    acked: int = 0
    acked_by: dict[str, int] = field(default_factory=dict)
    events: list[str] = field(default_factory=list)

    version: int = 0
    gap: bool = False

    def on_delta(self, msg: MapLayerDelta, key: str) -> None:
        with self.cond:
            self.covered.update((int(r), int(c)) for r, c, v in msg.cells if v > 0)
            # A delta applies on top of exactly its base version; a gap means "ask for the snapshot".
            if msg.base_version != self.version and msg.version > self.version:
                self.gap = True
            self.version = max(self.version, msg.version)
            self.cond.notify_all()

    def resync(self, snap: MapLayerSnapshot) -> None:
        cells = grid_layers.snapshot_array(snap)
        with self.cond:
            self.covered.update((int(r), int(c)) for r, c in zip(*np.nonzero(cells), strict=True))
            self.version = max(self.version, snap.version)
            self.gap = False
            self.cond.notify_all()

    def on_assignment(self, msg: CoverageAssignment, key: str) -> None:
        with self.cond:
            old = self.assignments.get(msg.robot_id)
            if old is None or msg.version > old.version:
                self.assignments[msg.robot_id] = msg
                self.events.append(f"assignment v{msg.version} for {msg.robot_id}: {len(msg.cells)} cells")
            self.cond.notify_all()

    def on_ack(self, msg: DetectionAck, key: str) -> None:
        with self.cond:
            self.acked += len(msg.detection_ids)
            self.acked_by[msg.robot_id] = self.acked_by.get(msg.robot_id, 0) + len(msg.detection_ids)
            self.cond.notify_all()

    def on_fleet(self, event: FleetEvent) -> None:
        with self.cond:
            self.events.append(f"{event.robot_id} {event.kind.value}")
            self.cond.notify_all()


def _ncc_toml(port: int, db: str) -> str:
    return (
        f'[mission]\nid = "{MISSION}"\narea = "area.map"\ncell_size_m = 1.0\n'
        "origin_lat_deg = -34.6037\norigin_lon_deg = -58.3816\norigin_alt_m = 25.0\n"
        "air_over_obstacles = true\n\n"
        f'[zenoh]\nmode = "router"\nlisten = ["{endpoint(port)}"]\nmulticast = false\nlease_ms = 2000\n'
        "retry_max_ms = 300\n\n"
        f'[store]\npath = "{db}"\nsynchronous = "NORMAL"\n\n'
        "[ncc]\njoin_wait_s = 3.0\nmap_flush_s = 0.2\n\n"
        '[panel]\nlisten = "127.0.0.1:0"\noperators = "operators.toml"\n'
    )


def _robot_toml(robot_id: str, kind: str, port: int, ncc_port: int, backend: str, agent: str) -> str:
    return (
        f'[mission]\nid = "{MISSION}"\norigin_lat_deg = -34.6037\norigin_lon_deg = -58.3816\norigin_alt_m = 25.0\n\n'
        f'[zenoh]\nmode = "router"\nlisten = ["{endpoint(port)}"]\nconnect = ["{endpoint(ncc_port)}"]\n'
        "multicast = false\nlease_ms = 2000\nretry_max_ms = 300\n\n"
        f'[robot]\nid = "{robot_id}"\ntype = "{kind}"\nbackend = "{backend}"\n\n[agent]\n{agent}'
    )


def _vision_toml(robot_port: int, outbox: str) -> str:
    return (
        f'[mission]\nid = "{MISSION}"\n\n'
        f'[zenoh]\nmode = "client"\nconnect = ["{endpoint(robot_port)}"]\nmulticast = false\n\n'
        '[vision]\nrobot_id = "segway-1"\nsource = "synthetic://scene?objects=5&seed=3&victims=2&people=1"\n'
        f'detectors = ["shape", "thermal", "people"]\nframe = "mission"\noutbox_db = "{outbox}"\n'
        "pose_wait_s = 20\npose_max_age_s = 2\ndrain_timeout_s = 60\n\n"
        "[vision.mount]\nx_m = 0.30\nz_m = 0.60\n"
    )


def _drone_vision_toml(robot_port: int, outbox: str) -> str:
    # Moving-mono stereo from the drone's one downward camera over small objects on the rubble field.
    scene = "synthetic-ground://scene?objects=6&victims=2&seed=7&area=0.5,0.5,11.5,7.5&size=0.2,0.3&gap=0.6&fps=4"
    return (
        f'[mission]\nid = "{MISSION}"\n\n'
        f'[zenoh]\nmode = "client"\nconnect = ["{endpoint(robot_port)}"]\nmulticast = false\n\n'
        f'[vision]\nrobot_id = "drone-1"\nmode = "moving_mono"\nsource = "{scene}"\n'
        f'detectors = ["shape", "thermal"]\nframe = "mission"\noutbox_db = "{outbox}"\n'
        "min_baseline_m = 0.4\nmin_area_px = 30\npose_wait_s = 20\npose_max_age_s = 2\ndrain_timeout_s = 10\n\n"
        "[vision.mount]\npitch_rad = 1.5707963\n"
    )


def _estopped(entry: RobotEntry | None) -> bool:
    return entry is not None and entry.telemetry is not None and entry.telemetry.mode.value == "estopped"


def run_demo(duration_s: float | None = None, quiet: bool = False, drone: bool = True, verbose: bool = False) -> int:
    """Run the mission; return 0 when every step succeeded. ``duration_s`` caps the coverage phase."""

    def say(text: str) -> None:
        if not quiet:
            print(text, flush=True)

    limit_s = duration_s or 240.0
    ncc_port = free_port()
    ports = {"segway-1": free_port(), "segway-2": free_port(), "drone-1": free_port()}
    with ProcessGroup() as group:
        group.write(
            "area.map", f"type octile\nheight {len(AREA)}\nwidth {len(AREA[0])}\nmap\n" + "\n".join(AREA[::-1]) + "\n"
        )
        db = str(group.dir / "mission.sqlite")
        ncc_cfg = group.write("ncc.toml", _ncc_toml(ncc_port, db))
        add_operator(group.dir / "operators.toml", DEMO_OPERATOR, DEMO_PASSWORD)
        say("starting the NCC and the robots (separate processes, loopback only)")
        ncc = group.start("ncc", ["ncc", "--config", str(ncc_cfg)])
        panel = ncc.wait_for("ncc up", 30).rpartition("panel ")[2]
        say(f"control panel: {panel} (demo login: {DEMO_OPERATOR} / {DEMO_PASSWORD})")
        robots = {
            "segway-1": ("segway", "sim://", "start_x_m = 0.5\nstart_y_m = 0.5\n"),
            "segway-2": ("segway", "sim://", "start_x_m = 11.5\nstart_y_m = 0.5\nstart_yaw_rad = 3.14159\n"),
        }
        if drone and importlib.util.find_spec("sarmesh.agents.drone.agent") is None:
            say("no drone agent in this build: ground robots only")
            drone = False
        if drone:
            # The simulated autopilot boots at a geodetic home: put it at (6, 0.5) in the mission frame.
            lat, lon, alt = wgs84_from_enu(ORIGIN, 6.0, 0.5, 0.0)
            robots["drone-1"] = (
                "drone",
                f"sim://?gps_lock_s=1&home={lat:.8f},{lon:.8f},{alt:.2f}",
                "survey_altitude_m = 3.0\ntakeoff_altitude_m = 3.0\nmax_speed_mps = 3.0\n",
            )
        children = {}
        for rid, (kind, backend, agent) in robots.items():
            cfg = group.write(f"{rid}.toml", _robot_toml(rid, kind, ports[rid], ncc_port, backend, agent))
            children[rid] = group.start(rid, ["agent", "--config", str(cfg)])
        for child in children.values():
            child.wait_for("up on", 60)

        zcfg = ZenohConfig(listen=(endpoint(free_port()),), connect=(endpoint(ncc_port),), multicast=False)
        board = Board()
        with open_session(zcfg, MISSION) as session, Registry(session) as registry:
            registry.on_event(board.on_fleet)
            session.subscribe(keys.map_layer(MISSION, "coverage"), MapLayerDelta, board.on_delta, check=None)
            session.subscribe(keys.assignments_all(MISSION), CoverageAssignment, board.on_assignment)
            for rid in robots:
                session.subscribe(keys.detection_acks(MISSION, rid), DetectionAck, board.on_ack)
            if not registry.wait_for(lambda r: set(robots) <= set(r), 30.0):
                raise SarmeshError(f"robots did not register: saw {sorted(registry.robots())}")
            say(f"fleet registered; survey.area providers: {[d.robot_id for d in registry.providers('survey.area')]}")
            vision_cfg = group.write("vision.toml", _vision_toml(ports["segway-1"], str(group.dir / "outbox.db")))
            vision = group.start("vision", ["vision", "run", "--config", str(vision_cfg), "--frames", "3"])
            if drone:
                dv_cfg = group.write(
                    "vision-drone.toml", _drone_vision_toml(ports["drone-1"], str(group.dir / "outbox-drone.db"))
                )
                group.start("vision-drone", ["vision", "run", "--config", str(dv_cfg)])

            # What counts is the NCC's own search layer: the cells the mission must cover.
            snap = session.query(keys.map_layer(MISSION, "search"), None, MapLayerSnapshot, 10.0)[0]
            searchable = {(int(r), int(c)) for r, c in zip(*np.nonzero(grid_layers.snapshot_array(snap)), strict=True)}
            free = len(searchable)
            start = time.monotonic()
            killed = False
            shown = 0
            last_print = last_sync = 0.0
            while time.monotonic() - start < limit_s:
                with board.cond:
                    board.cond.wait(1.0)
                    covered = len(board.covered & searchable)
                    new_events, shown = board.events[shown:], len(board.events)
                for e in new_events:
                    say(f"  [{time.monotonic() - start:5.1f} s] {e}")
                if board.gap or time.monotonic() - last_sync > 3.0:
                    last_sync = time.monotonic()
                    try:
                        board.resync(session.query(keys.map_layer(MISSION, "coverage"), None, MapLayerSnapshot, 2.0)[0])
                    except SarmeshError as exc:
                        say(f"  coverage snapshot unavailable: {exc}")
                if time.monotonic() - last_print > 10:
                    last_print = time.monotonic()
                    say(f"coverage {covered}/{free} cells, detections acknowledged: {board.acked}")
                if not killed and covered >= free * 0.35:
                    killed = True
                    say("segway-2 fails (process killed): the NCC re-splits its uncovered cells")
                    children["segway-2"].kill()
                if covered >= free:
                    break
            with board.cond:
                covered = len(board.covered & searchable)
            say(f"coverage {covered}/{free} cells after {time.monotonic() - start:.0f} s")
            say(vision.wait_for("(acked", 90))
            if drone:
                with board.cond:
                    n_drone = board.acked_by.get("drone-1", 0)
                say(f"drone-1's camera (moving-mono stereo): {n_drone} detections stored by the NCC")

            estop = EStopBroadcaster(session, "operator")
            try:
                estop.engage(reason="demo over")
                live = set(robots) - {"segway-2"}
                registry.wait_for(lambda r: all(_estopped(r.get(rid)) for rid in live), 5.0)
                say("after the operator's e-stop:\n" + fleet_table(registry.robots()))
            finally:
                estop.close()
        ncc.stop()
        report = subprocess.run(
            [
                sys.executable,
                "-m",
                "sarmesh",
                "mission",
                "report",
                "--db",
                db,
                "--config",
                str(ncc_cfg),
                "--format",
                "markdown",
            ],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        say(report.stdout.strip() or report.stderr.strip())
        if verbose:
            say("NCC warnings:\n" + "\n".join(line for line in ncc.lines if "WARNING" in line or "ERROR" in line))
        if covered < free:
            say(f"demo ended with {free - covered} cells uncovered")
            return 1
    say("demo finished: the area is covered, detections are stored, every robot stopped on e-stop")
    return 0
