"""Mission definition: the search area rasterised onto the mission grid, with keep-out and platform masks.

Sources: a GeoJSON area (WGS84, projected to local ENU around the geodetic origin), a MovingAI ``.map``
file or an occupancy image. Occupancy follows nav_msgs/OccupancyGrid (−1 unknown, 0 free … 100 occupied);
a cell is blocked when its occupancy is at least ``occupied_threshold``. Unknown cells are searchable:
in a disaster area, unmapped space is exactly what must be searched.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from sarmesh.errors import ConfigError, PlanningError
from sarmesh.geo import GeoOrigin
from sarmesh.ncc.geojson_area import AreaPolygon, default_origin, parse_geojson, to_mission_frame
from sarmesh.ncc.grid_geometry import GridGeometry
from sarmesh.ncc.movingai_map import parse_movingai
from sarmesh.ncc.occupancy_png import read_occupancy_png
from sarmesh.ncc.polygon_raster import bounding_grid, rasterize

Platform = Literal["ground", "air"]
PLATFORMS: tuple[Platform, ...] = ("ground", "air")

BoolGrid = npt.NDArray[np.bool_]


def _frozen(a: npt.NDArray[Any]) -> npt.NDArray[Any]:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class MissionDefinition:
    """What must be searched, on which grid. Layers are read-only ``grid.shape`` arrays.

    ``search``: inside the search area. ``keep_out``: nobody may enter. ``ground_blocked``: rubble, water,
    trees — air robots only. ``transit_outside_area``: robots may drive/fly outside the search area (inside
    the grid) to get between its pieces. ``air_over_obstacles``: air robots may fly over occupied cells.
    """

    name: str
    grid: GridGeometry
    occupancy: npt.NDArray[np.int8]
    search: BoolGrid
    keep_out: BoolGrid
    ground_blocked: BoolGrid
    origin: GeoOrigin | None = None
    occupied_threshold: int = 65
    transit_outside_area: bool = False
    air_over_obstacles: bool = True
    polygons: tuple[AreaPolygon, ...] = field(default=())

    def __post_init__(self) -> None:
        shape = self.grid.shape
        for name in ("occupancy", "search", "keep_out", "ground_blocked"):
            layer = getattr(self, name)
            if layer.shape != shape:
                raise ConfigError(f"mission layer {name} has shape {layer.shape}, grid is {shape}")
            object.__setattr__(self, name, _frozen(layer))
        if not 1 <= self.occupied_threshold <= 100:
            raise ConfigError(f"occupied_threshold must be in 1..100, got {self.occupied_threshold}")
        if int(self.occupancy.min()) < -1 or int(self.occupancy.max()) > 100:
            raise ConfigError("occupancy values must be -1 (unknown) or 0..100")
        if not self.coverable().any():
            raise PlanningError(
                f"mission {self.name!r} has no free cell to search "
                f"({int(self.search.sum())} cells in the area, all blocked or kept out)"
            )

    @property
    def blocked(self) -> BoolGrid:
        """Cells occupied at or above the threshold."""
        return np.asarray(self.occupancy >= self.occupied_threshold)

    def coverable(self, platform: Platform | None = None) -> BoolGrid:
        """Cells someone must search (``platform=None``) or that ``platform`` can search."""
        cells = self.search & ~self.blocked & ~self.keep_out
        if platform == "ground":
            cells &= ~self.ground_blocked
        return np.asarray(cells)

    def traversable(self, platform: Platform) -> BoolGrid:
        """Cells ``platform`` may pass through (a superset of what it can search)."""
        allowed = self.search | self.transit_outside_area
        if platform == "air":
            ok = allowed & ~self.keep_out
            if not self.air_over_obstacles:
                ok &= ~self.blocked
            return np.asarray(ok)
        return np.asarray(allowed & ~self.keep_out & ~self.blocked & ~self.ground_blocked)


def mission_from_polygons(
    name: str,
    polygons: Sequence[AreaPolygon],
    cell_size_m: float,
    origin: GeoOrigin | None = None,
    **options: Any,
) -> MissionDefinition:
    """Rasterise mission-frame polygons (roles search / keep_out / ground_blocked) onto a bounding grid."""
    search_polys = [p for p in polygons if p.role == "search"]
    if not search_polys:
        raise ConfigError("mission needs at least one search polygon")
    grid = bounding_grid(search_polys, cell_size_m)
    search = rasterize(search_polys, grid)
    keep_out = rasterize([p for p in polygons if p.role == "keep_out"], grid)
    ground = rasterize([p for p in polygons if p.role == "ground_blocked"], grid)
    occ = np.zeros(grid.shape, dtype=np.int8)
    return MissionDefinition(
        name=name,
        grid=grid,
        occupancy=occ,
        search=search,
        keep_out=keep_out,
        ground_blocked=ground,
        origin=origin,
        polygons=tuple(polygons),
        **options,
    )


def mission_from_geojson(
    name: str,
    source: str | bytes | Mapping[str, Any],
    cell_size_m: float,
    origin: GeoOrigin | None = None,
    **options: Any,
) -> MissionDefinition:
    """Parse and validate GeoJSON (see :mod:`sarmesh.ncc.geojson_area`) and rasterise it."""
    lonlat = parse_geojson(source)
    origin = origin or default_origin(lonlat)
    return mission_from_polygons(name, to_mission_frame(lonlat, origin), cell_size_m, origin, **options)


def mission_from_grid(
    name: str,
    occupancy: npt.NDArray[np.int8],
    cell_size_m: float,
    origin_x_m: float = 0.0,
    origin_y_m: float = 0.0,
    ground_blocked: BoolGrid | None = None,
    keep_out: BoolGrid | None = None,
    origin: GeoOrigin | None = None,
    **options: Any,
) -> MissionDefinition:
    """A mission whose search area is the whole (south-up) occupancy grid."""
    occ = np.asarray(occupancy, dtype=np.int8)
    if occ.ndim != 2:
        raise ConfigError(f"occupancy grid must be 2-D, got shape {occ.shape}")
    grid = GridGeometry(origin_x_m, origin_y_m, cell_size_m, occ.shape[1], occ.shape[0])
    zeros = np.zeros(occ.shape, dtype=bool)
    return MissionDefinition(
        name=name,
        grid=grid,
        occupancy=occ,
        search=np.ones(occ.shape, dtype=bool),
        keep_out=zeros if keep_out is None else keep_out,
        ground_blocked=zeros if ground_blocked is None else ground_blocked,
        origin=origin,
        **options,
    )


def load_area(
    path: str | Path, cell_size_m: float = 1.0, origin: GeoOrigin | None = None, **options: Any
) -> MissionDefinition:
    """Load an area file by extension: ``.geojson``/``.json``, ``.map`` (MovingAI), ``.png``/``.pgm``/``.bmp``."""
    p = Path(path)
    suffix = p.suffix.lower()
    name = options.pop("name", p.stem)
    try:
        if suffix in (".geojson", ".json"):
            return mission_from_geojson(name, p.read_bytes(), cell_size_m, origin, **options)
        if suffix == ".map":
            gm = parse_movingai(p.read_text(encoding="utf-8"), str(p))
            return mission_from_grid(
                name, gm.occupancy, cell_size_m, ground_blocked=gm.ground_blocked, origin=origin, **options
            )
        if suffix in (".png", ".pgm", ".bmp"):
            return mission_from_grid(name, read_occupancy_png(p), cell_size_m, origin=origin, **options)
    except OSError as exc:
        raise ConfigError(f"cannot read area file {p}: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"area file {p} is not UTF-8 text: {exc}") from exc
    raise ConfigError(f"unknown area file type {suffix!r} for {p} (want .geojson, .map, .png or .pgm)")


_MISSION_KEYS = frozenset(
    {
        "name",
        "id",
        "origin_lat_deg",
        "origin_lon_deg",
        "origin_alt_m",
        "area",
        "cell_size_m",
        "origin",
        "keep_out",
        "occupied_threshold",
        "transit_outside_area",
        "air_over_obstacles",
    }
)


def mission_from_config(section: Mapping[str, Any], base_dir: str | Path = ".") -> MissionDefinition:
    """Build a mission from a ``[mission]`` TOML table (paths relative to ``base_dir``).

    Keys: ``area`` (file), ``cell_size_m``, ``name``, ``origin = {lat_deg, lon_deg, alt_m}``, ``keep_out``
    (list of GeoJSON files whose polygons are all keep-out), ``occupied_threshold``, ``transit_outside_area``,
    ``air_over_obstacles``. The agents' spelling is accepted too, so one ``[mission]`` table serves every
    process: ``id`` (the mission id, used as the name when ``name`` is absent) and flat ``origin_lat_deg``,
    ``origin_lon_deg``, ``origin_alt_m``.
    """
    unknown = set(section) - _MISSION_KEYS
    if unknown:
        raise ConfigError(f"[mission]: unknown keys {sorted(unknown)}; known: {sorted(_MISSION_KEYS)}")
    if "area" not in section:
        raise ConfigError("[mission]: 'area' (a .geojson, .map or .png file) is required")
    base = Path(base_dir)
    origin = None
    flat = [k for k in ("origin_lat_deg", "origin_lon_deg", "origin_alt_m") if k in section]
    if flat and "origin" in section:
        raise ConfigError("[mission]: give the origin once, as origin = {...} or as origin_lat_deg/origin_lon_deg")
    if flat:
        try:
            origin = GeoOrigin(
                float(section["origin_lat_deg"]),
                float(section["origin_lon_deg"]),
                float(section.get("origin_alt_m", 0)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"[mission] origin_lat_deg/origin_lon_deg invalid: {exc}") from exc
    if "origin" in section:
        o = section["origin"]
        if not isinstance(o, Mapping):
            raise ConfigError("[mission].origin must be a table {lat_deg, lon_deg, alt_m}")
        try:
            origin = GeoOrigin(float(o["lat_deg"]), float(o["lon_deg"]), float(o.get("alt_m", 0.0)))
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"[mission].origin invalid: {exc}") from exc
    cell = section.get("cell_size_m", 1.0)
    if not isinstance(cell, int | float) or isinstance(cell, bool) or cell <= 0:
        raise ConfigError(f"[mission].cell_size_m must be a positive number, got {cell!r}")
    options = {
        k: section[k] for k in ("occupied_threshold", "transit_outside_area", "air_over_obstacles") if k in section
    }
    if "name" in section or "id" in section:
        options["name"] = str(section.get("name", section.get("id")))
    mission = load_area(base / str(section["area"]), float(cell), origin, **options)
    extra = section.get("keep_out", [])
    if extra:
        if mission.origin is None:
            raise ConfigError("[mission].keep_out GeoJSON files need a geodetic origin")
        keep = np.array(mission.keep_out)
        for f in extra:
            try:
                polys = to_mission_frame(parse_geojson((base / str(f)).read_bytes()), mission.origin)
            except OSError as exc:
                raise ConfigError(f"cannot read keep-out file {f}: {exc}") from exc
            keep |= rasterize([AreaPolygon("keep_out", p.exterior, p.holes, p.name) for p in polys], mission.grid)
        mission = MissionDefinition(
            name=mission.name,
            grid=mission.grid,
            occupancy=mission.occupancy,
            search=mission.search,
            keep_out=keep,
            ground_blocked=mission.ground_blocked,
            origin=mission.origin,
            occupied_threshold=mission.occupied_threshold,
            transit_outside_area=mission.transit_outside_area,
            air_over_obstacles=mission.air_over_obstacles,
            polygons=mission.polygons,
        )
    return mission


def load_mission_toml(path: str | Path) -> MissionDefinition:
    """Read the ``[mission]`` table of an NCC TOML config file."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read NCC config {p}: {exc}") from exc
    section = doc.get("mission")
    if not isinstance(section, Mapping):
        raise ConfigError(f"{p}: no [mission] table")
    return mission_from_config(section, p.parent)
