"""Parse a search area from GeoJSON (RFC 7946: WGS84 lon/lat) into mission-frame polygons.

Accepted: a FeatureCollection, a Feature, or a bare Polygon / MultiPolygon. Each feature's
``properties.role`` says what the polygon is: ``"search"`` (default), ``"keep_out"`` (nobody enters) or
``"ground_blocked"`` (rubble, water: air robots only). Rings must be closed, have at least four positions
and be simple (no self-intersection); holes must lie inside their exterior. The right-hand rule is not
enforced on input (RFC 7946 §3.1.6 says parsers should not reject), orientation is normalised instead.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from sarmesh.errors import ConfigError
from sarmesh.geo import GeoOrigin, enu_from_wgs84
from sarmesh.ncc.polygon_validity import point_in_ring, rings_cross, self_intersection, signed_area

Role = Literal["search", "keep_out", "ground_blocked"]
ROLES: tuple[Role, ...] = ("search", "keep_out", "ground_blocked")

RingM = tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class AreaPolygon:
    """One polygon in mission-frame metres: exterior counter-clockwise, holes clockwise, rings open."""

    role: Role
    exterior: RingM
    holes: tuple[RingM, ...] = ()
    name: str = ""


@dataclass(frozen=True)
class LonLatPolygon:
    """One validated polygon in WGS84 degrees (rings open, as given)."""

    role: Role
    exterior: tuple[tuple[float, float], ...]
    holes: tuple[tuple[tuple[float, float], ...], ...]
    name: str


def _bad(where: str, why: str) -> ConfigError:
    return ConfigError(f"invalid GeoJSON at {where}: {why}")


def _position(value: Any, where: str) -> tuple[float, float]:
    if not isinstance(value, list | tuple) or len(value) < 2:
        raise _bad(where, f"a position is [lon, lat] or [lon, lat, alt], got {value!r}")
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        raise _bad(where, f"position members must be numbers, got {value!r}")
    lon, lat = float(value[0]), float(value[1])
    if not (math.isfinite(lon) and math.isfinite(lat)):
        raise _bad(where, f"position must be finite, got {value!r}")
    if not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
        raise _bad(where, f"lon/lat out of range (is the order [lon, lat]?): {value!r}")
    return lon, lat


def _ring(value: Any, where: str) -> tuple[tuple[float, float], ...]:
    if not isinstance(value, list | tuple):
        raise _bad(where, "a linear ring is an array of positions")
    pts = [_position(p, f"{where}[{i}]") for i, p in enumerate(value)]
    if len(pts) < 4:
        raise _bad(where, f"a linear ring needs at least 4 positions, got {len(pts)}")
    if pts[0] != pts[-1]:
        raise _bad(where, "a linear ring must be closed (first position == last position)")
    ring = tuple(pts[:-1])
    if len(set(ring)) < 3:
        raise _bad(where, "a linear ring needs at least 3 distinct positions")
    defect = self_intersection(ring)
    if defect is not None:
        i, j = defect
        if i == j:
            raise _bad(where, f"repeated consecutive position at index {i}")
        raise _bad(where, f"self-intersecting ring: edge {i} ({ring[i]}) touches edge {j} ({ring[j]})")
    if abs(signed_area(ring)) == 0.0:
        raise _bad(where, "ring has zero area")
    return ring


def _polygon(coords: Any, where: str, role: Role, name: str) -> LonLatPolygon:
    if not isinstance(coords, list | tuple) or not coords:
        raise _bad(where, "Polygon coordinates are a non-empty array of linear rings")
    rings = [_ring(r, f"{where}.coordinates[{i}]") for i, r in enumerate(coords)]
    exterior, holes = rings[0], rings[1:]
    for k, hole in enumerate(holes, start=1):
        if rings_cross(exterior, hole):
            raise _bad(where, f"hole {k} crosses the exterior ring")
        hx, hy = hole[0]
        if not bool(point_in_ring(np.array(hx), np.array(hy), exterior)):
            raise _bad(where, f"hole {k} lies outside the exterior ring")
    return LonLatPolygon(role=role, exterior=exterior, holes=tuple(holes), name=name)


def _geometry(geom: Any, where: str, role: Role, name: str) -> list[LonLatPolygon]:
    if not isinstance(geom, Mapping):
        raise _bad(where, "geometry must be an object")
    kind = geom.get("type")
    coords = geom.get("coordinates")
    if kind == "Polygon":
        return [_polygon(coords, where, role, name)]
    if kind == "MultiPolygon":
        if not isinstance(coords, list | tuple) or not coords:
            raise _bad(where, "MultiPolygon coordinates are a non-empty array of polygons")
        return [_polygon(c, f"{where}.coordinates[{i}]", role, name) for i, c in enumerate(coords)]
    raise _bad(where, f"geometry type must be Polygon or MultiPolygon, got {kind!r}")


def _feature(feat: Any, where: str) -> list[LonLatPolygon]:
    if not isinstance(feat, Mapping) or feat.get("type") != "Feature":
        raise _bad(where, "expected a Feature object")
    props = feat.get("properties") or {}
    if not isinstance(props, Mapping):
        raise _bad(where, "properties must be an object or null")
    role = props.get("role", "search")
    if role not in ROLES:
        raise _bad(where, f"properties.role must be one of {ROLES}, got {role!r}")
    name = str(props.get("name", ""))
    if feat.get("geometry") is None:
        raise _bad(where, "feature has no geometry")
    return _geometry(feat["geometry"], f"{where}.geometry", role, name)


def parse_geojson(source: str | bytes | Mapping[str, Any]) -> list[LonLatPolygon]:
    """Validate GeoJSON text or an already-decoded object and return its polygons in WGS84 degrees.

    Raises ConfigError naming the offending member on any violation.
    """
    if isinstance(source, str | bytes):
        try:
            doc: Any = json.loads(source)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"invalid GeoJSON: not JSON: {exc}") from exc
    else:
        doc = source
    if not isinstance(doc, Mapping):
        raise _bad("$", "top level must be an object")
    kind = doc.get("type")
    out: list[LonLatPolygon] = []
    if kind == "FeatureCollection":
        feats = doc.get("features")
        if not isinstance(feats, list):
            raise _bad("$", "FeatureCollection needs a features array")
        for i, f in enumerate(feats):
            out.extend(_feature(f, f"$.features[{i}]"))
    elif kind == "Feature":
        out.extend(_feature(doc, "$"))
    elif kind in ("Polygon", "MultiPolygon"):
        out.extend(_geometry(doc, "$", "search", ""))
    else:
        raise _bad("$", f"type must be FeatureCollection, Feature, Polygon or MultiPolygon, got {kind!r}")
    lons = [p[0] for poly in out for p in poly.exterior]
    if lons and max(lons) - min(lons) > 180.0:
        raise _bad("$", "area spans more than 180° of longitude (antimeridian crossing is not supported)")
    if not any(p.role == "search" for p in out):
        raise _bad("$", "no search polygon (a feature with role 'search' or no role)")
    return out


def default_origin(polygons: Sequence[LonLatPolygon]) -> GeoOrigin:
    """The south-west corner of the search polygons' bounding box, used when the mission gives no origin."""
    pts = [p for poly in polygons if poly.role == "search" for p in poly.exterior]
    return GeoOrigin(lat_deg=min(p[1] for p in pts), lon_deg=min(p[0] for p in pts))


def _to_enu(origin: GeoOrigin, ring: Sequence[tuple[float, float]], ccw: bool) -> RingM:
    pts = []
    for lon, lat in ring:
        e, n, _ = enu_from_wgs84(origin, lat, lon, origin.alt_m)
        pts.append((e, n))
    if (signed_area(pts) > 0.0) != ccw:
        pts.reverse()
    return tuple(pts)


def to_mission_frame(polygons: Sequence[LonLatPolygon], origin: GeoOrigin) -> list[AreaPolygon]:
    """Project WGS84 polygons to mission-frame metres (east, north) around ``origin``."""
    return [
        AreaPolygon(
            role=p.role,
            exterior=_to_enu(origin, p.exterior, ccw=True),
            holes=tuple(_to_enu(origin, h, ccw=False) for h in p.holes),
            name=p.name,
        )
        for p in polygons
    ]
