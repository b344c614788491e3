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


@njit(cache=True)
def state_rows(packed, kin, rows, keep, x0, y0, c0, s0):
    """features._state_features as one pass: the packed state rows `rows` [B, K] (flat scene * Nmax + track) of
    packed [R, W, F] float32 with columns 0-5 (position, velocity, heading cos/sin) from kin [6, R, W] float64 in
    frame b = (x0, y0, c0, s0)[b]; rows where keep [B, K] is False all zero. The same float64 products and sums, in
    the same order, rounded once to float32, as the numpy version (bit-identical)."""
    nb, nk = rows.shape
    w, f = packed.shape[1], packed.shape[2]
    out = np.empty((nb, nk, w, f), dtype=np.float32)
    zero = np.float32(0.0)
    for b in range(nb):
        ox, oy, c, s = x0[b], y0[b], c0[b], s0[b]
        for k in range(nk):
            r = rows[b, k]
            if not keep[b, k]:
                out[b, k] = zero
                continue
            for t in range(w):
                for j in range(6, f):
                    out[b, k, t, j] = packed[r, t, j]
                valid = np.float64(packed[r, t, f - 1])
                dx, dy = kin[0, r, t] - ox, kin[1, r, t] - oy
                vx, vy, ch, sh = kin[2, r, t], kin[3, r, t], kin[4, r, t], kin[5, r, t]
                out[b, k, t, 0] = np.float32((c * dx + s * dy) * valid)
                out[b, k, t, 1] = np.float32((c * dy - s * dx) * valid)
                out[b, k, t, 2] = np.float32(c * vx + s * vy)
                out[b, k, t, 3] = np.float32(c * vy - s * vx)
                out[b, k, t, 4] = np.float32(ch * c + sh * s)
                out[b, k, t, 5] = np.float32(sh * c - ch * s)
    return out
