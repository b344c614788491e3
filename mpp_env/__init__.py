"""mpp-env: replay logged driving scenarios with MultiPath++ forecast observations."""

from __future__ import annotations

import os
from typing import Any

# Torch's OpenMP threads spin while idle by default; on a shared 2-core machine that made a
# 2-thread LSTM 200x slower (448 ms vs 2 ms). Must be set before torch loads to take effect.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from mpp_env.envs.registration import register_envs  # noqa: E402

__version__ = "0.1.0"

register_envs()


def __getattr__(name: str) -> Any:
    # The vector, PettingZoo and multi-agent vector envs load on first use, keeping `import mpp_env` cheap.
    if name in ("parallel_env", "make_vec", "make_multi_agent_vec"):
        import mpp_env.envs

        return getattr(mpp_env.envs, name)
    raise AttributeError(f"module 'mpp_env' has no attribute {name!r}")
