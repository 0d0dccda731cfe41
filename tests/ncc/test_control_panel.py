"""The control panel over HTTP and HTTPS against a real NccService on real loopback Zenoh sessions and a real store.

HTTPS uses a mission CA and an NCC certificate made by :mod:`sarmesh.security.certs` in the test's directory.
"""

from __future__ import annotations

import base64
import dataclasses
import datetime as dt
import http.client
import io
import json
import os
import socket
import ssl
import stat
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from cryptography.hazmat.primitives import serialization
from pydantic import ValidationError

from sarmesh.cli import main as sarmesh_main
from sarmesh.errors import ConfigError
from sarmesh.geo import GeoOrigin
from sarmesh.middleware import keys
from sarmesh.middleware.session import Session
from sarmesh.ncc import panel_auth
from sarmesh.ncc.control_panel import ControlPanel, _panel_urls, load_operators, load_tls
from sarmesh.ncc.panel_auth import Operators, SessionTable, add_operator, hash_password
from sarmesh.ncc.service import NccConfig, PanelSection, load_config, run
from sarmesh.ncc.store import MissionStore
from sarmesh.schemas.safety import EStop
from sarmesh.security import certs
from tests.conftest import wait_routed
from tests.ncc.test_service import Rig, _det, small_mission

PASSWORD = "correct horse battery"
FORM = "application/x-www-form-urlencoded"
FAST = 1_000  # PBKDF2 iterations for test files only (the loader's floor); real files use 600 000


class Client:
    """A tiny HTTP client with one cookie, like a browser tab."""

    def __init__(self, port: int, tls: ssl.SSLContext | None = None) -> None:
        self.port = port
        self.tls = tls
        self.cookie: str | None = None
        self.csrf: str | None = None

    def request(
        self,
        method: str,
        path: str,
        body: Any = None,
        *,
        raw: bytes | None = None,
        ctype: str = "application/json",
        csrf: bool = True,
        headers: dict[str, str] | None = None,
    ) -> tuple[int, dict[str, str], Any]:
        conn = (
            http.client.HTTPSConnection("127.0.0.1", self.port, timeout=20, context=self.tls)
            if self.tls is not None
            else http.client.HTTPConnection("127.0.0.1", self.port, timeout=20)
        )
        h = dict(headers or {})
        if self.cookie:
            h["Cookie"] = self.cookie
        if csrf and self.csrf and method == "POST":
            h.setdefault("X-CSRF-Token", self.csrf)
        data = raw if raw is not None else (json.dumps(body).encode() if body is not None else None)
        if data is not None:
            h.setdefault("Content-Type", ctype)
        try:
            conn.request(method, path, body=data, headers=h)
            resp = conn.getresponse()
            payload = resp.read()
            hdrs = {k.lower(): v for k, v in resp.getheaders()}
        finally:
            conn.close()
        cookie = hdrs.get("set-cookie")
        if cookie:
            value = cookie.split(";", 1)[0]
            self.cookie = value if value.split("=", 1)[1] else None
        parsed: Any = payload
        if hdrs.get("content-type", "").startswith("application/json"):
            parsed = json.loads(payload)
        return resp.status, hdrs, parsed

    def login(self, name: str = "alice", password: str = PASSWORD) -> int:
        status, _, data = self.request("POST", "/api/login", {"name": name, "password": password}, csrf=False)
        if status == 200:
            self.csrf = data["csrf"]
        return status


class PanelRig:
    def __init__(self, rig: Rig, tmp: Path, **section: Any) -> None:
        self.rig = rig
        self.operators_file = tmp / "operators.toml"
        add_operator(self.operators_file, "alice", PASSWORD, iterations=FAST)
        add_operator(self.operators_file, "bob", "bobs password", iterations=FAST)
        opts: dict[str, Any] = {"listen": "127.0.0.1:0", "operators": self.operators_file, **section}
        self.section = PanelSection(**opts)
        self.panel = ControlPanel(
            rig.service, self.section, load_operators(self.section, tmp), load_tls(self.section, tmp)
        )
        self.port = self.panel.port

    def client(self, tls: ssl.SSLContext | None = None) -> Client:
        return Client(self.port, tls)

    def actions(self) -> list[tuple[str, str, dict[str, Any]]]:
        return [(op, action, args) for _, op, action, args in self.rig.store.operator_actions()]


@pytest.fixture
def prig(mission: str, session_factory: Callable[..., Session], tmp_path: Path) -> Iterator[PanelRig]:
    rig = Rig(mission, session_factory, tmp_path, small_mission())
    p: PanelRig | None = None
    try:
        p = PanelRig(rig, tmp_path, login_max_failures=3)
        yield p
    finally:
        if p is not None:
            p.panel.close()
        rig.close()


def _publish_victims(prig: PanelRig, *dets: tuple[str, float, float]) -> Session:
    s = prig.rig.factory(connect=(prig.rig.port,))
    wait_routed(prig.rig.ncc_session, s)
    for det_id, x, y in dets:
        s.put(keys.detections(prig.rig.mission_id, "r1", "victim"), _det("r1", det_id, x, y))
    n = len(dets)
    assert prig.rig.service.wait_for(lambda st: sum(len(e.members) for e in st.registry.entities()) >= n, 10.0)
    return s


# --- login ---------------------------------------------------------------------------------------
def test_everything_needs_a_login_and_a_wrong_password_gets_nothing(prig: PanelRig) -> None:
    c = prig.client()
    for path in ("/api/fleet", "/api/map", "/api/entities", "/api/session", "/api/stats"):
        assert c.request("GET", path)[0] == 401, path
    status, hdrs, _ = c.request("GET", "/")
    assert status == 303 and hdrs["location"] == "/login"
    assert c.request("GET", "/login")[0] == 200
    assert c.login(password="wrong") == 401
    assert c.login(name="mallory", password=PASSWORD) == 401
    assert c.cookie is None
    assert c.request("GET", "/api/fleet")[0] == 401

    assert c.login() == 200
    status, hdrs, _ = c.request("GET", "/api/session")
    assert status == 200
    cookie = prig.client()
    cookie.login()
    assert cookie.cookie is not None
    _, h, _ = Client(prig.port).request("POST", "/api/login", {"name": "alice", "password": PASSWORD})
    attrs = [a.strip() for a in h["set-cookie"].split(";")]
    assert "HttpOnly" in attrs and "SameSite=Strict" in attrs and "Path=/" in attrs
    assert any(a.startswith("Max-Age=") and int(a[8:]) > 0 for a in attrs)
    status, _, page = c.request("GET", "/")
    assert status == 200 and c.csrf is not None
    assert f'content="{c.csrf}"'.encode() in page and b"__CSRF__" not in page
    assert ("alice", "login") in [(op, a) for op, a, _ in prig.actions()]

    # Logout ends the session on the server, not only in this client.
    token = c.cookie
    assert c.request("POST", "/api/logout", {})[0] == 200
    c.cookie = token
    assert c.request("GET", "/api/fleet")[0] == 401
    assert ("alice", "logout") in [(op, a) for op, a, _ in prig.actions()]


def test_logins_are_throttled_after_repeated_failures(prig: PanelRig) -> None:
    c = prig.client()
    for _ in range(3):
        assert c.login(password="guess") == 401
    status, hdrs, data = c.request("POST", "/api/login", {"name": "alice", "password": PASSWORD}, csrf=False)
    assert status == 429 and int(hdrs["retry-after"]) > 0, data
    # Another operator on the same laptop still gets in ...
    assert prig.client().login(name="bob", password="bobs password") == 200
    # ... until the address itself failed four times as often, whichever names it tried.
    for i in range(9):
        assert c.login(name=f"guess{i}", password="guess") == 401
    assert c.login(name="bob", password="bobs password") == 429
    assert prig.panel.stats()["refused_throttled"] == 2
    assert prig.panel.stats()["refused_bad_login"] == 12


def test_operators_stay_logged_in_across_an_ncc_restart(prig: PanelRig, tmp_path: Path) -> None:
    alice, bob, gone = prig.client(), prig.client(), prig.client()
    assert alice.login() == bob.login("bob", "bobs password") == gone.login() == 200
    assert gone.request("POST", "/api/logout", {})[0] == 200
    token = (alice.cookie or "").split("=", 1)[1]
    prig.panel.close()
    prig.rig.restart()
    # While the NCC was down, bob was taken out of the operators file.
    prig.operators_file.write_text("")
    add_operator(prig.operators_file, "alice", PASSWORD, iterations=FAST)
    panel = ControlPanel(prig.rig.service, prig.section, load_operators(prig.section, tmp_path))
    try:
        for c in (alice, bob, gone):
            c.port = panel.port
        status, _, info = alice.request("GET", "/api/session")
        assert status == 200 and info["operator"] == "alice"
        # The page alice had open still stops every robot: same cookie, same CSRF token.
        status, _, data = alice.request("POST", "/api/estop", {"reason": "after the restart"})
        assert status == 200 and data["engaged"]
        assert bob.request("GET", "/api/session")[0] == 401  # no longer an operator
        assert gone.request("GET", "/api/session")[0] == 401  # logged out before the restart
        # The database holds digests of the tokens, never a token.
        with MissionStore(prig.rig.db) as store:
            rows = store.db.execute("SELECT token_sha256, operator FROM panel_sessions").fetchall()
        assert [r[1] for r in rows] == ["alice"] and token not in {r[0] for r in rows}
        assert token.encode() not in prig.rig.db.read_bytes()
    finally:
        panel.close()


def test_sessions_expire(monkeypatch: pytest.MonkeyPatch) -> None:
    now = [1000.0]
    monkeypatch.setattr(panel_auth, "time", SimpleNamespace(monotonic=lambda: now[0], time=time.time))
    table = SessionTable(ttl_s=60.0)
    s = table.create("alice")
    assert table.get(s.token) == s
    now[0] += 59.9
    assert table.get(s.token) == s
    now[0] += 0.2
    assert table.get(s.token) is None
    assert table.get("made-up") is None


def test_state_changes_need_the_csrf_token_and_same_origin(prig: PanelRig) -> None:
    c = prig.client()
    c.login()
    assert c.request("POST", "/api/replan", {}, csrf=False)[0] == 403
    assert c.request("POST", "/api/replan", {}, headers={"X-CSRF-Token": "x" * 43})[0] == 403
    assert c.request("POST", "/api/estop", {}, headers={"Origin": "http://evil.example"})[0] == 403
    # Another operator's token is not this session's token.
    other = prig.client()
    other.login("bob", "bobs password")
    assert c.request("POST", "/api/estop", {}, headers={"X-CSRF-Token": other.csrf or ""})[0] == 403
    # A form post without the hidden csrf field.
    status, _, _ = c.request("POST", "/api/estop", raw=b"robot_id=", ctype=FORM, csrf=False)
    assert status == 403
    assert [a for _, a, _ in prig.actions() if a not in ("login",)] == []
    assert prig.panel.stats()["refused_csrf"] == 5


# --- reads ---------------------------------------------------------------------------------------
def test_fleet_and_map_show_the_robot_its_assignment_and_coverage(prig: PanelRig) -> None:
    robot = prig.rig.robot("r1", 0.5, 0.5)
    robot.wait_request()
    c = prig.client()
    c.login()
    _, _, fleet = c.request("GET", "/api/fleet")
    (r,) = fleet["robots"]
    assert r["robot_id"] == "r1" and r["live"] and r["status"] == "planned"
    assert "survey.area" in r["capabilities"] and r["battery_frac"] == 1.0 and r["mode"] == "idle"
    assert r["pose"]["x_m"] == 0.5 and r["assignment_version"] == 1 and r["assigned_cells"] > 0
    robot.cover([(0, 0), (0, 1), (0, 2)])
    assert prig.rig.service.wait_for(lambda s: bool(s.covered[0, 2]), 10.0)
    status, _, m = c.request("GET", "/api/map")
    assert status == 200 and (m["width"], m["height"], m["stride"]) == (6, 4, 1)
    base = base64.b64decode(m["base"])
    covered = base64.b64decode(m["covered"])
    owner = base64.b64decode(m["owner"])
    assert len(base) == len(covered) == len(owner) == 24
    assert base[1 * 6 + 2] == 2  # the occupied cell of small_mission
    assert covered[0] == covered[2] == 1 and m["owners"] == ["r1"]
    assert m["covered_cells"] >= 3 and m["searchable_cells"] == 23
    assert 0 < m["covered_fraction"] <= 1


def test_exports_download_the_live_mission(prig: PanelRig) -> None:
    robot = prig.rig.robot("r1", 0.5, 0.5)
    robot.wait_request()
    _publish_victims(prig, ("a", 1.0, 1.0), ("far", 4.5, 3.0))
    c = prig.client()
    assert c.request("GET", "/api/export/report.md")[0] == 401  # a login first, like every read
    c.login()
    status, hdrs, body = c.request("GET", "/api/export/report.md")
    assert status == 200 and hdrs["content-type"].startswith("text/markdown")
    assert hdrs["content-disposition"] == f'attachment; filename="{prig.rig.mission_id}-report.md"'
    report = body.decode()
    assert report.startswith("# Mission report: small") and "entities: 2." in report
    status, hdrs, body = c.request("GET", "/api/export/entities.csv")
    rows = body.decode().splitlines()
    assert status == 200 and rows[0].startswith("id,kind,state,x_m,y_m") and len(rows) == 3
    assert {r.split(",")[1] for r in rows[1:]} == {"victim"}
    # This mission has no geodetic origin: GeoJSON cannot be made, and the panel says why.
    status, _, err = c.request("GET", "/api/export/mission.geojson")
    assert status == 409 and err["reason"] == "no_origin"
    status, _, err = c.request("GET", "/api/export/passwords.txt")
    assert status == 404 and err["reason"] == "not_found"
    assert c.request("POST", "/api/export/report.md", {})[0] == 405
    assert prig.panel.stats()["export_md"] == 1 and prig.panel.stats()["export_csv"] == 1


def test_geojson_export_carries_area_assignment_and_victims(
    mission: str, session_factory: Callable[..., Session], tmp_path: Path
) -> None:
    located = dataclasses.replace(small_mission(), origin=GeoOrigin(47.37, 8.54, 420.0))
    rig = Rig(mission, session_factory, tmp_path, located)
    p: PanelRig | None = None
    try:
        p = PanelRig(rig, tmp_path)
        rig.robot("r1", 0.5, 0.5).wait_request()
        s = rig.factory(connect=(rig.port,))
        wait_routed(rig.ncc_session, s)
        s.put(keys.detections(rig.mission_id, "r1", "victim"), _det("r1", "v", 2.0, 1.0))
        assert rig.service.wait_for(lambda st: len(st.registry) == 1, 10.0)
        c = p.client()
        c.login()
        status, hdrs, body = c.request("GET", "/api/export/mission.geojson")
        assert status == 200 and hdrs["content-type"] == "application/geo+json"
        doc = json.loads(body)
        layers = [f["properties"].get("layer") for f in doc["features"]]
        assert layers.count("search_area") == 1 and layers.count("assignment") == 1
        (victim,) = [f for f in doc["features"] if f["properties"].get("layer") == "victim"]
        lon, lat = victim["geometry"]["coordinates"][:2]
        assert abs(lat - 47.37) < 1e-3 and abs(lon - 8.54) < 1e-3
    finally:
        if p is not None:
            p.panel.close()
        rig.close()


# --- operator actions ----------------------------------------------------------------------------
def test_registry_actions_change_the_registry_and_are_stored_with_the_operator(prig: PanelRig) -> None:
    _publish_victims(prig, ("a", 1.0, 1.0), ("b", 1.5, 1.2), ("far", 12.0, 9.0))
    c = prig.client()
    c.login()
    _, _, data = c.request("GET", "/api/entities")
    ents = {e["entity_id"]: e for e in data["entities"]}
    pair = next(e for e in ents.values() if len(e["members"]) == 2)
    lone = next(e for e in ents.values() if len(e["members"]) == 1)
    assert pair["next_states"] == ["confirmed", "dismissed"]

    state = prig.rig.service.call
    assert c.request("POST", f"/api/entities/{pair['entity_id']}/state", {"state": "confirmed"})[0] == 200
    assert state(lambda s: s.registry.entity(pair["entity_id"]).state) == "confirmed"
    assert c.request("POST", f"/api/entities/{pair['entity_id']}/state", {"state": "rescued"})[0] == 200
    assert c.request("POST", f"/api/entities/{lone['entity_id']}/state", {"state": "dismissed"})[0] == 200

    status, _, merged = c.request("POST", "/api/merge", {"kept": pair["entity_id"], "absorbed": lone["entity_id"]})
    assert status == 200
    assert state(lambda s: len(s.registry)) == 1
    status, _, _ = c.request("POST", f"/api/merges/{merged['merge_id']}/unmerge", {})
    assert status == 200
    assert state(lambda s: sorted(e.entity_id for e in s.registry.entities())) == sorted(ents)

    status, _, det = c.request("POST", "/api/detach", {"detection_id": "r1/b"})
    assert status == 200
    assert state(lambda s: s.registry.entity_of("r1/b").entity_id) == det["entity_id"] != pair["entity_id"]

    assert [(op, a) for op, a, _ in prig.actions() if a != "login"] == [
        ("alice", "set_state"),
        ("alice", "set_state"),
        ("alice", "set_state"),
        ("alice", "merge"),
        ("alice", "unmerge"),
        ("alice", "detach"),
    ]
    # Stored as registry operations too: a registry rebuilt from the database agrees.
    with MissionStore(prig.rig.db) as again:
        rebuilt = again.rebuild_registry()
    assert {e.entity_id: (e.state, sorted(e.members)) for e in rebuilt.entities()} == state(
        lambda s: {e.entity_id: (e.state, sorted(e.members)) for e in s.registry.entities()}
    )


def test_replan_gives_new_versions_and_is_recorded(prig: PanelRig) -> None:
    robot = prig.rig.robot("r1", 0.5, 0.5)
    first = robot.wait_request()
    c = prig.client()
    c.login("bob", "bobs password")
    status, _, data = c.request("POST", "/api/replan", {})
    assert status == 200 and data["robots"] == ["r1"]
    second = robot.wait_request(2)
    assert second.assignment_version > first.assignment_version
    assert ("bob", "replan", {"robots": ["r1"]}) in prig.actions()


def test_replan_without_a_fleet_is_refused_and_changes_nothing(prig: PanelRig) -> None:
    c = prig.client()
    c.login()
    status, _, data = c.request("POST", "/api/replan", {})
    assert status == 409 and "no robot" in data["error"]
    assert prig.rig.store.latest_assignments() == {}


def test_estop_publishes_real_estops_another_session_receives(prig: PanelRig) -> None:
    prig.rig.robot("r1", 0.5, 0.5).wait_request()
    listener = prig.rig.factory(connect=(prig.rig.port,))
    got: list[EStop] = []
    cond = threading.Condition()

    def on_estop(msg: EStop, key: str) -> None:
        with cond:
            got.append(msg)
            cond.notify_all()

    listener.subscribe(keys.estop(prig.rig.mission_id), EStop, on_estop)
    wait_routed(prig.rig.ncc_session, listener)

    def wait(pred: Callable[[EStop], bool]) -> EStop:
        with cond:
            assert cond.wait_for(lambda: any(pred(m) for m in got), 10.0), got
            return next(m for m in got if pred(m))

    c = prig.client()
    c.login()
    status, _, data = c.request("POST", "/api/estop", {"reason": "test stop"})
    assert status == 200 and data["engaged"] and data["recorded"]
    m = wait(lambda m: m.engage and m.robot_id is None)
    assert m.issuer == "ncc-panel" and m.reason == "test stop"
    _, _, fleet = c.request("GET", "/api/fleet")
    assert fleet["estop_all"] and fleet["robots"][0]["estop_engaged"]

    assert c.request("POST", "/api/estop", {"robot_id": "r1"})[0] == 200
    assert wait(lambda m: m.engage and m.robot_id == "r1").reason == "operator alice"
    assert c.request("POST", "/api/estop/release", {})[0] == 200
    wait(lambda m: not m.engage and m.robot_id is None)
    _, _, fleet = c.request("GET", "/api/fleet")
    assert not fleet["estop_all"] and fleet["estop_robots"] == []

    # The no-JavaScript form: urlencoded with the hidden csrf field, answered with a redirect.
    form = f"csrf={c.csrf}&robot_id=".encode()
    status, hdrs, _ = c.request("POST", "/api/estop", raw=form, ctype=FORM, csrf=False)
    assert status == 303 and hdrs["location"] == "/"
    with cond:
        engaged_all = sum(1 for m in got if m.engage and m.robot_id is None)
    assert engaged_all >= 2
    acts = [(a, args["robot_id"]) for _, a, args in prig.actions() if a.startswith("estop")]
    assert acts == [("estop", None), ("estop", "r1"), ("estop_release", None), ("estop", None)]


# --- bad input -----------------------------------------------------------------------------------
def test_bad_requests_get_clear_4xx_are_counted_and_change_nothing(prig: PanelRig) -> None:
    _publish_victims(prig, ("a", 1.0, 1.0))
    c = prig.client()
    c.login()
    eid = prig.rig.service.call(lambda s: s.registry.entities()[0].entity_id)
    big = b'{"state": "' + b"x" * (prig.section.max_body_bytes + 1) + b'"}'
    cases: list[tuple[int, str, str, dict[str, Any]]] = [
        (400, "POST", f"/api/entities/{eid}/state", {"raw": b"{not json"}),
        (400, "POST", f"/api/entities/{eid}/state", {"raw": b"[1, 2]"}),
        (400, "POST", f"/api/entities/{eid}/state", {"raw": b"\xff\xfe"}),
        (400, "POST", f"/api/entities/{eid}/state", {"body": {"state": "alive"}}),
        (400, "POST", f"/api/entities/{eid}/state", {"body": {"state": "confirmed", "extra": 1}}),
        (400, "POST", "/api/merge", {"body": {"kept": eid}}),
        (400, "POST", "/api/estop", {"body": {"robot_id": "not an id!"}}),
        (400, "POST", "/api/replan", {"body": {"now": True}}),
        (404, "POST", "/api/entities/v999/state", {"body": {"state": "confirmed"}}),
        (404, "POST", "/api/merge", {"body": {"kept": eid, "absorbed": "v999"}}),
        (404, "POST", "/api/merges/m42/unmerge", {"body": {}}),
        (404, "POST", "/api/detach", {"body": {"detection_id": "r9/nothing"}}),
        (404, "POST", "/api/estop", {"body": {"robot_id": "ghost"}}),
        (409, "POST", f"/api/entities/{eid}/state", {"body": {"state": "rescued"}}),
        (409, "POST", "/api/merge", {"body": {"kept": eid, "absorbed": eid}}),
        (409, "POST", "/api/detach", {"body": {"detection_id": "r1/a"}}),
        (413, "POST", f"/api/entities/{eid}/state", {"raw": big}),
        (415, "POST", f"/api/entities/{eid}/state", {"raw": b"state=confirmed", "ctype": "text/plain"}),
        (
            415,
            "POST",
            f"/api/entities/{eid}/state",
            {"raw": b"state=confirmed", "ctype": FORM},
        ),
        (405, "GET", "/api/replan", {}),
        (405, "PUT", "/api/fleet", {"body": {}}),
        (405, "DELETE", f"/api/entities/{eid}/state", {}),
        (405, "POST", "/api/fleet", {"body": {}}),
        (404, "GET", "/api/nothing", {}),
        (404, "GET", "/static/../control_panel.py", {}),
        (404, "GET", "/static/%2e%2e/service.py", {}),
        (404, "GET", "/static/..%2fservice.py", {}),
        (404, "GET", "/static//etc/passwd", {}),
        (404, "GET", "/static/index.html", {}),
        (404, "GET", "/../../etc/passwd", {}),
        (404, "POST", "/api/entities/../../merge/state", {"body": {"state": "confirmed"}}),
    ]
    for want, method, path, kw in cases:
        status, hdrs, data = c.request(method, path, **kw)
        assert status == want, (method, path, kw.get("body"), status, data)
        assert hdrs["content-type"] == "application/json" and data["error"], (path, data)
        if want == 405:
            assert "allow" in hdrs
    assert prig.rig.service.call(lambda s: [(e.state, len(e.members)) for e in s.registry.entities()]) == [
        ("unconfirmed", 1)
    ]
    assert [a for _, a, _ in prig.actions()] == ["login"]
    refused = {k: v for k, v in prig.panel.stats().items() if k.startswith("refused_")}
    assert sum(refused.values()) == len(cases), refused
    assert refused["refused_not_found"] == 8 and refused["refused_method"] == 4 and refused["refused_too_large"] == 1
    assert prig.rig.service.drops.total("ncc/panel") == len(cases)
    _, _, stats = c.request("GET", "/api/stats")
    assert stats["panel"]["refused_unknown_id"] == 5


def test_static_files_carry_a_strict_content_security_policy(prig: PanelRig) -> None:
    c = prig.client()
    for name, ctype in (("app.js", "text/javascript"), ("estop.js", "text/javascript"), ("panel.css", "text/css")):
        status, hdrs, body = c.request("GET", f"/static/{name}")
        assert status == 200 and hdrs["content-type"].startswith(ctype) and len(body) > 100
        assert "script-src 'self'" in hdrs["content-security-policy"]
        assert hdrs["x-content-type-options"] == "nosniff"


# --- configuration and the operators file --------------------------------------------------------
def test_a_panel_without_an_operators_file_refuses_to_start(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="never runs without a login"):
        load_operators(PanelSection(), tmp_path)
    with pytest.raises(ConfigError, match="does not exist"):
        load_operators(PanelSection(operators=Path("missing.toml")), tmp_path)
    (tmp_path / "empty.toml").write_text("")
    with pytest.raises(ConfigError, match="no operator"):
        load_operators(PanelSection(operators=Path("empty.toml")), tmp_path)
    (tmp_path / "bad.toml").write_text('[[operator]]\nname = "x"\nhash = "plain-text-password"\n')
    with pytest.raises(ConfigError, match="pbkdf2_sha256"):
        load_operators(PanelSection(operators=Path("bad.toml")), tmp_path)
    weak = hash_password("pw", iterations=FAST).replace(f"${FAST}$", "$10$")
    (tmp_path / "weak.toml").write_text(f'[[operator]]\nname = "x"\nhash = "{weak}"\n')
    with pytest.raises(ConfigError, match="iterations"):
        load_operators(PanelSection(operators=Path("weak.toml")), tmp_path)
    with pytest.raises(ValidationError, match="host:port"):
        NccConfig.model_validate(
            {"mission": {"id": "m", "area": "a.map"}, "store": {"path": "x"}, "panel": {"listen": "8080"}}
        )
    # ``sarmesh ncc`` refuses before it opens a session or the store.
    cfg = NccConfig.model_validate(
        {"mission": {"id": "m", "area": "a.map"}, "store": {"path": str(tmp_path / "db.sqlite")}, "panel": {}}
    )
    (tmp_path / "a.map").write_text("type octile\nheight 2\nwidth 2\nmap\n..\n..\n")
    with pytest.raises(ConfigError, match="operators"):
        run(cfg, tmp_path, threading.Event())
    assert not (tmp_path / "db.sqlite").exists()


def test_operator_add_command_writes_a_private_hashed_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "ops.toml"
    monkeypatch.setattr("sys.stdin", io.StringIO("s3cret pass\n"))
    assert sarmesh_main(["ncc", "operator", "add", "carol", "--file", str(f), "--iterations", str(FAST)]) == 0
    assert "added operator carol" in capsys.readouterr().out
    assert stat.S_IMODE(os.stat(f).st_mode) == 0o600
    assert "s3cret" not in f.read_text()
    ops = Operators.load(f)
    assert ops.verify("carol", "s3cret pass") and not ops.verify("carol", "s3cret pass\n")
    monkeypatch.setattr("sys.stdin", io.StringIO("new one\n"))
    assert sarmesh_main(["ncc", "operator", "add", "carol", "--file", str(f), "--iterations", str(FAST)]) == 0
    assert "changed the password" in capsys.readouterr().out
    ops = Operators.load(f)
    assert ops.names() == ["carol"] and ops.verify("carol", "new one") and not ops.verify("carol", "s3cret pass")
    monkeypatch.setattr("sys.stdin", io.StringIO("x\n"))
    assert sarmesh_main(["ncc", "operator", "add", "bad name", "--file", str(f)]) == 2
    assert "operator name" in capsys.readouterr().err


def test_deploy_example_operators_file_holds_the_documented_demo_password() -> None:
    deploy = Path(__file__).resolve().parents[2] / "deploy"
    ops = Operators.load(deploy / "operators.example.toml")
    assert ops.verify("demo", "sarmesh-demo")
    text = (deploy / "ncc.toml").read_text()
    assert "[panel]" in text


# --- HTTPS ---------------------------------------------------------------------------------------
def _pki(directory: Path, *ips: str) -> tuple[Path, certs.Issued]:
    """A mission CA and the NCC's certificate, as ``sarmesh certs init`` / ``issue --role ncc`` make them."""
    ca = certs.create_ca(directory, "quarry")
    return ca.cert, certs.issue(directory, "ncc", "ncc", dns=["ncc.local"], ips=ips or ("127.0.0.1",))


def _trusting(ca: Path) -> ssl.SSLContext:
    """A client context that trusts only ``ca`` (and checks the server's name, as browsers do)."""
    return ssl.create_default_context(cafile=str(ca))


def _tls_section(tmp: Path, **extra: Any) -> PanelSection:
    return PanelSection(certificate=Path("pki/ncc.pem"), private_key=Path("pki/ncc.key"), **extra)


@pytest.fixture
def tprig(mission: str, session_factory: Callable[..., Session], tmp_path: Path) -> Iterator[PanelRig]:
    _pki(tmp_path / "pki")
    rig = Rig(mission, session_factory, tmp_path, small_mission())
    p: PanelRig | None = None
    try:
        # A handshake deadline far beyond what any test here takes: a silent client must still be connected
        # when the good one has been served.
        p = PanelRig(rig, tmp_path, certificate="pki/ncc.pem", private_key="pki/ncc.key", handshake_timeout_s=60.0)
        yield p
    finally:
        if p is not None:
            p.panel.close()
        rig.close()


def _ca(prig: PanelRig) -> Path:
    return prig.operators_file.parent / "pki" / certs.CA_CERT


def _read_to_eof(sock: socket.socket) -> bytes:
    sock.settimeout(20.0)
    out = b""
    while chunk := sock.recv(4096):
        out += chunk
    return out


def test_an_https_client_trusting_the_mission_ca_logs_in_and_acts(tprig: PanelRig) -> None:
    port = tprig.port
    assert tprig.panel.url == f"https://127.0.0.1:{port}/"
    c = tprig.client(_trusting(_ca(tprig)))
    status, hdrs, _ = c.request("GET", "/login")
    assert status == 200 and hdrs["strict-transport-security"] == "max-age=31536000"
    status, hdrs, data = c.request("POST", "/api/login", {"name": "alice", "password": PASSWORD}, csrf=False)
    assert status == 200, data
    attrs = [a.strip() for a in hdrs["set-cookie"].split(";")]
    assert attrs[0].startswith("__Host-sarmesh_panel=") and len(attrs[0]) > 40
    assert {"Secure", "HttpOnly", "SameSite=Strict", "Path=/"} <= set(attrs)
    assert not any(a.lower().startswith("domain=") for a in attrs)  # a __Host- cookie is host-only
    c.csrf = data["csrf"]
    assert c.request("GET", "/api/session")[0] == 200
    # Same origin now means https: the http:// origin of the same host and port is another origin.
    assert c.request("POST", "/api/estop", {}, headers={"Origin": f"http://127.0.0.1:{port}"})[0] == 403
    status, _, data = c.request(
        "POST", "/api/estop", {"reason": "tls"}, headers={"Origin": f"https://127.0.0.1:{port}"}
    )
    assert status == 200 and data["engaged"] and data["recorded"], data
    _, _, fleet = c.request("GET", "/api/fleet")
    assert fleet["estop_all"]
    assert [(op, a) for op, a, _ in tprig.actions()] == [("alice", "login"), ("alice", "estop")]
    # The DNS name in the certificate verifies too; the protocol is TLS 1.2 or newer.
    with (
        socket.create_connection(("127.0.0.1", port), timeout=20) as raw,
        _trusting(_ca(tprig)).wrap_socket(raw, server_hostname="ncc.local") as tls,
    ):
        assert tls.version() in ("TLSv1.2", "TLSv1.3")
        peer = tls.getpeercert()
        assert peer is not None and ("commonName", "ncc") in [kv for rdn in peer["subject"] for kv in rdn]
    # A client that insists on TLS 1.2 gets it.
    ctx12 = _trusting(_ca(tprig))
    ctx12.maximum_version = ssl.TLSVersion.TLSv1_2
    assert Client(port, ctx12).login() == 200


def test_a_client_not_trusting_the_mission_ca_fails_verification(tprig: PanelRig, tmp_path: Path) -> None:
    other = certs.create_ca(tmp_path / "other", "elsewhere")
    for ctx, name in (
        (_trusting(other.cert), "127.0.0.1"),  # another mission's CA
        (ssl.create_default_context(), "127.0.0.1"),  # the public CAs
        (_trusting(_ca(tprig)), "evil.example"),  # the right CA, but a name the certificate does not hold
    ):
        with (
            socket.create_connection(("127.0.0.1", tprig.port), timeout=20) as raw,
            pytest.raises(ssl.SSLCertVerificationError),
        ):
            ctx.wrap_socket(raw, server_hostname=name)
    with pytest.raises(ssl.SSLCertVerificationError):
        Client(tprig.port, _trusting(other.cert)).login()
    panel = tprig.panel
    assert panel.wait_stats(lambda s: s.get("refused_tls", 0) >= 4, 10.0), panel.stats()
    assert panel.stats()["refused_tls"] == 4 and "logins" not in panel.stats()
    assert tprig.rig.service.drops.total("ncc/panel") == 4
    assert tprig.client(_trusting(_ca(tprig))).login() == 200


def test_plain_http_on_the_https_port_gets_nothing_useful_and_the_next_client_is_served(tprig: PanelRig) -> None:
    good = tprig.client(_trusting(_ca(tprig)))
    assert good.login() == 200
    plain = Client(tprig.port)
    plain.cookie = good.cookie  # even with a live session token
    status, hdrs, body = plain.request("GET", "/api/fleet")
    assert status == 400 and hdrs["content-type"].startswith("text/plain")
    assert b"HTTPS only" in body and tprig.panel.url.encode() in body
    assert b"robots" not in body and "set-cookie" not in hdrs
    status, _, body = plain.request("POST", "/api/estop", {"reason": "over http"})
    assert status == 400 and b"HTTPS only" in body
    # One with a large body gets the same answer.
    with socket.create_connection(("127.0.0.1", tprig.port), timeout=20) as raw:
        raw.sendall(b"POST /login HTTP/1.1\r\nHost: x\r\nContent-Length: 40000\r\n\r\n" + b"n" * 40000)
        assert _read_to_eof(raw).startswith(b"HTTP/1.1 400 Bad Request\r\n")
    # Bytes that start like a TLS record but are not a handshake: the server answers with an alert and hangs up.
    with socket.create_connection(("127.0.0.1", tprig.port), timeout=20) as raw:
        raw.sendall(b"\x16\x03\x01\x00\x05hello")
        assert b"robots" not in _read_to_eof(raw)
    panel = tprig.panel
    assert panel.wait_stats(lambda s: s.get("refused_tls", 0) >= 1, 10.0), panel.stats()
    status, _, fleet = good.request("GET", "/api/fleet")
    assert status == 200 and not fleet["estop_all"]
    stats = panel.stats()
    assert stats["refused_not_tls"] == 3 and stats["refused_tls"] == 1
    assert tprig.rig.service.drops.total("ncc/panel") == 4
    assert [a for _, a, _ in tprig.actions()] == ["login"]


def test_a_silent_client_does_not_hold_up_a_good_one(tprig: PanelRig) -> None:
    silent = socket.create_connection(("127.0.0.1", tprig.port), timeout=20)  # connects, sends nothing
    stalled = socket.create_connection(("127.0.0.1", tprig.port), timeout=20)
    stalled.sendall(b"\x16\x03\x01")  # starts a TLS record, then nothing
    try:
        c = tprig.client(_trusting(_ca(tprig)))
        assert c.login() == 200
        assert c.request("GET", "/api/session")[0] == 200
        assert c.request("POST", "/api/replan", {})[0] == 409  # served, and refused only for want of a fleet
        for sock in (silent, stalled):
            sock.setblocking(False)
            with pytest.raises(BlockingIOError):  # still connected: the server neither closed nor answered it
                sock.recv(1)
    finally:
        silent.close()
        stalled.close()


def test_a_client_that_never_finishes_its_handshake_is_hung_up_on(tprig: PanelRig, tmp_path: Path) -> None:
    section = _tls_section(tmp_path, listen="127.0.0.1:0", operators=tprig.operators_file, handshake_timeout_s=0.2)
    with ControlPanel(tprig.rig.service, section, tprig.panel.operators, load_tls(section, tmp_path)) as panel:
        silent = socket.create_connection(("127.0.0.1", panel.port), timeout=20)
        stalled = socket.create_connection(("127.0.0.1", panel.port), timeout=20)
        stalled.sendall(b"\x16\x03\x01")
        try:
            assert _read_to_eof(silent) == b""
            assert _read_to_eof(stalled) == b""
        finally:
            silent.close()
            stalled.close()
        assert panel.wait_stats(lambda s: s.get("tls_idle", 0) == 1 and s.get("refused_tls", 0) == 1, 10.0), (
            panel.stats()
        )


def test_https_config_errors_name_the_problem(tmp_path: Path) -> None:
    _, ncc = _pki(tmp_path / "pki")
    certs.issue(tmp_path / "pki", "robot", "r1")
    add_operator(tmp_path / "operators.toml", "alice", PASSWORD, iterations=FAST)
    (tmp_path / "a.map").write_text("type octile\nheight 2\nwidth 2\nmap\n..\n..\n")
    db = tmp_path / "db.sqlite"

    def config(panel: str) -> Path:
        path = tmp_path / "ncc.toml"
        path.write_text(
            f'[mission]\nid = "m"\narea = "a.map"\n\n[store]\npath = "{db}"\n\n'
            f'[panel]\nlisten = "127.0.0.1:0"\noperators = "operators.toml"\n{panel}\n'
        )
        return path

    with pytest.raises(ConfigError, match="has certificate but no private_key: HTTPS needs both"):
        load_config(config('certificate = "pki/ncc.pem"'))
    with pytest.raises(ConfigError, match="has private_key but no certificate"):
        load_config(config('private_key = "pki/ncc.key"'))

    def refused(cert: str, key: str, match: str, now: dt.datetime | None = None) -> None:
        with pytest.raises(ConfigError, match=match):
            load_tls(PanelSection(certificate=Path(cert), private_key=Path(key)), tmp_path, now=now)

    refused("pki/ncc.pem", "pki/r1.key", r"private_key .*r1\.key does not belong to certificate .*ncc\.pem")
    refused("pki/nothing.pem", "pki/ncc.key", r"certificate .*nothing\.pem does not exist")
    refused("pki/ncc.pem", "pki/nothing.key", r"private_key .*nothing\.key does not exist")
    refused("pki", "pki/ncc.key", r"certificate .*pki is unreadable")  # a directory: unreadable even as root
    (tmp_path / "junk.pem").write_text("-----BEGIN CERTIFICATE-----\nnot base64\n")
    refused("junk.pem", "pki/ncc.key", "is not a PEM certificate")
    refused("pki/ncc.pem", "junk.pem", "is not a PEM private key")
    refused("pki/ca.pem", "pki/ca.key", "is a CA certificate")
    info = certs.describe(ncc.cert)
    refused("pki/ncc.pem", "pki/ncc.key", "expired on", now=info.not_after + dt.timedelta(seconds=1))
    refused("pki/ncc.pem", "pki/ncc.key", "not valid before .* clock", now=info.not_before - dt.timedelta(hours=1))
    key = serialization.load_pem_private_key(ncc.key.read_bytes(), password=None)
    locked = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.BestAvailableEncryption(b"pw")
    )
    (tmp_path / "locked.key").write_bytes(locked)
    refused("pki/ncc.pem", "locked.key", "is encrypted")
    assert load_tls(PanelSection(), tmp_path) is None  # neither: plain HTTP
    assert load_tls(_tls_section(tmp_path), tmp_path) is not None

    # ``sarmesh ncc`` refuses before it opens a session or the store.
    cfg, base = load_config(config('certificate = "pki/ncc.pem"\nprivate_key = "pki/r1.key"'))
    with pytest.raises(ConfigError, match="does not belong"):
        run(cfg, base, threading.Event())
    assert not db.exists()


def test_panel_urls_name_what_browsers_accept_and_warn_about_the_rest(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    _pki(tmp_path / "pki", "10.42.0.1", "127.0.0.1")
    tls = load_tls(_tls_section(tmp_path), tmp_path)
    assert tls is not None and tls.dns_names == ("ncc", "ncc.local") and tls.ip_addresses == ("10.42.0.1", "127.0.0.1")
    with caplog.at_level("WARNING", logger="sarmesh.ncc.panel"):
        assert _panel_urls("0.0.0.0", 8443, tls) == ["https://10.42.0.1:8443/", "https://ncc.local:8443/"]
        assert _panel_urls("10.42.0.1", 8443, tls) == ["https://10.42.0.1:8443/"]
        assert _panel_urls("127.0.0.1", 8080, None) == ["http://127.0.0.1:8080/"]
        assert not caplog.records
        assert _panel_urls("192.168.7.2", 8443, tls) == ["https://192.168.7.2:8443/"]
        assert "certificate names only ncc, ncc.local, 10.42.0.1, 127.0.0.1" in caplog.text
        caplog.clear()
        assert _panel_urls("0.0.0.0", 8080, None) == ["http://0.0.0.0:8080/"]
        assert "plain HTTP" in caplog.text and "[panel] certificate and private_key" in caplog.text
