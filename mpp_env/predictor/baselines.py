"""Comparison baselines with the model's output type: constant velocity and static k-means anchors.

- `ConstantVelocity`: every agent keeps its current velocity (in its frame: along +x at its speed
  when the logged velocity agrees with the heading); M=1 mode, or M copies of it.
- `KMeansAnchorModel` (MultiPath style): K fixed anchor trajectories from k-means over training
  futures in the agent frame, a small MLP over the agent's own history that classifies the anchor
  and regresses per-step offsets and Gaussian spreads around it.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from mpp_env.checkpoint_io import load_checkpoint
from mpp_env.predictor.anchors import kmeans_anchors
from mpp_env.predictor.output import PredictorOutput

__all__ = ["ConstantVelocity", "KMeansAnchorModel", "fit_kmeans_anchor_model", "kmeans_anchors"]

# Columns of the history state features (mpp_env.predictor.features): x, y, vx, vy, cos, sin, length, width.
_VX, _VY = 2, 3


class ConstantVelocity(nn.Module):
    """x_t = v * t from the agent's velocity at the prediction step (in its frame), isotropic spread.

    The spread grows linearly with time (`sigma0 + sigma_rate * t` metres); with `num_modes` > 1
    the modes are identical copies with equal probability.
    """

    def __init__(self, horizon: int, dt: float = 0.1, num_modes: int = 1, sigma0: float = 0.3,
                 sigma_rate: float = 0.5) -> None:
        super().__init__()
        self.horizon, self.dt, self.num_modes = int(horizon), float(dt), int(num_modes)
        self.sigma0, self.sigma_rate = float(sigma0), float(sigma_rate)

    def forward(self, batch: dict[str, torch.Tensor]) -> PredictorOutput:
        history = batch["history"]
        velocity = history[:, -1, _VX:_VY + 1].to(torch.float32)  # [B, 2], agent frame
        b = velocity.shape[0]
        t = (torch.arange(1, self.horizon + 1, dtype=torch.float32) * self.dt)  # [H]
        means = (velocity[:, None, None, :] * t[None, None, :, None]).expand(b, self.num_modes, -1, -1)
        sigma = (self.sigma0 + self.sigma_rate * t).expand(b, self.num_modes, -1)
        heading = torch.atan2(velocity[:, 1], velocity[:, 0])
        moving = velocity.norm(dim=-1) > 0.5
        heading = torch.where(moving, heading, torch.zeros_like(heading))
        return PredictorOutput(
            embedding=torch.zeros(b, 0),
            means=means.contiguous(),
            sigma_x=sigma.contiguous(),
            sigma_y=sigma.clone(),
            rho=torch.zeros_like(sigma),
            log_probs=torch.full((b, self.num_modes), -math.log(self.num_modes)),
            headings=heading[:, None, None].expand(b, self.num_modes, self.horizon).contiguous(),
        )


class KMeansAnchorModel(nn.Module):
    """MultiPath-style static anchors: classify which anchor, regress offsets and spreads around it.

    Input: the agent's own history features (flattened, standardised with statistics fitted on the
    training set). Output: PredictorOutput with K modes = anchors + predicted offsets.
    """

    def __init__(self, anchors: np.ndarray | torch.Tensor, history_len: int, state_dim: int, width: int = 128,
                 dt: float = 0.1) -> None:
        super().__init__()
        anchors = torch.as_tensor(np.asarray(anchors), dtype=torch.float32)
        self.k, self.horizon = int(anchors.shape[0]), int(anchors.shape[1])
        self.dt = float(dt)
        self.register_buffer("anchors", anchors)
        in_dim = history_len * (state_dim + 1)
        self.register_buffer("input_mean", torch.zeros(in_dim))
        self.register_buffer("input_std", torch.ones(in_dim))
        self.net = nn.Sequential(nn.Linear(in_dim, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())
        self.logits = nn.Linear(width, self.k)
        self.regress = nn.Linear(width, self.k * self.horizon * 5)  # dx, dy, log sx, log sy, rho
        nn.init.zeros_(self.regress.weight)
        nn.init.zeros_(self.regress.bias)

    @staticmethod
    def inputs(batch: dict[str, torch.Tensor]) -> torch.Tensor:
        hist = batch["history"].to(torch.float32)
        valid = batch["history_valid"].to(torch.float32)[..., None]
        return torch.cat([hist * valid, valid], -1).flatten(1)

    def fit_normalization(self, x: torch.Tensor) -> None:
        self.input_mean.copy_(x.mean(0))
        self.input_std.copy_(x.std(0).clamp(min=1e-3))

    def forward(self, batch: dict[str, torch.Tensor]) -> PredictorOutput:
        x = (self.inputs(batch) - self.input_mean) / self.input_std
        z = self.net(x)
        b = z.shape[0]
        reg = self.regress(z).view(b, self.k, self.horizon, 5)
        means = self.anchors[None] + reg[..., :2]
        sx = nn.functional.softplus(reg[..., 2]) + 0.05
        sy = nn.functional.softplus(reg[..., 3]) + 0.05
        rho = 0.9 * torch.tanh(reg[..., 4])
        return PredictorOutput(embedding=z, means=means, sigma_x=sx, sigma_y=sy, rho=rho,
                               log_probs=torch.log_softmax(self.logits(z), -1))

    def loss(self, out: PredictorOutput, targets: torch.Tensor, target_valid: torch.Tensor) -> dict[str, torch.Tensor]:
        """Hard assignment to the closest anchor: cross-entropy + Gaussian NLL of that mode."""
        v = target_valid.to(torch.float32)
        d = ((self.anchors[None] - targets[:, None]) ** 2).sum(-1)  # [B,K,H]
        closest = (d * v[:, None]).sum(-1).argmin(1)
        idx = closest[:, None, None]
        pick = lambda t: t.gather(1, idx.expand(-1, 1, t.shape[2]))[:, 0]  # noqa: E731
        mx = out.means[..., 0].gather(1, idx.expand(-1, 1, self.horizon))[:, 0]
        my = out.means[..., 1].gather(1, idx.expand(-1, 1, self.horizon))[:, 0]
        sx, sy, rho = pick(out.sigma_x), pick(out.sigma_y), pick(out.rho)
        ex, ey = (targets[..., 0] - mx) / sx, (targets[..., 1] - my) / sy
        one_m = (1 - rho**2).clamp(min=1e-4)
        nll = (torch.log(sx) + torch.log(sy) + 0.5 * torch.log(one_m)
               + (ex**2 + ey**2 - 2 * rho * ex * ey) / (2 * one_m))
        has = v.sum(1) > 0
        nll = (nll * v).sum(1)
        ce = nn.functional.cross_entropy(out.log_probs, closest, reduction="none")
        denom = has.sum().clamp(min=1)
        reg_loss = (nll * has).sum() / denom
        cls_loss = (ce * has).sum() / denom
        return {"loss": reg_loss / max(self.horizon, 1) + cls_loss, "nll": reg_loss, "classification": cls_loss}

    def save(self, path: str | Path) -> None:
        torch.save({"kind": "kmeans_anchor_model", "state_dict": self.state_dict(),
                    "history_len": int(self.input_mean.shape[0]), "width": self.net[0].out_features,
                    "dt": self.dt}, path)

    @classmethod
    def load(cls, path: str | Path) -> KMeansAnchorModel:
        ckpt = load_checkpoint(path, "k-means anchor model")
        state = ckpt["state_dict"]
        anchors = state["anchors"]
        in_dim = ckpt["history_len"]
        model = cls(anchors, 1, in_dim - 1, width=ckpt["width"], dt=ckpt["dt"])
        model.load_state_dict(state)
        return model


def fit_kmeans_anchor_model(
    batch: dict[str, torch.Tensor],
    targets: torch.Tensor,
    target_valid: torch.Tensor,
    num_anchors: int = 16,
    steps: int = 300,
    batch_size: int = 256,
    lr: float = 1e-3,
    width: int = 128,
    dt: float = 0.1,
    seed: int = 0,
) -> KMeansAnchorModel:
    """Anchors by k-means over the fully observed training futures, then Adam on the anchor loss."""
    torch.manual_seed(seed)
    full = target_valid.all(1)
    futures = targets[full].numpy() if full.sum() >= num_anchors else targets.numpy()
    anchors = kmeans_anchors(futures, num_anchors, seed=seed)
    h1, state_dim = batch["history"].shape[1], batch["history"].shape[2]
    model = KMeansAnchorModel(anchors, h1, state_dim, width=width, dt=dt)
    x_all = KMeansAnchorModel.inputs(batch)
    model.fit_normalization(x_all)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    n = targets.shape[0]
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        rows = torch.randint(0, n, (min(batch_size, n),), generator=gen)
        sub = {"history": batch["history"][rows], "history_valid": batch["history_valid"][rows]}
        losses = model.loss(model(sub), targets[rows], target_valid[rows])
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
    return model.eval()
