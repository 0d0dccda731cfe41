"""The simulator's ArduCopter behaviour model, stepped deterministically (no sockets, no wall clock)."""

from __future__ import annotations

from sarmesh.agents.drone.codec import CopterMode, MavResult
from sarmesh.agents.drone.copter_model import CopterModel, TextEvent
from sarmesh.geo import GeoOrigin

ORIGIN = GeoOrigin(-35.363261, 149.165230, 584.0)


def _flying(**params: float) -> CopterModel:
    m = CopterModel(ORIGIN, {"SIM_GPS_LOCK_S": 0.0, "WPNAV_SPEED_UP": 500, "PSC_POSZ_P": 3, **params})
    m.step(0.02)
    assert m.set_mode(CopterMode.GUIDED) == MavResult.ACCEPTED
    assert m.arm() == MavResult.ACCEPTED
    assert m.takeoff(10.0) == MavResult.ACCEPTED
    for _ in range(1000):
        m.step(0.02)
    assert abs(m.rel_alt() - 10.0) < 0.1
    return m


def _mode(m: CopterModel) -> CopterMode:
    return m.mode


def _texts(m: CopterModel) -> list[str]:
    return [e.text for e in m.events if isinstance(e, TextEvent)]


def test_gcs_failsafe_is_off_by_default() -> None:
    m = _flying()
    m.note_gcs_heartbeat(255)
    for _ in range(1000):  # 20 s without a GCS heartbeat
        m.step(0.02)
    assert m.mode == CopterMode.GUIDED and m.armed


def test_gcs_failsafe_rtl_counts_only_the_configured_gcs() -> None:
    m = _flying(FS_GCS_ENABLE=1, FS_GCS_TIMEOUT=5)
    m.note_gcs_heartbeat(255)
    for _ in range(200):  # 4 s, with heartbeats from another system id that must not count
        m.step(0.02)
        m.note_gcs_heartbeat(42)
    assert _mode(m) == CopterMode.GUIDED
    for _ in range(100):
        m.step(0.02)
    assert _mode(m) == CopterMode.RTL and "GCS Failsafe" in _texts(m)


def test_arming_rules() -> None:
    m = CopterModel(ORIGIN, {"SIM_GPS_LOCK_S": 5.0})
    m.step(0.1)
    assert m.set_mode(CopterMode.GUIDED) == MavResult.FAILED  # no position yet
    assert m.takeoff(5.0) == MavResult.FAILED  # not GUIDED, not armed
    m.prearm_injected = "Compass not calibrated"
    assert m.arm() == MavResult.FAILED and "PreArm: Compass not calibrated" in _texts(m)
    assert m.arm(force=True) == MavResult.ACCEPTED


def test_battery_critical_lands() -> None:
    m = _flying(BATT_CRT_MAH=800, BATT_FS_CRT_ACT=1)
    m.set_param("SIM_BATT_REM", 10)
    m.step(0.02)
    assert m.mode == CopterMode.LAND
    for _ in range(3000):
        m.step(0.02)
    assert m.landed and not m.armed


def test_battery_remaining_parameter_holds_from_boot() -> None:
    m = CopterModel(ORIGIN, {"SIM_BATT_REM": 30.0})
    assert abs(m.remaining_frac - 0.30) < 1e-9


def test_gripper_is_refused_until_enabled_then_releases_and_says_so() -> None:
    m = _flying()
    assert m.do_gripper(0) == MavResult.FAILED and not m.gripper_released
    m.set_param("GRIP_ENABLE", 1)
    assert m.do_gripper(0) == MavResult.ACCEPTED and m.gripper_released and m.gripper_releases == 1
    assert "Gripper load released" in _texts(m)
    assert m.do_gripper(7) == MavResult.FAILED
    assert m.do_set_servo(9, 1900) == MavResult.ACCEPTED and m.servo_pwm == {9: 1900}
    assert m.do_set_servo(17, 1900) == MavResult.FAILED and m.do_set_servo(9, 3000) == MavResult.FAILED
