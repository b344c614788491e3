"""Array helpers shared by the simulation and the environments (hot paths: small arrays, many calls)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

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


@njit(cache=True, inline="always")
def float_mod(a: float, b: float) -> float:
    """a % b for floats with numpy's (and Python's) semantics, the result taking b's sign (for numba kernels)."""
    m = np.fmod(a, b)
    if m != 0.0:
        if (b < 0) != (m < 0):
            m += b
    else:
        m = math.copysign(0.0, b)
    return m


@njit(cache=True, inline="always")
def clip_float(x: float, low: float, high: float) -> float:
    """np.clip of one float (NaN stays NaN), for numba kernels."""
    if x != x:
        return x
    return min(max(x, low), high)
