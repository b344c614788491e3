"""Array helpers shared by the simulation and the environments (hot paths: small arrays, many calls)."""

from __future__ import annotations

import numpy as np

_GRIDS: dict[tuple, tuple[np.ndarray, ...]] = {}


def gather(arr: np.ndarray, indices: np.ndarray, axis: int) -> np.ndarray:
    """np.take_along_axis(arr, indices, axis) with cached index grids: the hot paths call it thousands of
    times per second on small arrays, where take_along_axis's own checks cost more than the gather."""
    ndim = arr.ndim
    axis = axis % ndim
    key = (arr.shape, axis)
    grid = _GRIDS.get(key)
    if grid is None:
        if len(_GRIDS) > 4096:
            _GRIDS.clear()
        grid = _GRIDS[key] = tuple(np.arange(n).reshape((1,) * i + (n,) + (1,) * (ndim - i - 1))
                                   for i, n in enumerate(arr.shape))
    return arr[grid[:axis] + (indices,) + grid[axis + 1:]]
