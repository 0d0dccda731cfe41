"""Export JSON Schema and sample files for every message: ``python -m sarmesh.schemas.export``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from sarmesh.schemas.samples import samples

EXPORT_DIR = Path(__file__).with_name("json")


def rendered() -> dict[str, str]:
    """File name → exact text the export writes (schemas deduplicated by model class)."""
    out: dict[str, str] = {}
    for name, sample in samples().items():
        cls = type(sample)
        schema_file = f"{cls.__name__}.schema.json"
        if schema_file not in out:
            out[schema_file] = json.dumps(cls.model_json_schema(mode="validation"), indent=2, sort_keys=True) + "\n"
        out[f"{name}.sample.json"] = json.dumps(sample.model_dump(mode="json"), indent=2, sort_keys=True) + "\n"
    return out


def stale(directory: Path = EXPORT_DIR) -> list[str]:
    """Names of exported files that are missing, differ, or no longer produced."""
    want = rendered()
    have = {p.name for p in directory.glob("*.json")} if directory.exists() else set()
    bad = [n for n, text in want.items() if not (directory / n).exists() or (directory / n).read_text() != text]
    bad += sorted(have - set(want))
    return sorted(bad)


def write(directory: Path = EXPORT_DIR) -> list[str]:
    """Rewrite the export directory; return the file names written."""
    directory.mkdir(parents=True, exist_ok=True)
    want = rendered()
    for old in directory.glob("*.json"):
        if old.name not in want:
            old.unlink()
    for name, text in want.items():
        (directory / name).write_text(text)
    return sorted(want)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if args == ["--check"]:
        bad = stale()
        for name in bad:
            print(f"stale: {name}")
        return 1 if bad else 0
    for name in write():
        print(name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
