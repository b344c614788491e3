"""The policies' plain PyTorch heads over an observation encoder: the pre-tanh Normal's (loc, scale), the
categorical logits and the state value. No TorchRL: `heads.py` wraps them as TorchRL modules for training and
`inference.py` runs them as they are.
"""

from __future__ import annotations

import torch
from torch import nn


class GaussianParams(nn.Module):
    """Encoder features -> (loc, scale) of the pre-tanh Normal; scale = exp(log_std), bounded."""

    def __init__(self, encoder: nn.Module, action_dim: int, init_log_std: float = -0.5):
        super().__init__()
        self.encoder = encoder
        self.loc = nn.Linear(encoder.out_features, action_dim)
        nn.init.orthogonal_(self.loc.weight, gain=0.01)
        nn.init.zeros_(self.loc.bias)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(init_log_std)))

    def forward(self, *tensors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = self.loc(self.encoder(*tensors))
        scale = self.log_std.clamp(-5.0, 2.0).exp().expand_as(loc)
        return loc, scale


class Logits(nn.Module):
    """Encoder features -> logits over `num_actions`."""

    def __init__(self, encoder: nn.Module, num_actions: int):
        super().__init__()
        self.encoder = encoder
        self.logits = nn.Linear(encoder.out_features, num_actions)
        nn.init.orthogonal_(self.logits.weight, gain=0.01)
        nn.init.zeros_(self.logits.bias)

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        return self.logits(self.encoder(*tensors))


class Value(nn.Module):
    """Encoder features -> state value [..., 1]."""

    def __init__(self, encoder: nn.Module):
        super().__init__()
        self.encoder = encoder
        self.value = nn.Linear(encoder.out_features, 1)
        nn.init.orthogonal_(self.value.weight, gain=1.0)
        nn.init.zeros_(self.value.bias)

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        return self.value(self.encoder(*tensors))
