"""Closed-loop evaluation on named scenarios: each scenario driven once, from its current_index to the end of
its log, by a policy (deterministic) or by the constant-velocity controller, in the batched MPPReplay env.

Returns the episode metrics averaged over scenarios: collision rate, offroad rate, goal rate, progress
ratio, mean log divergence (m), return. `evaluation_episodes` + `evaluate_episodes` drive several controlled
vehicles per scenario (one episode each), for test sets of hundreds of episodes with standard errors.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from mpp_env.data.enums import ObjectType
from mpp_env.data.scenario import Scenario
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
    """`env.reset` onto the named scenarios (one per scene)."""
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
        rows += drive_until_done(env, controller, obs, info, len(chunk))
    keys = rows[0].keys() if rows else ()
    out = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    out["episodes"] = float(len(rows))
    return out


def drive_until_done(env: MPPVectorEnv, controller: Controller, obs: dict[str, Any], info: dict[str, Any],
                     live: int) -> list[dict[str, float]]:
    """Step every scene with `controller` until the first `live` scenes have ended once: their final metrics
    and return (scenes beyond `live` are padding, driven but not reported)."""
    n = env.num_envs
    ended = np.zeros(n, bool)
    returns = np.zeros(n)
    final: list[dict[str, float] | None] = [None] * n
    while not ended[:live].all():
        obs, reward, terminated, truncated, info = env.step(controller(obs, info))
        returns += np.where(ended, 0.0, reward)
        now = (terminated | truncated) & ~ended
        for b in np.nonzero(now)[0]:
            final[b] = {k: float(np.asarray(info[f"metric_{k}"])[b]) for k in SUMMARY if f"metric_{k}" in info}
            final[b]["return"] = float(returns[b])
        ended |= now
    return [r for r in final[:live] if r is not None]


Episode = tuple[str, int]  # (scenario id, index of the controlled track)


def evaluation_episodes(scenarios: Sequence[Scenario], per_scene: int, seed: int = 0) -> list[Episode]:
    """Up to `per_scene` episodes per scenario: the sdc first (or `choose_controlled`'s fallback), then other
    vehicles drawn with `seed` among the tracks_to_predict valid from current_index to the end of the log.

    The draw for a scenario depends only on `seed` and the scenario's position, so a list is reproducible.
    """
    from mpp_env.envs.batch import choose_controlled

    if per_scene < 1:
        raise ValueError(f"per_scene must be at least 1, got {per_scene}")
    episodes: list[Episode] = []
    for k, sc in enumerate(scenarios):
        rng = np.random.default_rng([seed, k])
        first = int(choose_controlled(sc, "sdc", rng)[0])
        t0 = sc.current_index
        whole = sc.valid[:, t0:].all(1) & (sc.object_type == int(ObjectType.VEHICLE))
        ttp = np.asarray(sc.tracks_to_predict, np.int64)
        pool = np.array([i for i in ttp[whole[ttp]] if i != first], np.int64) if ttp.size else ttp
        others = rng.permutation(pool)[: per_scene - 1] if pool.size else pool
        episodes += [(sc.scenario_id, first)] + [(sc.scenario_id, int(i)) for i in others]
    return episodes


def episode_rows(env: MPPVectorEnv, controller: Controller, episodes: Sequence[Episode]) -> list[dict[str, float]]:
    """Drive each (scenario id, track) episode once with `controller`: its final metrics and return, in order.

    `env`: from `evaluation_env` over data holding the scenarios (autoreset disabled).
    """
    from mpp_env.envs.observation import build_observation

    n = env.num_envs
    rows: list[dict[str, float]] = []
    for start in range(0, len(episodes), n):
        chunk = list(episodes[start : start + n])
        padded = chunk + [chunk[-1]] * (n - len(chunk))  # fill idle slots; their results are dropped
        scenarios = [env.source.get(sid) for sid, _ in padded]
        ctrl = [np.array([track], np.int64) for _, track in padded]
        env.engine.load(list(range(n)), scenarios, ctrl)
        obs = _first_agent(build_observation(env.engine, env.with_prediction))
        info: dict[str, Any] = {"expert_action": env.engine.expert_action()[:, 0]}
        rows += drive_until_done(env, controller, obs, info, len(chunk))
    return rows


def _first_agent(tree: Any) -> Any:
    """[B,A,...] observation arrays -> [B,...] (the single controlled slot), nested dicts kept."""
    return {k: _first_agent(v) for k, v in tree.items()} if isinstance(tree, dict) else tree[:, 0]


def summarize(rows: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Mean of every metric over episodes, its standard error as `<name>_se`, and `episodes`."""
    out: dict[str, float] = {}
    for k in rows[0].keys() if rows else ():
        values = np.array([r[k] for r in rows], np.float64)
        out[k] = float(values.mean())
        out[f"{k}_se"] = float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else 0.0
    out["episodes"] = float(len(rows))
    return out


def paired_difference(before: Sequence[Mapping[str, float]], after: Sequence[Mapping[str, float]]
                      ) -> dict[str, float]:
    """after - before per metric over the same episodes (mean and its paired standard error `<name>_se`)."""
    if len(before) != len(after):
        raise ValueError(f"paired_difference needs the same episodes: {len(before)} vs {len(after)} rows")
    return summarize([{k: a[k] - b[k] for k in b.keys() if k in a} for b, a in zip(before, after)])


def evaluate_episodes(env: MPPVectorEnv, controller: Controller, episodes: Sequence[Episode]) -> dict[str, float]:
    """`summarize(episode_rows(...))`: mean episode metrics with standard errors over `episodes`."""
    return summarize(episode_rows(env, controller, episodes))
