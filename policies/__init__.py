"""Driving policies: TensorDict actor/critic modules that read the MPPReplay observation.

`make_actor_critic(space_or_spec, action_spec, kind="set"|"mlp", use_prediction=True)` builds them;
`save_policy`/`load_policy` store them with their config; `deterministic()` evaluates without sampling.
Imports neither `mpp_env.envs` nor `train` (the layering rule).
"""

from policies.checkpoint import load_policy, save_policy
from policies.factory import PolicyConfig, actor_critic_from_config, make_actor_critic
from policies.heads import deterministic
from policies.observation import ObservationLayout
from policies.qvalue import QValue, copy_actor_encoder, qvalue_network

__all__ = [
    "ObservationLayout",
    "PolicyConfig",
    "QValue",
    "actor_critic_from_config",
    "copy_actor_encoder",
    "deterministic",
    "load_policy",
    "make_actor_critic",
    "qvalue_network",
    "save_policy",
]
