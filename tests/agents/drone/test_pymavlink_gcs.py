"""A plain pymavlink GCS (mavutil, as MAVProxy-style tools use it) can connect, arm and fly the simulator."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from pymavlink import mavutil

from tests.agents.drone.conftest import SimProcess

pytestmark = pytest.mark.integration


def _until(conn: Any, mtype: str | list[str], pred: Callable[[Any], bool], n: int = 400) -> Any:
    """Read messages (each read blocks up to 1 s) until one of ``mtype`` satisfies ``pred``."""
    for _ in range(n):
        msg = conn.recv_match(type=mtype, blocking=True, timeout=1.0)
        if msg is not None and pred(msg):
            return msg
    raise AssertionError(f"no {mtype} matching within {n} messages")


def test_mavutil_connects_arms_takes_off_and_lands(sim: SimProcess) -> None:
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sim.port}", source_system=255)
    try:
        conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        hb = conn.wait_heartbeat(timeout=10)
        assert hb is not None and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        conn.target_system, conn.target_component = hb.get_srcSystem(), hb.get_srcComponent()
        assert conn.flightmode == "STABILIZE"
        conn.mav.command_long_send(
            conn.target_system, conn.target_component, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
            mavutil.mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 50_000, 0, 0, 0, 0, 0,
        )  # fmt: skip
        _until(conn, "GPS_RAW_INT", lambda m: m.fix_type >= 3)
        conn.set_mode("GUIDED")
        _until(conn, "HEARTBEAT", lambda m: conn.flightmode == "GUIDED")
        conn.arducopter_arm()
        _until(conn, "COMMAND_ACK", lambda m: m.command == 400 and m.result == 0)
        conn.motors_armed_wait()
        conn.mav.command_long_send(
            conn.target_system, conn.target_component, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 8
        )
        _until(conn, "COMMAND_ACK", lambda m: m.command == 22 and m.result == 0)
        _until(conn, "GLOBAL_POSITION_INT", lambda m: m.relative_alt > 7_700)
        conn.set_mode("LAND")
        _until(conn, "HEARTBEAT", lambda m: not (m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED))
        pos = _until(conn, "GLOBAL_POSITION_INT", lambda m: True)
        assert abs(pos.relative_alt) < 100
    finally:
        conn.close()
