"""The RMP simulator as a separate process on a free loopback port, driven through its console."""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
from typing import IO, Any


class SimProcess:
    """``python -m sarmesh.agents.segway.sim --port 0 --console``; every reply is one JSON line."""

    def __init__(self, *args: str, port: int = 0) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sarmesh.agents.segway.sim", "--port", str(port), "--console", *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        self._lines: queue.Queue[str] = queue.Queue()
        assert self.proc.stdout is not None
        threading.Thread(target=self._pump, args=(self.proc.stdout,), name="sim-stdout", daemon=True).start()
        try:
            hello = json.loads(self._lines.get(timeout=20.0))
        except queue.Empty:
            self.close()
            raise RuntimeError("simulator did not start") from None
        self.port: int = hello["port"]
        self.host: str = hello["host"]

    def _pump(self, stream: IO[str]) -> None:
        for line in stream:
            self._lines.put(line)

    def url(self, *channels: str) -> str:
        return f"socketcand://{self.host}:{self.port}/{','.join(channels or ('can0', 'can1'))}"

    def control(self, line: str) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        reply: dict[str, Any] = json.loads(self._lines.get(timeout=10.0))
        assert reply.get("ok"), reply
        return reply

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        for stream in (self.proc.stdin, self.proc.stdout):
            if stream is not None:
                stream.close()
