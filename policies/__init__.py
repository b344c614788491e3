"""Driving policies: TensorDict actor/critic modules that read the MPPReplay observation.

`make_actor_critic(space_or_spec, action_spec, kind="set"|"mlp", use_prediction=True)` builds them;
`save_policy`/`load_policy` store them with their config; `deterministic()` evaluates without sampling;
`load_inference_actor` runs a checkpoint's deterministic actor as plain PyTorch (no TorchRL import);
`serving_env_options(extra)` is how an env serving a checkpoint should refresh its forecasts.
Imports neither `mpp_env.envs` nor `train` (the layering rule).
"""

from __future__ import annotations

from mpp_env.lazy_exports import lazy_exports

# Public name -> the submodule that defines it, loaded on first use (PEP 562): importing TorchRL and TensorDict
# costs ~3 s (tensordict imports torch._dynamo), which `policies.inference` alone does not need.
_EXPORTS = {
    "InferenceActor": "inference",
    "ObservationLayout": "observation",
    "PolicyConfig": "factory",
    "QValue": "qvalue",
    "actor_critic_from_config": "factory",
    "copy_actor_encoder": "qvalue",
    "deterministic": "heads",
    "load_inference_actor": "inference",
    "load_policy": "checkpoint",
    "make_actor_critic": "factory",
    "qvalue_network": "qvalue",
    "save_policy": "checkpoint",
    "serving_env_options": "checkpoint",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
