"""Model-level rules: one area per survey, cells inside grids, symmetric covariances, capability lookups."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from sarmesh.schemas import (
    CoverageAssignment,
    Detection3D,
    GridSpec,
    MapLayerDelta,
    MapLayerSnapshot,
    Polygon,
    RobotDescriptor,
    SurveyParams,
    required_capability,
)
from sarmesh.schemas.samples import samples
from sarmesh.schemas.tasks import CaptureParams, GotoParams, ReturnHomeParams, TakeoffParams

GRID = GridSpec(origin_x_m=0, origin_y_m=0, cell_size_m=2.0, width=3, height=2)


def test_survey_needs_exactly_one_area() -> None:
    square = Polygon(vertices_m=((0, 0), (1, 0), (1, 1)))
    with pytest.raises(ValidationError, match="exactly one area"):
        SurveyParams(sweep_width_m=1.0)
    with pytest.raises(ValidationError, match="exactly one area"):
        SurveyParams(sweep_width_m=1.0, polygon=square, grid=GRID, cells=((0, 0),))
    assert SurveyParams(sweep_width_m=1.0, polygon=square).polygon == square


def test_cells_must_lie_inside_the_grid() -> None:
    with pytest.raises(ValidationError, match="outside"):
        SurveyParams(sweep_width_m=1.0, grid=GRID, cells=((2, 0),))
    with pytest.raises(ValidationError, match="outside"):
        CoverageAssignment(robot_id="r", plan_id="p", version=1, stamp_ms=0, grid=GRID, cells=((0, 3),))


def test_degenerate_polygon_is_refused() -> None:
    with pytest.raises(ValidationError, match="zero area"):
        Polygon(vertices_m=((0, 0), (1, 1), (2, 2)))


def test_grid_cell_geometry() -> None:
    assert GRID.cell_center(1, 2) == (5.0, 3.0)
    assert GRID.cell_of(5.0, 3.0) == (1, 2)
    assert GRID.cell_of(-0.1, 0.0) is None
    assert GRID.cell_of(6.0, 0.0) is None


def test_covariance_must_be_symmetric_and_non_negative() -> None:
    base = samples()["Detection3D"].model_dump()
    with pytest.raises(ValidationError, match="symmetric"):
        Detection3D.model_validate({**base, "covariance_m2": (1, 0.5, 0, 0, 1, 0, 0, 0, 1)})
    with pytest.raises(ValidationError, match="non-negative"):
        Detection3D.model_validate({**base, "covariance_m2": (-1, 0, 0, 0, 1, 0, 0, 0, 1)})


def test_layer_snapshot_size_must_match_grid() -> None:
    with pytest.raises(ValidationError, match="bytes"):
        MapLayerSnapshot(layer="occupancy", version=1, stamp_ms=0, grid=GRID, dtype="int8", data=b"\x00" * 5)
    ok = MapLayerSnapshot(layer="occupancy", version=1, stamp_ms=0, grid=GRID, dtype="int32", data=b"\x00" * 24)
    assert len(ok.data) == 24


def test_delta_must_move_forward() -> None:
    with pytest.raises(ValidationError, match="greater"):
        MapLayerDelta(layer="coverage", version=3, base_version=3, stamp_ms=0, cells=())


def test_descriptor_refuses_duplicate_capabilities_and_answers_lookups() -> None:
    desc = samples()["RobotDescriptor"]
    assert isinstance(desc, RobotDescriptor)
    assert desc.has("survey.area") and not desc.has("flight")
    raw = desc.model_dump()
    raw["capabilities"] = [raw["capabilities"][0], raw["capabilities"][0]]
    with pytest.raises(ValidationError, match="twice"):
        RobotDescriptor.model_validate(raw)


@pytest.mark.parametrize(
    ("params", "capability"),
    [
        (GotoParams(x_m=1, y_m=2), ("locomotion.goto",)),
        (TakeoffParams(altitude_m=10), ("flight",)),
        (ReturnHomeParams(), ("flight", "locomotion.goto")),
        (CaptureParams(camera="camera.thermal"), ("camera.thermal",)),
    ],
)
def test_required_capability(params: object, capability: tuple[str, ...]) -> None:
    assert required_capability(params) == capability  # type: ignore[arg-type]
