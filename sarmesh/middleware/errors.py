"""The middleware's exceptions: the project-wide tree, re-exported where DESIGN.md says they live."""

from sarmesh.errors import (
    ConfigError,
    DecodeError,
    KeyGrammarError,
    MiddlewareError,
    QueryTimeoutError,
    SarmeshError,
    SessionError,
    TaskCanceledError,
    TaskError,
    TaskFailedError,
    TaskRejectedError,
    TaskTimeoutError,
)

__all__ = [
    "ConfigError",
    "DecodeError",
    "KeyGrammarError",
    "MiddlewareError",
    "QueryTimeoutError",
    "SarmeshError",
    "SessionError",
    "TaskCanceledError",
    "TaskError",
    "TaskFailedError",
    "TaskRejectedError",
    "TaskTimeoutError",
]
