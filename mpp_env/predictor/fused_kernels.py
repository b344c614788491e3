"""Numba kernels of the inference path (fused.py, features.py) where torch or numpy make many small passes on CPU.

`normalise_rows` is MultiPathPP.normalize for one input, valid * (clip(x, low, high) - mean) / std, in one pass
over the rows instead of four broadcast passes over a short last axis (neighbours [B, 16, 11, 14] at 144 rows:
~1.2 ms in torch on this CPU, ~0.2 ms here). The same float32 operations in the same order, no fastmath:
bit-identical to the torch formula. `state_rows` and `window_rows` are the numpy feature steps
features._state_features and simulated_windows (+ _finish_tracks) in one pass each, the same float64 arithmetic
rounded where numpy rounds: bit-identical too (tests/test_predictor_features.py).
"""

from __future__ import annotations

import math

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


@njit(cache=True)
def window_rows(xy, heading, speed, valid, types, rows, steps, counts, history, packed, kin, pos, hd, win_valid):
    """features.simulated_windows + _finish_tracks as one pass: scene i = rows[i]'s first counts[i] tracks over the
    window [steps[i] - history, steps[i]] (steps clamped at 0, invalid before it) of xy [B,N,T,2], heading, speed
    [B,N,T] float64, valid [B,N,T], with the scenes' track types [S,Nmax] int64, into pos [S,Nmax,W,2], hd
    [S,Nmax,W], kin [6,S,Nmax,W] (float64), win_valid [S,Nmax,W] and packed [S,Nmax,W,F] float32 (every entry
    written here but packed's size columns 6-7 of valid steps, written before): positions and headings rounded to
    float32, velocity = float32 of (cos, sin)(heading) * speed, cos/sin of the rounded heading, the type one-hot
    and the validity column; every invalid step (and padding track) all zero. The same values as the numpy version
    (libm's cos and sin, as numpy's float64 ones on this machine; a test holds them equal)."""
    w = history + 1
    f = packed.shape[3]
    num_types = f - 9
    for i in range(rows.shape[0]):
        b, st = rows[i], steps[i]
        for j in range(pos.shape[1]):
            ty = types[i, j]
            for t in range(w):
                src = st - history + t
                ok = src >= 0 and j < counts[i]
                if src < 0:
                    src = 0
                ok = ok and valid[b, j, src]
                win_valid[i, j, t] = ok
                if not ok:  # every output of an invalid step (or a padding track) zero
                    for c in range(f):
                        packed[i, j, t, c] = 0.0
                    pos[i, j, t, 0], pos[i, j, t, 1], hd[i, j, t] = 0.0, 0.0, 0.0
                    for c in range(6):
                        kin[c, i, j, t] = 0.0
                    continue
                for c in range(6):
                    packed[i, j, t, c] = 0.0
                x = np.float64(np.float32(xy[b, j, src, 0]))
                y = np.float64(np.float32(xy[b, j, src, 1]))
                h_raw = heading[b, j, src]
                h = np.float64(np.float32(h_raw))
                sp = speed[b, j, src]
                pos[i, j, t, 0], pos[i, j, t, 1], hd[i, j, t] = x, y, h
                kin[0, i, j, t], kin[1, i, j, t] = x, y
                kin[2, i, j, t] = np.float64(np.float32(math.cos(h_raw) * sp))
                kin[3, i, j, t] = np.float64(np.float32(math.sin(h_raw) * sp))
                kin[4, i, j, t], kin[5, i, j, t] = math.cos(h), math.sin(h)
                for c in range(num_types):
                    packed[i, j, t, 8 + c] = 1.0 if ty == c else 0.0
                packed[i, j, t, f - 1] = 1.0
