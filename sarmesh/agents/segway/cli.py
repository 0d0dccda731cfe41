"""``sarmesh sim segway``: the RMP simulator served over loopback socketcand."""

from __future__ import annotations

import argparse


def _run(args: argparse.Namespace) -> int:
    from sarmesh.agents.segway.sim import run

    return run(args)


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``segway`` to the subparsers of ``sarmesh sim`` (heavy imports stay inside the command)."""
    from sarmesh.agents.segway.sim import build_parser

    parser = sub.add_parser("segway", help="simulated Segway RMP 200/400 over socketcand (loopback)")
    build_parser(parser)
    parser.set_defaults(func=_run)
