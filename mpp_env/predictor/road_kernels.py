"""Numba kernel of the road features' hot loop: the P closest candidate segments of every point, from the grids.

`grid_closest` fuses what features.py otherwise does in three numpy passes (the 3x3-cell candidate lists
padded to one width, their distances, the keyed partition): per point, the candidates are read straight from the
cell CSR arrays, their squared distances computed with the same float32 operations in the same order (no fused
multiply-adds: numba leaves fastmath off), and the same (distance bits, index) keys selected and sorted, so
the picks and distances are identical to the numpy path's (tests/test_predictor_features.py checks it).

Written with scalar loops, bit casts and a hand-written selection rather than numba's array views, row-slice
assignments, np.partition and np.sort: those compile large generic implementations (~18 s of CPU on the first
run, now ~3.5 s; tests/test_road_kernels.py pins the selection against numpy's). The per-point candidate keys
are written inline in grid_closest (an 11-parameter per-point kernel before; same keys, same compile time).
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

__all__ = ["grid_closest"]

_LOW32 = np.uint64(0xFFFFFFFF)
# The key of a padding slot: (inf distance bits, index -1 as uint32).
_PAD = np.uint64((int(np.float32(np.inf).view(np.uint32)) << 32) | 0xFFFFFFFF)


@intrinsic
def _f32_bits(typingctx, x):  # pragma: no cover - compiled
    """The IEEE bits of a float32 as uint32 (what `.view(np.uint32)` gives, without compiling array views)."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(32))

    return types.uint32(types.float32), codegen


@intrinsic
def _bits_f32(typingctx, x):  # pragma: no cover - compiled
    """The float32 whose IEEE bits are the uint32 x (`.view(np.float32)`)."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.uint32), codegen


@njit(cache=True)
def quickselect(buf, n, k):  # pragma: no cover - compiled
    """Reorder buf[:n] in place (Hoare quickselect) so that buf[:k + 1] holds its k + 1 smallest and buf[k] the
    (0-based) k-th smallest, which it returns; no NaN. Also the env kernels' (envs/kernels.py) selection."""
    lo, hi = 0, n - 1
    while lo < hi:
        pivot = buf[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while buf[i] < pivot:
                i += 1
            while buf[j] > pivot:
                j -= 1
            if i <= j:
                buf[i], buf[j] = buf[j], buf[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return buf[k]


@njit(cache=True)
def _smallest_sorted(keys, k):  # pragma: no cover - compiled
    """The k smallest of keys (len >= k), ascending: np.sort(np.partition(keys, k - 1)[:k]) without numba's
    generic partition and sort, whose compilation took ~13 of the demo's first-run seconds. Reorders keys."""
    if keys.shape[0] > k:
        quickselect(keys, keys.shape[0], k - 1)  # afterwards keys[:k] holds the k smallest
    for j in range(1, k):  # insertion sort of the k
        v = keys[j]
        q = j
        while q > 0 and keys[q - 1] > v:
            keys[q] = keys[q - 1]
            q -= 1
        keys[q] = v
    return keys[:k]


@njit(cache=True)
def grid_closest(pos, cell_xy, shape, base, starts, order, table, k):  # pragma: no cover - compiled
    """Global indices [n, k] (-1 where a point has fewer candidates) and squared distances [n, k] (inf there) of
    the k closest candidate segments of points pos [n, 2] float32, nearest first, ties to the lower index.
    cell_xy [n, 2]: each point's cell; shape [n, 2]: its scene's grid size; base [n]: its scene's first cell;
    starts/order: the batch's cell CSR (each scene's long segments in the cell after its grid); table [5, S].

    Per point: the (distance bits << 32 | index) keys of the candidates of its 3x3 cells and its scene's long
    segments, padded with (inf, -1) keys to at least k, then the k smallest in order (one function: a separate
    per-point kernel's code was optimised twice, in its module and again in this one)."""
    n = pos.shape[0]
    pick = np.full((n, k), -1, np.int64)
    dist = np.full((n, k), np.inf, np.float32)
    zero, one = np.float32(0.0), np.float32(1.0)
    for i in range(n):
        px, py, cx, cy = pos[i, 0], pos[i, 1], cell_xy[i, 0], cell_xy[i, 1]
        nx, ny, b = shape[i, 0], shape[i, 1], base[i]
        total = 0
        for di in range(-1, 2):
            x = cx + di
            if x < 0 or x >= nx:
                continue
            for dj in range(-1, 2):
                y = cy + dj
                if 0 <= y < ny:
                    c = b + x * ny + y
                    total += starts[c + 1] - starts[c]
        long_cell = b + nx * ny
        total += starts[long_cell + 1] - starts[long_cell]
        size = max(total, k)
        keys = np.empty(size, np.uint64)
        for j in range(total, size):
            keys[j] = _PAD
        j = 0
        for cell_i in range(10):
            if cell_i < 9:
                x, y = cx + cell_i // 3 - 1, cy + cell_i % 3 - 1
                if x < 0 or x >= nx or y < 0 or y >= ny:
                    continue
                c = b + x * ny + y
            else:
                c = long_cell
            for q in range(starts[c], starts[c + 1]):
                s = order[q]
                dx = px - table[0, s]
                dy = py - table[1, s]
                t = dx * table[2, s]
                t = t + dy * table[3, s]
                t = t * table[4, s]
                if t < zero:
                    t = zero
                elif t > one:
                    t = one
                dx = dx - t * table[2, s]
                dy = dy - t * table[3, s]
                d2 = np.float32(dx * dx + dy * dy)
                keys[j] = (np.uint64(_f32_bits(d2)) << np.uint64(32)) | (np.uint64(s) & _LOW32)
                j += 1
        keys = _smallest_sorted(keys, k)
        for q in range(k):  # element by element: a row slice assignment compiles numba's shape-error path (~7 s)
            seg = keys[q] & _LOW32
            pick[i, q] = -1 if seg == _LOW32 else np.int64(seg)
            dist[i, q] = _bits_f32(np.uint32(keys[q] >> np.uint64(32)))
    return pick, dist
