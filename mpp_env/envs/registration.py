"""Gymnasium registration of the MPP environments (run on `import mpp_env` and by gymnasium's entry point)."""

from __future__ import annotations


def register_envs() -> None:
    """Register MPPReplay-v0 (idempotent; imports nothing heavy)."""
    from gymnasium.envs.registration import register, registry

    if "MPPReplay-v0" not in registry:
        register(id="MPPReplay-v0", entry_point="mpp_env.envs.replay:MPPReplay", disable_env_checker=False)
