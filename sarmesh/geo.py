"""Mission frame helpers: local ENU metres anchored at a geodetic origin, to and from WGS84.

Exact ECEF round trip (no flat-earth approximation), so drones far from the origin stay consistent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

_A = 6378137.0  # WGS84 semi-major axis, m
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)


@dataclass(frozen=True)
class GeoOrigin:
    """The geodetic point the mission frame's (0, 0, 0) sits on."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        if not (-90.0 <= self.lat_deg <= 90.0) or not (-180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"geodetic origin out of range: lat {self.lat_deg}, lon {self.lon_deg}")


def _ecef(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    s, c = math.sin(lat), math.cos(lat)
    n = _A / math.sqrt(1.0 - _E2 * s * s)
    return ((n + alt_m) * c * math.cos(lon), (n + alt_m) * c * math.sin(lon), (n * (1.0 - _E2) + alt_m) * s)


def enu_from_wgs84(origin: GeoOrigin, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    """East, north, up (m) of a WGS84 point relative to ``origin``."""
    x0, y0, z0 = _ecef(origin.lat_deg, origin.lon_deg, origin.alt_m)
    x, y, z = _ecef(lat_deg, lon_deg, alt_m)
    dx, dy, dz = x - x0, y - y0, z - z0
    lat, lon = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    east = -so * dx + co * dy
    north = -sl * co * dx - sl * so * dy + cl * dz
    up = cl * co * dx + cl * so * dy + sl * dz
    return east, north, up


def wgs84_from_enu(origin: GeoOrigin, east_m: float, north_m: float, up_m: float) -> tuple[float, float, float]:
    """Latitude (deg), longitude (deg) and altitude (m) of a mission-frame point."""
    lat0, lon0 = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
    sl, cl, so, co = math.sin(lat0), math.cos(lat0), math.sin(lon0), math.cos(lon0)
    dx = -so * east_m - sl * co * north_m + cl * co * up_m
    dy = co * east_m - sl * so * north_m + cl * so * up_m
    dz = cl * north_m + sl * up_m
    x0, y0, z0 = _ecef(origin.lat_deg, origin.lon_deg, origin.alt_m)
    x, y, z = x0 + dx, y0 + dy, z0 + dz
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    # Bowring's iteration converges to sub-millimetre in a few steps.
    lat = math.atan2(z, p * (1.0 - _E2))
    alt = 0.0
    for _ in range(5):
        s = math.sin(lat)
        n = _A / math.sqrt(1.0 - _E2 * s * s)
        alt = p / math.cos(lat) - n
        lat = math.atan2(z, p * (1.0 - _E2 * n / (n + alt)))
    return math.degrees(lat), math.degrees(lon), alt
