"""Run every benchmark (``make bench``), or those whose name contains an argument: ``python -m bench vision``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    here = Path(__file__).parent
    modules = sorted(p.stem for p in here.glob("*.py") if not p.stem.startswith("_"))
    chosen = [m for m in modules if not argv or any(a in m for a in argv)]
    failed = []
    for name in chosen:
        print(f"\n=== bench.{name} ===", flush=True)
        # One process per benchmark so one's threads and sessions never disturb another's timings.
        rc = subprocess.call([sys.executable, "-m", f"bench.{name}"], cwd=here.parent)
        if rc != 0:
            failed.append(name)
    if failed:
        print(f"\nfailed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
