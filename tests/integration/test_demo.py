"""``sarmesh demo`` end to end, as ``make demo`` runs it: every process, the NCC's plan, robot loss, e-stop."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

pytestmark = pytest.mark.integration


@pytest.mark.timeout(420)  # the demo's own limit is 240 s of coverage plus start-up and the report
def test_demo_covers_the_area_and_stops_every_robot() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "sarmesh", "demo"], capture_output=True, text=True, timeout=600, check=False
    )
    out = done.stdout
    assert done.returncode == 0, out[-3000:] + done.stderr[-3000:]
    left = out.index("segway-2 left")  # the killed robot was seen to leave ...
    assert "assignment v" in out[left:]  # ... and the survivors got new assignments
    # The NCC's own report, from its database: every searchable cell covered.
    assert re.search(r"Searchable cells: (\d+) \(1 m cells\); covered: \1 \(100\.0 %\)", out), out[-2000:]
    assert "demo finished: the area is covered" in out
    assert "estopped" in out and "outbox drained" in out
    # The drone's camera found things by moving-mono stereo and the NCC stored them.
    found = re.search(r"drone-1's camera \(moving-mono stereo\): (\d+) detections stored", out)
    assert found is not None and int(found.group(1)) > 0, out[-2000:]
    assert re.search(r"control panel: http://127\.0\.0\.1:\d+/", out), out[:2000]
