"""mpp_env.envs.live_highway.PredictionObservation / MPPHighway-v0 on live highway-env traffic, and RecordVideo."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from helpers import tiny_predictor

import mpp_env  # noqa: F401  (registers MPPHighway-v0)

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see tests/conftest.py


@pytest.fixture(scope="module")
def model():
    return tiny_predictor(horizon=10)


def finite(tree) -> bool:
    if isinstance(tree, dict):
        return all(finite(v) for v in tree.values())
    return bool(np.isfinite(tree).all())


def test_highway_fast_observation_matches_mpp_replay(model):
    import highway_env  # noqa: F401

    from mpp_env.envs.live_highway import PredictionObservation
    from mpp_env.envs.replay import MPPReplay

    env = PredictionObservation(gym.make("highway-fast-v0"), predictor=model, forecast_horizon=10)
    replay = MPPReplay(data=[__import__("mpp_env.data.random_scenario", fromlist=["x"]).random_scenario(0)],
                       predictor=model, forecast_horizon=10)
    assert env.observation_space == replay.observation_space  # the same Dict as MPPReplay's
    assert env.unwrapped.config["simulation_frequency"] % 10 == 0  # raised from 5 Hz for a 10 Hz history
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs) and finite(obs)
    assert obs["agents_mask"].any() and obs["road_mask"].all() and obs["prediction"]["mask"].any()
    for _ in range(2):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs) and finite(obs)
    # A full 10 Hz history after a 1 s policy step, the ego at the origin heading +x, its route ahead.
    assert len(env.history.frames) == env.history_steps + 1
    assert np.abs(obs["route"][:, 1]).max() < 4.0 and (np.diff(obs["route"][:, 0]) > 0).all()
    assert obs["ego"][0] > 0  # speed
    # Forecasts start near the agents they belong to (the same K nearest as `agents`).
    pm = obs["prediction"]["mask"].astype(bool)
    near = np.linalg.norm(obs["prediction"]["means"][pm][:, :, 0] - obs["agents"][pm][:, None, :2], axis=-1)
    assert (near.min(-1) < 5.0).all()


def test_live_history_tracks_vehicles_in_the_canonical_frame(model):
    import highway_env  # noqa: F401

    from mpp_env.data.formats import highway_env as hwc
    from mpp_env.envs.live_highway import PredictionObservation

    env = PredictionObservation(gym.make("highway-fast-v0"), predictor=None)
    env.reset(seed=1)
    env.step(env.action_space.sample())
    sc, sdc = env._scenario()
    ego = env.unwrapped.vehicle
    now = sc.xy[sdc, sc.current_index]
    assert np.allclose(now, hwc.to_canonical_xy(ego.position), atol=1e-3)  # y mirrored, as in the synthetic logs
    assert sc.valid[:, : sc.current_index + 1].sum(1).max() == sc.current_index + 1
    step = np.linalg.norm(np.diff(sc.xy[sdc, : sc.current_index + 1], axis=0), axis=-1)
    assert np.allclose(step, ego.speed * 0.1, rtol=0.3)  # 10 Hz frames


@pytest.mark.parametrize("env_id", ["merge-v0", "roundabout-v0", "intersection-v0"])
def test_other_highway_envs(model, env_id):
    import highway_env  # noqa: F401

    from mpp_env.envs.live_highway import PredictionObservation

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        env = PredictionObservation(gym.make(env_id), predictor=model, forecast_horizon=10)
    obs, _ = env.reset(seed=0)
    for _ in range(2):
        assert env.observation_space.contains(obs) and finite(obs)
        obs, *_ = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs) and finite(obs)


def test_mpp_highway_registered_and_passes_check_env(model):
    from gymnasium.utils.env_checker import check_env

    env = gym.make("MPPHighway-v0", predictor=model, forecast_horizon=10, observation={"road": False})
    keys = set(env.observation_space.keys())
    assert "road" not in keys and "prediction" in keys
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    ours = [w for w in caught if "mpp_env" in str(w.filename)]
    assert not ours, [str(w.message) for w in ours]


def test_import_mpp_env_stays_cheap():
    code = "import sys, mpp_env; print('highway_env' in sys.modules, 'torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]


def test_record_video_of_mpp_replay(tmp_path):
    from gymnasium.wrappers import RecordVideo

    from mpp_env.data.random_scenario import random_scenario

    scenes = [random_scenario(0, num_tracks=6, num_steps=20, num_map_points=200, num_polylines=10)]
    env = gym.make("MPPReplay-v0", data=scenes, predictor=None, render_mode="rgb_array", terminate_on=())
    env = RecordVideo(env, str(tmp_path / "videos"), episode_trigger=lambda episode: True, disable_logger=True)
    env.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        done = terminated or truncated
    env.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000
