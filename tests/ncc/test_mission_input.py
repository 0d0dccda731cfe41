from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from sarmesh.errors import ConfigError, PlanningError
from sarmesh.geo import GeoOrigin
from sarmesh.ncc.geojson_area import parse_geojson
from sarmesh.ncc.mission import load_area, load_mission_toml, mission_from_geojson, mission_from_grid
from sarmesh.ncc.movingai_map import format_movingai, parse_movingai
from sarmesh.ncc.occupancy_png import occupancy_from_pixels

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
ORIGIN = GeoOrigin(47.37, 8.54)


def square(lon0: float, lat0: float, d: float, role: str = "search") -> dict[str, object]:
    ring = [[lon0, lat0], [lon0 + d, lat0], [lon0 + d, lat0 + d], [lon0, lat0 + d], [lon0, lat0]]
    return {"type": "Feature", "properties": {"role": role}, "geometry": {"type": "Polygon", "coordinates": [ring]}}


def test_geojson_square_rasterises_to_expected_area() -> None:
    doc = {
        "type": "FeatureCollection",
        "features": [square(8.54, 47.37, 0.001), square(8.5403, 47.3703, 0.0002, "keep_out")],
    }
    m = mission_from_geojson("sq", doc, 2.0, ORIGIN)
    # 0.001° lon at 47.37° ≈ 75.4 m, 0.001° lat ≈ 111.2 m → ≈ 8380 m² ≈ 2095 cells of 4 m².
    assert abs(int(m.search.sum()) - 2095) < 60
    assert 70 < int(m.keep_out.sum()) < 100  # 15.1 m × 22.2 m ≈ 84 cells
    assert not (m.coverable() & m.keep_out).any()


def test_clockwise_exterior_is_accepted_and_normalised() -> None:
    ring = [[8.54, 47.37], [8.54, 47.371], [8.541, 47.371], [8.541, 47.37], [8.54, 47.37]]
    m = mission_from_geojson("cw", {"type": "Polygon", "coordinates": [ring]}, 2.0, ORIGIN)
    assert m.search.sum() > 1000


@pytest.mark.parametrize(
    ("doc", "match"),
    [
        ("{not json", "not JSON"),
        (json.dumps({"type": "Point", "coordinates": [1, 2]}), "type must be"),
        (json.dumps({"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [1, 1], [0, 0.5]]]}), "closed"),
        (json.dumps({"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [0, 0]]]}), "at least 4"),
        (
            json.dumps({"type": "Polygon", "coordinates": [[[0, 0], [1, 1], [1, 0], [0, 1], [0, 0]]]}),
            "self-intersecting",
        ),
        (json.dumps({"type": "Polygon", "coordinates": [[[0, 0], [200, 0], [1, 1], [0, 0]]]}), "out of range"),
        (json.dumps({"type": "Polygon", "coordinates": [[[0, 0], ["a", 0], [1, 1], [0, 0]]]}), "numbers"),
        (
            json.dumps(
                {
                    "type": "Polygon",
                    "coordinates": [[[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]], [[2, 2], [3, 2], [3, 3], [2, 2]]],
                }
            ),
            "outside the exterior",
        ),
        (json.dumps({"type": "FeatureCollection", "features": [square(0, 0, 1, "keep_out")]}), "no search polygon"),
        (json.dumps({"type": "FeatureCollection", "features": [square(0, 0, 1, "lava")]}), "role"),
    ],
)
def test_bad_geojson_is_rejected_with_reason(doc: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_geojson(doc)


def test_area_with_no_free_cell_is_a_planning_error() -> None:
    with pytest.raises(PlanningError, match="no free cell"):
        mission_from_grid("full", np.full((5, 5), 100, dtype=np.int8), 1.0)
    doc = {
        "type": "FeatureCollection",
        "features": [square(8.54, 47.37, 0.0005), square(8.5399, 47.3699, 0.0008, "keep_out")],
    }
    with pytest.raises(PlanningError, match="no free cell"):
        mission_from_geojson("kept", doc, 2.0, ORIGIN)


def test_movingai_round_trip_and_terrain() -> None:
    text = "type octile\nheight 3\nwidth 4\nmap\n@..T\n.W..\n....\n"
    gm = parse_movingai(text)
    assert gm.occupancy[2, 0] == 100  # top line is the north row
    assert gm.ground_blocked[2, 3] and gm.ground_blocked[1, 1]
    again = parse_movingai(format_movingai(gm.occupancy, gm.ground_blocked))
    assert np.array_equal(again.occupancy, gm.occupancy)
    assert np.array_equal(again.ground_blocked, gm.ground_blocked)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("type octile\nheight 2\nwidth 2\nmap\n..\n", "2 rows"),
        ("type octile\nheight 1\nwidth 2\nmap\n...\n", "3 cells"),
        ("type octile\nheight 1\nwidth 2\nmap\n.?\n", "unknown terrain"),
        ("type tile\nheight 1\nwidth 1\nmap\n.\n", "octile"),
        ("height 1\n", "no 'map'"),
    ],
)
def test_bad_movingai(text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_movingai(text)


def test_occupancy_png(tmp_path: Path) -> None:
    img = np.full((4, 6), 254, dtype=np.uint8)
    img[0, 0] = 0  # top-left black → occupied, north row
    img[1, 1] = 205  # ROS grey → unknown
    path = tmp_path / "map.png"
    assert cv2.imwrite(str(path), img)
    m = load_area(path, 0.5)
    assert m.occupancy[3, 0] == 100 and m.occupancy[2, 1] == -1 and m.occupancy[0, 0] == 0
    assert m.coverable()[2, 1]  # unknown is searchable
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(ConfigError, match="cannot decode"):
        load_area(bad)
    with pytest.raises(ConfigError, match="2-D"):
        occupancy_from_pixels(np.zeros((2, 2, 3), dtype=np.uint8))


def test_deploy_config_and_maps_load() -> None:
    m = load_mission_toml(DEPLOY / "ncc.toml")
    assert m.origin is not None and m.keep_out.any() and m.ground_blocked.any()
    assert m.coverable("ground").sum() < m.coverable("air").sum()
    assert load_area(DEPLOY / "maps" / "rubble_32.map").grid.shape == (32, 32)


def test_unknown_config_keys_and_extensions(tmp_path: Path) -> None:
    (tmp_path / "x.toml").write_text('[mission]\narea = "a.map"\ncell_size = 2\n')
    with pytest.raises(ConfigError, match="unknown keys"):
        load_mission_toml(tmp_path / "x.toml")
    with pytest.raises(ConfigError, match="unknown area file type"):
        load_area(tmp_path / "area.shp")


def test_agent_style_mission_table_is_accepted(tmp_path: Path) -> None:
    (tmp_path / "a.map").write_text("type octile\nheight 2\nwidth 3\nmap\n...\n.@.\n")
    (tmp_path / "m.toml").write_text(
        '[mission]\nid = "quake"\narea = "a.map"\norigin_lat_deg = -34.6\norigin_lon_deg = -58.4\norigin_alt_m = 25\n'
    )
    m = load_mission_toml(tmp_path / "m.toml")
    assert m.name == "quake"
    assert m.origin == GeoOrigin(-34.6, -58.4, 25.0)
    (tmp_path / "m.toml").write_text(
        '[mission]\narea = "a.map"\norigin_lat_deg = 1.0\norigin_lon_deg = 2.0\n'
        "origin = { lat_deg = 1.0, lon_deg = 2.0 }\n"
    )
    with pytest.raises(ConfigError, match="origin once"):
        load_mission_toml(tmp_path / "m.toml")
