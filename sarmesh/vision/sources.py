"""Camera sources by URL (family ``camera`` in :mod:`sarmesh.middleware.backends`).

* ``synthetic://scene?objects=6&seed=1&victims=2&people=0&frames=0`` - rendered stereo + thermal pairs of
  known objects (slowly drifting), with the rig's calibration and the ground truth; ``people`` adds standing
  person silhouettes (at body temperature) 6 m and more away, behind the objects;
* ``file:///dir?left=left_*.png&right=right_*.png`` - image sequences (sorted globs), or
  ``file:///path/left.mp4?right=/path/right.mp4`` - two videos;
* ``v4l2:///dev/video0?right=/dev/video1&width=640&height=480&fps=15&fourcc=MJPG`` - two USB cameras
  through ``cv2.VideoCapture`` (MJPG keeps two 640x480 streams on one USB 2.0 bus); without ``right``,
  one camera (a mono source, for moving-mono stereo on a drone).

Mono sources (moving-mono stereo: the robot's motion makes the baseline):

* ``synthetic-ground://scene?objects=8&victims=3&seed=1&area=0,0,60,40&size=0.7,1.2&gap=1.5&fps=4&f_px=554`` -
  flat shapes (radius ``size`` m, ``gap`` m apart) lying on the ground of the mission frame, rendered from
  the camera at the robot's current pose (the worker attaches its pose provider and the camera mount);
  each frame carries the pose it was rendered from.

``read()`` returns the next :class:`StereoFrame` (or :class:`MonoFrame`), or None at the end of the
stream; a broken device is a :class:`~sarmesh.errors.LinkError`.
"""

from __future__ import annotations

import glob
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sarmesh.errors import ConfigError, LinkError, VisionError
from sarmesh.lifetime import Closing
from sarmesh.middleware.backends import BackendURL
from sarmesh.schemas.geometry import Pose
from sarmesh.vision._types import AnyArray
from sarmesh.vision.calibration import StereoCalibration, stereo_from_parameters
from sarmesh.vision.camera import PinholeCamera
from sarmesh.vision.mission_frame import CameraMount, camera_pose
from sarmesh.vision.scene import SceneObject, ground_scene, intrinsics, random_scene, render


@dataclass(frozen=True)
class StereoFrame:
    """One capture: left/right images, optional thermal pair, capture time (ms since epoch), and for
    synthetic scenes the robot pose and the objects that were rendered."""

    left: AnyArray
    right: AnyArray
    stamp_ms: int
    thermal_left: AnyArray | None = None
    thermal_right: AnyArray | None = None
    pose: Pose | None = None
    truth: tuple[SceneObject, ...] = ()


def _int(url: BackendURL, key: str, default: int) -> int:
    try:
        return int(url.query.get(key, default))
    except ValueError as exc:
        raise ConfigError(f"{url.raw}: {key} must be an integer") from exc


@dataclass(frozen=True)
class MonoFrame:
    """One capture of a single camera: image, optional thermal image (deg C), capture time (ms since
    epoch), and for synthetic sources the robot pose it was rendered from and the objects in view."""

    image: AnyArray
    stamp_ms: int
    thermal: AnyArray | None = None
    pose: Pose | None = None
    truth: tuple[SceneObject, ...] = ()


class _Device(Closing):
    def close(self) -> None:
        """Release the device or files (idempotent)."""


class _Source(_Device):
    calibration: StereoCalibration | None = None

    def read(self) -> StereoFrame | None:
        raise NotImplementedError


class _MonoSource(_Device):
    #: Intrinsics the source knows (synthetic); real cameras need a calibration file.
    camera: PinholeCamera | None = None

    def read(self) -> MonoFrame | None:
        raise NotImplementedError

    def attach_pose(self, provider: Callable[[], Pose | None], mount: CameraMount) -> None:
        """The robot's current pose and the camera mount (used by sources that render from them)."""


class SyntheticSource(_Source):
    """Rendered frames of a random scene; ``victims`` of the objects are at 35 deg C, ``people`` stand behind."""

    def __init__(self, url: BackendURL) -> None:
        self.calibration = stereo_from_parameters(554.0, 0.230, 640, 480)
        n, seed = _int(url, "objects", 6), _int(url, "seed", 0)
        self.frames = _int(url, "frames", 0)
        victims = _int(url, "victims", 2)
        objs = random_scene(n, seed=seed, camera=self.calibration.left, right=self.calibration.right)
        self.objects = [replace(o, temperature_c=35.0 if k < victims else 20.0) for k, o in enumerate(objs)]
        people = _int(url, "people", 0)
        if not 0 <= people <= 4:
            raise ConfigError(f"{url.raw}: people must be 0 to 4 (they stand side by side in view)")
        for k in range(people):
            # 1.76 m tall, side by side 1.6 m apart, feet about 1.2 m below the camera.
            x, z = (k - (people - 1) / 2.0) * 1.6, 6.0 + 0.5 * k
            self.objects.append(SceneObject("person", (x, 0.3, z), 0.88, colour_bgr=(60, 50, 45), temperature_c=34.0))
        self.pose = Pose(x_m=float(url.query.get("x", 0.0)), y_m=float(url.query.get("y", 0.0)), z_m=0.0, yaw_rad=0.0)
        self._i = 0

    def read(self) -> StereoFrame | None:
        if self.frames and self._i >= self.frames:
            return None
        drift = 0.002 * (self._i % 20)
        objs = tuple(replace(o, centre_m=(o.centre_m[0] + drift, o.centre_m[1], o.centre_m[2])) for o in self.objects)
        self._i += 1
        calib = self.calibration
        assert calib is not None
        vl, vr = render(calib.left, objs), render(calib.right, objs)
        return StereoFrame(vl.image, vr.image, int(time.time() * 1000), vl.thermal_c, vr.thermal_c, self.pose, objs)


class FileSource(_Source):
    """Image sequences (globs) or two videos."""

    def __init__(self, url: BackendURL) -> None:
        base = Path(url.path)
        self._caps: list[Any] = []
        self._pairs: list[tuple[str, str]] = []
        if "right" in url.query and base.suffix.lower() in (".mp4", ".avi", ".mkv", ".mov"):
            self._caps = [cv2.VideoCapture(str(base)), cv2.VideoCapture(url.query["right"])]
            if not all(c.isOpened() for c in self._caps):
                raise LinkError(f"cannot open videos {base} and {url.query['right']}")
        else:
            left = sorted(glob.glob(str(base / url.query.get("left", "left*.png"))))
            right = sorted(glob.glob(str(base / url.query.get("right", "right*.png"))))
            if not left or len(left) != len(right):
                raise ConfigError(f"{url.raw}: found {len(left)} left and {len(right)} right images")
            self._pairs = list(zip(left, right, strict=True))
        self._i = 0

    def read(self) -> StereoFrame | None:
        stamp = int(time.time() * 1000)
        if self._caps:
            ok_a, va = self._caps[0].read()
            ok_b, vb = self._caps[1].read()
            return StereoFrame(va, vb, stamp) if ok_a and ok_b else None
        if self._i >= len(self._pairs):
            return None
        pa, pb = self._pairs[self._i]
        self._i += 1
        # A file that fails to decode gives None images; the worker counts it as a bad frame.
        a: Any = cv2.imread(pa, cv2.IMREAD_UNCHANGED)
        b: Any = cv2.imread(pb, cv2.IMREAD_UNCHANGED)
        return StereoFrame(a, b, stamp)

    def close(self) -> None:
        for c in self._caps:
            c.release()
        self._caps = []


def _open_v4l2(dev: str, url: BackendURL) -> Any:
    w, h, fps = _int(url, "width", 640), _int(url, "height", 480), _int(url, "fps", 15)
    cap = cv2.VideoCapture(dev, cv2.CAP_V4L2)
    if not cap.isOpened():
        raise LinkError(f"cannot open camera {dev}")
    fourcc = url.query.get("fourcc", "MJPG")
    cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*fourcc[:4].ljust(4)))
    cap.set(cv2.CAP_PROP_FRAME_WIDTH, w)
    cap.set(cv2.CAP_PROP_FRAME_HEIGHT, h)
    cap.set(cv2.CAP_PROP_FPS, fps)
    return cap


class V4L2Source(_Source):
    """Two V4L2 cameras."""

    def __init__(self, url: BackendURL) -> None:
        devices = [url.path, url.query.get("right", "")]
        if not devices[1]:
            raise ConfigError(f"{url.raw}: a stereo pair needs ?right=/dev/videoN")
        self._caps: list[Any] = []
        for dev in devices:
            try:
                self._caps.append(_open_v4l2(dev, url))
            except LinkError:
                self.close()
                raise

    def read(self) -> StereoFrame | None:
        # grab both first, then decode: keeps the two exposures as close in time as V4L2 allows.
        if not all(c.grab() for c in self._caps):
            raise LinkError("camera stopped delivering frames")
        stamp = int(time.time() * 1000)
        frames = [c.retrieve()[1] for c in self._caps]
        return StereoFrame(frames[0], frames[1], stamp)

    def close(self) -> None:
        for c in self._caps:
            c.release()
        self._caps = []


class V4L2MonoSource(_MonoSource):
    """One V4L2 camera (``v4l2:///dev/video0`` without ``right``)."""

    def __init__(self, url: BackendURL) -> None:
        self._cap: Any = _open_v4l2(url.path, url)

    def read(self) -> MonoFrame | None:
        if self._cap is None or not self._cap.grab():
            raise LinkError("camera stopped delivering frames")
        stamp = int(time.time() * 1000)
        return MonoFrame(self._cap.retrieve()[1], stamp)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def open_v4l2(url: BackendURL) -> _Source | _MonoSource:
    """The ``v4l2`` backend: a stereo pair with ``?right=``, one camera without."""
    return V4L2Source(url) if url.query.get("right") else V4L2MonoSource(url)


class GroundSceneSource(_MonoSource):
    """Ground objects rendered from the robot's current pose, ``fps`` frames a second (0 = unpaced)."""

    def __init__(self, url: BackendURL) -> None:
        f_px = float(url.query.get("f_px", 554.0))
        w, h = _int(url, "width", 640), _int(url, "height", 480)
        self.camera = PinholeCamera(intrinsics(f_px, w, h), np.eye(3), np.zeros(3), w, h)
        try:
            area = tuple(float(v) for v in url.query.get("area", "0,0,40,40").split(","))
            size = tuple(float(v) for v in url.query.get("size", "0.7,1.2").split(","))
            fps, gap = float(url.query.get("fps", 4.0)), float(url.query.get("gap", 1.5))
        except ValueError as exc:
            raise ConfigError(f"{url.raw}: area must be x0,y0,x1,y1 (m), size lo,hi (m), fps and gap numbers") from exc
        if len(area) != 4 or len(size) != 2 or not 0 < size[0] <= size[1] or not fps >= 0 or not gap >= 0:
            raise ConfigError(f"{url.raw}: area must be x0,y0,x1,y1 (m), size 0 < lo <= hi (m), fps and gap >= 0")
        try:
            self.objects = ground_scene(
                _int(url, "objects", 8),
                area_m=(area[0], area[1], area[2], area[3]),
                victims=_int(url, "victims", 3),
                seed=_int(url, "seed", 0),
                size_m=(size[0], size[1]),
                gap_m=gap,
            )
        except VisionError as exc:
            raise ConfigError(f"{url.raw}: {exc}") from exc
        self.frames = _int(url, "frames", 0)
        self._period = 1.0 / fps if fps > 0 else 0.0
        self._next = time.monotonic()
        self._i = 0
        self._pose: Callable[[], Pose | None] | None = None
        self._mount = CameraMount()
        self._closed = threading.Event()

    def attach_pose(self, provider: Callable[[], Pose | None], mount: CameraMount) -> None:
        self._pose, self._mount = provider, mount

    def read(self) -> MonoFrame | None:
        if (self.frames and self._i >= self.frames) or self._closed.is_set():
            return None
        self._closed.wait(max(0.0, self._next - time.monotonic()))
        self._next = max(self._next + self._period, time.monotonic())
        self._i += 1
        pose = self._pose() if self._pose is not None else None
        cam = self.camera
        assert cam is not None
        if pose is None:  # nowhere to render from: a blank frame the worker skips for want of a pose
            return MonoFrame(np.full((cam.height, cam.width, 3), 235, np.uint8), int(time.time() * 1000))
        R, t = camera_pose(pose, self._mount)
        view = render(PinholeCamera(cam.K, R, t, cam.width, cam.height), self.objects)
        return MonoFrame(view.image, int(time.time() * 1000), view.thermal_c, pose, tuple(self.objects))

    def close(self) -> None:
        self._closed.set()


def open_source(url: str) -> _Source | _MonoSource:
    """Open the camera source for ``url`` through the backend registry."""
    from sarmesh.middleware import backends

    factory, parsed = backends.load("camera", url)
    source: _Source | _MonoSource = factory(parsed)
    return source


__all__ = [
    "FileSource",
    "GroundSceneSource",
    "MonoFrame",
    "StereoFrame",
    "SyntheticSource",
    "V4L2MonoSource",
    "V4L2Source",
    "open_source",
    "open_v4l2",
]
