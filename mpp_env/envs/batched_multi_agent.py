"""MPPMultiAgentVectorEnv: self-play at scale. `num_scenes` scenes x up to `max_controlled` vehicles each (every
eligible vehicle: valid at the start with a logged future, sdc first), all stepped in one SceneBatch call, with
observations, rewards and dones as `[B, A, ...]` arrays and an agent mask.

It is the trainers' face of the multi-agent env; `mpp_env.parallel_env` stays the per-agent (PettingZoo) face of
one scene. Semantics per vehicle are the parallel env's: a vehicle that collides (or leaves the road, with
`terminate_on`) or reaches the end of its own log (its last logged step) is done and removed from its scene; a
scene is done when every one of its vehicles is, and then (autoreset) draws its next scenario within the same step.
Forecasts come from the engine's Forecaster: one predictor call per step for every agent any controlled vehicle
observes, each vehicle reading them in its own frame (`forecast_every`, `observation={"prediction": False}` as in
MPPReplay).
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector.utils import batch_space

from mpp_env.envs.batch import SceneBatch, choose_controlled
from mpp_env.envs.config import EnvConfig, ScenarioSource, check_int_option
from mpp_env.envs.observation import build_observation, observation_space
from mpp_env.envs.prediction import make_forecaster
from mpp_env.envs.rendering import render_scene
from mpp_env.envs.reward import REWARD_TERMS

# First observations kept (per scenario: its vehicles x ~9 KB without prediction, ~40 KB with): the default data's
# 240 scenes fit.
RESET_OBS_CACHE_BYTES = 128 * 2**20
AUTORESET_MODES = ("same_step", "disabled")


def tree_map(fn: Any, *trees: Any) -> Any:
    """fn applied leafwise to nested dicts of arrays with the same keys."""
    if isinstance(trees[0], dict):
        return {k: tree_map(fn, *(t[k] for t in trees)) for k in trees[0]}
    return fn(*trees)


def put_rows(tree: Any, rows: Any, values: Any) -> None:
    """tree[...][rows] = values[...] for every leaf (in place; a scalar `values` goes to every leaf)."""
    if isinstance(tree, dict):
        for k in tree:
            put_rows(tree[k], rows, values[k] if isinstance(values, dict) else values)
    else:
        tree[rows] = values


def _leaves(tree: Any) -> list[np.ndarray]:
    return [x for v in tree.values() for x in _leaves(v)] if isinstance(tree, dict) else [tree]


class MPPMultiAgentVectorEnv:
    """B scenes x A vehicle slots, every vehicle driven by the policy (options as for MPPReplay, plus
    `max_controlled` = A, 32 by default).

    `reset(seed=, options={"scenarios": [id, ...]})` -> (obs, info); `reset(options={"reset_mask": [B]})` reloads
    only those scenes. `step(actions [B, A, action_dim])` -> (obs, reward [B, A], terminated [B, A],
    truncated [B, A], info). Observations are a dict of `[B, A, ...]` float32/int8 arrays (one vehicle's
    layout: `single_observation_space`); `info["mask"] [B, A]` says which slots hold a live vehicle that acts next
    (actions of the other slots are ignored). A slot's terminated/truncated is True only on the step its
    vehicle finishes. Per step `info` also holds `scene_done [B]`, `scenario_index [B]`, `step [B]`,
    `agent_index [B, A]` (track index, -1 for empty slots), `metric_<name> [B, A]` (its episode so far),
    `term_<name> [B, A]` (this step's reward terms) and, with `expert_actions=True`, `expert_action [B, A, 2]`
    (`expert_actions="track"`: the smooth tracker's instead, SceneBatch.expert_action).
    `autoreset_mode`: `same_step` (default: a finished scene draws its next scenario inside the step; its last
    observation and info are in `info["final_obs"]` / `info["final_info"]`, the scenes in `info["_final"]`) or
    `disabled` (finished scenes stay done until `reset(options={"reset_mask": ...})`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, num_scenes: int = 16, max_controlled: int = 32, data: Any = "default",
                 predictor: Any = "default", render_mode: str | None = None, autoreset_mode: str = "same_step",
                 expert_actions: bool = False, **options: Any):
        check_int_option("num_scenes", num_scenes, 1)
        if autoreset_mode not in AUTORESET_MODES:
            raise ValueError(f"autoreset_mode must be one of {', '.join(AUTORESET_MODES)}, got {autoreset_mode!r}")
        if options.get("agent", "all") != "all":
            raise ValueError(f"the multi-agent env controls every eligible vehicle: agent must be 'all', "
                             f"got {options['agent']!r}")
        options.pop("agent", None)
        observation = options.pop("observation", None)
        reward = options.pop("reward", None)
        self.cfg = EnvConfig(data=data, predictor=predictor, agent="all", observation=observation or {},
                             reward=reward or {}, max_controlled=max_controlled, render_mode=render_mode, **options)
        self.num_scenes, self.max_controlled = num_scenes, max_controlled
        self.render_mode = render_mode
        self.autoreset_mode = autoreset_mode
        if expert_actions not in (False, True, "time", "track"):
            raise ValueError(f"expert_actions must be False, True (= 'time') or 'track', got {expert_actions!r}")
        self.expert_actions = bool(expert_actions)
        self.expert_target = "track" if expert_actions == "track" else "time"
        self.source = ScenarioSource(data)
        self.forecaster = make_forecaster(self.cfg, predictor)
        self.engine = SceneBatch(self.cfg, num_scenes, max_controlled, self.forecaster)
        self.with_prediction = self.forecaster is not None and self.cfg.part("prediction")
        self.single_observation_space = observation_space(self.cfg, self.forecaster.dims if self.with_prediction
                                                          else None)
        self.observation_space = batch_space(batch_space(self.single_observation_space, max_controlled), num_scenes)
        self.single_action_space = spaces.Box(-1.0, 1.0, (self.engine.action_dim,), np.float32)
        self.action_space = batch_space(batch_space(self.single_action_space, max_controlled), num_scenes)
        self._rng = np.random.default_rng()
        self.mask = np.zeros((num_scenes, max_controlled), bool)  # live vehicles (act next)
        self.scene_done = np.zeros(num_scenes, bool)
        self.scenario_index = np.zeros(num_scenes, np.int64)
        self._obs: dict[str, Any] | None = None
        # A scene's first observation depends only on its scenario, its vehicles, the options and the predictor's
        # weights: autoresets splice it in from here instead of building every scene's observation again.
        self._reset_obs: OrderedDict[tuple, tuple[int, Any, int]] = OrderedDict()  # key -> (vehicles, rows, bytes)
        self.reset_obs_bytes = RESET_OBS_CACHE_BYTES
        self._cached_bytes = 0
        self.reset_obs_hits = 0

    @property
    def num_agents(self) -> np.ndarray:
        """Live vehicles per scene [B]."""
        return self.mask.sum(1)

    # ---- loading -----------------------------------------------------------------------------------
    def _load(self, slots: np.ndarray, scenarios: list | None = None) -> None:
        slots = [int(b) for b in slots]
        if scenarios is None:
            scenarios = [self.source[int(i)] for i in self._rng.integers(len(self.source), size=len(slots))]
        ctrl = [choose_controlled(sc, "all", self._rng, self.max_controlled) for sc in scenarios]
        self.engine.load(slots, scenarios, ctrl)
        self.scenario_index[slots] = [self.source.index_of(sc.scenario_id) for sc in scenarios]
        self.mask[slots] = self.engine.active[slots]
        self.scene_done[slots] = False

    def _reset_key(self, b: int) -> tuple:
        e = self.engine
        sc = e.scenarios[b]
        version = self.forecaster._model_version(e) if self.with_prediction else None
        return (sc.scenario_id, sc.num_tracks, sc.num_steps, tuple(e.ctrl[b].tolist()), version)

    def _observe_reloaded(self, obs: dict[str, Any] | None, slots: np.ndarray) -> dict[str, Any]:
        """The observation once `slots` were reloaded: a copy of `obs` with the slots' first observations spliced in,
        from the cache when all are cached (and their first forecasts too), else built."""
        keys = [self._reset_key(int(b)) for b in slots]
        hits = [self._reset_obs.get(k) for k in keys]
        if obs is not None and all(h is not None for h in hits) and (
                not self.with_prediction or self.forecaster.serve_reset(self.engine, slots)):
            out = tree_map(np.copy, obs)
            put_rows(out, slots, 0)  # slots past a scene's vehicles are zero
            for b, k, (n, rows, _) in zip(slots, keys, hits):
                self._reset_obs.move_to_end(k)
                put_rows(out, (b, slice(0, n)), rows)
            self.reset_obs_hits += len(slots)
            return out
        built = build_observation(self.engine, self.with_prediction)
        for b, k in zip(slots, keys):
            n = int(self.engine.ctrl_mask[b].sum())
            rows = tree_map(lambda x, b=b, n=n: x[b, :n].copy(), built)
            size = sum(x.nbytes for x in _leaves(rows))
            old = self._reset_obs.pop(k, None)
            self._cached_bytes -= old[2] if old else 0
            while self._reset_obs and self._cached_bytes + size > self.reset_obs_bytes:
                self._cached_bytes -= self._reset_obs.popitem(last=False)[1][2]
            if size <= self.reset_obs_bytes:
                self._reset_obs[k] = (n, rows, size)
                self._cached_bytes += size
        if obs is None:
            return built
        # The other scenes keep `obs`: their vehicles that finished in this step show their last observation.
        out = tree_map(np.copy, obs)
        put_rows(out, slots, tree_map(lambda x: x[slots], built))
        return out

    # ---- info --------------------------------------------------------------------------------------
    def _info(self, out: dict[str, Any] | None) -> dict[str, Any]:
        e = self.engine
        info: dict[str, Any] = {"mask": self.mask.copy(), "scene_done": self.scene_done.copy(),
                                "scenario_index": self.scenario_index.copy(), "step": e.state.step.copy(),
                                "agent_index": e.ctrl.copy()}
        if self.expert_actions:
            info["expert_action"] = e.expert_action(self.expert_target)
        info.update({f"metric_{k}": v for k, v in e.metrics.result().items()})
        if out is None:
            info.update({f"term_{k}": np.zeros(self.mask.shape) for k in REWARD_TERMS})
        else:
            info.update({f"term_{k}": v for k, v in out["terms"].items()})
        return info

    # ---- API ---------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, Any], dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = options or {}
        mask = options.get("reset_mask")
        if mask is not None and self._obs is not None:
            slots = np.nonzero(np.asarray(mask, bool).reshape(self.num_scenes))[0]
            if slots.size:
                self._load(slots)
                self._obs = self._observe_reloaded(self._obs, slots)
            return self._obs, self._info(None)
        ids = options.get("scenarios")
        scenarios = [self.source.get(i) for i in ids] if ids is not None else None
        if scenarios is not None and len(scenarios) != self.num_scenes:
            raise ValueError(f"options['scenarios'] names {len(scenarios)} scenarios for {self.num_scenes} scenes")
        slots = np.arange(self.num_scenes)
        self._load(slots, scenarios)
        self._obs = self._observe_reloaded(None, slots)
        return self._obs, self._info(None)

    def step(self, actions: np.ndarray) -> tuple[dict[str, Any], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        e = self.engine
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        b, a = self.num_scenes, self.max_controlled
        actions = np.asarray(actions, np.float64)
        if actions.size != b * a * e.action_dim:
            raise ValueError(f"actions must have shape {(b, a, e.action_dim)}, got {actions.shape}")
        stepped = ~self.scene_done
        out = e.step(actions.reshape(b, a, e.action_dim), stepped)
        live = self.mask & stepped[:, None]
        terminated = out["terminated"] & live
        truncated = out["truncated"] & live
        reward = np.where(live, out["reward"], 0.0).astype(np.float32)
        finished = terminated | truncated
        obs = build_observation(e, self.with_prediction)
        e.deactivate(finished)
        self.mask &= ~finished
        self.scene_done |= stepped & ~self.mask.any(1)
        info = self._info(out)
        ended = np.nonzero(self.scene_done & stepped)[0]
        if self.autoreset_mode == "same_step" and ended.size:
            info["final_obs"], info["final_info"] = obs, info
            info = dict(info)
            info["_final"] = np.zeros(b, bool)
            info["_final"][ended] = True
            self._load(ended)
            obs = self._observe_reloaded(obs, ended)
            fresh = self._info(None)
            info.update({k: v for k, v in fresh.items() if not k.startswith("term_")})
        self._obs = obs
        return obs, reward, terminated, truncated, info

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode != "rgb_array":
            return None
        return tuple(render_scene(self.engine, b) for b in range(self.num_scenes))

    def close(self) -> None:
        pass


def make_multi_agent_vec(num_scenes: int = 16, max_controlled: int = 32, **kwargs: Any) -> MPPMultiAgentVectorEnv:
    """B scenes x every eligible vehicle (up to `max_controlled`) under one policy, batched (kwargs as MPPReplay)."""
    return MPPMultiAgentVectorEnv(num_scenes, max_controlled, **kwargs)
