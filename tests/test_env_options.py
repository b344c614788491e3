"""Env edges: bad options are refused with the option's name, and stepping a finished episode raises."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import tiny_predictor

from mpp_env.data.random_scenario import random_scenario
from mpp_env.envs.config import EnvConfig
from mpp_env.envs.multi_agent import MPPParallelEnv
from mpp_env.envs.replay import MPPReplay
from mpp_env.envs.vector import make_vec


@pytest.fixture(scope="module")
def scenes():
    return [random_scenario(i, num_tracks=6, num_steps=25, num_map_points=200, num_polylines=10) for i in range(2)]


@pytest.fixture(scope="module")
def model():
    return tiny_predictor(horizon=20)


@pytest.mark.parametrize(("options", "name"), [
    ({"route_points": -1}, "route_points"),
    ({"route_points": 2.5}, "route_points"),
    ({"goal_radius": math.nan}, "goal_radius"),
    ({"goal_radius": 0.0}, "goal_radius"),
    ({"route_spacing": math.inf}, "route_spacing"),
    ({"max_agents": True}, "max_agents"),
    ({"forecast_every": 0}, "forecast_every"),
    ({"observation": "prediction"}, "observation"),
    ({"observation": {"prediction": "no"}}, "observation"),
    ({"reward": {"collision": math.nan}}, "reward"),
    ({"terminate_on": "collision"}, "terminate_on"),
])
def test_bad_options_name_the_option(options, name):
    with pytest.raises(ValueError, match=name):
        EnvConfig(**options)


def test_bad_options_reach_the_user_through_every_face(scenes):
    with pytest.raises(ValueError, match="observation"):
        MPPReplay(data=scenes, predictor=None, observation="prediction")
    with pytest.raises(ValueError, match="num_envs"):
        make_vec(2.5, data=scenes, predictor=None)
    with pytest.raises(ValueError, match="max_controlled"):
        MPPParallelEnv(data=scenes, predictor=None, max_controlled=0)


def test_the_callers_option_dicts_are_copied():
    observation = {"prediction": False}
    cfg = EnvConfig(observation=observation)
    cfg.observation["road"] = False
    assert observation == {"prediction": False}


def test_forecast_horizon_longer_than_the_model_is_an_error(scenes, model):
    with pytest.raises(ValueError, match="forecast_horizon=25 is longer than the predictor's horizon"):
        MPPReplay(data=scenes, predictor=model, forecast_horizon=25)
    env = MPPReplay(data=scenes, predictor=model)  # unset: the model's 20 steps (at most 30)
    assert env.observation_space["prediction"]["means"].shape[-2] == 20
    env = MPPReplay(data=scenes, predictor=model, forecast_horizon=7)
    assert env.observation_space["prediction"]["means"].shape[-2] == 7


def test_step_after_the_episode_ended_raises_until_reset(scenes):
    env = MPPReplay(data=scenes, predictor=None)
    _, info = env.reset(seed=0)
    for _ in range(100):
        _, _, terminated, truncated, info = env.step(info["expert_action"])
        if terminated or truncated:
            break
    assert terminated or truncated
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(info["expert_action"])
    env.reset(seed=0)
    env.step(np.zeros(2))


def test_parallel_env_refuses_a_step_once_every_agent_is_done(scenes):
    env = MPPParallelEnv(data=scenes, predictor=None, max_controlled=4)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown agents"):
        env.step({"vehicle_99": np.zeros(2)})
    first = list(env.agents)
    for _ in range(100):
        env.step({a: np.zeros(2) for a in env.agents})
        if set(env.agents) != set(first):
            break
    gone = sorted(set(first) - set(env.agents))
    assert gone
    while env.agents:  # finished agents' actions are ignored, as TorchRL's PettingZoo wrapper sends them all
        env.step({a: np.zeros(2) for a in first})
    with pytest.raises(RuntimeError, match="call reset"):
        env.step({})
