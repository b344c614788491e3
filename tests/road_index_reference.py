"""The numpy passes the numba road kernel replaced, kept as its reference: 3x3-cell candidate lists padded to one
width, their float32 distances, and the keyed partition (tests/test_predictor_features.py holds the kernel to them
bit for bit)."""

from __future__ import annotations

import numpy as np

from mpp_env.predictor.road_index import DISTANCE_ROWS, BatchRoad, closest_keys, exact_where_unproven


def candidates(batch: BatchRoad, pos: np.ndarray, scene: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Candidate global segment indices [n, C] (-1 padded) of points pos [n, 2] of scenes `scene` [n], and
    the distance [n] within which no other segment of the scene can lie (the 3x3 block's margin less a
    quarter cell: a short segment outside the block has its midpoint outside it)."""
    ci, margin = batch.cells(pos, scene)
    shape = batch.shape[scene]
    di = np.repeat(np.arange(-1, 2), 3)
    dj = np.tile(np.arange(-1, 2), 3)
    cx, cy = ci[:, :1] + di, ci[:, 1:] + dj  # [n, 9]
    nx, ny = shape[:, :1], shape[:, 1:]
    inside = (cx >= 0) & (cx < nx) & (cy >= 0) & (cy < ny)
    long_cell = batch.cell_base[scene] + shape[:, 0] * shape[:, 1]
    flat = np.concatenate([np.where(inside, batch.cell_base[scene, None] + cx * ny + cy, 0), long_cell[:, None]],
                          1)  # [n, 10]
    begin = batch.starts[flat]
    count = batch.starts[flat + 1] - begin
    count[:, :9] *= inside
    per_point = count.sum(1)
    out = np.full((pos.shape[0], max(int(per_point.max(initial=0)), 1)), -1, np.int64)
    total = int(per_point.sum())
    if total:
        cf = count.ravel()
        run_start = np.cumsum(cf) - cf
        within = np.arange(total) - np.repeat(run_start, cf)
        row = np.repeat(np.arange(pos.shape[0]), per_point)
        slot = np.repeat((np.cumsum(count, 1) - count).ravel(), cf) + within
        out[row, slot] = batch.order[np.repeat(begin.ravel(), cf) + within]
    return out, margin


def candidate_distance2(pos: np.ndarray, table: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Squared distance [n, C] from points pos [n, 2] to candidate segments cand [n, C] (-1: none, inf) of the
    [5, S] distance table (or the [9, S] segment table): the same float32 arithmetic, element for element, as
    `_segment_distance2` (one `take` for the gather, in-place updates: ~2.5x faster than fancy indexing)."""
    if table.shape[0] == 9:
        table = table[DISTANCE_ROWS]
    ax, ay, abx, aby, inv = table.take(np.maximum(cand, 0), axis=1)
    dx, dy = pos[:, :1] - ax, pos[:, 1:] - ay
    t = dx * abx
    t += dy * aby
    t *= inv
    np.clip(t, 0.0, 1.0, out=t)
    dx -= t * abx
    dy -= t * aby
    dx *= dx
    dy *= dy
    dx += dy
    dx[cand < 0] = np.inf
    return dx


def reference_closest(pos: np.ndarray, scene: np.ndarray, batch: BatchRoad, p_count: int, radius: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """`road_index.closest_segments` computed with the numpy passes instead of the kernel."""
    n = pos.shape[0]
    cand, margin = candidates(batch, pos, scene)
    if cand.shape[1] < p_count:
        cand = np.concatenate([cand, np.full((n, p_count - cand.shape[1]), -1, np.int64)], 1)
    pick, dist = closest_keys(candidate_distance2(pos, batch.distance_table, cand), cand, p_count)
    return exact_where_unproven(pos, scene, batch, p_count, radius, pick, dist, margin)
