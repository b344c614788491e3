"""The PettingZoo parallel env: API test, one frame per agent, agents leaving when done."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import mpp_env
from mpp_env.data.enums import ObjectType
from mpp_env.data.random_scenario import random_scenario

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see tests/conftest.py


@pytest.fixture(scope="module")
def scenes():
    out = []
    for i in range(3):
        sc = random_scenario(i, num_tracks=10, num_steps=40, num_map_points=600, num_polylines=30)
        out.append(sc.replace(object_type=np.full(sc.num_tracks, int(ObjectType.VEHICLE))))
    return out


def test_parallel_api(scenes):
    env = mpp_env.parallel_env(data=scenes, predictor=None, max_controlled=4)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(env, num_cycles=60)
    assert not [str(w.message) for w in caught]


def test_every_agent_observes_in_its_own_frame(scenes):
    env = mpp_env.parallel_env(data=scenes, predictor=None, max_controlled=4, terminate_on=())
    obs, infos = env.reset(seed=0)
    assert env.agents == ["vehicle_0", "vehicle_1", "vehicle_2", "vehicle_3"]
    indices = [infos[a]["agent_index"] for a in env.agents]
    assert len(set(indices)) == 4
    sc = env.engine.scenarios[0]
    for a in env.agents:
        i = infos[a]["agent_index"]
        # The agent's own logged position now is at the origin of its frame.
        assert np.allclose(obs[a]["ego"][10:12], 0.0, atol=1e-3)
        assert env.observation_space(a).contains(obs[a])
        assert sc.valid[i, sc.current_index]
    # Expert actions for all agents replay the log in every agent's frame.
    for _ in range(10):
        obs, rewards, term, trunc, infos = env.step({a: infos[a]["expert_action"] for a in env.agents})
    assert all(infos[a]["metric_log_divergence"] < 0.1 for a in env.agents)


def test_done_agents_leave_the_scene(scenes):
    env = mpp_env.parallel_env(data=scenes, predictor=None, max_controlled=4, terminate_on=())
    obs, infos = env.reset(seed=1)
    steps = 0
    while env.agents:
        obs, rewards, term, trunc, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
        steps += 1
        assert all(np.isfinite(r) for r in rewards.values())
    assert all(trunc.values()) and steps == scenes[1].num_steps - 1 - scenes[1].current_index
    assert not env.engine.active.any()


def test_parallel_env_with_prediction(scenes):
    import dataclasses

    from mpp_env.predictor import MultiPathPP, PredictorConfig

    cfg = dataclasses.replace(PredictorConfig.preset("small"), num_heads=1, num_anchors=6, aggregation="topk",
                              horizon=10)
    env = mpp_env.parallel_env(data=scenes, predictor=MultiPathPP(cfg), max_controlled=3, forecast_horizon=10)
    obs, infos = env.reset(seed=0)
    calls = env.forecaster.calls
    obs, *_ = env.step({a: infos[a]["expert_action"] for a in env.agents})
    assert env.forecaster.calls == calls + 1  # one predictor call for every agent of the scene
    for a in env.agents:
        assert env.observation_space(a).contains(obs[a])
        assert obs[a]["prediction"]["mask"].any()
