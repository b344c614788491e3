"""Q(s, a) networks for off-policy actor-critic (SAC): the policy's observation encoder (set or mlp) with the
action concatenated to its features before an MLP head, as a TensorDictModule writing `state_action_value`.

Built from the same PolicyConfig as the actor, so a Q-network reads exactly the observation keys the actor
reads (the prediction-blind twin's Q-network never reads a forecast).
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from policies.factory import PolicyConfig, make_encoder
from policies.mlp import mlp
from policies.observation import nested_key


class QValue(nn.Module):
    """(observation tensors in `encoder.in_keys` order, action) -> Q [..., 1]."""

    def __init__(self, encoder: nn.Module, action_dim: int, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        self.encoder = encoder
        self.action_dim = int(action_dim)
        self.head = mlp([encoder.out_features + self.action_dim, *hidden, 1], last_activation=False)

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        *observation, action = tensors
        features = self.encoder(*observation)
        if action.shape[-1] != self.action_dim or action.shape[:-1] != features.shape[:-1]:
            raise ValueError(f"QValue: action of shape {tuple(action.shape)} does not match the observation batch "
                             f"{tuple(features.shape[:-1])} and action_dim {self.action_dim}")
        return self.head(torch.cat([features, action.to(features.dtype)], -1))


def qvalue_network(
    config: PolicyConfig, hidden: tuple[int, ...] = (256, 256), action_key: str = "action"
) -> TensorDictModule:
    """A fresh Q-network for continuous actions of `config`'s policy (carries it as `.policy_config`)."""
    if config.action.get("type") != "continuous":
        raise ValueError(f"qvalue_network needs a continuous action space, the policy's is {config.action}")
    encoder = make_encoder(config)
    module = TensorDictModule(
        QValue(encoder, int(config.action["dim"]), hidden),
        in_keys=[nested_key(k) for k in encoder.in_keys] + [action_key],
        out_keys=["state_action_value"],
    )
    module.policy_config = config
    return module


def copy_actor_encoder(qvalue: TensorDictModule, actor: nn.Module) -> None:
    """Start the Q-network's encoder from the actor's (e.g. behaviour-cloned) encoder weights (a copy, not tied)."""
    source = actor.module[0].module.encoder  # ProbabilisticActor -> TensorDictModule -> GaussianParams
    qvalue.module.encoder.load_state_dict(source.state_dict())
