"""ArduCopter behaviour model for the simulator: modes, arming, failsafes, missions and point-mass flight.

Pure Python (no pymavlink, no sockets): ``sim.py`` feeds it decoded commands and turns its state and
events into MAVLink. Positions are ENU metres from the boot point (the EKF origin), speeds m/s; the
ArduCopter parameters keep their own units (cm, cm/s, ms, V, mAh) so a GCS can set them by name.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from sarmesh.agents.drone.codec import (
    GLOBAL_FRAMES,
    RELATIVE_ALT_FRAMES,
    CopterMode,
    LandedState,
    MavCmd,
    MavFrame,
    MavResult,
    MissionItem,
    ParamType,
    Severity,
    deg_e7,
    wrap_pi,
)
from sarmesh.geo import GeoOrigin, enu_from_wgs84, wgs84_from_enu

Vec3 = tuple[float, float, float]

_G = 9.80665
_I = ParamType.INT8
_I16 = ParamType.INT16
_I32 = ParamType.INT32
_F = ParamType.REAL32

DEFAULT_PARAMS: dict[str, tuple[float, ParamType]] = {
    "SYSID_THISMAV": (1, _I16),
    "SYSID_MYGCS": (255, _I16),
    "ARMING_CHECK": (1, _I32),
    "DISARM_DELAY": (10, _I),
    "AUTO_OPTIONS": (0, _I32),
    "GUID_TIMEOUT": (3.0, _F),
    "FS_GCS_ENABLE": (0, _I),
    "FS_GCS_TIMEOUT": (5.0, _F),
    "FS_OPTIONS": (0, _I32),
    "BATT_CAPACITY": (5200, _I32),
    "BATT_LOW_VOLT": (10.5, _F),
    "BATT_CRT_VOLT": (0.0, _F),
    "BATT_LOW_MAH": (0, _I32),
    "BATT_CRT_MAH": (0, _I32),
    "BATT_LOW_TIMER": (10, _I),
    "BATT_FS_LOW_ACT": (0, _I),
    "BATT_FS_CRT_ACT": (0, _I),
    "BATT_ARM_VOLT": (0.0, _F),
    "BATT_ARM_MAH": (0, _I32),
    "WPNAV_SPEED": (1000.0, _F),
    "WPNAV_SPEED_UP": (250.0, _F),
    "WPNAV_SPEED_DN": (150.0, _F),
    "WPNAV_ACCEL": (250.0, _F),
    "WPNAV_RADIUS": (200.0, _F),
    "PSC_POSXY_P": (1.0, _F),
    "PSC_POSZ_P": (1.0, _F),
    "LAND_SPEED": (50, _I16),
    "LAND_SPEED_HIGH": (0, _I16),
    "LAND_ALT_LOW": (1000, _I16),
    "RTL_ALT": (1500, _I32),
    "RTL_ALT_FINAL": (0, _I16),
    "RTL_LOIT_TIME": (5000, _I32),
    "RTL_SPEED": (0, _I16),
    "SRTL_ACCURACY": (2.0, _F),
    "WP_YAW_BEHAVIOR": (2, _I),
    # AP_Gripper: off by default, as ArduCopter ships; GRIP_TYPE 1 = servo gripper, PWM per state.
    "GRIP_ENABLE": (0, _I),
    "GRIP_TYPE": (0, _I),
    "GRIP_GRAB": (1900, _I16),
    "GRIP_RELEASE": (1100, _I16),
    # Simulator-only knobs, named like ArduPilot SITL's SIM_* parameters.
    "SIM_GPS_DISABLE": (0, _I),
    "SIM_GPS_LOCK_S": (3.0, _F),
    "SIM_GPS_NOISE": (0.0, _F),
    "SIM_WIND_SPD": (0.0, _F),
    "SIM_WIND_DIR": (0.0, _F),
    "SIM_BATT_VOLTAGE": (12.6, _F),
    "SIM_BATT_REM": (100.0, _F),
    "SIM_HOVER_AMPS": (15.0, _F),
}

ARMABLE_MODES = frozenset(
    {CopterMode.STABILIZE, CopterMode.ALT_HOLD, CopterMode.LOITER, CopterMode.GUIDED, CopterMode.POSHOLD}
)
GPS_MODES = frozenset(
    {
        CopterMode.AUTO,
        CopterMode.GUIDED,
        CopterMode.LOITER,
        CopterMode.RTL,
        CopterMode.POSHOLD,
        CopterMode.BRAKE,
        CopterMode.SMART_RTL,
        CopterMode.CIRCLE,
    }
)
GUIDED_LIKE = frozenset({CopterMode.GUIDED, CopterMode.AUTO, CopterMode.RTL, CopterMode.SMART_RTL})


@dataclass(frozen=True)
class TextEvent:
    """A STATUSTEXT the vehicle sends."""

    severity: Severity
    text: str


@dataclass(frozen=True)
class ItemReachedEvent:
    """MISSION_ITEM_REACHED for ``seq``."""

    seq: int


@dataclass(frozen=True)
class MissionCurrentEvent:
    """The active mission item changed to ``seq``."""

    seq: int


ModelEvent = TextEvent | ItemReachedEvent | MissionCurrentEvent


def _sqrt_controller(error: float, p: float, accel: float) -> float:
    """ArduPilot's sqrt_controller: P control near the target, the braking-distance curve beyond it."""
    p = max(0.1, p)
    linear = accel / (p * p)
    if error <= linear:
        return p * error
    return math.sqrt(2.0 * accel * (error - linear / 2.0))


def _norm(v: Vec3) -> float:
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


class CopterModel:
    """One simulated ArduCopter: call :meth:`step` with wall-clock seconds; read state; drain :attr:`events`."""

    def __init__(
        self,
        origin: GeoOrigin,
        params: dict[str, float] | None = None,
        seed: int = 0,
    ) -> None:
        self.origin = origin
        self.params: dict[str, float] = {k: float(v) for k, (v, _t) in DEFAULT_PARAMS.items()}
        self.param_types: dict[str, ParamType] = {k: t for k, (_v, t) in DEFAULT_PARAMS.items()}
        self._rng = random.Random(seed)
        self.events: list[ModelEvent] = []
        self.time_s = 0.0
        self.pos: Vec3 = (0.0, 0.0, 0.0)
        self.vel: Vec3 = (0.0, 0.0, 0.0)
        self.accel: Vec3 = (0.0, 0.0, 0.0)
        self.yaw_ned = 0.0
        self.yaw_rate = 0.0
        self.yaw_rate_meas = 0.0
        self.roll = 0.0
        self.pitch = 0.0
        self.armed = False
        self.mode = CopterMode.STABILIZE
        self.landed = True
        self.landed_state = LandedState.ON_GROUND
        self.home: Vec3 | None = None
        self.used_mah = 0.0
        self.current_a = 0.0
        self.failsafe_text: str | None = None
        self.mission: list[MissionItem] = [MissionItem(MavCmd.NAV_WAYPOINT)]
        self.mission_current = 0
        self.prearm_injected: str | None = None
        self._gps_locked = False
        self._landed_since = 0.0
        self._touchdown_at: float | None = None
        self._target_pos: Vec3 | None = None
        self._target_vel: Vec3 | None = None
        self._vel_expiry = 0.0
        self._target_yaw: float | None = None
        self._landing = False
        self._speed_override: float | None = None
        self._last_gcs_hb: float | None = None
        self._gcs_failsafe = False
        self._batt_low_since: float | None = None
        self._batt_crt_since: float | None = None
        self._batt_level = 0  # 0 ok, 1 low, 2 critical: failsafes fire once per level, as ArduPilot's do
        self._rtl_phase = ""
        self._rtl_alt = 0.0
        self._rtl_loiter_until = 0.0
        self._srtl_path: list[Vec3] = []
        self._srtl_return: list[Vec3] = []
        self._auto_started = False
        self._auto_hold_until: float | None = None
        self._auto_reached = False
        self._auto_land_phase = ""
        self._brake = False
        self.mission_complete = False
        self.gripper_released = False
        self.gripper_releases = 0
        self.servo_pwm: dict[int, int] = {}
        # Last, so parameters with side effects on the state (SIM_BATT_REM) are not overwritten by it.
        for name, value in (params or {}).items():
            self.set_param(name, value)

    # ------------------------------------------------------------------ parameters
    def set_param(self, name: str, value: float) -> float:
        """Set an existing parameter (cast to its type); raise KeyError for an unknown name."""
        if name not in self.params:
            raise KeyError(name)
        ptype = self.param_types[name]
        stored = float(value) if ptype == ParamType.REAL32 else float(round(value))
        self.params[name] = stored
        if name == "SIM_BATT_REM":
            cap = self.params["BATT_CAPACITY"]
            self.used_mah = cap * (1.0 - max(0.0, min(100.0, stored)) / 100.0)
        return stored

    def p(self, name: str) -> float:
        """A parameter's value."""
        return self.params[name]

    # ------------------------------------------------------------------ derived state
    @property
    def gps_ok(self) -> bool:
        """True when the simulated GPS has a 3D fix."""
        return self._gps_locked and not self.p("SIM_GPS_DISABLE")

    @property
    def remaining_frac(self) -> float:
        """Battery state of charge, 0..1."""
        cap = max(1.0, self.p("BATT_CAPACITY"))
        return max(0.0, min(1.0, 1.0 - self.used_mah / cap))

    @property
    def voltage_v(self) -> float:
        """Pack voltage under load (3S LiPo curve scaled to SIM_BATT_VOLTAGE, with sag)."""
        full = self.p("SIM_BATT_VOLTAGE")
        resting = full * (0.786 + 0.214 * self.remaining_frac)
        return resting - 0.01 * self.current_a

    @property
    def in_failsafe(self) -> bool:
        """True while a GCS or battery failsafe is active (HEARTBEAT system_status CRITICAL)."""
        return self._gcs_failsafe or self._batt_level > 0

    def geodetic(self, noisy: bool = True) -> tuple[float, float, float]:
        """Latitude (deg), longitude (deg), altitude AMSL (m) of the vehicle."""
        e, n, u = self.pos
        sigma = self.p("SIM_GPS_NOISE") if noisy else 0.0
        if sigma > 0.0:
            e += self._rng.gauss(0.0, sigma)
            n += self._rng.gauss(0.0, sigma)
            u += self._rng.gauss(0.0, sigma)
        return wgs84_from_enu(self.origin, e, n, u)

    def home_geodetic(self) -> tuple[float, float, float] | None:
        """Home latitude, longitude (deg) and AMSL altitude (m), None before the first GPS fix."""
        if self.home is None:
            return None
        return wgs84_from_enu(self.origin, *self.home)

    def rel_alt(self) -> float:
        """Altitude above home, m."""
        return self.pos[2] - (self.home[2] if self.home else 0.0)

    def enu_from_global(self, lat_deg: float, lon_deg: float, alt_m: float, frame: int) -> Vec3:
        """ENU point for a global target; relative-altitude frames are measured from home."""
        if frame in RELATIVE_ALT_FRAMES:
            e, n, _ = enu_from_wgs84(self.origin, lat_deg, lon_deg, self.origin.alt_m)
            return e, n, alt_m + (self.home[2] if self.home else 0.0)
        return enu_from_wgs84(self.origin, lat_deg, lon_deg, alt_m)

    # ------------------------------------------------------------------ events
    def text(self, severity: Severity, text: str) -> None:
        """Queue a STATUSTEXT (ArduPilot truncates at 50 characters per chunk; we send one chunk)."""
        self.events.append(TextEvent(severity, text[:50]))

    # ------------------------------------------------------------------ GCS inputs
    def note_gcs_heartbeat(self, sysid: int) -> None:
        """A HEARTBEAT arrived; only SYSID_MYGCS feeds the GCS failsafe, as in ArduPilot."""
        if sysid != int(self.p("SYSID_MYGCS")):
            return
        self._last_gcs_hb = self.time_s
        if self._gcs_failsafe:
            self._gcs_failsafe = False
            self.text(Severity.CRITICAL, "GCS Failsafe Cleared")

    def prearm_failure(self) -> str | None:
        """The first failing pre-arm check as ArduPilot words it, or None when all pass."""
        if not self.p("ARMING_CHECK"):
            return None
        if self.prearm_injected:
            return f"PreArm: {self.prearm_injected}"
        if self.mode in GPS_MODES and not self.gps_ok:
            return "PreArm: Need 3D Fix"
        low_v, low_mah = self.p("BATT_LOW_VOLT"), self.p("BATT_LOW_MAH")
        remaining_mah = self.p("BATT_CAPACITY") - self.used_mah
        if self._batt_level > 0 or (low_v > 0 and self.voltage_v < low_v):
            return "PreArm: Battery 1 low voltage failsafe"
        if low_mah > 0 and remaining_mah < low_mah:
            return "PreArm: Battery 1 low capacity failsafe"
        if self.p("BATT_ARM_VOLT") > 0 and self.voltage_v < self.p("BATT_ARM_VOLT"):
            return "PreArm: Battery 1 below minimum arming voltage"
        if self.p("BATT_ARM_MAH") > 0 and remaining_mah < self.p("BATT_ARM_MAH"):
            return "PreArm: Battery 1 below minimum arming capacity"
        return None

    def arm(self, force: bool = False) -> MavResult:
        """MAV_CMD_COMPONENT_ARM_DISARM p1=1; failure reasons go out as STATUSTEXT first."""
        if self.armed:
            return MavResult.ACCEPTED
        if not force:
            allowed = self.mode in ARMABLE_MODES or (self.mode == CopterMode.AUTO and int(self.p("AUTO_OPTIONS")) & 1)
            if not allowed:
                self.text(Severity.CRITICAL, "Arm: Mode not armable")
                return MavResult.FAILED
            reason = self.prearm_failure()
            if reason is not None:
                self.text(Severity.CRITICAL, reason)
                return MavResult.FAILED
        self.armed = True
        self._landed_since = self.time_s
        self.mission_complete = False
        if self.gps_ok:
            self.home = (self.pos[0], self.pos[1], self.pos[2])
        self._srtl_path = [self.pos]
        self._auto_started = False
        self._target_pos = None
        self._target_vel = None
        return MavResult.ACCEPTED

    def disarm(self, force: bool = False, reason: str = "") -> MavResult:
        """Disarm; ArduCopter refuses in flight unless forced."""
        if not self.armed:
            return MavResult.ACCEPTED
        if not self.landed and not force:
            self.text(Severity.CRITICAL, "Disarm: vehicle in flight")
            return MavResult.FAILED
        self.armed = False
        self._landing = False
        self._target_pos = None
        self._target_vel = None
        self._touchdown_at = None
        if not self.landed:
            self.landed_state = LandedState.IN_AIR  # falls; the step integrates the fall
        self.text(Severity.INFO, f"Disarming motors{': ' + reason if reason else ''}")
        return MavResult.ACCEPTED

    def set_mode(self, mode: int) -> MavResult:
        """DO_SET_MODE / SET_MODE; FAILED when the mode's requirements are not met, as ArduCopter."""
        try:
            new = CopterMode(mode)
        except ValueError:
            self.text(Severity.WARNING, f"Mode change to {mode} failed: unknown mode")
            return MavResult.FAILED
        if new in GPS_MODES and not self.gps_ok:
            self.text(Severity.WARNING, f"Mode change to {new.name} failed: requires position")
            return MavResult.FAILED
        if new == CopterMode.AUTO and len(self.mission) <= 1:
            self.text(Severity.WARNING, "Mode change to AUTO failed: no mission")
            return MavResult.FAILED
        if new == CopterMode.AUTO and self.armed and self.landed and not self._mission_starts_with_takeoff():
            self.text(Severity.CRITICAL, "Auto: Missing Takeoff Cmd")
            return MavResult.FAILED
        if new == CopterMode.SMART_RTL and (not self.armed or self.landed or len(self._srtl_path) < 2):
            self.text(Severity.WARNING, "SmartRTL Unavailable, Trying RTL Mode")
            return MavResult.FAILED
        self._enter_mode(new)
        return MavResult.ACCEPTED

    def _enter_mode(self, new: CopterMode) -> None:
        self.mode = new
        self._target_vel = None
        self._target_yaw = None
        self._landing = False
        self._brake = False
        self._speed_override = None
        self._rtl_phase = ""
        if new in (CopterMode.LOITER, CopterMode.BRAKE, CopterMode.POSHOLD, CopterMode.GUIDED):
            self._brake = not self.landed
            self._target_pos = None if self.landed else self._stopping_point()
        elif new in (CopterMode.STABILIZE, CopterMode.ALT_HOLD, CopterMode.ACRO, CopterMode.SPORT):
            # No RC in the simulator: the pilot is taken to hold the sticks centred, i.e. hold position.
            self._target_pos = None if self.landed else self._stopping_point()
        elif new == CopterMode.LAND:
            self._landing = not self.landed
            self._target_pos = self._stopping_point()
        elif new == CopterMode.RTL:
            self._start_rtl()
        elif new == CopterMode.SMART_RTL:
            self._srtl_return = list(reversed(self._srtl_path))
            self._target_pos = self._srtl_return.pop(0) if self._srtl_return else self.home
        elif new == CopterMode.AUTO:
            self._auto_started = False
            if self.armed and not self.landed:
                self._auto_start()

    def _mission_starts_with_takeoff(self) -> bool:
        for item in self.mission[1:]:
            if item.command == MavCmd.NAV_TAKEOFF:
                return True
            if item.command in (MavCmd.NAV_WAYPOINT, MavCmd.NAV_LOITER_UNLIM, MavCmd.NAV_LAND):
                return False
        return False

    def takeoff(self, alt_m: float) -> MavResult:
        """MAV_CMD_NAV_TAKEOFF (p7 = altitude above home): GUIDED, armed and on the ground only."""
        if self.mode != CopterMode.GUIDED or not self.armed or not self.landed or alt_m <= 0:
            return MavResult.FAILED
        base = self.home[2] if self.home else 0.0
        self._target_pos = (self.pos[0], self.pos[1], base + alt_m)
        self._target_vel = None
        self.landed = False
        self.landed_state = LandedState.TAKEOFF
        return MavResult.ACCEPTED

    def set_position_target(self, target: Vec3, yaw_ned: float | None = None) -> bool:
        """A GUIDED position target (ENU); ignored, as ArduCopter does, outside GUIDED or on the ground."""
        if self.mode != CopterMode.GUIDED or not self.armed or self.landed:
            return False
        self._target_pos = (target[0], target[1], max(0.0, target[2]))
        self._target_vel = None
        self._brake = False
        self._target_yaw = yaw_ned
        return True

    def set_velocity_target(self, vel_enu: Vec3, yaw_rate: float | None = None) -> bool:
        """A GUIDED velocity target; it lapses after GUID_TIMEOUT seconds without a new one."""
        if self.mode != CopterMode.GUIDED or not self.armed or self.landed:
            return False
        self._target_vel = vel_enu
        self._vel_expiry = self.time_s + self.p("GUID_TIMEOUT")
        self._target_pos = None
        self._brake = False
        self._target_yaw = None
        self.yaw_rate = yaw_rate or 0.0
        return True

    def do_gripper(self, action: int) -> MavResult:
        """MAV_CMD_DO_GRIPPER (p2: 0 release, 1 grab). FAILED while GRIP_ENABLE is 0, as ArduCopter."""
        if not self.p("GRIP_ENABLE") or action not in (0, 1):
            return MavResult.FAILED
        if action == 0:
            self.gripper_released = True
            self.gripper_releases += 1
            self.text(Severity.INFO, "Gripper load released")
        else:
            self.gripper_released = False
            self.text(Severity.INFO, "Gripper load grabbed")
        return MavResult.ACCEPTED

    def do_set_servo(self, servo: int, pwm: int) -> MavResult:
        """MAV_CMD_DO_SET_SERVO: output ``pwm`` µs on SERVO1..16 (any PWM outside 800..2200 is refused)."""
        if not 1 <= servo <= 16 or not 800 <= pwm <= 2200:
            return MavResult.FAILED
        self.servo_pwm[servo] = pwm
        return MavResult.ACCEPTED

    def set_speed(self, speed_mps: float) -> None:
        """MAV_CMD_DO_CHANGE_SPEED: horizontal speed for the current navigation."""
        if speed_mps > 0:
            self._speed_override = speed_mps

    def set_home(self, target: Vec3 | None) -> bool:
        """MAV_CMD_DO_SET_HOME: current location (None) or the given ENU point."""
        if not self.gps_ok:
            return False
        self.home = target if target is not None else self.pos
        return True

    # ------------------------------------------------------------------ missions
    def set_mission(self, items: list[MissionItem]) -> None:
        """Replace the stored mission (item 0 is home and is kept as ArduPilot keeps its own home)."""
        self.mission = [self.mission[0], *items[1:]] if items else [self.mission[0]]
        self.mission_current = 0
        self._auto_started = False
        if self.mode == CopterMode.AUTO and len(self.mission) <= 1:
            self._enter_mode(CopterMode.LOITER)

    def mission_item(self, seq: int) -> MissionItem:
        """Stored item ``seq``; item 0 reports the current home, as ArduPilot does."""
        if seq == 0:
            home = self.home_geodetic()
            if home is None:
                return self.mission[0]
            return MissionItem(
                MavCmd.NAV_WAYPOINT, frame=MavFrame.GLOBAL_INT, x=deg_e7(home[0]), y=deg_e7(home[1]), z=home[2]
            )
        return self.mission[seq]

    def mission_start(self, first: int = 0) -> MavResult:
        """MAV_CMD_MISSION_START: switch to AUTO (if needed) and start or resume the mission."""
        if self.mode != CopterMode.AUTO and self.set_mode(CopterMode.AUTO) != MavResult.ACCEPTED:
            return MavResult.FAILED
        if not self.armed:
            return MavResult.FAILED
        if first > 0:
            self.mission_current = min(first, len(self.mission) - 1)
        self._auto_start()
        return MavResult.ACCEPTED

    def set_mission_current(self, seq: int) -> bool:
        """MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT."""
        if not 0 <= seq < len(self.mission):
            return False
        self.mission_current = max(1, seq) if len(self.mission) > 1 else 0
        self.events.append(MissionCurrentEvent(self.mission_current))
        if self.mode == CopterMode.AUTO and self._auto_started:
            self._auto_begin_item()
        return True

    def _auto_start(self) -> None:
        if len(self.mission) <= 1:
            return
        if self.mission_complete or self.mission_current < 1:
            self.mission_current = 1
            self.mission_complete = False
        self._auto_started = True
        self._auto_begin_item()

    def _item_target(self, item: MissionItem) -> Vec3:
        if item.frame in GLOBAL_FRAMES and (item.x or item.y):
            return self.enu_from_global(item.lat_deg, item.lon_deg, item.z, item.frame)
        if item.frame in GLOBAL_FRAMES:
            base = self.home[2] if self.home and item.frame in RELATIVE_ALT_FRAMES else 0.0
            return self.pos[0], self.pos[1], item.z + base
        return self.pos

    def _auto_begin_item(self) -> None:
        while self.mission_current < len(self.mission):
            item = self.mission[self.mission_current]
            self.events.append(MissionCurrentEvent(self.mission_current))
            self._auto_hold_until = None
            self._auto_reached = False
            self._landing = False
            self._rtl_phase = ""
            cmd = item.command
            if cmd == MavCmd.NAV_TAKEOFF:
                base = self.home[2] if self.home else 0.0
                self._target_pos = (self.pos[0], self.pos[1], max(self.pos[2], base + item.z))
                if self.landed:
                    self.landed = False
                    self.landed_state = LandedState.TAKEOFF
                return
            if cmd in (MavCmd.NAV_WAYPOINT, MavCmd.NAV_LOITER_UNLIM):
                self._target_pos = self._item_target(item)
                return
            if cmd == MavCmd.NAV_RETURN_TO_LAUNCH:
                self._start_rtl()
                return
            if cmd == MavCmd.NAV_LAND:
                target = self._item_target(item)
                self._target_pos = (target[0], target[1], self.pos[2])
                self._auto_land_phase = "approach"
                return
            if cmd == MavCmd.DO_CHANGE_SPEED:
                self.set_speed(item.param2)
            # DO_* and unsupported commands complete at once.
            self.mission_current += 1
        self._finish_mission()

    def _finish_mission(self) -> None:
        self.mission_complete = True
        self.mission_current = len(self.mission) - 1
        self._auto_started = False
        self.text(Severity.INFO, "Mission Complete")
        if self.landed:
            if self.armed:
                self.disarm(reason="mission complete")
        else:
            self._target_pos = self._stopping_point()

    def _auto_advance(self) -> None:
        self.events.append(ItemReachedEvent(self.mission_current))
        self.mission_current += 1
        if self.mission_current >= len(self.mission):
            self._finish_mission()
        else:
            self._auto_begin_item()

    def _auto_update(self) -> None:
        if not self._auto_started or self.mission_current >= len(self.mission):
            return
        item = self.mission[self.mission_current]
        cmd = item.command
        if cmd == MavCmd.NAV_TAKEOFF:
            if self._target_pos is not None and self.pos[2] >= self._target_pos[2] - 0.3:
                self.landed_state = LandedState.IN_AIR
                self._auto_advance()
        elif cmd == MavCmd.NAV_WAYPOINT:
            if self._target_pos is None:
                return
            radius = max(0.05, self.p("WPNAV_RADIUS") / 100.0)
            if not self._auto_reached and _norm(self._delta(self._target_pos)) <= radius:
                self._auto_reached = True
                self._auto_hold_until = self.time_s + max(0.0, item.param1)
            if self._auto_reached and self._auto_hold_until is not None and self.time_s >= self._auto_hold_until:
                self._auto_advance()
        elif cmd == MavCmd.NAV_LOITER_UNLIM:
            if self._target_pos is not None and not self._auto_reached:
                radius = max(0.05, self.p("WPNAV_RADIUS") / 100.0)
                self._auto_reached = _norm(self._delta(self._target_pos)) <= radius
        elif cmd == MavCmd.NAV_LAND:
            if self._auto_land_phase == "approach" and self._target_pos is not None:
                if math.hypot(*self._delta(self._target_pos)[:2]) < 0.5:
                    self._auto_land_phase = "descend"
                    self._landing = True
            elif self.landed and not self.armed:
                self.events.append(ItemReachedEvent(self.mission_current))
                self._finish_mission()
        elif cmd == MavCmd.NAV_RETURN_TO_LAUNCH and self.landed and not self.armed:
            self.events.append(ItemReachedEvent(self.mission_current))
            self._finish_mission()

    # ------------------------------------------------------------------ RTL / SmartRTL
    def _start_rtl(self) -> None:
        home = self.home or (0.0, 0.0, 0.0)
        self._rtl_alt = max(self.pos[2], home[2] + self.p("RTL_ALT") / 100.0)
        if self.landed:
            self._rtl_phase = "done"
            self._target_pos = None
            return
        self._rtl_phase = "climb"
        self._target_pos = (self.pos[0], self.pos[1], self._rtl_alt)
        rtl_speed = self.p("RTL_SPEED") / 100.0
        if rtl_speed > 0:
            self._speed_override = rtl_speed

    def _rtl_update(self) -> None:
        home = self.home or (0.0, 0.0, 0.0)
        if self._rtl_phase == "climb" and self.pos[2] >= self._rtl_alt - 0.3:
            self._rtl_phase = "return"
            self._target_pos = (home[0], home[1], self._rtl_alt)
        elif self._rtl_phase == "return" and _norm(self._delta((home[0], home[1], self._rtl_alt))) < 0.5:
            self._rtl_phase = "loiter"
            self._rtl_loiter_until = self.time_s + self.p("RTL_LOIT_TIME") / 1000.0
        elif self._rtl_phase == "loiter" and self.time_s >= self._rtl_loiter_until:
            final = self.p("RTL_ALT_FINAL") / 100.0
            if final > 0:
                self._rtl_phase = "final"
                self._target_pos = (home[0], home[1], home[2] + final)
            else:
                self._rtl_phase = "land"
                self._landing = True
                self._target_pos = (home[0], home[1], self.pos[2])

    def _smart_rtl_update(self) -> None:
        if self._landing or self._target_pos is None:
            return
        if _norm(self._delta(self._target_pos)) < 1.0:
            if self._srtl_return:
                self._target_pos = self._srtl_return.pop(0)
            else:
                self._landing = True

    # ------------------------------------------------------------------ failsafes
    def _failsafe_action(self, action: int, reason: str) -> None:
        """Run an ArduCopter failsafe action number (GCS and battery share the numbering 1..5)."""
        if not self.armed:
            return
        if self.landed:
            self.disarm(reason=reason)
            return
        if action == 1:
            self._enter_mode(CopterMode.RTL if reason.startswith("GCS") else CopterMode.LAND)
        elif action == 2:
            if reason.startswith("GCS") and self.mode == CopterMode.AUTO:
                return
            self._enter_mode(CopterMode.RTL)
        elif action in (3, 4):
            if self.set_mode(CopterMode.SMART_RTL) != MavResult.ACCEPTED:
                self._enter_mode(CopterMode.RTL if action == 3 else CopterMode.LAND)
        elif action == 5:
            if reason.startswith("GCS"):
                self._enter_mode(CopterMode.LAND)
            else:
                self.disarm(force=True, reason="battery terminate")
        elif action == 7:
            self._enter_mode(CopterMode.BRAKE)
        else:
            self._enter_mode(CopterMode.RTL)

    def _check_failsafes(self) -> None:
        enable = int(self.p("FS_GCS_ENABLE"))
        if (
            enable
            and self.armed
            and not self._gcs_failsafe
            and self._last_gcs_hb is not None
            and self.time_s - self._last_gcs_hb > self.p("FS_GCS_TIMEOUT")
        ):
            self._gcs_failsafe = True
            self.text(Severity.CRITICAL, "GCS Failsafe")
            self._failsafe_action(enable, "GCS failsafe")
        remaining_mah = self.p("BATT_CAPACITY") - self.used_mah
        volt = self.voltage_v + 0.01 * self.current_a  # ArduPilot judges the sag-compensated voltage
        low = (self.p("BATT_LOW_VOLT") > 0 and volt < self.p("BATT_LOW_VOLT")) or (
            self.p("BATT_LOW_MAH") > 0 and remaining_mah < self.p("BATT_LOW_MAH")
        )
        crt = (self.p("BATT_CRT_VOLT") > 0 and volt < self.p("BATT_CRT_VOLT")) or (
            self.p("BATT_CRT_MAH") > 0 and remaining_mah < self.p("BATT_CRT_MAH")
        )
        timer = self.p("BATT_LOW_TIMER")
        volt_low = self.p("BATT_LOW_VOLT") > 0 and volt < self.p("BATT_LOW_VOLT")
        mah_low = self.p("BATT_LOW_MAH") > 0 and remaining_mah < self.p("BATT_LOW_MAH")
        self._batt_low_since = (self._batt_low_since or self.time_s) if low else None
        self._batt_crt_since = (self._batt_crt_since or self.time_s) if crt else None
        # Capacity thresholds trip at once; voltage thresholds must persist for BATT_LOW_TIMER seconds.
        low_due = low and (mah_low or (volt_low and self.time_s - (self._batt_low_since or 0.0) >= timer))
        crt_due = crt and self.time_s - (self._batt_crt_since or 0.0) >= (
            0.0 if self.p("BATT_CRT_MAH") > 0 and remaining_mah < self.p("BATT_CRT_MAH") else timer
        )
        if crt_due and self._batt_level < 2:
            self._batt_level = 2
            self.text(Severity.CRITICAL, f"Battery 1 is critical {volt:.2f}V used {self.used_mah:.0f} mAh")
            self._failsafe_action(int(self.p("BATT_FS_CRT_ACT")), "battery critical")
        elif low_due and self._batt_level < 1:
            self._batt_level = 1
            self.text(Severity.CRITICAL, f"Battery 1 is low {volt:.2f}V used {self.used_mah:.0f} mAh")
            self._failsafe_action(int(self.p("BATT_FS_LOW_ACT")), "battery low")

    # ------------------------------------------------------------------ flight
    def _delta(self, target: Vec3) -> Vec3:
        return target[0] - self.pos[0], target[1] - self.pos[1], target[2] - self.pos[2]

    def _stopping_point(self) -> Vec3:
        accel = max(0.5, self.p("WPNAV_ACCEL") / 100.0)
        vx, vy, vz = self.vel
        return (
            self.pos[0] + vx * abs(vx) / (2 * accel),
            self.pos[1] + vy * abs(vy) / (2 * accel),
            max(0.0, self.pos[2] + vz * abs(vz) / (2 * accel)),
        )

    def _land_speed(self) -> float:
        low = self.p("LAND_ALT_LOW") / 100.0
        if self.rel_alt() > low:
            high = self.p("LAND_SPEED_HIGH") / 100.0
            return high if high > 0 else self.p("WPNAV_SPEED_DN") / 100.0
        return self.p("LAND_SPEED") / 100.0

    def _desired_velocity(self) -> Vec3:
        accel = max(0.5, self.p("WPNAV_ACCEL") / 100.0)
        speed_h = self._speed_override or self.p("WPNAV_SPEED") / 100.0
        up, down = self.p("WPNAV_SPEED_UP") / 100.0, self.p("WPNAV_SPEED_DN") / 100.0
        if self._target_vel is not None:
            if self.time_s > self._vel_expiry:
                # ArduCopter stops when velocity targets stop arriving (GUID_TIMEOUT).
                self._target_vel = None
                self._brake = True
                self._target_pos = None
            else:
                return self._target_vel
        if self._brake:
            if _norm(self.vel) < 0.05:
                self._brake = False
                self._target_pos = self.pos
            return (0.0, 0.0, 0.0)
        if self._target_pos is None:
            return (0.0, 0.0, 0.0)
        dx, dy, dz = self._delta(self._target_pos)
        dist_h = math.hypot(dx, dy)
        vh = min(speed_h, _sqrt_controller(dist_h, self.p("PSC_POSXY_P"), accel))
        vx, vy = (dx / dist_h * vh, dy / dist_h * vh) if dist_h > 1e-6 else (0.0, 0.0)
        if self._landing:
            return vx, vy, -self._land_speed()
        vz = _sqrt_controller(abs(dz), self.p("PSC_POSZ_P"), accel)
        vz = min(vz, up) if dz > 0 else -min(vz, down)
        return vx, vy, vz

    def _integrate(self, dt: float) -> None:
        if self.landed or not self.armed:
            falling = not self.armed and not self.landed
            self.accel = (0.0, 0.0, -_G if falling else 0.0)
            if falling:
                vz = self.vel[2] - _G * dt
                z = self.pos[2] + vz * dt
                self.vel = (0.0, 0.0, vz)
                self.pos = (self.pos[0], self.pos[1], z)
                if z <= 0.0:
                    self.pos = (self.pos[0], self.pos[1], 0.0)
                    self.vel = (0.0, 0.0, 0.0)
                    self.landed = True
                    self.landed_state = LandedState.ON_GROUND
            else:
                self.vel = (0.0, 0.0, 0.0)
            return
        desired = self._desired_velocity()
        accel_max = max(0.5, self.p("WPNAV_ACCEL") / 100.0) * (3.0 if self._brake else 1.0)
        dv = tuple(d - v for d, v in zip(desired, self.vel, strict=True))
        mag = _norm(dv)  # type: ignore[arg-type]
        limit = accel_max * dt
        scale = 1.0 if mag <= limit else limit / mag
        new_vel = (self.vel[0] + dv[0] * scale, self.vel[1] + dv[1] * scale, self.vel[2] + dv[2] * scale)
        self.accel = tuple((n - o) / dt for n, o in zip(new_vel, self.vel, strict=True))  # type: ignore[assignment]
        self.vel = new_vel
        wind = self.p("SIM_WIND_SPD")
        drift = (0.0, 0.0)
        if wind > 0:
            # The position controller cancels most of the wind; a gusty fifth of it reaches the airframe.
            frm = math.radians(self.p("SIM_WIND_DIR"))
            gust = 0.2 * wind * (1.0 + 0.3 * self._rng.gauss(0.0, 1.0))
            drift = (-math.sin(frm) * gust, -math.cos(frm) * gust)
        x = self.pos[0] + (self.vel[0] + drift[0]) * dt
        y = self.pos[1] + (self.vel[1] + drift[1]) * dt
        z = self.pos[2] + self.vel[2] * dt
        ground = 0.0
        if z <= ground and self.vel[2] <= 0.0 and self.landed_state != LandedState.TAKEOFF:
            z = ground
            self.vel = (0.0, 0.0, 0.0)
            self.landed = True
            self.landed_state = LandedState.ON_GROUND
            self._landed_since = self.time_s
            self._touchdown_at = self.time_s
            self._target_pos = None
        self.pos = (x, y, max(ground, z))
        if self.landed_state == LandedState.TAKEOFF and self.rel_alt() > 1.0:
            self.landed_state = LandedState.IN_AIR
        elif not self.landed and self.landed_state != LandedState.TAKEOFF:
            self.landed_state = LandedState.LANDING if self._landing else LandedState.IN_AIR

    def _update_attitude(self, dt: float) -> None:
        ax, ay, _ = self.accel
        yaw_before = self.yaw_ned
        speed_h = math.hypot(self.vel[0], self.vel[1])
        if self._target_yaw is not None:
            target = self._target_yaw
        elif self._target_vel is not None and self.yaw_rate:
            target = self.yaw_ned + self.yaw_rate * dt
        elif speed_h > 1.0 and self.mode in GUIDED_LIKE and self.p("WP_YAW_BEHAVIOR"):
            target = math.atan2(self.vel[0], self.vel[1])  # heading from north, CW
        else:
            target = self.yaw_ned
        err = wrap_pi(target - self.yaw_ned)
        step = math.radians(90.0) * dt
        self.yaw_ned = wrap_pi(self.yaw_ned + max(-step, min(step, err)))
        fwd = ay * math.cos(self.yaw_ned) + ax * math.sin(self.yaw_ned)
        right = -ay * math.sin(self.yaw_ned) + ax * math.cos(self.yaw_ned)
        self.pitch = -math.atan2(fwd, _G) if not self.landed else 0.0
        self.roll = math.atan2(right, _G) if not self.landed else 0.0
        if dt > 0:
            self.yaw_rate_meas = wrap_pi(self.yaw_ned - yaw_before) / dt

    def _update_battery(self, dt: float) -> None:
        if not self.armed:
            self.current_a = 0.3
        elif self.landed:
            self.current_a = 2.0
        else:
            speed = _norm(self.vel)
            self.current_a = self.p("SIM_HOVER_AMPS") * (1.0 + 0.02 * speed * speed / 4.0)
        self.used_mah += self.current_a * dt / 3.6

    def step(self, dt: float) -> None:
        """Advance the vehicle by ``dt`` seconds of wall time."""
        if dt <= 0:
            return
        dt = min(dt, 0.2)
        self.time_s += dt
        if not self._gps_locked and self.time_s >= self.p("SIM_GPS_LOCK_S"):
            self._gps_locked = True
        if self.gps_ok and self.home is None:
            self.home = self.pos
            self.text(Severity.INFO, "EKF3 IMU0 origin set")
        if self.mode in GPS_MODES and not self.gps_ok and self.armed and not self.landed:
            # ArduCopter drops to LAND when it loses its position estimate in a GPS mode.
            self.text(Severity.CRITICAL, "EKF failsafe: GPS lost")
            self._enter_mode(CopterMode.LAND)
        if self.mode == CopterMode.RTL or (self.mode == CopterMode.AUTO and self._rtl_phase):
            self._rtl_update()
        elif self.mode == CopterMode.SMART_RTL:
            self._smart_rtl_update()
        if self.mode == CopterMode.AUTO:
            self._auto_update()
        self._integrate(dt)
        self._update_attitude(dt)
        self._update_battery(dt)
        if self.armed and not self.landed and self.pos is not None:
            last = self._srtl_path[-1] if self._srtl_path else self.pos
            if _norm((self.pos[0] - last[0], self.pos[1] - last[1], self.pos[2] - last[2])) >= self.p("SRTL_ACCURACY"):
                self._srtl_path.append(self.pos)
        self._check_failsafes()
        if self.armed and self.landed:
            if self._touchdown_at is not None and self.mode in (
                CopterMode.LAND,
                CopterMode.RTL,
                CopterMode.SMART_RTL,
                CopterMode.AUTO,
            ):
                if self.time_s - self._touchdown_at >= 1.0:
                    self.disarm(reason="landed")
            else:
                delay = self.p("DISARM_DELAY")
                if delay > 0 and self.time_s - self._landed_since >= delay:
                    self.disarm(reason="auto disarm")
        elif not self.landed:
            self._landed_since = self.time_s
            self._touchdown_at = None

    # ------------------------------------------------------------------ helpers for the MAVLink front end
    def velocity_ned(self) -> Vec3:
        """Velocity north, east, down in m/s."""
        return self.vel[1], self.vel[0], -self.vel[2]

    def local_ned(self) -> Vec3:
        """Position north, east, down from the EKF origin, m."""
        return self.pos[1], self.pos[0], -self.pos[2]

    def target_position(self) -> Vec3 | None:
        """The current position target (ENU), if any."""
        return self._target_pos

    def target_velocity(self) -> Vec3 | None:
        """The current velocity target (ENU), if any."""
        return self._target_vel
