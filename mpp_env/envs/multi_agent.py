"""MPPParallelEnv: a PettingZoo ParallelEnv in which a policy drives every eligible vehicle of a scene
(valid at the start with a logged future, sdc first, up to `max_controlled`), each observing in its
own frame. Agents are named `vehicle_0` ... in that order; an agent that collides, leaves the road
(with terminate_on) or reaches the end of its own log (its last logged step) is done and removed from the scene."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from mpp_env.envs.batch import SceneBatch, choose_controlled
from mpp_env.envs.config import EnvConfig, ScenarioSource
from mpp_env.envs.observation import build_observation, observation_space
from mpp_env.envs.prediction import make_forecaster
from mpp_env.envs.rendering import render_scene
from mpp_env.envs.replay import unbatch
from mpp_env.envs.reward import REWARD_TERMS


class MPPParallelEnv(ParallelEnv):
    """Multi-agent MPPReplay; options as for MPPReplay plus `max_controlled` (the number of agent slots)."""

    metadata = {"name": "mpp_parallel_v0", "render_modes": ["rgb_array"], "render_fps": 10, "is_parallelizable": True}

    def __init__(self, data: Any = "default", predictor: Any = "default", max_controlled: int = 8,
                 render_mode: str | None = None, **options: Any):
        observation = options.pop("observation", None)
        reward = options.pop("reward", None)
        options.pop("agent", None)
        self.cfg = EnvConfig(data=data, predictor=predictor, agent="all", observation=observation or {},
                             reward=reward or {}, max_controlled=max_controlled, render_mode=render_mode,
                             **options)
        self.render_mode = render_mode
        self.source = ScenarioSource(data)
        self.forecaster = make_forecaster(self.cfg, predictor)
        self.engine = SceneBatch(self.cfg, 1, max_controlled, self.forecaster)
        self.with_prediction = self.forecaster is not None and self.cfg.part("prediction")
        self._obs_space = observation_space(self.cfg, self.forecaster.dims if self.with_prediction else None)
        self._act_space = spaces.Box(-1.0, 1.0, (self.engine.action_dim,), np.float32)
        self.possible_agents = [f"vehicle_{i}" for i in range(max_controlled)]
        self.agents: list[str] = []
        self._rng = np.random.default_rng()

    def observation_space(self, agent: str) -> spaces.Dict:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_space

    def _slot(self, agent: str) -> int:
        return self.possible_agents.index(agent)

    def _observations(self) -> dict[str, Any]:
        obs = build_observation(self.engine, self.with_prediction)
        return {a: unbatch(obs, 0, self._slot(a)) for a in self.agents}

    def _infos(self, out: dict[str, Any] | None) -> dict[str, dict[str, Any]]:
        """Per agent, flat numeric entries (TorchRL's wrapper reads them as specs): scenario_index, step,
        agent_index, expert_action, metric_<name> (episode so far) and term_<name> (this step's reward terms)."""
        e = self.engine
        expert = e.expert_action()
        metrics = e.metrics.result()
        terms = out["terms"] if out is not None else {k: np.zeros((1, e.A)) for k in REWARD_TERMS}
        scenario_index = self.source.index_of(e.scenarios[0].scenario_id)
        infos = {}
        for a in self.agents:
            i = self._slot(a)
            info = {"scenario_index": scenario_index, "step": int(e.state.step[0]), "agent_index": int(e.ctrl[0, i]),
                    "expert_action": expert[0, i]}
            info.update({f"metric_{k}": v[0, i].item() for k, v in metrics.items()})
            info.update({f"term_{k}": float(v[0, i]) for k, v in terms.items()})
            infos[a] = info
        return infos

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = options or {}
        if "scenario" in options:
            sc = self.source.get(options["scenario"])
        else:
            sc = self.source[int(self._rng.integers(len(self.source)))]
        ctrl = choose_controlled(sc, "all", self._rng, self.cfg.max_controlled)
        self.engine.load([0], [sc], [ctrl])
        self.agents = [self.possible_agents[i] for i in range(len(ctrl))]
        return self._observations(), self._infos(None)

    def step(self, actions: dict[str, np.ndarray]):
        e = self.engine
        if not self.agents:
            raise RuntimeError("step() with no live agents (the episode ended, or reset() was never called): "
                               "call reset() first")
        unknown = sorted(set(actions) - set(self.possible_agents))
        if unknown:
            raise ValueError(f"actions for unknown agents {unknown}; possible: {self.possible_agents}")
        batch = np.zeros((1, e.A, e.action_dim))
        for a, act in actions.items():
            if a in self.agents:  # finished agents' actions are ignored (TorchRL's wrapper sends every agent's)
                batch[0, self._slot(a)] = act
        out = e.step(batch)
        slots = [self._slot(a) for a in self.agents]
        rewards = {a: float(out["reward"][0, i]) for a, i in zip(self.agents, slots)}
        terminations = {a: bool(out["terminated"][0, i]) for a, i in zip(self.agents, slots)}
        truncations = {a: bool(out["truncated"][0, i]) for a, i in zip(self.agents, slots)}
        observations = self._observations()
        infos = self._infos(out)
        done = np.zeros((1, e.A), bool)
        for a, i in zip(self.agents, slots):
            done[0, i] = terminations[a] or truncations[a]
        e.deactivate(done)
        self.agents = [a for a in self.agents if not (terminations[a] or truncations[a])]
        return observations, rewards, terminations, truncations, infos

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return render_scene(self.engine, 0)

    def close(self) -> None:
        pass

    def state(self) -> np.ndarray:
        """Global state: every controlled slot's ego features, concatenated (zeros for done agents)."""
        obs = build_observation(self.engine, False)
        return obs["ego"][0].reshape(-1) if "ego" in obs else np.zeros(0, np.float32)


def parallel_env(**kwargs: Any) -> MPPParallelEnv:
    """A PettingZoo ParallelEnv driving every eligible vehicle (keyword arguments as for MPPReplay)."""
    return MPPParallelEnv(**kwargs)
