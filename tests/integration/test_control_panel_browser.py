"""The control panel in a real headless Chromium against ``sarmesh ncc`` and a kinematic robot (separate processes).

An operator logs in, sees the robot in the fleet table and the coverage grow, confirms a victim a test session
reports, presses E-STOP ALL (the robot stops: checked on the robot's own telemetry), releases it, stops and
releases the robot alone, re-plans so it works again, and finally uses the e-stop on a page whose main script
failed to load. A second run serves the panel over HTTPS with a mission CA's NCC certificate. Loopback only;
every process is stopped by the test.
Set ``PANEL_SCREENSHOT_PNG=/path.png`` to keep a screenshot (not ``SARMESH_*``: those are config overrides).
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from pathlib import Path

import pytest

from sarmesh.middleware import keys
from sarmesh.middleware.registry import Registry, RobotEntry
from sarmesh.middleware.session import Session
from sarmesh.ncc.panel_auth import add_operator
from sarmesh.ncc.store import MissionStore
from sarmesh.procs import ProcessGroup, agent_toml, endpoint, free_port, ncc_toml
from sarmesh.security import certs
from tests.detections import detection3d

pytestmark = pytest.mark.integration

CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
W, H = 16, 10
PASSWORD = "panel test password"


def _mode(robots: dict[str, RobotEntry], rid: str) -> str | None:
    e = robots.get(rid)
    return None if e is None or e.telemetry is None else e.telemetry.mode.value


def _still(robots: dict[str, RobotEntry], rid: str) -> bool:
    e = robots.get(rid)
    if e is None or e.telemetry is None:
        return False
    t = e.telemetry.twist
    return e.telemetry.mode.value == "estopped" and abs(t.vx_mps) + abs(t.vy_mps) + abs(t.yaw_rate_radps) == 0.0


def test_operator_drives_the_mission_from_a_real_browser(
    procs: ProcessGroup, mission: str, session_factory: Callable[..., Session]
) -> None:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")

    procs.write("area.map", f"type octile\nheight {H}\nwidth {W}\nmap\n" + ("." * W + "\n") * H)
    operators = procs.dir / "operators.toml"
    add_operator(operators, "ops-lead", PASSWORD, iterations=1_000)
    db = procs.dir / "mission.sqlite"
    ncc_port = free_port()
    cfg = procs.write(
        "ncc.toml",
        ncc_toml(
            mission,
            endpoint(ncc_port),
            str(db),
            extra='[panel]\nlisten = "127.0.0.1:0"\noperators = "operators.toml"\n',
        ),
    )
    ncc = procs.start("ncc", ["ncc", "--config", str(cfg)])
    line = ncc.wait_for("ncc up", 30.0)
    match = re.search(r"panel (http://127\.0\.0\.1:\d+/)", line)
    assert match, line
    url = match.group(1)
    text = agent_toml(
        mission,
        "rover-1",
        endpoint(free_port()),
        [endpoint(ncc_port)],
        backend="kinematic://?x=0.5&y=0.5&speed=1.5",
        lease_ms=2000,
    )
    robot = procs.start("rover-1", ["agent", "--config", str(procs.write("rover-1.toml", text))])
    robot.wait_for("up on", 30.0)
    observer = session_factory(connect=(ncc_port,))
    registry = Registry(observer)
    try:
        assert registry.wait_for(lambda r: _mode(r, "rover-1") == "executing", 20.0), "the robot never set off"
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=ARGS)
            try:
                context = browser.new_context(viewport={"width": 1400, "height": 1000}, accept_downloads=True)
                page = context.new_page()
                page.set_default_timeout(15_000)
                page.goto(url)
                page.wait_for_url(re.compile(r"/login$"))
                page.fill("#login-name", "ops-lead")
                page.fill("#login-password", "not the password")
                page.click("#login-submit")
                page.wait_for_selector("#login-error:has-text('wrong name or password')")
                page.fill("#login-password", PASSWORD)
                page.click("#login-submit")
                page.wait_for_url(url)

                # The robot appears in the fleet table with its assignment; coverage grows on the page.
                row = page.locator('#fleet tr[data-robot="rover-1"]')
                row.locator("td.assignment", has_text="v").wait_for()
                page.wait_for_function("() => parseFloat(document.getElementById('coverage-pct').textContent) > 2")

                # A victim reported on the mesh shows up; the operator confirms it.
                observer.put(
                    keys.detections(mission, "spotter", "victim"),
                    detection3d("v-1", 8.0, 5.0, confidence=0.9),
                )
                entity = page.locator("#entities tr[data-entity]").first
                entity.locator('button[data-action="confirmed"]').click()
                entity.locator("td.state", has_text="confirmed").wait_for()
                # The operator downloads the report from the page's link: it has the confirmed victim.
                with page.expect_download() as info:
                    page.click("#export-report")
                report = Path(info.value.path()).read_text(encoding="utf-8")
                assert "| victim | confirmed |" in report, report

                # E-STOP ALL: the robot's own telemetry says it stopped; so does the panel.
                page.click("#estop-all-btn")
                assert registry.wait_for(lambda r: _still(r, "rover-1"), 5.0), registry.get("rover-1")
                row.locator("td.mode", has_text="estopped").wait_for()
                page.locator("#estop-status", has_text="E-STOP ENGAGED").wait_for()
                if shot := os.environ.get("PANEL_SCREENSHOT_PNG"):
                    page.screenshot(path=shot, full_page=True)
                page.click("#release-all-btn")
                assert registry.wait_for(lambda r: _mode(r, "rover-1") not in (None, "estopped"), 5.0)
                row.locator("td.mode", has_text="idle").wait_for()

                # One robot's own stop / release buttons; then Re-plan gives the (benched) robot work again.
                row.locator('button[data-estop="engage"]').click()
                assert registry.wait_for(lambda r: _still(r, "rover-1"), 5.0), registry.get("rover-1")
                row.locator('button[data-estop="release"]').click()
                assert registry.wait_for(lambda r: _mode(r, "rover-1") not in (None, "estopped"), 5.0)
                page.click("#replan")
                assert registry.wait_for(lambda r: _mode(r, "rover-1") == "executing", 10.0), registry.get("rover-1")
                row.locator("td.status", has_text="planned").wait_for()

                # The e-stop works on a page whose main script never loaded.
                broken = context.new_page()
                broken.route("**/static/app.js", lambda route: route.abort())
                broken.goto(url)
                assert broken.locator("#fleet tbody tr").count() == 0  # app.js really did not run
                broken.click("#estop-all-btn")
                assert registry.wait_for(lambda r: _still(r, "rover-1"), 5.0), registry.get("rover-1")
                broken.click("#release-all-btn")
                assert registry.wait_for(lambda r: _mode(r, "rover-1") not in (None, "estopped"), 5.0)
            finally:
                browser.close()
    finally:
        registry.close()
    assert ncc.stop() == 0
    with MissionStore(db) as store:
        acts = [(op, action) for _, op, action, _ in store.operator_actions()]
    assert acts == [
        ("ops-lead", "login"),
        ("ops-lead", "set_state"),
        ("ops-lead", "estop"),
        ("ops-lead", "estop_release"),
        ("ops-lead", "estop"),
        ("ops-lead", "estop_release"),
        ("ops-lead", "replan"),
        ("ops-lead", "estop"),
        ("ops-lead", "estop_release"),
    ]


def test_operator_uses_the_panel_over_https(procs: ProcessGroup, mission: str) -> None:
    """HTTPS with the NCC's certificate: a browser that does not trust the mission CA is refused; one that goes on
    anyway (Playwright cannot add a root CA to headless Chromium without NSS tools) logs in, gets a Secure
    ``__Host-`` cookie, a secure context, and its e-stop passes the same-origin check; plain HTTP gets a note."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")

    procs.write("area.map", f"type octile\nheight {H}\nwidth {W}\nmap\n" + ("." * W + "\n") * H)
    certs.create_ca(procs.dir / "pki", mission)
    certs.issue(procs.dir / "pki", "ncc", "ncc", dns=["ncc.local"], ips=["127.0.0.1"])
    add_operator(procs.dir / "operators.toml", "ops-lead", PASSWORD, iterations=1_000)
    db = procs.dir / "mission.sqlite"
    cfg = procs.write(
        "ncc.toml",
        ncc_toml(
            mission,
            endpoint(free_port()),
            str(db),
            extra='[panel]\nlisten = "127.0.0.1:0"\noperators = "operators.toml"\n'
            'certificate = "pki/ncc.pem"\nprivate_key = "pki/ncc.key"\n',
        ),
    )
    ncc = procs.start("ncc", ["ncc", "--config", str(cfg)])
    line = ncc.wait_for("ncc up", 30.0)
    match = re.search(r"panel (https://127\.0\.0\.1:(\d+)/)", line)
    assert match, line
    url = match.group(1)
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=ARGS)
        try:
            strict = browser.new_context()
            with pytest.raises(sync_api.Error, match="ERR_CERT_AUTHORITY_INVALID"):
                strict.new_page().goto(url)
            strict.close()

            context = browser.new_context(ignore_https_errors=True)
            page = context.new_page()
            page.set_default_timeout(15_000)
            page.goto(url)
            page.wait_for_url(re.compile(r"/login$"))
            page.fill("#login-name", "ops-lead")
            page.fill("#login-password", PASSWORD)
            page.click("#login-submit")
            page.wait_for_url(url)
            page.wait_for_function("() => document.getElementById('coverage-pct').textContent.includes('cells')")
            assert page.evaluate("window.isSecureContext") is True
            (cookie,) = context.cookies()
            assert cookie["name"] == "__Host-sarmesh_panel" and cookie["secure"] and cookie["httpOnly"]
            assert cookie["sameSite"] == "Strict" and cookie["domain"] == "127.0.0.1"
            page.click("#estop-all-btn")
            page.locator("#estop-status", has_text="E-STOP ENGAGED").wait_for()
            page.click("#release-all-btn")
            page.locator("#estop-status", has_text="e-stop released").wait_for()

            plain = context.new_page()
            response = plain.goto(url.replace("https://", "http://"))
            assert response is not None and response.status == 400
            assert "HTTPS only" in plain.content() and "coverage" not in plain.content()
        finally:
            browser.close()
    assert ncc.stop() == 0
    with MissionStore(db) as store:
        acts = [(op, action) for _, op, action, _ in store.operator_actions()]
    assert acts == [("ops-lead", "login"), ("ops-lead", "estop"), ("ops-lead", "estop_release")]
