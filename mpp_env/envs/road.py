"""Per-scene map segments and signals as arrays, and padded batches of them that grow on demand.

Kept torch-free (the predictor has its own segment features) so that envs without prediction
never import torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpp_env.data.enums import IS_POLYGON, SignalState
from mpp_env.data.scenario import Scenario
from mpp_env.metrics.closed_loop import segments

# Signal states grouped into what a driver acts on: stop, caution, go, unknown.
SIGNAL_GROUP = np.array([3, 0, 1, 2, 0, 1, 2, 0, 1], np.int64)
assert len(SIGNAL_GROUP) == len(SignalState)


@dataclass(frozen=True)
class SceneMap:
    """One scene's map segments (a, b [S,2], type [S]) and signal stop points ([Z,2], state/valid [T,Z])."""

    seg_a: np.ndarray
    seg_b: np.ndarray
    seg_type: np.ndarray
    signal_xy: np.ndarray
    signal_group: np.ndarray
    signal_valid: np.ndarray
    prepared: np.ndarray  # [5,S] closed_loop.segments' fields (ax, ay, abx, aby, ab2) stacked


def scene_map(sc: Scenario) -> SceneMap:
    """Consecutive point pairs of every polyline (polygons closed, single points as zero-length segments)."""
    lengths = sc.polyline_length.astype(np.int64)
    starts = sc.polyline_start.astype(np.int64)
    if sc.num_map_points == 0 or lengths.size == 0:
        a = b = np.zeros((0, 2))
        types = np.zeros(0, np.int64)
    else:
        poly = np.repeat(np.arange(lengths.size), lengths)
        offset = np.arange(poly.size) - np.repeat(np.cumsum(lengths) - lengths, lengths)
        idx = starts[poly] + offset
        last = offset == lengths[poly] - 1
        polygon = IS_POLYGON[sc.polyline_type[poly]] & (lengths[poly] > 2)
        single = lengths[poly] == 1
        nxt = np.where(last, np.where(polygon, starts[poly], idx), idx + 1)
        keep = ~last | polygon | single
        pts = sc.points[:, :2].astype(np.float64)
        a, b = pts[idx[keep]], pts[nxt[keep]]
        types = sc.polyline_type[poly[keep]].astype(np.int64)
    state = sc.signal_state.astype(np.int64)
    seg = segments(a, b)
    prepared = np.stack([seg.ax, seg.ay, seg.abx, seg.aby, seg.ab2])
    return SceneMap(a, b, types, sc.signal_stop_point[:, :2].astype(np.float64),
                    SIGNAL_GROUP[np.clip(state, 0, len(SIGNAL_GROUP) - 1)], sc.signal_valid.copy(), prepared)


def put_padded(batch: np.ndarray, b: int, value: np.ndarray, axes: tuple[int, ...] = (0,)) -> np.ndarray:
    """Write `value` into row b of `batch` (zero-padded along `axes` of the value); grows `batch` when needed."""
    need = list(batch.shape[1:])
    for ax in axes:
        need[ax] = max(need[ax], value.shape[ax])
    if tuple(need) != batch.shape[1:]:
        grown = np.zeros((batch.shape[0], *need), batch.dtype)
        grown[(slice(None),) + tuple(slice(0, s) for s in batch.shape[1:])] = batch
        batch = grown
    batch[b] = 0
    batch[(b,) + tuple(slice(0, s) for s in value.shape)] = value
    return batch
