"""Operator login for the NCC control panel: the operators file, password hashes, sessions, login throttling.

Passwords are stored as salted PBKDF2-HMAC-SHA256 (``pbkdf2_sha256$<iterations>$<salt b64>$<hash b64>``),
never in clear. The operators file is TOML::

    [[operator]]
    name = "alice"
    hash = "pbkdf2_sha256$600000$...$..."

Sessions are random 256-bit tokens held in memory only (a restarted NCC asks operators to log in again),
each with its own CSRF token and an absolute expiry. No network code here.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import logging
import os
import re
import secrets
import sqlite3
import threading
import time
import tomllib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sarmesh.errors import ConfigError

log = logging.getLogger(__name__)

#: OWASP's 2023 figure for PBKDF2-HMAC-SHA256.
DEFAULT_ITERATIONS = 600_000
#: Below this a hash is refused when loading: a file written by a test helper must never guard a real panel.
MIN_ITERATIONS = 1_000
_SCHEME = "pbkdf2_sha256"
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
MAX_PASSWORD_CHARS = 1024


def hash_password(password: str, *, iterations: int = DEFAULT_ITERATIONS, salt: bytes | None = None) -> str:
    """The stored form of ``password`` (a fresh 16-byte salt unless given)."""
    if not password:
        raise ConfigError("an operator password must not be empty")
    if len(password) > MAX_PASSWORD_CHARS:
        raise ConfigError(f"an operator password is at most {MAX_PASSWORD_CHARS} characters")
    if iterations < MIN_ITERATIONS:
        raise ConfigError(f"PBKDF2 iterations must be at least {MIN_ITERATIONS}, got {iterations}")
    salt = salt if salt is not None else os.urandom(16)
    digest = hashlib.pbkdf2_hmac("sha256", password.encode(), salt, iterations)
    b64 = base64.b64encode
    return f"{_SCHEME}${iterations}${b64(salt).decode()}${b64(digest).decode()}"


@dataclass(frozen=True)
class PasswordHash:
    """A parsed stored hash."""

    iterations: int
    salt: bytes
    digest: bytes

    @classmethod
    def parse(cls, text: str, where: str = "hash") -> PasswordHash:
        """Parse ``pbkdf2_sha256$<iter>$<salt>$<hash>``; raise ConfigError naming ``where``."""
        parts = text.split("$")
        if len(parts) != 4 or parts[0] != _SCHEME:
            raise ConfigError(f"{where}: not a '{_SCHEME}$<iterations>$<salt>$<hash>' string")
        try:
            iterations = int(parts[1])
            salt = base64.b64decode(parts[2], validate=True)
            digest = base64.b64decode(parts[3], validate=True)
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from exc
        if iterations < MIN_ITERATIONS or len(salt) < 8 or len(digest) != 32:
            raise ConfigError(f"{where}: need >= {MIN_ITERATIONS} iterations, >= 8 salt bytes and a 32-byte hash")
        return cls(iterations, salt, digest)

    def verify(self, password: str) -> bool:
        """Whether ``password`` matches (constant-time comparison)."""
        if len(password) > MAX_PASSWORD_CHARS:
            return False
        got = hashlib.pbkdf2_hmac("sha256", password.encode(), self.salt, self.iterations)
        return hmac.compare_digest(got, self.digest)


class Operators:
    """The operators file, loaded once: name → hash."""

    def __init__(self, hashes: dict[str, PasswordHash], path: Path | None = None) -> None:
        if not hashes:
            raise ConfigError(f"operators file {path or ''}: no operator in it (add one: sarmesh ncc operator add)")
        self._hashes = dict(hashes)
        self.path = path
        # Checked when a name is unknown, so a wrong name costs as long as a wrong password.
        self._dummy = PasswordHash(max(h.iterations for h in hashes.values()), b"sarmesh-dummy-salt", bytes(32))

    @classmethod
    def load(cls, path: Path) -> Operators:
        """Read and validate the operators file; every problem is a ConfigError naming the file."""
        try:
            with path.open("rb") as fh:
                data = tomllib.load(fh)
        except FileNotFoundError as exc:
            raise ConfigError(
                f"operators file {path} does not exist; create it with: sarmesh ncc operator add NAME --file {path}"
            ) from exc
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"operators file {path}: {exc}") from exc
        return cls(parse_operators(data, str(path)), path)

    def verify(self, name: str, password: str) -> bool:
        """Whether ``name`` is an operator and ``password`` is theirs. Costs one hash either way."""
        h = self._hashes.get(name)
        if h is None:
            self._dummy.verify(password)
            return False
        return h.verify(password)

    def names(self) -> list[str]:
        """Operator names, sorted."""
        return sorted(self._hashes)


def parse_operators(data: dict[str, object], where: str) -> dict[str, PasswordHash]:
    """``{"operator": [{"name", "hash"}, ...]}`` → name → hash; raise ConfigError on anything else."""
    extra = set(data) - {"operator"}
    if extra:
        raise ConfigError(f"operators file {where}: unknown keys {sorted(extra)} (only [[operator]] tables)")
    rows = data.get("operator", [])
    if not isinstance(rows, list):
        raise ConfigError(f"operators file {where}: 'operator' must be an array of tables ([[operator]])")
    out: dict[str, PasswordHash] = {}
    for i, row in enumerate(rows):
        here = f"operators file {where}, operator #{i + 1}"
        if not isinstance(row, dict) or set(row) != {"name", "hash"}:
            raise ConfigError(f"{here}: needs exactly 'name' and 'hash'")
        name, text = row["name"], row["hash"]
        if not isinstance(name, str) or not NAME_RE.fullmatch(name):
            raise ConfigError(f"{here}: name {name!r} is not 1-64 of [A-Za-z0-9_.-] starting alphanumeric")
        if name in out:
            raise ConfigError(f"{here}: operator {name!r} appears twice")
        if not isinstance(text, str):
            raise ConfigError(f"{here}: hash must be a string")
        out[name] = PasswordHash.parse(text, here)
    return out


def add_operator(path: Path, name: str, password: str, *, iterations: int = DEFAULT_ITERATIONS) -> bool:
    """Add ``name`` to the operators file (or replace their password); returns whether they were new.

    The file is rewritten atomically with mode 0600.
    """
    if not NAME_RE.fullmatch(name):
        raise ConfigError(f"operator name {name!r} is not 1-64 of [A-Za-z0-9_.-] starting alphanumeric")
    rows: dict[str, str] = {}
    if path.exists():
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"operators file {path}: {exc}") from exc
        parse_operators(data, str(path))  # refuse to rewrite a file we would not load
        for row in data.get("operator", []):
            rows[row["name"]] = row["hash"]
    new = name not in rows
    rows[name] = hash_password(password, iterations=iterations)
    text = "# sarmesh NCC control panel operators (PBKDF2-SHA256). Manage with: sarmesh ncc operator add\n"
    for n, h in rows.items():
        text += f'\n[[operator]]\nname = "{n}"\nhash = "{h}"\n'
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"cannot write operators file {path}: {exc}") from exc
    return new


@dataclass(frozen=True)
class OperatorSession:
    """One logged-in operator: cookie token, CSRF token, expiry (monotonic seconds)."""

    token: str
    operator: str
    csrf: str
    expires_monotonic_s: float
    expires_wall_ms: int


class SessionTable:
    """Operator sessions (thread-safe). Oldest are evicted beyond ``max_sessions``.

    With ``db_path`` (the mission database, whose schema has ``panel_sessions``) sessions outlive the NCC
    process: an NCC killed and restarted keeps its operators logged in, so the E-STOP button on a page they
    already have open still works. The database holds the cookie token's SHA-256 only (a copy of the file
    gives no session); the CSRF token is kept as it is, being no secret without the cookie.
    """

    def __init__(
        self,
        ttl_s: float,
        max_sessions: int = 256,
        db_path: Path | None = None,
        accept: Callable[[str], bool] | None = None,
    ) -> None:
        self.ttl_s = ttl_s
        self._max = max_sessions
        self._lock = threading.Lock()
        self._sessions: dict[str, OperatorSession] = {}
        # A stored session is taken back only for an operator the (possibly edited) operators file still has.
        self._accept = accept or (lambda name: True)
        self._db: sqlite3.Connection | None = None
        if db_path is not None:
            try:
                # Its own connection: the mission store's belongs to the NCC's state thread.
                self._db = sqlite3.connect(str(db_path), isolation_level=None, check_same_thread=False)
                self._db.execute("PRAGMA busy_timeout=5000")
                self._db.execute("DELETE FROM panel_sessions WHERE expires_ms <= ?", (_now_ms(),))
            except sqlite3.Error as exc:
                raise ConfigError(f"operator sessions in {db_path}: {exc}") from exc

    def create(self, operator: str) -> OperatorSession:
        """A new session for ``operator``."""
        now = time.monotonic()
        s = OperatorSession(
            token=secrets.token_urlsafe(32),
            operator=operator,
            csrf=secrets.token_urlsafe(32),
            expires_monotonic_s=now + self.ttl_s,
            expires_wall_ms=int((time.time() + self.ttl_s) * 1000),
        )
        with self._lock:
            self._purge(now)
            while len(self._sessions) >= self._max:
                self._forget(next(iter(self._sessions)))
            self._sessions[s.token] = s
            self._write(
                "INSERT OR REPLACE INTO panel_sessions VALUES (?, ?, ?, ?)",
                (_digest(s.token), operator, s.csrf, s.expires_wall_ms),
            )
        return s

    def get(self, token: str | None) -> OperatorSession | None:
        """The live session for a cookie token, or None (unknown or expired)."""
        if not token:
            return None
        with self._lock:
            s = self._sessions.get(token) or self._restore(token)
            if s is None:
                return None
            if time.monotonic() >= s.expires_monotonic_s:
                self._forget(token)
                return None
            return s

    def drop(self, token: str) -> None:
        """Log out."""
        with self._lock:
            self._forget(token)

    def close(self) -> None:
        """Close the database connection (sessions stay stored for the next NCC). Idempotent."""
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None

    def _restore(self, token: str) -> OperatorSession | None:
        if self._db is None:
            return None
        try:
            row = self._db.execute(
                "SELECT operator, csrf, expires_ms FROM panel_sessions WHERE token_sha256 = ?", (_digest(token),)
            ).fetchone()
        except sqlite3.Error as exc:
            log.warning("operator sessions: cannot read the database: %s", exc)
            return None
        if row is None:
            return None
        operator, csrf, expires_ms = str(row[0]), str(row[1]), int(row[2])
        left_s = (expires_ms - _now_ms()) / 1000.0
        if left_s <= 0 or not self._accept(operator):
            self._write("DELETE FROM panel_sessions WHERE token_sha256 = ?", (_digest(token),))
            return None
        s = OperatorSession(token, operator, csrf, time.monotonic() + left_s, expires_ms)
        self._sessions[token] = s
        return s

    def _forget(self, token: str) -> None:
        self._sessions.pop(token, None)
        self._write("DELETE FROM panel_sessions WHERE token_sha256 = ?", (_digest(token),))

    def _write(self, sql: str, args: tuple[object, ...]) -> None:
        if self._db is None:
            return
        try:
            self._db.execute(sql, args)
        except sqlite3.Error as exc:
            # The session still works in this process; it would only not survive a restart.
            log.warning("operator sessions: cannot write the database: %s", exc)

    def _purge(self, now: float) -> None:
        for t in [t for t, s in self._sessions.items() if now >= s.expires_monotonic_s]:
            self._forget(t)


def _digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def _now_ms() -> int:
    return time.time_ns() // 1_000_000


class LoginThrottle:
    """Refuses logins for a key (client address, operator name) after ``max_failures`` in ``window_s``."""

    def __init__(self, max_failures: int, window_s: float) -> None:
        self.max_failures = max_failures
        self.window_s = window_s
        self._lock = threading.Lock()
        self._fails: dict[str, deque[float]] = {}

    def retry_after(self, *keys: str) -> float:
        """Seconds until any of ``keys`` may try again; 0 when allowed."""
        now = time.monotonic()
        wait = 0.0
        with self._lock:
            for k in keys:
                q = self._fails.get(k)
                if q is None:
                    continue
                while q and now - q[0] >= self.window_s:
                    q.popleft()
                if len(q) >= self.max_failures:
                    wait = max(wait, self.window_s - (now - q[0]))
                if not q:
                    del self._fails[k]
        return wait

    def failed(self, *keys: str) -> None:
        """Record one failed login for each key."""
        now = time.monotonic()
        with self._lock:
            if len(self._fails) > 10_000:  # a spray of names: forget the oldest rather than grow without bound
                self._fails.clear()
            for k in keys:
                self._fails.setdefault(k, deque()).append(now)

    def succeeded(self, *keys: str) -> None:
        """Forget the failures of ``keys``."""
        with self._lock:
            for k in keys:
                self._fails.pop(k, None)
