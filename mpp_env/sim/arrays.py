"""Array helpers shared by the simulation and the environments (hot paths: small arrays, many calls)."""

from __future__ import annotations

import hashlib
import importlib.util
import math
from pathlib import Path

import numpy as np
from numba import njit
from numba.core.dispatcher import Dispatcher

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
def wrap_angle_value(a: float) -> float:
    """data.scenario.wrap_angle of one angle, for numba kernels: wrapped to [-pi, pi), the same operations."""
    return float_mod(a + math.pi, 2 * math.pi) - math.pi


@njit(cache=True, inline="always")
def clip_float(x: float, low: float, high: float) -> float:
    """np.clip of one float (NaN stays NaN), for numba kernels."""
    if x != x:
        return x
    return min(max(x, low), high)


def key_cache_on_sources(namespace: dict, *modules: str) -> bool:
    """Flush the numba-cached kernels defined in `namespace` (a module's globals()) when its source or that of
    `modules` (where the jitted helpers its kernels inline or call live) changed since they were cached.

    numba keys a cached kernel on its own file's timestamp only, so an edited helper from another module would
    otherwise keep running from the stale cache. A digest of the sources is kept beside numba's cache files
    (`<module>.sources`). Returns whether it flushed."""
    name = namespace["__name__"]
    kernels = [v for v in namespace.values() if isinstance(v, Dispatcher) and v.py_func.__module__ == name
               and hasattr(getattr(v, "_cache", None), "_cache_path")]
    if not kernels:
        return False
    files = [namespace["__file__"], *(importlib.util.find_spec(m).origin for m in modules)]
    digest = hashlib.sha1(b"".join(Path(f).read_bytes() for f in files)).hexdigest()
    stamp = Path(kernels[0]._cache._cache_path) / f"{name.rsplit('.', 1)[-1]}.sources"
    try:
        if stamp.read_text() == digest:
            return False
    except OSError:
        pass
    for kernel in kernels:
        kernel._cache.flush()
    try:
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(digest)
    except OSError:  # a read-only install: numba then caches elsewhere or not at all
        pass
    return True
