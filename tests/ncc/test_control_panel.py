"""The control panel over HTTP against a real NccService on real loopback Zenoh sessions and a real store."""

from __future__ import annotations

import base64
import http.client
import io
import json
import os
import stat
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from pydantic import ValidationError

from sarmesh.cli import main as sarmesh_main
from sarmesh.errors import ConfigError
from sarmesh.middleware import keys
from sarmesh.middleware.session import Session
from sarmesh.ncc import panel_auth
from sarmesh.ncc.control_panel import ControlPanel, load_operators
from sarmesh.ncc.panel_auth import Operators, SessionTable, add_operator, hash_password
from sarmesh.ncc.service import NccConfig, PanelSection, run
from sarmesh.ncc.store import MissionStore
from sarmesh.schemas.safety import EStop
from tests.conftest import wait_routed
from tests.ncc.test_service import Rig, _det, small_mission

PASSWORD = "correct horse battery"
FORM = "application/x-www-form-urlencoded"
FAST = 1_000  # PBKDF2 iterations for test files only (the loader's floor); real files use 600 000


class Client:
    """A tiny HTTP client with one cookie, like a browser tab."""

    def __init__(self, port: int) -> None:
        self.port = port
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
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=20)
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
        self.panel = ControlPanel(rig.service, self.section, load_operators(self.section, tmp))
        self.port = self.panel.port

    def client(self) -> Client:
        return Client(self.port)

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
