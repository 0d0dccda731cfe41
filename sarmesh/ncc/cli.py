"""``sarmesh mission plan|report`` subcommands (the lead's ``sarmesh/cli.py`` calls :func:`add_commands`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from sarmesh.errors import ConfigError, SarmeshError

if TYPE_CHECKING:
    from sarmesh.ncc.coverage_planner import CoveragePlan, PlannerRobot
    from sarmesh.ncc.mission import MissionDefinition

_LETTERS = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz"


def parse_robot(spec: str, index: int, mission: MissionDefinition) -> PlannerRobot:
    """``id[:platform[:speed_mps[:sweep_m[:row,col[:endurance_s]]]]]`` → PlannerRobot.

    Defaults: ground, 1 m/s, sweep = cell size, cell (0, 0), no endurance limit.
    """
    from sarmesh.ncc.coverage_planner import PlannerRobot

    parts = spec.split(":")
    try:
        rid = parts[0] or f"r{index}"
        platform = parts[1] if len(parts) > 1 and parts[1] else "ground"
        speed = float(parts[2]) if len(parts) > 2 and parts[2] else 1.0
        sweep = float(parts[3]) if len(parts) > 3 and parts[3] else mission.grid.cell_size_m
        if len(parts) > 4 and parts[4]:
            r, c = (int(v) for v in parts[4].split(","))
            cell = (r, c)
        else:
            cell = (0, 0)
        endurance = float(parts[5]) if len(parts) > 5 and parts[5] else None
    except ValueError as exc:
        raise ConfigError(
            f"bad --robot spec {spec!r} ({exc}); want id:platform:speed:sweep:row,col[:endurance]"
        ) from exc
    return PlannerRobot(rid, platform, cell, speed, sweep, endurance)  # type: ignore[arg-type]


def spread_starts(mission: MissionDefinition, n: int) -> list[tuple[int, int]]:
    """``n`` start cells around the grid's border (corners first)."""
    h, w = mission.grid.shape
    ring = [(0, 0), (h - 1, w - 1), (0, w - 1), (h - 1, 0), (0, w // 2), (h - 1, w // 2), (h // 2, 0), (h // 2, w - 1)]
    return [ring[i % len(ring)] for i in range(n)]


def ascii_plan(plan: CoveragePlan, mission: MissionDefinition) -> str:
    """North-up character map: a letter per robot region, '#' blocked, 'x' kept out, '?' unreachable, '*' start."""
    import numpy as np

    h, w = mission.grid.shape
    rows = []
    unreach = set(plan.unreachable)
    starts = {r.start for r in plan.robots}
    blocked = mission.blocked | ~mission.search
    for r in range(h - 1, -1, -1):
        row = []
        for c in range(w):
            o = int(plan.owner[r, c])
            if (r, c) in starts:
                row.append("*")
            elif o >= 0:
                row.append(_LETTERS[o % len(_LETTERS)])
            elif mission.keep_out[r, c]:
                row.append("x")
            elif (r, c) in unreach:
                row.append("?")
            elif bool(blocked[r, c]):
                row.append("#")
            else:
                row.append(".")
        rows.append("".join(row))
    _ = np
    return "\n".join(rows)


def draw_png(plan: CoveragePlan, mission: MissionDefinition, path: Path, scale: int = 8) -> None:
    """Regions in colours, obstacles dark, each coverage walk as a polyline (north up)."""
    import cv2
    import numpy as np

    h, w = mission.grid.shape
    img = np.full((h, w, 3), 255, dtype=np.uint8)
    palette = [
        (int(40 + 215 * ((i * 0.618) % 1.0)), int(90 + 160 * ((i * 0.37) % 1.0)), int(200 - 150 * ((i * 0.77) % 1.0)))
        for i in range(max(len(plan.robots), 1))
    ]
    for i in range(len(plan.robots)):
        img[plan.owner == i] = palette[i]
    img[mission.blocked] = (40, 40, 40)
    img[mission.keep_out] = (0, 0, 160)
    big = np.asarray(cv2.resize(img[::-1], (w * scale, h * scale), interpolation=cv2.INTER_NEAREST))
    for i, rp in enumerate(plan.robots):
        pts = np.array([[int((c + 0.5) * scale), int((h - 1 - r + 0.5) * scale)] for r, c in rp.path], dtype=np.int32)
        if len(pts) > 1:
            dark = tuple(int(v * 0.45) for v in palette[i])
            cv2.polylines(big, [pts.reshape(-1, 1, 2)], False, dark, max(1, scale // 6))
        r0, c0 = rp.start
        cv2.circle(big, (int((c0 + 0.5) * scale), int((h - 1 - r0 + 0.5) * scale)), max(2, scale // 2), (0, 0, 0), -1)
    if not cv2.imwrite(str(path), big):
        raise ConfigError(f"cannot write {path}")


def _cmd_plan(args: argparse.Namespace) -> int:
    from sarmesh.ncc.coverage_planner import plan_coverage
    from sarmesh.ncc.mission import load_area, load_mission_toml

    area = Path(args.area)
    try:
        if area.suffix.lower() == ".toml":
            mission = load_mission_toml(area)
        else:
            mission = load_area(area, cell_size_m=args.cell_size)
        if args.robot:
            robots = [parse_robot(s, i, mission) for i, s in enumerate(args.robot)]
        else:
            starts = spread_starts(mission, args.robots)
            from sarmesh.ncc.coverage_planner import PlannerRobot

            robots = [PlannerRobot(f"r{i}", "ground", s, 1.0, mission.grid.cell_size_m) for i, s in enumerate(starts)]
        plan = plan_coverage(mission, robots)
    except SarmeshError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(ascii_plan(plan, mission))
        print()
    lb = plan.lower_bound_s
    print(
        f"{'robot':<10} {'letter':<6} {'cells':>7} {'target':>8} {'share err':>9} {'walk':>7} "
        f"{'time s':>9} {'/bound':>7}"
    )
    for i, rp in enumerate(plan.robots):
        err = (len(rp.cells) - rp.target_cells) / max(rp.target_cells, 1e-9)
        print(
            f"{rp.robot_id:<10} {_LETTERS[i % len(_LETTERS)]:<6} {len(rp.cells):>7} {rp.target_cells:>8.1f} "
            f"{100 * err:>8.2f}% {len(rp.path):>7} {rp.time_s:>9.1f} {rp.time_s / lb:>7.3f}"
        )
    print(
        f"makespan {plan.makespan_s:.1f} s, lower bound {lb:.1f} s, ratio {plan.makespan_s / lb:.4f}; "
        f"planned in {plan.planning_s * 1000:.0f} ms; unreachable {len(plan.unreachable)}, "
        f"left over {len(plan.left_over)}"
    )
    for note in plan.notes:
        print(f"note: {note}")
    if args.png:
        try:
            draw_png(plan, mission, Path(args.png))
        except SarmeshError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"drawn to {args.png}")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from sarmesh.ncc.export import dumps_geojson, entities_csv, markdown_report, mission_geojson
    from sarmesh.ncc.mission import load_mission_toml
    from sarmesh.ncc.store import MissionStore

    db = Path(args.db)
    if not db.is_file():
        print(f"error: no mission database at {db}", file=sys.stderr)
        return 2
    try:
        mission = load_mission_toml(args.config) if args.config else None
        with MissionStore(db) as store:
            registry = store.rebuild_registry()
            fmt = args.format
            if fmt == "markdown":
                text = markdown_report(mission, store, registry)
            elif fmt == "csv":
                text = entities_csv(registry, mission.origin if mission else None)
            else:
                if mission is None:
                    raise ConfigError("--format geojson needs --config (the mission's grid and geodetic origin)")
                text = dumps_geojson(mission_geojson(mission, registry, store))
    except SarmeshError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.output:
        Path(args.output).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``mission plan`` and ``mission report``."""
    mission = sub.add_parser("mission", help="offline mission planning and reports")
    msub = mission.add_subparsers(dest="mission_command", required=True)
    plan = msub.add_parser("plan", help="split an area among robots and print/draw the plan")
    plan.add_argument("area", help=".geojson, .map (MovingAI), .png/.pgm occupancy, or an NCC .toml with [mission]")
    plan.add_argument("--robots", type=int, default=3, help="number of identical ground robots (spread starts)")
    plan.add_argument(
        "--robot",
        action="append",
        default=[],
        help="id:platform:speed_mps:sweep_m:row,col[:endurance_s] (repeat; overrides --robots)",
    )
    plan.add_argument("--cell-size", type=float, default=1.0, help="cell size in metres (not for .toml)")
    plan.add_argument("--png", help="also draw the plan to this PNG file")
    plan.add_argument("--quiet", action="store_true", help="no ASCII map")
    plan.set_defaults(func=_cmd_plan)
    report = msub.add_parser("report", help="mission report from a mission database")
    report.add_argument("--db", required=True, help="mission SQLite database")
    report.add_argument("--config", help="NCC TOML (for the grid and geodetic origin)")
    report.add_argument("--format", choices=("markdown", "csv", "geojson"), default="markdown")
    report.add_argument("--output", "-o", help="write here instead of stdout")
    report.set_defaults(func=_cmd_report)
