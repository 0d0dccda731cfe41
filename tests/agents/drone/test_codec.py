"""Pure MAVLink helpers."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sarmesh.agents.drone import codec
from sarmesh.agents.drone.codec import CopterMode, FailsafeConfig, MissionItem
from sarmesh.errors import ConfigError


def test_copter_modes_match_arducopter_numbers() -> None:
    expected = {"AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17, "SMART_RTL": 21}
    for name, number in expected.items():
        assert codec.copter_mode(name.lower()) == number == codec.copter_mode(number)
    assert codec.copter_mode("smart-rtl") is CopterMode.SMART_RTL
    with pytest.raises(ConfigError, match="FLY"):
        codec.copter_mode("FLY")
    with pytest.raises(ConfigError):
        codec.copter_mode(99)
    assert codec.mode_name(99) == "MODE_99" and codec.mode_name(None) == "UNKNOWN"


def test_names_and_masks() -> None:
    assert codec.command_name(400) == "MAV_CMD_COMPONENT_ARM_DISARM"
    assert codec.command_name(31337) == "MAV_CMD_31337"
    assert codec.result_name(5) == "IN_PROGRESS" and codec.result_name(42) == "RESULT_42"
    assert codec.mission_result_name(3) == "UNSUPPORTED"
    assert codec.TYPE_MASK_POSITION == 0x0FF8
    assert codec.TYPE_MASK_VELOCITY == 0x0DC7


@settings(max_examples=50)
@given(st.floats(-180.0, 180.0))
def test_deg_e7_round_trip(deg: float) -> None:
    assert abs(codec.from_deg_e7(codec.deg_e7(deg)) - deg) <= 0.5e-7 + 1e-12


@settings(max_examples=50)
@given(st.floats(-10.0, 10.0))
def test_yaw_conventions_invert(yaw: float) -> None:
    back = codec.enu_yaw_from_ned(codec.ned_yaw_from_enu(yaw))
    assert math.isclose(codec.wrap_pi(back - yaw), 0.0, abs_tol=1e-9)
    assert codec.ned_yaw_from_enu(0.0) == pytest.approx(math.pi / 2)  # east


def test_mission_item_helpers_and_failsafe_params() -> None:
    wp = MissionItem.waypoint(-35.0, 149.0, 20.0, hold_s=2.0)
    assert (wp.command, wp.frame, wp.x, wp.y, wp.z, wp.param1) == (16, 6, -350_000_000, 1_490_000_000, 20.0, 2.0)
    assert wp.lat_deg == -35.0
    params = FailsafeConfig().params()
    assert params["FS_GCS_ENABLE"] == 1.0 and params["BATT_FS_LOW_ACT"] == 2.0 and params["SYSID_MYGCS"] == 255
