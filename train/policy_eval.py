"""Closed-loop evaluation on named scenarios: each scenario driven once, from its current_index to the end of
its log, by a policy (deterministic) or by the constant-velocity controller, in the batched MPPReplay env.

Returns the episode metrics averaged over scenarios: collision rate, offroad rate, goal rate, progress
ratio, mean log divergence (m), return.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from mpp_env.envs.vector import MPPVectorEnv
from policies.heads import deterministic
from train.common import observation_to_td

Controller = Callable[[dict[str, Any], dict[str, Any]], np.ndarray]  # (observation, info) -> actions
SUMMARY = ("collision", "offroad", "goal_reached", "progress", "progress_ratio", "log_divergence",
           "max_log_divergence")


def policy_controller(actor: Any, device: str = "cpu") -> Controller:
    """Observation dict [B, ...] -> actions [B, A]: the actor's deterministic action (tanh of the mean)."""

    def act(obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        td = observation_to_td(obs, batch_size=[len(obs["ego"])]).to(device)
        with deterministic():
            return actor(td)["action"].cpu().numpy()

    return act


def constant_velocity_controller(dynamics: str = "bicycle") -> Controller:
    """Keep speed and heading: zero acceleration and zero curvature in the bicycle model."""
    if dynamics != "bicycle":
        raise ValueError(f"the constant-velocity controller is defined for the bicycle model, not {dynamics!r}")

    def act(obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        return np.zeros((len(obs["ego"]), 2), np.float32)

    return act


def expert_controller() -> Controller:
    """The inverse-dynamics expert (`info["expert_action"]`): the reference BC imitates."""

    def act(obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        return np.asarray(info["expert_action"], np.float32)

    return act


def evaluation_env(num_envs: int, **env_kwargs: Any) -> MPPVectorEnv:
    """The batched env `evaluate` expects: no autoreset, so a finished scene keeps its final metrics."""
    from gymnasium.vector import AutoresetMode

    from mpp_env.envs.vector import make_vec

    return make_vec(num_envs, autoreset_mode=AutoresetMode.DISABLED, **env_kwargs)


def reset_to(env: MPPVectorEnv, scenario_ids: Sequence[str]) -> tuple[dict[str, Any], dict[str, Any]]:
    """`env.reset` onto the named scenarios (one per scene).

    Reset twice: SceneBatch.load caches the controlled agents' poses while it fills the slots one by one,
    so a slot whose controlled track index changed starts from a stale pose; the second load of the same
    scenarios finds the right indices already in place. Harmless once that cache is fixed.
    """
    env.reset(options={"scenarios": list(scenario_ids)})
    return env.reset(options={"scenarios": list(scenario_ids)})


def evaluate(env: MPPVectorEnv, controller: Controller, scenario_ids: Sequence[str]) -> dict[str, float]:
    """Drive every scenario in `scenario_ids` once with `controller`; mean episode metrics and return.

    `env`: from `evaluation_env` (autoreset disabled; scenes that ended are ignored until all have).
    """
    n = env.num_envs
    rows: list[dict[str, float]] = []
    ids = list(scenario_ids)
    for start in range(0, len(ids), n):
        chunk = ids[start : start + n]
        padded = chunk + [chunk[-1]] * (n - len(chunk))  # fill idle slots; their results are dropped
        obs, info = reset_to(env, padded)
        ended = np.zeros(n, bool)
        returns = np.zeros(n)
        final: list[dict[str, float] | None] = [None] * n
        while not ended[: len(chunk)].all():
            obs, reward, terminated, truncated, info = env.step(controller(obs, info))
            returns += np.where(ended, 0.0, reward)
            now = (terminated | truncated) & ~ended
            for b in np.nonzero(now)[0]:
                final[b] = {k: float(np.asarray(info[f"metric_{k}"])[b]) for k in SUMMARY if f"metric_{k}" in info}
                final[b]["return"] = float(returns[b])
            ended |= now
        rows += [r for r in final[: len(chunk)] if r is not None]
    keys = rows[0].keys() if rows else ()
    out = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    out["episodes"] = float(len(rows))
    return out
