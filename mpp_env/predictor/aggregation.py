"""Mixture aggregation of MultiPath++: from the E*L modes of all heads to M modes.

Greedy selection of M centroids that maximise the probability mass within tau metres of a chosen
centroid (submodular coverage; the greedy choice is a (1 - 1/e) approximation), then EM
iterations fitting an M-component GMM to the input GMM with the closed-form updates of the
paper's Appendix A: responsibilities r_ij ∝ q_j N(mu_i; m_j, S_j), q_j = sum_i p_i r_ij,
m_j = sum_i p_i r_ij mu_i / q_j, S_j = sum_i p_i r_ij (S_i + (mu_i - m_j)(mu_i - m_j)^T) / q_j.
Batched over rows, differentiable in the inputs (the discrete selection only initialises EM).
Each step's 2x2 covariance is handled as its three entries (xx, xy, yy) so every update is a
batched matmul over [steps x entries] rather than many small tensor ops.
"""

from __future__ import annotations

import math

import torch

__all__ = ["aggregate_gmm", "aggregate_mixture", "greedy_coverage_centroids", "trajectory_distance"]

_JITTER = 1e-4  # m^2 added to every fitted variance


def _softmax_last(a: torch.Tensor) -> torch.Tensor:
    """Softmax over a short last axis: torch.softmax is slow on CPU for a few entries per row (same values)."""
    e = (a - a.amax(-1, keepdim=True)).exp()
    return e / e.sum(-1, keepdim=True)


def trajectory_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Root-mean-square over steps of the Euclidean distance between a [B,n,H,2] and b [B,m,H,2] -> [B,n,m]."""
    fa, fb = a.flatten(2), b.flatten(2)
    d2 = fa.square().sum(-1, keepdim=True) + fb.square().sum(-1).unsqueeze(1) - 2 * (fa @ fb.transpose(1, 2))
    return (d2.clamp(min=0) / a.shape[2]).sqrt()


def greedy_coverage_centroids(
    means: torch.Tensor, weights: torch.Tensor, num_modes: int, tau: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices [B, M'] (M' = min(M, n)) of input modes chosen greedily to cover the most mass within tau.

    Also returns the mass each chosen centroid newly covered when it was picked [B, M'].
    """
    b, n = weights.shape
    m = min(num_modes, n)
    with torch.no_grad():
        # trajectory_distance(means, means) <= tau, without its square root and division
        fa = means.flatten(2)
        sq = fa.square().sum(-1)
        d2 = torch.baddbmm(sq.unsqueeze(-1) + sq.unsqueeze(1), fa, fa.transpose(1, 2), alpha=-2.0)
        within = d2 <= tau * tau * means.shape[2]  # [B, i, candidate]
        within_f = within.to(weights.dtype)
        free = weights.clone()
        taken = torch.zeros_like(weights, dtype=torch.bool)
        chosen = torch.zeros(b, m, dtype=torch.long, device=means.device)
        gains = torch.zeros(b, m, dtype=weights.dtype, device=means.device)
        rows = torch.arange(b, device=means.device)
        for k in range(m):
            gain = (free.unsqueeze(1) @ within_f).squeeze(1)  # [B, candidate]
            # Never pick a mode twice; ties broken by the mode's own weight, then index.
            gain = (gain + 1e-6 * weights).masked_fill(taken, -1.0)
            pick = gain.argmax(1)
            chosen[:, k] = pick
            gains[:, k] = gain[rows, pick].clamp(min=0)
            taken[rows, pick] = True
            free = free.masked_fill(within[rows, :, pick], 0.0)
    return chosen, gains


def aggregate_gmm(
    means: torch.Tensor,
    sigma_x: torch.Tensor,
    sigma_y: torch.Tensor,
    rho: torch.Tensor,
    log_weights: torch.Tensor,
    num_modes: int,
    tau: float = 2.0,
    em_iters: int = 5,
    headings: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Aggregate a GMM given as means [B,n,H,2], sigma_x/sigma_y/rho [B,n,H], log_weights [B,n] into min(M, n).

    Returns (means [B,M',H,2], sigma_x, sigma_y, rho [B,M',H], log_weights [B,M'] normalised, headings or None);
    headings [B,n,H] are averaged on the circle with the same responsibilities. Computed in float64 whatever the
    input dtype (results in it): the expanded quadratic forms and second moments cancel catastrophically in
    float32 (errors up to 5e-4 in sigma and 2e-3 in rho on the shipped checkpoint's forecasts).
    """
    dtype, h = means.dtype, means.shape[2]
    work = torch.float64
    p = torch.softmax(log_weights.to(work), -1)
    mu = means.to(work)
    centre = mu.detach().mean(1, keepdim=True)  # work relative to the mixture's centre (precision)
    mu = mu - centre
    chosen, gains = greedy_coverage_centroids(mu, p, num_modes, tau)
    x, y = mu[..., 0].contiguous(), mu[..., 1].contiguous()  # contiguous: strided elementwise ops are ~4x slower
    # The input covariances need no float64 (nothing cancels in them): computed in the input dtype, then widened.
    cxx, cyy = (sigma_x * sigma_x).to(work), (sigma_y * sigma_y).to(work)
    cxy = (rho * sigma_x * sigma_y).to(work)
    # One table per input over steps: [x^2 + cxx, xy + cxy, y^2 + cyy | x, y | x^2, xy, y^2]. Its first five
    # blocks are the moments the M-step averages, its last five the terms of the E-step's quadratic form.
    xx, xy, yy = x * x, x * y, y * y
    table = torch.cat([xx + cxx, xy + cxy, yy + cyy, x, y, xx, xy, yy], -1)  # [B, n, 8H]
    moments, quad = table[..., : 5 * h], table[..., 3 * h:]

    rows = torch.arange(means.shape[0], device=means.device).unsqueeze(1)

    def pick(t: torch.Tensor) -> torch.Tensor:  # advanced indexing: much faster than torch.gather here on CPU
        return t[rows, chosen]

    mx, my, vxx, vxy, vyy = pick(x), pick(y), pick(cxx), pick(cxy), pick(cyy)
    log_q = (gains.clamp(min=1e-6) / gains.clamp(min=1e-6).sum(-1, keepdim=True)).log()
    const0 = 2 * h * math.log(2 * math.pi)
    resp = None
    for _ in range(max(em_iters, 0)):
        # E-step: log N(mu_i; m_j, S_j) summed over steps, as quad_i . coeffs_j + const_j.
        det = (vxx * vyy - vxy * vxy).clamp(min=1e-12)
        inv = 1.0 / det
        pxx, pxy, pyy = vyy * inv, -vxy * inv, vxx * inv
        lin_x, lin_y = pxx * mx + pxy * my, pxy * mx + pyy * my
        coeffs = torch.cat([-2 * lin_x, -2 * lin_y, pxx, 2 * pxy, pyy], -1)  # [B, M', 5H], matching quad's blocks
        const = (mx * lin_x + my * lin_y + det.log()).sum(-1) + const0
        maha_plus = torch.baddbmm(const.unsqueeze(1), quad, coeffs.transpose(1, 2))  # [B, n, M']
        resp = _softmax_last(log_q.unsqueeze(1) - 0.5 * maha_plus)
        # M-step: q_j, and the weighted first and second moments of the inputs.
        w = p.unsqueeze(-1) * resp
        q = w.sum(1).clamp(min=1e-12)
        mom = (w / q.unsqueeze(1)).transpose(1, 2) @ moments  # [B, M', 5H]
        sxx, sxy, syy, mx, my = mom.split(h, -1)
        vxx = (sxx - mx * mx).clamp(min=0) + _JITTER
        vyy = (syy - my * my).clamp(min=0) + _JITTER
        vxy = sxy - mx * my
        # keep |corr| < 1 under rounding
        lim = 0.999 * (vxx * vyy).sqrt()
        vxy = torch.maximum(torch.minimum(vxy, lim), -lim)
        log_q = q.log() - q.sum(-1, keepdim=True).log()
    out_means = (torch.stack([mx, my], -1) + centre).to(dtype)
    sx, sy = vxx.sqrt(), vyy.sqrt()
    out_rho = vxy / (sx * sy)
    out_headings = None
    if headings is not None:
        if resp is None:
            out_headings = pick(headings)
        else:
            w = (p.unsqueeze(-1) * resp).transpose(1, 2)
            hd = headings.to(work)
            out_headings = torch.atan2(w @ torch.sin(hd), w @ torch.cos(hd) + 1e-12).to(headings.dtype)
    return out_means, sx.to(dtype), sy.to(dtype), out_rho.to(dtype), log_q.to(dtype), out_headings


def aggregate_mixture(
    means: torch.Tensor,
    covariances: torch.Tensor,
    log_weights: torch.Tensor,
    num_modes: int,
    tau: float = 2.0,
    em_iters: int = 5,
    headings: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """`aggregate_gmm` with covariances [B,n,H,2,2] in and out: (means, covariances, log_weights, headings)."""
    sx = covariances[..., 0, 0].clamp(min=1e-12).sqrt()
    sy = covariances[..., 1, 1].clamp(min=1e-12).sqrt()
    rho = covariances[..., 0, 1] / (sx * sy)
    mu, sx, sy, rho, logw, heads = aggregate_gmm(means, sx, sy, rho, log_weights, num_modes, tau, em_iters, headings)
    off = rho * sx * sy
    cov = torch.stack([torch.stack([sx * sx, off], -1), torch.stack([off, sy * sy], -1)], -2)
    return mu, cov, logw, heads
