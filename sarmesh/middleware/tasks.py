"""The task interface: one lifecycle for every capability.

submitted → accepted | rejected(reason) → running/feedback… → exactly one of succeeded, failed(reason),
canceled, timed_out. The robot side is :class:`TaskServer`; the NCC/CLI side is :class:`TaskClient`,
whose :class:`TaskHandle` streams statuses, waits, and cancels.
"""

from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import zenoh
from pydantic import TypeAdapter, ValidationError

from sarmesh.errors import (
    ConfigError,
    DecodeError,
    QueryTimeoutError,
    TaskCanceledError,
    TaskError,
    TaskFailedError,
    TaskRejectedError,
    TaskTimeoutError,
)
from sarmesh.lifetime import Closing
from sarmesh.middleware import keys
from sarmesh.middleware.session import Session, Subscription, undeclare_quietly
from sarmesh.middleware.stats import DROPS
from sarmesh.schemas.codec import decode, describe, encode
from sarmesh.schemas.geometry import Cell
from sarmesh.schemas.tasks import (
    TaskAck,
    TaskCancel,
    TaskCommand,
    TaskParams,
    TaskRequest,
    TaskState,
    TaskStatus,
)

log = logging.getLogger("sarmesh.tasks")


def now_ms() -> int:
    """Wall-clock milliseconds since the epoch (message stamps)."""
    return time.time_ns() // 1_000_000


class ConcurrencyPolicy(StrEnum):
    """What a new task does when another task of its group is running."""

    REJECT = "reject"
    PREEMPT = "preempt"
    PARALLEL = "parallel"


class TaskContext:
    """Handed to a task handler on its own thread: feedback, cancellation, deadline."""

    def __init__(self, server: TaskServer, record: _Record) -> None:
        self._server = server
        self._record = record
        self.request: TaskRequest = record.request
        self.cancelled = threading.Event()

    @property
    def task_id(self) -> str:
        """The task's id."""
        return self.request.task_id

    @property
    def params(self) -> TaskParams:
        """The task's parameters (the tagged union member)."""
        return self.request.params

    @property
    def cancel_reason(self) -> str:
        """Why the task is being stopped ('' while it runs normally)."""
        return self._record.stop_reason

    def feedback(self, progress_frac: float, message: str = "", covered_cells: tuple[Cell, ...] = ()) -> None:
        """Publish a RUNNING status with progress in [0, 1]."""
        self._server._publish(
            self._record, TaskState.RUNNING, min(max(progress_frac, 0.0), 1.0), message, covered_cells
        )

    def sleep(self, seconds: float) -> bool:
        """Wait up to ``seconds``; False when the task was canceled meanwhile (stop moving then)."""
        return not self.cancelled.wait(seconds)

    def check(self) -> None:
        """Raise :class:`TaskCanceledError` if the task is being stopped."""
        if self.cancelled.is_set():
            raise TaskCanceledError(self.task_id, self._record.stop_reason or "canceled")


TaskHandler = Callable[[TaskContext], None]
#: Returns a rejection reason, or None to accept.
TaskValidator = Callable[[TaskRequest], str | None]


@dataclass(frozen=True)
class TaskKind:
    """How one task kind runs on this robot."""

    handler: TaskHandler
    validate: TaskValidator | None = None
    group: str = "motion"
    policy: ConcurrencyPolicy = ConcurrencyPolicy.REJECT


class _Record:
    def __init__(self, request: TaskRequest, kind: TaskKind | None) -> None:
        self.request = request
        self.kind = kind
        self.state = TaskState.SUBMITTED
        self.message = ""
        self.seq = itertools.count()
        self.ctx: TaskContext | None = None
        self.stop_state: TaskState | None = None
        self.stop_reason = ""
        self.thread: threading.Thread | None = None
        self.timer: threading.Timer | None = None
        self.lock = threading.Lock()
        #: Tasks this one preempted: its thread waits (up to the stop grace) for them to end first.
        self.preempts: list[_Record] = []


class TaskServer(Closing):
    """Serves ``robots/<id>/tasks`` for one robot. Queries are handled on a named thread, not Zenoh's."""

    def __init__(
        self,
        session: Session,
        robot_id: str,
        kinds: Mapping[str, TaskKind],
        *,
        validate: TaskValidator | None = None,
        history: int = 1024,
        stop_grace_s: float = 2.0,
    ) -> None:
        self._session = session
        self._mission = session.mission
        self.robot_id = keys.validate_id(robot_id, "robot id")
        self._kinds = dict(kinds)
        self._validate = validate
        self._history = history
        self._grace = stop_grace_s
        self._lock = threading.Lock()
        self._records: OrderedDict[str, _Record] = OrderedDict()
        self._running: dict[str, _Record] = {}
        self._inbox: queue.Queue[zenoh.Query | None] = queue.Queue()
        self._closed = False
        self._key = keys.tasks(self._mission, self.robot_id)
        self._worker = threading.Thread(target=self._serve, name=f"sarmesh-tasks-{robot_id}", daemon=True)
        self._worker.start()
        self._queryable = session.zenoh.declare_queryable(self._key, self._inbox.put)

    # --- query handling (worker thread) ----------------------------------------------------------
    def _serve(self) -> None:
        while True:
            query = self._inbox.get()
            if query is None:
                return
            start: Callable[[], None] | None = None
            try:
                start = self._handle(query)
            except Exception:
                log.exception("task query handling failed")
            # Dropping the Query finalizes the reply; only then spawn the task's threads, so the
            # submitter is not kept waiting on thread start-up.
            del query
            if start is not None:
                start()

    def _handle(self, query: zenoh.Query) -> Callable[[], None] | None:
        payload = query.payload
        if payload is None:
            DROPS.drop(self._key, "empty", "task query without payload")
            query.reply_err(b"task query needs a TaskRequest or TaskCancel payload")
            return None
        try:
            cmd = decode(TaskCommand, payload.to_bytes(), self._key)
        except DecodeError as exc:
            DROPS.drop(self._key, "decode", str(exc))
            query.reply_err(str(exc).encode())
            return None
        start: Callable[[], None] | None = None
        if isinstance(cmd, TaskRequest):
            ack, start = self._submit(cmd)
        else:
            ack = self._cancel(cmd)
        query.reply(self._key, encode(ack))
        return start

    def _ack(self, task_id: str, state: TaskState, reason: str = "", duplicate: bool = False) -> TaskAck:
        return TaskAck(
            task_id=task_id,
            robot_id=self.robot_id,
            accepted=state != TaskState.REJECTED,
            state=state,
            reason=reason[:512],
            duplicate=duplicate,
        )

    def _submit(self, req: TaskRequest) -> tuple[TaskAck, Callable[[], None] | None]:
        """The ack for ``req`` and, when accepted, the call that starts it (made after replying)."""
        if req.robot_id != self.robot_id:
            DROPS.drop(self._key, "foreign", f"task {req.task_id} addressed to {req.robot_id}")
            return self._ack(req.task_id, TaskState.REJECTED, f"task is addressed to {req.robot_id!r}"), None
        with self._lock:
            known = self._records.get(req.task_id)
        if known is not None:
            if known.request.params != req.params:
                return self._ack(req.task_id, TaskState.REJECTED, "task id already used with other parameters"), None
            return self._ack(req.task_id, known.state, known.message, duplicate=True), None
        kind = self._kinds.get(req.params.kind)
        record = _Record(req, kind)
        reason = self._reject_reason(req, kind)
        if reason is None and kind is not None:
            reason = self._make_room(record, kind)
        if reason is not None:
            record.state, record.message = TaskState.REJECTED, reason
            self._remember(record)
            self._publish(record, TaskState.REJECTED, 0.0, reason)
            return self._ack(req.task_id, TaskState.REJECTED, reason), None
        assert kind is not None
        record.state = TaskState.ACCEPTED
        self._remember(record)
        with self._lock:
            # Counted as running from now, so a second submit in the same group sees it busy.
            self._running[req.task_id] = record
        return self._ack(req.task_id, TaskState.ACCEPTED), lambda: self._start(record, kind)

    def _reject_reason(self, req: TaskRequest, kind: TaskKind | None) -> str | None:
        if self._closed:
            return "robot is shutting down"
        if kind is None:
            return f"robot {self.robot_id} does not support task kind {req.params.kind!r}"
        try:
            reason = self._validate(req) if self._validate else None
            if reason is None and kind.validate is not None:
                reason = kind.validate(req)
        except Exception as exc:  # a validator bug must reject, not accept
            log.exception("validator raised for %s", req.task_id)
            reason = f"validation failed: {type(exc).__name__}: {exc}"
        return reason

    def _make_room(self, record: _Record, kind: TaskKind) -> str | None:
        if kind.policy == ConcurrencyPolicy.PARALLEL:
            return None
        with self._lock:
            busy = [r for r in self._running.values() if r.kind is not None and r.kind.group == kind.group]
        if not busy:
            return None
        if kind.policy == ConcurrencyPolicy.REJECT:
            return f"busy with task {busy[0].request.task_id} ({busy[0].request.params.kind})"
        # Stop them now, but wait for them on the new task's own thread: the query worker must reply at
        # once, or a handler slow to stop would time out the preempting submit.
        for other in busy:
            self._stop(other, TaskState.CANCELED, f"preempted by task {record.request.task_id}")
        record.preempts = busy
        return None

    def _remember(self, record: _Record) -> None:
        with self._lock:
            self._records[record.request.task_id] = record
            while len(self._records) > self._history:
                oldest_id, oldest = next(iter(self._records.items()))
                if not oldest.state.terminal:
                    break
                del self._records[oldest_id]

    def _start(self, record: _Record, kind: TaskKind) -> None:
        ctx = TaskContext(self, record)
        with record.lock:
            record.ctx = ctx
            stopped = record.stop_state is not None
        if stopped:  # canceled between the reply and now: the handler sees it at once
            ctx.cancelled.set()
        thread = threading.Thread(
            target=self._run, args=(record, kind, ctx), name=f"task-{record.request.task_id}", daemon=True
        )
        record.thread = thread
        timer = threading.Timer(
            record.request.timeout_s,
            self._stop,
            args=(record, TaskState.TIMED_OUT, f"timed out after {record.request.timeout_s:g} s"),
        )
        timer.daemon = True
        timer.name = f"task-timeout-{record.request.task_id}"
        thread.start()
        timer.start()
        record.timer = timer

    def _run(self, record: _Record, kind: TaskKind, ctx: TaskContext) -> None:
        # The preempted tasks end (terminal status out, robot released) before this one reports or acts.
        deadline = time.monotonic() + self._grace
        for other in record.preempts:
            if other.thread is not None:
                other.thread.join(timeout=max(0.0, deadline - time.monotonic()))
        record.preempts = []
        self._publish(record, TaskState.ACCEPTED, 0.0, "")
        self._publish(record, TaskState.RUNNING, 0.0, "")
        state, message = TaskState.SUCCEEDED, ""
        try:
            kind.handler(ctx)
        except TaskCanceledError as exc:
            state, message = TaskState.CANCELED, exc.reason
        except TaskError as exc:
            state, message = TaskState.FAILED, exc.reason
        except Exception as exc:
            log.exception("task %s handler raised", record.request.task_id)
            state, message = TaskState.FAILED, f"{type(exc).__name__}: {exc}"
        if record.stop_state is not None and state in (TaskState.SUCCEEDED, TaskState.CANCELED):
            # Stopped from outside (cancel, preempt, timeout, e-stop): that cause names the end.
            state, message = record.stop_state, record.stop_reason
        self._finish(record, state, message)

    def _stop(self, record: _Record, state: TaskState, reason: str) -> None:
        with record.lock:
            if record.state.terminal or record.stop_state is not None:
                return
            record.stop_state, record.stop_reason = state, reason
            ctx = record.ctx
        if ctx is not None:
            ctx.cancelled.set()
        # A handler that ignores cancellation still gets exactly one terminal status, after the grace.
        grace = threading.Timer(self._grace, self._finish, args=(record, state, reason + " (handler unresponsive)"))
        grace.daemon = True
        grace.start()

    def _finish(self, record: _Record, state: TaskState, message: str) -> None:
        with record.lock:
            if record.state.terminal:
                return
            record.state, record.message = state, message
        if record.timer is not None:
            record.timer.cancel()
        with self._lock:
            self._running.pop(record.request.task_id, None)
        self._publish(record, state, 1.0 if state == TaskState.SUCCEEDED else 0.0, message, force=True)

    def _publish(
        self,
        record: _Record,
        state: TaskState,
        progress: float,
        message: str,
        covered: tuple[Cell, ...] = (),
        force: bool = False,
    ) -> None:
        with record.lock:
            if record.state.terminal and not force:
                return
            if not state.terminal:
                record.state = state
            seq = next(record.seq)
        status = TaskStatus(
            task_id=record.request.task_id,
            robot_id=self.robot_id,
            seq=seq,
            stamp_ms=now_ms(),
            state=state,
            progress_frac=progress,
            message=message[:512],
            covered_cells=covered,
        )
        try:
            self._session.zenoh.put(
                keys.task_status(self._mission, self.robot_id, record.request.task_id),
                encode(status),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
        except Exception as exc:
            log.warning("could not publish status of %s: %s", record.request.task_id, exc)

    def _cancel(self, cmd: TaskCancel) -> TaskAck:
        with self._lock:
            record = self._records.get(cmd.task_id)
        if record is None:
            return self._ack(cmd.task_id, TaskState.REJECTED, f"unknown task {cmd.task_id!r}")
        if record.state.terminal:
            return TaskAck(
                task_id=cmd.task_id,
                robot_id=self.robot_id,
                accepted=False,
                state=record.state,
                reason=f"task already {record.state.value}",
            )
        self._stop(record, TaskState.CANCELED, cmd.reason or f"canceled by {cmd.issuer}")
        return self._ack(cmd.task_id, record.state, "cancel requested")

    # --- public API ------------------------------------------------------------------------------
    def running(self) -> list[TaskRequest]:
        """Requests of the tasks now running."""
        with self._lock:
            return [r.request for r in self._running.values()]

    def cancel_all(self, reason: str, group: str | None = None) -> None:
        """Stop every running task (of ``group``), e.g. on e-stop; each ends ``canceled``."""
        with self._lock:
            victims = [r for r in self._running.values() if group is None or (r.kind and r.kind.group == group)]
        for record in victims:
            self._stop(record, TaskState.CANCELED, reason)

    def state_of(self, task_id: str) -> TaskState | None:
        """Current state of a known task."""
        with self._lock:
            record = self._records.get(task_id)
        return None if record is None else record.state

    def close(self) -> None:
        """Stop accepting, cancel what runs, undeclare. Idempotent."""
        if self._closed:
            return
        self._closed = True
        undeclare_quietly(self._queryable)
        self.cancel_all("robot shutting down")
        with self._lock:
            threads = [r.thread for r in self._running.values() if r.thread is not None]
        for t in threads:
            t.join(timeout=self._grace)
        self._inbox.put(None)
        self._worker.join(timeout=2.0)


# ------------------------------------------------------------------------------------------------
class TaskHandle(Closing):
    """A submitted task as the client sees it. Close (or use as a context manager) to unsubscribe."""

    def __init__(self, client: TaskClient, request: TaskRequest) -> None:
        self._client = client
        self.request = request
        self.ack: TaskAck | None = None
        self._cond = threading.Condition()
        self._statuses: list[TaskStatus] = []
        self._terminal: TaskStatus | None = None
        self._sub: Subscription | None = None

    @property
    def task_id(self) -> str:
        """The task's id."""
        return self.request.task_id

    @property
    def robot_id(self) -> str:
        """The robot running the task."""
        return self.request.robot_id

    @property
    def state(self) -> TaskState:
        """Latest known state."""
        with self._cond:
            if self._terminal is not None:
                return self._terminal.state
            if self._statuses:
                return self._statuses[-1].state
        return self.ack.state if self.ack is not None else TaskState.SUBMITTED

    def _on_status(self, status: TaskStatus, key: str) -> None:
        with self._cond:
            if self._terminal is not None or status.task_id != self.task_id:
                return
            self._statuses.append(status)
            if status.state.terminal:
                self._terminal = status
            self._cond.notify_all()

    def statuses(self, timeout_s: float | None = None) -> Iterator[TaskStatus]:
        """Yield every status in arrival order until the terminal one (or the timeout)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        i = 0
        while True:
            with self._cond:
                while i >= len(self._statuses):
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0:
                        return
                    self._cond.wait(left)
                item = self._statuses[i]
            i += 1
            yield item
            if item.state.terminal:
                return

    def wait(self, timeout_s: float | None = None, *, refresh_s: float = 2.0) -> TaskStatus:
        """Block until the terminal status; return it on success, raise on any other end.

        Raises :class:`TaskFailedError`, :class:`TaskCanceledError` or :class:`TaskTimeoutError`
        (also when ``timeout_s`` passes first). Every ``refresh_s`` without news, the request is re-sent
        (idempotent) to learn the state in case a status was lost on the way.
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            with self._cond:
                left = None if deadline is None else deadline - time.monotonic()
                if self._terminal is None and (left is None or left > 0):
                    self._cond.wait(refresh_s if left is None else min(refresh_s, left))
                terminal = self._terminal
            if terminal is not None:
                return self._result(terminal)
            if deadline is not None and time.monotonic() >= deadline:
                raise TaskTimeoutError(self.task_id, f"no terminal status within {timeout_s:g} s")
            self._refresh()

    def _refresh(self) -> None:
        try:
            ack = self._client._send(self.request)
        except QueryTimeoutError:
            return
        if ack.state.terminal:
            self._on_status(
                TaskStatus(
                    task_id=self.task_id,
                    robot_id=self.robot_id,
                    seq=0,
                    stamp_ms=now_ms(),
                    state=ack.state,
                    message=ack.reason,
                    progress_frac=1.0 if ack.state == TaskState.SUCCEEDED else 0.0,
                ),
                "",
            )

    def _result(self, status: TaskStatus) -> TaskStatus:
        if status.state == TaskState.SUCCEEDED:
            return status
        reason = status.message or status.state.value
        if status.state == TaskState.CANCELED:
            raise TaskCanceledError(self.task_id, reason)
        if status.state == TaskState.TIMED_OUT:
            raise TaskTimeoutError(self.task_id, reason)
        if status.state == TaskState.REJECTED:
            raise TaskRejectedError(self.task_id, reason)
        raise TaskFailedError(self.task_id, reason)

    def cancel(self, reason: str = "") -> TaskAck:
        """Ask the robot to cancel; the terminal status follows on the stream."""
        return self._client.cancel(self.robot_id, self.task_id, reason)

    def close(self) -> None:
        """Stop listening for statuses. Idempotent."""
        sub, self._sub = self._sub, None
        if sub is not None:
            sub.close()


class TaskClient:
    """Submits tasks to robots by id and tracks them. ``issuer`` names this node in requests."""

    def __init__(self, session: Session, issuer: str = "ncc", *, ack_timeout_s: float = 2.0) -> None:
        self._session = session
        self.issuer = keys.validate_id(issuer, "issuer id")
        self.ack_timeout_s = ack_timeout_s

    def new_task_id(self, params: TaskParams) -> str:
        """A fresh id, readable in logs: ``<kind-head>-<12 hex>``."""
        head = params.kind.split(".")[-1].replace("_", "")[:12]
        return f"{head}-{uuid.uuid4().hex[:12]}"

    def submit(
        self,
        robot_id: str,
        params: TaskParams,
        *,
        task_id: str | None = None,
        timeout_s: float = 600.0,
    ) -> TaskHandle:
        """Submit a task; return its handle once accepted. Raise :class:`TaskRejectedError` with the reason.

        Subscribes to the task's status stream before sending, so no status is missed.
        """
        request = TaskRequest(
            task_id=task_id or self.new_task_id(params),
            robot_id=robot_id,
            issuer=self.issuer,
            stamp_ms=now_ms(),
            timeout_s=timeout_s,
            params=params,
        )
        handle = TaskHandle(self, request)
        handle._sub = Subscription(
            self._session,
            keys.task_status(self._session.mission, robot_id, request.task_id),
            TaskStatus,
            handle._on_status,
        )
        try:
            ack = self._send(request)
        except BaseException:
            handle.close()
            raise
        handle.ack = ack
        if ack.state == TaskState.REJECTED:
            handle.close()
            raise TaskRejectedError(request.task_id, ack.reason or "rejected")
        if ack.state.terminal:
            handle._refresh()
        return handle

    def _send(self, command: TaskRequest | TaskCancel, robot_id: str | None = None) -> TaskAck:
        rid = robot_id or getattr(command, "robot_id", None)
        assert rid is not None
        acks = self._session.query(keys.tasks(self._session.mission, rid), command, TaskAck, self.ack_timeout_s)
        ack: TaskAck = acks[0]
        if ack.task_id != command.task_id:
            raise QueryTimeoutError(f"reply from {rid} was for task {ack.task_id}, not {command.task_id}")
        return ack

    def cancel(self, robot_id: str, task_id: str, reason: str = "") -> TaskAck:
        """Ask ``robot_id`` to cancel ``task_id``."""
        return self._send(TaskCancel(task_id=task_id, issuer=self.issuer, reason=reason), robot_id)

    def run(self, robot_id: str, params: TaskParams, *, timeout_s: float = 600.0) -> TaskStatus:
        """Submit and wait; the terminal status on success, else the matching TaskError."""
        with self.submit(robot_id, params, timeout_s=timeout_s) as handle:
            return handle.wait(timeout_s + 5.0)


_PARAMS: TypeAdapter[TaskParams] = TypeAdapter(TaskParams)


def parse_params(kind: str, values: Mapping[str, Any]) -> TaskParams:
    """Build task params from a kind and plain values (CLI / control panel); errors show the bad field."""
    try:
        result: TaskParams = _PARAMS.validate_python({"kind": kind, **values})
    except ValidationError as exc:
        raise ConfigError(f"task {kind}: {describe(exc)}") from exc
    return result
