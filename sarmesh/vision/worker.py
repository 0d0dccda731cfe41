"""The vision worker: camera source → stereo pipeline and detectors → Detection3D → sink.

Two modes: ``stereo`` (a calibrated pair, every frame on its own) and ``moving_mono`` (one camera on a
moving robot, the drone: each frame is paired with the last one taken at least ``min_baseline_m`` of
camera travel earlier, the two robot poses giving the rig, see :mod:`sarmesh.vision.moving_mono`).

One frame at a time on a named thread. Every frame is validated; a frame that cannot be used (empty,
wrong size, NaN, mismatched pair, a decoder failure) is counted under its reason and logged, and the
worker goes on - it never dies on bad input. Points are turned into the mission frame with the
robot's latest pose (``pose_provider``, fed from telemetry) and the camera mount; with no pose yet,
detections go out in the camera frame rather than with a made-up position.
"""

from __future__ import annotations

import logging
import threading
import uuid
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from sarmesh.errors import ConfigError, LinkError, VisionError
from sarmesh.lifetime import Closing
from sarmesh.schemas.detections import Detection3D
from sarmesh.schemas.geometry import Pose
from sarmesh.vision._types import AnyArray
from sarmesh.vision.binarization import GlobalThreshold
from sarmesh.vision.calibration import StereoCalibration, load_calibration
from sarmesh.vision.camera import PinholeCamera
from sarmesh.vision.detection import CameraDetection, Detection2D, DetectionSink, locate_stereo, to_detection3d
from sarmesh.vision.image_checks import check_image, check_pair
from sarmesh.vision.mission_frame import CameraMount, camera_to_mission
from sarmesh.vision.moving_mono import MovingMonoStereo, mission_points, relative_rig
from sarmesh.vision.sources import MonoFrame, StereoFrame, _MonoSource, _Source, open_source
from sarmesh.vision.stereo_pipeline import StereoConfig, StereoPipeline, StereoResult

log = logging.getLogger("sarmesh.vision.worker")

DETECTORS = ("shape", "thermal", "marker", "people")


@dataclass(frozen=True)
class MarkerConfig:
    """A colour range (BGR) and optional template shape for the marker detector."""

    low: tuple[int, int, int]
    high: tuple[int, int, int]
    shape: str | None = None
    kind: Literal["victim", "obstacle"] = "victim"


@dataclass(frozen=True)
class WorkerConfig:
    """What the ``[vision]`` section of a config file says (see :func:`config_from_dict`)."""

    robot_id: str
    source: str
    mode: Literal["stereo", "moving_mono"] = "stereo"
    calibration: str | None = None
    detectors: tuple[str, ...] = ("shape", "thermal")
    frame: Literal["mission", "camera"] = "mission"
    mount: CameraMount = field(default_factory=CameraMount)
    threshold: int = 128
    invert: bool = True
    marker: MarkerConfig | None = None
    people_every: int = 10
    max_frames: int = 0
    eps_px: float = 4.0
    min_area_px: float = 60.0
    #: On the mesh (a ``[zenoh]`` table): the SQLite file of the durable detection outbox (required there).
    outbox_db: str | None = None
    #: On the mesh: how long to wait for the robot's first telemetry pose before the first frame (s).
    pose_wait_s: float = 10.0
    #: A pose older than this (s, by receipt) is not used: detections then stay in the camera frame.
    pose_max_age_s: float = 2.0
    #: On the mesh, after the stream ends: how long to wait for the NCC to acknowledge what is pending (s).
    drain_timeout_s: float = 30.0
    #: Moving mono: the camera must have moved this far (m) since the kept frame before a pair is made.
    min_baseline_m: float = 1.0
    #: Moving mono: a kept frame older than this (s) is replaced rather than paired (the scene may change).
    max_pair_gap_s: float = 5.0
    #: Moving mono: how long after its exposure a frame is stamped (ms; a USB camera's host timestamp is
    #: typically 30-150 ms late). Poses are looked up at stamp minus this: at 8 m/s, 100 ms is 0.8 m.
    camera_latency_ms: float = 0.0


def config_from_dict(doc: dict[str, object]) -> WorkerConfig:
    """Validate a ``[vision]`` table; unknown keys and bad values raise :class:`ConfigError`."""
    known = set(WorkerConfig.__dataclass_fields__)
    unknown = set(doc) - known
    if unknown:
        raise ConfigError(f"[vision]: unknown keys {sorted(unknown)}")
    for key in ("robot_id", "source"):
        if not isinstance(doc.get(key), str) or not doc.get(key):
            raise ConfigError(f"[vision]: {key} is required (a string)")
    kw: dict[str, object] = dict(doc)
    try:
        if "mount" in kw:
            kw["mount"] = CameraMount(**kw["mount"])  # type: ignore[arg-type]
        if "marker" in kw:
            m = dict(kw["marker"])  # type: ignore[call-overload]
            kw["marker"] = MarkerConfig(tuple(m.pop("low")), tuple(m.pop("high")), **m)
        if "detectors" in kw:
            kw["detectors"] = tuple(kw["detectors"])  # type: ignore[arg-type]
        cfg = WorkerConfig(**kw)  # type: ignore[arg-type]
    except (TypeError, KeyError, ValueError) as exc:
        raise ConfigError(f"[vision]: {exc}") from exc
    bad = [d for d in cfg.detectors if d not in DETECTORS]
    if bad:
        raise ConfigError(f"[vision]: unknown detectors {bad} (choose from {DETECTORS})")
    if "marker" in cfg.detectors and cfg.marker is None:
        raise ConfigError("[vision]: the marker detector needs a [vision.marker] table")
    for name in ("pose_wait_s", "pose_max_age_s", "drain_timeout_s"):
        value = getattr(cfg, name)
        if not isinstance(value, int | float) or isinstance(value, bool) or not 0 <= value <= 3600:
            raise ConfigError(f"[vision]: {name} must be a number of seconds in [0, 3600], got {value!r}")
    if cfg.frame not in ("mission", "camera"):
        raise ConfigError(f"[vision]: frame must be 'mission' or 'camera', got {cfg.frame!r}")
    if cfg.mode not in ("stereo", "moving_mono"):
        raise ConfigError(f"[vision]: mode must be 'stereo' or 'moving_mono', got {cfg.mode!r}")
    lat = cfg.camera_latency_ms
    if not isinstance(lat, int | float) or isinstance(lat, bool) or not 0 <= lat <= 2000:
        raise ConfigError(f"[vision]: camera_latency_ms must be a number of ms in [0, 2000], got {lat!r}")
    for name, hi in (("min_baseline_m", 1000.0), ("max_pair_gap_s", 3600.0)):
        value = getattr(cfg, name)
        if not isinstance(value, int | float) or isinstance(value, bool) or not 0 < value <= hi:
            raise ConfigError(f"[vision]: {name} must be a number in (0, {hi:g}], got {value!r}")
    if cfg.mode == "moving_mono" and cfg.frame != "mission":
        raise ConfigError("[vision]: moving_mono needs frame = 'mission' (the robot's poses make the rig)")
    return cfg


@dataclass(frozen=True)
class _Kept:
    """The moving-mono frame waiting for its partner."""

    image: AnyArray
    thermal: AnyArray | None
    pose: Pose
    camera: PinholeCamera
    stamp_ms: int


class VisionWorker(Closing):
    """Runs the pipeline and detectors on every frame of ``source`` and hands Detection3D to ``sink``."""

    def __init__(
        self,
        config: WorkerConfig,
        sink: DetectionSink,
        *,
        pose_provider: Callable[[], Pose | None] | None = None,
        pose_at: Callable[[int], Pose | None] | None = None,
        source: _Source | _MonoSource | None = None,
    ) -> None:
        self.config = config
        self.sink = sink
        self.pose_provider = pose_provider
        self.pose_at = pose_at
        self.source = source if source is not None else open_source(config.source)
        binarizer = GlobalThreshold(config.threshold, invert=config.invert)
        stereo_cfg = StereoConfig(eps_px=config.eps_px, min_area_px=config.min_area_px)
        self.mono: MovingMonoStereo | None = None
        self._kept: _Kept | None = None
        if config.mode == "moving_mono":
            if not isinstance(self.source, _MonoSource):
                raise ConfigError(f"[vision]: moving_mono needs a one-camera source, {config.source!r} is a pair")
            camera = load_calibration(config.calibration).left if config.calibration else self.source.camera
            if camera is None:
                raise ConfigError(f"[vision]: source {config.source!r} needs a calibration file (its intrinsics)")
            self.mono = MovingMonoStereo(camera, config.mount, binarizer, stereo_cfg)
            self.source.attach_pose(self._pose_now, config.mount)
        elif isinstance(self.source, _MonoSource):
            raise ConfigError(f"[vision]: source {config.source!r} has one camera: set mode = 'moving_mono'")
        else:
            calib = load_calibration(config.calibration) if config.calibration else self.source.calibration
            if calib is None:
                raise ConfigError(f"[vision]: source {config.source!r} needs a calibration file")
            self.calib: StereoCalibration = calib
            self.pipeline = StereoPipeline(calib, binarizer, stereo_cfg)
        self._detectors = self._make_detectors()
        self.counts: Counter[str] = Counter()
        self._seq = 0
        self._boot = uuid.uuid4().hex[:8]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False

    def _make_detectors(self) -> dict[str, Callable[..., list]]:  # type: ignore[type-arg]
        out: dict[str, Callable[..., list]] = {}  # type: ignore[type-arg]
        if "thermal" in self.config.detectors:
            from sarmesh.vision.detectors.thermal import ThermalDetector

            out["thermal"] = ThermalDetector()
        if "marker" in self.config.detectors and self.config.marker is not None:
            from sarmesh.vision.detectors.marker import MarkerDetector

            m = self.config.marker
            out["marker"] = MarkerDetector(m.low, m.high, m.shape, m.kind)
        if "people" in self.config.detectors:
            from sarmesh.vision.detectors.people import PeopleDetector

            out["people"] = PeopleDetector()
        return out

    # -- one frame ---------------------------------------------------------------------------

    def locate(self, frame: StereoFrame) -> list[CameraDetection]:
        """Camera-frame detections of one frame (raises :class:`VisionError` for unusable frames)."""
        left, right = check_pair(frame.left, frame.right, channels=(1, 3))
        found: list[CameraDetection] = []
        if "shape" in self.config.detectors:
            found += _shape_detections(self.pipeline.process(left, right), "camera.stereo")
        if "thermal" in self._detectors and frame.thermal_left is not None and frame.thermal_right is not None:
            t = self._detectors["thermal"]
            found += locate_stereo(self.calib, t(frame.thermal_left), t(frame.thermal_right), sensor="camera.thermal")
        if "marker" in self._detectors:
            m = self._detectors["marker"]
            found += locate_stereo(self.calib, m(left), m(right))
        # From the first frame on (frames counts from 1), then every people_every-th.
        if "people" in self._detectors and (self.counts["frames"] - 1) % max(1, self.config.people_every) == 0:
            p = self._detectors["people"]
            # HOG boxes sit on an 8 px stride: the boxes' own pixels give the disparity.
            found += locate_stereo(self.calib, p(left), p(right), images=(left, right))
        return found

    def _pose_now(self) -> Pose | None:
        return self.pose_provider() if self.pose_provider is not None else None

    def locate_moving(self, frame: MonoFrame) -> tuple[list[CameraDetection], PinholeCamera | None, int]:
        """Moving mono: detections of the pair this frame completes, in the kept frame's camera frame,
        that camera (mission-frame pose) and its capture time; ``([], None, 0)`` while no pair is ready."""
        assert self.mono is not None
        image = check_image(frame.image, channels=(1, 3))
        pose = frame.pose
        # A source that knows its pose (synthetic) stamps the exposure; a camera stamps it late.
        captured_ms = frame.stamp_ms if pose is not None else frame.stamp_ms - round(self.config.camera_latency_ms)
        if pose is None and self.pose_at is not None:
            pose = self.pose_at(captured_ms)
        if pose is None:
            self.counts["no_pose"] += 1
            return [], None, 0
        here = _Kept(image, frame.thermal, pose, self.mono.camera_at(pose), captured_ms)
        kept = self._kept
        if kept is None or here.stamp_ms - kept.stamp_ms > 1000 * self.config.max_pair_gap_s:
            self._kept = here
            return [], None, 0
        if np.linalg.norm(here.camera.centre_m - kept.camera.centre_m) < self.config.min_baseline_m:
            self.counts["baseline_short"] += 1
            return [], None, 0
        self._kept = here  # chain: this frame is the first of the next pair
        self.counts["pairs"] += 1
        found: list[CameraDetection] = []
        rig = relative_rig(kept.camera, here.camera)
        if "shape" in self.config.detectors:
            found += _shape_detections(self.mono.process_rig(kept.image, here.image, rig), "camera.mono")
        if "thermal" in self._detectors and kept.thermal is not None and here.thermal is not None:
            t = self._detectors["thermal"]
            found += locate_stereo(
                rig, _whole(t(kept.thermal), kept.thermal), _whole(t(here.thermal), here.thermal),
                sensor="camera.thermal",
            )  # fmt: skip
        if "marker" in self._detectors:
            m = self._detectors["marker"]
            found += locate_stereo(
                rig, _whole(m(kept.image), kept.image), _whole(m(here.image), here.image), sensor="camera.mono"
            )
        return found, kept.camera, kept.stamp_ms

    def step(self) -> list[Detection3D] | None:
        """Process the next frame; the detections it produced (also sent to the sink), None at end of stream."""
        try:
            frame = self.source.read()
        except LinkError as exc:
            self.counts["link_error"] += 1
            log.warning("camera source failed: %s", exc)
            raise
        if frame is None:
            return None
        self.counts["frames"] += 1
        camera: PinholeCamera | None = None
        try:
            if isinstance(frame, MonoFrame):
                found, camera, stamp_ms = self.locate_moving(frame)
            else:
                found, stamp_ms = self.locate(frame), frame.stamp_ms
        except VisionError as exc:
            self.counts["frames_bad"] += 1
            log.warning("frame %d rejected: %s", self.counts["frames"], exc)
            return []
        pose = None
        if isinstance(frame, StereoFrame):
            pose = self.pose_provider() if self.pose_provider is not None else frame.pose
        out = []
        for det in found:
            msg = self._message(det, stamp_ms, pose, camera)
            if msg is None:
                continue
            try:
                self.sink(msg)
            except Exception:  # a sink failure must not stop the camera loop; it is counted and logged
                self.counts["sink_error"] += 1
                log.exception("detection sink failed for %s", msg.detection_id)
                continue
            self.counts["detections"] += 1
            out.append(msg)
        return out

    def _message(
        self, det: CameraDetection, stamp_ms: int, pose: Pose | None, camera: PinholeCamera | None = None
    ) -> Detection3D | None:
        self._seq += 1
        ident = f"{self.config.robot_id[:40]}-{self._boot}-{self._seq}"
        try:
            if self.config.frame == "mission" and (pose is not None or camera is not None):
                if camera is not None:  # moving mono: the camera's own mission-frame pose
                    R_wc = camera.R.T
                    p = mission_points(camera, det.position_m[None])
                    c = (R_wc @ det.covariance_m2 @ R_wc.T)[None]
                else:
                    assert pose is not None
                    p, c_or_none = camera_to_mission(
                        pose, self.config.mount, det.position_m[None], det.covariance_m2[None]
                    )
                    assert c_or_none is not None
                    c = c_or_none
                return to_detection3d(
                    det, detection_id=ident, robot_id=self.config.robot_id, seq=self._seq,
                    stamp_ms=stamp_ms, frame="mission", position_m=p[0], covariance_m2=c[0],
                )  # fmt: skip
            if self.config.frame == "mission":
                self.counts["no_pose"] += 1
            return to_detection3d(
                det, detection_id=ident, robot_id=self.config.robot_id, seq=self._seq, stamp_ms=stamp_ms
            )
        except (VisionError, ValueError) as exc:
            self.counts["detections_bad"] += 1
            log.warning("dropping detection %s: %s", ident, exc)
            return None

    # -- lifetime ------------------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None) -> None:
        """Process frames until the stream ends, ``max_frames`` is reached or ``stop`` is set."""
        stop = stop or self._stop
        while not stop.is_set():
            if self.config.max_frames and self.counts["frames"] >= self.config.max_frames:
                return
            try:
                if self.step() is None:
                    return
            except LinkError:
                stop.wait(1.0)  # the device may come back (USB replug); retry at 1 Hz

    def start(self) -> None:
        """Run on a thread named ``vision-<robot_id>``."""
        if self._thread is None:
            self._thread = threading.Thread(target=self.run, name=f"vision-{self.config.robot_id}", daemon=True)
            self._thread.start()

    def close(self) -> None:
        """Stop the thread and release the source (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
        self.source.close()


def _whole(hits: list[Detection2D], image: AnyArray, margin_px: int = 2) -> list[Detection2D]:
    """The hits whose box is clear of the image border: a blob the frame cuts has a centroid that moved
    with the cut, not with the object, so the two views would triangulate different points."""
    h, w = image.shape[:2]
    return [
        d
        for d in hits
        if d.box_px[0] >= margin_px
        and d.box_px[1] >= margin_px
        and d.box_px[0] + d.box_px[2] <= w - margin_px
        and d.box_px[1] + d.box_px[3] <= h - margin_px
    ]


def _shape_detections(res: StereoResult, sensor: Literal["camera.stereo", "camera.mono"]) -> list[CameraDetection]:
    """Every matched object of a pipeline result as an obstacle, confidence from its shape distance."""
    out = []
    for o in res.objects:
        bx, by, bw, bh = (int(v) for v in res.left.boxes[o.left])
        confidence = float(np.exp(-o.shape_distance / 0.1))
        out.append(
            CameraDetection("object", "obstacle", confidence, o.centroid_m, o.centroid_cov_m2, sensor, (bx, by, bw, bh))
        )
    return out


def collect(worker: VisionWorker, frames: int) -> Sequence[Detection3D]:
    """Run ``frames`` frames synchronously and return everything published (tests, demos)."""
    out: list[Detection3D] = []
    for _ in range(frames):
        got = worker.step()
        if got is None:
            break
        out += got
    return out
