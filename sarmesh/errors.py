"""The one exception tree of sarmesh.

Every layer raises a subclass of :class:`SarmeshError`. Lower-layer exceptions (zenoh, python-can,
pymavlink, OpenCV, pydantic) are translated at the boundary with ``raise ... from`` so the cause is
kept. Failures are never reported as ``False`` or ``None``.
"""

from __future__ import annotations


class SarmeshError(Exception):
    """Root of every error sarmesh raises on purpose."""


class ConfigError(SarmeshError):
    """A configuration file, section or override is malformed or inconsistent."""


class KeyGrammarError(SarmeshError, ValueError):
    """A key expression or one of its parts (mission id, robot id, ...) is invalid."""


class DecodeError(SarmeshError):
    """A payload could not be decoded or validated; carries the key and the reason."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"cannot decode payload on {key!r}: {reason}")
        self.key = key
        self.reason = reason


class BackendError(SarmeshError):
    """Something went wrong choosing or loading a hardware backend."""


class UnknownBackendError(BackendError):
    """No backend is registered for the URL's scheme."""


class BackendLoadError(BackendError):
    """A backend is registered but its module or dependency failed to import."""


class LinkError(SarmeshError):
    """A hardware or network link failed (bus-off, serial gone, socket closed, ...)."""


class LinkTimeoutError(LinkError, TimeoutError):
    """A link did not answer within the allowed time."""


class ProtocolError(SarmeshError):
    """A peer spoke the protocol wrongly (malformed frame or packet, unexpected reply)."""


class CommandRejectedError(SarmeshError):
    """A device or robot refused a command; the reason is in the message."""


class MiddlewareError(SarmeshError):
    """A Zenoh session, declaration or query failed."""


class SessionError(MiddlewareError):
    """A Zenoh session could not be opened or was used after close."""


class QueryTimeoutError(MiddlewareError, TimeoutError):
    """A query got no reply in time."""


class TaskError(SarmeshError):
    """A task was rejected, failed, canceled or timed out (see the subclasses)."""

    def __init__(self, task_id: str, reason: str) -> None:
        super().__init__(f"task {task_id}: {reason}")
        self.task_id = task_id
        self.reason = reason


class TaskRejectedError(TaskError):
    """The robot rejected the task; ``reason`` says why."""


class TaskFailedError(TaskError):
    """The task ended in ``failed``."""


class TaskCanceledError(TaskError):
    """The task ended in ``canceled``."""


class TaskTimeoutError(TaskError, TimeoutError):
    """The task ended in ``timed_out`` or the client gave up waiting."""


class PlanningError(SarmeshError):
    """A planner could not produce a plan (no free cell, no capable robot, ...)."""


class VisionError(SarmeshError):
    """Images or calibration were unusable for the vision pipeline."""


class StoreError(SarmeshError):
    """The mission store failed to read or write."""
