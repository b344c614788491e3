"""`make_actor_critic`: the actor and critic TensorDict modules for an observation space/spec and action spec.

Everything needed to rebuild them lives in a PolicyConfig of plain JSON types (what checkpoints store).
Actor and critic have separate encoders (no shared trunk), the usual choice for PPO on continuous control.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from torch import nn

from policies.mlp import MLPEncoder
from policies.observation import ObservationLayout
from policies.set_policy import SetEncoder

if TYPE_CHECKING:  # TorchRL is imported where the actor and critic are built, not by the config or the encoders
    from torchrl.modules import ProbabilisticActor, ValueOperator

KINDS = ("set", "mlp")


@dataclass
class PolicyConfig:
    """What a policy is: encoder kind and sizes, whether it reads forecasts, its observation and actions."""

    observation: dict[str, list[int]]  # ObservationLayout.to_dict()
    action: dict[str, Any]  # {"type": "continuous", "dim", "low", "high"} | {"type": "discrete", "n", "one_hot"}
    kind: str = "set"
    use_prediction: bool = True
    width: int = 64  # set encoder width
    num_blocks: int = 2  # CG blocks per MCG
    mlp_layers: int = 0  # hidden layers inside each set-encoder MLP (0: one Linear, as the small predictor)
    read_embedding: bool = False  # set encoder with forecasts: also read the predictor's embedding of the ego
    hidden: list[int] = field(default_factory=lambda: [256, 256])  # mlp encoder layers

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"PolicyConfig.kind = {self.kind!r}, expected one of {KINDS}")
        if self.action.get("type") not in ("continuous", "discrete"):
            raise ValueError(f"PolicyConfig.action['type'] = {self.action.get('type')!r}, expected continuous/discrete")

    @property
    def layout(self) -> ObservationLayout:
        layout = ObservationLayout.from_dict(self.observation)
        return layout if self.use_prediction else layout.without_prediction()

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicyConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


def action_description(action_spec: Any) -> dict[str, Any]:
    """Plain description of a gymnasium Box/Discrete space or a TorchRL Bounded/Categorical/OneHot spec."""
    from gymnasium import spaces
    from torchrl.data import Categorical, OneHot

    if isinstance(action_spec, spaces.Box):
        return {"type": "continuous", "dim": int(action_spec.shape[-1]),
                "low": action_spec.low.reshape(-1).tolist(), "high": action_spec.high.reshape(-1).tolist()}
    if isinstance(action_spec, spaces.Discrete):
        return {"type": "discrete", "n": int(action_spec.n), "one_hot": False}
    if isinstance(action_spec, OneHot):
        return {"type": "discrete", "n": int(action_spec.space.n), "one_hot": True}
    if isinstance(action_spec, Categorical):
        return {"type": "discrete", "n": int(action_spec.space.n), "one_hot": False}
    if hasattr(action_spec, "space") and hasattr(action_spec.space, "low"):  # Bounded continuous
        dim = int(action_spec.shape[-1])
        low = action_spec.space.low.reshape(-1, dim)[0].tolist()
        high = action_spec.space.high.reshape(-1, dim)[0].tolist()
        return {"type": "continuous", "dim": dim, "low": low, "high": high}
    raise TypeError(f"unsupported action spec {action_spec!r}: use a Box/Bounded (continuous) or Discrete/Categorical")


def make_encoder(config: PolicyConfig) -> nn.Module:
    """A fresh observation encoder of the config's kind."""
    if config.kind == "mlp":
        return MLPEncoder(config.layout, tuple(config.hidden))
    return SetEncoder(
        ObservationLayout.from_dict(config.observation), config.width, config.num_blocks, config.use_prediction,
        config.mlp_layers, config.read_embedding,
    )


def actor_critic_from_config(config: PolicyConfig) -> tuple[ProbabilisticActor, ValueOperator]:
    """Actor and critic for `config` (each carries it as `.policy_config`)."""
    from policies.heads import categorical_actor, tanh_normal_actor, value_critic

    a = config.action
    if a["type"] == "continuous":
        import torch

        low, high = torch.tensor(a["low"], dtype=torch.float32), torch.tensor(a["high"], dtype=torch.float32)
        actor = tanh_normal_actor(make_encoder(config), int(a["dim"]), low, high)
    else:
        actor = categorical_actor(make_encoder(config), int(a["n"]), bool(a["one_hot"]))
    critic = value_critic(make_encoder(config))
    actor.policy_config = config
    critic.policy_config = config
    return actor, critic


def make_actor_critic(
    observation_spec_or_space: Any,
    action_spec: Any,
    kind: str = "set",
    use_prediction: bool = True,
    **sizes: Any,
) -> tuple[ProbabilisticActor, ValueOperator]:
    """(actor, critic) TensorDict modules reading the observation keys as TorchRL's GymWrapper exposes them.

    `observation_spec_or_space`: a gymnasium Dict space, a TorchRL Composite spec, or an ObservationLayout.
    `action_spec`: a gymnasium Box/Discrete space or a TorchRL spec.
    `sizes`: width, num_blocks, mlp_layers, read_embedding (set encoder), hidden (mlp encoder).
    """
    layout = ObservationLayout.from_any(observation_spec_or_space)
    config = PolicyConfig(
        observation=layout.to_dict(), action=action_description(action_spec), kind=kind,
        use_prediction=use_prediction, **sizes,
    )
    return actor_critic_from_config(config)
