"""PredictorOutput: the Gaussian-mixture forecast of each agent, in its frame, and frame changes."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch

__all__ = ["PredictorOutput", "covariance_from_sigmas", "sigmas_from_covariance", "transform_output"]


def covariance_from_sigmas(sigma_x: torch.Tensor, sigma_y: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
    """[..., 2, 2] covariance from standard deviations and correlation."""
    off = rho * sigma_x * sigma_y
    return torch.stack([torch.stack([sigma_x**2, off], -1), torch.stack([off, sigma_y**2], -1)], -2)


def sigmas_from_covariance(cov: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(sigma_x, sigma_y, rho) of a [..., 2, 2] covariance."""
    sx = cov[..., 0, 0].clamp(min=1e-12).sqrt()
    sy = cov[..., 1, 1].clamp(min=1e-12).sqrt()
    rho = (cov[..., 0, 1] / (sx * sy)).clamp(-0.999999, 0.999999)
    return sx, sy, rho


@dataclass
class PredictorOutput:
    """Forecasts per agent row B: M modes over H steps, in the agent's frame at the prediction step.

    embedding [B, D]; means [B, M, H, 2]; sigma_x, sigma_y, rho [B, M, H]; log_probs [B, M] (log of
    mode probabilities, summing to one); headings [B, M, H] or None. raw_* hold the E*L per-head
    modes before aggregation (raw_log_probs [B, E, L] normalised within each head), used by the loss.
    """

    embedding: torch.Tensor
    means: torch.Tensor
    sigma_x: torch.Tensor
    sigma_y: torch.Tensor
    rho: torch.Tensor
    log_probs: torch.Tensor
    headings: torch.Tensor | None = None
    raw_means: torch.Tensor | None = None
    raw_sigma_x: torch.Tensor | None = None
    raw_sigma_y: torch.Tensor | None = None
    raw_rho: torch.Tensor | None = None
    raw_log_probs: torch.Tensor | None = None
    raw_headings: torch.Tensor | None = None
    road_encoding: torch.Tensor | None = None

    @property
    def covariances(self) -> torch.Tensor:
        """[B, M, H, 2, 2], positive definite by construction (|rho| < 1, sigmas > 0)."""
        return covariance_from_sigmas(self.sigma_x, self.sigma_y, self.rho)

    @property
    def probs(self) -> torch.Tensor:
        return self.log_probs.exp()

    @property
    def num_modes(self) -> int:
        return int(self.means.shape[1])

    def map(self, fn) -> PredictorOutput:
        """Apply fn to every tensor field (e.g. detach, to(device), index rows)."""
        return replace(self, **{f.name: (fn(v) if isinstance(v := getattr(self, f.name), torch.Tensor) else v)
                                for f in fields(self)})

    def detach(self) -> PredictorOutput:
        return self.map(torch.Tensor.detach)

    def to(self, *args, **kwargs) -> PredictorOutput:
        return self.map(lambda t: t.to(*args, **kwargs))

    def __getitem__(self, rows) -> PredictorOutput:
        return self.map(lambda t: t[rows])

    def to_frame(self, pose_from: torch.Tensor, pose_to: torch.Tensor) -> PredictorOutput:
        """The forecasts moved from frames pose_from [B, 3] (global x, y, heading) to frames pose_to [B, 3]."""
        return transform_output(self, pose_from, pose_to)

    def to_global(self, pose: torch.Tensor) -> PredictorOutput:
        """The forecasts in global coordinates (means in float64), given the agent poses [B, 3]."""
        return transform_output(self, pose, torch.zeros_like(pose, dtype=torch.float64), dtype=torch.float64)


def transform_output(
    out: PredictorOutput, poses_src: torch.Tensor, poses_dst: torch.Tensor, dtype: torch.dtype | None = None
) -> PredictorOutput:
    """Move means, covariances and headings from frames poses_src [B, 3] to frames poses_dst [B, 3].

    A pose is (x, y, heading) of the frame's origin and +x axis in global coordinates; computed in
    float64 so large global coordinates keep centimetre precision; means come back in `dtype` (default: theirs).
    Raw per-head modes are left as they were.
    """
    src, dst = poses_src.to(torch.float64), poses_dst.to(torch.float64)
    dtheta = src[:, 2] - dst[:, 2]
    c, s = torch.cos(dst[:, 2]), torch.sin(dst[:, 2])
    gx, gy = src[:, 0] - dst[:, 0], src[:, 1] - dst[:, 1]
    shift = torch.stack([c * gx + s * gy, -s * gx + c * gy], -1)  # src origin expressed in dst frame
    cr, sr = torch.cos(dtheta), torch.sin(dtheta)
    rot = torch.stack([torch.stack([cr, -sr], -1), torch.stack([sr, cr], -1)], -2)  # [B, 2, 2]
    means = torch.einsum("bij,bmhj->bmhi", rot, out.means.to(torch.float64)) + shift[:, None, None, :]
    cov = out.covariances.to(torch.float64)
    cov = torch.einsum("bij,bmhjk,blk->bmhil", rot, cov, rot)
    sx, sy, rho = sigmas_from_covariance(cov)
    dtype = dtype or out.means.dtype
    headings = None
    if out.headings is not None:
        headings = torch.remainder(out.headings + dtheta[:, None, None].to(out.headings.dtype) + torch.pi,
                                   2 * torch.pi) - torch.pi
    return replace(out, means=means.to(dtype), sigma_x=sx.to(out.sigma_x.dtype), sigma_y=sy.to(out.sigma_x.dtype),
                   rho=rho.to(out.rho.dtype), headings=headings)
