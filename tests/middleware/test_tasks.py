"""TaskServer and TaskClient over two real Zenoh sessions: the whole lifecycle, cancel, reject, dedupe."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest

from sarmesh.errors import (
    DecodeError,
    QueryTimeoutError,
    TaskCanceledError,
    TaskFailedError,
    TaskRejectedError,
    TaskTimeoutError,
)
from sarmesh.middleware import keys
from sarmesh.middleware.session import Session
from sarmesh.middleware.stats import DROPS
from sarmesh.middleware.tasks import ConcurrencyPolicy, TaskClient, TaskContext, TaskKind, TaskServer, parse_params
from sarmesh.schemas import GotoParams, TaskAck, TaskState
from sarmesh.schemas.tasks import LandParams, TakeoffParams
from tests.conftest import wait_routed

ROBOT = "bot-1"


class Script:
    """Handlers whose progress the test controls through events."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.started = threading.Event()
        self.runs = 0

    def goto(self, ctx: TaskContext) -> None:
        self.runs += 1
        self.started.set()
        ctx.feedback(0.5, "half way")
        while not self.release.wait(0.01):
            ctx.check()
        ctx.feedback(1.0, "there")

    def fail(self, ctx: TaskContext) -> None:
        raise TaskFailedError(ctx.task_id, "motor fault")

    def crash(self, ctx: TaskContext) -> None:
        raise RuntimeError("bug in backend")

    def stubborn(self, ctx: TaskContext) -> None:
        self.started.set()
        self.release.wait(10.0)  # ignores cancellation on purpose


@pytest.fixture
def rig(session_pair: tuple[Session, Session]) -> Iterator[tuple[TaskClient, TaskServer, Script]]:
    observer, robot = session_pair
    script = Script()

    def no_far_goals(req: object) -> str | None:
        p = req.params  # type: ignore[attr-defined]
        return "too far" if isinstance(p, GotoParams) and p.x_m > 100 else None

    server = TaskServer(
        robot,
        ROBOT,
        {
            "locomotion.goto": TaskKind(script.goto, no_far_goals, policy=ConcurrencyPolicy.REJECT),
            "flight.takeoff": TaskKind(script.fail, group="air"),
            "flight.land": TaskKind(script.crash, group="land"),
            "flight.return_home": TaskKind(script.stubborn, group="rth", policy=ConcurrencyPolicy.PREEMPT),
        },
        stop_grace_s=0.3,
    )
    wait_routed(observer, robot)
    client = TaskClient(observer, issuer="test")
    try:
        yield client, server, script
    finally:
        script.release.set()
        server.close()


def test_lifecycle_accepted_feedback_exactly_one_terminal(rig: tuple[TaskClient, TaskServer, Script]) -> None:
    client, _, script = rig
    with client.submit(ROBOT, GotoParams(x_m=1, y_m=2), timeout_s=10) as h:
        assert h.ack is not None and h.ack.accepted and h.ack.state == TaskState.ACCEPTED
        assert script.started.wait(5)
        script.release.set()
        final = h.wait(5)
        states = [s.state for s in h.statuses(0.5)]
    assert final.state == TaskState.SUCCEEDED and final.progress_frac == 1.0
    assert states[0] == TaskState.ACCEPTED
    assert TaskState.RUNNING in states
    assert [s for s in states if s.terminal] == [TaskState.SUCCEEDED]
    assert states[-1] == TaskState.SUCCEEDED


def test_rejection_carries_the_validator_reason(rig: tuple[TaskClient, TaskServer, Script]) -> None:
    client, _, _ = rig
    with pytest.raises(TaskRejectedError, match="too far"):
        client.submit(ROBOT, GotoParams(x_m=500, y_m=0))


def test_unsupported_kind_is_rejected(rig: tuple[TaskClient, TaskServer, Script]) -> None:
    client, _, _ = rig
    with pytest.raises(TaskRejectedError, match="does not support task kind 'survey.area'"):
        client.submit(
            ROBOT,
            parse_params("survey.area", {"sweep_width_m": 1.0, "polygon": {"vertices_m": [[0, 0], [1, 0], [0, 1]]}}),
        )


def test_cancel_ends_canceled(rig: tuple[TaskClient, TaskServer, Script]) -> None:
    client, server, script = rig
    with client.submit(ROBOT, GotoParams(x_m=1, y_m=2), timeout_s=10) as h:
        assert script.started.wait(5)
        ack = h.cancel("operator changed plan")
        assert ack.accepted
        with pytest.raises(TaskCanceledError, match="operator changed plan"):
            h.wait(5)
    assert server.state_of(h.task_id) == TaskState.CANCELED
    again = client.cancel(ROBOT, h.task_id)
    assert not again.accepted and "already canceled" in again.reason


def test_cancel_unknown_task(rig: tuple[TaskClient, TaskServer, Script]) -> None:
    client, _, _ = rig
    ack = client.cancel(ROBOT, "nope-1")
    assert not ack.accepted and "unknown task" in ack.reason


def test_duplicate_task_id_is_idempotent(rig: tuple[TaskClient, TaskServer, Script]) -> None:
    client, _, script = rig
    params = GotoParams(x_m=1, y_m=2)
    with client.submit(ROBOT, params, task_id="dup-1", timeout_s=10) as first:
        assert script.started.wait(5)
        with client.submit(ROBOT, params, task_id="dup-1", timeout_s=10) as second:
            assert second.ack is not None and second.ack.duplicate
            script.release.set()
            first.wait(5)
    assert script.runs == 1
    with pytest.raises(TaskRejectedError, match="other parameters"):
        client.submit(ROBOT, GotoParams(x_m=9, y_m=9), task_id="dup-1")


def test_busy_group_rejects_under_reject_policy(rig: tuple[TaskClient, TaskServer, Script]) -> None:
    client, _, script = rig
    with client.submit(ROBOT, GotoParams(x_m=1, y_m=2), timeout_s=10) as h:
        assert script.started.wait(5)
        with pytest.raises(TaskRejectedError, match=f"busy with task {h.task_id}"):
            client.submit(ROBOT, GotoParams(x_m=3, y_m=4))
        script.release.set()
        h.wait(5)


def test_failure_and_crash_end_failed_with_reason(rig: tuple[TaskClient, TaskServer, Script]) -> None:
    client, _, _ = rig
    with client.submit(ROBOT, TakeoffParams(altitude_m=10)) as h, pytest.raises(TaskFailedError, match="motor fault"):
        h.wait(5)
    with client.submit(ROBOT, LandParams()) as h, pytest.raises(TaskFailedError, match="RuntimeError: bug"):
        h.wait(5)


def test_timeout_ends_timed_out(rig: tuple[TaskClient, TaskServer, Script]) -> None:
    client, _, script = rig
    with client.submit(ROBOT, GotoParams(x_m=1, y_m=2), timeout_s=0.3) as h:
        with pytest.raises(TaskTimeoutError, match="timed out after 0.3 s"):
            h.wait(5)
        assert [s.state for s in h.statuses(0.2) if s.state.terminal] == [TaskState.TIMED_OUT]
    assert script.runs == 1


def test_unresponsive_handler_still_gets_one_terminal(rig: tuple[TaskClient, TaskServer, Script]) -> None:
    client, _, script = rig
    from sarmesh.schemas.tasks import ReturnHomeParams

    with client.submit(ROBOT, ReturnHomeParams(), timeout_s=10) as h:
        assert script.started.wait(5)
        h.cancel("stop")
        with pytest.raises(TaskCanceledError, match="unresponsive"):
            h.wait(5)
        script.release.set()
        terminals = [s.state for s in h.statuses(0.5) if s.state.terminal]
    assert terminals == [TaskState.CANCELED]


def test_preempt_policy_cancels_the_running_task(rig: tuple[TaskClient, TaskServer, Script]) -> None:
    client, _, script = rig
    from sarmesh.schemas.tasks import ReturnHomeParams

    with client.submit(ROBOT, ReturnHomeParams(), timeout_s=10) as first:
        assert script.started.wait(5)
        with client.submit(ROBOT, ReturnHomeParams(), timeout_s=10) as second:
            with pytest.raises(TaskCanceledError, match=f"preempted by task {second.task_id}"):
                first.wait(5)
            script.release.set()
            second.wait(5)


def test_preempting_submit_is_acked_at_once_and_runs_after_the_old_task_ended(
    session_pair: tuple[Session, Session],
) -> None:
    """A handler slow to stop must not hold up the preempting submit's ack (the client's ack timeout is
    far shorter than the stop grace here), and the new task acts only after the old one has ended."""
    observer, robot = session_pair
    release, first_started = threading.Event(), threading.Event()
    order: list[str] = []

    def slow_to_stop(ctx: TaskContext) -> None:
        if not first_started.is_set():
            first_started.set()
            release.wait(30.0)  # ignores cancellation until the test lets go
            order.append("old ended")
            return
        order.append("new running")

    kinds = {"survey.area": TaskKind(slow_to_stop, group="motion", policy=ConcurrencyPolicy.PREEMPT)}
    server = TaskServer(robot, ROBOT, kinds, stop_grace_s=30.0)
    try:
        wait_routed(observer, robot)
        client = TaskClient(observer, issuer="test", ack_timeout_s=2.0)
        from sarmesh.schemas.geometry import Polygon
        from sarmesh.schemas.tasks import SurveyParams

        area = SurveyParams(polygon=Polygon(vertices_m=((0, 0), (1, 0), (1, 1))), sweep_width_m=1.0)
        with client.submit(ROBOT, area, timeout_s=60) as first:
            assert first_started.wait(5)
            with client.submit(ROBOT, area, timeout_s=60) as second:
                assert second.ack is not None and second.ack.accepted  # acked while the old handler runs on
                assert order == []
                release.set()
                with pytest.raises(TaskCanceledError, match="preempted"):
                    first.wait(10)
                assert second.wait(10).state == TaskState.SUCCEEDED
                states = [s.state for s in second.statuses(0.2)]
        assert order == ["old ended", "new running"]
        assert states[0] == TaskState.ACCEPTED and states[-1] == TaskState.SUCCEEDED
    finally:
        release.set()
        server.close()


def test_garbage_queries_are_answered_with_an_error_and_counted(
    session_pair: tuple[Session, Session], rig: tuple[TaskClient, TaskServer, Script]
) -> None:
    observer, _ = session_pair
    key = keys.tasks(observer.mission, ROBOT)
    before = DROPS.total(key)
    for junk in (b"\x00\x01garbage", b"\x81\xa2op\xa6launch", b""):
        replies = list(observer.zenoh.get(key, payload=junk, timeout=2.0))
        assert len(replies) == 1 and replies[0].err is not None
    assert DROPS.total(key) >= before + 3
    with pytest.raises(QueryTimeoutError):
        observer.query(key, None, TaskAck, 2.0)
    client, _, script = rig
    with client.submit(ROBOT, GotoParams(x_m=1, y_m=1)) as h:  # still serving
        script.release.set()
        h.wait(5)


def test_request_for_another_robot_is_rejected(rig: tuple[TaskClient, TaskServer, Script]) -> None:
    client, server, _ = rig
    from sarmesh.schemas import TaskRequest
    from sarmesh.schemas.codec import encode

    req = TaskRequest(
        task_id="x-1", robot_id="bot-2", issuer="t", stamp_ms=0, timeout_s=1, params=GotoParams(x_m=0, y_m=0)
    )
    replies = list(
        client._session.zenoh.get(keys.tasks(client._session.mission, ROBOT), payload=encode(req), timeout=2.0)
    )
    from sarmesh.schemas.codec import decode

    assert replies[0].ok is not None
    ack = decode(TaskAck, replies[0].ok.payload.to_bytes())
    assert not ack.accepted and "addressed to 'bot-2'" in ack.reason
    assert server.state_of("x-1") is None


def test_parse_params_errors_show_field() -> None:
    from sarmesh.errors import ConfigError

    with pytest.raises(ConfigError, match="x_m"):
        parse_params("locomotion.goto", {"y_m": 1})
    with pytest.raises(ConfigError, match="kind"):
        parse_params("teleport", {})
    assert isinstance(DecodeError("k", "r"), Exception)
