"""Mission exports: GeoJSON (RFC 7946, WGS84 lon/lat) and CSV / Markdown reports.

GeoJSON needs the mission's geodetic origin (mission-frame metres are not RFC 7946 coordinates).
Features carry ``properties.layer``: ``search_area``, ``assignment``, ``covered``, ``victim``,
``obstacle``, ``track``.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from sarmesh.errors import ConfigError
from sarmesh.geo import GeoOrigin, wgs84_from_enu
from sarmesh.ncc.cell_outline import outline
from sarmesh.ncc.grid_geometry import GridGeometry
from sarmesh.ncc.mission import MissionDefinition
from sarmesh.ncc.store import MissionStore
from sarmesh.ncc.victim_registry import Entity, VictimRegistry


def _lonlat(origin: GeoOrigin, x: float, y: float) -> list[float]:
    lat, lon, _ = wgs84_from_enu(origin, x, y, 0.0)
    return [round(lon, 9), round(lat, 9)]


def cells_geometry(mask: npt.NDArray[np.bool_], grid: GridGeometry, origin: GeoOrigin) -> dict[str, Any] | None:
    """A MultiPolygon (lon/lat) outlining the True cells, or None if there are none."""
    polys = []
    for ext, holes in outline(mask):
        rings = []
        for ring in [ext, *holes]:
            pts = [_lonlat(origin, *grid.corner_of(r, c)) for r, c in ring]
            rings.append([*pts, pts[0]])
        polys.append(rings)
    if not polys:
        return None
    return {"type": "MultiPolygon", "coordinates": polys}


def _entity_feature(e: Entity, origin: GeoOrigin) -> dict[str, Any]:
    return {
        "type": "Feature",
        "geometry": {"type": "Point", "coordinates": _lonlat(origin, e.mean_m[0], e.mean_m[1])},
        "properties": {
            "layer": e.kind,
            "id": e.entity_id,
            "state": e.state,
            "x_m": e.mean_m[0],
            "y_m": e.mean_m[1],
            "z_m": e.mean_m[2],
            "sigma_xy_m": float(np.sqrt(max(e.covariance_m2[0], e.covariance_m2[4]))),
            "detections": len(e.members),
            "robots": sorted(e.robots),
            "labels": e.labels,
            "first_seen_ms": e.first_seen_ms,
            "last_seen_ms": e.last_seen_ms,
        },
    }


def mission_geojson(
    mission: MissionDefinition,
    registry: VictimRegistry,
    store: MissionStore | None = None,
    owner: npt.NDArray[np.int32] | None = None,
    robot_ids: Sequence[str] = (),
) -> dict[str, Any]:
    """FeatureCollection of the search area, assignments (from ``owner``), covered cells, entities, tracks."""
    if mission.origin is None:
        raise ConfigError(f"mission {mission.name!r} has no geodetic origin; GeoJSON export needs one")
    o, grid = mission.origin, mission.grid
    feats: list[dict[str, Any]] = []

    def area(mask: npt.NDArray[np.bool_], props: dict[str, Any]) -> None:
        geom = cells_geometry(mask, grid, o)
        if geom is not None:
            feats.append({"type": "Feature", "geometry": geom, "properties": props})

    area(mission.coverable(), {"layer": "search_area", "mission": mission.name})
    if owner is not None:
        for i, rid in enumerate(robot_ids):
            area(owner == i, {"layer": "assignment", "robot_id": rid})
    if store is not None:
        cov = np.zeros(grid.shape, dtype=bool)
        for r, c, *_ in store.coverage():
            if grid.contains((r, c)):
                cov[r, c] = True
        area(cov, {"layer": "covered"})
        for rid, pts in store.tracks().items():
            if len(pts) >= 2:
                feats.append(
                    {
                        "type": "Feature",
                        "geometry": {"type": "LineString", "coordinates": [_lonlat(o, p[1], p[2]) for p in pts]},
                        "properties": {"layer": "track", "robot_id": rid, "from_ms": pts[0][0], "to_ms": pts[-1][0]},
                    }
                )
    feats.extend(_entity_feature(e, o) for e in registry.entities())
    return {"type": "FeatureCollection", "features": feats}


_CSV_COLUMNS = (
    "id",
    "kind",
    "state",
    "x_m",
    "y_m",
    "z_m",
    "lat_deg",
    "lon_deg",
    "sigma_xy_m",
    "detections",
    "robots",
    "labels",
    "first_seen_ms",
    "last_seen_ms",
)


def entities_csv(registry: VictimRegistry, origin: GeoOrigin | None) -> str:
    """One row per victim/obstacle entity."""
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(_CSV_COLUMNS)
    for e in registry.entities():
        lat = lon = ""
        if origin is not None:
            la, lo, _ = wgs84_from_enu(origin, e.mean_m[0], e.mean_m[1], 0.0)
            lat, lon = f"{la:.8f}", f"{lo:.8f}"
        wr.writerow(
            (
                e.entity_id,
                e.kind,
                e.state,
                f"{e.mean_m[0]:.2f}",
                f"{e.mean_m[1]:.2f}",
                f"{e.mean_m[2]:.2f}",
                lat,
                lon,
                f"{np.sqrt(max(e.covariance_m2[0], e.covariance_m2[4])):.2f}",
                len(e.members),
                " ".join(sorted(e.robots)),
                " ".join(f"{k}:{v}" for k, v in sorted(e.labels.items())),
                e.first_seen_ms,
                e.last_seen_ms,
            )
        )
    return buf.getvalue()


def markdown_report(mission: MissionDefinition | None, store: MissionStore, registry: VictimRegistry) -> str:
    """A human-readable mission summary: coverage per robot, entities by state, recent events."""
    lines = [f"# Mission report{f': {mission.name}' if mission else ''}", ""]
    cov = store.coverage()
    per_robot: dict[str, int] = {}
    for *_, rid, _sensor in cov:
        per_robot[rid] = per_robot.get(rid, 0) + 1
    if mission is not None:
        coverable = mission.coverable()
        total = int(coverable.sum())
        # Robots also sweep cells that need no search (rubble under a drone): count only searchable ones.
        h, w = coverable.shape
        done = sum(1 for r, c, *_ in cov if 0 <= r < h and 0 <= c < w and coverable[r, c])
        lines.append(
            f"Searchable cells: {total} ({mission.grid.cell_size_m:g} m cells); covered: {done} "
            f"({100.0 * done / max(total, 1):.1f} %); other cells swept: {len(cov) - done}."
        )
    else:
        lines.append(f"Covered cells: {len(cov)}.")
    lines += ["", "| robot | cells covered | track points |", "|---|---:|---:|"]
    tracks = store.tracks()
    for rid in sorted(set(per_robot) | set(tracks)):
        lines.append(f"| {rid} | {per_robot.get(rid, 0)} | {len(tracks.get(rid, []))} |")
    lines += ["", f"Detections stored: {store.detection_count()}; entities: {len(registry)}.", ""]
    lines += ["| id | kind | state | x (m) | y (m) | detections | robots |", "|---|---|---|---:|---:|---:|---|"]
    for e in registry.entities():
        lines.append(
            f"| {e.entity_id} | {e.kind} | {e.state} | {e.mean_m[0]:.1f} | {e.mean_m[1]:.1f} | "
            f"{len(e.members)} | {', '.join(sorted(e.robots))} |"
        )
    merges = registry.merges()
    lines += ["", f"Merges: {len(merges)} ({sum(1 for m in merges if m.undone)} undone)."]
    events = store.events()
    if events:
        lines += ["", "## Events (last 20)", ""]
        lines += [f"- {ts} {lvl} {src}: {msg}" for ts, lvl, src, msg in events[-20:]]
    return "\n".join(lines) + "\n"


def dumps_geojson(doc: dict[str, Any]) -> str:
    """Compact, deterministic JSON text."""
    return json.dumps(doc, separators=(",", ":"), sort_keys=True)
