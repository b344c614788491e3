"""MultiPath++ loss: GMM negative log-likelihood with hard assignment to the closest mode, plus mode
classification, per ensemble head with bootstrap masks. Safe on adversarial inputs: invalid steps
are selected out (never multiplied), errors are clipped, |rho| < 1 and sigmas are bounded below.
"""

from __future__ import annotations

import math

import torch

__all__ = ["gaussian_nll", "closest_mode", "mixture_loss"]

_MAX_ERROR = 1e4  # metres; larger errors are clipped (gradient zero beyond) so squares stay finite


def gaussian_nll(diff: torch.Tensor, sigma_x: torch.Tensor, sigma_y: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
    """Per-step negative log density of a 2-D Gaussian at error diff [..., 2]: -> [...]."""
    diff = diff.clamp(-_MAX_ERROR, _MAX_ERROR)
    zx, zy = diff[..., 0] / sigma_x, diff[..., 1] / sigma_y
    one_minus = (1 - rho * rho).clamp(min=1e-6)
    maha = (zx * zx + zy * zy - 2 * rho * zx * zy) / one_minus
    return 0.5 * maha + torch.log(sigma_x) + torch.log(sigma_y) + 0.5 * torch.log(one_minus) + math.log(2 * math.pi)


def closest_mode(means: torch.Tensor, targets: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Index of the mode closest to the target (mean Euclidean over valid steps): means [B,...,L,H,2] -> [B,...]."""
    with torch.no_grad():
        t = targets.reshape(targets.shape[0], *([1] * (means.dim() - 3)), *targets.shape[1:])
        v = valid.reshape(valid.shape[0], *([1] * (means.dim() - 3)), valid.shape[1]).to(means.dtype)
        err = (means - t).clamp(-_MAX_ERROR, _MAX_ERROR)
        dist = (err.square().sum(-1) + 1e-12).sqrt()
        return (dist * v).sum(-1).argmin(-1)


def mixture_loss(
    means: torch.Tensor,
    sigma_x: torch.Tensor,
    sigma_y: torch.Tensor,
    rho: torch.Tensor,
    log_probs: torch.Tensor,
    targets: torch.Tensor,
    target_valid: torch.Tensor,
    head_mask: torch.Tensor | None = None,
    headings: torch.Tensor | None = None,
    target_headings: torch.Tensor | None = None,
    classification_weight: float = 1.0,
) -> dict[str, torch.Tensor]:
    """Loss of per-head mixtures: means [B,E,L,H,2], sigmas/rho [B,E,L,H], log_probs [B,E,L] (per head).

    targets [B,H,2], target_valid [B,H]; head_mask [B,E] (bootstrap: which heads each row updates).
    Rows with no valid future step contribute nothing. Returns loss, nll, classification, heading
    (0 when not predicted), ade of the assigned mode, and the assignment [B, E].
    """
    b, e = log_probs.shape[:2]
    valid = target_valid.to(torch.bool)
    targets = torch.where(valid.unsqueeze(-1) & torch.isfinite(targets), targets, torch.zeros_like(targets))
    best = closest_mode(means, targets, valid)  # [B, E]
    idx = best[:, :, None, None, None].expand(-1, -1, 1, *means.shape[3:])
    mu = torch.gather(means, 2, idx).squeeze(2)  # [B, E, H, 2]

    def pick(x: torch.Tensor) -> torch.Tensor:
        return torch.gather(x, 2, best[:, :, None, None].expand(-1, -1, 1, x.shape[-1])).squeeze(2)

    v = valid.unsqueeze(1).expand(-1, e, -1)  # [B, E, H]
    diff = mu - targets.unsqueeze(1)
    step_nll = gaussian_nll(diff, pick(sigma_x), pick(sigma_y), pick(rho))
    zero = torch.zeros((), dtype=means.dtype, device=means.device)
    nll = torch.where(v, step_nll, zero).sum(-1)  # [B, E]
    ce = -torch.gather(log_probs, 2, best.unsqueeze(-1)).squeeze(-1)
    dist = (diff.clamp(-_MAX_ERROR, _MAX_ERROR).square().sum(-1) + 1e-12).sqrt()
    count = v.sum(-1).clamp(min=1)
    ade = torch.where(v, dist, zero).sum(-1) / count
    heading_term = torch.zeros_like(nll)
    if headings is not None and target_headings is not None:
        th = torch.where(valid & torch.isfinite(target_headings), target_headings, torch.zeros_like(target_headings))
        ph = pick(headings)
        heading_term = torch.where(v, 1 - torch.cos(ph - th.unsqueeze(1)), zero).sum(-1)
    weight = valid.any(-1, keepdim=True).expand(-1, e).to(means.dtype)
    if head_mask is not None:
        weight = weight * head_mask.to(means.dtype)
    denom = weight.sum().clamp(min=1.0)

    def mean(x: torch.Tensor) -> torch.Tensor:
        return torch.where(weight > 0, x, zero).mul(weight).sum() / denom

    out = {
        "nll": mean(nll),
        "classification": mean(ce),
        "heading": mean(heading_term),
        "ade": mean(ade),
        "assignment": best,
    }
    out["loss"] = out["nll"] + classification_weight * out["classification"] + out["heading"]
    return out
