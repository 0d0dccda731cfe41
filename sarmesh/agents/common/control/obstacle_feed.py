"""Feeds an :class:`~.avoidance.ObstacleMap` from the mesh: obstacle detections and an NCC map layer.

Zenoh callbacks only decode (the session does that) and enqueue; one named ``obstacles-<robot>``
thread applies updates, since inflating a map layer takes milliseconds to tens of milliseconds. The
layer is taken as a snapshot (queried at attach, and again whenever a delta does not apply on top of
the version held) plus deltas; detections accumulate, deduplicated by (robot, detection id) because
the outbox resends until acknowledged. Anything unusable is counted and logged, never applied.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from sarmesh.agents.common.control.avoidance import ObstacleMap
from sarmesh.agents.common.control.boustrophedon import Grid
from sarmesh.errors import MiddlewareError
from sarmesh.middleware import keys
from sarmesh.middleware.session import Session, Subscription
from sarmesh.middleware.stats import DROPS
from sarmesh.schemas.detections import Detection3D
from sarmesh.schemas.ncc import MapLayerDelta, MapLayerSnapshot

log = logging.getLogger(__name__)

_SNAPSHOT_TIMEOUT_S = 1.0
_STOP = object()


@dataclass(frozen=True)
class FeedConfig:
    """Which obstacles to take: ``sources`` "own" (this robot's vision) or "all"; ``layer`` "" = none."""

    robot_id: str
    sources: str = "all"
    min_confidence: float = 0.3
    layer: str = "occupancy"
    occupied_threshold: int = 50


@dataclass
class FeedStats:
    obstacles: int = 0
    duplicates: int = 0
    ignored: int = 0
    layer_updates: int = 0
    snapshot_requests: int = 0


class ObstacleFeed:
    """Subscribes on :meth:`attach`; :meth:`close` stops the worker (subscriptions belong to the session)."""

    def __init__(self, obstacles: ObstacleMap, cfg: FeedConfig) -> None:
        self.obstacles = obstacles
        self.cfg = cfg
        self.stats = FeedStats()
        self._queue: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._seen: set[tuple[str, str]] = set()
        self._session: Session | None = None
        self._subs: list[Subscription] = []
        self._layer_grid: Grid | None = None
        self._layer_data: npt.NDArray[np.float64] | None = None
        self._layer_version = -1
        self._thread: threading.Thread | None = None
        self.applied = threading.Event()  # set after each applied update (tests and tools wait on it)

    def attach(self, session: Session) -> None:
        if self._thread is not None:
            return
        self._session = session
        self._where = keys.detections_of_kind(session.mission, "obstacle")
        self._subs.append(session.subscribe(self._where, Detection3D, self._enqueue))
        if self.cfg.layer:
            key = keys.map_layer(session.mission, self.cfg.layer)
            self._subs.append(session.subscribe(key, MapLayerSnapshot | MapLayerDelta, self._enqueue, check=None))
        self._thread = threading.Thread(target=self._run, name=f"obstacles-{self.cfg.robot_id}", daemon=True)
        self._thread.start()

    def _enqueue(self, msg: object, key: str) -> None:
        self._queue.put(msg)

    def close(self) -> None:
        for sub in self._subs:
            sub.close()
        self._subs.clear()
        if self._thread is not None and self._thread.is_alive():
            self._queue.put(_STOP)
            if self._thread is not threading.current_thread():
                self._thread.join(timeout=2.0)

    # --- worker ------------------------------------------------------------------------------------
    def _run(self) -> None:
        if self.cfg.layer:
            self._request_snapshot()
        while True:
            msg = self._queue.get()
            if msg is _STOP:
                return
            try:
                if isinstance(msg, Detection3D):
                    self._on_detection(msg)
                elif isinstance(msg, MapLayerSnapshot):
                    self._on_snapshot(msg)
                elif isinstance(msg, MapLayerDelta):
                    self._on_delta(msg)
            except Exception as exc:  # one bad update must not end the feed
                DROPS.drop(f"obstacles/{self.cfg.robot_id}", "apply", f"{type(exc).__name__}: {exc}")
            self.applied.set()

    def _request_snapshot(self) -> None:
        session = self._session
        if session is None or not self.cfg.layer:
            return
        self.stats.snapshot_requests += 1
        try:
            replies = session.query(
                keys.map_layer(session.mission, self.cfg.layer), None, MapLayerSnapshot, _SNAPSHOT_TIMEOUT_S
            )
        except MiddlewareError as exc:
            # The NCC may be absent: keep what we have, take the next snapshot it publishes.
            log.info("obstacle feed %s: no %s snapshot: %s", self.cfg.robot_id, self.cfg.layer, exc)
            return
        for snap in replies:
            self._on_snapshot(snap)

    def _on_detection(self, d: Detection3D) -> None:
        where = self._where
        if d.kind != "obstacle" or (self.cfg.sources == "own" and d.robot_id != self.cfg.robot_id):
            return
        if d.frame != "mission":
            DROPS.drop(where, "frame", f"obstacle {d.robot_id}/{d.detection_id} in the {d.frame} frame")
            self.stats.ignored += 1
            return
        if d.confidence < self.cfg.min_confidence:
            self.stats.ignored += 1
            return
        ident = (d.robot_id, d.detection_id)
        if ident in self._seen:
            self.stats.duplicates += 1
            return
        x, y, _ = d.position_m
        if not (math.isfinite(x) and math.isfinite(y)):
            DROPS.drop(where, "position", f"obstacle {ident} at {d.position_m}")
            return
        self._seen.add(ident)
        self.obstacles.add_point(x, y)
        self.stats.obstacles += 1
        log.info("obstacle feed %s: obstacle %s at (%.2f, %.2f)", self.cfg.robot_id, ident, x, y)

    def _on_snapshot(self, snap: MapLayerSnapshot) -> None:
        if snap.version <= self._layer_version and self._layer_data is not None:
            return
        g = snap.grid
        dtype = {"int8": np.int8, "uint8": np.uint8, "int32": np.int32, "float32": np.float32}[snap.dtype]
        data = np.frombuffer(snap.data, dtype=dtype).astype(np.float64).reshape(g.height, g.width)
        self._layer_grid = Grid(g.origin_x_m, g.origin_y_m, g.cell_size_m, g.width, g.height)
        self._layer_data = data.copy()
        self._layer_version = snap.version
        self._apply_layer()

    def _on_delta(self, delta: MapLayerDelta) -> None:
        if delta.version <= self._layer_version:
            return
        data = self._layer_data
        if data is None or delta.base_version != self._layer_version:
            # A gap: deltas apply only on exactly their base version, so fetch the whole layer.
            self._request_snapshot()
            return
        h, w = data.shape
        bad = [(r, c) for r, c, _ in delta.cells if r >= h or c >= w]
        if bad:
            DROPS.drop(f"obstacles/{self.cfg.robot_id}", "delta", f"cells outside the {h}x{w} layer: {bad[:3]}")
            return
        for r, c, v in delta.cells:
            data[r, c] = v
        self._layer_version = delta.version
        self._apply_layer()

    def _apply_layer(self) -> None:
        assert self._layer_grid is not None and self._layer_data is not None
        rows, cols = np.nonzero(self._layer_data >= self.cfg.occupied_threshold)
        cells = list(zip(rows.tolist(), cols.tolist(), strict=True))
        self.obstacles.set_layer(self.cfg.layer, self._layer_grid, cells)
        self.stats.layer_updates += 1
