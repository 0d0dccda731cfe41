"""Hardware backends chosen by URL, loaded lazily (python-can style).

A backend family (``segway``, ``drone``, ``camera``) maps a URL scheme to ``"module:Class"``. The module
is imported only when that scheme is chosen, so a Pi without pymavlink still runs the Segway agent.
Outside packages add schemes through the entry-point group ``sarmesh.backends.<family>``.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any
from urllib.parse import parse_qsl, urlsplit

from sarmesh.errors import BackendLoadError, ConfigError, UnknownBackendError

#: Built-in backends, by family. Like python-can's interface table: names only, nothing imported here.
_BUILTIN: dict[str, dict[str, str]] = {
    "agent": {
        "kinematic": "sarmesh.agents.kinematic:KinematicAgent",
        "segway": "sarmesh.agents.segway.agent:SegwayAgent",
        "drone": "sarmesh.agents.drone.agent:DroneAgent",
    },
    "segway": {
        scheme: "sarmesh.agents.segway.link:SegwayLink" for scheme in ("socketcan", "socketcand", "virtual", "sim")
    },
}


@dataclass(frozen=True)
class BackendURL:
    """A parsed backend URL: ``scheme://host:port/path?query``."""

    raw: str
    scheme: str
    host: str
    port: int | None
    path: str
    query: dict[str, str]


def parse_url(url: str) -> BackendURL:
    """Split a backend URL; raise :class:`ConfigError` showing the URL when it has no scheme."""
    if "://" not in url:
        raise ConfigError(f"backend URL {url!r} has no scheme (expected e.g. 'sim://' or 'udp://host:port')")
    parts = urlsplit(url)
    try:
        port = parts.port
    except ValueError as exc:
        raise ConfigError(f"backend URL {url!r} has a bad port: {exc}") from exc
    return BackendURL(
        raw=url,
        scheme=parts.scheme.lower(),
        host=parts.hostname or "",
        port=port,
        path=parts.path,
        query=dict(parse_qsl(parts.query)),
    )


def register(family: str, scheme: str, target: str) -> None:
    """Register ``target`` (``"package.module:Class"``) for ``scheme`` in ``family``."""
    if ":" not in target:
        raise ConfigError(f"backend target {target!r} must look like 'package.module:Class'")
    _BUILTIN.setdefault(family, {})[scheme.lower()] = target


def schemes(family: str) -> dict[str, str]:
    """Every scheme known for ``family``: built-ins plus entry points, entry points winning."""
    known = dict(_BUILTIN.get(family, {}))
    for ep in entry_points(group=f"sarmesh.backends.{family}"):
        known[ep.name.lower()] = ep.value
    return known


def resolve(family: str, name: str) -> Any:
    """Import and return the object registered as ``name`` in ``family`` (a scheme or a type name)."""
    known = schemes(family)
    target = known.get(name.lower())
    if target is None:
        choices = ", ".join(sorted(known)) or "none registered"
        raise UnknownBackendError(f"no {family} backend named {name!r} ({choices})")
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
        return getattr(module, attr)
    except (ImportError, AttributeError) as exc:
        raise BackendLoadError(f"{family} backend {name!r} ({target}) failed to load: {exc}") from exc


def load(family: str, url: str) -> tuple[Any, BackendURL]:
    """Import and return the class registered for the URL's scheme, with the parsed URL.

    Raises :class:`UnknownBackendError` for an unregistered scheme and :class:`BackendLoadError` when
    the module or its hardware library fails to import.
    """
    parsed = parse_url(url)
    try:
        return resolve(family, parsed.scheme), parsed
    except UnknownBackendError as exc:
        raise UnknownBackendError(f"{exc} (in {url!r})") from exc
