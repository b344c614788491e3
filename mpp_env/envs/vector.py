"""MPPVectorEnv: `num_envs` MPPReplay scenes stepped together in array operations (one SceneBatch),
one predictor call per step for every agent of every scene that needs a forecast, and gymnasium's
next-step autoreset (the step after an episode ends resets that scene to the next scenario)."""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from mpp_env.envs.batch import SceneBatch, choose_controlled
from mpp_env.envs.config import EnvConfig, ScenarioSource, check_int_option
from mpp_env.envs.observation import OBSERVATION_VERSION, build_observation, observation_space
from mpp_env.envs.prediction import make_forecaster
from mpp_env.envs.rendering import render_scene
from mpp_env.envs.reward import REWARD_TERMS
from mpp_env.metrics.closed_loop import EPISODE_METRICS

RESET_OBS_CACHE_SIZE = 512  # first observations kept (about 50 KB each with prediction)
# Scenarios read from a store, kept (least recently used dropped past this many bytes of arrays): a store read
# decompresses every array (~1 ms a scene here, about a third of a no-prediction step at 16 scenes); the default
# store's 240 scenes are ~30 MB.
SCENARIO_CACHE_BYTES = 256 * 2**20
CONTROLLED_CACHE_SIZE = 4096  # scenarios whose controlled agent is kept (a few hundred bytes each)
_METRIC_KEYS = tuple(f"metric_{k}" for k in EPISODE_METRICS)  # info's names, in EpisodeMetrics.result's order
_TERM_KEYS = tuple(f"term_{k}" for k in REWARD_TERMS)


def _rows(tree: Any, b: int) -> Any:
    """Row b of a nested dict of arrays (copied)."""
    return {k: _rows(v, b) if isinstance(v, dict) else v[b].copy() for k, v in tree.items()}


def _put_rows(tree: Any, b: int, row: Any) -> None:
    for k, v in tree.items():
        if isinstance(v, dict):
            _put_rows(v, b, row[k])
        else:
            v[b] = row[k]


def _first_agent(tree: Any) -> Any:
    """[B,A,...] -> [B,...] (the single controlled slot)."""
    if isinstance(tree, dict):
        return {k: _first_agent(v) for k, v in tree.items()}
    return tree[:, 0]


class MPPVectorEnv(VectorEnv):
    """A batched MPPReplay: the same options (see MPPReplay), `num_envs` scenes, arrays [num_envs, ...].

    `reset(options={"scenarios": [id, ...]})` names one scenario per scene. `info` holds flat arrays per scene:
    `scenario_index` (into the data source's `ids`), `step`, `expert_action [num_envs, A]`, `term_<name>`
    (reward terms) and `metric_<name>` (the episode metrics so far).
    `autoreset_mode`: SAME_STEP (default; what TorchRL's GymWrapper needs: a finished scene is reset
    within the step, its last observation and info in `info["final_obs"]` / `info["final_info"]`),
    NEXT_STEP (gymnasium's default) or DISABLED (reset finished scenes with
    `reset(options={"reset_mask": mask})`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10, "autoreset_mode": AutoresetMode.SAME_STEP,
                "observation_version": OBSERVATION_VERSION}

    def __init__(self, num_envs: int, data: Any = "default", predictor: Any = "default", render_mode: str | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP, **options: Any):
        check_int_option("num_envs", num_envs, 1)
        observation = options.pop("observation", None)
        reward = options.pop("reward", None)
        self.cfg = EnvConfig(data=data, predictor=predictor, observation=observation or {},
                             reward=reward or {}, render_mode=render_mode, **options)
        self.num_envs = num_envs
        self.render_mode = render_mode
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        self.source = ScenarioSource(data)
        self.forecaster = make_forecaster(self.cfg, predictor)
        self.engine = SceneBatch(self.cfg, num_envs, 1, self.forecaster)
        self.with_prediction = self.forecaster is not None and self.cfg.part("prediction")
        self.single_observation_space = observation_space(self.cfg, self.forecaster.dims if self.with_prediction
                                                          else None)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.single_action_space = spaces.Box(-1.0, 1.0, (self.engine.action_dim,), np.float32)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._rng = np.random.default_rng()
        self._needs_reset = np.zeros(num_envs, bool)
        self._scenario_index = np.zeros(num_envs, np.int64)  # each scene's scenario, as its index in the source
        # An episode's first observation depends only on the scenario, the controlled agent, the options
        # and the predictor's weights: autoresets splice it in from here instead of building it again.
        self._reset_obs: OrderedDict[tuple, tuple[Any, np.ndarray]] = OrderedDict()
        self.reset_obs_size = RESET_OBS_CACHE_SIZE
        self.reset_obs_hits = 0
        self._scenes: OrderedDict[int, tuple[Any, int]] = OrderedDict()  # source index -> (scenario, bytes)
        self._ctrl_cache: dict[tuple, np.ndarray] = {}  # scenario key -> its controlled track (see _controlled)
        self._scene_bytes = 0
        self.scenario_cache_bytes = SCENARIO_CACHE_BYTES

    def _draw(self, count: int) -> list:
        """`count` scenarios drawn uniformly. One (the usual autoreset) is a scalar draw: the generator's stream is
        the same as integers(n, size=1)'s, at a third of the cost (3 against 11 us)."""
        n = len(self.source)
        if count == 1:
            return [self._scenario(int(self._rng.integers(n)))]
        return [self._scenario(int(i)) for i in self._rng.integers(n, size=count)]

    def _scenario(self, i: int) -> Any:
        """Scenario i of the data source, kept once read (SCENARIO_CACHE_BYTES; a list source's are references)."""
        hit = self._scenes.get(i)
        if hit is not None:
            self._scenes.move_to_end(i)
            return hit[0]
        sc = self.source[i]
        size = sum(v.nbytes for v in vars(sc).values() if isinstance(v, np.ndarray))
        self._scenes[i] = (sc, size)
        self._scene_bytes += size
        while self._scene_bytes > self.scenario_cache_bytes and len(self._scenes) > 1:
            _, (_, dropped) = self._scenes.popitem(last=False)
            self._scene_bytes -= dropped
        return sc

    def _controlled(self, sc: Any) -> np.ndarray:
        """choose_controlled of `sc`: kept per scenario where it does not draw from the generator (agent `sdc` or
        a track index: the choice depends only on the scenario)."""
        agent = self.cfg.agent
        if agent == "random":
            return choose_controlled(sc, agent, self._rng)
        key = (sc.scenario_id, sc.num_tracks, sc.num_steps)
        hit = self._ctrl_cache.get(key)
        if hit is None:
            if len(self._ctrl_cache) >= CONTROLLED_CACHE_SIZE:
                self._ctrl_cache.pop(next(iter(self._ctrl_cache)))
            hit = self._ctrl_cache[key] = choose_controlled(sc, agent, self._rng)
        return hit.copy()

    def _load(self, slots: list[int], scenarios: list) -> None:
        ctrl = [self._controlled(sc) for sc in scenarios]
        self.engine.load(slots, scenarios, ctrl)
        self._scenario_index[slots] = [self.source.index_of(sc.scenario_id) for sc in scenarios]

    def _observation(self) -> dict[str, Any]:
        return _first_agent(build_observation(self.engine, self.with_prediction))

    def _reset_key(self, b: int) -> tuple:
        e = self.engine
        sc = e.scenarios[b]
        version = self.forecaster._model_version(e) if self.with_prediction else None
        return (sc.scenario_id, sc.num_tracks, sc.num_steps, int(e.ctrl[b, 0]), version)

    def _remember_first(self, obs: dict[str, Any], info: dict[str, Any], slots: np.ndarray) -> None:
        """Keep the first observation (and expert action) of just-loaded slots."""
        if self.reset_obs_size <= 0:
            return
        for b in slots:
            self._reset_obs[self._reset_key(int(b))] = (_rows(obs, int(b)), info["expert_action"][b].copy())
            if len(self._reset_obs) > self.reset_obs_size:
                self._reset_obs.popitem(last=False)

    def _after_autoreset(self, obs: dict[str, Any], info: dict[str, Any], slots: np.ndarray
                         ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Observation and info once `slots` were reloaded: cached first observations spliced into `obs` (in
        place: the caller kept copies of the finished rows) when every slot (and its first forecast) is cached,
        else built again."""
        hits = [self._reset_obs.get(self._reset_key(int(b))) for b in slots]
        if all(h is not None for h in hits) and (not self.with_prediction or self.forecaster.serve_reset(self.engine,
                                                                                                          slots)):
            e = self.engine
            # The finished rows' info stays in `info` (final_info): the arrays written here are copies.
            new_info = {"scenario_index": self._scenario_index.copy(), "step": e.state.step.copy(),
                        "expert_action": info["expert_action"].copy()}
            for b, (row, expert) in zip(slots, hits):
                _put_rows(obs, int(b), row)
                new_info["expert_action"][b] = expert
            new_info.update(zip(_METRIC_KEYS, (v[:, 0] for v in e.metrics.result().values())))
            self.reset_obs_hits += len(slots)
            return obs, new_info
        obs, new_info = self._observation(), self._info(None)
        self._remember_first(obs, new_info, slots)
        return obs, new_info

    def _info(self, out: dict[str, Any] | None) -> dict[str, Any]:
        """Flat per-scene info arrays (flat so that TorchRL can read them): metric_<name>, term_<name>, ..."""
        e = self.engine
        info: dict[str, Any] = {
            # Scenario ids as their index in the data source: numeric, so TorchRL can stack infos.
            "scenario_index": self._scenario_index.copy(),
            "step": e.state.step.copy(),
            "expert_action": e.expert_action()[:, 0],
        }
        info.update(zip(_METRIC_KEYS, (v[:, 0] for v in e.metrics.result().values())))
        if out is None:
            info.update((k, np.zeros(self.num_envs)) for k in _TERM_KEYS)
        else:
            info.update(zip(_TERM_KEYS, (v[:, 0] for v in out["terms"].values())))
        return info

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        if isinstance(seed, list | tuple):
            seed = seed[0] if seed else None
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = options or {}
        mask = options.get("reset_mask")
        if mask is not None and self.engine.state is not None:
            slots = [int(i) for i in np.nonzero(np.asarray(mask, bool))[0]]
            if slots:
                self._load(slots, self._draw(len(slots)))
                self._needs_reset[slots] = False
            return self._observation(), self._info(None)
        ids = options.get("scenarios")
        scenarios = ([self._scenario(self.source.index_of(i)) for i in ids] if ids is not None
                     else self._draw(self.num_envs))
        if len(scenarios) != self.num_envs:
            raise ValueError(f"options['scenarios'] names {len(scenarios)} scenarios for {self.num_envs} envs")
        self._load(list(range(self.num_envs)), scenarios)
        self._needs_reset[:] = False
        obs, info = self._observation(), self._info(None)
        self._remember_first(obs, info, np.arange(self.num_envs))
        return obs, info

    def step(self, actions: np.ndarray):
        if self.engine.state is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, np.float64).reshape(self.num_envs, 1, -1)
        next_step = self.autoreset_mode == AutoresetMode.NEXT_STEP
        stepped = ~self._needs_reset if next_step else ~self.engine.state.done
        out = self.engine.step(actions, stepped)
        if next_step:
            resets = np.nonzero(self._needs_reset)[0]
            if resets.size:
                self._load(list(resets), self._draw(resets.size))
        reward = np.where(stepped, out["reward"][:, 0], 0.0)
        terminated = out["terminated"][:, 0] & stepped
        truncated = out["truncated"][:, 0] & stepped
        done = terminated | truncated
        self._needs_reset = done.copy()
        obs = self._observation()
        info = self._info(out)
        if self.autoreset_mode == AutoresetMode.SAME_STEP and done.any():
            # gymnasium's layout: per-scene final observations (None where not done), final infos.
            final_obs = np.empty(self.num_envs, dtype=object)
            for b in np.nonzero(done)[0]:
                final_obs[b] = _rows(obs, int(b))
            final_info = dict(info)
            slots = list(np.nonzero(done)[0])
            self._load(slots, self._draw(len(slots)))
            self._needs_reset[:] = False
            obs, new_info = self._after_autoreset(obs, info, np.asarray(slots))
            info = {**new_info, **{k: info[k] for k in _TERM_KEYS}}
            info.update(final_obs=final_obs, _final_obs=done.copy(), final_info=final_info,
                        _final_info=done.copy())
        return obs, reward, terminated, truncated, info

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode != "rgb_array":
            return None
        return tuple(render_scene(self.engine, b) for b in range(self.num_envs))


def make_vec(num_envs: int = 16, **kwargs: Any) -> MPPVectorEnv:
    """A batched MPPReplay with `num_envs` scenes (keyword arguments as for MPPReplay)."""
    return MPPVectorEnv(num_envs, **kwargs)
