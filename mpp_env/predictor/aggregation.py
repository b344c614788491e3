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

import numpy as np
import torch

from mpp_env.predictor.aggregation_kernel import VARIANCE_JITTER

__all__ = ["aggregate_gmm", "aggregate_mixture", "greedy_coverage_centroids", "trajectory_distance"]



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

    means [B, n, H, 2] (or [B, n, 2, H]: the distance is over all coordinates of a mode).

    Also returns the mass each chosen centroid newly covered when it was picked [B, M'].
    """
    b, n = weights.shape
    m = min(num_modes, n)
    with torch.no_grad():
        # trajectory_distance(means, means) <= tau, without its square root and division
        fa = means.flatten(2)
        sq = fa.square().sum(-1)
        d2 = torch.baddbmm(sq.unsqueeze(-1) + sq.unsqueeze(1), fa, fa.transpose(1, 2), alpha=-2.0)
        within = d2 <= tau * tau * (fa.shape[-1] // 2)  # [B, i, candidate]; mean over steps of squared distances
        within_f = within.to(weights.dtype)
        covered_by = within.transpose(1, 2).contiguous()  # [B, candidate, i]: one row gathered per pick
        free = weights.clone().unsqueeze(1)  # [B, 1, i]: mass not yet covered
        # Ties broken by the mode's own weight, then index; a picked mode's bias becomes -inf (never twice).
        bias = (1e-6 * weights).unsqueeze(1)
        rows = torch.arange(b, device=means.device)
        picks, gains = [], []
        for _ in range(m):
            gain, pick = torch.baddbmm(bias, free, within_f).squeeze(1).max(1)  # [B]
            picks.append(pick)
            gains.append(gain)
            bias[rows, 0, pick] = -math.inf
            free.masked_fill_(covered_by[rows, pick].unsqueeze(1), 0.0)
    return torch.stack(picks, 1), torch.stack(gains, 1).clamp(min=0)


def _position_table(mu: torch.Tensor) -> torch.Tensor:
    """[x, y, x^2, xy, y^2] per input mode and step [B, n, 5, H] from mu [B, n, 2, H] (float64).

    Both EM steps read it whole: the E-step's quadratic form is its dot product with per-component
    coefficients, the M-step's first and second moments are its responsibility-weighted average.
    """
    x, y = mu[:, :, 0], mu[:, :, 1]
    return torch.cat([mu, torch.stack([x * x, x * y, y * y], 2)], 2)


def _covariance_table(sigma_x: torch.Tensor, sigma_y: torch.Tensor, rho: torch.Tensor,
                      headings: torch.Tensor | None) -> torch.Tensor:
    """[Sxx, Sxy, Syy (, sin h, cos h)] per input mode and step [B, n, 3 or 5, H], in the input dtype: the
    M-step averages them too, and nothing cancels in them (float32 is exact enough)."""
    blocks = [sigma_x * sigma_x, rho * sigma_x * sigma_y, sigma_y * sigma_y]
    if headings is not None:
        blocks += [torch.sin(headings), torch.cos(headings)]
    return torch.stack(blocks, 2)


def _covariances(second: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """Fitted (xx, xy, yy) [B,M,3,H] from the weighted second moments [B,M,3,H] and means [B,M,2,H]."""
    mx, my = mean[:, :, 0], mean[:, :, 1]
    vxx = (second[:, :, 0] - mx * mx).clamp(min=0) + VARIANCE_JITTER
    vyy = (second[:, :, 2] - my * my).clamp(min=0) + VARIANCE_JITTER
    # keep |corr| < 1 under rounding (the bound needs no float64: float64 sqrt is ~4x slower here)
    lim = (vxx * vyy).to(torch.float32).sqrt_().to(vxx.dtype).mul_(0.999)
    vxy = torch.clamp(second[:, :, 1] - mx * my, min=-lim, max=lim)
    return torch.stack([vxx, vxy, vyy], 2)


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
    headings [B,n,H] are averaged on the circle with the same responsibilities. The position moments are
    computed in float64 whatever the input dtype (results in it): the expanded quadratic forms and second moments
    cancel catastrophically in float32 (errors up to 5e-4 in sigma and 2e-3 in rho on the shipped checkpoint).
    """
    inputs = (means, sigma_x, sigma_y, rho, log_weights) + (() if headings is None else (headings,))
    if (means.device.type == "cpu" and all(t.dtype == torch.float32 for t in inputs)
            and not (torch.is_grad_enabled() and any(t.requires_grad for t in inputs))):
        return _aggregate_without_grad(means, sigma_x, sigma_y, rho, log_weights, num_modes, tau, em_iters, headings)
    dtype, (b, n, h, _) = means.dtype, means.shape
    work = torch.float64
    p = _softmax_last(log_weights.to(work))
    mu = means.transpose(2, 3).to(work, memory_format=torch.contiguous_format)  # [B, n, 2, H]
    centre = mu.detach().mean(1, keepdim=True)  # work relative to the mixture's centre (precision)
    mu = mu - centre
    chosen, gains = greedy_coverage_centroids(mu, p, num_modes, tau)
    m = chosen.shape[1]
    positions = _position_table(mu)  # [B, n, 5, H]
    covs = _covariance_table(sigma_x, sigma_y, rho, headings)  # [B, n, 3|5, H]
    quad = positions.view(b, n, 5 * h)
    cov_flat = covs.view(b, n, -1)

    # Initial components: the chosen modes themselves (their means and covariances).
    rows = torch.arange(b, device=means.device).unsqueeze(1)
    mean = mu[rows, chosen]  # [B, M', 2, H]
    cov = covs[rows, chosen, :3].to(work)
    log_q = (gains.clamp(min=1e-6) / gains.clamp(min=1e-6).sum(-1, keepdim=True)).log()
    const0 = 2 * h * math.log(2 * math.pi)
    mom_cov = None
    for it in range(max(em_iters, 0)):
        # E-step: log N(mu_i; m_j, S_j) summed over steps, as quad_i . coeffs_j + const_j, with coeffs the blocks
        # [-2 lin_x, -2 lin_y, P_xx, 2 P_xy, P_yy] matching quad's [x, y, x^2, xy, y^2]; lin = P m.
        vxx, vxy, vyy = cov[:, :, 0], cov[:, :, 1], cov[:, :, 2]
        det = torch.addcmul(vxx * vyy, vxy, vxy, value=-1.0).clamp(min=1e-12)
        inv = det.reciprocal()
        pxx, pxy, pyy = vyy * inv, -vxy * inv, vxx * inv
        mx, my = mean[:, :, 0], mean[:, :, 1]
        lin_x, lin_y = torch.addcmul(pxx * mx, pxy, my), torch.addcmul(pxy * mx, pyy, my)
        coeffs = torch.stack([-2 * lin_x, -2 * lin_y, pxx, 2 * pxy, pyy], 2)
        const = torch.addcmul(torch.addcmul(det.log(), mx, lin_x), my, lin_y).sum(-1) + const0
        maha_plus = torch.baddbmm(const.unsqueeze(1), quad, coeffs.view(b, m, -1).transpose(1, 2))  # [B, n, M']
        a = log_q.unsqueeze(1) - 0.5 * maha_plus
        # exp of hugely negative arguments takes a slow path on CPU: below e^-80 relative nothing counts anyway
        e = (a - a.amax(-1, keepdim=True)).clamp(min=-80.0).exp()
        resp = e / e.sum(-1, keepdim=True)
        # M-step: q_j, and the weighted moments of the inputs (their headings too, the last time).
        w = p.unsqueeze(-1) * resp
        q = w.sum(1).clamp(min=1e-12)
        wn = (w / q.unsqueeze(1)).transpose(1, 2)  # [B, M', n]
        mom = (wn @ quad).view(b, m, 5, h)
        cov_cols = cov_flat if it == em_iters - 1 else cov_flat[..., : 3 * h]
        mom_cov = (wn.to(covs.dtype) @ cov_cols).view(b, m, -1, h)
        mean = mom[:, :, :2]
        cov = _covariances(mom[:, :, 2:] + mom_cov[:, :, :3], mean)
        log_q = q.log() - q.sum(-1, keepdim=True).log()
    out_means = (mean + centre).transpose(2, 3).to(dtype, memory_format=torch.contiguous_format)
    sd = cov[:, :, 0::2].to(torch.float32).sqrt_()  # contiguous float32: ~10x faster than a strided float64 sqrt
    out_rho = cov[:, :, 1] / (sd[:, :, 0] * sd[:, :, 1]).to(work)
    out_headings = None
    if headings is not None:
        if mom_cov is None:
            out_headings = headings[rows, chosen]
        else:
            out_headings = torch.atan2(mom_cov[:, :, 3], mom_cov[:, :, 4] + 1e-12).to(headings.dtype)
    sd = sd.to(dtype)
    return out_means, sd[:, :, 0], sd[:, :, 1], out_rho.to(dtype), log_q.to(dtype), out_headings


def _aggregate_without_grad(
    means: torch.Tensor, sigma_x: torch.Tensor, sigma_y: torch.Tensor, rho: torch.Tensor, log_weights: torch.Tensor,
    num_modes: int, tau: float, em_iters: int, headings: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """`aggregate_gmm` through the per-row numba kernel (float32 CPU inputs, no gradient): ~100 small tensor
    operations become one pass per row; same algorithm and float64 work precision."""
    from mpp_env.predictor.aggregation_kernel import aggregate_rows

    b, n, h, _ = means.shape

    def arr(t: torch.Tensor):
        return t.detach().contiguous().numpy()

    heads = arr(headings) if headings is not None else np.zeros((b, 1, 1), np.float32)
    out = aggregate_rows(arr(means), arr(sigma_x), arr(sigma_y), arr(rho), arr(log_weights), heads,
                         headings is not None, min(num_modes, n), float(tau), max(int(em_iters), 0))
    mu, sx, sy, r, logw, hd = (torch.from_numpy(o) for o in out)
    return mu, sx, sy, r, logw, (hd if headings is not None else None)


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
