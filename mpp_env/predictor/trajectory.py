"""Trajectory representations: how a mode's network outputs become positions (and headings).

raw: positions per step; heading: positions and heading per step; control: acceleration and
heading rate integrated by the paper's Algorithm 1 (midpoint speed and heading, curvature cap
from the vehicle size, at the rear axle); poly: a polynomial in time per coordinate.
Every representation also emits per-step (sigma_x, sigma_y, rho), always a valid covariance.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["TrajectoryDecoder", "integrate_controls", "path_headings", "wheelbase_from_length", "MAX_STEER"]

MAX_STEER = 0.6  # rad: the steering limit behind the curvature cap kappa_max = tan(MAX_STEER) / wheelbase
ACCEL_SCALE = 4.0  # m/s^2 per unit of network output
YAW_RATE_SCALE = 0.5  # rad/s per unit of network output


def _elu_plus_one(x: torch.Tensor) -> torch.Tensor:
    """elu(x) + 1 as relu(x) + exp(min(x, 0)): the same values, ~2.5x faster on CPU than F.elu (expm1)."""
    return F.relu(x) + torch.exp(x.clamp(max=0))


def wheelbase_from_length(length: torch.Tensor) -> torch.Tensor:
    """Wheelbase assumed from the vehicle length (60 %, at least 0.5 m), centred on the box."""
    return (0.6 * length).clamp(min=0.5)


def integrate_controls(
    accel: torch.Tensor, yaw_rate: torch.Tensor, speed0: torch.Tensor, length: torch.Tensor, dt: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Centre positions x, y [..., H] and headings [..., H] from controls [..., H] (Algorithm 1, vectorised).

    What it models: a kinematic bicycle whose wheelbase is assumed to be 0.6 x the box length, centred on the
    box (so the rear axle sits 0.3 L behind the centre; no per-vehicle axle position is known), moving forward
    only. Starts at the agent frame's origin with heading 0 and speed `speed0` [...]. Per step:
    v' = max(v + a dt, 0) (braking stops the vehicle, it never reverses); v_mid = (v + v')/2; omega capped
    to kappa_max v_mid; theta' = theta + omega dt; theta_mid = (theta + theta')/2; the rear axle moves
    v_mid dt along theta_mid; the centre is half a wheelbase ahead of it along theta'.
    """
    wheelbase = wheelbase_from_length(length).unsqueeze(-1)
    kappa_max = math.tan(MAX_STEER) / wheelbase
    # v_t = max(v_{t-1} + a_t dt, 0) without a loop (Lindley's recursion): the free sum minus its lowest dip.
    free = speed0.unsqueeze(-1) + torch.cumsum(accel, -1) * dt
    v = free - free.cummin(-1).values.clamp(max=0)
    v_prev = torch.cat([speed0.unsqueeze(-1), v[..., :-1]], -1)
    v_mid = 0.5 * (v + v_prev)
    cap = kappa_max * v_mid.abs()
    omega = torch.maximum(torch.minimum(yaw_rate, cap), -cap)
    theta = torch.cumsum(omega, -1) * dt
    theta_prev = torch.cat([torch.zeros_like(theta[..., :1]), theta[..., :-1]], -1)
    theta_mid = 0.5 * (theta + theta_prev)
    half = 0.5 * wheelbase
    rear_x = -half + torch.cumsum(v_mid * torch.cos(theta_mid), -1) * dt
    rear_y = torch.cumsum(v_mid * torch.sin(theta_mid), -1) * dt
    return rear_x + half * torch.cos(theta), rear_y + half * torch.sin(theta), theta


def path_headings(xy: torch.Tensor, min_step: float = 0.05) -> torch.Tensor:
    """Headings [..., H] of a path [..., H, 2] that starts after the origin: the direction of each step, the last
    moving step's direction while it stands still (0 before it first moves)."""
    step = torch.diff(xy, dim=-2, prepend=torch.zeros_like(xy[..., :1, :]))
    moving = step.norm(dim=-1) > min_step
    raw = torch.atan2(step[..., 1], step[..., 0]) * moving
    idx = torch.arange(xy.shape[-2], device=xy.device).expand(moving.shape) * moving
    return torch.gather(raw, -1, idx.cummax(-1).values)


class TrajectoryDecoder(nn.Module):
    """Turns [..., num_params] per-mode outputs into means [..., H, 2], sigmas, rho [..., H], headings."""

    def __init__(self, kind: str, horizon: int, dt: float, position_scale: float = 10.0, poly_degree: int = 5,
                 min_sigma: float = 0.05, max_rho: float = 0.95):
        super().__init__()
        self.kind, self.horizon, self.dt = kind, horizon, dt
        self.position_scale, self.poly_degree = position_scale, poly_degree
        self.min_sigma, self.max_rho = min_sigma, max_rho
        shape_params = {"raw": 2 * horizon, "heading": 3 * horizon, "control": 2 * horizon,
                        "poly": 2 * poly_degree}
        if kind not in shape_params:
            raise ValueError(f"unknown trajectory representation {kind!r}")
        self.shape_params = shape_params[kind]
        self.num_params = self.shape_params + 3 * horizon
        # Powers (t / T)^k, k = 1..d: positions start at the origin at t = 0.
        t = torch.arange(1, horizon + 1, dtype=torch.float32) / horizon
        self.register_buffer("poly_basis", t[:, None] ** torch.arange(1, poly_degree + 1), persistent=False)

    def initial_bias(self, sigma: float = 2.0) -> torch.Tensor:
        """Output bias [num_params] for a calm start: zero shape (stationary, or constant speed for
        controls), standard deviations about `sigma` metres, no correlation."""
        bias = torch.zeros(self.num_params)
        cov = bias[self.shape_params:].view(self.horizon, 3)
        y = max(sigma - self.min_sigma, 1e-3)  # inverse of elu(x) + 1
        cov[:, :2] = y - 1 if y >= 1 else math.log(y)
        return bias

    def around_anchors(self, traj: dict[str, torch.Tensor], anchors: torch.Tensor, speed0: torch.Tensor
                       ) -> dict[str, torch.Tensor]:
        """Modes as residuals to fixed anchor trajectories [E, L, H, 2] (k-means anchors, MultiPath): a mode with
        zero shape output is its anchor. Controls start at the agent's speed, so their residual is the departure
        from the constant-speed rollout (adding the rollout itself would move the agent twice); headings turn
        with the anchor's path."""
        means = traj["means"]
        if self.kind == "control":
            t = torch.arange(1, self.horizon + 1, dtype=means.dtype, device=means.device) * self.dt
            along = speed0.to(means.dtype).reshape(-1, *([1] * (means.dim() - 2))) * t
            means = means - torch.stack([along, torch.zeros_like(along)], -1)
        anchors = anchors.to(means.dtype)
        out = dict(traj, means=means + anchors)
        if traj["headings"] is not None:
            out["headings"] = traj["headings"] + path_headings(anchors)
        return out

    @property
    def predicts_headings(self) -> bool:
        return self.kind in ("heading", "control")

    def forward(self, params: torch.Tensor, speed0: torch.Tensor, length: torch.Tensor) -> dict[str, torch.Tensor]:
        """params [B, ..., num_params]; speed0, length [B] broadcast over the mode axes."""
        h = self.horizon
        shape, cov = params[..., : self.shape_params], params[..., self.shape_params:]
        lead = params.shape[:-1]
        headings = None
        if self.kind in ("raw", "heading"):
            means = shape[..., : 2 * h].reshape(*lead, h, 2) * self.position_scale
            if self.kind == "heading":
                headings = shape[..., 2 * h:]
        elif self.kind == "poly":
            coeffs = shape.reshape(*lead, 2, self.poly_degree) * self.position_scale
            means = torch.einsum("...cd,td->...tc", coeffs, self.poly_basis)
        else:
            extra = params.dim() - 2
            s0 = speed0.reshape(-1, *([1] * extra)).expand(lead)
            ln = length.reshape(-1, *([1] * extra)).expand(lead)
            ctrl = shape.reshape(*lead, h, 2)
            x, y, headings = integrate_controls(ctrl[..., 0] * ACCEL_SCALE, ctrl[..., 1] * YAW_RATE_SCALE, s0, ln,
                                                self.dt)
            means = torch.stack([x, y], -1)
        # One copy to [3, ..., H] makes every per-entry op below contiguous (strided ones are ~3x slower on CPU).
        cx, cy, r = cov.reshape(*lead, h, 3).movedim(-1, 0).contiguous()
        # elu + 1 > 0 and x / sqrt(1 + x^2) in (-1, 1): smooth, cheap on CPU, always a valid covariance
        sigma_x = self.min_sigma + _elu_plus_one(cx)
        sigma_y = self.min_sigma + _elu_plus_one(cy)
        rho = self.max_rho * r * torch.rsqrt(1 + r * r)
        return {"means": means, "sigma_x": sigma_x, "sigma_y": sigma_y, "rho": rho, "headings": headings}
