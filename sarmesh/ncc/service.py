"""The Zenoh-facing NCC: fleet events, telemetry, task feedback and detections in; assignments, tasks,
acknowledgements and map layers out.

Threads. Zenoh callbacks and the registry's listener only decode and enqueue. One named thread,
``ncc-state``, owns the :class:`~sarmesh.ncc.mission_state.MissionState` (and with it the SQLite store and
the planner) and handles the queue in order; a second, ``ncc-dispatch``, submits ``survey.area`` tasks (a
query that may wait for its ack) so a slow or unreachable robot never stalls the mission. Map-layer and
assignment queries are answered from pre-encoded bytes the state thread refreshes.

Durability: a detection is acknowledged only after the store committed it; an assignment is stored before
it is published; restarting on the same database resumes coverage, registry and assignment versions.
Dispatch is by capability: only robots that advertise ``survey.area`` are planned for.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, TypeVar

import numpy as np
import numpy.typing as npt
import zenoh
from pydantic import Field, model_validator

from sarmesh.errors import (
    CommandRejectedError,
    ConfigError,
    MiddlewareError,
    PlanningError,
    QueryTimeoutError,
    StoreError,
    TaskRejectedError,
)
from sarmesh.lifetime import Closing
from sarmesh.middleware import config as cfgmod
from sarmesh.middleware import keys
from sarmesh.middleware.outbox import ack
from sarmesh.middleware.registry import FleetEvent, FleetEventKind, Registry
from sarmesh.middleware.session import Session, undeclare_quietly
from sarmesh.middleware.stats import DropStats
from sarmesh.middleware.tasks import TaskClient
from sarmesh.middleware.telemetry import subscribe_telemetry
from sarmesh.ncc import grid_layers
from sarmesh.ncc.coverage_planner import PlannerRobot
from sarmesh.ncc.grid_geometry import Cell
from sarmesh.ncc.mission import MissionDefinition, mission_from_config
from sarmesh.ncc.mission_state import Assignment, MissionState
from sarmesh.ncc.store import MissionStore
from sarmesh.ncc.victim_registry import DetectionRecord, MalformedDetectionError, from_message
from sarmesh.schemas.base import ID_RE, Id
from sarmesh.schemas.codec import encode
from sarmesh.schemas.detections import Detection3D
from sarmesh.schemas.ncc import CoverageAssignment
from sarmesh.schemas.robot import RobotDescriptor, SurveyCapability, Telemetry
from sarmesh.schemas.tasks import SurveyParams, TaskState, TaskStatus

log = logging.getLogger("sarmesh.ncc")
T = TypeVar("T")

#: Wire limit of ``path_hint_m`` (schemas): longer walks are sent truncated; the robot plans its own path.
_MAX_PATH_HINT = 100_000


# --- configuration -------------------------------------------------------------------------------
_AREA_KEYS = (
    "name",
    "area",
    "cell_size_m",
    "keep_out",
    "occupied_threshold",
    "transit_outside_area",
    "air_over_obstacles",
)


class NccMissionSection(cfgmod.MissionSection):
    """``[mission]`` of the NCC: the shared mission id/origin plus the search area (see ``mission_from_config``).

    ``id`` defaults to ``name``. The origin may be given flat (``origin_lat_deg`` …, as every sarmesh process
    reads it) or as the table ``origin = {lat_deg, lon_deg, alt_m}``; each form fills the other.
    """

    name: str | None = None
    area: str
    cell_size_m: Annotated[float, Field(gt=0.0)] = 1.0
    origin: dict[str, float] | None = None
    keep_out: tuple[str, ...] = ()
    occupied_threshold: Annotated[int, Field(ge=1, le=100)] | None = None
    transit_outside_area: bool | None = None
    air_over_obstacles: bool | None = None

    @model_validator(mode="before")
    @classmethod
    def _fill(cls, data: Any) -> Any:
        if not isinstance(data, Mapping):
            return data
        d = dict(data)
        if "id" not in d and isinstance(d.get("name"), str) and ID_RE.fullmatch(d["name"]):
            d["id"] = d["name"]
        o = d.get("origin")
        if isinstance(o, Mapping):
            for k in ("lat_deg", "lon_deg", "alt_m"):
                if k in o:
                    d.setdefault(f"origin_{k}", o[k])
        elif o is None and ("origin_lat_deg" in d or "origin_lon_deg" in d):
            d["origin"] = {
                "lat_deg": d.get("origin_lat_deg", 0.0),
                "lon_deg": d.get("origin_lon_deg", 0.0),
                "alt_m": d.get("origin_alt_m", 0.0),
            }
        return d

    def area_section(self) -> dict[str, Any]:
        """The keys :func:`~sarmesh.ncc.mission.mission_from_config` reads."""
        out: dict[str, Any] = {k: getattr(self, k) for k in _AREA_KEYS if getattr(self, k) not in (None, ())}
        out["keep_out"] = list(self.keep_out)
        if self.origin is not None:
            out["origin"] = dict(self.origin)
        return out


class StoreSection(cfgmod.Section):
    """``[store]``: the mission database (relative paths are relative to the config file)."""

    path: Path
    synchronous: Literal["FULL", "NORMAL"] = "FULL"


class RegistrySection(cfgmod.Section):
    """``[registry]``: victim/obstacle clustering."""

    gate_m: Annotated[float, Field(gt=0.0, lt=5.0)] = 3.0


class NccOptions(cfgmod.Section):
    """``[ncc]``: service behaviour."""

    issuer: Id = "ncc"
    coverage_from_telemetry: bool = True
    track_period_s: Annotated[float, Field(ge=0.0, le=3600.0)] = 1.0
    join_wait_s: Annotated[float, Field(ge=0.0, le=60.0)] = 2.0
    map_flush_s: Annotated[float, Field(gt=0.0, le=60.0)] = 0.2
    task_timeout_factor: Annotated[float, Field(ge=1.0, le=100.0)] = 3.0
    task_timeout_min_s: Annotated[float, Field(gt=0.0)] = 120.0
    ack_timeout_s: Annotated[float, Field(gt=0.0, le=60.0)] = 2.0
    dispatch_retry_max_s: Annotated[float, Field(gt=0.0, le=600.0)] = 5.0
    detection_batch: Annotated[int, Field(ge=1, le=100_000)] = 2000
    #: A robot that rejected or failed its survey gets a share again after this long (reasons such as
    #: "no GPS fix yet", "e-stop engaged" or "busy" pass); it doubles on every repeat, up to 10 minutes.
    bench_s: Annotated[float, Field(gt=0.0, le=3600.0)] = 15.0
    #: A re-plan (fleet change, operator request) stops searching for shorter walks after this and uses the
    #: best plan found; the first plan of a mission has no budget. It caps the rare long re-plans (a 200x200
    #: map with 8 robots: 6-8 s without it) while a 50x50 one (~0.2 s here) stays whole on a slower NCC
    #: computer; tighter budgets cost walk length whenever they bite (README, Benchmarks).
    replan_budget_s: Annotated[float, Field(gt=0.0, le=600.0)] = 1.0


class PanelSection(cfgmod.Section):
    """``[panel]``: the operator control panel (HTTP, or HTTPS with ``certificate`` + ``private_key``).

    Absent: no panel. It never runs without an operators file.
    """

    #: ``host:port``; port 0 picks a free one (printed on start). Without a certificate it is plain HTTP: keep it
    #: on loopback or a trusted link.
    listen: str = "127.0.0.1:8080"
    #: TOML with ``[[operator]] name, hash`` (``sarmesh ncc operator add``); relative to the config file.
    operators: Path | None = None
    #: PEM certificate and its unencrypted private key (``sarmesh certs issue --role ncc``), relative to the
    #: config file; both or neither. With them the panel speaks HTTPS only (TLS 1.2+).
    certificate: Path | None = None
    private_key: Path | None = None
    #: A client must finish its TLS handshake within this (s), or its connection is closed.
    handshake_timeout_s: Annotated[float, Field(gt=0.0, le=60.0)] = 10.0
    session_ttl_s: Annotated[float, Field(gt=0.0, le=7 * 86400.0)] = 12 * 3600.0
    login_max_failures: Annotated[int, Field(ge=1, le=1000)] = 5
    login_window_s: Annotated[float, Field(gt=0.0, le=86400.0)] = 60.0
    max_body_bytes: Annotated[int, Field(ge=1024, le=1 << 20)] = 64 * 1024
    #: Issuer id of the panel's e-stops.
    issuer: Id = "ncc-panel"

    @model_validator(mode="after")
    def _listen(self) -> PanelSection:
        host, sep, port = self.listen.rpartition(":")
        if not sep or not host or not port.isdigit() or int(port) > 65535:
            raise ValueError(f"listen {self.listen!r} is not 'host:port'")
        if (self.certificate is None) != (self.private_key is None):
            given, missing = ("certificate", "private_key")
            if self.certificate is None:
                given, missing = missing, given
            raise ValueError(
                f"[panel] has {given} but no {missing}: HTTPS needs both (or neither, for plain HTTP on loopback)"
            )
        return self


class NccConfig(cfgmod.Section):
    """The whole ``deploy/ncc.toml``."""

    mission: NccMissionSection
    zenoh: cfgmod.ZenohConfig = cfgmod.ZenohConfig()
    store: StoreSection
    registry: RegistrySection = RegistrySection()
    ncc: NccOptions = NccOptions()
    panel: PanelSection | None = None


def load_config(path: str | Path, overrides: tuple[str, ...] | list[str] = ()) -> tuple[NccConfig, Path]:
    """Read the NCC config (file < ``SARMESH_*`` env < ``--set``); returns it and the file's directory."""
    cfg = cfgmod.load(NccConfig, path, overrides=list(overrides))
    return cfg, Path(path).resolve().parent


def build_mission(cfg: NccConfig, base_dir: Path) -> MissionDefinition:
    """The mission definition from ``[mission]`` (area paths relative to ``base_dir``)."""
    return mission_from_config(cfg.mission.area_section(), base_dir)


def store_path(cfg: NccConfig, base_dir: Path) -> Path:
    """Where the mission database lives."""
    p = cfg.store.path
    return p if p.is_absolute() else base_dir / p


# --- dispatch ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Job:
    """Submit a survey (``params``) or, with ``params=None``, cancel ``cancel_task``."""

    robot_id: str
    task_id: str
    params: SurveyParams | None
    timeout_s: float
    cancel_task: str | None = None
    attempt: int = 0
    due: float = 0.0


DispatchResult = Callable[[str, str, str, str], None]
"""``(robot_id, task_id, outcome, reason)``; outcome is accepted, rejected or canceled."""


class _Dispatcher:
    """Sends the newest job per robot on its own thread; unreachable robots are retried with capped backoff."""

    def __init__(self, client: TaskClient, on_result: DispatchResult, retry_max_s: float) -> None:
        self._client = client
        self._on_result = on_result
        self._retry_max = retry_max_s
        self._cond = threading.Condition()
        self._jobs: dict[str, _Job] = {}
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="ncc-dispatch", daemon=True)
        self._thread.start()

    def put(self, job: _Job) -> None:
        """Queue ``job``; it replaces any job of that robot not sent yet."""
        with self._cond:
            self._jobs[job.robot_id] = job
            self._cond.notify_all()

    def forget(self, robot_id: str) -> None:
        """Drop a robot's unsent job (it left)."""
        with self._cond:
            self._jobs.pop(robot_id, None)

    def _next(self) -> _Job | None:
        with self._cond:
            while not self._closed:
                now = time.monotonic()
                due = [j for j in self._jobs.values() if j.due <= now]
                if due:
                    job = min(due, key=lambda j: j.due)
                    del self._jobs[job.robot_id]
                    return job
                wait = min((j.due - now for j in self._jobs.values()), default=None)
                self._cond.wait(wait)
            return None

    def _run(self) -> None:
        while (job := self._next()) is not None:
            try:
                self._send(job)
            except Exception:
                log.exception("dispatch of %s to %s failed", job.task_id, job.robot_id)

    def _send(self, job: _Job) -> None:
        try:
            if job.params is None:
                assert job.cancel_task is not None
                self._client.cancel(job.robot_id, job.cancel_task, "assignment withdrawn")
                self._on_result(job.robot_id, job.cancel_task, "canceled", "")
                return
            handle = self._client.submit(job.robot_id, job.params, task_id=job.task_id, timeout_s=job.timeout_s)
            # Statuses arrive through the NCC's own subscriber on every task key.
            handle.close()
            self._on_result(job.robot_id, job.task_id, "accepted", "")
        except TaskRejectedError as exc:
            self._on_result(job.robot_id, job.task_id, "rejected", exc.reason)
        except (QueryTimeoutError, MiddlewareError) as exc:
            delay = min(0.2 * 2**job.attempt, self._retry_max)
            log.warning("no answer from %s to %s (%s); retrying in %.1f s", job.robot_id, job.task_id, exc, delay)
            with self._cond:
                if job.robot_id not in self._jobs and not self._closed:
                    retry = _Job(**{**job.__dict__, "attempt": job.attempt + 1, "due": time.monotonic() + delay})
                    self._jobs[job.robot_id] = retry
                    self._cond.notify_all()

    def close(self) -> None:
        """Stop sending; unsent jobs are dropped. Idempotent."""
        with self._cond:
            self._closed = True
            self._jobs.clear()
            self._cond.notify_all()
        self._thread.join(timeout=self._client.ack_timeout_s + 1.0)


# --- the service ---------------------------------------------------------------------------------
@dataclass
class _Task:
    robot_id: str
    version: int
    cells: frozenset[Cell]
    state: str = "submitted"


@dataclass
class _Pending:
    """A survey-capable robot that joined; planned once its first pose arrives (or ``deadline`` passes)."""

    survey: SurveyCapability
    descriptor: RobotDescriptor
    deadline: float


@dataclass
class _Robot:
    survey: SurveyCapability
    last_track_s: float = -math.inf
    task_id: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


_STOP = ("stop", None)


class NccService(Closing):
    """The NCC on one session. Use as a context manager; ``close()`` is idempotent."""

    def __init__(
        self,
        session: Session,
        mission: MissionDefinition,
        store: MissionStore,
        *,
        gate_m: float = 3.0,
        options: NccOptions | None = None,
    ) -> None:
        self.session = session
        self.mission = mission
        self.options = options or NccOptions()
        self.drops = DropStats()
        self._counts: Counter[str] = Counter()
        self._count_lock = threading.Lock()
        self._mid = session.mission
        self._grid_spec = grid_layers.grid_spec(mission.grid)
        self.state = MissionState(mission, store, gate_m, self.options.replan_budget_s)
        self._queue: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._cond = threading.Condition()
        self._generation = 0
        self._closed = False
        self._robots: dict[str, _Robot] = {}
        self._pending: dict[str, _Pending] = {}
        self._poses: dict[str, Telemetry] = {}
        # Robot id → (monotonic time it may have a share again, how many times in a row it was benched).
        self._benched: dict[str, tuple[float, int]] = {}
        self._tasks: dict[str, _Task] = {}
        for row in store.tasks():
            if row["kind"] == "survey.area":
                version = int(json.loads(row["params"]).get("version", 0))
                self._tasks[row["task_id"]] = _Task(row["robot_id"], version, frozenset(), row["state"])
        self._complete_logged = self.state.remaining() == 0
        # Map layers: pre-encoded snapshots served by the queryable; coverage also as deltas.
        self._layer_lock = threading.Lock()
        self._layers: dict[str, bytes] = {}
        self._assignment_bytes: dict[str, bytes] = {}
        self._cov_published = self.state.covered.copy()
        self._cov_version = int(self._cov_published.sum())
        self._next_flush = 0.0
        self._init_layers()
        for a in self.state.assignments.values():
            self._assignment_bytes[a.robot_id] = encode(self._assignment_message(a))

        self._thread = threading.Thread(target=self._run, name="ncc-state", daemon=True)
        self._thread.start()
        self._client = TaskClient(session, self.options.issuer, ack_timeout_s=self.options.ack_timeout_s)
        self._dispatcher = _Dispatcher(self._client, self._on_dispatch, self.options.dispatch_retry_max_s)
        self._subs: list[Any] = []
        self._queryables: list[Any] = []
        self._registry: Registry | None = None
        try:
            self._subs.append(subscribe_telemetry(session, self._enqueue("pose")))
            self._subs.append(session.subscribe(keys.task_status_all(self._mid), TaskStatus, self._enqueue("status")))
            self._subs.append(session.subscribe(keys.detections_all(self._mid), Detection3D, self._enqueue("det")))
            self._queryables.append(session.zenoh.declare_queryable(keys.map_all(self._mid), self._on_map_query))
            self._queryables.append(
                session.zenoh.declare_queryable(keys.assignments_all(self._mid), self._on_assignment_query)
            )
            self._registry = Registry(session, track_telemetry=False)
            self._registry.on_event(lambda e: self._queue.put(("fleet", e)))
        except BaseException:
            self.close()
            raise
        log.info(
            "NCC for mission %s: %dx%d cells of %g m, %d to search, %.0f %% covered, %d entities",
            self._mid,
            mission.grid.width,
            mission.grid.height,
            mission.grid.cell_size_m,
            int(mission.coverable().sum()),
            100 * self.state.covered_fraction(),
            len(self.state.registry),
        )

    # --- counters and inspection ---------------------------------------------------------------
    def _count(self, what: str, n: int = 1) -> None:
        with self._count_lock:
            self._counts[what] += n

    def stats(self) -> dict[str, int]:
        """Event counters (joins, plans, detections stored/acked, bad input by kind, ...)."""
        with self._count_lock:
            return dict(self._counts)

    def call(self, fn: Callable[[MissionState], T], timeout_s: float = 10.0) -> T:
        """Run ``fn(state)`` on the state thread (operator actions, inspection) and return its result."""
        fut: Future[T] = Future()
        self._queue.put(("call", (fn, fut)))
        return fut.result(timeout_s)

    def wait_for(self, predicate: Callable[[MissionState], bool], timeout_s: float) -> bool:
        """Block until ``predicate(state)`` holds (evaluated on the state thread after each change)."""
        deadline = time.monotonic() + timeout_s
        while True:
            ok, gen = self.call(lambda s: (predicate(s), self._generation), max(deadline - time.monotonic(), 0.1))
            if ok:
                return True
            with self._cond:
                while self._generation == gen:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        return False
                    self._cond.wait(left)

    def fleet_snapshot(self, timeout_s: float = 5.0) -> list[dict[str, Any]]:
        """Every robot the NCC knows (live, planned, benched or lost), as JSON-ready dicts (read-only).

        Keys: ``robot_id``, ``live``, ``status`` (planned, pending, benched, joining, no-survey, lost), ``platform``,
        ``model``, ``capabilities``, ``battery_frac``, ``mode``, ``health``, ``pose`` (x_m, y_m, z_m, yaw_rad),
        ``telemetry_age_s``, ``assignment_version``, ``assigned_cells``, ``task_id``, ``task_state``,
        ``benched_s`` (seconds until it gets a share again, None when not benched).
        """

        def build(s: MissionState) -> list[dict[str, Any]]:
            live = self._registry.robots() if self._registry is not None else {}
            now_m, now_ms = time.monotonic(), _now_ms()
            out = []
            for rid in sorted(set(live) | set(s.fleet) | set(s.assignments) | set(self._poses)):
                entry = live.get(rid)
                tel = self._poses.get(rid)
                desc = entry.descriptor if entry is not None else None
                info = self._robots.get(rid)
                task = self._tasks.get(info.task_id) if info is not None and info.task_id else None
                bench = self._benched.get(rid)
                if rid in s.fleet:
                    status = "planned"
                elif rid in self._pending:
                    status = "pending"
                elif bench is not None:
                    status = "benched"
                elif entry is not None:
                    status = "no-survey" if not desc or not desc.has("survey.area") else "joining"
                else:
                    status = "lost"
                a = s.assignments.get(rid)
                out.append(
                    {
                        "robot_id": rid,
                        "live": entry is not None,
                        "status": status,
                        "platform": desc.platform.value if desc else None,
                        "model": desc.model if desc else None,
                        "capabilities": [c.name for c in desc.capabilities] if desc else [],
                        "battery_frac": tel.battery_frac if tel else None,
                        "mode": tel.mode.value if tel else None,
                        "health": tel.health.value if tel else None,
                        "pose": tel.pose.model_dump() if tel else None,
                        "telemetry_age_s": max(now_ms - tel.stamp_ms, 0) / 1000.0 if tel else None,
                        "assignment_version": s.versions.get(rid),
                        "assigned_cells": len(a.cells) if a is not None else 0,
                        "task_id": info.task_id if info is not None else None,
                        "task_state": task.state if task is not None else None,
                        "benched_s": (
                            max(bench[0] - now_m, 0.0) if bench is not None and math.isfinite(bench[0]) else None
                        ),
                    }
                )
            return out

        return self.call(build, timeout_s)

    def operator_replan(self, operator: str, timeout_s: float = 10.0) -> list[str]:
        """Operator: give benched robots a share again and re-split the uncovered area; returns the planned robots.

        Raises CommandRejectedError when there is nothing to plan or the planner fails (the mission is unchanged).
        """

        def act(s: MissionState) -> list[str]:
            now = time.monotonic()
            for rid, (_, repeats) in list(self._benched.items()):
                if rid not in s.fleet:
                    self._benched[rid] = (now, repeats)
            before = dict(s.versions)
            self._tick()  # benched robots still on the mesh rejoin (each join re-plans)
            if s.versions == before:
                if not s.fleet:
                    raise CommandRejectedError("no robot able to survey is in the fleet")
                if s.remaining() == 0:
                    raise CommandRejectedError("every searchable cell is covered; nothing to re-plan")
                try:
                    assignments = s.replan(f"operator request by {operator}")
                except PlanningError as exc:
                    self._count("plan_failures")
                    raise CommandRejectedError(f"planning failed, the mission continues unchanged: {exc}") from exc
                self._count("plans")
                self._publish(assignments)
            s.store.add_operator_action(operator, "replan", {"robots": sorted(s.fleet)})
            return sorted(s.fleet)

        return self.call(act, timeout_s)

    # --- Zenoh side: enqueue only ------------------------------------------------------------------
    def _enqueue(self, tag: str) -> Callable[[Any, str], None]:
        def handler(msg: Any, key: str) -> None:
            self._queue.put((tag, msg))

        return handler

    def _on_dispatch(self, robot_id: str, task_id: str, outcome: str, reason: str) -> None:
        self._queue.put(("dispatched", (robot_id, task_id, outcome, reason)))

    def _on_map_query(self, query: zenoh.Query) -> None:
        with self._layer_lock:
            layers = dict(self._layers)
        self._reply_matching(query, {keys.map_layer(self._mid, n): b for n, b in layers.items()})

    def _on_assignment_query(self, query: zenoh.Query) -> None:
        with self._layer_lock:
            found = dict(self._assignment_bytes)
        self._reply_matching(query, {keys.assignment(self._mid, r): b for r, b in found.items()})

    def _reply_matching(self, query: zenoh.Query, replies: dict[str, bytes]) -> None:
        try:
            asked = query.key_expr
            for key, payload in replies.items():
                if zenoh.KeyExpr(key).intersects(asked):
                    query.reply(key, payload)
        except Exception as exc:
            self.drops.drop(str(query.key_expr), "reply", str(exc))

    # --- state thread --------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            timeout = max(self._next_deadline() - time.monotonic(), 0.0)
            try:
                first = self._queue.get(timeout=timeout)
            except queue.Empty:
                first = None
            items = [] if first is None else [first]
            while len(items) < self.options.detection_batch:
                try:
                    items.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            changed = False
            stop = False
            batch: list[Detection3D] = []
            for tag, payload in items:
                if tag == "det":
                    batch.append(payload)
                    continue
                if batch:
                    self._guard(self._on_detections, batch)
                    batch, changed = [], True
                if tag == "stop":
                    stop = True
                    break
                if tag == "call":
                    fn, fut = payload
                    try:
                        fut.set_result(fn(self.state))
                    except BaseException as exc:
                        fut.set_exception(exc)
                    continue
                changed = True
                self._guard(self._handlers[tag], self, payload)
            if batch:
                self._guard(self._on_detections, batch)
                changed = True
            self._guard(self._tick)
            if changed:
                with self._cond:
                    self._generation += 1
                    self._cond.notify_all()
            if stop:
                return

    def _guard(self, fn: Callable[..., None], *args: Any) -> None:
        # One bad input or a store hiccup must never stop the state thread.
        try:
            fn(*args)
        except StoreError as exc:
            self._count("store_errors")
            log.error("mission store failed: %s", exc)
        except Exception:
            self._count("internal_errors")
            log.exception("NCC state thread: %s failed", getattr(fn, "__name__", fn))

    def _next_deadline(self) -> float:
        now = time.monotonic()
        deadline = now + 1.0
        if self._pending:
            deadline = min(deadline, *(p.deadline for p in self._pending.values()))
        if self._dirty_coverage():
            deadline = min(deadline, self._next_flush)
        if self._benched:
            deadline = min(deadline, *(t for t, _ in self._benched.values()))
        return deadline

    def _dirty_coverage(self) -> bool:
        return int(self.state.covered.sum()) != self._cov_version

    def _tick(self) -> None:
        now = time.monotonic()
        for rid in [r for r, (t, _) in self._benched.items() if t <= now and r not in self.state.fleet]:
            entry = self._registry.get(rid) if self._registry is not None else None
            cap = entry.descriptor.capability("survey.area") if entry is not None else None
            if entry is None or not isinstance(cap, SurveyCapability):
                continue
            repeats = self._benched[rid][1]
            self._benched[rid] = (float("inf"), repeats)  # back in; a new failure benches it again, longer
            log.info("%s gets a share again after being benched %d time(s)", rid, repeats)
            self._join(rid, cap, entry.descriptor, self._poses.get(rid))
        for rid in [r for r, p in self._pending.items() if p.deadline <= now]:
            p = self._pending.pop(rid)
            log.warning(
                "%s sent no telemetry within %.1f s of joining; planning from cell (0, 0)",
                rid,
                self.options.join_wait_s,
            )
            self._join(rid, p.survey, p.descriptor, None)
        if self._dirty_coverage() and now >= self._next_flush:
            self._flush_coverage()
            self._next_flush = now + self.options.map_flush_s

    # --- fleet ------------------------------------------------------------------------------------
    def _on_fleet(self, event: FleetEvent) -> None:
        rid = event.robot_id
        if event.kind == FleetEventKind.LEFT:
            self._pending.pop(rid, None)
            self._poses.pop(rid, None)
            self._benched.pop(rid, None)
            self._dispatcher.forget(rid)
            self._robots.pop(rid, None)
            if rid in self.state.fleet:
                self._count("robots_lost")
                log.warning("%s left the mesh; re-splitting its uncovered cells among the others", rid)
                self._plan(lambda: self.state.lost(rid), f"after losing {rid}")
            return
        desc = event.descriptor
        assert desc is not None
        cap = desc.capability("survey.area")
        self._benched.pop(rid, None)
        if not isinstance(cap, SurveyCapability):
            self._count("robots_without_survey")
            log.info("%s (%s) does not advertise survey.area; no area for it", rid, desc.model)
            if rid in self.state.fleet:
                self._robots.pop(rid, None)
                self._plan(lambda: self.state.lost(rid), f"{rid} no longer surveys")
            return
        pose = self._poses.get(rid)
        if pose is not None:
            self._join(rid, cap, desc, pose)
        else:
            self._pending[rid] = _Pending(cap, desc, time.monotonic() + self.options.join_wait_s)

    def _cell(self, x_m: float, y_m: float) -> Cell:
        grid = self.mission.grid
        r, c = grid.cell_of(x_m, y_m)
        return (min(max(r, 0), grid.height - 1), min(max(c, 0), grid.width - 1))

    def _join(self, rid: str, cap: SurveyCapability, desc: RobotDescriptor, pose: Telemetry | None) -> None:
        cell = (0, 0) if pose is None else self._cell(pose.pose.x_m, pose.pose.y_m)
        try:
            robot = PlannerRobot(rid, cap.platform.value, cell, cap.speed_mps, cap.sweep_width_m, desc.endurance_s)
        except PlanningError as exc:
            self._count("robots_refused")
            log.error("cannot plan for %s: %s", rid, exc)
            return
        previous = self._robots.get(rid)
        self._robots[rid] = _Robot(cap) if previous is None else previous
        if not self._plan(lambda: self.state.join(robot), f"with {rid}"):
            if previous is None:
                self._robots.pop(rid, None)
            return
        self._count("robots_joined")
        log.info("%s joined (%s, %s); fleet %s", rid, desc.model, cap.platform.value, sorted(self.state.fleet))

    def _plan(self, action: Callable[[], list[Assignment]], what: str) -> bool:
        """Run a fleet change; on a planning failure log it, count it and keep the mission as it was."""
        try:
            assignments = action()
        except (PlanningError, CommandRejectedError) as exc:
            self._count("plan_failures")
            log.error("planning %s failed: %s (the mission continues unchanged)", what, exc)
            self.state.store.add_event("error", "planner", f"planning {what} failed: {exc}")
            return False
        if assignments:
            self._count("plans")
            self._publish(assignments)
        return True

    # --- assignments out --------------------------------------------------------------------------
    def _assignment_message(self, a: Assignment) -> CoverageAssignment:
        grid = self.mission.grid
        return CoverageAssignment(
            robot_id=a.robot_id,
            plan_id=a.plan_id,
            version=a.version,
            stamp_ms=a.stamp_ms,
            grid=self._grid_spec,
            cells=a.cells,
            path_hint_m=tuple(grid.centre_of(c) for c in a.path[:_MAX_PATH_HINT]),
        )

    def _publish(self, assignments: list[Assignment]) -> None:
        for a in assignments:
            msg = self._assignment_message(a)
            payload = encode(msg)
            with self._layer_lock:
                self._assignment_bytes[a.robot_id] = payload
            self.session.zenoh.put(keys.assignment(self._mid, a.robot_id), payload)
            self._dispatch(a, msg)
        self._refresh_assignment_layer()
        log.info(
            "plan %s: %s",
            assignments[0].plan_id,
            ", ".join(f"{a.robot_id} v{a.version} {len(a.cells)} cells" for a in assignments),
        )

    def _dispatch(self, a: Assignment, msg: CoverageAssignment) -> None:
        robot = self.state.fleet.get(a.robot_id)
        info = self._robots.get(a.robot_id)
        if robot is None:
            return
        task_id = f"{a.plan_id}-v{a.version}"[:64]
        if not a.cells:
            old = info.task_id if info is not None else None
            if old is not None:
                self._dispatcher.put(_Job(a.robot_id, old, None, 0.0, cancel_task=old))
            return
        plan = self.state.plan
        time_s = next((rp.time_s for rp in plan.robots if rp.robot_id == a.robot_id), 0.0) if plan else 0.0
        timeout = max(self.options.task_timeout_min_s, self.options.task_timeout_factor * time_s)
        params = SurveyParams(
            grid=self._grid_spec,
            cells=a.cells,
            path_hint_m=msg.path_hint_m,
            sweep_width_m=robot.sweep_width_m,
            assignment_version=a.version,
            plan_id=a.plan_id,
        )
        self._tasks[task_id] = _Task(a.robot_id, a.version, frozenset(a.cells))
        if info is not None:
            info.task_id = task_id
        self.state.store.upsert_task(
            task_id,
            a.robot_id,
            "survey.area",
            "submitted",
            {"version": a.version, "plan_id": a.plan_id, "cells": len(a.cells)},
        )
        self._dispatcher.put(_Job(a.robot_id, task_id, params, timeout))

    def _on_dispatched(self, payload: tuple[str, str, str, str]) -> None:
        rid, task_id, outcome, reason = payload
        task = self._tasks.get(task_id)
        if outcome == "accepted":
            self._count("tasks_accepted")
            return
        if outcome == "canceled":
            return
        self._count("tasks_rejected")
        log.error("%s rejected survey %s: %s", rid, task_id, reason)
        if task is not None:
            task.state = "rejected"
            self.state.store.upsert_task(task_id, rid, "survey.area", "rejected", message=reason)
            self._task_ended(rid, task, TaskState.REJECTED, reason)

    def _task_ended(self, rid: str, task: _Task, state: TaskState, reason: str) -> None:
        if self.state.versions.get(rid) != task.version or rid not in self.state.fleet:
            return  # a superseded assignment (preempted) or a robot already gone
        if state == TaskState.SUCCEEDED:
            self._benched.pop(rid, None)
            missing = [c for c in task.cells if not self.state.covered[c]]
            if missing and self.state.remaining() > 0:
                log.warning("%s finished without reporting %d of its cells; re-planning them", rid, len(missing))
                self._plan(lambda: self.state.replan(f"{rid} left {len(missing)} cells unreported"), "unreported")
            return
        # The robot could not do its share: take it out of the plan for a while (or until it re-announces).
        self._count("robots_benched")
        repeats = self._benched.get(rid, (0.0, 0))[1] + 1
        back = min(self.options.bench_s * 2 ** (repeats - 1), 600.0)
        self._benched[rid] = (time.monotonic() + back, repeats)
        self._robots.pop(rid, None)
        log.warning("%s ended its survey %s (%s); its cells go to the others", rid, state.value, reason)
        self._plan(
            lambda: self.state.lost(rid, f"benched for {back:.0f} s (survey {state.value})"),
            f"after {rid}'s survey {state.value}",
        )

    # --- telemetry and task feedback --------------------------------------------------------------
    def _on_pose(self, tel: Telemetry) -> None:
        rid = tel.robot_id
        self._poses[rid] = tel
        pending = self._pending.pop(rid, None)
        if pending is not None:
            self._join(rid, pending.survey, pending.descriptor, tel)
            return
        robot = self.state.fleet.get(rid)
        info = self._robots.get(rid)
        if robot is None or info is None:
            self._count("telemetry_not_in_fleet")
            return
        p = tel.pose
        self.state.update_position(rid, self._cell(p.x_m, p.y_m))
        now = time.monotonic()
        if now - info.last_track_s >= self.options.track_period_s:
            info.last_track_s = now
            self.state.record_track(rid, tel.stamp_ms, p.x_m, p.y_m, p.z_m, p.yaw_rad)
        if self.options.coverage_from_telemetry:
            self.state.mark_footprint(rid, p.x_m, p.y_m, robot.sweep_width_m, "track", tel.stamp_ms)

    def _on_status(self, st: TaskStatus) -> None:
        task = self._tasks.get(st.task_id)
        if task is None or task.robot_id != st.robot_id:
            self._count("status_unknown_task")
            self.drops.drop("ncc/task_status", "unknown-task", f"{st.robot_id}/{st.task_id}")
            return
        if st.covered_cells:
            inside = [c for c in st.covered_cells if self.mission.grid.contains(c)]
            if len(inside) != len(st.covered_cells):
                self._count("covered_cells_off_grid", len(st.covered_cells) - len(inside))
            self._count("cells_reported", len(inside))
            self.state.mark_covered(st.robot_id, inside, "survey", st.stamp_ms)
        if st.state.value != task.state:
            task.state = st.state.value
            self.state.store.upsert_task(st.task_id, st.robot_id, "survey.area", st.state.value, message=st.message)
        if st.state.terminal:
            self._task_ended(st.robot_id, task, st.state, st.message)

    # --- detections ------------------------------------------------------------------------------
    def _on_detections(self, msgs: list[Detection3D]) -> None:
        records: list[DetectionRecord] = []
        for m in msgs:
            try:
                # Robots number their detections themselves, so only (robot, id) is unique in a mission;
                # "/" cannot occur in an id, so the mission-wide key is unambiguous.
                rec = dataclasses.replace(from_message(m), detection_id=f"{m.robot_id}/{m.detection_id}")
                rec.validate()
            except MalformedDetectionError as exc:
                self._count("detections_malformed")
                self.drops.drop("ncc/detections", "malformed", str(exc))
                continue
            records.append(rec)
        if not records:
            return
        stored = set(self.state.ingest_detections(records))
        by_robot: dict[str, list[str]] = {}
        for rec in records:
            if rec.detection_id in stored:
                ids = by_robot.setdefault(rec.robot_id, [])
                robot_side_id = rec.detection_id.split("/", 1)[1]
                if robot_side_id not in ids:
                    ids.append(robot_side_id)
        for rid, ids in by_robot.items():
            ack(self.session, rid, ids)
            self._count("detections_acked", len(ids))

    # --- map layers ------------------------------------------------------------------------------
    def _init_layers(self) -> None:
        m, now = self.mission, _now_ms()
        static: dict[str, tuple[npt.NDArray[Any], grid_layers.Dtype]] = {
            "occupancy": (m.occupancy, "int8"),
            "search": (m.coverable().astype(np.uint8), "uint8"),
            "traversable_ground": (m.traversable("ground").astype(np.uint8), "uint8"),
            "traversable_air": (m.traversable("air").astype(np.uint8), "uint8"),
        }
        with self._layer_lock:
            for name, (arr, dt) in static.items():
                self._layers[name] = encode(grid_layers.snapshot(name, 0, now, m.grid, arr, dt))
            self._layers["coverage"] = encode(
                grid_layers.snapshot(
                    "coverage", self._cov_version, now, m.grid, self._cov_published.astype(np.uint8), "uint8"
                )
            )
        self._refresh_assignment_layer()

    def _refresh_assignment_layer(self) -> None:
        owner = np.full(self.mission.grid.shape, -1, dtype=np.int32)
        order = sorted(self.state.assignments)
        for i, rid in enumerate(order):
            cells = self.state.assignments[rid].cells
            if cells:
                rows, cols = zip(*cells, strict=True)
                owner[list(rows), list(cols)] = i
        version = sum(self.state.versions.values())
        snap = grid_layers.snapshot("assignment", version, _now_ms(), self.mission.grid, owner, "int32")
        with self._layer_lock:
            self._layers["assignment"] = encode(snap)

    def _flush_coverage(self) -> None:
        now = _now_ms()
        covered = self.state.covered.copy()
        changed = grid_layers.changed_cells(self._cov_published.astype(np.uint8), covered.astype(np.uint8))
        version = int(covered.sum())
        d = grid_layers.delta("coverage", self._cov_version, version, now, changed)
        snap = grid_layers.snapshot("coverage", version, now, self.mission.grid, covered.astype(np.uint8), "uint8")
        with self._layer_lock:
            self._layers["coverage"] = encode(snap)
        self.session.zenoh.put(keys.map_layer(self._mid, "coverage"), encode(d))
        self._cov_published, self._cov_version = covered, version
        if not self._complete_logged and self.state.remaining() == 0:
            self._complete_logged = True
            self.state.store.add_event("info", "coverage", "every searchable cell covered")
            log.info("coverage 100 %%: all %d searchable cells covered", int(self.mission.coverable().sum()))

    _handlers: ClassVar[dict[str, Callable[[NccService, Any], None]]] = {
        "fleet": _on_fleet,
        "pose": _on_pose,
        "status": _on_status,
        "dispatched": _on_dispatched,
    }

    # --- lifetime --------------------------------------------------------------------------------
    def close(self) -> None:
        """Undeclare, stop the threads (the queue is processed up to here). Idempotent; the store stays open."""
        if self._closed:
            return
        self._closed = True
        if self._registry is not None:
            self._registry.close()
        for sub in self._subs:
            sub.close()
        for q in self._queryables:
            undeclare_quietly(q)
        self._dispatcher.close()
        self._queue.put(_STOP)
        self._thread.join(timeout=10.0)


def _now_ms() -> int:
    return time.time_ns() // 1_000_000


def run(cfg: NccConfig, base_dir: Path, stop: threading.Event, ready: Callable[[str], None] | None = None) -> int:
    """Run the NCC until ``stop`` is set (the ``sarmesh ncc`` command). Raises SarmeshError on bad config."""
    from sarmesh.middleware.session import open_session

    mission = build_mission(cfg, base_dir)
    path = store_path(cfg, base_dir)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create the directory of the mission store {path}: {exc}") from exc
    operators = None
    tls = None
    if cfg.panel is not None:
        from sarmesh.ncc.control_panel import load_operators, load_tls

        # Refuse a panel without logins, or with a certificate it cannot serve, before opening anything.
        operators = load_operators(cfg.panel, base_dir)
        tls = load_tls(cfg.panel, base_dir)
    with (
        MissionStore(path, cfg.store.synchronous) as store,
        open_session(cfg.zenoh, cfg.mission.id) as session,
        NccService(session, mission, store, gate_m=cfg.registry.gate_m, options=cfg.ncc) as service,
        contextlib.ExitStack() as extras,
    ):
        panel_note = ""
        if cfg.panel is not None and operators is not None:
            from sarmesh.ncc.control_panel import ControlPanel

            panel = extras.enter_context(ControlPanel(service, cfg.panel, operators, tls))
            panel_note = f"; panel {panel.url}"
        if ready is not None:
            ready(
                f"ncc up for mission {cfg.mission.id} on {list(cfg.zenoh.listen)}; store {path}; "
                f"{100 * service.call(lambda s: s.covered_fraction()):.0f} % covered{panel_note}"
            )
        # A bounded wait, so the main thread runs signal handlers promptly.
        while not stop.wait(0.5):
            pass
        log.info("NCC stopping; counters %s; drops %s", service.stats(), service.drops.snapshot())
    return 0


__all__ = [
    "NccConfig",
    "NccService",
    "PanelSection",
    "build_mission",
    "load_config",
    "run",
    "store_path",
]
