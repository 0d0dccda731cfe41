"""The exported JSON Schemas and samples in the package are current, and each sample validates."""

from __future__ import annotations

import json
from pathlib import Path

from sarmesh.schemas import export
from sarmesh.schemas.samples import samples


def test_exported_files_are_current() -> None:
    assert export.stale() == [], "run: python -m sarmesh.schemas.export"


def test_each_exported_sample_validates_against_its_model() -> None:
    for name, sample in samples().items():
        text = (export.EXPORT_DIR / f"{name}.sample.json").read_text()
        assert type(sample).model_validate_json(text) == sample


def test_stale_detects_a_changed_file(tmp_path: Path) -> None:
    export.write(tmp_path)
    assert export.stale(tmp_path) == []
    victim = tmp_path / "Telemetry.schema.json"
    victim.write_text(json.dumps({"changed": True}))
    (tmp_path / "Obsolete.schema.json").write_text("{}")
    assert export.stale(tmp_path) == ["Obsolete.schema.json", "Telemetry.schema.json"]
