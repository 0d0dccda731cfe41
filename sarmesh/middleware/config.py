"""Layered configuration (file < environment ``SARMESH_*`` < CLI ``--set``) and the Zenoh config built from it.

Environment: ``SARMESH_ZENOH__MODE=client`` sets ``zenoh.mode``; ``__`` separates levels, the value is
read as a TOML value when it parses as one (numbers, booleans, ``["a", "b"]``) and as a string otherwise,
and a comma-separated string becomes a list where the field is a list.
"""

from __future__ import annotations

import json
import os
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from sarmesh.errors import ConfigError
from sarmesh.schemas.base import Id
from sarmesh.schemas.codec import describe

ENV_PREFIX = "SARMESH_"
C = TypeVar("C", bound=BaseModel)


class Section(BaseModel):
    """Base for config sections: frozen and closed, so a typo in a file is an error, not a silent default."""

    model_config = ConfigDict(frozen=True, extra="forbid")


class TlsConfig(Section):
    """Paths for Zenoh (mutual) TLS on ``tls/`` endpoints."""

    root_ca_certificate: Path
    certificate: Path
    private_key: Path
    enable_mtls: bool = True
    verify_name_on_connect: bool = False


class ZenohConfig(Section):
    """How this process joins the mesh. Robots and the NCC are routers so they relay for each other."""

    mode: Literal["router", "peer", "client"] = "router"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast: bool = True
    multicast_interface: str = "auto"
    lease_ms: Annotated[int, Field(ge=200, le=600_000)] = 3000
    retry_init_ms: Annotated[int, Field(ge=10, le=60_000)] = 100
    retry_max_ms: Annotated[int, Field(ge=10, le=600_000)] = 1000
    scouting_delay_ms: Annotated[int, Field(ge=0, le=10_000)] = 0
    shared_memory: bool = False
    tls: TlsConfig | None = None
    access_control: dict[str, Any] | None = None

    @field_validator("listen", "connect", mode="before")
    @classmethod
    def _split(cls, value: object) -> object:
        if isinstance(value, str):
            return tuple(v.strip() for v in value.split(",") if v.strip())
        return value

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for ep in value:
            proto, sep, addr = ep.partition("/")
            if not sep or not addr or proto not in {"tcp", "udp", "tls", "quic", "ws", "unixsock-stream"}:
                raise ValueError(f"endpoint {ep!r} is not '<tcp|udp|tls|quic|ws|unixsock-stream>/<address>'")
        return value


class MissionSection(Section):
    """Which mission this process belongs to, and where the mission frame is anchored."""

    id: Id = "default"
    origin_lat_deg: Annotated[float, Field(ge=-90, le=90)] = 0.0
    origin_lon_deg: Annotated[float, Field(ge=-180, le=180)] = 0.0
    origin_alt_m: float = 0.0


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; raise :class:`ConfigError` with the file and the parser's position."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"config file {p} does not exist") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {p} is not valid TOML: {exc}") from exc


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _set_path(tree: dict[str, Any], dotted: str, value: Any) -> None:
    parts = [p for p in dotted.split(".") if p]
    if not parts:
        raise ConfigError(f"empty config path in override {dotted!r}")
    node = tree
    for part in parts[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"override {dotted!r}: {part!r} is a value, not a section")
        node = nxt
    node[parts[-1]] = value


def env_overrides(environ: Mapping[str, str] | None = None) -> dict[str, Any]:
    """``SARMESH_A__B=v`` → ``{"a": {"b": v}}``. ``SARMESH_CONFIG`` (the file path) is not a setting."""
    env = os.environ if environ is None else environ
    tree: dict[str, Any] = {}
    for name, raw in env.items():
        if not name.startswith(ENV_PREFIX) or name in {"SARMESH_CONFIG", "SARMESH_LOG", "SARMESH_TEST_CAN"}:
            continue
        path = name[len(ENV_PREFIX) :].lower().replace("__", ".")
        _set_path(tree, path, _parse_value(raw))
    return tree


def cli_overrides(pairs: Sequence[str]) -> dict[str, Any]:
    """``["zenoh.mode=client", ...]`` → nested dict; raise :class:`ConfigError` for a pair without ``=``."""
    tree: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep:
            raise ConfigError(f"override {pair!r} is not 'section.key=value'")
        _set_path(tree, key.strip(), _parse_value(raw.strip()))
    return tree


def merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """Deep merge; values in ``top`` win, sections merge."""
    out = dict(base)
    for k, v in top.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


def load(
    model: type[C],
    path: str | Path | None = None,
    *,
    overrides: Sequence[str] = (),
    environ: Mapping[str, str] | None = None,
    defaults: Mapping[str, Any] | None = None,
) -> C:
    """Build ``model`` from defaults < file < environment < CLI overrides; errors name the bad field."""
    tree: dict[str, Any] = dict(defaults or {})
    if path is not None:
        tree = merge(tree, read_toml(path))
    tree = merge(tree, env_overrides(environ))
    tree = merge(tree, cli_overrides(overrides))
    try:
        return model.model_validate(tree)
    except ValidationError as exc:
        where = f"config {path}" if path else "config"
        raise ConfigError(f"{where}: {describe(exc, limit=5)}") from exc


def zenoh_json(cfg: ZenohConfig) -> dict[str, Any]:
    """The Zenoh 1.10 settings (key path → JSON value) for ``cfg``; explicit, never left at defaults."""
    settings: dict[str, Any] = {
        "mode": cfg.mode,
        "listen/endpoints": list(cfg.listen),
        "connect/endpoints": list(cfg.connect),
        "scouting/multicast/enabled": cfg.multicast,
        "scouting/multicast/interface": cfg.multicast_interface,
        "scouting/delay": cfg.scouting_delay_ms,
        # Gossip builds an N² mesh on big fleets; routers with explicit endpoints or multicast suffice.
        "scouting/gossip/enabled": False,
        "transport/link/tx/lease": cfg.lease_ms,
        "transport/shared_memory/enabled": cfg.shared_memory,
        "connect/retry": {
            "period_init_ms": cfg.retry_init_ms,
            "period_max_ms": cfg.retry_max_ms,
            "period_increase_factor": 2,
        },
        # Routers and peers keep retrying unreachable endpoints (a robot may boot before its neighbour).
        "connect/timeout_ms": {"router": -1, "peer": -1, "client": 0},
        "connect/exit_on_failure": {"router": False, "peer": False, "client": True},
    }
    if cfg.tls is not None:
        tls = cfg.tls
        settings["transport/link/tls"] = {
            "root_ca_certificate": str(tls.root_ca_certificate),
            "listen_certificate": str(tls.certificate),
            "listen_private_key": str(tls.private_key),
            "connect_certificate": str(tls.certificate),
            "connect_private_key": str(tls.private_key),
            "enable_mtls": tls.enable_mtls,
            "verify_name_on_connect": tls.verify_name_on_connect,
        }
    if cfg.access_control is not None:
        settings["access_control"] = cfg.access_control
    return settings


def zenoh_json5(cfg: ZenohConfig) -> str:
    """The settings as one JSON object (for ``zenoh.Config.from_json5`` or a zenohd file)."""
    tree: dict[str, Any] = {}
    for key, value in zenoh_json(cfg).items():
        node = tree
        parts = key.split("/")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return json.dumps(tree, indent=2)
