"""MPPReplay: the Gymnasium environment that replays logged scenarios with one policy-driven vehicle."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from mpp_env.envs.batch import SceneBatch, choose_controlled
from mpp_env.envs.config import EnvConfig, ScenarioSource
from mpp_env.envs.observation import OBSERVATION_VERSION, build_observation, observation_space
from mpp_env.envs.prediction import make_forecaster
from mpp_env.envs.rendering import render_scene


def unbatch(tree: Any, b: int, a: int) -> Any:
    """Row (b, a) of a nested dict of [B,A,...] arrays."""
    if isinstance(tree, dict):
        return {k: unbatch(v, b, a) for k, v in tree.items()}
    return tree[b, a]


class MPPReplay(gym.Env):
    """Replay a logged scenario; the policy drives one vehicle, observing it as MultiPath++ sees it.

    Args (all optional):
      data: a ScenarioStore, its path, a dataset name (`default`: the embedded set) or a list of Scenarios.
      predictor: `default` (the shipped checkpoint), a checkpoint path, a MultiPathPP model, or None
        (no `prediction` observation).
      agent: `sdc`, a track index, or `random` (a tracks_to_predict vehicle drawn per reset).
      sim_agents: `log` (replay), `idm`, `constant_velocity` or `predictor` for the other agents.
      late_entrants: the tracks not valid at the first step: `replay` (they appear when their log has them and
        replay it, as in Waymax; the default) or `remove` (they never exist, as in GPUDrive and PufferDrive).
      dynamics: `bicycle` (acceleration, curvature) or `delta` (dx, dy, dyaw); actions in [-1, 1].
      reward: weights of the terms (see `mpp_env.envs.reward`: terms, clips and default weights).
      observation: {part: bool} to switch parts off (`{"prediction": False}`: prediction-blind), or the opt-in
        `log_position` on (the logged position now in `ego`, for imitation studies; off by default).
      forecast_horizon: forecast steps kept (H; unset: the predictor's horizon, at most 30; longer than the
        predictor's is an error); forecast_every: steps between predictor refreshes.
      max_agents (K), max_road_segments (P), render_mode (`rgb_array` or `human`),
      and the other EnvConfig fields (terminate_on, goal_radius, route_points, ...).
    Episodes run from the scenario's current_index to the end of the controlled vehicle's log (truncated there: the
    scene's last step, or the vehicle's last logged step where it leaves the scene earlier).
    `reset(options={"scenario": id})` picks a scenario; otherwise one is drawn with the env's seed.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 10, "observation_version": OBSERVATION_VERSION}

    def __init__(self, data: Any = "default", predictor: Any = "default", agent: str | int = "sdc",
                 sim_agents: str = "log", dynamics: Any = "bicycle", reward: dict[str, float] | None = None,
                 observation: dict[str, bool] | None = None, forecast_horizon: int | None = None,
                 forecast_every: int = 1,
                 max_agents: int = 8, max_road_segments: int = 64, render_mode: str | None = None, **options: Any):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} not in {self.metadata['render_modes']}")
        self.cfg = EnvConfig(data=data, predictor=predictor, agent=agent, sim_agents=sim_agents, dynamics=dynamics,
                             reward=reward or {}, observation=observation or {},
                             forecast_horizon=forecast_horizon, forecast_every=forecast_every, max_agents=max_agents,
                             max_road_segments=max_road_segments, render_mode=render_mode, **options)
        self.render_mode = render_mode
        self.source = ScenarioSource(data)
        self.forecaster = make_forecaster(self.cfg, predictor)
        self.engine = SceneBatch(self.cfg, 1, 1, self.forecaster)
        self.with_prediction = self.forecaster is not None and self.cfg.part("prediction")
        dims = self.forecaster.dims if self.with_prediction else None
        self.observation_space = observation_space(self.cfg, dims)
        self.action_space = spaces.Box(-1.0, 1.0, (self.engine.action_dim,), np.float32)
        self._window = None

    @property
    def scenario(self):
        return self.engine.scenarios[0]

    def _observation(self) -> dict[str, Any]:
        return unbatch(build_observation(self.engine, self.with_prediction), 0, 0)

    def _info(self, out: dict[str, Any] | None) -> dict[str, Any]:
        e = self.engine
        info: dict[str, Any] = {
            "scenario_id": self.scenario.scenario_id,
            "step": int(e.state.step[0]),
            "agent_index": int(e.ctrl[0, 0]),
            "expert_action": e.expert_action()[0, 0],
            "metrics": {k: v[0, 0].item() for k, v in e.metrics.result().items()},
        }
        if out is not None:
            info["terms"] = {k: float(v[0, 0]) for k, v in out["terms"].items()}
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "scenario" in options:
            sc = self.source.get(options["scenario"])
        else:
            sc = self.source[int(self.np_random.integers(len(self.source)))]
        ctrl = choose_controlled(sc, self.cfg.agent, self.np_random)
        self.engine.load([0], [sc], [ctrl])
        self._episode_over = False
        if self.render_mode == "human":
            self.render()
        return self._observation(), self._info(None)

    def step(self, action: np.ndarray):
        if self.engine.state is None:
            raise RuntimeError("call reset() before step()")
        if self._episode_over:
            raise RuntimeError("step() after the episode ended (terminated or truncated): call reset() first")
        out = self.engine.step(np.asarray(action, np.float64)[None, None])
        self._episode_over = bool(out["terminated"][0, 0] or out["truncated"][0, 0])
        obs = self._observation()
        info = self._info(out)
        if self.render_mode == "human":
            self.render()
        return (obs, float(out["reward"][0, 0]), bool(out["terminated"][0, 0]), bool(out["truncated"][0, 0]), info)

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        frame = render_scene(self.engine, 0)
        if self.render_mode == "rgb_array":
            return frame
        self._window = _show(frame, self._window)
        return None

    def close(self) -> None:
        if self._window is not None:
            import pygame

            pygame.display.quit()
            self._window = None


def _show(frame: np.ndarray, window: Any) -> Any:
    """Blit a frame to a pygame window (created on first use)."""
    import pygame

    if window is None:
        pygame.display.init()
        window = pygame.display.set_mode((frame.shape[1], frame.shape[0]))
    surface = pygame.surfarray.make_surface(np.ascontiguousarray(frame.transpose(1, 0, 2)))
    window.blit(surface, (0, 0))
    pygame.event.pump()
    pygame.display.flip()
    return window
