"""Numba kernels of the fused inference path (fused.py) where torch's broadcast elementwise ops are slow on CPU.

`normalise_rows` is MultiPathPP.normalize for one input, valid * (clip(x, low, high) - mean) / std, in one pass
over the rows instead of four broadcast passes over a short last axis (neighbours [B, 16, 11, 14] at 144 rows:
~1.2 ms in torch on this CPU, ~0.2 ms here). The same float32 operations in the same order, no fastmath:
bit-identical to the torch formula.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")  # IEEE division (no zero check): the loop vectorises
def normalise_rows(x, valid, mean, std, low, high):
    """[R, F] float32 rows x, [R] bool valid, [F] float32 statistics -> valid * (clip(x, low, high) - mean) / std."""
    rows, width = x.shape
    out = np.empty((rows, width), dtype=np.float32)
    one, zero = np.float32(1.0), np.float32(0.0)
    for r in range(rows):
        v = one if valid[r] else zero
        for f in range(width):
            a = x[r, f]
            a = low[f] if a < low[f] else a  # selects, not branches: the loop vectorises
            a = high[f] if high[f] < a else a
            out[r, f] = (a - mean[f]) / std[f] * v
    return out
