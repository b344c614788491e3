"""MultiPath++ decoder: E heads of L anchor embeddings, a set function over the anchors with the agent
embedding as context, and an MLP giving each mode's trajectory parameters and logit.

Anchors are learned embeddings, or (`anchor_kind="kmeans"`) fixed trajectories from k-means on
training futures: their embedding is a linear map of the trajectory and the modes predict offsets to them.
"""

from __future__ import annotations

import torch
from torch import nn

from mpp_env.predictor.anchors import kmeans_anchors as _kmeans
from mpp_env.predictor.config import PredictorConfig
from mpp_env.predictor.layers import MCG, MLP, make_set_function

__all__ = ["AnchorDecoder", "kmeans_anchors"]


class AnchorDecoder(nn.Module):
    """embedding [B, D] -> per-head mode parameters [B, E, L, P] and logits [B, E, L]."""

    def __init__(self, cfg: PredictorConfig, embed_dim: int, num_params: int, initial_bias: torch.Tensor | None = None):
        super().__init__()
        e, n, w, h = cfg.num_heads, cfg.num_anchors, cfg.width, cfg.horizon
        self.kmeans = cfg.anchor_kind == "kmeans"
        if self.kmeans:
            self.register_buffer("anchor_trajectories", torch.zeros(e, n, h, 2))
            self.anchor_in = nn.Linear(2 * h, w)
        else:
            self.anchors = nn.Parameter(torch.randn(e, n, w))
        self.sets = nn.ModuleList(
            [make_set_function(cfg.set_function, w, embed_dim, cfg.decoder_blocks, cfg.mlp_layers, cfg.pool,
                               cfg.layer_norm) for _ in range(e)]
        )
        self.outs = nn.ModuleList([MLP(w, num_params + 1, 1, width=w, layer_norm=cfg.layer_norm) for _ in range(e)])
        with torch.no_grad():  # small initial outputs around the representation's calm start
            for out in self.outs:
                out[-1].weight.mul_(0.1)
                out[-1].bias.zero_()
                if initial_bias is not None:
                    out[-1].bias[:-1].copy_(initial_bias)

    def anchor_embeddings(self) -> torch.Tensor:
        if self.kmeans:
            traj = self.anchor_trajectories
            return self.anchor_in(traj.reshape(*traj.shape[:2], -1) / 10.0)
        return self.anchors

    def forward(self, embedding: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b = embedding.shape[0]
        anchors = self.anchor_embeddings()
        outs = []
        for head, (set_fn, out) in enumerate(zip(self.sets, self.outs)):
            # An MCG takes the anchors [L, W] shared by all rows (its first element MLP then runs once).
            elems = anchors[head] if isinstance(set_fn, MCG) else anchors[head].unsqueeze(0).expand(b, -1, -1)
            s, _ = set_fn(elems, None, embedding)
            outs.append(out(s))
        raw = torch.stack(outs, 1)  # [B, E, L, P + 1]
        return raw[..., :-1], raw[..., -1]


def kmeans_anchors(
    trajectories: torch.Tensor, valid: torch.Tensor | None, num_anchors: int, iters: int = 50, seed: int = 0
) -> torch.Tensor:
    """k-means centres [L, H, 2] of the fully valid future trajectories [N, H, 2] (`anchors.kmeans_anchors`);
    with fewer valid trajectories than anchors, the centres found are repeated."""
    x = trajectories
    if valid is not None:
        x = x[valid.all(-1)]
    if x.shape[0] == 0:
        raise ValueError("kmeans_anchors: no fully valid trajectory")
    k = min(num_anchors, x.shape[0])
    centres = torch.from_numpy(_kmeans(x.detach().cpu().numpy(), k, iters=iters, seed=seed))
    return centres[torch.arange(num_anchors) % k]
