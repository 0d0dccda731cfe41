"""The ``sarmesh`` command. Subcommands of other packages are added from their own ``cli`` modules."""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

from sarmesh.errors import SarmeshError

log = logging.getLogger("sarmesh.cli")

#: (parent command, module): modules that contribute subcommands through ``add_commands(sub)``.
#: ``""`` attaches at the top level, ``"sim"`` under ``sarmesh sim``. Missing modules are skipped.
_EXTENSIONS = (
    ("", "sarmesh.vision.cli"),
    ("sim", "sarmesh.agents.segway.cli"),
    ("sim", "sarmesh.agents.drone.cli"),
    ("", "sarmesh.ncc.cli"),
    ("", "sarmesh.ncc.service_cli"),
    ("", "sarmesh.security.cli"),
)


def _setup_logging(verbose: int) -> None:
    level = os.environ.get("SARMESH_LOG") or ("DEBUG" if verbose > 1 else "INFO" if verbose else "WARNING")
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)


def _wait_for_signal(stop: threading.Event) -> None:
    def handler(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    while not stop.wait(0.5):
        pass


# --- sessions for tools ----------------------------------------------------------------------------
def add_mesh_options(p: argparse.ArgumentParser) -> None:
    """Options every tool that joins the mesh takes."""
    p.add_argument("--config", help="TOML file with [mission] and [zenoh] sections")
    p.add_argument("--mission", help="mission id (overrides the config)")
    p.add_argument("--connect", action="append", default=[], help="zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")


def tool_session(args: argparse.Namespace) -> Any:
    """Open a session for a CLI tool: a client of the given endpoints, or a multicast-scouting peer."""
    from sarmesh.middleware import config as cfgmod
    from sarmesh.middleware.session import open_session

    overrides: list[str] = []
    if args.connect:
        overrides += ["zenoh.mode=client", "zenoh.multicast=false", f"zenoh.connect={json.dumps(args.connect)}"]
    if args.mission:
        overrides.append(f"mission.id={json.dumps(args.mission)}")
    overrides += args.set  # explicit --set wins over what --connect implies

    class ToolConfig(cfgmod.Section):
        mission: cfgmod.MissionSection = cfgmod.MissionSection()
        zenoh: cfgmod.ZenohConfig = cfgmod.ZenohConfig(mode="peer")

    cfg = cfgmod.load(ToolConfig, args.config, overrides=overrides, defaults={})
    return open_session(cfg.zenoh, cfg.mission.id)


# --- agent -------------------------------------------------------------------------------------------
def cmd_agent(args: argparse.Namespace) -> int:
    from sarmesh.agents.common.runtime import AgentConfig, AgentRuntime
    from sarmesh.middleware import backends
    from sarmesh.middleware import config as cfgmod
    from sarmesh.middleware.session import open_session

    cfg = cfgmod.load(AgentConfig, args.config, overrides=args.set)
    agent_cls = backends.resolve("agent", cfg.robot.type)
    agent = agent_cls.from_config(cfg)
    stop = threading.Event()
    with agent, open_session(cfg.zenoh, cfg.mission.id) as session:
        runtime = AgentRuntime(agent, session, telemetry_hz=cfg.robot.telemetry_hz, endurance_s=cfg.robot.endurance_s)
        print(f"agent {cfg.robot.id} ({agent.model}) up on {list(cfg.zenoh.listen)}", flush=True)
        try:
            _wait_for_signal(stop)
        finally:
            runtime.close()
    return 0


# --- fleet -------------------------------------------------------------------------------------------
def fleet_table(entries: dict[str, Any]) -> str:
    """The fleet as a fixed-width table (robots, capabilities, battery, mode, pose)."""
    rows = [("ROBOT", "MODEL", "MODE", "BATTERY", "POSE (x, y, z m)", "TASK", "CAPABILITIES")]
    for rid in sorted(entries):
        e = entries[rid]
        t = e.telemetry
        caps = ",".join(c.name for c in e.descriptor.capabilities)
        if t is None:
            rows.append((rid, e.descriptor.model, "?", "?", "?", "-", caps))
        else:
            pose = f"{t.pose.x_m:7.2f} {t.pose.y_m:7.2f} {t.pose.z_m:6.2f}"
            rows.append(
                (rid, e.descriptor.model, t.mode.value, f"{t.battery_frac:4.0%}", pose, t.current_task_id or "-", caps)
            )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows)


def cmd_fleet(args: argparse.Namespace) -> int:
    from sarmesh.middleware.registry import Registry

    with tool_session(args) as session, Registry(session) as registry:
        registry.wait_for(lambda r: len(r) >= args.expect, args.wait)
        time.sleep(min(0.3, args.wait))  # one telemetry period, so battery and mode are filled in
        while True:
            table = fleet_table(registry.robots())
            if args.watch:
                print("\033[2J\033[H" + table, flush=True)
                time.sleep(1.0)
                continue
            print(table)
            return 0


# --- tasks -------------------------------------------------------------------------------------------
def _parse_kv(pairs: Sequence[str]) -> dict[str, Any]:
    import tomllib

    out: dict[str, Any] = {}
    for pair in pairs:
        k, sep, v = pair.partition("=")
        if not sep:
            raise SarmeshError(f"task parameter {pair!r} is not key=value")
        try:
            out[k] = tomllib.loads(f"v = {v}")["v"]
        except tomllib.TOMLDecodeError:
            out[k] = v
    return out


def cmd_task_submit(args: argparse.Namespace) -> int:
    from sarmesh.middleware.registry import Registry
    from sarmesh.middleware.tasks import TaskClient, parse_params

    params = parse_params(args.kind, _parse_kv(args.params))
    with tool_session(args) as session:
        # A fresh session has no routes yet: wait until the robot is seen (its queryables are then routed).
        with Registry(session, track_telemetry=False) as registry:
            if not registry.wait_for(lambda r: args.robot in r, args.wait):
                raise SarmeshError(
                    f"robot {args.robot!r} not seen on mission {session.mission!r} within {args.wait:g} s"
                )
        client = TaskClient(session, issuer=args.issuer)
        with client.submit(args.robot, params, timeout_s=args.timeout) as handle:
            print(f"accepted {handle.task_id} on {args.robot}", flush=True)
            if not args.wait:
                return 0
            for status in handle.statuses(timeout_s=args.timeout + 5):
                print(f"{status.state.value:10s} {status.progress_frac:5.0%} {status.message}", flush=True)
            final = handle.wait(timeout_s=1.0)
            print(f"{final.state.value}: {handle.task_id}")
    return 0


def cmd_estop(args: argparse.Namespace) -> int:
    from sarmesh.middleware.safety import EStopBroadcaster

    with tool_session(args) as session:
        b = EStopBroadcaster(session, args.issuer)
        try:
            time.sleep(0.3)  # let the routes to the robots settle before the express message goes out
            msg = b.release(args.robot, args.reason) if args.release else b.engage(args.robot, args.reason)
            time.sleep(0.2)
        finally:
            b.close()
    target = args.robot or "all robots"
    print(f"e-stop {'released' if args.release else 'engaged'} for {target} (seq {msg.seq})")
    return 0


def cmd_keys(args: argparse.Namespace) -> int:
    from sarmesh.middleware.keys import GRAMMAR

    width = max(len(p) for p, _, _ in GRAMMAR)
    kw = max(len(k) for _, k, _ in GRAMMAR)
    for pattern, kind, payload in GRAMMAR:
        print(f"{pattern.ljust(width)}  {kind.ljust(kw)}  {payload}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from sarmesh.demo import run_demo

    return run_demo(duration_s=args.duration, quiet=args.quiet, drone=args.drone, verbose=args.verbose > 0)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser, with every extension's subcommands."""
    parser = argparse.ArgumentParser(prog="sarmesh", description=__doc__)
    parser.add_argument("-v", "--verbose", action="count", default=0)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("agent", help="run a robot agent")
    p.add_argument("--config", required=True)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser("fleet", help="table of live robots")
    add_mesh_options(p)
    p.add_argument("--watch", action="store_true")
    p.add_argument("--wait", type=float, default=2.0, help="seconds to collect robots before printing")
    p.add_argument("--expect", type=int, default=1_000_000, help="print as soon as this many robots are seen")
    p.set_defaults(func=cmd_fleet)

    p = sub.add_parser("task", help="submit tasks")
    tsub = p.add_subparsers(dest="task_command", required=True)
    p = tsub.add_parser("submit", help="submit a task: sarmesh task submit <robot> <kind> [key=value ...]")
    add_mesh_options(p)
    p.add_argument("robot")
    p.add_argument("kind", help="e.g. locomotion.goto, survey.area, flight.takeoff")
    p.add_argument("params", nargs="*", metavar="KEY=VALUE")
    p.add_argument("--timeout", type=float, default=120.0)
    p.add_argument("--wait", type=float, default=10.0, help="seconds to wait for the robot to be seen")
    p.add_argument("--issuer", default="cli")
    p.add_argument("--no-wait", dest="wait", action="store_false")
    p.set_defaults(func=cmd_task_submit)

    p = sub.add_parser("estop", help="engage (or --release) the e-stop")
    add_mesh_options(p)
    p.add_argument("--robot", default=None, help="one robot; default all")
    p.add_argument("--release", action="store_true")
    p.add_argument("--reason", default="operator")
    p.add_argument("--issuer", default="cli")
    p.set_defaults(func=cmd_estop)

    p = sub.add_parser("keys", help="print the key grammar")
    p.set_defaults(func=cmd_keys)

    p = sub.add_parser("demo", help="the whole mission on localhost with simulated robots")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--no-drone", dest="drone", action="store_false", help="ground robots only")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("sim", help="hardware simulators that speak the real protocols")
    sim_sub = p.add_subparsers(dest="sim_command", required=True)

    parents = {"": sub, "sim": sim_sub}
    for parent, name in _EXTENSIONS:
        try:
            module = importlib.import_module(name)
        except ImportError as exc:
            if exc.name != name:
                raise
            continue
        module.add_commands(parents[parent])
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sarmesh`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose)
    try:
        rc: int = args.func(args)
        return rc
    except SarmeshError as exc:
        print(f"sarmesh: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
