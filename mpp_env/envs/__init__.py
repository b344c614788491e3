"""Environments: MPPReplay (Gymnasium), its batched vector env and the PettingZoo parallel env.

Submodules load lazily so that `import mpp_env.envs` stays cheap.
"""

from __future__ import annotations

from typing import Any

__all__ = ["MPPReplay", "MPPParallelEnv", "MPPVectorEnv", "make_vec", "parallel_env"]


def __getattr__(name: str) -> Any:
    if name == "MPPReplay":
        from mpp_env.envs.replay import MPPReplay

        return MPPReplay
    if name in ("MPPVectorEnv", "make_vec"):
        from mpp_env.envs import vector

        return getattr(vector, name)
    if name in ("MPPParallelEnv", "parallel_env"):
        from mpp_env.envs import multi_agent

        return getattr(multi_agent, name)
    raise AttributeError(f"module 'mpp_env.envs' has no attribute {name!r}")
