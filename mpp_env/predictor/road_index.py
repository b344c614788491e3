"""The road map as segments and a spatial index over them: which P segments are closest to each point.

`road_segments` cuts a scene's polylines into segments (`RoadSegments`), `SegmentGrid` buckets them by cell,
`BatchRoad` concatenates the scenes of a batch so one pass serves every agent, `RoadCache` keeps them per scene,
and `closest_segments` answers the P-closest query with the numba kernel of road_kernels.py plus an exact pass
for the rows the grid cannot prove. The feature builders (features.py) read the answer.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mpp_env.data.enums import IS_POLYGON
from mpp_env.data.scenario import Scenario
from mpp_env.predictor.road_kernels import grid_closest

__all__ = [
    "BatchRoad",
    "DEFAULT_ROAD_CACHE",
    "DISTANCE_ROWS",
    "RoadCache",
    "RoadSegments",
    "SegmentGrid",
    "closest_keys",
    "closest_segments",
    "road_segments",
    "segment_distance2",
]

EPS = 1e-6
DISTANCE_ROWS = slice(0, 5)  # a, ab, inv_len2: the [9, S] segment table's first five rows (indexing gives a view)


@dataclass(frozen=True)
class RoadSegments:
    """All segments of one scene's map in its local frame: endpoints, tangent at a, type, signal column."""

    a: np.ndarray  # [S, 2] float32, scene-local like Scenario.points
    b: np.ndarray  # [S, 2]
    tangent: np.ndarray  # [S, 2] unit tangent of the polyline at a
    type: np.ndarray  # [S] int
    signal_column: np.ndarray  # [S] column of Scenario.signal_state controlling the segment's lane, -1 if none
    ab: np.ndarray = None  # [S, 2] b - a (derived)
    inv_len2: np.ndarray = None  # [S] 1 / ||b - a||^2, 0 for zero-length segments (derived)

    def __post_init__(self) -> None:
        for name in ("a", "b", "tangent"):
            object.__setattr__(self, name, np.ascontiguousarray(getattr(self, name), np.float32))
        ab = self.b.astype(np.float64) - self.a
        len2 = (ab * ab).sum(-1)
        object.__setattr__(self, "ab", ab.astype(np.float32))
        inv = np.where(len2 > 1e-12, 1.0 / np.maximum(len2, 1e-12), 0.0)
        object.__setattr__(self, "inv_len2", inv.astype(np.float32))

    @property
    def num_segments(self) -> int:
        return int(self.a.shape[0])

    @property
    def grid(self) -> SegmentGrid:
        """The segments bucketed by midpoint (built on first use, kept with the cached segments)."""
        grid = self.__dict__.get("_grid")
        if grid is None:
            grid = SegmentGrid.build(self)
            object.__setattr__(self, "_grid", grid)
        return grid

    @property
    def table(self) -> np.ndarray:
        """[9, S] float32 rows a, ab, inv_len2 (what the distance reads, first), b, tangent: one gather fetches
        everything the features use. Components first, so a batch's table is a plain concatenation of its scenes'."""
        table = self.__dict__.get("_table")
        if table is None:
            rows = np.concatenate([self.a, self.ab, self.inv_len2[:, None], self.b, self.tangent], 1)
            table = np.ascontiguousarray(rows.T, np.float32)
            object.__setattr__(self, "_table", table)
        return table


@dataclass(frozen=True)
class SegmentGrid:
    """Segments bucketed by the square cell of their midpoint (CSR), plus the long ones kept apart.

    A short segment whose midpoint is outside the 3x3 cells around a point is at least the block's margin
    less a quarter cell away from it (`BatchRoad.candidates`), so the P closest among the candidates are the
    P closest overall whenever the P-th is nearer than that.
    """

    origin: np.ndarray  # [2] lower-left corner of cell (0, 0)
    cell: float  # cell side, metres
    shape: tuple[int, int]  # cells along x and y
    starts: np.ndarray  # [nx * ny + 1] CSR offsets into `order`
    order: np.ndarray  # [S_short] segment indices sorted by cell
    long: np.ndarray  # segments longer than cell / 2: candidates of every point

    @property
    def runs(self) -> np.ndarray:
        """Segments per cell, then the long ones' count: this grid's part of a batch's CSR offsets (kept)."""
        runs = self.__dict__.get("_runs")
        if runs is None:
            runs = np.concatenate([np.diff(self.starts), [self.long.size]]).astype(np.int64)
            object.__setattr__(self, "_runs", runs)
        return runs

    @staticmethod
    def build(seg: RoadSegments, cell: float = 16.0, max_cells: int = 250_000) -> SegmentGrid:
        mid = 0.5 * (seg.a.astype(np.float64) + seg.b)
        length = np.sqrt((seg.ab.astype(np.float64) ** 2).sum(-1))
        if mid.shape[0] == 0:
            empty = np.zeros(0, np.int64)
            return SegmentGrid(np.zeros(2), cell, (1, 1), np.zeros(2, np.int64), empty, empty)
        lo, hi = mid.min(0), mid.max(0)
        while np.prod(np.floor((hi - lo) / cell) + 1) > max_cells:  # huge maps: coarser cells
            cell *= 2.0
        shape = tuple(int(v) for v in np.floor((hi - lo) / cell) + 1)
        long = np.flatnonzero(length > cell / 2)
        short = np.flatnonzero(length <= cell / 2)
        ij = np.floor((mid[short] - lo) / cell).astype(np.int64)
        flat = ij[:, 0] * shape[1] + ij[:, 1]
        order_in = np.argsort(flat, kind="stable")
        counts = np.bincount(flat, minlength=shape[0] * shape[1])
        starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        return SegmentGrid(lo, cell, shape, starts, short[order_in], long)


@dataclass(frozen=True)
class BatchRoad:
    """The segments and grids of a list of scenes concatenated, so one vectorised pass serves every agent.

    Cells of scene i are numbered from cell_base[i]; each scene's segments longer than half a cell sit in
    one extra cell of its own (cell_base[i] + nx*ny), a candidate of every agent of that scene.
    """

    segments: list[RoadSegments]
    seg_offset: np.ndarray  # [scenes] index of each scene's first segment in the concatenation
    table: np.ndarray  # [9, S_total] float32: a, ab, inv_len2, b, tangent (components first: contiguous rows)
    type: np.ndarray  # [S_total]
    signal_column: np.ndarray  # [S_total]
    origin: np.ndarray  # [scenes, 2]
    cell: np.ndarray  # [scenes]
    shape: np.ndarray  # [scenes, 2]
    cell_base: np.ndarray  # [scenes]
    starts: np.ndarray  # [cells_total + 1] CSR offsets into order
    order: np.ndarray  # global segment indices sorted by global cell

    @staticmethod
    def build(segments: list[RoadSegments]) -> BatchRoad:
        counts = np.array([sg.num_segments for sg in segments], np.int64)
        seg_offset = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        grids = [sg.grid for sg in segments]
        cells = np.array([g.shape[0] * g.shape[1] + 1 for g in grids], np.int64)  # + the long-segment cell
        cell_base = np.concatenate([[0], np.cumsum(cells)[:-1]]).astype(np.int64)
        runs, orders = [np.zeros(1, np.int64)], []
        for g, off in zip(grids, seg_offset):
            runs.append(g.runs)
            orders += [g.order + off, g.long + off]
        starts = np.cumsum(np.concatenate(runs)).astype(np.int64)
        cat = np.concatenate
        # One copy of the scenes' [9, S] tables (built once per scene), not a transpose of their concatenation:
        # a batch is rebuilt whenever an env slot loads a new scene (~0.5 times a step with autoresets).
        return BatchRoad(
            segments, seg_offset, cat([sg.table for sg in segments], 1),
            cat([sg.type for sg in segments]), cat([sg.signal_column for sg in segments]),
            np.array([g.origin for g in grids], np.float64).reshape(-1, 2), np.array([g.cell for g in grids]),
            np.array([g.shape for g in grids], np.int64).reshape(-1, 2), cell_base, starts,
            cat(orders).astype(np.int64) if orders else np.zeros(0, np.int64))

    @property
    def distance_table(self) -> np.ndarray:
        """[5, S_total] rows a, ab, inv_len2 of `table` (its first five: a contiguous view): all the distance
        computation reads."""
        return self.table[DISTANCE_ROWS]

    def cells(self, pos: np.ndarray, scene: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The grid cell [n, 2] of points pos [n, 2] of scenes `scene` [n], and the distance [n] within which no
        segment outside the 3x3 block around it can lie (the block's margin less a quarter cell: a short segment
        outside the block has its midpoint outside it)."""
        cell = self.cell[scene]
        rel = (pos.astype(np.float64) - self.origin[scene]) / cell[:, None]
        ci = np.floor(rel).astype(np.int64)
        frac = rel - ci
        return ci, (1.0 + np.minimum(frac, 1.0 - frac).min(1)) * cell - cell / 4


def road_segments(scenario: Scenario) -> RoadSegments:
    """Consecutive point pairs of every polyline (polygons closed, single points as zero-length segments)."""
    q = scenario.num_map_points
    lengths = scenario.polyline_length.astype(np.int64)
    starts = scenario.polyline_start.astype(np.int64)
    if q == 0 or lengths.size == 0:
        z2 = np.zeros((0, 2))
        return RoadSegments(z2, z2, z2, np.zeros(0, np.int64), np.zeros(0, np.int64))
    poly = np.repeat(np.arange(lengths.size), lengths)  # polyline of each listed point
    # Points of each polyline, listed in order (starts may not be sorted): global point index per slot.
    offset_in_poly = np.arange(poly.size) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    idx = starts[poly] + offset_in_poly
    last = offset_in_poly == lengths[poly] - 1
    first_idx = starts[poly]
    polygon = IS_POLYGON[scenario.polyline_type[poly]] & (lengths[poly] > 2)
    single = lengths[poly] == 1
    nxt = np.where(last, np.where(polygon, first_idx, idx), idx + 1)
    keep = ~last | polygon | single
    prv = np.where(offset_in_poly == 0, np.where(polygon, starts[poly] + lengths[poly] - 1, idx), idx - 1)
    pts = scenario.points[:, :2].astype(np.float64)
    a, b, p = pts[idx[keep]], pts[nxt[keep]], pts[prv[keep]]
    tangent = b - p
    norm = np.linalg.norm(tangent, axis=-1, keepdims=True)
    # Fall back to the segment direction, then +x, where the central difference vanishes.
    seg = b - a
    seg_norm = np.linalg.norm(seg, axis=-1, keepdims=True)
    tangent = np.where(norm > EPS, tangent / np.maximum(norm, EPS), np.where(seg_norm > EPS, seg / np.maximum(
        seg_norm, EPS), np.array([1.0, 0.0])))
    seg_poly = poly[keep]
    polyline_signal = np.full(lengths.size, -1, np.int64)
    lanes = scenario.signal_lane.astype(np.int64)
    ok = lanes >= 0
    # The first signal column naming a lane wins (reverse assignment keeps the first).
    cols = np.nonzero(ok)[0][::-1]
    polyline_signal[lanes[cols]] = cols
    return RoadSegments(a, b, tangent, scenario.polyline_type[seg_poly].astype(np.int64), polyline_signal[seg_poly])


class RoadCache:
    """Per-scene `RoadSegments`, keyed by scenario id and map size, least recently used evicted."""

    def __init__(self, max_scenes: int = 512) -> None:
        self.max_scenes = max_scenes
        self._cache: OrderedDict[tuple, RoadSegments] = OrderedDict()
        self._batches: OrderedDict[tuple, BatchRoad] = OrderedDict()

    def get(self, scenario: Scenario) -> RoadSegments:
        key = (scenario.scenario_id, scenario.num_map_points, scenario.num_polylines)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        segments = road_segments(scenario)
        self._cache[key] = segments
        if len(self._cache) > self.max_scenes:
            self._cache.popitem(last=False)
        return segments

    def batch(self, scenarios: Sequence[Scenario]) -> BatchRoad:
        """The scenes' segments concatenated with their grids; the last few scene lists are kept (an env
        forecasts the same scenes step after step)."""
        key = tuple((sc.scenario_id, sc.num_map_points, sc.num_polylines) for sc in scenarios)
        hit = self._batches.get(key)
        if hit is not None:
            self._batches.move_to_end(key)
            return hit
        batch = BatchRoad.build([self.get(sc) for sc in scenarios])
        self._batches[key] = batch
        if len(self._batches) > 4:
            self._batches.popitem(last=False)
        return batch

    def clear(self) -> None:
        self._cache.clear()
        self._batches.clear()

    def __len__(self) -> int:
        return len(self._cache)


DEFAULT_ROAD_CACHE = RoadCache()


def segment_distance2(px: np.ndarray, py: np.ndarray, seg: RoadSegments) -> tuple[np.ndarray, np.ndarray]:
    """Squared distance [n, S] from points (px, py) [n, 1] to every segment, and the clipped projection t."""
    dx, dy = px - seg.a[:, 0], py - seg.a[:, 1]
    t = (dx * seg.ab[:, 0] + dy * seg.ab[:, 1]) * seg.inv_len2
    np.clip(t, 0.0, 1.0, out=t)
    dx -= t * seg.ab[:, 0]
    dy -= t * seg.ab[:, 1]
    return dx * dx + dy * dy, t


def closest_keys(dist2: np.ndarray, index: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k smallest of each row of dist2 [n, C] (float32 >= 0, k <= C) as (segment indices, distances),
    nearest first, ties to the lower segment index; `index` [n, C] or [C] maps columns to segment indices
    (-1: none). Each entry becomes one uint64 key (distance bits, then index): non-negative float32 bits order
    like the floats, so one partition and one sort of unique keys give exactly that order, ties included."""
    bits = np.ascontiguousarray(dist2, np.float32).view(np.uint32).astype(np.uint64) << np.uint64(32)
    keys = bits | np.broadcast_to(index, dist2.shape).astype(np.uint64) & np.uint64(0xFFFFFFFF)
    if k < keys.shape[1]:
        keys = np.partition(keys, k - 1, axis=1)[:, :k]
    keys = np.sort(keys, axis=1)
    seg = (keys & np.uint64(0xFFFFFFFF)).astype(np.int64)
    seg[seg == 0xFFFFFFFF] = -1
    return seg, (keys >> np.uint64(32)).astype(np.uint32).view(np.float32)


def closest_segments(pos: np.ndarray, scene: np.ndarray, batch: BatchRoad, p_count: int, radius: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Global indices [n, P] (-1 past a scene's segment count) and squared distances (inf there) of the P
    closest segments of each point's scene, nearest first. Candidates come from the grids; rows whose P-th
    candidate is not provably the P-th overall (and could lie within `radius`, past which segments are
    masked anyway) are redone against all of their scene's segments."""
    cell_xy, margin = batch.cells(pos, scene)
    pick, dist = grid_closest(np.ascontiguousarray(pos, np.float32), cell_xy, batch.shape[scene],
                              batch.cell_base[scene], batch.starts, batch.order, batch.distance_table, p_count)
    return exact_where_unproven(pos, scene, batch, p_count, radius, pick, dist, margin)


def exact_where_unproven(pos: np.ndarray, scene: np.ndarray, batch: BatchRoad, p_count: int, radius: float,
                         pick: np.ndarray, dist: np.ndarray, margin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The grid search's picks [n, P] and distances with the rows whose P-th candidate may not be the P-th overall
    (and could lie within `radius`) redone against all of their scene's segments (in place)."""
    margin2 = np.square(margin) * (1 - 1e-4)  # slack for float32 rounding of the computed distances
    ok = (dist[:, -1] < margin2) | (radius**2 < margin2)
    for i in np.unique(scene[~ok]):  # rare: sparse maps, agents off the map, scenes with fewer than P segments
        rows = np.flatnonzero(~ok & (scene == i))
        seg = batch.segments[i]
        pick[rows], dist[rows] = -1, np.inf
        if seg.num_segments == 0:
            continue
        k = min(p_count, seg.num_segments)
        d2, _ = segment_distance2(pos[rows, :1], pos[rows, 1:], seg)
        sub, dsub = closest_keys(d2, np.arange(seg.num_segments) + batch.seg_offset[i], k)
        pick[rows, :k], dist[rows, :k] = sub, dsub
    return pick, dist
