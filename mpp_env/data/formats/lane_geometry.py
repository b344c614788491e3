"""Polyline resampling and lane centrelines from two boundaries, shared by the AV2 and INTERACTION readers.

Both sources describe a lane by its left and right boundary only; the centreline is the mean of the
two boundaries resampled to the same number of points (by arc length).
"""

from __future__ import annotations

import numpy as np


def resample_polylines(polylines: list[np.ndarray], counts: np.ndarray) -> list[np.ndarray]:
    """Each polyline [n_i, D] resampled to counts[i] points evenly spaced along its arc length.

    One `np.interp` per coordinate over all polylines at once: polyline i is parametrised on
    [2i, 2i + 1], so the pieces never interpolate into each other.
    """
    counts = np.asarray(counts, np.int64)
    if len(polylines) == 0:
        return []
    # A single point becomes a zero-length segment so it still has a [0, 1] parameter range.
    polylines = [p if len(p) > 1 else np.repeat(p, 2, axis=0) for p in polylines]
    lengths = np.array([len(p) for p in polylines], np.int64)
    pts = np.concatenate([np.asarray(p, np.float64) for p in polylines])
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    owner = np.repeat(np.arange(len(polylines)), lengths)
    local = np.arange(len(pts)) - starts[owner]

    seg = np.zeros(len(pts))
    seg[1:] = np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1)
    seg[starts] = 0.0  # no distance across polyline boundaries
    cum = np.cumsum(seg)
    cum -= cum[starts][owner]
    total = cum[starts + lengths - 1]
    # Degenerate (zero-length) polylines are parametrised by point index instead of distance.
    by_index = local / (lengths[owner] - 1)
    s = np.where(total[owner] > 0, cum / np.where(total > 0, total, 1.0)[owner], by_index)
    # Repeated points give equal parameters; a tiny index ramp keeps the abscissae increasing.
    key = owner * 2.0 + np.minimum(s + local * 1e-12, 1.0)

    sample_owner = np.repeat(np.arange(len(polylines)), counts)
    sample_starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    sample_local = np.arange(int(counts.sum())) - sample_starts[sample_owner]
    u = sample_local / np.maximum(counts[sample_owner] - 1, 1)
    sample_key = sample_owner * 2.0 + u
    out = np.stack([np.interp(sample_key, key, pts[:, d]) for d in range(pts.shape[1])], -1)
    return np.split(out, np.cumsum(counts)[:-1])


def polyline_lengths(polylines: list[np.ndarray]) -> np.ndarray:
    """Planar arc length of each polyline."""
    return np.array([float(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1).sum()) for p in polylines])


def centerlines_from_boundaries(
    lefts: list[np.ndarray], rights: list[np.ndarray], spacing: float = 1.0, max_points: int = 500
) -> list[np.ndarray]:
    """Lane centrelines: both boundaries (same direction) resampled to a common count and averaged.

    The count gives about `spacing` metres between points (at least 2 points).
    """
    if not lefts:
        return []
    longest = np.maximum(polyline_lengths(lefts), polyline_lengths(rights))
    counts = np.clip(np.ceil(longest / spacing).astype(np.int64) + 1, 2, max_points)
    left_pts = resample_polylines(lefts, counts)
    right_pts = resample_polylines(rights, counts)
    return [(a + b) / 2.0 for a, b in zip(left_pts, right_pts)]


def align_to(reference: np.ndarray, line: np.ndarray) -> np.ndarray:
    """`line` reversed when its end, not its start, lies next to the start of `reference`."""
    same = np.linalg.norm(reference[0, :2] - line[0, :2]) + np.linalg.norm(reference[-1, :2] - line[-1, :2])
    flipped = np.linalg.norm(reference[0, :2] - line[-1, :2]) + np.linalg.norm(reference[-1, :2] - line[0, :2])
    return line[::-1] if flipped < same else line
