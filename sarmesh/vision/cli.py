"""``sarmesh vision calibrate`` and ``sarmesh vision run --config``.

The lead's ``sarmesh/cli.py`` calls :func:`add_commands`. ``vision run`` sends detections to the sink
made by :data:`SINK_FACTORY` (``(config_doc, robot_id) -> sink``); the default prints JSON lines, and
the middleware wiring replaces it with one that puts them in the robot's durable outbox.
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
from collections.abc import Callable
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
    import tomllib

    from sarmesh.errors import ConfigError, SarmeshError
    from sarmesh.vision.worker import VisionWorker, config_from_dict

    try:
        with open(args.config, "rb") as fh:
            doc = tomllib.load(fh)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        print(f"cannot read {args.config}: {exc}", file=sys.stderr)
        return 2
    try:
        section = doc.get("vision")
        if not isinstance(section, dict):
            raise ConfigError(f"{args.config}: no [vision] table")
        if args.frames is not None:
            section = {**section, "max_frames": args.frames}
        cfg = config_from_dict(section)
        with VisionWorker(cfg, SINK_FACTORY(doc, cfg.robot_id)) as worker:
            worker.run()
            print(json.dumps(dict(worker.counts)), file=sys.stderr)
    except SarmeshError as exc:
        print(f"vision: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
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
    run.set_defaults(func=_run)
