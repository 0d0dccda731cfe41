"""Synthetic scenes: stereo, thermal and checkerboard images of known objects seen by known cameras.

Camera frame: OpenCV's (x right, y down, z forward, metres). The world frame of a scene is the left
camera's frame. Objects are flat polygons (any orientation) filled with a colour and a temperature;
the renderer projects their vertices exactly and rasterises with 8 fractional bits and no
anti-aliasing, so a binarized render has crisp borders whose true geometry is known.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from sarmesh.errors import VisionError
from sarmesh.vision._types import F32Array, F64Array, U8Array
from sarmesh.vision.camera import PinholeCamera

_SHIFT = 8  # fractional bits for cv2.fillPoly


def intrinsics(f_px: float, width: int = 640, height: int = 480) -> F64Array:
    """A square-pixel ``K`` with the principal point at the image centre."""
    return np.array([[f_px, 0.0, (width - 1) / 2], [0.0, f_px, (height - 1) / 2], [0.0, 0.0, 1.0]])


def stereo_cameras(
    baseline_m: float = 0.230, f_px: float = 554.0, width: int = 640, height: int = 480
) -> tuple[PinholeCamera, PinholeCamera]:
    """The paper's rig: two parallel cameras, the right one ``baseline_m`` along +x of the left."""
    K = intrinsics(f_px, width, height)
    left = PinholeCamera(K, np.eye(3), np.zeros(3), width, height)
    right = PinholeCamera(K, np.eye(3), np.array([-baseline_m, 0.0, 0.0]), width, height)
    return left, right


def rotation_xyz(rx: float, ry: float, rz: float) -> F64Array:
    """Rotation matrix ``Rz @ Ry @ Rx`` for angles in radians."""
    cx, sx, cy, sy, cz, sz = (
        math.cos(rx),
        math.sin(rx),
        math.cos(ry),
        math.sin(ry),
        math.cos(rz),
        math.sin(rz),
    )
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return np.asarray(Rz @ Ry @ Rx, np.float64)


def shape_outline(kind: str, n_disc: int = 48) -> F64Array:
    """Unit-size outline (N, 2) of a named shape, counter-clockwise in a y-up plane, radius ~1."""
    if kind == "square":
        return np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64) * 0.8
    if kind == "triangle":
        a = np.deg2rad([90, 210, 330])
        return np.stack([np.cos(a), np.sin(a)], 1)
    if kind == "hexagon":
        a = np.deg2rad(np.arange(6) * 60.0)
        return np.stack([np.cos(a), np.sin(a)], 1)
    if kind == "star":
        a = np.deg2rad(90 + np.arange(10) * 36.0)
        r = np.where(np.arange(10) % 2 == 0, 1.0, 0.45)
        return np.stack([r * np.cos(a), r * np.sin(a)], 1)
    if kind == "cross":
        q = 0.35
        return np.array(
            [
                [q, -1],
                [q, -q],
                [1, -q],
                [1, q],
                [q, q],
                [q, 1],
                [-q, 1],
                [-q, q],
                [-1, q],
                [-1, -q],
                [-q, -q],
                [-q, -1],
            ],
            np.float64,
        )
    if kind == "ell":
        return np.array([[-1, -1], [1, -1], [1, -0.4], [-0.4, -0.4], [-0.4, 1], [-1, 1]], np.float64)
    if kind == "arrow":
        return np.array([[-1, -0.3], [0.2, -0.3], [0.2, -0.8], [1, 0], [0.2, 0.8], [0.2, 0.3], [-1, 0.3]], np.float64)
    if kind == "disc":
        a = np.linspace(0, 2 * np.pi, n_disc, endpoint=False)
        return np.stack([np.cos(a), np.sin(a)], 1)
    if kind == "person":
        return _person_outline()
    raise VisionError(f"unknown shape {kind!r}")


def _person_outline() -> F64Array:
    """A standing adult facing the camera, arms down, feet at y = -1 and the top of the head at y = +1
    (so ``size_m`` is half the height). Proportions of eight head heights (Dalal & Triggs' pedestrians,
    which the HOG people detector was trained on, are upright, full-body and mostly frontal)."""
    right = [
        (0.04, -1.0),
        (0.16, -1.0),  # foot
        (0.19, -0.05),  # hip
        (0.20, 0.50),  # armpit
        (0.24, -0.15),
        (0.315, -0.15),  # hand
        (0.30, 0.62),
        (0.25, 0.675),  # shoulder
        (0.06, 0.68),  # neck
    ]
    a = np.deg2rad(np.linspace(-60.0, 240.0, 13))
    head = np.stack([0.095 * np.cos(a), 0.875 + 0.125 * np.sin(a)], 1)
    left = [(-x, y) for x, y in reversed(right)]
    return np.vstack([[(0.0, -0.12)], right, head, left]).astype(np.float64)


SHAPES = ("square", "triangle", "hexagon", "star", "cross", "ell", "arrow", "disc")


@dataclass(frozen=True)
class SceneObject:
    """A flat shape of radius ``size_m`` centred at ``centre_m`` (world frame).

    ``spin_rad`` turns the shape in its own plane; ``tilt_rad`` (about x, y) tilts the plane away
    from facing the cameras. ``colour_bgr`` is its paint, ``temperature_c`` its thermal signature.
    """

    kind: str
    centre_m: tuple[float, float, float]
    size_m: float
    spin_rad: float = 0.0
    tilt_rad: tuple[float, float] = (0.0, 0.0)
    colour_bgr: tuple[int, int, int] = (40, 40, 40)
    temperature_c: float = 20.0
    label: str = "object"

    def plane_rotation(self) -> F64Array:
        """Rotation taking the shape's (x, y-up, normal) axes to the world frame (y down, z forward)."""
        flip = np.diag([1.0, -1.0, -1.0])  # shape y-up -> world y-down, normal towards the cameras
        return np.asarray(rotation_xyz(self.tilt_rad[0], self.tilt_rad[1], 0.0) @ flip, np.float64)

    def vertices_m(self) -> F64Array:
        """World coordinates (N, 3) of the outline vertices."""
        c, s = math.cos(self.spin_rad), math.sin(self.spin_rad)
        outline = shape_outline(self.kind) @ np.array([[c, s], [-s, c]]) * self.size_m
        local = np.hstack([outline, np.zeros((len(outline), 1))])
        return np.asarray(local @ self.plane_rotation().T + np.asarray(self.centre_m), np.float64)

    def centroid_m(self) -> F64Array:
        """World coordinates of the outline's area centroid: what a blob's or a polygon's centroid measures
        (it differs from ``centre_m``, the outline's origin, for shapes such as the ell or the arrow)."""
        c, s = math.cos(self.spin_rad), math.sin(self.spin_rad)
        xy = shape_outline(self.kind) @ np.array([[c, s], [-s, c]]) * self.size_m
        x, y = xy[:, 0], xy[:, 1]
        x1, y1 = np.roll(x, -1), np.roll(y, -1)
        cross = x * y1 - x1 * y
        six_area = 3.0 * cross.sum()
        local = np.array([((x + x1) * cross).sum() / six_area, ((y + y1) * cross).sum() / six_area, 0.0])
        return np.asarray(local @ self.plane_rotation().T + np.asarray(self.centre_m), np.float64)

    def plane(self) -> tuple[F64Array, float]:
        """Unit normal ``n`` and offset ``d`` of the object's plane ``n . X = d`` (world frame)."""
        n = self.plane_rotation()[:, 2]
        return np.asarray(n, np.float64), float(n @ np.asarray(self.centre_m))


def transfer(points_px: F64Array, obj: SceneObject, src: PinholeCamera, dst: PinholeCamera) -> F64Array:
    """Map pixels of ``obj`` seen by ``src`` to the pixels seeing the same object points in ``dst``."""
    n, d = obj.plane()
    rays_cam = np.hstack([points_px, np.ones((len(points_px), 1))]) @ np.linalg.inv(src.K).T
    rays = rays_cam @ src.R  # camera -> world directions (R^T applied on the right)
    c = src.centre_m
    s = (d - n @ c) / (rays @ n)
    world = c + rays * s[:, None]
    return dst.project(world)


@dataclass
class RenderedView:
    """One camera's render: BGR image, thermal image (deg C), and each object's projected vertices."""

    image: U8Array
    thermal_c: F32Array
    vertices_px: list[F64Array] = field(default_factory=list)


def render(
    camera: PinholeCamera,
    objects: Sequence[SceneObject],
    *,
    background_bgr: tuple[int, int, int] = (235, 235, 235),
    ambient_c: float = 18.0,
    noise_sigma: float = 0.0,
    seed: int = 0,
) -> RenderedView:
    """Rasterise ``objects`` (far to near, so near ones occlude) as seen by ``camera``."""
    img = np.empty((camera.height, camera.width, 3), np.uint8)
    img[:] = background_bgr
    thermal = np.full((camera.height, camera.width), ambient_c, np.float32)
    view = RenderedView(img, thermal)
    order = sorted(range(len(objects)), key=lambda i: -objects[i].centre_m[2])
    verts: dict[int, F64Array] = {}
    for i in order:
        obj = objects[i]
        uv = camera.project(obj.vertices_m())
        verts[i] = uv
        if not np.isfinite(uv).all():
            continue
        poly = np.round(uv * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(img, [poly], obj.colour_bgr, lineType=cv2.LINE_8, shift=_SHIFT)
        cv2.fillPoly(thermal, [poly], float(obj.temperature_c), lineType=cv2.LINE_8, shift=_SHIFT)
    view.vertices_px = [verts[i] for i in range(len(objects))]
    if noise_sigma > 0:
        rng = np.random.default_rng(seed)
        noisy = img.astype(np.float32) + rng.normal(0.0, noise_sigma, img.shape).astype(np.float32)
        view.image = np.clip(noisy, 0, 255).astype(np.uint8)
        view.thermal_c = thermal + rng.normal(0.0, 0.2, thermal.shape).astype(np.float32)
    return view


def thermal_to_u8(thermal_c: F32Array, low_c: float = 0.0, high_c: float = 51.0) -> U8Array:
    """Map deg C linearly to 0..255 (the 8-bit 'AGC off' output of a cheap thermal camera)."""
    scaled = (thermal_c - low_c) * (255.0 / (high_c - low_c))
    return np.asarray(np.clip(scaled, 0, 255), dtype=np.uint8)


def random_scene(
    n_objects: int,
    *,
    seed: int = 0,
    depth_range_m: tuple[float, float] = (0.8, 3.0),
    camera: PinholeCamera | None = None,
    right: PinholeCamera | None = None,
    size_m: tuple[float, float] = (0.06, 0.12),
    shapes: Sequence[str] = SHAPES,
) -> list[SceneObject]:
    """Non-overlapping shapes (in both views) at random depths, fully inside both images."""
    left_cam, right_cam = stereo_cameras() if camera is None or right is None else (camera, right)
    rng = np.random.default_rng(seed)
    placed: list[SceneObject] = []
    boxes: list[tuple[float, float, float, float]] = []
    attempts = 0
    while len(placed) < n_objects:
        attempts += 1
        if attempts > 5000:
            raise VisionError(f"could not place {n_objects} objects without overlap")
        z = float(rng.uniform(*depth_range_m))
        size = float(rng.uniform(*size_m)) * z / 1.5
        u = rng.uniform(0.08, 0.92) * left_cam.width
        v = rng.uniform(0.1, 0.9) * left_cam.height
        ray = np.linalg.inv(left_cam.K) @ np.array([u, v, 1.0])
        centre = ray / ray[2] * z
        obj = SceneObject(
            kind=str(rng.choice(list(shapes))),
            centre_m=(float(centre[0]), float(centre[1]), z),
            size_m=size,
            spin_rad=float(rng.uniform(0, 2 * np.pi)),
            colour_bgr=(30, 30, 30),
        )
        uv = np.vstack([left_cam.project(obj.vertices_m()), right_cam.project(obj.vertices_m())])
        lo, hi = uv.min(0) - 6, uv.max(0) + 6
        if lo[0] < 2 or lo[1] < 2 or hi[0] > left_cam.width - 3 or hi[1] > left_cam.height - 3:
            continue
        # Both views' boxes together, so no two objects touch in either image.
        box = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        if any(not (box[2] < b[0] or b[2] < box[0] or box[3] < b[1] or b[3] < box[1]) for b in boxes):
            continue
        placed.append(obj)
        boxes.append(box)
    return placed


def render_checkerboard(
    camera: PinholeCamera,
    board_R: F64Array,
    board_t: F64Array,
    *,
    inner: tuple[int, int] = (9, 6),
    square_m: float = 0.025,
    px_per_square: int = 40,
) -> U8Array:
    """Grey image of a checkerboard (``inner`` corners, white margin) posed at ``board_R``, ``board_t``.

    Board frame: origin at the first inner corner, x along ``inner[0]``, y along ``inner[1]``, z = 0;
    ``board_R @ X + board_t`` is the world frame.
    """
    cols, rows = inner[0] + 1, inner[1] + 1
    margin = px_per_square
    tex = np.full((rows * px_per_square + 2 * margin, cols * px_per_square + 2 * margin), 255, np.uint8)
    for r in range(rows):
        for c in range(cols):
            if (r + c) % 2 == 0:
                y0, x0 = margin + r * px_per_square, margin + c * px_per_square
                tex[y0 : y0 + px_per_square, x0 : x0 + px_per_square] = 0
    # texture pixel (0.5-centred) -> board metres: the first inner corner is at one square + margin.
    scale = square_m / px_per_square
    offset = (margin + px_per_square) * scale
    # OpenCV samples pixel centres at integer coordinates, so texel i spans [i - 0.5, i + 0.5].
    T = np.array([[scale, 0, 0.5 * scale - offset], [0, scale, 0.5 * scale - offset], [0, 0, 1.0]])
    Rw = camera.R @ board_R
    tw = camera.R @ board_t + camera.t
    H = camera.K @ np.column_stack([Rw[:, 0], Rw[:, 1], tw]) @ T
    out = cv2.warpPerspective(tex, H, (camera.width, camera.height), flags=cv2.INTER_LINEAR, borderValue=(128,))
    return np.asarray(out, dtype=np.uint8)


def ground_scene(
    n_objects: int,
    *,
    area_m: tuple[float, float, float, float],
    victims: int = 0,
    seed: int = 0,
    size_m: tuple[float, float] = (0.7, 1.2),
    gap_m: float = 1.5,
) -> list[SceneObject]:
    """Flat shapes lying on the ground (z = 0, facing up) inside ``area_m`` = (x0, y0, x1, y1) of the
    mission frame, at least ``gap_m`` apart edge to edge; the first ``victims`` are at 35 deg C (a body)."""
    x0, y0, x1, y1 = area_m
    if not (x1 > x0 and y1 > y0) or n_objects < 0 or victims < 0:
        raise VisionError(f"ground scene: bad area {area_m} or counts {n_objects}, {victims}")
    rng = np.random.default_rng(seed)
    placed: list[SceneObject] = []
    attempts = 0
    while len(placed) < n_objects:
        attempts += 1
        if attempts > 5000:
            raise VisionError(f"could not place {n_objects} objects {gap_m} m apart in {area_m}")
        size = float(rng.uniform(*size_m))
        x = float(rng.uniform(x0 + size, x1 - size))
        y = float(rng.uniform(y0 + size, y1 - size))
        if any(math.dist((x, y), o.centre_m[:2]) < size + o.size_m + gap_m for o in placed):
            continue
        warm = len(placed) < victims
        placed.append(
            SceneObject(
                kind=str(rng.choice(list(SHAPES))),
                centre_m=(x, y, 0.0),
                size_m=size,
                spin_rad=float(rng.uniform(0, 2 * np.pi)),
                tilt_rad=(math.pi, 0.0),  # the shape's normal points up (+z), towards a camera above
                colour_bgr=(30, 30, 30),
                temperature_c=35.0 if warm else 20.0,
                label="person" if warm else "debris",
            )
        )
    return placed
