from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from sarmesh.errors import ConfigError
from sarmesh.ncc.cell_outline import outline
from sarmesh.ncc.cli import add_commands
from sarmesh.ncc.coverage_planner import PlannerRobot
from sarmesh.ncc.export import entities_csv, markdown_report, mission_geojson
from sarmesh.ncc.geojson_area import parse_geojson
from sarmesh.ncc.mission import load_mission_toml, mission_from_grid
from sarmesh.ncc.mission_state import MissionState
from sarmesh.ncc.polygon_validity import signed_area
from sarmesh.ncc.store import MissionStore
from tests.ncc.detections import det

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def _area(ring: list[tuple[int, int]]) -> float:
    return signed_area([(float(c), float(r)) for r, c in ring])


def test_outline_areas_holes_and_corner_touching() -> None:
    m = np.zeros((6, 6), dtype=bool)
    m[1:5, 1:5] = True
    m[2:4, 2:4] = False  # hole
    m[5, 5] = True  # touches the square only at a corner
    polys = outline(m)
    total = sum(_area(ext) + sum(_area(h) for h in holes) for ext, holes in polys)
    assert total == m.sum()
    assert len(polys) == 2
    square = max(polys, key=lambda p: _area(p[0]))
    assert len(square[1]) == 1 and _area(square[1][0]) == -4


def test_geojson_export_is_valid_input_again(tmp_path: Path) -> None:
    mission = load_mission_toml(DEPLOY / "ncc.toml")
    with MissionStore(tmp_path / "m.db") as store:
        st = MissionState(mission, store)
        st.join(PlannerRobot("a", "ground", (0, 0), 1.0, 4.0))
        st.ingest_detections([det("v1", 30, 30), det("o1", 60, 40, kind="obstacle")])
        st.on_pose("a", 1, 2.0, 2.0, footprint_m=4.0)
        st.on_pose("a", 2, 6.0, 2.0, footprint_m=4.0)
        assert st.plan is not None
        doc = mission_geojson(mission, st.registry, store, st.plan.owner, [r.robot_id for r in st.plan.robots])
        layers = [f["properties"]["layer"] for f in doc["features"]]
        assert {"search_area", "assignment", "covered", "victim", "obstacle", "track"} <= set(layers)
        # Our own area polygons pass our own strict GeoJSON validation (closed, simple rings).
        areas = {
            "type": "FeatureCollection",
            "features": [f for f in doc["features"] if f["geometry"]["type"] == "MultiPolygon"],
        }
        assert parse_geojson(json.dumps(areas))
        csv_text = entities_csv(st.registry, mission.origin)
        assert csv_text.count("\n") == 3 and "47.37" in csv_text
        md = markdown_report(mission, store, st.registry)
        assert "| v1 |" in md or "| v" in md
    with pytest.raises(ConfigError, match="geodetic origin"):
        mission_geojson(mission_from_grid("g", np.zeros((3, 3), dtype=np.int8), 1.0), st.registry)


def _run(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(required=True)
    add_commands(sub)
    args = p.parse_args(argv)
    rc: int = args.func(args)
    return rc


def test_cli_plan_and_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "plan.png"
    rc = _run(
        [
            "mission",
            "plan",
            str(DEPLOY / "maps" / "rubble_32.map"),
            "--robot",
            "a:ground:1:1:0,0",
            "--robot",
            "d:air:3:1:31,31",
            "--png",
            str(png),
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0 and png.stat().st_size > 0
    assert "makespan" in out and "ratio" in out
    assert _run(["mission", "plan", str(DEPLOY / "maps" / "rubble_32.map"), "--robot", "a:boat"]) == 2
    assert "platform" in capsys.readouterr().err
    db = tmp_path / "m.db"
    with MissionStore(db) as store:
        store.add_detections([det("v1", 1, 1)])
    assert _run(["mission", "report", "--db", str(db)]) == 0
    assert "Detections stored: 1" in capsys.readouterr().out
    assert (
        _run(["mission", "report", "--db", str(db), "--format", "geojson", "--config", str(DEPLOY / "ncc.toml")]) == 0
    )
    assert json.loads(capsys.readouterr().out)["type"] == "FeatureCollection"
    assert _run(["mission", "report", "--db", str(tmp_path / "none.db")]) == 2


def test_report_counts_only_searchable_cells(tmp_path: Path) -> None:
    occ = np.zeros((2, 3), dtype=np.int8)
    occ[0, 1] = 100  # rubble: needs no search, but a drone sweeps over it
    mission = mission_from_grid("g", occ, 1.0)
    with MissionStore(tmp_path / "m.db") as store:
        st = MissionState(mission, store)
        st.join(PlannerRobot("a", "air", (0, 0), 1.0, 1.0))
        st.mark_covered("a", [(r, c) for r in range(2) for c in range(3)], "survey", 1)
        md = markdown_report(mission, store, st.registry)
    assert "Searchable cells: 5 (1 m cells); covered: 5 (100.0 %); other cells swept: 1." in md
