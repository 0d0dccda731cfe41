"""``sarmesh ncc --config deploy/ncc.toml [--set k=v]``: run the Navigation Control Center."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from typing import Any


def _cmd_ncc(args: argparse.Namespace) -> int:
    from sarmesh.errors import SarmeshError
    from sarmesh.ncc.service import load_config, run

    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        cfg, base = load_config(args.config, args.set)
        return run(cfg, base, stop, ready=lambda line: print(line, flush=True))
    except SarmeshError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the top-level ``ncc`` command."""
    p = sub.add_parser("ncc", help="run the Navigation Control Center (mapping model, coverage, mission store)")
    p.add_argument("--config", required=True, help="NCC TOML with [mission], [zenoh], [store], [registry], [ncc]")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="config override, e.g. zenoh.mode=peer"
    )
    p.set_defaults(func=_cmd_ncc)
