"""Action heads on top of an observation encoder: a tanh-normal actor for continuous actions, a categorical
actor for discrete ones (TorchRL ProbabilisticActor), a value head, and a deterministic mode for evaluation.

The continuous head's scale is state-independent (a learned log-std per action dim), as in CleanRL's PPO:
it keeps behaviour-cloned policies well-behaved when PPO fine-tunes them.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torch.distributions import Categorical
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import OneHotCategorical, ProbabilisticActor, TanhNormal, ValueOperator

from policies.networks import GaussianParams, Logits, Value
from policies.observation import nested_key


def tanh_normal_actor(
    encoder: nn.Module, action_dim: int, low: float | torch.Tensor = -1.0, high: float | torch.Tensor = 1.0,
    spec=None, action_key: str = "action",
) -> ProbabilisticActor:
    """A ProbabilisticActor writing `loc`, `scale`, `action` and `action_log_prob` from the encoder's in_keys."""
    params = TensorDictModule(
        GaussianParams(encoder, action_dim), in_keys=[nested_key(k) for k in encoder.in_keys], out_keys=["loc", "scale"]
    )
    return ProbabilisticActor(
        params,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high},
        return_log_prob=True,
        default_interaction_type=ExplorationType.RANDOM,  # sample unless inside `deterministic()`
    )


def categorical_actor(
    encoder: nn.Module, num_actions: int, one_hot: bool = False, spec=None, action_key: str = "action"
) -> ProbabilisticActor:
    """A ProbabilisticActor over `num_actions` (integer index, or one-hot when the env's spec is one-hot)."""
    logits = TensorDictModule(
        Logits(encoder, num_actions), in_keys=[nested_key(k) for k in encoder.in_keys], out_keys=["logits"]
    )
    return ProbabilisticActor(
        logits,
        in_keys=["logits"],
        out_keys=[action_key],
        spec=spec,
        distribution_class=OneHotCategorical if one_hot else Categorical,
        return_log_prob=True,
        default_interaction_type=ExplorationType.RANDOM,  # sample unless inside `deterministic()`
    )


def value_critic(encoder: nn.Module) -> ValueOperator:
    """A ValueOperator writing `state_value` from the encoder's in_keys."""
    return ValueOperator(Value(encoder), in_keys=[nested_key(k) for k in encoder.in_keys], out_keys=["state_value"])


@contextlib.contextmanager
def deterministic() -> Iterator[None]:
    """Evaluate without sampling: tanh(loc) for the tanh-normal head, argmax for the categorical head."""
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        yield
