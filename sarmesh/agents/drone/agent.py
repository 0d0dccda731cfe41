"""The MAVLink drone agent: capabilities over a :class:`~sarmesh.agents.drone.link.MavlinkLink`.

``[robot] backend`` picks the link (``serial:///dev/ttyAMA0?baud=57600``, ``udp://127.0.0.1:14550``,
``sim://?gps_lock_s=1`` for an in-process copter simulator); ``[agent]`` holds limits, camera and
safety settings (:class:`DroneAgentConfig`).

Frames: the mission frame is ENU metres from ``[mission]``'s origin; ``z_m`` (goals and telemetry) is
the altitude above the autopilot's home, as ArduCopter flies it. Yaw is CCW from east.

Threads: task handlers fly on their own threads (GUIDED position targets, re-sent each second, checked at
10 Hz). ``drone-supervisor`` writes the autopilot failsafes at every (re)connection and watches the
battery reserve. ``drone-commands`` runs the mode changes that e-stop and the reserve ask for, so those
paths never wait for a COMMAND_ACK on a Zenoh or teleop thread.

Safety: the agent never depends on the NCC: a running task finishes on its own. At the battery reserve
it fails the running task and flies RTL (return, land, disarm) whatever it was doing, unless an
operator e-stop holds it (the autopilot's own critical-battery failsafe still lands it). The
autopilot's failsafes are written explicitly at every connection: GCS (this companion) lost → RTL,
battery low → RTL, critical → land. The runtime's halt (teleop deadman, e-stop, shutdown) is a zero
velocity target followed by BRAKE while the agent flies the drone in GUIDED. An operator e-stop then
applies ``estop_action``: ``brake_hold`` (BRAKE in the air, disarm on the ground) or ``land``. A task
survives an autopilot link outage up to ``link_loss_grace_s`` (the autopilot holds its last target).
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import Field, ValidationError, model_validator

from sarmesh.agents.common.control.boustrophedon import Grid, boustrophedon_cells, boustrophedon_polygon
from sarmesh.agents.common.control.coverage import cells_covered, coverage_fraction
from sarmesh.agents.common.control.pose import Point
from sarmesh.agents.common.runtime import AgentConfig, RobotAgent, RobotState
from sarmesh.agents.drone.codec import CopterMode, FailsafeConfig, LandedState, MavCmd
from sarmesh.errors import (
    CommandRejectedError,
    ConfigError,
    LinkError,
    PlanningError,
    SarmeshError,
    TaskCanceledError,
    TaskFailedError,
)
from sarmesh.geo import GeoOrigin, enu_from_wgs84, wgs84_from_enu
from sarmesh.middleware import backends
from sarmesh.middleware.capabilities import (
    CallbackEStop,
    Camera,
    CapabilityImpl,
    Flight,
    Goto,
    PayloadDrop,
    Survey,
    Velocity,
)
from sarmesh.middleware.config import Section
from sarmesh.middleware.safety import EStopListener
from sarmesh.middleware.session import Session
from sarmesh.middleware.tasks import TaskContext
from sarmesh.schemas import safety as safety_msgs
from sarmesh.schemas.base import NonNegFloat, PosFloat
from sarmesh.schemas.geometry import Cell, Pose, Twist
from sarmesh.schemas.robot import (
    CameraCapability,
    EStopCapability,
    FlightCapability,
    GotoCapability,
    Health,
    Mode,
    PayloadCapability,
    Platform,
    SurveyCapability,
    VelocityCapability,
)
from sarmesh.schemas.tasks import GotoParams, SurveyParams, TaskRequest, VelocityParams

if TYPE_CHECKING:
    from sarmesh.agents.drone.link import MavlinkLink, VehicleState

log = logging.getLogger(__name__)


_TICK_S = 0.1  # task loops check the vehicle at 10 Hz
_RESEND_S = 1.0  # position targets are held by ArduCopter; re-sent in case one was lost
_FEEDBACK_S = 0.5
_TRACK_STEP_M = 0.5
_PREARM_TEXT_MAX_AGE_S = 60.0
_RETURN_MODES = frozenset({CopterMode.RTL, CopterMode.SMART_RTL})
_AIRBORNE = frozenset({LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING})


def _flying(st: VehicleState) -> bool:
    """Armed and off the ground (EXTENDED_SYS_STATE; without it, more than 0.5 m above home)."""
    if not st.armed:
        return False
    if st.landed_state == LandedState.UNDEFINED:
        return st.position is not None and st.position.rel_alt_m > 0.5
    return st.landed_state in _AIRBORNE


class DroneAgentConfig(Section):
    """``[agent]`` for ``type = "drone"``: link, limits (m, m/s, rad/s), camera, safety and failsafes."""

    source_system: Annotated[int, Field(ge=1, le=255)] = 255
    link_timeout_s: PosFloat = 3.0
    command_timeout_s: PosFloat = 1.0
    connect_timeout_s: NonNegFloat = 30.0
    link_loss_grace_s: NonNegFloat = 5.0
    gps_wait_s: NonNegFloat = 30.0  # a task that needs a fix waits this long after start-up before it is refused
    takeoff_altitude_m: PosFloat = 10.0
    survey_altitude_m: PosFloat = 20.0
    min_altitude_m: PosFloat = 2.0
    max_altitude_m: PosFloat = 120.0
    max_speed_mps: PosFloat = 10.0
    max_climb_mps: PosFloat = 2.5
    max_yaw_rate_radps: PosFloat = 1.0
    goal_tolerance_m: PosFloat = 0.5
    max_range_m: PosFloat = 2000.0
    camera_hfov_deg: Annotated[float, Field(gt=0.0, lt=180.0)] = 69.0
    camera_width_px: Annotated[int, Field(ge=1, le=20_000)] = 1920
    camera_height_px: Annotated[int, Field(ge=1, le=20_000)] = 1080
    sweep_overlap_frac: Annotated[float, Field(ge=0.0, lt=0.9)] = 0.2
    estop_action: Literal["brake_hold", "land"] = "brake_hold"
    return_reserve_frac: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.25
    gcs_failsafe_action: Annotated[int, Field(ge=0, le=5)] = 1
    gcs_failsafe_timeout_s: PosFloat = 5.0
    battery_low_action: Annotated[int, Field(ge=0, le=4)] = 2
    battery_critical_action: Annotated[int, Field(ge=0, le=4)] = 1
    battery_low_volt: NonNegFloat = 10.5
    battery_critical_volt: NonNegFloat = 9.9
    battery_low_mah: NonNegFloat = 0.0
    battery_critical_mah: NonNegFloat = 0.0
    # payload.drop is advertised only when payload_count > 0. "gripper": MAV_CMD_DO_GRIPPER (ArduPilot's
    # GRIP_ENABLE = 1); "servo": MAV_CMD_DO_SET_SERVO payload_release_pwm on SERVO<payload_servo>.
    payload_count: Annotated[int, Field(ge=0, le=64)] = 0
    payload_release: Literal["gripper", "servo"] = "gripper"
    payload_servo: Annotated[int, Field(ge=1, le=16)] = 9
    payload_release_pwm: Annotated[int, Field(ge=800, le=2200)] = 1900
    payload_max_altitude_m: PosFloat = 15.0  # no release from higher up (drift, impact)
    payload_max_speed_mps: PosFloat = 1.0  # hover first: a release at speed throws the payload

    @model_validator(mode="after")
    def _consistent(self) -> DroneAgentConfig:
        if not self.min_altitude_m < self.max_altitude_m:
            raise ValueError(f"min_altitude_m {self.min_altitude_m} must be below max_altitude_m {self.max_altitude_m}")
        for name in ("takeoff_altitude_m", "survey_altitude_m"):
            value = getattr(self, name)
            if not self.min_altitude_m <= value <= self.max_altitude_m:
                raise ValueError(f"{name} {value} outside [{self.min_altitude_m}, {self.max_altitude_m}]")
        if self.battery_critical_volt and self.battery_critical_volt >= self.battery_low_volt:
            raise ValueError(
                f"battery_critical_volt {self.battery_critical_volt} must be below battery_low_volt "
                f"{self.battery_low_volt}"
            )
        return self

    @classmethod
    def parse(cls, raw: Mapping[str, Any]) -> DroneAgentConfig:
        """Validate an ``[agent]`` table; raise :class:`ConfigError` naming every bad key."""
        try:
            return cls.model_validate(dict(raw))
        except ValidationError as exc:
            raise ConfigError(f"drone [agent] section: {exc}") from exc

    def failsafes(self) -> FailsafeConfig:
        """The autopilot failsafe parameters this config asks for."""
        return FailsafeConfig(
            gcs_action=self.gcs_failsafe_action,
            gcs_timeout_s=self.gcs_failsafe_timeout_s,
            gcs_sysid=self.source_system,
            battery_low_action=self.battery_low_action,
            battery_critical_action=self.battery_critical_action,
            battery_low_volt=self.battery_low_volt,
            battery_critical_volt=self.battery_critical_volt,
            battery_low_mah=self.battery_low_mah,
            battery_critical_mah=self.battery_critical_mah,
        )

    def footprint_m(self, altitude_m: float) -> float:
        """Ground width (m) the nadir camera sees across track from ``altitude_m`` above flat ground."""
        return 2.0 * altitude_m * math.tan(math.radians(self.camera_hfov_deg) / 2.0)

    def lane_spacing_m(self, altitude_m: float) -> float:
        """Distance between survey lanes: the footprint less the configured overlap."""
        return self.footprint_m(altitude_m) * (1.0 - self.sweep_overlap_frac)


def _wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


class _Frame:
    """Mission ENU ↔ the autopilot's WGS84 position and altitude above home."""

    def __init__(self, origin: GeoOrigin) -> None:
        self.origin = origin

    def enu(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        e, n, _ = enu_from_wgs84(self.origin, lat_deg, lon_deg, self.origin.alt_m)
        return e, n

    def wgs84(self, east_m: float, north_m: float) -> tuple[float, float]:
        lat, lon, _ = wgs84_from_enu(self.origin, east_m, north_m, 0.0)
        return lat, lon


# ------------------------------------------------------------------------------------ capabilities
class _DroneFlight(Flight):
    def __init__(self, spec: FlightCapability, agent: DroneAgent) -> None:
        super().__init__(spec)
        self._agent = agent

    def validate(self, req: TaskRequest) -> str | None:
        return super().validate(req) or self._agent.refusal(req.params.kind)

    def _takeoff(self, ctx: TaskContext, altitude_m: float) -> None:
        self._agent.take_off(ctx, altitude_m)
        ctx.feedback(1.0, f"at {self._agent.rel_alt():.1f} m above home")

    def _land(self, ctx: TaskContext) -> None:
        self._agent.land(ctx)

    def _return_home(self, ctx: TaskContext) -> None:
        self._agent.return_home(ctx)


class _DroneGoto(Goto):
    def __init__(self, spec: GotoCapability, agent: DroneAgent) -> None:
        super().__init__(spec, agent.mission_pose)
        self._agent = agent

    def validate(self, req: TaskRequest) -> str | None:
        reason = super().validate(req) or self._agent.refusal(req.params.kind)
        p = req.params
        if reason is None and isinstance(p, GotoParams) and p.z_m is not None:
            c = self._agent.cfg
            if not c.min_altitude_m <= p.z_m <= c.max_altitude_m:
                reason = f"altitude {p.z_m:g} m outside [{c.min_altitude_m:g}, {c.max_altitude_m:g}] m"
        return reason

    def _goto(self, ctx: TaskContext, params: GotoParams) -> None:
        a = self._agent
        alt = params.z_m if params.z_m is not None else max(a.rel_alt(), a.cfg.takeoff_altitude_m)
        a.ensure_airborne(ctx, alt)
        a.guided(ctx, params.speed_mps)
        miss = a.fly_to(ctx, (params.x_m, params.y_m), alt, params.tolerance_m, settle=True)
        ctx.feedback(1.0, f"arrived within {miss:.2f} m")


class _DroneVelocity(Velocity):
    def __init__(self, spec: VelocityCapability, agent: DroneAgent) -> None:
        super().__init__(spec)
        self._agent = agent

    def validate(self, req: TaskRequest) -> str | None:
        return super().validate(req) or self._agent.refusal(req.params.kind)

    def _command(self, linear_mps: float, angular_radps: float, climb_mps: float) -> None:
        self._agent.velocity(linear_mps, angular_radps, climb_mps)

    def run(self, ctx: TaskContext) -> None:
        """Hold the velocity, re-sent at 5 Hz (ArduCopter drops a velocity target after 3 s), then stop."""
        p = ctx.params
        assert isinstance(p, VelocityParams)
        end = time.monotonic() + p.duration_s
        try:
            while time.monotonic() < end:
                self._agent.check_abort(ctx)
                self.command(p.linear_mps, p.angular_radps, p.climb_mps)
                if not ctx.sleep(min(0.2, max(0.0, end - time.monotonic()))):
                    break
        finally:
            self._command(0.0, 0.0, 0.0)
        ctx.check()


class _DroneSurvey(Survey):
    def __init__(self, spec: SurveyCapability, agent: DroneAgent) -> None:
        super().__init__(spec)
        self._agent = agent

    def validate(self, req: TaskRequest) -> str | None:
        reason = super().validate(req) or self._agent.refusal(req.params.kind)
        p = req.params
        if reason is None and isinstance(p, SurveyParams):
            if p.polygon is not None:
                corners = list(p.polygon.vertices_m)
            else:
                assert p.grid is not None
                corners = [p.grid.cell_center(r, c) for r, c in p.cells]
            here = self._agent.xy()
            far = max(math.dist(here, q) for q in corners)
            limit = self._agent.cfg.max_range_m
            if far > limit:
                reason = f"survey area reaches {far:.0f} m away, beyond max_range_m {limit:g}"
        return reason

    def _survey(self, ctx: TaskContext, params: SurveyParams) -> None:
        self._agent.survey(ctx, params)


class _DroneCamera(Camera):
    def __init__(self, spec: CameraCapability, agent: DroneAgent) -> None:
        super().__init__(spec)
        self._agent = agent

    def _capture(self, ctx: TaskContext, index: int) -> None:
        self._agent.capture(ctx)


class _DronePayload(PayloadDrop):
    def __init__(self, spec: PayloadCapability, agent: DroneAgent) -> None:
        super().__init__(spec)
        self._agent = agent

    def validate(self, req: TaskRequest) -> str | None:
        return super().validate(req) or self._agent.refusal(req.params.kind)

    def _release(self, ctx: TaskContext, index: int) -> str:
        return self._agent.release_payload(ctx, self.mark_sent)


# ------------------------------------------------------------------------------------ the agent
class DroneAgent(RobotAgent):
    """An ArduCopter-class multicopter: flight, goto, velocity, survey, mono camera and e-stop."""

    platform = Platform.AIR
    model = "arducopter"

    def __init__(
        self,
        robot_id: str,
        url: str,
        cfg: DroneAgentConfig | None = None,
        *,
        origin: GeoOrigin | None = None,
        telemetry_hz: float = 10.0,
    ) -> None:
        super().__init__(robot_id)
        self.cfg = cfg or DroneAgentConfig()
        self.url = backends.parse_url(url)
        self.frame = _Frame(origin or GeoOrigin(0.0, 0.0, 0.0))
        self.telemetry_hz = telemetry_hz
        self._lock = threading.Lock()
        self._link: MavlinkLink | None = None
        self._closed = False
        self._stop = threading.Event()
        self._commands: queue.SimpleQueue[tuple[str, Callable[[], object]] | None] = queue.SimpleQueue()
        self._threads: list[threading.Thread] = []
        self._remove_listener: Callable[[], None] | None = None
        self._wake = threading.Event()
        self._setup_needed = False
        self._ready = threading.Event()
        self._failsafes_ok = False
        self._reboots_seen = 0
        self._estopped = False
        self._started_at = time.monotonic()
        self._reserve_reason = ""
        self._guided_requested = 0.0
        self._link_lost_at: float | None = None
        self._estop_listener: EStopListener | None = None
        c = self.cfg
        survey_width = c.lane_spacing_m(c.survey_altitude_m)
        self._caps: list[CapabilityImpl] = [
            _DroneGoto(
                GotoCapability(
                    max_speed_mps=c.max_speed_mps, min_tolerance_m=c.goal_tolerance_m, max_range_m=c.max_range_m
                ),
                self,
            ),
            _DroneVelocity(
                VelocityCapability(
                    max_linear_mps=c.max_speed_mps,
                    max_angular_radps=c.max_yaw_rate_radps,
                    max_climb_mps=c.max_climb_mps,
                ),
                self,
            ),
            _DroneFlight(FlightCapability(max_altitude_m=c.max_altitude_m, max_climb_mps=c.max_climb_mps), self),
            _DroneSurvey(
                SurveyCapability(
                    speed_mps=c.max_speed_mps,
                    sweep_width_m=survey_width,
                    platform=Platform.AIR,
                    min_altitude_m=c.min_altitude_m,
                    max_altitude_m=c.max_altitude_m,
                ),
                self,
            ),
            _DroneCamera(
                CameraCapability(
                    name="camera.mono",
                    width_px=c.camera_width_px,
                    height_px=c.camera_height_px,
                    hfov_deg=c.camera_hfov_deg,
                ),
                self,
            ),
            CallbackEStop(EStopCapability(action=c.estop_action), self.brake_hold, self.release_estop),
        ]
        if c.payload_count:
            self._caps.append(_DronePayload(PayloadCapability(count=c.payload_count), self))

    @classmethod
    def from_config(cls, cfg: AgentConfig) -> DroneAgent:
        """Build from an agent config; a bad ``[agent]`` key or value or backend scheme raises ConfigError."""
        scheme = backends.parse_url(cfg.robot.backend).scheme
        if scheme not in backends.schemes("drone"):
            raise ConfigError(
                f"drone backend {cfg.robot.backend!r}: scheme must be one of {sorted(backends.schemes('drone'))}"
            )
        return cls(
            cfg.robot.id,
            cfg.robot.backend,
            DroneAgentConfig.parse(cfg.agent),
            origin=cfg.origin,
            telemetry_hz=cfg.robot.telemetry_hz,
        )

    # --- lifetime ---------------------------------------------------------------------------------
    def start(self) -> None:
        """Open the link, wait (up to ``connect_timeout_s``) for the autopilot and write its failsafes."""
        from sarmesh.agents.drone.link import DEFAULT_STREAMS_HZ, ConnectionChanged

        c = self.cfg
        self._started_at = time.monotonic()
        hz = max(self.telemetry_hz, 1.0)
        streams = {**DEFAULT_STREAMS_HZ, 33: hz, 32: hz, 30: hz}
        link_cls, url = backends.load("drone", self.url.raw)
        link: MavlinkLink = link_cls(
            url.raw,
            source_system=c.source_system,
            link_timeout_s=c.link_timeout_s,
            command_timeout_s=c.command_timeout_s,
            streams_hz=streams,
        )
        self._link = link

        def on_event(event: object) -> None:
            # rx thread: only flag the supervisor.
            if isinstance(event, ConnectionChanged):
                with self._lock:
                    if event.link_ok:
                        self._setup_needed = True
                        self._link_lost_at = None
                    else:
                        self._failsafes_ok = False
                        self._link_lost_at = time.monotonic()
                        self._ready.clear()
                if not event.link_ok:
                    log.warning("drone %s: autopilot link lost (%s)", self.robot_id, event.reason)
                self._wake.set()

        with self._lock:
            self._setup_needed = True  # the first connection may already be up
        self._remove_listener = link.add_listener(on_event)
        self._threads = [
            threading.Thread(target=self._supervise, name=f"drone-supervisor-{self.robot_id}", daemon=True),
            threading.Thread(target=self._run_commands, name=f"drone-commands-{self.robot_id}", daemon=True),
        ]
        for t in self._threads:
            t.start()
        if c.connect_timeout_s > 0:
            try:
                link.wait_for(lambda s: s.link_ok, c.connect_timeout_s, "the autopilot's first heartbeat")
            except LinkError as exc:
                log.warning("drone %s: %s; continuing, the link keeps retrying", self.robot_id, exc)
            else:
                if not self._ready.wait(c.connect_timeout_s):
                    log.warning("drone %s: failsafes not written yet; tasks are refused until they are", self.robot_id)

    def close(self) -> None:
        """Stop the threads and close the link. The autopilot's GCS failsafe takes over if still flying."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        self._wake.set()
        self._commands.put(None)
        if self._remove_listener is not None:
            self._remove_listener()
        if self._estop_listener is not None:
            with contextlib.suppress(Exception):  # the session may already be closed, taking it along
                self._estop_listener.close()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=3.0)
        if self._link is not None:
            self._link.close()

    def link(self) -> MavlinkLink:
        """The autopilot link; :class:`LinkError` before :meth:`start`."""
        if self._link is None:
            raise LinkError(f"drone agent {self.robot_id} is not started")
        return self._link

    @property
    def failsafes_ok(self) -> bool:
        """True once the failsafe parameters were written to the connected autopilot."""
        with self._lock:
            return self._failsafes_ok

    # --- background threads -----------------------------------------------------------------------
    def _supervise(self) -> None:
        # 5 Hz, or at once on a link event: (re)write the failsafes, then watch the battery reserve.
        backoff = 0.2
        while not self._stop.is_set():
            self._wake.wait(0.2)
            self._wake.clear()
            link = self._link
            if self._stop.is_set() or link is None:
                continue
            st = link.state
            reboots = link.stats.vehicle_reboots
            with self._lock:
                if reboots != self._reboots_seen:
                    # A restarted autopilot has its stored (or default) failsafes back: write ours again.
                    self._reboots_seen = reboots
                    self._setup_needed = True
                    self._failsafes_ok = False
                due = self._setup_needed and st.link_ok
            if due:
                try:
                    written = link.set_failsafes(self.cfg.failsafes())
                except SarmeshError as exc:
                    log.warning(
                        "drone %s: writing failsafes failed (%s); retrying in %.1f s", self.robot_id, exc, backoff
                    )
                    self._stop.wait(backoff)
                    backoff = min(5.0, backoff * 2.0)
                    continue
                backoff = 0.2
                with self._lock:
                    self._setup_needed = False
                    self._failsafes_ok = True
                self._ready.set()
                log.warning(
                    "drone %s: failsafes written to system %s: %s",
                    self.robot_id,
                    st.system_id,
                    ", ".join(f"{k}={v:g}" for k, v in written.items()),
                )
            self._watch_reserve(link.state)

    def _watch_reserve(self, st: VehicleState) -> None:
        frac = st.battery.remaining_frac if st.battery is not None else None
        with self._lock:
            tripped, estopped = bool(self._reserve_reason), self._estopped
        if tripped and not st.armed:
            with self._lock:
                self._reserve_reason = ""
            return
        if tripped or estopped or frac is None or not st.link_ok or not st.armed:
            return
        if frac > self.cfg.return_reserve_frac or not _flying(st):
            return
        reason = f"battery {frac:.0%} at the {self.cfg.return_reserve_frac:.0%} reserve: returning home to land"
        with self._lock:
            self._reserve_reason = reason
        log.warning("drone %s: %s", self.robot_id, reason)
        self.submit_command("return home (battery reserve)", self._rtl_or_land)

    def _rtl_or_land(self) -> None:
        link = self.link()
        try:
            link.rtl()
        except SarmeshError as exc:
            log.warning("drone %s: RTL refused (%s); landing here", self.robot_id, exc)
            link.land()

    def submit_command(self, what: str, fn: Callable[[], object]) -> None:
        """Run ``fn`` (a blocking autopilot command) on the command thread; never blocks the caller."""
        self._commands.put((what, fn))

    def _run_commands(self) -> None:
        while True:
            item = self._commands.get()
            if item is None:
                return
            what, fn = item
            try:
                fn()
            except SarmeshError as exc:
                log.warning("drone %s: %s failed: %s", self.robot_id, what, exc)
            except Exception:
                log.exception("drone %s: %s raised", self.robot_id, what)

    # --- state ------------------------------------------------------------------------------------
    def _vehicle(self) -> VehicleState | None:
        return self._link.state if self._link is not None else None

    def rel_alt(self) -> float:
        """Altitude above home (m); 0 before the first position."""
        st = self._vehicle()
        return st.position.rel_alt_m if st is not None and st.position is not None else 0.0

    def xy(self) -> Point:
        """Horizontal position in the mission frame (m)."""
        st = self._vehicle()
        if st is None or st.position is None:
            return (0.0, 0.0)
        return self.frame.enu(st.position.lat_deg, st.position.lon_deg)

    def mission_pose(self) -> Pose:
        """Mission-frame pose; ``z_m`` is altitude above home, yaw CCW from east."""
        st = self._vehicle()
        if st is None or st.position is None:
            return Pose(x_m=0.0, y_m=0.0, z_m=0.0, yaw_rad=0.0)
        x, y = self.frame.enu(st.position.lat_deg, st.position.lon_deg)
        att = st.attitude
        yaw = _wrap(math.pi / 2 - att.yaw_rad) if att is not None else 0.0
        roll = att.roll_rad if att is not None else 0.0
        pitch = att.pitch_rad if att is not None else 0.0
        return Pose(x_m=x, y_m=y, z_m=st.position.rel_alt_m, roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw)

    def _prearm_text(self) -> str:
        if self._link is None:
            return ""
        now = time.monotonic()
        texts = [
            t.text
            for t in self._link.status_texts()
            if t.text.startswith("PreArm") and now - t.stamp_s < _PREARM_TEXT_MAX_AGE_S
        ]
        return texts[-1] if texts else ""

    def state(self) -> RobotState:
        st = self._vehicle()
        if st is None:
            return RobotState(
                Pose(x_m=0.0, y_m=0.0, z_m=0.0, yaw_rad=0.0),
                Twist(vx_mps=0.0, vy_mps=0.0, yaw_rate_radps=0.0),
                0.0,
                Health.FAULT,
                ("autopilot link not started",),
                False,
                Mode.FAULT,
            )
        pose = self.mission_pose()
        pos, att = st.position, st.attitude
        twist = Twist(
            vx_mps=pos.ve_mps if pos else 0.0,
            vy_mps=pos.vn_mps if pos else 0.0,
            vz_mps=-pos.vd_mps if pos else 0.0,
            yaw_rate_radps=-att.yaw_rate_radps if att else 0.0,
        )
        faults: list[str] = []
        if not st.link_ok:
            faults.append("autopilot link lost")
        else:
            if not self.failsafes_ok:
                faults.append("autopilot failsafes not written")
            if not st.gps_ok:
                faults.append("no 3D GPS fix")
            if not st.ekf_ok:
                faults.append("EKF position not ok")
            if st.prearm_ok is False and not st.armed:
                faults.append((self._prearm_text() or "pre-arm checks failing")[:64])
            if st.system_status == 5:  # MAV_STATE_CRITICAL: an autopilot failsafe is active
                faults.append("autopilot failsafe active")
        with self._lock:
            reserve, estopped = self._reserve_reason, self._estopped
        battery = st.battery.remaining_frac if st.battery is not None else None
        if reserve:
            faults.append("battery at return reserve")
        mode: Mode | None = None
        if not st.link_ok:
            mode = Mode.FAULT
        elif st.armed and not estopped and (st.mode in _RETURN_MODES or (reserve and st.mode == CopterMode.LAND)):
            mode = Mode.RETURNING
        health = Health.FAULT if not st.link_ok else (Health.DEGRADED if faults else Health.OK)
        note = f"{st.mode_name} {'armed' if st.armed else 'disarmed'}"
        return RobotState(
            pose=pose,
            twist=twist,
            battery_frac=battery if battery is not None else 0.0,
            health=health,
            faults=tuple(faults),
            link_ok=st.link_ok,
            mode=mode,
            note=note,
        )

    # --- admission and abort ----------------------------------------------------------------------
    def refusal(self, kind: str) -> str | None:
        """Why a task of ``kind`` cannot start now, or None."""
        st = self._vehicle()
        if st is None:
            return "drone agent is not started"
        if not st.link_ok:
            return "autopilot link down"
        moves = kind in ("flight.takeoff", "locomotion.goto", "survey.area", "locomotion.velocity")
        if moves and not self.failsafes_ok:
            return "autopilot failsafes not written yet"
        with self._lock:
            reserve = self._reserve_reason
        if moves and reserve:
            return reserve
        frac = st.battery.remaining_frac if st.battery is not None else None
        if moves and frac is not None and frac <= self.cfg.return_reserve_frac:
            return f"battery {frac:.0%} is at or below the {self.cfg.return_reserve_frac:.0%} return reserve"
        if moves and not st.gps_ok:
            # Right after boot the autopilot is still acquiring a fix: accept, the task waits for it.
            if time.monotonic() - self._started_at > self.cfg.gps_wait_s:
                return "no 3D GPS fix (GUIDED flight needs a position)"
        elif moves and not st.armed and st.prearm_ok is False:
            text = self._prearm_text()
            if text:
                return f"autopilot refuses to arm: {text}"
        return None

    def check_abort(self, ctx: TaskContext, *, returning: bool = False) -> None:
        """Raise if the task must stop: canceled, e-stopped, autopilot link lost for longer than
        ``link_loss_grace_s``, or (unless ``returning``) at the battery reserve."""
        ctx.check()
        with self._lock:
            estopped, reserve = self._estopped, self._reserve_reason
        if estopped:
            raise TaskCanceledError(ctx.task_id, "e-stop engaged")
        if reserve and not returning:
            raise TaskFailedError(ctx.task_id, reserve)
        st = self._vehicle()
        if st is None:
            raise TaskFailedError(ctx.task_id, "drone agent is closed")
        if not st.link_ok:
            # The autopilot keeps its last target meanwhile; a short outage must not end the task.
            with self._lock:
                lost_at = self._link_lost_at
            if lost_at is None or time.monotonic() - lost_at > self.cfg.link_loss_grace_s:
                raise TaskFailedError(ctx.task_id, f"autopilot link lost for over {self.cfg.link_loss_grace_s:g} s")

    def _wait(
        self,
        ctx: TaskContext,
        done: Callable[[VehicleState], bool],
        timeout_s: float,
        what: str,
        *,
        returning: bool = False,
        each: Callable[[VehicleState], None] | None = None,
    ) -> VehicleState:
        deadline = time.monotonic() + timeout_s
        link = self.link()
        while True:
            self.check_abort(ctx, returning=returning)
            st = link.state
            if done(st):
                return st
            if each is not None:
                each(st)
            if time.monotonic() > deadline:
                raise TaskFailedError(
                    ctx.task_id, f"timed out after {timeout_s:.0f} s waiting for {what} ({st.mode_name})"
                )
            ctx.sleep(_TICK_S)

    # --- flight primitives (task threads) ---------------------------------------------------------
    def _command(self, ctx: TaskContext, what: str, fn: Callable[[], object]) -> None:
        try:
            fn()
        except CommandRejectedError as exc:
            raise TaskFailedError(ctx.task_id, f"{what} refused by the autopilot: {exc}") from exc
        except LinkError as exc:
            raise TaskFailedError(ctx.task_id, f"{what}: {exc}") from exc

    def guided(self, ctx: TaskContext, speed_mps: float | None = None) -> None:
        """Mode GUIDED (if not already), and a horizontal speed when given (m/s)."""
        link = self.link()
        if link.state.mode != CopterMode.GUIDED:
            self._command(ctx, "mode GUIDED", link.guided)
        if speed_mps is not None:
            self._command(ctx, "speed change", lambda: link.command_long(MavCmd.DO_CHANGE_SPEED, (1, speed_mps, -1, 0)))

    def take_off(self, ctx: TaskContext, altitude_m: float) -> None:
        """Arm in GUIDED and climb to ``altitude_m`` above home; already flying: climb or descend there."""
        link = self.link()
        self.check_abort(ctx)
        st = link.state
        if _flying(st):
            self.guided(ctx)
            self.fly_to(ctx, self.xy(), altitude_m, max(0.3, self.cfg.goal_tolerance_m), settle=False)
            return
        if not st.gps_ok:
            ctx.feedback(0.0, "waiting for a 3D GPS fix")
            self._wait(ctx, lambda s: s.gps_ok, self.cfg.gps_wait_s, "a 3D GPS fix")
            st = link.state
            if not st.armed and st.prearm_ok is False and (text := self._prearm_text()):
                raise TaskFailedError(ctx.task_id, f"autopilot refuses to arm: {text}")
        self.guided(ctx)
        self.check_abort(ctx)
        try:
            link.arm()
        except CommandRejectedError as exc:
            raise TaskFailedError(ctx.task_id, f"takeoff refused: {exc}") from exc
        except LinkError as exc:
            raise TaskFailedError(ctx.task_id, f"takeoff: arming failed: {exc}") from exc
        self._command(ctx, "takeoff", lambda: link.takeoff(altitude_m))
        tol = min(0.3, 0.05 * altitude_m)
        climb_s = 30.0 + 3.0 * altitude_m / self.cfg.max_climb_mps
        last = [0.0]

        def progress(s: VehicleState) -> None:
            now = time.monotonic()
            if now - last[0] >= _FEEDBACK_S and s.position is not None:
                last[0] = now
                ctx.feedback(min(1.0, s.position.rel_alt_m / altitude_m), f"climbing, {s.position.rel_alt_m:.1f} m")

        def reached(s: VehicleState) -> bool:
            if not s.armed:
                raise TaskFailedError(ctx.task_id, "the autopilot disarmed during takeoff")
            return s.position is not None and s.position.rel_alt_m >= altitude_m - tol

        try:
            self._wait(ctx, reached, climb_s, f"{altitude_m:g} m", each=progress)
        except TaskCanceledError:
            # Only stop here: a preempting task may take over at once, and a BRAKE queued now would
            # land after its GUIDED and throw it out of the mode.
            self._zero_velocity()
            raise

    def ensure_airborne(self, ctx: TaskContext, altitude_m: float) -> None:
        """Take off to ``altitude_m`` first when on the ground (a goto or survey turned into steps)."""
        st = self.link().state
        if not _flying(st):
            ctx.feedback(0.0, f"taking off to {altitude_m:g} m")
            self.take_off(ctx, altitude_m)

    def _send_goto(self, ctx: TaskContext, xy: Point, altitude_m: float) -> None:
        lat, lon = self.frame.wgs84(*xy)
        link = self.link()
        try:
            link.goto(lat, lon, altitude_m)
        except CommandRejectedError as exc:
            st = link.state
            raise TaskFailedError(
                ctx.task_id, f"the autopilot left GUIDED ({st.mode_name}, {'armed' if st.armed else 'disarmed'})"
            ) from exc
        except LinkError as exc:
            raise TaskFailedError(ctx.task_id, f"goto: {exc}") from exc

    def fly_to(
        self,
        ctx: TaskContext,
        xy: Point,
        altitude_m: float,
        tolerance_m: float,
        *,
        settle: bool,
        on_tick: Callable[[VehicleState], None] | None = None,
    ) -> float:
        """Fly to a mission-frame point at ``altitude_m`` above home; returns the 3D miss (m).

        ``settle`` also waits until the drone has nearly stopped (a goal, not a pass-through waypoint).
        """
        self._send_goto(ctx, xy, altitude_m)
        sent = time.monotonic()
        limit = 60.0 + 3.0 * math.dist(self.xy(), xy) / self.cfg.max_speed_mps
        miss = math.inf

        def arrived(s: VehicleState) -> bool:
            nonlocal miss, sent
            if s.mode != CopterMode.GUIDED or not s.armed:
                raise TaskFailedError(
                    ctx.task_id, f"the autopilot left GUIDED ({s.mode_name}, {'armed' if s.armed else 'disarmed'})"
                )
            if s.position is None:
                return False
            x, y = self.frame.enu(s.position.lat_deg, s.position.lon_deg)
            miss = math.sqrt((x - xy[0]) ** 2 + (y - xy[1]) ** 2 + (s.position.rel_alt_m - altitude_m) ** 2)
            if miss <= tolerance_m:
                speed = math.sqrt(s.position.vn_mps**2 + s.position.ve_mps**2 + s.position.vd_mps**2)
                if not settle or speed <= max(0.2, 0.5 * tolerance_m):
                    return True
            if time.monotonic() - sent >= _RESEND_S:
                self._send_goto(ctx, xy, altitude_m)
                sent = time.monotonic()
            return False

        try:
            self._wait(ctx, arrived, limit, f"({xy[0]:.1f}, {xy[1]:.1f}, {altitude_m:.1f})", each=on_tick)
        except TaskCanceledError:
            # Only stop here: a preempting task may take over at once, and a BRAKE queued now would
            # land after its GUIDED and throw it out of the mode.
            self._zero_velocity()
            raise
        return miss

    def land(self, ctx: TaskContext) -> None:
        """Mode LAND; done when on the ground and disarmed."""
        link = self.link()
        self.check_abort(ctx, returning=True)
        if not link.state.armed:
            ctx.feedback(1.0, "already on the ground, disarmed")
            return
        self._command(ctx, "mode LAND", link.land)
        limit = 60.0 + 3.0 * self.rel_alt()
        self._wait(ctx, lambda s: not s.armed, limit, "touchdown and disarm", returning=True)
        ctx.feedback(1.0, "landed and disarmed")

    def return_home(self, ctx: TaskContext) -> None:
        """Mode RTL (climb to RTL_ALT, fly home, land, disarm); done when disarmed."""
        link = self.link()
        self.check_abort(ctx, returning=True)
        if not link.state.armed:
            ctx.feedback(1.0, "on the ground, disarmed")
            return
        self._command(ctx, "mode RTL", link.rtl)
        limit = 120.0 + 3.0 * math.hypot(*self.xy()) / self.cfg.max_speed_mps
        self._wait(ctx, lambda s: not s.armed, limit, "return, landing and disarm", returning=True)
        ctx.feedback(1.0, "home, landed and disarmed")

    def velocity(self, linear_mps: float, angular_radps: float, climb_mps: float) -> None:
        """A velocity target: ``linear_mps`` along the heading, ``angular_radps`` CCW, ``climb_mps`` up.

        Non-blocking; outside GUIDED (after a BRAKE) it asks the command thread for GUIDED and drops
        this command. Zero is always sent (it is the halt).
        """
        link = self._link
        if link is None:
            return
        with self._lock:
            blocked = self._estopped or bool(self._reserve_reason)
        moving = linear_mps != 0.0 or angular_radps != 0.0 or climb_mps != 0.0
        if blocked and moving:
            return
        st = link.state
        if st.mode != CopterMode.GUIDED or not st.armed:
            if moving and _flying(st):
                now = time.monotonic()
                if now - self._guided_requested > 1.0:
                    self._guided_requested = now
                    self.submit_command("mode GUIDED for teleop", link.guided)
            return
        heading = st.attitude.yaw_rad if st.attitude is not None else 0.0
        try:
            link.set_velocity_ned(
                linear_mps * math.cos(heading),
                linear_mps * math.sin(heading),
                -climb_mps,
                yaw_rate_radps=-angular_radps,
            )
        except SarmeshError as exc:
            log.debug("drone %s: velocity target not sent: %s", self.robot_id, exc)

    # --- survey -----------------------------------------------------------------------------------
    def survey(self, ctx: TaskContext, params: SurveyParams) -> None:
        """Lawnmower over the polygon or cells at the survey altitude, lanes one camera footprint
        (less overlap) apart; feedback carries the cells the flown track has covered."""
        c = self.cfg
        alt = params.altitude_m if params.altitude_m is not None else c.survey_altitude_m
        footprint = c.footprint_m(alt)
        spacing = min(params.sweep_width_m, c.lane_spacing_m(alt))
        start = self.xy()
        grid: Grid | None = None
        cells: list[Cell] = []
        polygon: list[Point] = []
        try:
            if params.grid is not None:
                g = params.grid
                grid = Grid(g.origin_x_m, g.origin_y_m, g.cell_size_m, g.width, g.height)
                cells = list(params.cells)
                path = boustrophedon_cells(grid, cells, spacing, start=start)
            else:
                assert params.polygon is not None
                polygon = list(params.polygon.vertices_m)
                path = boustrophedon_polygon(polygon, spacing, start=start)
        except PlanningError as exc:
            raise TaskFailedError(ctx.task_id, f"no coverage path: {exc}") from exc
        self.ensure_airborne(ctx, alt)
        self.guided(ctx, params.speed_mps)
        # Only what the camera saw from the survey altitude counts (not a climb or a transit).
        track: list[Point] = []
        band = max(1.0, 0.1 * alt)
        reported: set[Cell] = set()
        pending = set(cells)
        last_feedback = [time.monotonic()]
        consumed = [0]  # track points already turned into covered cells
        accept = max(0.5, min(2.0, 0.05 * spacing))
        # Lanes are straight: a coarser track keeps the coverage bookkeeping cheap on long surveys.
        track_step = max(_TRACK_STEP_M, 0.1 * footprint)

        def report(i: int, final: bool = False) -> None:
            new: tuple[Cell, ...] = ()
            if grid is not None and pending:
                seg = track[max(0, consumed[0] - 1) :]
                consumed[0] = len(track)
                hit = cells_covered(grid, sorted(pending), seg, footprint)
                pending.difference_update(hit)
                reported.update(hit)
                new = tuple(hit)
            progress = 1.0 if final else i / len(path)
            msg = f"waypoint {i}/{len(path)}"
            if grid is not None:
                msg += f", {len(reported)}/{len(cells)} cells"
            elif final:
                msg += f", {coverage_fraction(track, footprint, polygon):.1%} of the polygon under the camera"
            ctx.feedback(progress, msg, new)

        for i, wp in enumerate(path):

            def tick(s: VehicleState, i: int = i) -> None:
                if s.position is not None and abs(s.position.rel_alt_m - alt) <= band:
                    here = self.frame.enu(s.position.lat_deg, s.position.lon_deg)
                    if not track or math.dist(here, track[-1]) >= track_step:
                        track.append(here)
                now = time.monotonic()
                if now - last_feedback[0] >= _FEEDBACK_S:
                    last_feedback[0] = now
                    report(i)

            self.fly_to(ctx, wp, alt, accept, settle=False, on_tick=tick)
            track.append(self.xy())  # the waypoint itself, reached at the survey altitude
        report(len(path), final=True)

    # --- camera -----------------------------------------------------------------------------------
    def capture(self, ctx: TaskContext) -> None:
        """One image via MAV_CMD_IMAGE_START_CAPTURE; waits for its CAMERA_IMAGE_CAPTURED."""
        from sarmesh.agents.drone.link import ImageCaptured

        link = self.link()
        with link.events(ImageCaptured) as images:
            self._command(ctx, "image capture", lambda: link.start_capture(interval_s=0.0, count=1))
            try:
                image = images.get(5.0)
            except LinkError as exc:
                raise TaskFailedError(ctx.task_id, f"camera: {exc}") from exc
        if not image.success:
            raise TaskFailedError(ctx.task_id, f"camera reported a failed capture (image {image.index})")
        x, y = self.frame.enu(image.lat_deg, image.lon_deg)
        ctx.feedback(0.0, f"image {image.index} at ({x:.1f}, {y:.1f}, {image.rel_alt_m:.1f}) {image.file_url}".strip())

    # --- payload ----------------------------------------------------------------------------------
    def release_payload(self, ctx: TaskContext, mark_sent: Callable[[], None]) -> str:
        """Release one payload here: on the ground, or hovering low and slow enough (config limits).
        Returns where, in the mission frame; the autopilot's STATUSTEXT about it is appended."""
        self.check_abort(ctx)
        c, link = self.cfg, self.link()
        st = link.state
        pos = st.position
        if pos is None:
            raise TaskFailedError(ctx.task_id, "no position from the autopilot: a drop must be located")
        if _flying(st):
            if pos.rel_alt_m > c.payload_max_altitude_m:
                raise TaskFailedError(
                    ctx.task_id,
                    f"{pos.rel_alt_m:.1f} m above home is higher than payload_max_altitude_m "
                    f"{c.payload_max_altitude_m:g}: descend first",
                )
            speed = math.hypot(pos.vn_mps, pos.ve_mps)
            if speed > c.payload_max_speed_mps:
                raise TaskFailedError(
                    ctx.task_id,
                    f"moving at {speed:.1f} m/s, more than payload_max_speed_mps {c.payload_max_speed_mps:g}: "
                    "hover first",
                )
        x, y = self.frame.enu(pos.lat_deg, pos.lon_deg)
        mark = link.text_mark()
        mark_sent()
        if c.payload_release == "gripper":
            self._command(ctx, "gripper release", lambda: link.gripper(release=True))
        else:
            self._command(ctx, "payload servo", lambda: link.set_servo(c.payload_servo, c.payload_release_pwm))
        said = [
            t.text for t in link.texts_since(mark, wait_s=0.3, match=lambda t: "ripper" in t.text or "ayload" in t.text)
        ]
        where = f"at ({x:.1f}, {y:.1f}) m, {pos.rel_alt_m:.1f} m above home"
        return f"{where} ({said[-1]})" if said else where

    # --- safety (non-blocking) --------------------------------------------------------------------
    def halt(self) -> None:
        """The runtime's halt (teleop deadman, shutdown): stop and hold, as :meth:`brake_hold`."""
        self.brake_hold()

    def _zero_velocity(self) -> None:
        """A zero velocity target (ArduCopter then holds position). Non-blocking."""
        link = self._link
        if link is None:
            return
        st = link.state
        if st.mode == CopterMode.GUIDED and _flying(st):
            try:
                link.set_velocity_ned(0.0, 0.0, 0.0)
            except SarmeshError as exc:
                log.warning("drone %s: halt not sent: %s", self.robot_id, exc)

    def brake_hold(self) -> None:
        """The runtime's halt path (teleop deadman, e-stop, shutdown): zero velocity now, then BRAKE while
        the agent is the one flying it (GUIDED). An autopilot RTL or LAND is left alone. Non-blocking."""
        self._zero_velocity()
        link = self._link
        if link is None:
            return

        def brake() -> None:
            st = link.state
            if st.link_ok and st.mode == CopterMode.GUIDED and _flying(st):
                link.brake()

        self.submit_command("brake and hold", brake)

    def _on_estop(self, msg: safety_msgs.EStop) -> None:
        # Zenoh thread. The runtime's halt already braked; an operator e-stop also applies the configured
        # action whatever mode the autopilot is in (an RTL flying over the hazard included).
        with self._lock:
            was, self._estopped = self._estopped, msg.engage
        link = self._link
        if not msg.engage or was or link is None:
            return
        action = self.cfg.estop_action

        def stop() -> None:
            st = link.state
            if not st.link_ok or not st.armed:
                return  # a dead link would only burn the command retries; the autopilot's GCS failsafe acts
            if not _flying(st):
                link.disarm()
            elif action == "land":
                if st.mode != CopterMode.LAND:
                    link.land()
            elif st.mode != CopterMode.BRAKE:
                link.brake()

        self.submit_command(f"e-stop ({action})", stop)

    def attach(self, session: Session) -> None:
        """Listen to e-stops too: the runtime latches them; the agent applies the configured action."""
        self._estop_listener = EStopListener(session, self.robot_id, self._on_estop)

    def release_estop(self) -> None:
        """Accept motion again; the drone keeps holding (BRAKE) until a new task or teleop arrives."""
        with self._lock:
            self._estopped = False

    # --- RobotAgent -------------------------------------------------------------------------------
    def capabilities(self) -> Sequence[CapabilityImpl]:
        return self._caps
