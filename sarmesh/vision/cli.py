"""``sarmesh vision calibrate`` and ``sarmesh vision run --config``.

The lead's ``sarmesh/cli.py`` calls :func:`add_commands`. With ``[mission]`` and ``[zenoh]`` tables,
``vision run`` joins the mesh (a client of its robot's router), takes the robot's pose from telemetry
and puts every detection in the durable outbox at ``[vision] outbox_db``; without ``[zenoh]`` it hands
detections to the sink made by :data:`SINK_FACTORY` (``(config_doc, robot_id) -> sink``), which by
default prints JSON lines.
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import json
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from sarmesh.schemas.detections import Detection3D


def print_sink_factory(doc: dict[str, Any], robot_id: str) -> Callable[[Detection3D], None]:
    """A sink writing each detection as one JSON line on stdout."""

    def sink(d: Detection3D) -> None:
        print(d.model_dump_json(), flush=True)

    return sink


#: Replace to route detections elsewhere (e.g. ``DetectionOutbox.put``).
SINK_FACTORY: Callable[[dict[str, Any], str], Callable[[Detection3D], None]] = print_sink_factory


def _calibrate(args: argparse.Namespace) -> int:
    from sarmesh.errors import VisionError
    from sarmesh.vision.calibration import calibrate_checkerboard, save_calibration, stereo_from_parameters

    try:
        if args.f_px is not None:
            calib = stereo_from_parameters(args.f_px, args.baseline_m, args.width, args.height)
            save_calibration(args.out, calib)
            print(f"wrote ideal rig (f={args.f_px} px, baseline={args.baseline_m} m) to {args.out}")
            return 0
        import cv2

        left, right = sorted(glob.glob(args.left or "")), sorted(glob.glob(args.right or ""))
        if not left or len(left) != len(right):
            print(f"need equal numbers of left/right images, got {len(left)} and {len(right)}", file=sys.stderr)
            return 2
        cols, rows = (int(v) for v in args.inner.lower().split("x"))
        pairs: list[Any] = [
            (cv2.imread(a, cv2.IMREAD_GRAYSCALE), cv2.imread(b, cv2.IMREAD_GRAYSCALE))
            for a, b in zip(left, right, strict=True)
        ]
        if any(a is None or b is None for a, b in pairs):
            print("some images could not be read", file=sys.stderr)
            return 2
        result = calibrate_checkerboard(pairs, (cols, rows), args.square_m)
    except (VisionError, ValueError) as exc:
        print(f"calibration failed: {exc}", file=sys.stderr)
        return 1
    save_calibration(args.out, result.calibration)
    print(json.dumps({
        "views": result.views_used, "rms_left_px": result.rms_left_px, "rms_right_px": result.rms_right_px,
        "rms_stereo_px": result.rms_stereo_px, "baseline_m": result.calibration.baseline_m, "out": args.out,
    }))  # fmt: skip
    return 0


def _run(args: argparse.Namespace) -> int:
    from sarmesh.errors import ConfigError, SarmeshError
    from sarmesh.vision.worker import config_from_dict

    try:
        file = _load(args.config, tuple(args.set or ()))
        section = dict(file.vision)
        if not section:
            raise ConfigError(f"{args.config}: no [vision] table")
        if args.frames is not None:
            section["max_frames"] = args.frames
        cfg = config_from_dict(section)
        stop = threading.Event()
        with _stop_on_signals(stop):
            if file.zenoh is None:
                return _run_local(cfg, SINK_FACTORY(file.model_dump(), cfg.robot_id), stop)
            if file.mission is None:
                raise ConfigError(f"{args.config}: a [zenoh] table needs a [mission] table (which mission to join)")
            if not cfg.outbox_db:
                raise ConfigError(f"{args.config}: [vision] outbox_db is required to publish on the mesh")
            return _run_on_mesh(cfg, file.zenoh, file.mission.id, stop)
    except SarmeshError as exc:
        print(f"vision: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


def _load(path: str, overrides: tuple[str, ...]) -> Any:
    from sarmesh.vision.mesh_link import load_vision_file

    return load_vision_file(path, overrides)


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGTERM/SIGINT set ``stop`` (the worker finishes its frame and closes cleanly); handlers restored after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    for s in previous:
        signal.signal(s, lambda signum, frame: stop.set())
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _run_local(cfg: Any, sink: Callable[[Detection3D], None], stop: threading.Event) -> int:
    from sarmesh.vision.worker import VisionWorker

    with VisionWorker(cfg, sink) as worker:
        worker.run(stop)
        print(json.dumps(dict(worker.counts)), file=sys.stderr)
    return 0


def _run_on_mesh(cfg: Any, zenoh_cfg: Any, mission: str, stop: threading.Event) -> int:
    from sarmesh.vision.mesh_link import MeshLink
    from sarmesh.vision.worker import VisionWorker

    with MeshLink(zenoh_cfg, mission, cfg.robot_id, cfg.outbox_db, pose_max_age_s=cfg.pose_max_age_s) as link:
        print(f"vision {cfg.robot_id}: on mission {mission}, outbox {cfg.outbox_db}", file=sys.stderr, flush=True)
        if cfg.frame == "mission" and not link.poses.wait_first(cfg.pose_wait_s):
            print(f"vision {cfg.robot_id}: no telemetry pose within {cfg.pose_wait_s} s", file=sys.stderr, flush=True)
        with VisionWorker(cfg, link.sink, pose_provider=link.poses.latest, pose_at=link.poses.at) as worker:
            worker.run(stop)
            print(json.dumps(dict(worker.counts)), file=sys.stderr, flush=True)
        # The stream ended: give the NCC time to acknowledge; what it does not stays on disk for the next run.
        drained = False
        deadline = time.monotonic() + cfg.drain_timeout_s
        while not stop.is_set() and time.monotonic() < deadline:
            if link.outbox.wait_pending(0, min(0.5, max(0.0, deadline - time.monotonic()))):
                drained = True
                break
        pending = link.outbox.pending()
        state = "drained" if drained else f"left {pending} pending on disk"
        print(f"vision {cfg.robot_id}: outbox {state} (acked {link.outbox.acked})", file=sys.stderr, flush=True)
    return 0


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``vision calibrate`` and ``vision run`` to the top-level parser."""
    vision = sub.add_parser("vision", help="3D vision: calibrate cameras, run the vision worker")
    vsub = vision.add_subparsers(dest="vision_command", required=True)
    cal = vsub.add_parser("calibrate", help="stereo calibration from checkerboard pairs (or an ideal rig)")
    cal.add_argument("--left", help="glob of left images")
    cal.add_argument("--right", help="glob of right images")
    cal.add_argument("--inner", default="9x6", help="inner corners, COLSxROWS (default 9x6)")
    cal.add_argument("--square-m", type=float, default=0.025, help="square size in metres")
    cal.add_argument("--f-px", type=float, help="skip the boards: write an ideal parallel rig with this focal length")
    cal.add_argument("--baseline-m", type=float, default=0.230, help="baseline of the ideal rig (m)")
    cal.add_argument("--width", type=int, default=640)
    cal.add_argument("--height", type=int, default=480)
    cal.add_argument("--out", required=True, help="calibration file to write (JSON)")
    cal.set_defaults(func=_calibrate)
    run = vsub.add_parser("run", help="run the vision worker")
    run.add_argument("--config", required=True, help="TOML file with a [vision] table")
    run.add_argument("--frames", type=int, help="stop after this many frames")
    run.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value (repeatable)")
    run.set_defaults(func=_run)
