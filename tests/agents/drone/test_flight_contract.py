"""Flight contract: the link against the copter simulator running in its own process."""

from __future__ import annotations

import math

import pytest

from sarmesh.agents.drone.codec import CopterMode, FailsafeConfig, LandedState, MissionItem
from sarmesh.agents.drone.link import (
    ConnectionChanged,
    MavlinkLink,
    MissionItemReached,
    StatusText,
)
from sarmesh.errors import CommandRejectedError
from tests.agents.drone.conftest import SimProcess, distance_m, offset, take_off

pytestmark = pytest.mark.integration


def test_connect_reports_vehicle_state(link: MavlinkLink) -> None:
    state = link.wait_for(lambda s: s.battery is not None and s.attitude is not None and s.ekf_ok, 5, "telemetry")
    assert state.link_ok and state.system_id == 1
    assert state.mode == CopterMode.STABILIZE and not state.armed
    assert state.gps_ok and state.ekf_ok and state.satellites > 0
    assert state.home is not None and state.position is not None
    assert abs(state.position.rel_alt_m) < 0.01
    assert state.battery is not None and state.battery.remaining_frac == pytest.approx(1.0, abs=0.01)
    assert state.landed_state == LandedState.ON_GROUND


def test_take_off_go_to_point_return_and_land(link: MavlinkLink) -> None:
    state = take_off(link, 10.0)
    assert state.armed and state.mode == CopterMode.GUIDED and state.in_air
    lat, lon = offset(state, 20.0, 12.0)
    link.goto(lat, lon, 12.0, confirm_timeout_s=2.0)
    state = link.wait_for(lambda s: distance_m(s, lat, lon, 12.0) < 1.0, 30, "goto within 1 m")
    assert distance_m(state, lat, lon, 12.0) < 1.0
    # One velocity target, never repeated: ArduCopter stops by itself after 3 s (GUID_TIMEOUT).
    assert state.local is not None
    north0 = state.local.north_m
    link.set_velocity_ned(3.0, 0.0, 0.0)
    link.wait_for(lambda s: s.position is not None and s.position.vn_mps > 2.5, 5, "moving north")
    stopped = link.wait_for(
        lambda s: s.position is not None and math.hypot(s.position.vn_mps, s.position.ve_mps) < 0.05, 10, "stop"
    )
    assert stopped.mode == CopterMode.GUIDED and stopped.armed
    assert stopped.local is not None and 6.0 < stopped.local.north_m - north0 < 12.0  # about 3 s at 3 m/s
    link.rtl()
    state = link.wait_for(lambda s: not s.armed, 40, "RTL landing and disarm")
    assert state.home is not None
    assert distance_m(state, state.home.lat_deg, state.home.lon_deg, 0.0) < 1.0
    assert state.mode == CopterMode.RTL


def test_mission_round_trip_and_auto_flight(link: MavlinkLink) -> None:
    home_state = link.state
    a = offset(home_state, 15.0, 0.0)
    b = offset(home_state, 15.0, 15.0)
    mission = [
        MissionItem.takeoff(8.0),
        MissionItem.waypoint(*a, 8.0),
        MissionItem.waypoint(*b, 10.0, hold_s=0.5),
        MissionItem.return_to_launch(),
    ]
    link.upload_mission(mission)
    assert link.download_mission() == tuple(mission)
    link.guided()
    link.arm()
    with link.events(MissionItemReached) as reached:
        link.start_mission()
        link.wait_for(lambda s: s.mode == CopterMode.AUTO, 3, "AUTO")
        seqs = [reached.get(30).seq for _ in range(3)]
    assert seqs == [1, 2, 3]
    state = link.wait_for(lambda s: not s.armed, 40, "mission RTL and disarm")
    assert state.home is not None
    assert distance_m(state, state.home.lat_deg, state.home.lon_deg, 0.0) < 1.0


def test_mission_upload_rejects_unsupported_items(link: MavlinkLink) -> None:
    with pytest.raises(CommandRejectedError, match="UNSUPPORTED"):
        link.upload_mission([MissionItem(command=183, param1=9, param2=1500)])  # DO_SET_SERVO: not simulated
    link.upload_mission([MissionItem.takeoff(5.0)])
    assert link.download_mission() == (MissionItem.takeoff(5.0),)
    link.clear_mission()
    assert link.download_mission() == ()


def test_low_battery_returns_home_and_lands(link: MavlinkLink) -> None:
    link.set_failsafes(FailsafeConfig(battery_low_action=2, battery_low_mah=1000.0))
    state = take_off(link, 10.0)
    lat, lon = offset(state, 20.0, 0.0)
    link.goto(lat, lon, 10.0)
    link.wait_for(lambda s: distance_m(s, lat, lon, 10.0) < 1.0, 30, "goto")
    with link.events(StatusText) as texts:
        link.set_param("SIM_BATT_REM", 10.0)  # 520 mAh left < BATT_LOW_MAH: failsafe at once
        link.wait_for(lambda s: s.mode == CopterMode.RTL, 5, "battery failsafe RTL")
        words = [texts.get(2).text for _ in range(1)]
    assert any("Battery 1 is low" in w for w in words)
    state = link.wait_for(lambda s: not s.armed, 40, "landed at home")
    assert state.home is not None
    assert distance_m(state, state.home.lat_deg, state.home.lon_deg, 0.0) < 1.0
    assert state.battery is not None and state.battery.remaining_frac is not None
    assert state.battery.remaining_frac < 0.11


def test_refuses_to_arm_with_the_autopilot_reason(link: MavlinkLink) -> None:
    link.set_param("SIM_GPS_DISABLE", 1)
    link.wait_for(lambda s: not s.gps_ok, 5, "GPS loss")
    with pytest.raises(CommandRejectedError, match="requires position"):
        link.set_mode("GUIDED")
    link.set_param("SIM_GPS_DISABLE", 0)
    link.set_param("SIM_BATT_REM", 5.0)
    with pytest.raises(CommandRejectedError, match=r"ARM_DISARM FAILED: PreArm: Battery 1 low voltage"):
        link.arm()
    assert not link.state.armed


def test_gcs_loss_failsafe_returns_home(sim: SimProcess) -> None:
    with MavlinkLink(sim.url, source_system=254) as observer:
        observer.wait_connected(10)
        assert observer.get_param("FS_GCS_ENABLE") == 0.0  # ArduCopter's default: off
        with MavlinkLink(sim.url) as gcs:
            gcs.wait_connected(10)
            gcs.wait_for(lambda s: s.gps_ok and s.home is not None, 10, "GPS")
            gcs.set_failsafes(FailsafeConfig(gcs_action=1, gcs_timeout_s=2.0))
            take_off(gcs, 10.0)
        with observer.events(StatusText) as texts:
            state = observer.wait_for(lambda s: s.mode == CopterMode.RTL, 10, "GCS failsafe RTL")
            assert "GCS Failsafe" in texts.get(2).text
        state = observer.wait_for(lambda s: not s.armed, 30, "landed after GCS failsafe")
        assert state.position is not None and abs(state.position.rel_alt_m) < 0.1


@pytest.mark.parametrize("scheme", ["udp", "tcp"])
def test_autopilot_link_loss_and_recovery(scheme: str) -> None:
    sim = SimProcess()
    if scheme == "tcp":
        sim.tcp_port = 0
    sim.start()
    try:
        url = sim.url if scheme == "udp" else f"tcp://127.0.0.1:{sim.tcp_port}"
        with MavlinkLink(url, link_timeout_s=1.0, backoff_max_s=0.5) as link:
            link.wait_connected(10)
            link.wait_for(lambda s: s.position is not None, 5, "telemetry")
            with link.events(ConnectionChanged) as changes:
                sim.kill()
                link.wait_for(lambda s: not s.link_ok, 10, "link loss")
                lost = changes.get(2)
                sim.start()  # same ports again
                link.wait_for(lambda s: s.link_ok, 15, "link recovery")
                back = changes.get(2)
            assert isinstance(lost, ConnectionChanged) and not lost.link_ok
            assert isinstance(back, ConnectionChanged) and back.link_ok
            before = link.state.updated_s
            # Telemetry streams are re-requested after the reconnection, and commands work again.
            link.wait_for(lambda s: s.updated_s > before and s.gps_ok and s.attitude is not None, 10, "streams")
            link.wait_for(lambda s: s.home is not None, 10, "home")
            link.guided()
            assert link.state.mode == CopterMode.GUIDED
            stats = link.stats
            assert stats.link_losses == 1
            if scheme == "tcp":
                assert stats.reconnects >= 1
    finally:
        sim.stop()


def test_payload_gripper_and_servo_over_mavlink(link: MavlinkLink) -> None:
    mark = link.text_mark()
    # ArduCopter ships with the gripper off: the command is refused, not silently ignored.
    with pytest.raises(CommandRejectedError, match="MAV_CMD_DO_GRIPPER"):
        link.gripper(release=True)
    link.set_param("GRIP_ENABLE", 1)
    link.gripper(release=True)
    said = link.texts_since(mark, wait_s=2.0, match=lambda t: "Gripper" in t.text)
    assert [t.text for t in said] == ["Gripper load released"]
    link.set_servo(9, 1900)  # accepted by the autopilot (a COMMAND_ACK ACCEPTED, or this raises)
    with pytest.raises(CommandRejectedError, match="servo must be 1..16"):
        link.set_servo(17, 1900)
