"""A test node in its own process: ``python -m tests.security.node '<json plan>'``.

The plan: ``zenoh`` (a ZenohConfig dict), ``mission``, optional ``robot`` (declares its liveliness
token and does the hello/ack handshake on its own keys), ``subscribe`` (keys whose samples are printed
as ``got <key> <payload>``), ``puts`` (``[key, payload]`` sent in order once linked, then ``sent``),
``repeat_s`` (keep re-sending the puts this long), ``tries`` (hello attempts, default 40),
``root_ca_only`` (TLS with the CA file and no client certificate; bypasses TlsConfig, which requires one).
Prints ``open`` or ``refused <error>`` (exit 3), ``linked`` or ``no link`` (exit 4), then waits for SIGTERM.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from typing import Any

import zenoh

from sarmesh.errors import SessionError
from sarmesh.middleware import keys
from sarmesh.middleware.config import ZenohConfig
from sarmesh.middleware.session import build_zenoh_config, open_session

HELLO = b"hello"


def _open(plan: dict[str, Any]) -> tuple[zenoh.Session, Any]:
    cfg = ZenohConfig.model_validate(plan["zenoh"])
    if plan.get("root_ca_only"):
        zc = build_zenoh_config(cfg)
        zc.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": plan["root_ca_only"]}))
        try:
            z = zenoh.open(zc)
        except Exception as exc:
            raise SessionError(str(exc)) from exc
        return z, z
    s = open_session(cfg, plan["mission"])
    return s.zenoh, s


def main() -> int:
    plan = json.loads(sys.argv[1])
    # Every thread (Zenoh's inherit the mask) blocks SIGTERM and one thread takes it with sigwait. A
    # Python handler would run only when the main thread runs bytecode: a process signal delivered to a
    # Zenoh thread leaves a main thread blocked in Event.wait() asleep until SIGKILL.
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    stop = threading.Event()

    def take_sigterm() -> None:
        signal.sigwait({signal.SIGTERM})
        stop.set()

    threading.Thread(target=take_sigterm, name="sigterm", daemon=True).start()
    try:
        z, owner = _open(plan)
    except SessionError as exc:
        print(f"refused {exc}", flush=True)
        return 3
    print("open", flush=True)
    held: list[Any] = []
    try:
        for key in plan.get("subscribe", ()):
            held.append(
                z.declare_subscriber(key, lambda s: print(f"got {s.key_expr} {s.payload.to_string()}", flush=True))
            )
        robot = plan.get("robot")
        if robot:
            mission = plan["mission"]
            acked = threading.Event()
            held.append(z.declare_subscriber(keys.detection_acks(mission, robot), lambda s: acked.set()))
            held.append(z.liveliness().declare_token(keys.alive(mission, robot)))
            # Declarations can reach a router before its route to us is computed, so only data that
            # came back proves the path: repeat the hello (capped backoff) until the NCC's ack arrives.
            wait = 0.05
            for _ in range(int(plan.get("tries", 40))):
                z.put(keys.telemetry(mission, robot), HELLO)
                if acked.wait(wait) or stop.is_set():
                    break
                wait = min(wait * 2, 0.5)
            if not acked.is_set():
                print("no link", flush=True)
                return 4
            print("linked", flush=True)
        for key, payload in plan.get("puts", ()):
            z.put(key, payload.encode())
        if plan.get("puts"):
            print("sent", flush=True)
        # ``repeat_s``: keep sending the puts (every 0.1 s) this long, for routes that come up later.
        until = time.monotonic() + float(plan.get("repeat_s", 0.0))
        while time.monotonic() < until and not stop.wait(0.1):
            for key, payload in plan.get("puts", ()):
                z.put(key, payload.encode())
        stop.wait()
        return 0
    finally:
        for h in reversed(held):
            h.undeclare()
        owner.close()


if __name__ == "__main__":
    sys.exit(main())
