"""Child process for the crash test: writes detection batches forever, printing ids after each commit."""

from __future__ import annotations

import sys

from sarmesh.ncc.store import MissionStore
from tests.ncc.detections import det


def main() -> None:
    path, prefix = sys.argv[1], sys.argv[2]
    with MissionStore(path) as store:
        n = 0
        while True:
            batch = [det(f"{prefix}-{n + i}", (n + i) % 200, (n + i) // 200, robot="ugv1") for i in range(50)]
            acked = store.add_detections(batch)
            # Only now (committed) may the ids be acknowledged.
            sys.stdout.write(" ".join(acked) + "\n")
            sys.stdout.flush()
            n += 50


if __name__ == "__main__":
    main()
