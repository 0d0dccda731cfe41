"""Pure MAVLink helpers: ArduCopter mode table, command and result numbers, type masks, unit conversions.

No pymavlink here: the numbers are the MAVLink common / ardupilotmega dialect values (checked against
pymavlink 2.4.50), so the agent and the tests can reason about them without the hardware library.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

from sarmesh.errors import ConfigError


class CopterMode(IntEnum):
    """ArduCopter ``custom_mode`` numbers carried in HEARTBEAT and set with MAV_CMD_DO_SET_MODE."""

    STABILIZE = 0
    ACRO = 1
    ALT_HOLD = 2
    AUTO = 3
    GUIDED = 4
    LOITER = 5
    RTL = 6
    CIRCLE = 7
    LAND = 9
    DRIFT = 11
    SPORT = 13
    POSHOLD = 16
    BRAKE = 17
    SMART_RTL = 21


def copter_mode(mode: CopterMode | str | int) -> CopterMode:
    """Normalise a mode given as enum, name (``"guided"``, ``"SMART_RTL"``) or number."""
    if isinstance(mode, CopterMode):
        return mode
    if isinstance(mode, str):
        try:
            return CopterMode[mode.strip().upper().replace("-", "_")]
        except KeyError:
            raise ConfigError(
                f"unknown ArduCopter mode {mode!r} (known: {', '.join(m.name for m in CopterMode)})"
            ) from None
    try:
        return CopterMode(int(mode))
    except ValueError:
        raise ConfigError(f"unknown ArduCopter custom mode number {mode!r}") from None


def mode_name(custom_mode: int | None) -> str:
    """Readable name of a custom mode number, ``"MODE_<n>"`` when unknown, ``"UNKNOWN"`` for None."""
    if custom_mode is None:
        return "UNKNOWN"
    try:
        return CopterMode(custom_mode).name
    except ValueError:
        return f"MODE_{custom_mode}"


class MavCmd(IntEnum):
    """MAV_CMD numbers this package sends or the simulator serves."""

    NAV_WAYPOINT = 16
    NAV_LOITER_UNLIM = 17
    NAV_RETURN_TO_LAUNCH = 20
    NAV_LAND = 21
    NAV_TAKEOFF = 22
    CONDITION_YAW = 115
    DO_SET_MODE = 176
    DO_CHANGE_SPEED = 178
    DO_SET_HOME = 179
    DO_SET_SERVO = 183
    DO_REPOSITION = 192
    DO_GRIPPER = 211
    DO_SET_MISSION_CURRENT = 224
    MISSION_START = 300
    COMPONENT_ARM_DISARM = 400
    GET_MESSAGE_INTERVAL = 510
    SET_MESSAGE_INTERVAL = 511
    REQUEST_MESSAGE = 512
    REQUEST_AUTOPILOT_CAPABILITIES = 520
    REQUEST_CAMERA_INFORMATION = 521
    IMAGE_START_CAPTURE = 2000
    IMAGE_STOP_CAPTURE = 2001


def command_name(command: int) -> str:
    """``MAV_CMD_<NAME>`` for known commands, ``MAV_CMD_<n>`` otherwise."""
    try:
        return f"MAV_CMD_{MavCmd(command).name}"
    except ValueError:
        return f"MAV_CMD_{command}"


class MavResult(IntEnum):
    """COMMAND_ACK ``result`` values."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6


def result_name(result: int) -> str:
    """Name of a COMMAND_ACK result, ``RESULT_<n>`` when unknown."""
    try:
        return MavResult(result).name
    except ValueError:
        return f"RESULT_{result}"


class MissionResult(IntEnum):
    """MISSION_ACK ``type`` values (MAV_MISSION_RESULT)."""

    ACCEPTED = 0
    ERROR = 1
    UNSUPPORTED_FRAME = 2
    UNSUPPORTED = 3
    NO_SPACE = 4
    INVALID = 5
    INVALID_SEQUENCE = 13
    DENIED = 14
    OPERATION_CANCELLED = 15


def mission_result_name(result: int) -> str:
    """Name of a MISSION_ACK result, ``MISSION_RESULT_<n>`` when unknown."""
    try:
        return MissionResult(result).name
    except ValueError:
        return f"MISSION_RESULT_{result}"


class MavFrame(IntEnum):
    """MAV_FRAME values used by position targets and mission items."""

    GLOBAL = 0
    LOCAL_NED = 1
    MISSION = 2
    GLOBAL_RELATIVE_ALT = 3
    LOCAL_ENU = 4
    GLOBAL_INT = 5
    GLOBAL_RELATIVE_ALT_INT = 6
    LOCAL_OFFSET_NED = 7
    BODY_NED = 8
    BODY_OFFSET_NED = 9
    GLOBAL_TERRAIN_ALT = 10
    GLOBAL_TERRAIN_ALT_INT = 11


GLOBAL_FRAMES = frozenset({0, 3, 5, 6, 10, 11})
"""Frames whose x/y are latitude/longitude."""
RELATIVE_ALT_FRAMES = frozenset({3, 6, 10, 11})
"""Frames whose altitude is relative to home (terrain frames treated as relative: no terrain model)."""

# POSITION_TARGET_TYPEMASK bits: a set bit means "ignore this field".
IGNORE_POSITION = 0x0007
IGNORE_VELOCITY = 0x0038
IGNORE_ACCEL = 0x01C0
FORCE_SET = 0x0200
IGNORE_YAW = 0x0400
IGNORE_YAW_RATE = 0x0800
TYPE_MASK_POSITION = 0x0FF8
"""Position only (velocity, acceleration, yaw and yaw rate ignored)."""
TYPE_MASK_POSITION_YAW = TYPE_MASK_POSITION & ~IGNORE_YAW
TYPE_MASK_VELOCITY = IGNORE_POSITION | IGNORE_ACCEL | IGNORE_YAW | IGNORE_YAW_RATE
"""Velocity only: 0x0DC7."""
TYPE_MASK_VELOCITY_YAW_RATE = TYPE_MASK_VELOCITY & ~IGNORE_YAW_RATE


class ModeFlag(IntEnum):
    """HEARTBEAT ``base_mode`` bits (MAV_MODE_FLAG)."""

    CUSTOM_MODE_ENABLED = 1
    TEST_ENABLED = 2
    AUTO_ENABLED = 4
    GUIDED_ENABLED = 8
    STABILIZE_ENABLED = 16
    HIL_ENABLED = 32
    MANUAL_INPUT_ENABLED = 64
    SAFETY_ARMED = 128


class MavState(IntEnum):
    """HEARTBEAT ``system_status`` (MAV_STATE)."""

    UNINIT = 0
    BOOT = 1
    CALIBRATING = 2
    STANDBY = 3
    ACTIVE = 4
    CRITICAL = 5
    EMERGENCY = 6
    POWEROFF = 7


class LandedState(IntEnum):
    """EXTENDED_SYS_STATE ``landed_state`` (MAV_LANDED_STATE)."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Severity(IntEnum):
    """STATUSTEXT severity (MAV_SEVERITY)."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


class ParamType(IntEnum):
    """PARAM_VALUE / PARAM_SET ``param_type`` (MAV_PARAM_TYPE)."""

    UINT8 = 1
    INT8 = 2
    UINT16 = 3
    INT16 = 4
    UINT32 = 5
    INT32 = 6
    REAL32 = 9


# EKF_STATUS_REPORT flags (ESTIMATOR_STATUS_FLAGS) that must be set for a usable GPS position solution.
EKF_ATTITUDE = 1
EKF_VELOCITY_HORIZ = 2
EKF_VELOCITY_VERT = 4
EKF_POS_HORIZ_REL = 8
EKF_POS_HORIZ_ABS = 16
EKF_POS_VERT_ABS = 32
EKF_CONST_POS_MODE = 128
EKF_POSITION_OK = EKF_ATTITUDE | EKF_VELOCITY_HORIZ | EKF_POS_HORIZ_ABS | EKF_POS_VERT_ABS

ARM_FORCE_MAGIC = 21196.0
"""MAV_CMD_COMPONENT_ARM_DISARM param2 that skips pre-arm (arm) or in-flight (disarm) checks."""

MAV_TYPE_GCS = 6
MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_CAMERA = 100
MAV_COMP_ID_MISSIONPLANNER = 190
MAV_COMP_ID_ONBOARD_COMPUTER = 191


def deg_e7(deg: float) -> int:
    """Degrees to the int32 degE7 used by *_INT messages."""
    return round(deg * 1e7)


def from_deg_e7(value: int) -> float:
    """degE7 to degrees."""
    return value / 1e7


def mm(metres: float) -> int:
    """Metres to integer millimetres."""
    return round(metres * 1000.0)


def metres_from_mm(value: int) -> float:
    """Integer millimetres to metres."""
    return value / 1000.0


def wrap_pi(angle_rad: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def ned_yaw_from_enu(yaw_enu_rad: float) -> float:
    """Mission-frame yaw (CCW from east) to MAVLink heading (CW from north), radians in [-pi, pi)."""
    return wrap_pi(math.pi / 2.0 - yaw_enu_rad)


def enu_yaw_from_ned(yaw_ned_rad: float) -> float:
    """MAVLink heading (CW from north) to mission-frame yaw (CCW from east), radians in [-pi, pi)."""
    return wrap_pi(math.pi / 2.0 - yaw_ned_rad)


@dataclass(frozen=True)
class MissionItem:
    """One mission item as MISSION_ITEM_INT carries it; the sequence number is its position in a list.

    ``x``/``y`` are latitude/longitude in degE7 for global frames (local metres × 1e4 otherwise, as the
    MAVLink spec defines), ``z`` is altitude in metres in ``frame``. Parameters follow the command.
    """

    command: int
    frame: int = MavFrame.GLOBAL_RELATIVE_ALT_INT
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    autocontinue: bool = True

    @property
    def lat_deg(self) -> float:
        """Latitude in degrees (global frames)."""
        return from_deg_e7(self.x)

    @property
    def lon_deg(self) -> float:
        """Longitude in degrees (global frames)."""
        return from_deg_e7(self.y)

    @classmethod
    def waypoint(cls, lat_deg: float, lon_deg: float, rel_alt_m: float, hold_s: float = 0.0) -> MissionItem:
        """NAV_WAYPOINT at a point, altitude relative to home."""
        return cls(MavCmd.NAV_WAYPOINT, param1=hold_s, x=deg_e7(lat_deg), y=deg_e7(lon_deg), z=rel_alt_m)

    @classmethod
    def takeoff(cls, rel_alt_m: float) -> MissionItem:
        """NAV_TAKEOFF to an altitude relative to home, at the current position."""
        return cls(MavCmd.NAV_TAKEOFF, z=rel_alt_m)

    @classmethod
    def loiter_unlimited(cls, lat_deg: float, lon_deg: float, rel_alt_m: float) -> MissionItem:
        """NAV_LOITER_UNLIM: fly to the point and hold there until the mode changes."""
        return cls(MavCmd.NAV_LOITER_UNLIM, x=deg_e7(lat_deg), y=deg_e7(lon_deg), z=rel_alt_m)

    @classmethod
    def return_to_launch(cls) -> MissionItem:
        """NAV_RETURN_TO_LAUNCH."""
        return cls(MavCmd.NAV_RETURN_TO_LAUNCH)

    @classmethod
    def land(cls, lat_deg: float = 0.0, lon_deg: float = 0.0) -> MissionItem:
        """NAV_LAND at a point (0, 0 = where the vehicle is)."""
        return cls(MavCmd.NAV_LAND, x=deg_e7(lat_deg), y=deg_e7(lon_deg))


@dataclass(frozen=True)
class FailsafeConfig:
    """The autopilot failsafe parameters a SAR drone sets explicitly at start (ArduCopter names).

    Actions: ``FS_GCS_ENABLE`` 0 off, 1 RTL, 3 SmartRTL→RTL, 4 SmartRTL→Land, 5 Land;
    ``BATT_FS_*_ACT`` 0 none, 1 Land, 2 RTL, 3 SmartRTL→RTL, 4 SmartRTL→Land.
    Voltages in volts (0 disables), capacities in mAh (0 disables), timeout in seconds.
    """

    gcs_action: int = 1
    gcs_timeout_s: float = 5.0
    gcs_sysid: int = 255
    battery_low_action: int = 2
    battery_critical_action: int = 1
    battery_low_volt: float = 10.5
    battery_critical_volt: float = 0.0
    battery_low_mah: float = 0.0
    battery_critical_mah: float = 0.0

    def params(self) -> dict[str, float]:
        """The ArduCopter parameters this configuration sets, in the order they are written."""
        return {
            "SYSID_MYGCS": float(self.gcs_sysid),
            "FS_GCS_TIMEOUT": self.gcs_timeout_s,
            "FS_GCS_ENABLE": float(self.gcs_action),
            "BATT_LOW_VOLT": self.battery_low_volt,
            "BATT_CRT_VOLT": self.battery_critical_volt,
            "BATT_LOW_MAH": self.battery_low_mah,
            "BATT_CRT_MAH": self.battery_critical_mah,
            "BATT_FS_LOW_ACT": float(self.battery_low_action),
            "BATT_FS_CRT_ACT": float(self.battery_critical_action),
        }
