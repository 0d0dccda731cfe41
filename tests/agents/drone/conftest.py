"""Fixtures: copter simulators in their own processes on free loopback ports, and links to them."""

from __future__ import annotations

import math
import select
import signal
import subprocess
import sys
from collections.abc import Iterator, Sequence

import pytest

from sarmesh.agents.drone.link import MavlinkLink, VehicleState
from sarmesh.geo import GeoOrigin, enu_from_wgs84

# Fast but ArduCopter-shaped flight (same parameters, larger values) so the suite stays short.
FAST_PARAMS: dict[str, float] = {
    "WPNAV_SPEED": 2000,
    "WPNAV_SPEED_UP": 1000,
    "WPNAV_SPEED_DN": 1000,
    "WPNAV_ACCEL": 1000,
    "LAND_SPEED": 200,
    "LAND_ALT_LOW": 100,
    "RTL_LOIT_TIME": 0,
    "RTL_ALT": 1000,
    "PSC_POSXY_P": 3.0,
    "PSC_POSZ_P": 3.0,
}


class SimProcess:
    """``python -m sarmesh.agents.drone.sim`` in a child process; restartable on the same port."""

    def __init__(
        self,
        *,
        sysid: int = 1,
        params: dict[str, float] | None = None,
        gps_lock_s: float = 0.3,
        extra: Sequence[str] = (),
    ) -> None:
        self.sysid = sysid
        self.params = {**FAST_PARAMS, **(params or {})}
        self.gps_lock_s = gps_lock_s
        self.extra = list(extra)
        self.port = 0
        self.tcp_port: int | None = None
        self.proc: subprocess.Popen[str] | None = None

    def start(self) -> SimProcess:
        cmd = [
            sys.executable, "-m", "sarmesh.agents.drone.sim", "--port", str(self.port), "--sysid", str(self.sysid),
            "--gps-lock-s", str(self.gps_lock_s), *self.extra,
        ]  # fmt: skip
        if self.tcp_port is not None:
            cmd += ["--tcp-port", str(self.tcp_port)]
        for name, value in self.params.items():
            cmd += ["--param", f"{name}={value}"]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], 20.0)
        line = self.proc.stdout.readline() if ready else ""
        if "udp=" not in line:
            self.stop()
            raise RuntimeError(f"simulator did not start: {line!r}")
        fields = dict(part.split("=", 1) for part in line.split()[1:])
        self.port = int(fields["udp"].rsplit(":", 1)[1])
        if "tcp" in fields:
            self.tcp_port = int(fields["tcp"].rsplit(":", 1)[1])
        return self

    def kill(self) -> None:
        """SIGKILL: the autopilot vanishes without a goodbye."""
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait(timeout=10)
            self._release()

    def stop(self) -> None:
        if self.proc is None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)
        self._release()

    def _release(self) -> None:
        if self.proc is not None and self.proc.stdout is not None:
            self.proc.stdout.close()
        self.proc = None

    @property
    def url(self) -> str:
        return f"udp://127.0.0.1:{self.port}"


@pytest.fixture
def sim() -> Iterator[SimProcess]:
    proc = SimProcess().start()
    try:
        yield proc
    finally:
        proc.stop()


@pytest.fixture
def link(sim: SimProcess) -> Iterator[MavlinkLink]:
    with MavlinkLink(sim.url, link_timeout_s=1.5) as lnk:
        lnk.wait_connected(10)
        lnk.wait_for(lambda s: s.gps_ok and s.home is not None, 10, "GPS fix and home")
        yield lnk


def distance_m(state: VehicleState, lat_deg: float, lon_deg: float, rel_alt_m: float) -> float:
    """3D distance between the vehicle and a point given like a goto target."""
    pos, home = state.position, state.home
    if pos is None or home is None:
        return math.inf
    origin = GeoOrigin(home.lat_deg, home.lon_deg, home.alt_amsl_m)
    e, n, _ = enu_from_wgs84(origin, pos.lat_deg, pos.lon_deg, home.alt_amsl_m)
    te, tn, _ = enu_from_wgs84(origin, lat_deg, lon_deg, home.alt_amsl_m)
    return math.sqrt((e - te) ** 2 + (n - tn) ** 2 + (pos.rel_alt_m - rel_alt_m) ** 2)


def offset(state: VehicleState, east_m: float, north_m: float) -> tuple[float, float]:
    """Latitude/longitude of a point east/north of home."""
    from sarmesh.geo import wgs84_from_enu

    home = state.home
    assert home is not None
    lat, lon, _ = wgs84_from_enu(GeoOrigin(home.lat_deg, home.lon_deg, home.alt_amsl_m), east_m, north_m, 0.0)
    return lat, lon


def take_off(link: MavlinkLink, alt_m: float = 10.0) -> VehicleState:
    link.guided()
    link.arm()
    link.takeoff(alt_m)
    return link.wait_for(
        lambda s: s.position is not None and abs(s.position.rel_alt_m - alt_m) < 0.3, 20, f"altitude {alt_m} m"
    )
