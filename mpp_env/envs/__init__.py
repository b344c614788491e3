"""Environments: MPPReplay (Gymnasium), its batched vector env, the PettingZoo parallel env and the batched
multi-agent (self-play) vector env.

Submodules load lazily so that `import mpp_env.envs` stays cheap.
"""

from __future__ import annotations

from typing import Any

__all__ = ["MPPReplay", "MPPParallelEnv", "MPPVectorEnv", "MPPMultiAgentVectorEnv", "make_vec", "parallel_env",
           "make_multi_agent_vec"]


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
    if name in ("MPPMultiAgentVectorEnv", "make_multi_agent_vec"):
        from mpp_env.envs import batched_multi_agent

        return getattr(batched_multi_agent, name)
    raise AttributeError(f"module 'mpp_env.envs' has no attribute {name!r}")
