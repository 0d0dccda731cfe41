"""Drop counters: every payload the middleware refuses is counted by reason and logged (rate-limited)."""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter

log = logging.getLogger("sarmesh.drops")


class DropStats:
    """Thread-safe counts of dropped inputs, keyed by ``(where, reason)``."""

    def __init__(self, log_interval_s: float = 5.0) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[tuple[str, str]] = Counter()
        self._last_log: dict[tuple[str, str], float] = {}
        self._interval = log_interval_s

    def drop(self, where: str, reason: str, detail: str = "") -> None:
        """Count one dropped input and log it, at most once per interval per (where, reason)."""
        key = (where, reason)
        now = time.monotonic()
        with self._lock:
            self._counts[key] += 1
            n = self._counts[key]
            last = self._last_log.get(key)
            due = last is None or now - last >= self._interval
            if due:
                self._last_log[key] = now
        if due:
            log.warning("dropped input on %s (%s, %d so far): %s", where, reason, n, detail[:300])

    def total(self, where: str | None = None) -> int:
        """Dropped inputs in all, or on one ``where``."""
        with self._lock:
            return sum(n for (w, _), n in self._counts.items() if where is None or w == where)

    def snapshot(self) -> dict[str, int]:
        """``"where: reason" → count`` for reports."""
        with self._lock:
            return {f"{w}: {r}": n for (w, r), n in sorted(self._counts.items())}


#: Process-wide counters; components may also keep their own.
DROPS = DropStats()
