"""``sarmesh ncc --config deploy/ncc.toml [--set k=v]``: run the Navigation Control Center.

``sarmesh ncc operator add NAME --file operators.toml``: add a control-panel operator (or change their
password); the password is read with getpass on a terminal, else as one line from stdin.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from typing import Any


def _cmd_ncc(args: argparse.Namespace) -> int:
    from sarmesh.errors import SarmeshError
    from sarmesh.ncc.service import load_config, run

    if not args.config:
        print("error: sarmesh ncc needs --config (or a subcommand: operator add)", file=sys.stderr)
        return 2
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


def _read_password(name: str) -> str:
    import getpass

    if sys.stdin.isatty():
        first = getpass.getpass(f"password for operator {name}: ")
        if getpass.getpass("again: ") != first:
            raise SystemExit("error: the passwords differ")
        return first
    line = sys.stdin.readline()
    return line[:-1] if line.endswith("\n") else line


def _cmd_operator_add(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sarmesh.errors import SarmeshError
    from sarmesh.ncc.panel_auth import add_operator

    try:
        password = _read_password(args.name)
        new = add_operator(Path(args.file), args.name, password, iterations=args.iterations)
    except SarmeshError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{'added' if new else 'changed the password of'} operator {args.name} in {args.file}")
    return 0


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the top-level ``ncc`` command (and ``ncc operator add``)."""
    from sarmesh.ncc.panel_auth import DEFAULT_ITERATIONS

    p = sub.add_parser("ncc", help="run the Navigation Control Center (mapping model, coverage, store, panel)")
    p.add_argument(
        "--config", help="NCC TOML with [mission], [zenoh], [store], [registry], [ncc] and optionally [panel]"
    )
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="config override, e.g. zenoh.mode=peer"
    )
    p.set_defaults(func=_cmd_ncc)
    nsub = p.add_subparsers(dest="ncc_command")
    op = nsub.add_parser("operator", help="control-panel operators")
    osub = op.add_subparsers(dest="operator_command", required=True)
    add = osub.add_parser("add", help="add an operator or change their password (read from stdin / prompt)")
    add.add_argument("name", help="operator name: 1-64 of A-Z a-z 0-9 _ . -")
    add.add_argument("--file", required=True, help="operators TOML (created with mode 0600 if missing)")
    add.add_argument("--iterations", type=int, default=DEFAULT_ITERATIONS, help="PBKDF2-SHA256 iterations")
    add.set_defaults(func=_cmd_operator_add)
