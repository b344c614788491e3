"""The aggregation of `aggregation.aggregate_gmm` as one numba kernel over the rows, for inference.

The torch implementation is ~100 small tensor operations (each a few to a few hundred microseconds
on this CPU for 128 rows of 24 modes x 30 steps); here every row's greedy selection and EM
iterations run in one pass over data that fits in L1. Same algorithm and the same float64 work
precision; the quadratic forms and second moments are taken around each component's mean (direct
differences) rather than expanded, so they agree with the torch version to rounding (~1e-12 relative),
and the covariance inputs are formed in float32 exactly as there. Used when no gradient is needed.

One function, the row loop around the row's work: as a separate per-row kernel the row's code was optimised
twice (in its own module and again linked into the caller's), ~15% more of the first run's compile time.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

VARIANCE_JITTER = 1e-4  # m^2 added to every fitted variance, here and in aggregation.py's torch version
_LOG_2PI = math.log(2.0 * math.pi)
# Reassociation lets LLVM vectorise the sums over steps (changes rounding only); no finite-math assumptions
# (the kernel uses infinities as initial maxima).
_FAST = {"reassoc", "contract", "nsz"}


@njit(cache=True, fastmath=_FAST)
def aggregate_rows(mu, sx, sy, rho, logw, heads, has_heads, m, tau, em_iters):
    """Greedy coverage + EM per row: mu [B,n,H,2], sx/sy/rho/heads [B,n,H], logw [B,n] (float32) -> the
    aggregated mixture (means [B,m,H,2], sigma_x, sigma_y, rho [B,m,H], log_weights [B,m], headings [B,m,H])
    in float32; headings are read only when has_heads."""
    nb, h = mu.shape[0], mu.shape[2]
    out_mu = np.empty((nb, m, h, 2), dtype=np.float32)
    out_sx = np.empty((nb, m, h), dtype=np.float32)
    out_sy = np.empty((nb, m, h), dtype=np.float32)
    out_rho = np.empty((nb, m, h), dtype=np.float32)
    out_logw = np.empty((nb, m), dtype=np.float32)
    out_heads = np.zeros((nb, m, h), dtype=np.float32)
    for row in range(nb):
        n = mu.shape[1]
        # weights: softmax in float64
        p = np.empty(n)
        top = -np.inf
        for i in range(n):
            top = max(top, np.float64(logw[row, i]))
        total = 0.0
        for i in range(n):
            p[i] = math.exp(np.float64(logw[row, i]) - top)
            total += p[i]
        for i in range(n):
            p[i] /= total
        # positions relative to the mixture's centre per step (float64)
        x = np.empty((n, h))
        y = np.empty((n, h))
        cx = np.zeros(h)
        cy = np.zeros(h)
        for i in range(n):
            for t in range(h):
                cx[t] += np.float64(mu[row, i, t, 0])
                cy[t] += np.float64(mu[row, i, t, 1])
        for t in range(h):
            cx[t] /= n
            cy[t] /= n
        for i in range(n):
            for t in range(h):
                x[i, t] = np.float64(mu[row, i, t, 0]) - cx[t]
                y[i, t] = np.float64(mu[row, i, t, 1]) - cy[t]
        # input covariances, formed in float32 as the torch version does
        cxx = np.empty((n, h))
        cxy = np.empty((n, h))
        cyy = np.empty((n, h))
        for i in range(n):
            for t in range(h):
                a, b, r = sx[row, i, t], sy[row, i, t], rho[row, i, t]
                cxx[i, t] = np.float64(a * a)
                cxy[i, t] = np.float64(r * a * b)
                cyy[i, t] = np.float64(b * b)
        # greedy selection: within[i, c] when the mean squared distance over steps is <= tau^2
        limit = tau * tau * h
        within = np.zeros((n, n), dtype=np.bool_)
        for i in range(n):
            within[i, i] = True
            for c in range(i + 1, n):
                d2 = 0.0
                for t in range(h):
                    dx = x[i, t] - x[c, t]
                    dy = y[i, t] - y[c, t]
                    d2 += dx * dx + dy * dy
                if d2 <= limit:
                    within[i, c] = True
                    within[c, i] = True
        free = p.copy()
        taken = np.zeros(n, dtype=np.bool_)
        picks = np.empty(m, dtype=np.int64)
        gains = np.empty(m)
        for k in range(m):
            best, best_c = -np.inf, 0
            for c in range(n):
                if taken[c]:
                    continue
                g = 1e-6 * p[c]
                for i in range(n):
                    if within[i, c]:
                        g += free[i]
                if g > best:
                    best, best_c = g, c
            picks[k] = best_c
            gains[k] = max(best, 0.0)
            taken[best_c] = True
            for i in range(n):
                if within[i, best_c]:
                    free[i] = 0.0
        # initial components: the picked modes
        mx = np.empty((m, h))
        my = np.empty((m, h))
        vxx = np.empty((m, h))
        vxy = np.empty((m, h))
        vyy = np.empty((m, h))
        for j in range(m):
            c = picks[j]
            for t in range(h):
                mx[j, t], my[j, t] = x[c, t], y[c, t]
                vxx[j, t], vxy[j, t], vyy[j, t] = cxx[c, t], cxy[c, t], cyy[c, t]
        log_q = np.empty(m)
        gsum = 0.0
        for j in range(m):
            gsum += max(gains[j], 1e-6)
        for j in range(m):
            log_q[j] = math.log(max(gains[j], 1e-6) / gsum)
        wn = np.zeros((n, m))
        const0 = 2 * h * _LOG_2PI
        a = np.empty(m)
        for _ in range(em_iters):
            # E-step: responsibilities from the log-likelihood of each input mean under each component
            pxx = np.empty((m, h))
            pxy = np.empty((m, h))
            pyy = np.empty((m, h))
            logdet = np.empty(m)
            for j in range(m):
                s = 0.0
                for t in range(h):
                    det = max(vxx[j, t] * vyy[j, t] - vxy[j, t] * vxy[j, t], 1e-12)
                    inv = 1.0 / det
                    pxx[j, t], pxy[j, t], pyy[j, t] = vyy[j, t] * inv, -vxy[j, t] * inv, vxx[j, t] * inv
                    s += math.log(det)
                logdet[j] = s
            q = np.zeros(m)
            for i in range(n):
                amax = -np.inf
                for j in range(m):
                    maha = 0.0
                    for t in range(h):
                        dx = x[i, t] - mx[j, t]
                        dy = y[i, t] - my[j, t]
                        maha += pxx[j, t] * dx * dx + 2.0 * pxy[j, t] * dx * dy + pyy[j, t] * dy * dy
                    a[j] = log_q[j] - 0.5 * (maha + logdet[j] + const0)
                    amax = max(amax, a[j])
                z = 0.0
                for j in range(m):
                    a[j] = math.exp(max(a[j] - amax, -80.0))
                    z += a[j]
                for j in range(m):
                    wn[i, j] = p[i] * (a[j] / z)
                    q[j] += wn[i, j]
            # M-step: weights, means, and covariances around the new means (loops contiguous over steps)
            qsum = 0.0
            for j in range(m):
                q[j] = max(q[j], 1e-12)
                qsum += q[j]
            for j in range(m):
                for i in range(n):
                    wn[i, j] /= q[j]
                sx_ = np.zeros(h)
                sy_ = np.zeros(h)
                for i in range(n):
                    w = wn[i, j]
                    for t in range(h):
                        sx_[t] += w * x[i, t]
                        sy_[t] += w * y[i, t]
                axx = np.zeros(h)
                axy = np.zeros(h)
                ayy = np.zeros(h)
                for i in range(n):
                    w = wn[i, j]
                    for t in range(h):
                        dx = x[i, t] - sx_[t]
                        dy = y[i, t] - sy_[t]
                        axx[t] += w * (dx * dx + cxx[i, t])
                        axy[t] += w * (dx * dy + cxy[i, t])
                        ayy[t] += w * (dy * dy + cyy[i, t])
                for t in range(h):
                    mx[j, t], my[j, t] = sx_[t], sy_[t]
                    vx = max(axx[t], 0.0) + VARIANCE_JITTER
                    vy = max(ayy[t], 0.0) + VARIANCE_JITTER
                    lim = 0.999 * math.sqrt(vx * vy)  # keep |corr| < 1 under rounding
                    vxx[j, t], vyy[j, t] = vx, vy
                    vxy[j, t] = min(max(axy[t], -lim), lim)
                log_q[j] = math.log(q[j]) - math.log(qsum)
        for j in range(m):
            out_logw[row, j] = log_q[j]
            for t in range(h):
                out_mu[row, j, t, 0] = mx[j, t] + cx[t]
                out_mu[row, j, t, 1] = my[j, t] + cy[t]
                a_, b_ = math.sqrt(vxx[j, t]), math.sqrt(vyy[j, t])
                out_sx[row, j, t], out_sy[row, j, t] = a_, b_
                out_rho[row, j, t] = vxy[j, t] / (a_ * b_)
            if has_heads:
                for t in range(h):
                    if em_iters > 0:
                        s_, c_ = 0.0, 0.0
                        for i in range(n):
                            s_ += wn[i, j] * math.sin(heads[row, i, t])
                            c_ += wn[i, j] * math.cos(heads[row, i, t])
                        out_heads[row, j, t] = math.atan2(s_, c_ + 1e-12)
                    else:
                        out_heads[row, j, t] = heads[row, picks[j], t]
    return out_mu, out_sx, out_sy, out_rho, out_logw, out_heads
