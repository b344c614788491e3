"""A policy checkpoint's actor as plain PyTorch: the deterministic action without TorchRL or TensorDict, whose
import (~3 s: tensordict imports torch._dynamo) was most of `mpp demo`'s warm start. The same numbers as the
TorchRL actor under `policies.deterministic()` (tests/test_policies_inference.py holds them equal).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from policies.checkpoint import LOAD_ERRORS, read_policy_payload, serving_env_options, weights_error
from policies.factory import PolicyConfig, make_encoder
from policies.networks import GaussianParams, Logits
from policies.observation import Key

# The TorchRL actor's state dict nests the head as ProbabilisticActor.module[0] (TensorDictModule).module.
_ACTOR_PREFIX = "module.0.module."


def _lookup(obs: Mapping[str, Any], key: Key) -> torch.Tensor:
    """obs[key] for an observation key (a path: ("ego",), ("prediction", "means"))."""
    value: Any = obs
    for part in key:
        value = value[part]
    return value


class InferenceActor(nn.Module):
    """The actor of `config`, mapping an observation dict of tensors [..., ...] to its deterministic action:
    tanh of the Normal's location clipped as TorchRL's safe tanh (then scaled to the action bounds) for a
    continuous policy, the most likely action (an index, or one-hot) for a discrete one."""

    def __init__(self, config: PolicyConfig):
        super().__init__()
        self.policy_config = config
        self.env_options: dict[str, Any] = {}  # env options it is served with (forecast refresh)
        encoder = make_encoder(config)
        self.in_keys = list(encoder.in_keys)
        a = config.action
        self.continuous = a["type"] == "continuous"
        if self.continuous:
            self.head: nn.Module = GaussianParams(encoder, int(a["dim"]))
            low, high = torch.tensor(a["low"], dtype=torch.float32), torch.tensor(a["high"], dtype=torch.float32)
            self.register_buffer("low", low)
            self.register_buffer("high", high)
            self.bounded = bool((low != -1.0).any() or (high != 1.0).any())
        else:
            self.head = Logits(encoder, int(a["n"]))
            self.one_hot = bool(a.get("one_hot", False))

    @torch.no_grad()
    def forward(self, obs: Mapping[str, Any]) -> torch.Tensor:
        tensors = [_lookup(obs, k) for k in self.in_keys]
        if self.continuous:
            loc, _ = self.head(*tensors)
            limit = 1.0 - torch.finfo(loc.dtype).resolution
            action = loc.tanh().clamp(-limit, limit)
            if self.bounded:
                action = (self.high + self.low) / 2 + (self.high - self.low) / 2 * action
            return action
        index = self.head(*tensors).argmax(-1)
        if self.one_hot:
            return torch.nn.functional.one_hot(index, self.head.logits.out_features)
        return index


def load_inference_actor(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> InferenceActor:
    """`save_policy`'s actor as an InferenceActor (errors as `load_policy`'s); its `env_options` are the env options
    it is served with (`serving_env_options`)."""
    payload = read_policy_payload(path, map_location)
    try:
        actor = InferenceActor(PolicyConfig.from_dict(payload["config"]))
        weights = {k.removeprefix(_ACTOR_PREFIX): v for k, v in payload["actor"].items()}
        actor.head.load_state_dict(weights)
    except LOAD_ERRORS as e:
        raise weights_error(path, e) from e
    actor.env_options = serving_env_options(payload.get("extra"))
    return actor.eval()
