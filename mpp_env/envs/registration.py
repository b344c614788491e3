"""Gymnasium registration of the MPP environments (run on `import mpp_env` and by gymnasium's entry point)."""

from __future__ import annotations


def register_envs() -> None:
    """Register MPPReplay-v0 and MPPHighway-v0 (idempotent; imports nothing heavy: highway-env and torch load
    when an env is made)."""
    from gymnasium.envs.registration import register, registry

    if "MPPReplay-v0" not in registry:
        register(id="MPPReplay-v0", entry_point="mpp_env.envs.replay:MPPReplay", disable_env_checker=False)
    if "MPPHighway-v0" not in registry:
        # Live highway-env traffic with MPPReplay's observation; kwargs: env_id (highway-fast-v0, merge-v0,
        # roundabout-v0, intersection-v0, ...), config, predictor, observation, max_agents, ...
        register(id="MPPHighway-v0", entry_point="mpp_env.envs.live_highway:make_highway", disable_env_checker=False)
