"""Capability-weighted coverage planning: one connected region and one coverage walk per robot.

Pipeline: platform masks → each robot's reachable piece of the map → cell classes by who can reach them →
min-makespan shares (:mod:`coverage_shares`, ∝ speed × sweep width, capped by endurance) → seeds (each
robot's cell; a ring around robots that start crowded together, :mod:`crowd_seeds`) → additively
weighted geodesic Voronoi tuned to the shares (:mod:`region_split`) → exact sizes by boundary moves
(:mod:`region_balance`; where the free space is tree-shaped and that gets stuck, whole spanning-tree
branches instead, :mod:`tree_partition`) → a coverage walk per region (:mod:`path_cover_walk` /
:mod:`cover_walk`, then 2-opt / Or-opt / Lin–Kernighan-style moves on its visiting order,
:mod:`walk_tour_search`) → one round of share correction so that walk lengths (not just region sizes)
balance (by whole 2×2 blocks where the split is made of them) → an iterated local search on whichever walk
is slowest. Re-plans after a loss also try keeping each survivor's leftovers (:mod:`remaining_split`,
:mod:`orphan_proximity_split`); the winner's walks then hand cells between each other (tail swaps and run
moves between walks, :mod:`walk_exchange`: a re-plan's regions need not stay connected), and the local
search runs after that choice, on the winner only.

Units: cells and seconds. A robot's rate is ``speed_mps × sweep_width_m / cell_size_m²`` cells per second,
its time is ``len(path) / rate`` (every visited cell, revisits and transit included). Re-planning after a
loss or a join is the same call with the already covered cells passed in and the robots' current cells.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from sarmesh.errors import PlanningError
from sarmesh.ncc.cover_walk import cover_walk
from sarmesh.ncc.coverage_shares import round_targets, solve_shares
from sarmesh.ncc.crowd_seeds import ring_seeds
from sarmesh.ncc.geodesic_distance import distances_from, step_distances
from sarmesh.ncc.grid_geometry import Cell, GridGeometry
from sarmesh.ncc.mission import PLATFORMS, MissionDefinition, Platform
from sarmesh.ncc.orphan_proximity_split import split_orphans_by_proximity
from sarmesh.ncc.path_cover_walk import grid_neighbours, path_cover_walk
from sarmesh.ncc.region_balance import balance_regions, is_simple
from sarmesh.ncc.region_split import repair_connectivity, tie_broken, tune_voronoi
from sarmesh.ncc.remaining_split import RemainingSplit, split_remaining
from sarmesh.ncc.tree_partition import tree_partition
from sarmesh.ncc.walk_exchange import exchange_walks
from sarmesh.ncc.walk_tour_search import shorten_walk

_FOUR = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], dtype=bool)
_BLOCK_SLACK = 0.01  # fraction of a target a whole-block split may miss it by before cells are moved
_RETRY_ERROR = 0.02  # worst share error after balancing that triggers a second split with farther seeds
_RETRY_BLOCK_ERROR = 0.05  # same, for the whole-block split before cell-level moves
_RETRY_SPACING = 8.0  # cells (blocks on the 2x2 grid)
_GIVE_UP = 0.3  # worst share error of the first Voronoi split beyond which it is not balanced before a retry
_TREE_MAX_SLACK = 0.3  # widest share window (fraction of a target) the spanning-tree split is tried with
_TREE_SLACK_STEP = 0.004
_NEAR_EXACT = 1.05  # path-cover walks within this factor of the region size skip the Warnsdorff alternative
_LARGE_MAP_CELLS = 10_000  # cells to cover from which walks are searched only once (planner time)
_SHARE_LIMIT = -0.5  # cells: a corrected split's worst |size - target| stays this far inside 2 % of the target
# Most a target may shift (fraction) so that walk times, not sizes, balance: by whole blocks (walks stay
# Hamiltonian) nearly the whole 2 % share tolerance; by cells (every moved cell can add revisits) less.
_SHIFT_BLOCKS = 0.018
_SHIFT_CELLS = 0.01
_SEED_SPACING = 3.0  # cells; closer seeds make the Voronoi offsets too coarse to balance
_EXCHANGE_S = 0.1  # most seconds a re-plan's walks spend exchanging cells (a cap for slow machines)
_BUDGET_SEARCH = 0.8  # fraction of a planning budget the searches may use


@dataclass(frozen=True)
class PlannerRobot:
    """What the planner needs to know about one robot (from its descriptor's survey.area capability)."""

    robot_id: str
    platform: Platform
    cell: Cell
    speed_mps: float
    sweep_width_m: float
    endurance_s: float | None = None

    def __post_init__(self) -> None:
        if not self.robot_id:
            raise PlanningError("robot id must not be empty")
        if self.platform not in PLATFORMS:
            raise PlanningError(f"robot {self.robot_id}: platform must be one of {PLATFORMS}, got {self.platform!r}")
        for name in ("speed_mps", "sweep_width_m"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise PlanningError(f"robot {self.robot_id}: {name} must be a positive number, got {v!r}")
        if self.endurance_s is not None and not (math.isfinite(self.endurance_s) and self.endurance_s > 0):
            raise PlanningError(
                f"robot {self.robot_id}: endurance_s must be positive or None, got {self.endurance_s!r}"
            )

    def rate(self, cell_size_m: float) -> float:
        """Cells searched per second."""
        return self.speed_mps * self.sweep_width_m / (cell_size_m * cell_size_m)

    def cap(self, cell_size_m: float) -> float:
        """Most cells one battery covers (inf without an endurance)."""
        return math.inf if self.endurance_s is None else self.endurance_s * self.rate(cell_size_m)


@dataclass(frozen=True)
class RobotPlan:
    """One robot's share: its region (cells to search), its walk, and the time that takes."""

    robot_id: str
    cells: tuple[Cell, ...]
    path: tuple[Cell, ...]
    target_cells: float
    start: Cell
    rate_cells_per_s: float

    @property
    def time_s(self) -> float:
        """Seconds to walk ``path`` at the robot's rate (every visited cell counts)."""
        return len(self.path) / self.rate_cells_per_s


@dataclass(frozen=True, eq=False)
class CoveragePlan:
    """A whole split. ``owner`` is H × W: robot index in ``robots`` for cells to search, −1 elsewhere."""

    grid: GridGeometry
    robots: tuple[RobotPlan, ...]
    owner: npt.NDArray[np.int32]
    unreachable: tuple[Cell, ...]
    left_over: tuple[Cell, ...]
    lower_bound_s: float
    planning_s: float
    notes: tuple[str, ...] = field(default=())

    @property
    def makespan_s(self) -> float:
        """Time of the slowest robot to finish its walk."""
        return max((r.time_s for r in self.robots if r.path), default=0.0)

    def robot(self, robot_id: str) -> RobotPlan:
        """The plan of ``robot_id``; raises PlanningError for an unknown id."""
        for r in self.robots:
            if r.robot_id == robot_id:
                return r
        raise PlanningError(f"robot {robot_id!r} is not in this plan")


@dataclass(frozen=True, eq=False)
class _BlockSplit:
    """A split of the 2×2-block grid: owner and keys (dist + offset) per block, block seeds, cover cells per block."""

    owner: npt.NDArray[np.int32]
    keys: npt.NDArray[np.float64]
    seeds: tuple[Cell, ...]
    weight: npt.NDArray[np.float64]
    offsets: npt.NDArray[np.float64]
    gave_up: bool = False


@dataclass(frozen=True, eq=False)
class _Split:
    """One split attempt: cell owner, final seeds, keys (dist + offset), notes, the share error before cell
    moves, the block split it came from (if any), and whether balancing was skipped as hopeless."""

    owner: npt.NDArray[np.int32]
    seeds: list[Cell]
    keys: npt.NDArray[np.float64]
    notes: list[str]
    coarse_err: float
    coarse: _BlockSplit | None
    gave_up: bool


def _snap(cell: Cell, mask: npt.NDArray[np.bool_], nearest: npt.NDArray[np.intp]) -> Cell:
    h, w = mask.shape
    r = min(max(cell[0], 0), h - 1)
    c = min(max(cell[1], 0), w - 1)
    return (int(nearest[0, r, c]), int(nearest[1, r, c]))


def _spread_seeds(
    starts: Sequence[Cell], masks: Sequence[npt.NDArray[np.bool_]], spacing: float = _SEED_SPACING
) -> list[Cell]:
    """Seeds for the Voronoi: each robot's cell, or where robots crowd together a ring around the crowd
    (:mod:`crowd_seeds`), failing that the free cell nearby farthest from the seeds placed so far."""
    ring = ring_seeds(starts, masks, spacing)
    for i, q in enumerate(ring):
        if q is not None and q in ring[:i]:
            ring[i] = None
    seeds: list[Cell] = [q for q in ring if q is not None]
    out: list[Cell] = []
    for s, mask, placed in zip(starts, masks, ring, strict=True):
        if placed is not None:
            out.append(placed)
            continue
        if all(math.dist(s, q) >= spacing for q in seeds):
            seeds.append(s)
            out.append(s)
            continue
        h, w = mask.shape
        rad = max(6, int(2 * spacing))
        r0, r1 = max(0, s[0] - rad), min(h, s[0] + rad + 1)
        c0, c1 = max(0, s[1] - rad), min(w, s[1] + rad + 1)
        local = mask[r0:r1, c0:c1]
        labels, _ = ndimage.label(local, structure=_FOUR)
        same = labels == labels[s[0] - r0, s[1] - c0]
        rr, cc = np.nonzero(same)
        rr, cc = rr + r0, cc + c0
        taken = {q for q in seeds}
        best, best_key = s, (-1.0, 0.0)
        for r, c in zip(rr.tolist(), cc.tolist(), strict=True):
            if (r, c) in taken:
                continue
            gap = min((math.dist((r, c), q) for q in seeds), default=math.inf)
            key = (min(gap, spacing), -math.dist((r, c), s))
            if key > best_key:
                best, best_key = (r, c), key
        seeds.append(best)
        out.append(best)
    return out


def _spread_block_seeds(
    starts: Sequence[Cell], masks: Sequence[npt.NDArray[np.bool_]], spacing: float = _SEED_SPACING
) -> list[Cell]:
    """Seeds spread on the 2×2-block grid, mapped back to a traversable cell of each chosen block."""
    h, w = masks[0].shape
    h2, w2 = (h + 1) // 2, (w + 1) // 2
    coarse: list[npt.NDArray[np.bool_]] = []
    for m in masks:
        pad = np.zeros((h2 * 2, w2 * 2), dtype=bool)
        pad[:h, :w] = m
        coarse.append(np.asarray(pad.reshape(h2, 2, w2, 2).any(axis=(1, 3))))
    cseeds = _spread_seeds([(s[0] // 2, s[1] // 2) for s in starts], coarse, spacing)
    out = []
    for (br, bc), s, m in zip(cseeds, starts, masks, strict=True):
        if (s[0] // 2, s[1] // 2) == (br, bc):
            out.append(s)
            continue
        cells = [(r, c) for r in (2 * br, 2 * br + 1) for c in (2 * bc, 2 * bc + 1) if r < h and c < w and m[r, c]]
        out.append(min(cells, key=lambda rc: math.dist(rc, s)) if cells else s)
    return out


def _worst_share_error(owner: npt.NDArray[np.int32], cover: npt.NDArray[np.bool_], targets: Sequence[int]) -> float:
    """Largest |cells − target| ÷ target over the territories."""
    sizes = np.bincount(owner[cover & (owner >= 0)], minlength=len(targets))
    return max(abs(int(n) - t) / max(t, 1) for n, t in zip(sizes.tolist(), targets, strict=False))


def _share_error(owner: npt.NDArray[np.int32], cover: npt.NDArray[np.bool_], targets: Sequence[float]) -> float:
    """Largest |cells − target| − 2 % of the target, in cells, over the territories (≤ 0: all within 2 %)."""
    sizes = np.bincount(owner[cover & (owner >= 0)], minlength=len(targets))
    return max(abs(int(n) - t) - 0.02 * t for n, t in zip(sizes.tolist(), targets, strict=False))


def _near_targets(
    owner: npt.NDArray[np.int32], cover: npt.NDArray[np.bool_], targets: Sequence[int], slack: float
) -> bool:
    """Whether every territory holds its target number of cover cells within ``slack`` (fraction) or 2 cells,
    and (small territories) within the 2 % share tolerance, 1 cell at least, less the targets' rounding."""
    sizes = np.bincount(owner[cover & (owner >= 0)], minlength=len(targets))
    return all(
        abs(int(n) - t) <= min(max(slack * t, 2.0), max(0.02 * t, 1.0) - 0.5)
        for n, t in zip(sizes.tolist(), targets, strict=False)
    )


def _trim_to_caps(
    owner: npt.NDArray[np.int32],
    cover: npt.NDArray[np.bool_],
    keys: npt.NDArray[np.float64],
    caps: Sequence[int],
    seeds: Sequence[Cell],
) -> npt.NDArray[np.int32]:
    """Drop each robot's farthest cells (keeping its territory connected) until it fits its cap."""
    out = owner.copy()
    for i, cap in enumerate(caps):
        mine = (out == i) & cover
        excess = int(mine.sum()) - cap
        if excess <= 0:
            continue
        rr, cc = np.nonzero(mine)
        order = np.argsort(-keys[i, rr, cc])
        for _ in range(4):
            for r, c in zip(rr[order].tolist(), cc[order].tolist(), strict=True):
                if excess <= 0:
                    break
                if out[r, c] == i and (r, c) != seeds[i] and is_simple(out, r, c):
                    out[r, c] = -3
                    excess -= 1
            if excess <= 0:
                break
    return out


def _best_walk(
    region: npt.NDArray[np.bool_],
    traversable: npt.NDArray[np.bool_],
    start: Cell,
    nbrs: list[tuple[int, ...]],
    deep: bool = True,
    search: bool = True,
    kicks: bool = False,
    deadline: float | None = None,
) -> list[Cell]:
    """The shorter of the path-cover walk (exact on STC-friendly maps) and the Warnsdorff walk (better on noise),
    then shortened by 2-opt / Or-opt on its visiting order (:mod:`walk_tour_search`; ``deep`` adds its depth-2
    moves, ``kicks`` an iterated local search, none of it past ``deadline``) if it has revisits; without
    ``search``, the shorter walk as it is."""
    n = int(region.sum())
    a = path_cover_walk(region, traversable, start, nbrs)
    if len(a) <= n + 1:
        return a
    if not search:
        if len(a) <= _NEAR_EXACT * n + 2:
            return a
        b = cover_walk(region, traversable, start, nbrs)
        return a if len(a) <= len(b) else b
    if len(a) <= _NEAR_EXACT * n + 2:
        # Few revisits (broken blocks): Warnsdorff's walk is rarely better here and costs as much again, and
        # the depth-2 moves rarely pay for their time.
        return shorten_walk(a, region, traversable, nbrs, deep=False, deadline=deadline)
    b = cover_walk(region, traversable, start, nbrs)
    best = a if len(a) <= len(b) else b
    return shorten_walk(best, region, traversable, nbrs, deep=deep, kicks=kicks, deadline=deadline)


def _block_aligned(cover: npt.NDArray[np.bool_], masks: Sequence[npt.NDArray[np.bool_]]) -> float:
    """Fraction of cover cells lying in 2×2 blocks (even-aligned) that are wholly cover and wholly traversable."""
    h, w = cover.shape
    if h < 2 or w < 2:
        return 0.0
    h2, w2 = h // 2 * 2, w // 2 * 2
    ok = cover[:h2, :w2].copy()
    for m in masks:
        ok &= m[:h2, :w2]
    whole = ok.reshape(h2 // 2, 2, w2 // 2, 2).all(axis=(1, 3))
    return float(whole.sum() * 4) / max(int(cover.sum()), 1)


def _split_blocks(
    cover: npt.NDArray[np.bool_],
    robots: Sequence[PlannerRobot],
    trav: dict[Platform, npt.NDArray[np.bool_]],
    seeds: Sequence[Cell],
    targets: Sequence[int],
    give_up: float | None = None,
) -> _BlockSplit:
    """Voronoi + balance on the grid of 2×2 blocks, each weighted by its cover cells; without the balance
    (``gave_up``) where the Voronoi split misses some target by more than ``give_up`` (fraction)."""
    h, w = cover.shape
    h2, w2 = (h + 1) // 2, (w + 1) // 2

    def pool(m: npt.NDArray[np.bool_]) -> npt.NDArray[np.float64]:
        pad = np.zeros((h2 * 2, w2 * 2), dtype=np.float64)
        pad[:h, :w] = m
        return np.asarray(pad.reshape(h2, 2, w2, 2).sum(axis=(1, 3)))

    weight = pool(cover)
    ccover = weight > 0
    k = len(robots)
    cseeds = [(s[0] // 2, s[1] // 2) for s in seeds]
    if len(set(cseeds)) < len(cseeds):
        raise PlanningError("two robots share a 2x2 block seed")  # _spread_block_seeds prevents this
    dist = np.full((k, h2, w2), np.inf)
    for p, m in trav.items():
        members = [i for i, r in enumerate(robots) if r.platform == p]
        cm = pool(m) > 0
        for i in members:
            cm[cseeds[i]] = True
        dist[members] = distances_from(cm, [cseeds[i] for i in members])
    dist = tie_broken(dist, cseeds)
    split = tune_voronoi(dist, ccover, targets, weights=weight)
    owner = repair_connectivity(split.owner, dist, split.offsets, cseeds)
    keys = dist + split.offsets[:, None, None]
    sizes = np.bincount(owner[ccover & (owner >= 0)], weights=weight[ccover & (owner >= 0)], minlength=k)
    t = np.maximum(np.asarray(targets, dtype=np.float64), 1.0)
    if give_up is not None and float(np.max(np.abs(sizes - t) / t)) > give_up:
        return _BlockSplit(owner, keys, tuple(cseeds), weight, split.offsets, gave_up=True)
    owner = balance_regions(owner, ccover, keys, targets, cseeds, weights=weight)
    return _BlockSplit(owner=owner, keys=keys, seeds=tuple(cseeds), weight=weight, offsets=split.offsets)


def _tree_split(
    cover: npt.NDArray[np.bool_],
    robots: Sequence[PlannerRobot],
    starts: Sequence[Cell],
    trav: dict[Platform, npt.NDArray[np.bool_]],
    targets: Sequence[float],
) -> tuple[npt.NDArray[np.int32], list[Cell]] | None:
    """A :mod:`tree_partition` split with every share within 2 % of its target, and a seed inside each part."""
    _, n = ndimage.label(cover, structure=_FOUR)
    if n != 1:
        return None
    ((mask,),) = (tuple(trav.values()),)
    steps = step_distances(mask, list(starts))

    def attempt(frac: float) -> npt.NDArray[np.int32] | None:
        windows = []
        for t in targets:
            slack = max(frac * t, 1.0)
            windows.append((math.ceil(t - slack - 1e-9), math.floor(t + slack + 1e-9)))
        return tree_partition(cover, starts, windows, steps)

    # 2 % first; on some trees no connected split gets that close (every split is a set of cut edges), so
    # then bisect on the window for the tightest one the branch search can meet.
    owner = attempt(_RETRY_ERROR)
    if owner is None:
        lo, hi = _RETRY_ERROR, _TREE_MAX_SLACK
        owner = attempt(hi)
        if owner is None:
            return None
        while hi - lo > _TREE_SLACK_STEP:
            mid = 0.5 * (lo + hi)
            found = attempt(mid)
            if found is None:
                lo = mid
            else:
                hi, owner = mid, found
    seeds = []
    for i in range(len(robots)):
        d = np.where(owner == i, steps[i], np.inf)
        seeds.append(tuple(int(v) for v in np.unravel_index(int(np.argmin(d)), d.shape)))
    return owner, seeds  # type: ignore[return-value]


def _keep_previous(
    previous: CoveragePlan | None,
    robots: Sequence[PlannerRobot],
    cover: npt.NDArray[np.bool_],
    elig: npt.NDArray[np.bool_],
    starts: Sequence[Cell],
    rates: Sequence[float],
    trav: dict[Platform, npt.NDArray[np.bool_]],
    nbrs: dict[Platform, list[tuple[int, ...]]],
    trimming: bool,
    deadline: float | None,
) -> RemainingSplit | None:
    """The better keep-your-own-cells candidate (orphans cut by remaining time along one walk, or handed out by
    proximity to each survivor's leftovers), or None where it does not apply (joins, mixed platforms, caps).
    Walks are not searched past ``deadline``, and the proximity candidate is not tried after it."""
    if previous is None or trimming or len(trav) != 1 or previous.owner.shape != cover.shape:
        return None
    index = {rp.robot_id: i for i, rp in enumerate(previous.robots)}
    if any(r.robot_id not in index for r in robots):
        return None  # a newcomer has no cells of its own: only a full re-split gives it a share
    ((platform, mask),) = trav.items()
    own = [cover & elig[i] & (previous.owner == index[r.robot_id]) for i, r in enumerate(robots)]

    done: dict[tuple[bytes, Cell], list[Cell]] = {}

    def quick(region: npt.NDArray[np.bool_], start: Cell) -> list[Cell]:
        # The cutting rounds often come back to the same region; its walk is kept.
        key = (np.packbits(region).tobytes(), start)
        if key not in done:
            done[key] = _best_walk(region, mask, start, nbrs[platform], deep=False, deadline=deadline)
        return list(done[key])

    def polish(path: list[Cell], region: npt.NDArray[np.bool_]) -> list[Cell]:
        return shorten_walk(path, region, mask, nbrs[platform], deadline=deadline)

    # Quick walks while cutting (many candidates); each survivor's final walk gets the full search once.
    current = {r.robot_id for r in robots}
    lost = [rp.path for rp in previous.robots if rp.robot_id not in current]
    # The lost robots' planned walks, one after another: what is left of them is a ready orphan walk.
    orders = [[c for path in lost for c in path]] if lost else []
    by_time = split_remaining(
        cover,
        own,
        starts,
        rates,
        mask,
        quick,
        polish,
        orphan_orders=orders,
        deadline=deadline,
        traversable_nbrs=nbrs[platform],
    )
    late = deadline is not None and time.perf_counter() > deadline
    by_place = None if late else split_orphans_by_proximity(cover, own, starts, rates, mask, quick, polish)
    options = [s for s in (by_time, by_place) if s is not None]
    if not options:
        return None
    return min(options, key=lambda s: max(len(p) / rt for p, rt in zip(s.paths, rates, strict=True)))


def plan_coverage(
    mission: MissionDefinition,
    robots: Sequence[PlannerRobot],
    covered: npt.NDArray[np.bool_] | None = None,
    balance_paths: bool = True,
    previous: CoveragePlan | None = None,
    budget_s: float | None = None,
) -> CoveragePlan:
    """Split the not-yet-covered searchable cells among ``robots`` from their current cells.

    With ``previous`` (the plan being replaced, e.g. after a robot was lost), a second candidate keeps
    each robot's uncovered cells of its previous region and splits only the rest by remaining time
    (:mod:`remaining_split`); the candidate with the smaller makespan is kept, and its walks exchange tails
    and runs of cells where that lowers the makespan (:mod:`walk_exchange`). Regions of such a re-plan may
    be disconnected and its shares may move off ``target_cells``: every cell is still searched exactly once.

    ``budget_s`` bounds the time spent searching for shorter walks and better cuts (for re-plans that must
    be quick whatever the map): past it every search stops with the best it has, so a plan always comes
    back, a little later than the budget (what is left is construction, not search), possibly longer.

    Raises PlanningError when there is nothing to plan for: no robot, duplicate ids, or no robot able to
    reach any cell to search. Cells no robot can reach are returned in ``unreachable``; cells beyond the
    fleet's endurance in ``left_over``.
    """
    t0 = time.perf_counter()
    # Searches stop short of the budget: building the plan from what they found takes the rest.
    deadline = None if budget_s is None else t0 + _BUDGET_SEARCH * budget_s
    if not robots:
        raise PlanningError("no robot available to cover the area")
    ids = [r.robot_id for r in robots]
    if len(set(ids)) != len(ids):
        raise PlanningError(f"duplicate robot ids in fleet: {sorted({i for i in ids if ids.count(i) > 1})}")
    grid = mission.grid
    done = np.zeros(grid.shape, dtype=bool) if covered is None else np.asarray(covered, dtype=bool)
    if done.shape != grid.shape:
        raise PlanningError(f"covered mask has shape {done.shape}, grid is {grid.shape}")
    cover = mission.coverable() & ~done
    if not cover.any():
        raise PlanningError("nothing left to cover")
    k = len(robots)
    notes: list[str] = []
    trav: dict[Platform, npt.NDArray[np.bool_]] = {}
    labels: dict[Platform, npt.NDArray[np.int32]] = {}
    nearest: dict[Platform, npt.NDArray[np.intp]] = {}
    for p in {r.platform for r in robots}:
        m = mission.traversable(p)
        if not m.any():
            raise PlanningError(f"no cell of the map is traversable for {p} robots")
        trav[p] = m
        labels[p] = ndimage.label(m, structure=_FOUR)[0].astype(np.int32)
        nearest[p] = ndimage.distance_transform_edt(~m, return_distances=False, return_indices=True)
    starts = [_snap(r.cell, trav[r.platform], nearest[r.platform]) for r in robots]
    for r, s in zip(robots, starts, strict=True):
        if s != r.cell:
            notes.append(f"{r.robot_id}: start {r.cell} is not traversable; using nearest cell {s}")
    elig = np.zeros((k, *grid.shape), dtype=bool)
    for i, (r, s) in enumerate(zip(robots, starts, strict=True)):
        lab = labels[r.platform]
        elig[i] = cover & mission.coverable(r.platform) & (lab == lab[s])
    reachable = elig.any(axis=0)
    unreachable = cover & ~reachable
    if not reachable.any():
        raise PlanningError(
            f"no robot can reach any of the {int(cover.sum())} cells to cover "
            f"(fleet platforms: {sorted({r.platform for r in robots})})"
        )
    if unreachable.any():
        notes.append(f"{int(unreachable.sum())} cells to cover are unreachable for this fleet")
    cover = cover & reachable
    cell_size = grid.cell_size_m
    rates = [r.rate(cell_size) for r in robots]
    caps = [r.cap(cell_size) for r in robots]
    rows, inverse = np.unique(elig[:, cover].T, axis=0, return_inverse=True)
    class_sizes = np.bincount(inverse.ravel(), minlength=len(rows)).tolist()
    shares = solve_shares(class_sizes, rows.tolist(), rates, caps)
    targets = round_targets(shares.targets)
    n_cover = int(cover.sum())
    trimming = sum(targets) < n_cover
    if trimming:
        notes.append(f"{n_cover - sum(targets)} cells exceed the fleet's endurance and are left over")
        scale = n_cover / max(sum(shares.targets), 1e-9)
        split_targets = round_targets([t * scale for t in shares.targets])
    else:
        split_targets = targets
    masks = [trav[r.platform] for r in robots]
    blocks = _block_aligned(cover, masks) >= 0.9

    def expand(
        coarse: _BlockSplit, seeds: list[Cell], dist: npt.NDArray[np.float64]
    ) -> tuple[npt.NDArray[np.int32], list[Cell], npt.NDArray[np.float64]]:
        """Cell owner of a block split; seeds re-anchored (and their distances redone) where blocks moved them."""
        seeds = list(seeds)
        dist = dist.copy()
        for i, (br, bc) in enumerate(coarse.seeds):
            if (seeds[i][0] // 2, seeds[i][1] // 2) == (br, bc):
                continue
            # Block balancing moved this seed; re-anchor it on a traversable cell of its new block.
            cand = [
                (r, c)
                for r in (2 * br, 2 * br + 1)
                for c in (2 * bc, 2 * bc + 1)
                if r < grid.height and c < grid.width and masks[i][r, c]
            ]
            if cand:
                seeds[i] = cand[0]
                dist[i] = tie_broken(distances_from(masks[i], [seeds[i]]), [seeds[i]])[0]
        owner = np.kron(coarse.owner, np.ones((2, 2), dtype=np.int32))[: grid.height, : grid.width]
        owner = np.where(np.isfinite(dist).any(axis=0), owner, -1).astype(np.int32)
        for i in range(k):
            owner[(owner == i) & ~np.isfinite(dist[i])] = -1
        return repair_connectivity(owner, dist, 2.0 * coarse.offsets, seeds), seeds, dist

    def seeds_for(spacing: float) -> list[Cell]:
        return _spread_block_seeds(starts, masks, spacing) if blocks else _spread_seeds(starts, masks, spacing)

    def split(spacing: float, give_up: float | None = None) -> _Split:
        """Seeds, Voronoi, balance. With ``give_up``, a Voronoi split that misses a target by more than that
        fraction is returned unbalanced (balancing a hopeless split is what costs; farther seeds come next)."""
        notes: list[str] = []
        seeds = seeds_for(spacing)
        dist = np.full((k, *grid.shape), np.inf)
        for p, mask in trav.items():
            members = [i for i, r in enumerate(robots) if r.platform == p]
            dist[members] = distances_from(mask, [seeds[i] for i in members])
        dist = tie_broken(dist, seeds)
        coarse: _BlockSplit | None = None
        if blocks:
            # Split whole 2×2 blocks first so regions are unions of whole blocks: their walks can then be
            # Hamiltonian (STC's property); the cell-level pass below only fixes the last few cells.
            coarse = _split_blocks(cover, robots, trav, seeds, split_targets, give_up)
            owner, seeds, dist = expand(coarse, seeds, dist)
            offsets = 2.0 * coarse.offsets
            notes.append("split on 2x2 blocks")
        else:
            vor = tune_voronoi(dist, cover, split_targets)
            owner = repair_connectivity(vor.owner, dist, vor.offsets, seeds)
            offsets = vor.offsets
        keys = dist + offsets[:, None, None]
        coarse_err = _worst_share_error(owner, cover, split_targets)
        if (coarse is not None and coarse.gave_up) or (give_up is not None and coarse_err > give_up):
            return _Split(owner, seeds, keys, notes, coarse_err, coarse, gave_up=True)
        if not (blocks and _near_targets(owner, cover, split_targets, _BLOCK_SLACK)):
            # Cell-level moves break whole blocks (each broken block costs revisits), so a block split already
            # near its targets is kept as it is.
            owner = balance_regions(owner, cover, keys, split_targets, seeds)
        return _Split(owner, seeds, keys, notes, coarse_err, coarse, gave_up=False)

    def rebalance(
        owner: npt.NDArray[np.int32], seeds: list[Cell], coarse: _BlockSplit | None, new_targets: list[int]
    ) -> npt.NDArray[np.int32]:
        """The split moved to ``new_targets``; by whole blocks where it came from a block split (cell moves
        break blocks, and every broken block costs revisits)."""
        if coarse is None:
            return balance_regions(owner, cover, keys, new_targets, list(seeds))
        block_seeds = list(coarse.seeds)
        moved = balance_regions(
            coarse.owner, coarse.weight > 0, coarse.keys, new_targets, block_seeds, weights=coarse.weight
        )
        shifted = _BlockSplit(moved, coarse.keys, tuple(block_seeds), coarse.weight, coarse.offsets)
        offsets = 2.0 * coarse.offsets[:, None, None]
        out, out_seeds, out_dist = expand(shifted, seeds, keys - offsets)
        if not _near_targets(out, cover, new_targets, _BLOCK_SLACK):
            out = balance_regions(out, cover, out_dist + offsets, new_targets, out_seeds)
        return out

    first = split(_SEED_SPACING, _GIVE_UP)
    best = first
    err = _worst_share_error(first.owner, cover, split_targets)
    stuck = first.gave_up or err > _RETRY_ERROR or (blocks and first.coarse_err > _RETRY_BLOCK_ERROR)
    # Balancing got stuck (typically a robot walled in by crowded neighbours), or whole-block balancing did
    # and cell moves had to make up for it (revisits), or the Voronoi split was hopeless (crowds): seeds
    # farther apart, unless that changes no seed.
    respread = stuck and seeds_for(_RETRY_SPACING) != seeds_for(_SEED_SPACING)
    if respread:
        retry = split(_RETRY_SPACING)
        err2 = _worst_share_error(retry.owner, cover, split_targets)
        if first.gave_up and err2 > _RETRY_ERROR:
            # Farther seeds did not do it either: balance the first split after all.
            best = split(_SEED_SPACING)
            err = _worst_share_error(best.owner, cover, split_targets)
        if best.gave_up or err2 < err or (err2 <= _RETRY_ERROR and retry.coarse_err < best.coarse_err):
            best, err = retry, err2
            retry.notes.append(f"seeds re-spread {_RETRY_SPACING:.0f} cells apart")
    elif first.gave_up:
        best = split(_SEED_SPACING)
        err = _worst_share_error(best.owner, cover, split_targets)
    owner, seeds, keys, split_notes, coarse = best.owner, best.seeds, best.keys, best.notes, best.coarse
    tree_split = False
    if err > _RETRY_ERROR and not trimming and len(trav) == 1:
        # Still off target: typical of tree-shaped free space (mazes), where every boundary cell is a cut
        # vertex. Cut whole branches of a spanning tree instead.
        tree = _tree_split(cover, robots, starts, trav, shares.targets)
        if tree is not None and _worst_share_error(tree[0], cover, split_targets) < err:
            owner, seeds = tree
            tree_split = True
            split_notes.append("split by cutting spanning-tree branches")
    notes.extend(split_notes)
    if trimming:
        owner = _trim_to_caps(owner, cover, keys, targets, seeds)

    nbrs = {p: grid_neighbours(m) for p, m in trav.items()}

    done_walks: dict[tuple[int, bool, bytes], list[Cell]] = {}

    def walks(own: npt.NDArray[np.int32], search: bool = True) -> list[list[Cell]]:
        out = []
        for i, r in enumerate(robots):
            region = (own == i) & cover
            key = (i, search, np.packbits(region).tobytes())
            if key not in done_walks:
                # Unchanged regions (e.g. in the share-correction round) keep their walk.
                done_walks[key] = (
                    _best_walk(region, trav[r.platform], starts[i], nbrs[r.platform], search=search, deadline=deadline)
                    if region.any()
                    else [starts[i]]
                )
            out.append(done_walks[key])
        return out

    # Large maps: the correction round compares walks before the local search (most of the time there),
    # which then runs only on the walks that set the makespan.
    quick = n_cover >= _LARGE_MAP_CELLS
    # Re-plans with a previous plan weigh this split against keep-your-own ones: unsearched walks will do to
    # compare (the winner's slowest walks are searched below).
    search = not quick and previous is None

    def late() -> bool:
        return deadline is not None and time.perf_counter() > deadline

    def fresh(owner: npt.NDArray[np.int32]) -> tuple[npt.NDArray[np.int32], list[list[Cell]]]:
        """This split's walks, after one round correcting its targets by the walks' revisits and transit."""
        paths = walks(owner, search=search)
        if not balance_paths or k == 1 or trimming or tree_split or late():
            return owner, paths
        # Revisits and transit differ per region: shift targets so walk times, not sizes, balance.
        extra = np.array([len(p) - int(((owner == i) & cover).sum()) for i, p in enumerate(paths)], dtype=float)
        rate = np.asarray(rates)
        share_of_extra = rate / rate.sum() * extra.sum()
        base = np.asarray(split_targets, dtype=float)
        shift = _SHIFT_BLOCKS if coarse is not None else _SHIFT_CELLS
        corrected = np.clip(base + share_of_extra - extra, base * (1 - shift), base * (1 + shift))
        new_targets = round_targets((corrected * (base.sum() / corrected.sum())).tolist())
        if new_targets != list(split_targets):
            owner2 = rebalance(owner, seeds, coarse, new_targets)
            # Shares must stay within 2 % of the capability targets; whole-block moves can overshoot a shift.
            if _share_error(owner2, cover, shares.targets) <= _SHARE_LIMIT:
                paths2 = walks(owner2, search=search)
                old = max(len(p) / rt for p, rt in zip(paths, rates, strict=True))
                new = max(len(p) / rt for p, rt in zip(paths2, rates, strict=True))
                if new < old:
                    return owner2, paths2
        return owner, paths

    def keep_own() -> RemainingSplit | None:
        return _keep_previous(previous, robots, cover, elig, starts, rates, trav, nbrs, trimming, deadline)

    kept: RemainingSplit | None
    if deadline is None:
        owner, paths = fresh(owner)
        kept = keep_own()
    else:
        # Under a budget the keep-your-own candidate (nearly always the shorter after a drop-out) goes
        # first; the fresh split's walks only when time is left, or when there is no such candidate.
        kept = keep_own()
        if kept is None or not late():
            owner, paths = fresh(owner)
        else:
            paths = [list(p) for p in kept.paths]
            owner = kept.owner
            notes.append("kept each robot's remaining cells; split the orphaned cells by remaining time")
            kept = None
    if kept is not None:
        old_t = max(len(p) / rt for p, rt in zip(paths, rates, strict=True))
        new_t = max(len(p) / rt for p, rt in zip(kept.paths, rates, strict=True))
        if new_t < old_t:
            owner, paths = kept.owner, [list(p) for p in kept.paths]
            notes.append("kept each robot's remaining cells; split the orphaned cells by remaining time")
    if previous is not None and k > 1 and not trimming and len(trav) == 1 and not late():
        # A re-plan's regions need not be connected: cut the walks elsewhere where that ends them sooner.
        ((mask,),) = (tuple(trav.values()),)
        ((mask_nbrs,),) = (tuple(nbrs.values()),)
        exchanged = exchange_walks(
            paths,
            np.where(cover & (owner >= 0), owner, -1).astype(np.int32),
            rates,
            mask,
            mask_nbrs,
            lambda path, region: shorten_walk(path, region, mask, mask_nbrs, deep=False, deadline=deadline),
            deadline=min(time.perf_counter() + _EXCHANGE_S, math.inf if deadline is None else deadline),
        )
        owner, paths = exchanged.owner, [list(p) for p in exchanged.paths]
    # Only the slowest walk sets the makespan: search it harder (large maps: at all), then whichever is
    # slowest next, until the slowest one has been searched. Done after choosing between a fresh split and
    # the keep-your-own one, so that only the winner pays for it.
    searched: set[int] = set()
    while True:
        slowest = max(range(k), key=lambda i: len(paths[i]) / rates[i])
        if slowest in searched or late():
            break
        searched.add(slowest)
        r = robots[slowest]
        region = (owner == slowest) & cover
        if region.any():
            polished = _best_walk(
                region,
                trav[r.platform],
                starts[slowest],
                nbrs[r.platform],
                deep=not quick,
                kicks=not quick,
                deadline=deadline,
            )
            paths[slowest] = min(paths[slowest], polished, key=len)
    owner_out = np.where(cover & (owner >= 0), owner, -1).astype(np.int32)
    plans = []
    for i, r in enumerate(robots):
        rr, cc = np.nonzero(owner_out == i)
        plans.append(
            RobotPlan(
                robot_id=r.robot_id,
                cells=tuple(zip(rr.tolist(), cc.tolist(), strict=True)),
                path=tuple(paths[i]),
                target_cells=shares.targets[i],
                start=starts[i],
                rate_cells_per_s=rates[i],
            )
        )
    left = cover & (owner_out < 0)
    lr, lc = np.nonzero(left)
    ur, uc = np.nonzero(unreachable)
    return CoveragePlan(
        grid=grid,
        robots=tuple(plans),
        owner=owner_out,
        unreachable=tuple(zip(ur.tolist(), uc.tolist(), strict=True)),
        left_over=tuple(zip(lr.tolist(), lc.tolist(), strict=True)),
        lower_bound_s=shares.time_s,
        planning_s=time.perf_counter() - t0,
        notes=tuple(notes),
    )
