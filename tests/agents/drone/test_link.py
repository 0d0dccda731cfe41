"""MavlinkLink behaviour against in-process simulators (real MAVLink packets on loopback sockets)."""

from __future__ import annotations

import os
import select
import socket
import threading
from collections.abc import Iterator

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

import sarmesh.agents.drone  # noqa: F401  (registers the drone backend schemes)
from sarmesh.agents.drone.codec import CopterMode, MavCmd
from sarmesh.agents.drone.link import ImageCaptured, MavlinkLink, StatusText
from sarmesh.agents.drone.sim import CopterSim
from sarmesh.errors import CommandRejectedError, ConfigError, LinkError, LinkTimeoutError
from sarmesh.middleware import backends
from tests.agents.drone.conftest import FAST_PARAMS


@pytest.fixture
def copter() -> Iterator[CopterSim]:
    sim = CopterSim(port=0, params={**FAST_PARAMS, "SIM_GPS_LOCK_S": 0.2}).start()
    try:
        yield sim
    finally:
        sim.stop()


@pytest.fixture
def link(copter: CopterSim) -> Iterator[MavlinkLink]:
    host, port = copter.address
    with MavlinkLink(f"udp://{host}:{port}") as lnk:
        lnk.wait_connected(5)
        lnk.wait_for(lambda s: s.gps_ok and s.home is not None, 5, "GPS")
        yield lnk


def _packet(msg: object, sysid: int, compid: int = 1) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return bytes(msg.pack(mav))  # type: ignore[attr-defined]


def test_schemes_are_registered_and_load_lazily() -> None:
    cls, parsed = backends.load("drone", "udp://127.0.0.1:14550")
    assert cls is MavlinkLink and parsed.port == 14550
    for scheme in ("udpin", "tcp", "serial", "sim"):
        assert backends.schemes("drone")[scheme].endswith("link:MavlinkLink")


@pytest.mark.parametrize(
    "url", ["udp://127.0.0.1", "tcp://:5760", "ftp://127.0.0.1:1", "serial://?baud=57600", "serial:///dev/x?baud=9x"]
)
def test_bad_urls_raise_config_error(url: str) -> None:
    with pytest.raises(ConfigError):
        MavlinkLink(url)


def test_sim_url_flies_and_close_is_idempotent() -> None:
    link = MavlinkLink("sim://?sysid=7&gps_lock_s=0.2&param.WPNAV_SPEED_UP=1000&param.PSC_POSZ_P=3")
    try:
        state = link.wait_connected(5)
        assert state.system_id == 7
        link.wait_for(lambda s: s.gps_ok, 5, "GPS")
        link.guided()
        link.arm()
        link.takeoff(3.0)
        link.wait_for(lambda s: s.position is not None and s.position.rel_alt_m > 2.7, 10, "climb")
    finally:
        link.close()
    link.close()
    assert link.closed
    with pytest.raises(LinkError):
        link.command_long(MavCmd.REQUEST_MESSAGE, (148,))


def test_malformed_packets_and_foreign_systems_never_change_state(copter: CopterSim, link: MavlinkLink) -> None:
    addr = link.local_address
    assert addr is not None
    armed_land = mavlink2.MAVLink_heartbeat_message(2, 3, 1 | 128, int(CopterMode.LAND), 4, 3)
    good = _packet(armed_land, sysid=1)
    corrupt = good[:-2] + bytes([good[-2] ^ 0xFF, good[-1]])  # same vehicle, bad CRC
    bad_position = _packet(mavlink2.MAVLink_global_position_int_message(0, 0, 0, 0, 900_000, 0, 0, 0, 0), 77)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for datagram in (b"\xfd\x09\x00garbage", corrupt, _packet(armed_land, sysid=77), bad_position, b"\x00" * 40):
            tx.sendto(datagram, ("127.0.0.1", addr[1]))
        link.wait_for(lambda s: link.stats.malformed >= 3 and link.stats.foreign_system >= 2, 5, "counted drops")
        # The vehicle side: garbage and a command for another system id are counted and ignored too.
        sim_addr = copter.address
        tx.sendto(b"\xfe\x21" + os.urandom(30), sim_addr)
        arm_other = mavlink2.MAVLink_command_long_message(9, 1, MavCmd.COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        tx.sendto(_packet(arm_other, sysid=255, compid=190), sim_addr)
    state = link.wait_for(lambda s: copter.stats.ignored_target >= 1 and copter.stats.malformed >= 1, 5, "sim drops")
    assert not state.armed and state.mode == CopterMode.STABILIZE
    assert state.position is not None and state.position.rel_alt_m < 1.0
    link.guided()  # and the link still works
    assert not link.state.armed


def test_in_progress_ack_then_accepted() -> None:
    with CopterSim(port=0, params={"SIM_GPS_LOCK_S": 0.2}, ack_in_progress=True) as sim:
        host, port = sim.address
        with MavlinkLink(f"udp://{host}:{port}") as link:
            link.wait_connected(5)
            link.wait_for(lambda s: s.gps_ok, 5, "GPS")
            ack = link.command_long(MavCmd.DO_SET_MODE, (1, int(CopterMode.GUIDED)))
            assert ack.progress == 100
            link.wait_for(lambda s: s.mode == CopterMode.GUIDED, 3, "GUIDED")


def test_refusals_carry_reasons(link: MavlinkLink) -> None:
    with pytest.raises(CommandRejectedError, match="NAV_TAKEOFF FAILED"):
        link.takeoff(10.0)  # STABILIZE and disarmed: ArduCopter refuses
    with pytest.raises(CommandRejectedError, match="needs GUIDED"):
        link.goto(0.0, 0.0, 10.0)
    with pytest.raises(CommandRejectedError, match="positive"):
        link.takeoff(float("nan"))
    with pytest.raises(CommandRejectedError, match="16 ASCII"):
        link.set_param("A_NAME_LONGER_THAN_16", 1.0)
    with pytest.raises(LinkTimeoutError, match="NO_SUCH_PARAM"):
        link.get_param("NO_SUCH_PARAM", timeout_s=0.2, retries=1)
    with pytest.raises(CommandRejectedError, match="Arm: Mode not armable"):
        link.set_mode("LAND")
        link.arm()


def test_camera_capture_series_reports_positions(link: MavlinkLink) -> None:
    home = link.state.home
    assert home is not None
    with link.events(ImageCaptured) as images:
        link.start_capture(interval_s=0.1, count=3)
        shots = [images.get(3) for _ in range(3)]
    assert [s.index for s in shots] == [0, 1, 2]
    assert all(s.success and abs(s.lat_deg - home.lat_deg) < 1e-6 for s in shots)
    assert all(abs(s.alt_amsl_m - home.alt_amsl_m) < 0.01 and abs(sum(v * v for v in s.q) - 1) < 1e-6 for s in shots)


def test_auto_disarm_after_disarm_delay(link: MavlinkLink) -> None:
    link.set_param("DISARM_DELAY", 1)
    link.guided()
    with link.events(StatusText) as texts:
        link.arm()
        link.wait_for(lambda s: not s.armed, 5, "auto disarm")
        assert "auto disarm" in texts.get(2).text


def test_udpin_link_answers_a_vehicle_that_sends_to_it() -> None:
    with MavlinkLink("udpin://127.0.0.1:0") as link:
        addr = link.local_address
        assert addr is not None
        with CopterSim(port=0, out=[addr], params={"SIM_GPS_LOCK_S": 0.2}):
            link.wait_connected(5)
            link.wait_for(lambda s: s.gps_ok, 5, "GPS")
            link.guided()


def _bridge(master_fd: int, sock: socket.socket, peer: tuple[str, int], stop: threading.Event) -> None:
    # A serial cable: bytes from the pty go to the simulator's UDP port and back.
    while not stop.is_set():
        readable, _, _ = select.select([master_fd, sock.fileno()], [], [], 0.1)
        if master_fd in readable:
            try:
                data = os.read(master_fd, 4096)
            except OSError:
                return
            sock.sendto(data, peer)
        if sock.fileno() in readable:
            os.write(master_fd, sock.recv(4096))


def test_serial_link_over_a_pty(copter: CopterSim) -> None:
    master, slave = os.openpty()
    path = os.ttyname(slave)
    stop = threading.Event()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        bridge = threading.Thread(target=_bridge, args=(master, sock, copter.address, stop), name="pty-bridge")
        bridge.start()
        try:
            with MavlinkLink(f"serial://{path}?baud=57600") as link:
                link.wait_connected(5)
                link.wait_for(lambda s: s.gps_ok, 5, "GPS")
                link.guided()
                assert link.state.mode == CopterMode.GUIDED
        finally:
            stop.set()
            bridge.join(timeout=5)
            os.close(slave)
            os.close(master)
