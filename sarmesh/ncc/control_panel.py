"""The NCC's operator control panel: one page and a small JSON API over a running :class:`NccService`.

Threads. A stdlib ``ThreadingHTTPServer`` runs on the named thread ``ncc-panel`` (one short-lived thread per
connection). HTTP threads never touch the mission state: every read and every operator action runs on the
NCC's state thread through :meth:`NccService.call` (or the service's read-only snapshot methods). The one
exception is the e-stop, which goes straight to the middleware's :class:`EStopBroadcaster` on the NCC's
session, so a busy state thread can never delay it; it is recorded afterwards.

Transport. With ``[panel] certificate`` + ``private_key`` (the NCC's certificate from the mission CA) the panel
speaks HTTPS only (TLS 1.2+), marks its cookie ``Secure`` (named ``__Host-sarmesh_panel``) and sends HSTS.
The TLS handshake runs on the connection's own thread with a deadline (``handshake_timeout_s``), never on
the accept loop, so a client that connects and stays silent holds one thread, not the server. A failed
handshake or a plain-HTTP request on the HTTPS port is refused, counted and logged like a bad request (the
plain-HTTP client gets a short text saying to use ``https://``). Without a certificate it is plain HTTP,
meant for loopback (it warns when listening anywhere else).

Security. Every page and API call but the login needs an operator session: a random cookie token
(HttpOnly, SameSite=Strict, absolute expiry). State-changing requests also need the session's CSRF token in
the ``X-CSRF-Token`` header (or, for the no-JavaScript e-stop and logout forms, a ``csrf`` form field) and a
same-origin ``Origin`` when the browser sends one. Logins are throttled per name and (4x looser) per client address.
Bad requests get a 4xx JSON error, are counted (``/api/stats``) and logged through the service's drop
counters, and change nothing.

API (JSON; POST bodies are JSON objects unless noted)::

    POST /api/login {name, password}        POST /api/logout
    GET  /api/session  /api/fleet  /api/map  /api/entities  /api/events  /api/stats
    POST /api/entities/<entity_id>/state {state}      confirm / dismiss / rescued / unconfirmed
    POST /api/merge {kept, absorbed}                  POST /api/merges/<merge_id>/unmerge
    POST /api/detach {detection_id}                   POST /api/replan
    POST /api/estop {robot_id?, reason?}              POST /api/estop/release {robot_id?, reason?}
"""

from __future__ import annotations

import base64
import datetime as dt
import hmac
import html
import http.cookies
import ipaddress
import json
import logging
import math
import re
import socket
import ssl
import stat
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypeVar
from urllib.parse import parse_qs, unquote, urlsplit

import numpy as np
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import ExtendedKeyUsageOID
from pydantic import BaseModel, ConfigDict, StringConstraints, ValidationError

from sarmesh.errors import CommandRejectedError, ConfigError, SarmeshError
from sarmesh.lifetime import Closing
from sarmesh.middleware.safety import EStopBroadcaster
from sarmesh.ncc.panel_auth import NAME_RE, LoginThrottle, Operators, OperatorSession, SessionTable
from sarmesh.ncc.victim_registry import _TRANSITIONS, STATES, UnknownEntityError
from sarmesh.schemas.base import ID_PATTERN, Id
from sarmesh.schemas.codec import describe

if TYPE_CHECKING:
    from sarmesh.ncc.mission_state import MissionState
    from sarmesh.ncc.service import NccService, PanelSection

log = logging.getLogger("sarmesh.ncc.panel")
T = TypeVar("T")

STATIC_DIR = Path(__file__).with_name("panel_static")
COOKIE = "sarmesh_panel"
#: The cookie's name over HTTPS: browsers keep a ``__Host-`` cookie only if it is Secure, host-only and Path=/,
#: so nothing served over plain HTTP on the same host can set or shadow it.
TLS_COOKIE = f"__Host-{COOKIE}"
#: One year: the usual HSTS lifetime; the certificate outlives a mission anyway.
HSTS = "max-age=31536000"
#: A certificate that expires sooner than this gets a warning at start.
_EXPIRY_WARNING = dt.timedelta(days=7)
_EXPORTS = {
    "mission.geojson": "application/geo+json",
    "entities.csv": "text/csv; charset=utf-8",
    "report.md": "text/markdown; charset=utf-8",
}
_CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8", ".css": "text/css"}
_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
    "form-action 'self'; frame-ancestors 'none'; base-uri 'none'"
)
#: The panel draws at most this many cells; larger grids are sampled with a stride.
_MAX_MAP_CELLS = 250_000
_ENTITY_PATH = re.compile(rf"/api/entities/({ID_PATTERN.strip('^$')})/state")
_UNMERGE_PATH = re.compile(r"/api/merges/([A-Za-z0-9_-]{1,64})/unmerge")


def load_operators(section: PanelSection, base_dir: Path) -> Operators:
    """The operators file ``[panel] operators`` names; a ConfigError when there is none (never an open panel)."""
    if section.operators is None:
        raise ConfigError(
            "[panel] has no operators file: the control panel never runs without a login. "
            "Create one with `sarmesh ncc operator add NAME --file operators.toml` and set "
            '[panel] operators = "operators.toml"'
        )
    path = section.operators if section.operators.is_absolute() else base_dir / section.operators
    return Operators.load(path)


@dataclass(frozen=True)
class PanelTls:
    """The panel's TLS server context and what its certificate says (names, expiry in UTC)."""

    context: ssl.SSLContext
    certificate: Path
    private_key: Path
    dns_names: tuple[str, ...]
    ip_addresses: tuple[str, ...]
    not_after: dt.datetime


def _read(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError as exc:
        raise ConfigError(f"[panel] {what} {path} does not exist") from exc
    except OSError as exc:
        raise ConfigError(f"[panel] {what} {path} is unreadable: {exc}") from exc


def load_tls(section: PanelSection, base_dir: Path, *, now: dt.datetime | None = None) -> PanelTls | None:
    """The HTTPS context for ``[panel] certificate`` + ``private_key`` (paths relative to ``base_dir``).

    None without them (plain HTTP). Raise :class:`ConfigError` naming the file and the problem: missing,
    unreadable, not PEM, an encrypted key, a key that does not belong to the certificate, a certificate
    outside its validity at ``now`` (default: the clock), a CA certificate, or one not for TLS servers.
    """
    if section.certificate is None or section.private_key is None:
        return None
    cert_path = section.certificate if section.certificate.is_absolute() else base_dir / section.certificate
    key_path = section.private_key if section.private_key.is_absolute() else base_dir / section.private_key
    try:
        cert = x509.load_pem_x509_certificate(_read(cert_path, "certificate"))
    except ValueError as exc:
        raise ConfigError(f"[panel] certificate {cert_path} is not a PEM certificate: {exc}") from exc
    try:
        key = serialization.load_pem_private_key(_read(key_path, "private_key"), password=None)
    except TypeError as exc:
        raise ConfigError(
            f"[panel] private_key {key_path} is encrypted; the panel needs an unencrypted key (as `sarmesh certs "
            f"issue` writes): {exc}"
        ) from exc
    except ValueError as exc:
        raise ConfigError(f"[panel] private_key {key_path} is not a PEM private key: {exc}") from exc
    spki = serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    if key.public_key().public_bytes(*spki) != cert.public_key().public_bytes(*spki):
        raise ConfigError(f"[panel] private_key {key_path} does not belong to certificate {cert_path}")
    t = now or dt.datetime.now(dt.UTC)
    if t >= cert.not_valid_after_utc:
        raise ConfigError(
            f"[panel] certificate {cert_path} expired on {cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC; issue a new "
            "one (sarmesh certs issue --role ncc ... --force)"
        )
    if t < cert.not_valid_before_utc:
        raise ConfigError(
            f"[panel] certificate {cert_path} is not valid before {cert.not_valid_before_utc:%Y-%m-%d %H:%M} UTC "
            f"(now {t:%Y-%m-%d %H:%M} UTC): is this machine's clock right?"
        )
    exts = {type(e.value): e.value for e in cert.extensions}
    basic = exts.get(x509.BasicConstraints)
    if isinstance(basic, x509.BasicConstraints) and basic.ca:
        raise ConfigError(
            f"[panel] certificate {cert_path} is a CA certificate; give the NCC's own (sarmesh certs issue --role ncc)"
        )
    eku = exts.get(x509.ExtendedKeyUsage)
    if isinstance(eku, x509.ExtendedKeyUsage) and ExtendedKeyUsageOID.SERVER_AUTH not in eku:
        raise ConfigError(f"[panel] certificate {cert_path} is not for TLS servers (no serverAuth usage)")
    san = exts.get(x509.SubjectAlternativeName)
    if isinstance(san, x509.SubjectAlternativeName):
        dns_names = tuple(san.get_values_for_type(x509.DNSName))
        ips = tuple(str(a) for a in san.get_values_for_type(x509.IPAddress))
    else:
        dns_names, ips = (), ()
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    context.set_alpn_protocols(["http/1.1"])
    try:
        context.load_cert_chain(cert_path, key_path)
    except (ssl.SSLError, OSError) as exc:
        raise ConfigError(f"[panel] TLS cannot use {cert_path} with {key_path}: {exc}") from exc
    if t + _EXPIRY_WARNING > cert.not_valid_after_utc:
        log.warning("control panel certificate %s expires on %s", cert_path, cert.not_valid_after_utc)
    try:
        if stat.S_IMODE(key_path.stat().st_mode) & 0o077:
            log.warning("control panel private key %s is readable by other users: chmod 600 it", key_path)
    except OSError:
        pass
    return PanelTls(context, cert_path, key_path, dns_names, ips, cert.not_valid_after_utc)


def _url_host(host: str) -> str:
    return host if ":" not in host else f"[{host}]"


def _panel_urls(host: str, port: int, tls: PanelTls | None) -> list[str]:
    """The panel's URLs, the one to print first, for a server on ``host:port``; logs what is unsafe about them.

    Plain HTTP beyond loopback gets a warning. HTTPS on a wildcard address offers the certificate's names,
    addresses first (a laptop's Wi-Fi hotspot resolves no names without mDNS); HTTPS on an address the
    certificate does not name gets a warning, since browsers check the name they dialled.
    """
    try:
        addr: ipaddress.IPv4Address | ipaddress.IPv6Address | None = ipaddress.ip_address(host)
    except ValueError:
        addr = None
    if tls is None:
        if not (addr.is_loopback if addr is not None else host == "localhost"):
            log.warning(
                "control panel listens on %s over plain HTTP: use it only on a trusted link, or serve HTTPS with "
                "[panel] certificate and private_key (the NCC's certificate: see deploy/tls/README.md)",
                f"{_url_host(host)}:{port}",
            )
        return [f"http://{_url_host(host)}:{port}/"]
    hosts = [host]
    names = (*tls.dns_names, *tls.ip_addresses)
    if addr is not None and addr.is_unspecified:
        named = [ip for ip in tls.ip_addresses if not ipaddress.ip_address(ip).is_loopback]
        named += [d for d in tls.dns_names if "." in d]
        hosts = named or hosts
    elif host not in names and (addr is None or str(addr) not in names):
        log.warning(
            "control panel listens on %s but its certificate names only %s: browsers will refuse other names",
            host,
            ", ".join(names) or "nothing",
        )
    return [f"https://{_url_host(h)}:{port}/" for h in hosts]


def parse_listen(listen: str) -> tuple[str, int]:
    """``host:port`` (``[::1]:8080`` for IPv6) → (host, port)."""
    host, _, port = listen.rpartition(":")
    return host.strip("[]"), int(port)


# --- request bodies ------------------------------------------------------------------------------
class _Body(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)


_Short = Annotated[str, StringConstraints(min_length=1, max_length=200)]


class _StateBody(_Body):
    state: Literal["unconfirmed", "confirmed", "dismissed", "rescued"]


class _MergeBody(_Body):
    kept: _Short
    absorbed: _Short


class _DetachBody(_Body):
    detection_id: _Short


class _EStopBody(_Body):
    robot_id: Id | None = None
    reason: Annotated[str, StringConstraints(max_length=200)] = ""


class _Empty(_Body):
    pass


_B = TypeVar("_B", bound=_Body)


class HttpError(SarmeshError):
    """A request the panel refuses: ``status`` and a counted ``reason``."""

    def __init__(self, status: int, reason: str, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.reason = reason


def _b64(arr: np.ndarray[Any, Any]) -> str:
    return base64.b64encode(np.ascontiguousarray(arr).tobytes()).decode()


class ControlPanel(Closing):
    """The HTTP control panel over one :class:`NccService`. A context manager; ``close()`` is idempotent."""

    def __init__(
        self, service: NccService, section: PanelSection, operators: Operators, tls: PanelTls | None = None
    ) -> None:
        """Serve ``section`` over HTTPS with ``tls`` (:func:`load_tls`), required when it names a certificate."""
        if section.certificate is not None and tls is None:
            raise ConfigError("[panel] names a certificate: pass load_tls(section, base_dir) (never plain HTTP then)")
        self.service = service
        self.section = section
        self.operators = operators
        self.tls = tls
        self.scheme = "https" if tls is not None else "http"
        self.cookie_name = TLS_COOKIE if tls is not None else COOKIE
        self.sessions = SessionTable(
            section.session_ttl_s, db_path=service.state.store.path, accept=lambda name: name in operators.names()
        )
        # Per name, and (looser, since operators share a laptop) per client address.
        self.throttle_name = LoginThrottle(section.login_max_failures, section.login_window_s)
        self.throttle_addr = LoginThrottle(4 * section.login_max_failures, section.login_window_s)
        self._counts: Counter[str] = Counter()
        self._count_lock = threading.Condition()
        self._static = {
            p.name: (p.read_bytes(), _CONTENT_TYPES[p.suffix])
            for p in sorted(STATIC_DIR.iterdir())
            if p.is_file() and p.suffix in _CONTENT_TYPES
        }
        self._known_robots: set[str] = set()
        self._engaged: dict[str, float] = {}  # "" = every robot → wall time (s) it was engaged
        self._engaged_lock = threading.Lock()
        self._map_base: tuple[int, str] | None = None
        host, port = parse_listen(section.listen)
        self._estop = EStopBroadcaster(service.session, section.issuer)
        try:
            self._server = _Server((host, port), _Handler, self)
        except OSError as exc:
            self._estop.close()
            raise ConfigError(f"control panel cannot listen on {section.listen}: {exc}") from exc
        self.port = int(self._server.server_address[1])
        self.urls = _panel_urls(host, self.port, tls)
        self.url = self.urls[0]
        self._closed = False
        self._thread = threading.Thread(
            target=self._server.serve_forever, kwargs={"poll_interval": 0.2}, name="ncc-panel", daemon=True
        )
        self._thread.start()
        also = f" (also {', '.join(self.urls[1:])})" if len(self.urls) > 1 else ""
        log.info("control panel on %s%s for operators %s", self.url, also, ", ".join(operators.names()))

    # --- counters ----------------------------------------------------------------------------------
    def count(self, what: str) -> None:
        """Count one request outcome (``/api/stats``)."""
        with self._count_lock:
            self._counts[what] += 1
            self._count_lock.notify_all()

    def stats(self) -> dict[str, int]:
        """Panel counters: requests, logins, actions, refused requests by reason, idle TLS connections."""
        with self._count_lock:
            return dict(self._counts)

    def wait_stats(self, predicate: Callable[[dict[str, int]], bool], timeout_s: float) -> bool:
        """Wait until ``predicate(stats())`` holds (re-checked on every count); False after ``timeout_s``."""
        with self._count_lock:
            return self._count_lock.wait_for(lambda: predicate(dict(self._counts)), timeout_s)

    def refused(self, err: HttpError, detail: str) -> None:
        """Count and log (rate-limited, through the service's drop counters) one refused request."""
        self.count(f"refused_{err.reason}")
        self.service.drops.drop("ncc/panel", err.reason, f"{detail}: {err}")

    # --- mission reads (state thread) --------------------------------------------------------------
    def _call(self, fn: Callable[[MissionState], T]) -> T:
        try:
            return self.service.call(fn, 10.0)
        except TimeoutError as exc:
            raise HttpError(503, "busy", "the NCC state thread did not answer within 10 s") from exc

    def fleet(self) -> dict[str, Any]:
        """``/api/fleet``: robots and the e-stops this panel holds engaged."""
        try:
            robots = self.service.fleet_snapshot(10.0)
        except TimeoutError as exc:
            raise HttpError(503, "busy", "the NCC state thread did not answer within 10 s") from exc
        with self._engaged_lock:
            self._known_robots = {r["robot_id"] for r in robots}
            engaged = dict(self._engaged)
        for r in robots:
            r["estop_engaged"] = "" in engaged or r["robot_id"] in engaged
        return {"robots": robots, "estop_all": "" in engaged, "estop_robots": sorted(k for k in engaged if k)}

    def map(self) -> dict[str, Any]:
        """``/api/map``: grid, base/coverage/assignment layers (base64 uint8, row 0 south), robots, entities."""
        mission = self.service.mission
        grid = mission.grid
        stride = max(1, math.ceil(math.sqrt(grid.width * grid.height / _MAX_MAP_CELLS)))
        if self._map_base is None or self._map_base[0] != stride:
            base = np.zeros(grid.shape, dtype=np.uint8)  # 0 outside the area, 1 to search, 2 blocked, 3 kept out
            base[mission.search] = 1
            base[mission.search & mission.blocked] = 2
            base[mission.keep_out] = 3
            self._map_base = (stride, _b64(base[::stride, ::stride]))

        def build(s: MissionState) -> dict[str, Any]:
            owners = sorted(s.assignments)
            owner = np.full(grid.shape, 255, dtype=np.uint8)
            for i, rid in enumerate(owners[:255]):
                cells = s.assignments[rid].cells
                if cells:
                    rows, cols = zip(*cells, strict=True)
                    owner[list(rows), list(cols)] = i
            cov = mission.coverable()
            return {
                "covered": _b64(s.covered[::stride, ::stride].astype(np.uint8)),
                "owner": _b64(owner[::stride, ::stride]),
                "owners": owners[:255],
                "covered_cells": int((s.covered & cov).sum()),
                "searchable_cells": int(cov.sum()),
                "covered_fraction": s.covered_fraction(),
                "entities": [
                    {"entity_id": e.entity_id, "kind": e.kind, "state": e.state, "x_m": e.mean_m[0], "y_m": e.mean_m[1]}
                    for e in s.registry.entities()
                ],
            }

        out = self._call(build)
        out.update(
            mission=self.service.session.mission,
            width=len(range(0, grid.width, stride)),
            height=len(range(0, grid.height, stride)),
            stride=stride,
            cell_size_m=grid.cell_size_m * stride,
            origin_x_m=grid.origin_x_m,
            origin_y_m=grid.origin_y_m,
            base=self._map_base[1],
        )
        return out

    def entities(self) -> dict[str, Any]:
        """``/api/entities``: the victim/obstacle registry with states, members and merge history."""

        def build(s: MissionState) -> dict[str, Any]:
            reg = s.registry
            ents = []
            for e in reg.entities():
                cov = e.covariance_m2
                ents.append(
                    {
                        "entity_id": e.entity_id,
                        "kind": e.kind,
                        "state": e.state,
                        "next_states": sorted(_TRANSITIONS[e.state]),
                        "x_m": e.mean_m[0],
                        "y_m": e.mean_m[1],
                        "z_m": e.mean_m[2],
                        "sigma_m": math.sqrt(max(cov[0] + cov[4], 0.0) / 2.0),
                        "members": list(e.members),
                        "labels": dict(e.labels),
                        "robots": sorted(e.robots),
                        "sensors": sorted(e.sensors),
                        "confidence": e.confidence,
                        "first_seen_ms": e.first_seen_ms,
                        "last_seen_ms": e.last_seen_ms,
                    }
                )
            merges = [
                {"merge_id": m.merge_id, "kept": m.kept, "absorbed": m.absorbed, "by": m.by, "undone": m.undone}
                for m in reg.merges()
            ]
            return {"entities": ents, "merges": merges, "states": list(STATES)}

        return self._call(build)

    def export(self, name: str) -> tuple[bytes, str]:
        """``/api/export/<name>``: the mission as the ``sarmesh mission report`` formats give it, from the live
        store (``mission.geojson``: area, current assignments, coverage, tracks, entities; ``entities.csv``;
        ``report.md``), and its content type."""
        from sarmesh.ncc.export import dumps_geojson, entities_csv, markdown_report, mission_geojson

        mission = self.service.mission
        if name not in _EXPORTS:
            raise HttpError(404, "not_found", f"no export {name[:40]!r}; there are {sorted(_EXPORTS)}")
        if name == "mission.geojson" and mission.origin is None:
            raise HttpError(409, "no_origin", "the mission has no geodetic origin: GeoJSON needs one")

        def build(s: MissionState) -> str:
            if name == "report.md":
                return markdown_report(mission, s.store, s.registry)
            if name == "entities.csv":
                return entities_csv(s.registry, mission.origin)
            plan = s.plan
            ids = [rp.robot_id for rp in plan.robots] if plan is not None else []
            owner = plan.owner if plan is not None else None
            return dumps_geojson(mission_geojson(mission, s.registry, s.store, owner, ids))

        self.count(f"export_{name.rpartition('.')[2]}")
        return self._call(build).encode(), _EXPORTS[name]

    def events(self) -> dict[str, Any]:
        """``/api/events``: the newest mission events and operator actions (30 each, newest first)."""

        def build(s: MissionState) -> dict[str, Any]:
            db = s.store.db
            ev = db.execute("SELECT stamp_ms, level, source, message FROM events ORDER BY id DESC LIMIT 30")
            acts = db.execute("SELECT stamp_ms, operator, action, args FROM operator_actions ORDER BY id DESC LIMIT 30")
            return {
                "events": [dict(zip(("stamp_ms", "level", "source", "message"), r, strict=True)) for r in ev],
                "operator_actions": [
                    {"stamp_ms": r[0], "operator": r[1], "action": r[2], "args": json.loads(r[3])} for r in acts
                ],
            }

        return self._call(build)

    # --- operator actions --------------------------------------------------------------------------
    def set_state(self, operator: str, entity_id: str, body: _StateBody) -> dict[str, Any]:
        """Confirm / dismiss / rescued / unconfirmed."""
        self._act(lambda s: s.set_entity_state(entity_id, body.state, operator))
        return {"entity_id": entity_id, "state": body.state}

    def merge(self, operator: str, body: _MergeBody) -> dict[str, Any]:
        """Merge ``absorbed`` into ``kept``."""
        merge_id = self._act(lambda s: s.merge_entities(body.kept, body.absorbed, operator))
        return {"merge_id": merge_id, "kept": body.kept, "absorbed": body.absorbed}

    def unmerge(self, operator: str, merge_id: str) -> dict[str, Any]:
        """Undo a merge."""
        self._act(lambda s: s.unmerge(merge_id, operator))
        return {"merge_id": merge_id, "undone": True}

    def detach(self, operator: str, body: _DetachBody) -> dict[str, Any]:
        """Move a detection into an entity of its own."""
        new = self._act(lambda s: s.detach(body.detection_id, operator))
        return {"detection_id": body.detection_id, "entity_id": new}

    def replan(self, operator: str) -> dict[str, Any]:
        """Re-split the uncovered area among the fleet (benched robots included)."""
        try:
            robots = self.service.operator_replan(operator, 20.0)
        except CommandRejectedError as exc:
            raise HttpError(409, "rejected", str(exc)) from exc
        except TimeoutError as exc:
            raise HttpError(503, "busy", "the NCC state thread did not answer within 20 s") from exc
        return {"robots": robots}

    def _act(self, fn: Callable[[MissionState], T]) -> T:
        try:
            return self._call(fn)
        except UnknownEntityError as exc:
            raise HttpError(404, "unknown_id", str(exc).strip("'\"")) from exc
        except CommandRejectedError as exc:
            raise HttpError(409, "rejected", str(exc)) from exc

    def estop(self, operator: str, body: _EStopBody, engage: bool) -> dict[str, Any]:
        """Engage (or release) the e-stop for one robot or all; published first, recorded after."""
        rid = body.robot_id
        if rid is not None:
            with self._engaged_lock:
                known = rid in self._known_robots
            if not known and rid not in {r["robot_id"] for r in self.fleet()["robots"]}:
                raise HttpError(404, "unknown_id", f"no robot {rid!r} known to the NCC")
        reason = body.reason or f"operator {operator}"
        if not engage and rid is None:
            # A release for all must also stop the repeats of one-robot e-stops, or they re-stop the robot.
            with self._engaged_lock:
                singles = [k for k in self._engaged if k]
            for one in singles:
                self._estop.release(one, reason)
        msg = self._estop.engage(rid, reason) if engage else self._estop.release(rid, reason)
        with self._engaged_lock:
            if engage:
                self._engaged[rid or ""] = time.time()
            elif rid is None:
                self._engaged.clear()  # the robots take a release for all as the end of every e-stop
            else:
                self._engaged.pop(rid, None)
        log.warning("e-stop %s for %s by operator %s", "engaged" if engage else "released", rid or "all", operator)
        action = "estop" if engage else "estop_release"
        args = {"robot_id": rid, "reason": reason, "seq": msg.seq}
        recorded = True
        try:
            self.service.call(lambda s: s.store.add_operator_action(operator, action, args), 5.0)
        except (TimeoutError, SarmeshError) as exc:
            recorded = False
            log.error("e-stop sent but not recorded in the mission store: %s", exc)
        return {"engaged": engage, "robot_id": rid, "seq": msg.seq, "recorded": recorded}

    def record(self, operator: str, action: str, args: dict[str, Any]) -> None:
        """Audit an action that does not change the mission (login, logout)."""
        try:
            self.service.call(lambda s: s.store.add_operator_action(operator, action, args), 5.0)
        except (TimeoutError, SarmeshError) as exc:
            log.error("operator %s %s not recorded: %s", operator, action, exc)

    def page(self, session: OperatorSession) -> bytes:
        """The panel page with this session's CSRF token, operator and mission filled in."""
        text = self._static["index.html"][0].decode()
        for k, v in {
            "__CSRF__": session.csrf,
            "__OPERATOR__": session.operator,
            "__MISSION__": self.service.session.mission,
        }.items():
            text = text.replace(k, html.escape(v, quote=True))
        return text.encode()

    def static(self, name: str) -> tuple[bytes, str] | None:
        """A static file by exact name (no path is ever built from the request); not the page template."""
        return None if name == "index.html" else self._static.get(name)

    # --- lifetime ----------------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called (open keep-alive connections then get 503)."""
        return self._closed

    def close(self) -> None:
        """Stop serving and undeclare the e-stop publisher (engaged robots stay stopped). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5.0)
        self._estop.close()
        self.sessions.close()


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    # SO_REUSEADDR (the http.server default) lets a restarted NCC bind while old connections sit in TIME_WAIT.
    allow_reuse_address = True

    def __init__(self, addr: tuple[str, int], handler: type[BaseHTTPRequestHandler], panel: ControlPanel) -> None:
        self.panel = panel
        if ":" in addr[0]:
            import socket

            self.address_family = socket.AF_INET6
        super().__init__(addr, handler)

    def handle_error(self, request: Any, client_address: Any) -> None:
        # A client hanging up mid-response is routine for a polling page: no traceback on stderr.
        log.debug("control panel connection from %s failed", client_address, exc_info=True)

    def process_request(self, request: Any, client_address: Any) -> None:
        # As ThreadingMixIn does, but with named threads (they show up by name in stack dumps).
        t = threading.Thread(
            target=self.process_request_thread,
            args=(request, client_address),
            name=f"ncc-panel-{client_address[1]}",
            daemon=True,
        )
        t.start()

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        # The accept loop only accepts: the TLS handshake happens here, on the connection's own thread, so a
        # client that connects and sends nothing cannot hold up anyone else.
        conn = request
        try:
            if self.panel.tls is not None:
                wrapped = self._handshake(request, client_address)
                if wrapped is None:
                    return
                conn = wrapped
            self.finish_request(conn, client_address)
        except Exception:
            self.handle_error(conn, client_address)
        finally:
            self.shutdown_request(conn)

    def _handshake(self, sock: socket.socket, client_address: Any) -> ssl.SSLSocket | None:
        """The TLS server side of ``sock`` within ``handshake_timeout_s``; None (counted) when it fails."""
        panel = self.panel
        assert panel.tls is not None
        who = f"{client_address[0]}:{client_address[1]}"
        sock.settimeout(panel.section.handshake_timeout_s)
        try:
            first = sock.recv(1, socket.MSG_PEEK)
        except OSError as exc:  # the timeout included
            # Browsers open spare connections they may never use: counted, not logged as an attack.
            panel.count("tls_idle")
            log.debug("control panel: %s sent nothing (%s)", who, exc)
            return None
        if not first:
            panel.count("tls_idle")
            return None
        if first != b"\x16":  # not a TLS handshake record: most likely plain HTTP
            self._not_tls(sock, who)
            return None
        conn = panel.tls.context.wrap_socket(sock, server_side=True, do_handshake_on_connect=False)
        try:
            conn.do_handshake()
        except OSError as exc:  # ssl.SSLError, a reset, or the timeout
            panel.refused(HttpError(400, "tls", f"TLS handshake failed: {exc}"), who)
            conn.close()
            return None
        return conn

    def _not_tls(self, sock: socket.socket, who: str) -> None:
        """Answer a plain-HTTP request on the HTTPS port with a short text saying where to go; nothing else."""
        panel = self.panel
        panel.refused(HttpError(400, "not_tls", "plain HTTP on the HTTPS port"), who)
        deadline = time.monotonic() + panel.section.handshake_timeout_s

        def recv(n: int) -> bytes:
            # One deadline for the whole request, so a client trickling bytes cannot keep the thread.
            left_s = deadline - time.monotonic()
            if left_s <= 0:
                return b""
            sock.settimeout(left_s)
            return sock.recv(n)

        head = b""
        try:
            # Read the request (head, and a body up to 64 KiB) first: closing with unread input resets the
            # connection, and the client would never see the answer.
            while b"\r\n\r\n" not in head and len(head) < 8192:
                chunk = recv(4096)
                if not chunk:
                    break
                head += chunk
            found = re.search(rb"\r\ncontent-length:[ \t]*(\d{1,9})[ \t]*\r\n", head, re.IGNORECASE)
            if found is not None:
                left = min(int(found.group(1)), 1 << 16) - len(head.partition(b"\r\n\r\n")[2])
                while left > 0 and (chunk := recv(min(left, 65536))):
                    left -= len(chunk)
            body = f"This is the sarmesh control panel. It speaks HTTPS only: open {panel.url}\n".encode()
            sock.sendall(
                b"HTTP/1.1 400 Bad Request\r\nContent-Type: text/plain; charset=utf-8\r\n"
                + f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n".encode()
                + body
            )
        except OSError:
            pass


_FORM = "application/x-www-form-urlencoded"
#: A refused body up to this size is read and dropped before answering (see ``_Handler._drain``).
_DRAIN_MAX = 1 << 20


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    server_version = "sarmesh-panel"
    sys_version = ""
    protocol_version = "HTTP/1.1"
    timeout = 15.0  # a silent client never holds a thread for long
    _body_read = False

    @property
    def panel(self) -> ControlPanel:
        return self.server.panel

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("%s %s", self.address_string(), format % args)

    # --- dispatch ----------------------------------------------------------------------------------
    def do_GET(self) -> None:
        self._handle("GET")

    def do_POST(self) -> None:
        self._handle("POST")

    def do_HEAD(self) -> None:
        self._handle("HEAD")

    # Any other method gets a JSON 405 (or 404), not http.server's HTML 501.
    def do_PUT(self) -> None:
        self._handle("PUT")

    def do_DELETE(self) -> None:
        self._handle("DELETE")

    def do_PATCH(self) -> None:
        self._handle("PATCH")

    def do_OPTIONS(self) -> None:
        self._handle("OPTIONS")

    def _handle(self, method: str) -> None:
        self.panel.count("requests")
        self._body_read = False
        path = urlsplit(self.path).path
        if self.panel.closed:
            self.close_connection = True
            self._json(503, {"error": "the control panel is shutting down", "reason": "closed"})
            return
        try:
            self._route(method, path)
        except HttpError as err:
            self._drain()
            self.panel.refused(err, f"{self.address_string()} {method} {self.path[:200]}")
            self._json(err.status, {"error": str(err), "reason": err.reason}, extra=self._err_headers(err))
        except Exception as exc:
            self._drain()
            log.exception("control panel: %s %s failed", method, path)
            self.panel.count("internal_errors")
            self._json(500, {"error": f"internal error: {type(exc).__name__}", "reason": "internal"})

    def _drain(self) -> None:
        """Read what is left of a refused request's body, then close the connection.

        An unread body must never be parsed as the next request, and closing a socket with unread input
        sends a TCP reset that can destroy the error response before the client reads it.
        """
        self.close_connection = True
        if self._body_read:
            return
        self._body_read = True
        raw = self.headers.get("Content-Length", "0") if self.headers else "0"
        left = min(int(raw), _DRAIN_MAX) if raw.isdigit() else 0
        try:
            while left > 0:
                chunk = self.rfile.read(min(left, 65536))
                if not chunk:
                    break
                left -= len(chunk)
        except OSError:
            pass

    def _err_headers(self, err: HttpError) -> dict[str, str]:
        if err.status == 405:
            return {"Allow": getattr(err, "allow", "GET, POST")}
        if err.status == 429:
            return {"Retry-After": str(getattr(err, "retry_after", 60))}
        if err.status == 413:
            return {"Connection": "close"}
        return {}

    def _route(self, method: str, path: str) -> None:
        gets: dict[str, Callable[[OperatorSession], dict[str, Any]]] = {
            "/api/session": self._session_info,
            "/api/fleet": lambda s: self.panel.fleet(),
            "/api/map": lambda s: self.panel.map(),
            "/api/entities": lambda s: self.panel.entities(),
            "/api/events": lambda s: self.panel.events(),
            "/api/stats": lambda s: {
                "panel": self.panel.stats(),
                "ncc": self.panel.service.stats(),
                "drops": self.panel.service.drops.snapshot(),
            },
        }
        if path in ("/", "/index.html"):
            self._allow(method, "GET", "HEAD")
            session = self._session()
            if session is None:
                self._redirect("/login")
                return
            self._send(200, self.panel.page(session), _CONTENT_TYPES[".html"], method=method)
            return
        if path == "/login":
            self._allow(method, "GET", "HEAD", "POST")
            if method == "POST":
                self._login(form=True)
                return
            login = self.panel.static("login.html")
            assert login is not None
            self._send(200, login[0], login[1], method=method)
            return
        if path.startswith("/static/"):
            self._allow(method, "GET", "HEAD")
            found = self.panel.static(path[len("/static/") :])
            if found is None:
                raise HttpError(404, "not_found", f"no static file {unquote(path)[:100]!r}")
            self._send(200, found[0], found[1], method=method, cache=True)
            return
        if path in gets:
            self._allow(method, "GET")
            session = self._require_session()
            self._json(200, gets[path](session))
            return
        if path.startswith("/api/export/"):
            self._allow(method, "GET")
            self._require_session()
            name = path[len("/api/export/") :]
            body, ctype = self.panel.export(name)
            # A download named after the mission; the name is from our own table, never from the request.
            fname = f"{self.panel.service.session.mission}-{name}"
            self._send(200, body, ctype, extra={"Content-Disposition": f'attachment; filename="{fname}"'})
            return
        if path == "/api/login":
            self._allow(method, "POST")
            self._login(form=False)
            return
        posts = {
            "/api/logout",
            "/api/merge",
            "/api/detach",
            "/api/replan",
            "/api/estop",
            "/api/estop/release",
        }
        m_state, m_unmerge = _ENTITY_PATH.fullmatch(path), _UNMERGE_PATH.fullmatch(path)
        if path not in posts and m_state is None and m_unmerge is None:
            raise HttpError(404, "not_found", f"no such page {unquote(path)[:100]!r}")
        self._allow(method, "POST")
        session = self._require_session()
        form_ok = path in ("/api/estop", "/api/estop/release", "/api/logout")
        data, is_form = self._read_body(allow_form=form_ok)
        self._check_csrf(session, data if is_form else None)
        if is_form:
            data.pop("csrf", None)
        op = session.operator
        p = self.panel
        result: dict[str, Any]
        if path == "/api/logout":
            _parse(_Empty, data)
            p.sessions.drop(session.token)
            p.record(op, "logout", {})
            p.count("logouts")
            if is_form:
                self._redirect("/login", clear_cookie=True)
                return
            self._json(200, {"logged_out": True}, extra={"Set-Cookie": self._cookie("", 0)})
            return
        if m_state is not None:
            result = p.set_state(op, m_state.group(1), _parse(_StateBody, data))
        elif m_unmerge is not None:
            _parse(_Empty, data)
            result = p.unmerge(op, m_unmerge.group(1))
        elif path == "/api/merge":
            result = p.merge(op, _parse(_MergeBody, data))
        elif path == "/api/detach":
            result = p.detach(op, _parse(_DetachBody, data))
        elif path == "/api/replan":
            _parse(_Empty, data)
            result = p.replan(op)
        else:
            eb = _parse(_EStopBody, {k: v for k, v in data.items() if not (is_form and v == "")})
            result = p.estop(op, eb, engage=path == "/api/estop")
        p.count("actions")
        if is_form:
            self._redirect("/")
            return
        self._json(200, result)

    # --- pieces ------------------------------------------------------------------------------------
    def _allow(self, method: str, *allowed: str) -> None:
        if method not in allowed:
            err = HttpError(405, "method", f"{method} is not allowed here (allowed: {', '.join(allowed)})")
            err.allow = ", ".join(allowed)  # type: ignore[attr-defined]
            raise err

    def _cookie_token(self) -> str | None:
        raw = self.headers.get("Cookie")
        if not raw:
            return None
        jar: http.cookies.SimpleCookie = http.cookies.SimpleCookie()
        try:
            jar.load(raw)
        except http.cookies.CookieError:
            return None
        morsel = jar.get(self.panel.cookie_name)
        return morsel.value if morsel is not None else None

    def _session(self) -> OperatorSession | None:
        return self.panel.sessions.get(self._cookie_token())

    def _require_session(self) -> OperatorSession:
        s = self._session()
        if s is None:
            raise HttpError(401, "login", "log in first (no or expired operator session)")
        return s

    def _session_info(self, s: OperatorSession) -> dict[str, Any]:
        return {
            "operator": s.operator,
            "csrf": s.csrf,
            "expires_ms": s.expires_wall_ms,
            "mission": self.panel.service.session.mission,
        }

    def _same_origin(self) -> None:
        origin = self.headers.get("Origin")
        if origin is not None and origin != f"{self.panel.scheme}://{self.headers.get('Host', '')}":
            raise HttpError(403, "csrf", f"cross-origin request from {origin[:100]!r} refused")

    def _check_csrf(self, session: OperatorSession, form: dict[str, Any] | None) -> None:
        self._same_origin()
        token = self.headers.get("X-CSRF-Token")
        if token is None and form is not None:
            token = form.get("csrf") if isinstance(form.get("csrf"), str) else None
        if token is None or not hmac.compare_digest(token.encode(), session.csrf.encode()):
            raise HttpError(403, "csrf", "missing or wrong CSRF token (X-CSRF-Token header)")

    def _read_body(self, allow_form: bool = False) -> tuple[dict[str, Any], bool]:
        """The request body as a dict; ``True`` when it came as a form. Empty body → ``{}``."""
        if self.headers.get("Transfer-Encoding"):
            self.close_connection = True
            raise HttpError(411, "length", "chunked bodies are not accepted; send Content-Length")
        raw_len = self.headers.get("Content-Length", "0")
        if not raw_len.isdigit():
            self.close_connection = True
            raise HttpError(400, "length", f"bad Content-Length {raw_len[:30]!r}")
        length = int(raw_len)
        limit = self.panel.section.max_body_bytes
        if length > limit:
            raise HttpError(413, "too_large", f"body of {length} bytes is over the {limit}-byte limit")
        self._body_read = True
        raw = self.rfile.read(length) if length else b""
        if len(raw) != length:
            self.close_connection = True
            raise HttpError(400, "length", "body shorter than its Content-Length")
        ctype = self.headers.get("Content-Type", "").split(";")[0].strip().lower()
        if not raw:
            return {}, ctype == _FORM
        if ctype == _FORM and allow_form:
            try:
                fields = parse_qs(raw.decode("utf-8"), keep_blank_values=True, strict_parsing=True, max_num_fields=10)
            except (UnicodeDecodeError, ValueError) as exc:
                raise HttpError(400, "malformed", f"malformed form body: {exc}") from exc
            if any(len(v) != 1 for v in fields.values()):
                raise HttpError(400, "malformed", "a form field appears more than once")
            return {k: v[0] for k, v in fields.items()}, True
        if ctype != "application/json":
            raise HttpError(415, "content_type", f"send application/json, not {ctype[:60]!r}")
        try:
            data = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise HttpError(400, "malformed", f"body is not JSON: {exc}") from exc
        if not isinstance(data, dict):
            raise HttpError(400, "malformed", f"body must be a JSON object, got {type(data).__name__}")
        return data, False

    def _login(self, form: bool) -> None:
        p = self.panel
        self._same_origin()
        data, is_form = self._read_body(allow_form=form)
        if form and not is_form:
            raise HttpError(415, "content_type", f"send {_FORM}")
        name, password = data.get("name"), data.get("password")
        if set(data) != {"name", "password"} or not isinstance(name, str) or not isinstance(password, str):
            raise HttpError(400, "malformed", "login needs exactly the strings 'name' and 'password'")
        client = f"addr:{self.client_address[0]}"
        user = f"name:{name[:64]}"
        wait = max(p.throttle_addr.retry_after(client), p.throttle_name.retry_after(user))
        if wait > 0:
            err = HttpError(429, "throttled", f"too many failed logins; try again in {math.ceil(wait)} s")
            err.retry_after = math.ceil(wait)  # type: ignore[attr-defined]
            raise err
        if not NAME_RE.fullmatch(name) or not p.operators.verify(name, password):
            p.throttle_addr.failed(client)
            p.throttle_name.failed(user)
            if form:
                p.refused(HttpError(401, "bad_login", "wrong name or password"), f"login {name[:64]!r}")
                self._redirect("/login?failed=1")
                return
            raise HttpError(401, "bad_login", "wrong name or password")
        p.throttle_name.succeeded(user)
        session = p.sessions.create(name)
        p.record(name, "login", {"client": self.client_address[0]})
        p.count("logins")
        cookie = self._cookie(session.token, int(p.sessions.ttl_s))
        if form:
            self._redirect("/", cookie=cookie)
            return
        self._json(
            200,
            {"operator": name, "csrf": session.csrf, "expires_ms": session.expires_wall_ms},
            extra={"Set-Cookie": cookie},
        )

    def _cookie(self, token: str, max_age: int) -> str:
        secure = "; Secure" if self.panel.tls is not None else ""
        return f"{self.panel.cookie_name}={token}; HttpOnly; SameSite=Strict; Path=/; Max-Age={max_age}{secure}"

    def _hsts_host(self) -> bool:
        # Chromium keeps HSTS for "localhost" too, which would break every plain-HTTP tool on this machine in
        # that browser; browsers ignore it for IP addresses themselves (RFC 6797 8.1).
        host = (self.headers.get("Host") or "") if self.headers else ""
        name = host if host.startswith("[") else host.rsplit(":", 1)[0]
        return name.lower().rstrip(".") != "localhost"

    # --- responses ---------------------------------------------------------------------------------
    def _headers(self, status: int, ctype: str, length: int, extra: dict[str, str] | None, cache: bool) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(length))
        self.send_header("Cache-Control", "private, max-age=60" if cache else "no-store")
        self.send_header("Content-Security-Policy", _CSP)
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("X-Frame-Options", "DENY")
        self.send_header("Referrer-Policy", "no-referrer")
        if self.panel.tls is not None and self._hsts_host():
            self.send_header("Strict-Transport-Security", HSTS)
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()

    def _send(
        self,
        status: int,
        body: bytes,
        ctype: str,
        *,
        method: str = "GET",
        cache: bool = False,
        extra: dict[str, str] | None = None,
    ) -> None:
        self._headers(status, ctype, len(body), extra, cache)
        if method != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, data: dict[str, Any], extra: dict[str, str] | None = None) -> None:
        body = json.dumps(data, separators=(",", ":"), allow_nan=False).encode()
        self._send(status, body, "application/json", method=self.command, extra=extra)

    def _redirect(self, where: str, cookie: str | None = None, clear_cookie: bool = False) -> None:
        extra = {"Location": where}
        if cookie is not None:
            extra["Set-Cookie"] = cookie
        elif clear_cookie:
            extra["Set-Cookie"] = self._cookie("", 0)
        self._send(303, b"", "text/plain", method="HEAD", extra=extra)


def _parse(model: type[_B], data: dict[str, Any]) -> _B:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise HttpError(400, "invalid", describe(exc)) from exc


__all__ = ["ControlPanel", "HttpError", "PanelTls", "load_operators", "load_tls", "parse_listen"]
