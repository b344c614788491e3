"""The `mlp` baseline: every observation leaf flattened, squashed (symlog) and concatenated into one MLP."""

from __future__ import annotations

import torch
from torch import nn

from policies.observation import Key, ObservationLayout, leading_shape, symlog


def mlp(sizes: list[int], activation: type[nn.Module] = nn.ReLU, last_activation: bool = True) -> nn.Sequential:
    """Linear layers of the given sizes with activations between (and after the last if asked)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if last_activation or i < len(sizes) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


class MLPEncoder(nn.Module):
    """Flattened observation -> features [..., hidden[-1]]; `forward(*tensors)` in `in_keys` order."""

    def __init__(self, layout: ObservationLayout, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        self.layout = layout
        self.in_keys: list[Key] = layout.keys
        self.in_features = sum(layout.num_features(k) for k in self.in_keys)
        self.out_features = int(hidden[-1])
        self.net = mlp([self.in_features, *hidden])

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        if len(tensors) != len(self.in_keys):
            raise ValueError(f"MLPEncoder expects {len(self.in_keys)} tensors ({self.in_keys}), got {len(tensors)}")
        batch = leading_shape(tensors[0], self.layout.shape(self.in_keys[0]))
        flat = [t.reshape(*batch, -1).to(torch.float32) for t in tensors]
        return self.net(symlog(torch.cat(flat, dim=-1)))
