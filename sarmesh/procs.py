"""Child processes with explicit lifetimes (demo and multi-process tests) and free loopback ports."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Self

from sarmesh.errors import SarmeshError
from sarmesh.lifetime import Closing


def _ephemeral_range() -> tuple[int, int]:
    try:
        lo, hi = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()
        return int(lo), int(hi)
    except (OSError, ValueError):
        return 32768, 60999  # Linux's default


def _port_pool() -> range:
    # Ports the kernel hands out for outgoing connections (and for bind to port 0) can be taken by any
    # process's connect() between our check and the child's listen: a CI run lost a test that way. So
    # ports come from outside the ephemeral range, where only an explicit bind can take them.
    lo, hi = _ephemeral_range()
    if lo - 1024 >= 4096:
        return range(max(1024, lo - 12000), lo)
    return range(hi + 1, 65536)


_POOL = _port_pool()
_issued: set[int] = set()
_cursor = os.getpid() * 7919  # parallel runs start far apart in the pool
_port_lock = threading.Lock()


def _bindable(port: int) -> bool:
    for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return False
    return True


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1, free for TCP and UDP right now, never handed out before by this process, and
    outside the kernel's ephemeral range (``kind`` is kept for callers that say which they need)."""
    global _cursor
    del kind
    with _port_lock:
        for _ in range(len(_POOL)):
            port = _POOL[_cursor % len(_POOL)]
            _cursor += 1
            if port not in _issued and _bindable(port):
                _issued.add(port)
                return port
    raise SarmeshError(f"no free loopback port in {_POOL.start}-{_POOL.stop - 1}")


def endpoint(port: int) -> str:
    """The Zenoh loopback TCP endpoint for ``port``."""
    return f"tcp/127.0.0.1:{port}"


class Child:
    """One ``python -m <module> ...`` child (``sarmesh`` by default) in its own process group; output is
    collected and searchable. A context manager; ``stop()`` may be called twice."""

    def __init__(
        self,
        name: str,
        argv: Sequence[str],
        env: dict[str, str] | None = None,
        *,
        module: str = "sarmesh",
        cwd: str | Path | None = None,
        prefix: Sequence[str] = (),
    ) -> None:
        self.name = name
        # ``prefix`` wraps the command, e.g. ``ip netns exec <ns>`` (which execs, keeping the pid).
        self.argv = [*prefix, sys.executable, "-m", module, *argv]
        self.lines: list[str] = []
        self._cond = threading.Condition()
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.proc = subprocess.Popen(
            self.argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=full_env,
            cwd=cwd,
            start_new_session=True,
        )
        self._reader = threading.Thread(target=self._read, args=(self.proc.stdout,), name=f"child-{name}", daemon=True)
        self._reader.start()

    def _read(self, stream: IO[str] | None) -> None:
        if stream is None:
            return
        for line in stream:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_for(self, text: str, timeout_s: float = 20.0) -> str:
        """Block until a line containing ``text`` appears; raise with the output so far if it does not."""
        deadline = time.monotonic() + timeout_s
        seen = 0
        with self._cond:
            while True:
                for line in self.lines[seen:]:
                    if text in line:
                        return line
                seen = len(self.lines)
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._reader.is_alive()):
                    tail = "\n".join(self.lines[-30:])
                    raise SarmeshError(f"{self.name}: no line with {text!r} (exit {self.proc.poll()}):\n{tail}")
                self._cond.wait(min(left, 0.5))

    def output(self) -> str:
        """Everything the child printed so far."""
        with self._cond:
            return "\n".join(self.lines)

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to the child's whole process group."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    @property
    def pid(self) -> int:
        """The child's process id (also its process group id)."""
        return self.proc.pid

    def stop(self, timeout_s: float = 5.0) -> int:
        """Resume if frozen, SIGTERM, then SIGKILL after ``timeout_s``; return the exit code. Idempotent."""
        if self.proc.poll() is None:
            self.kill(signal.SIGCONT)
            self.kill(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.kill(signal.SIGKILL)
                self.proc.wait(timeout_s)
        self._reader.join(timeout=2.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return self.proc.returncode

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


class ProcessGroup(Closing):
    """Children that all stop when the group closes, plus a temp directory for their config files."""

    def __init__(self) -> None:
        self.children: list[Child] = []
        self._tmp = tempfile.TemporaryDirectory(prefix="sarmesh-")
        self.dir = Path(self._tmp.name)

    def write(self, name: str, text: str) -> Path:
        """Write a file (e.g. a TOML config) into the group's directory."""
        path = self.dir / name
        path.write_text(text)
        return path

    def start(
        self, name: str, argv: Sequence[str], env: dict[str, str] | None = None, prefix: Sequence[str] = ()
    ) -> Child:
        """Start ``python -m sarmesh <argv>`` (wrapped by ``prefix`` if given)."""
        child = Child(name, argv, env, prefix=prefix)
        self.children.append(child)
        return child

    def close(self) -> None:
        """Stop every child, then remove the directory. Idempotent."""
        for child in reversed(self.children):
            child.stop()
        self.children.clear()
        self._tmp.cleanup()


def ncc_toml(
    mission: str, listen: str, db: str, *, area: str = "area.map", cell_size_m: float = 1.0, extra: str = ""
) -> str:
    """A minimal NCC config: router on one loopback endpoint, multicast off, a 2 s lease, quick re-joins and
    map flushes, the store at ``db``; ``extra`` is appended TOML (``[panel]``, ``[ncc]`` keys must not repeat)."""
    return (
        f'[mission]\nid = "{mission}"\narea = "{area}"\ncell_size_m = {cell_size_m}\n\n'
        f'[zenoh]\nmode = "router"\nlisten = ["{listen}"]\nmulticast = false\nlease_ms = 2000\nretry_max_ms = 300\n\n'
        f'[store]\npath = "{db}"\nsynchronous = "NORMAL"\n\n'
        f"[ncc]\njoin_wait_s = 1.0\nmap_flush_s = 0.1\n\n{extra}"
    )


def agent_toml(
    mission: str,
    robot_id: str,
    listen: str,
    connect: Sequence[str],
    *,
    robot_type: str = "kinematic",
    backend: str,
    lease_ms: int = 3000,
    extra: str = "",
) -> str:
    """A minimal agent config: router on one loopback endpoint, multicast off; ``extra`` is appended TOML."""
    conn = ", ".join(f'"{c}"' for c in connect)
    return (
        f'[mission]\nid = "{mission}"\n\n'
        f'[zenoh]\nmode = "router"\nlisten = ["{listen}"]\nconnect = [{conn}]\nmulticast = false\n'
        f"lease_ms = {lease_ms}\n\n"
        f'[robot]\nid = "{robot_id}"\ntype = "{robot_type}"\nbackend = "{backend}"\n{extra}'
    )
