"""``sarmesh sim drone``: MAVLink copter simulators on UDP ports (argument parsing kept free of pymavlink)."""

from __future__ import annotations

import argparse

from sarmesh.geo import GeoOrigin

DEFAULT_HOME = GeoOrigin(-35.363261, 149.165230, 584.0)
"""ArduPilot SITL's default home (CMAC, Canberra)."""


def _parse_home(text: str) -> GeoOrigin:
    try:
        parts = [float(v) for v in text.split(",")]
        return GeoOrigin(parts[0], parts[1], parts[2] if len(parts) > 2 else 0.0)
    except (ValueError, IndexError) as exc:
        raise argparse.ArgumentTypeError(f"home must be 'lat,lon[,alt]', got {text!r}") from exc


def _parse_param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        if not sep:
            raise ValueError(text)
        return name.strip().upper(), float(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"param must be NAME=VALUE, got {text!r}") from exc


def _parse_hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    try:
        return host or "127.0.0.1", int(port)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected host:port, got {text!r}") from exc


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The simulator's command-line options (shared by ``sarmesh sim drone`` and ``python -m``)."""
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback)")
    parser.add_argument("--port", type=int, default=14550, help="UDP port (0 = pick a free one)")
    parser.add_argument("--sysid", type=int, default=1, help="MAVLink system id of the first vehicle")
    parser.add_argument("--count", type=int, default=1, help="vehicles: ports port.., sysids sysid..")
    parser.add_argument("--home", type=_parse_home, default=DEFAULT_HOME, help="lat,lon[,alt_amsl]")
    parser.add_argument("--tcp-port", type=int, default=None, help="also serve MAVLink on this TCP port")
    parser.add_argument("--out", type=_parse_hostport, action="append", default=[], help="also send to host:port")
    parser.add_argument("--param", type=_parse_param, action="append", default=[], help="NAME=VALUE at boot")
    parser.add_argument("--gps-lock-s", type=float, default=None, help="seconds until the GPS has a 3D fix")
    parser.add_argument("--prearm-fail", default=None, help="inject a failing pre-arm check with this text")
    parser.add_argument("--loop-hz", type=float, default=100.0, help="simulation and telemetry loop rate")
    parser.add_argument("--seed", type=int, default=0, help="random seed for noise and wind")
    parser.add_argument("--ack-in-progress", action="store_true", help="answer commands IN_PROGRESS first")


def _run(args: argparse.Namespace) -> int:
    from sarmesh.agents.drone.sim import run_from_args

    return run_from_args(args)


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``drone`` to the subparsers of ``sarmesh sim``."""
    parser = sub.add_parser(
        "drone",
        help="simulated ArduCopter(s) speaking MAVLink v2 on UDP",
        description="ArduCopter-like MAVLink simulator; prints 'drone-sim sysid=K udp=HOST:PORT' per vehicle.",
    )
    add_arguments(parser)
    parser.set_defaults(func=_run)
