"""Explicit lifetimes: everything that holds a session, a socket, a thread or a file ends with ``close()``."""

from __future__ import annotations

from types import TracebackType
from typing import Self


class Closing:
    """A ``with`` block closes it. Subclasses define ``close()`` (idempotent, as the style asks); list this
    base last, so a ``close`` from any other base comes first."""

    def close(self) -> None:
        raise NotImplementedError(f"{type(self).__name__} must define close()")

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
