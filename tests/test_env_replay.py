"""MPPReplay-v0: gymnasium's env checker, exact seeding, the prediction observation and every option."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from helpers import tiny_predictor

import mpp_env  # noqa: F401  (registers MPPReplay-v0)
from mpp_env.data.random_scenario import random_scenario
from mpp_env.envs.replay import MPPReplay

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see tests/conftest.py


@pytest.fixture(scope="module")
def scenes():
    return [random_scenario(i, num_tracks=12, num_steps=40, num_map_points=600, num_polylines=30) for i in range(3)]


@pytest.fixture(scope="module")
def model():
    return tiny_predictor(horizon=20)


def assert_finite(tree, path=""):
    if isinstance(tree, dict):
        for k, v in tree.items():
            assert_finite(v, f"{path}/{k}")
    else:
        assert np.isfinite(tree).all(), path


def rollout(env: gym.Env, seed: int, steps: int) -> list:
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        out.append((obs, reward, terminated, truncated, info["terms"]))
        if terminated or truncated:
            obs, _ = env.reset()
            out.append(obs)
    return out


def same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, tuple | list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return np.array_equal(a, b)


def test_registered_and_env_checker_clean(scenes):
    env = gym.make("MPPReplay-v0", data=scenes, predictor=None, render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=False)
    assert not [str(w.message) for w in caught]


def test_env_checker_clean_with_prediction(scenes, model):
    env = gym.make("MPPReplay-v0", data=scenes, predictor=model, forecast_horizon=10)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    assert not [str(w.message) for w in caught]


def test_seed_reproduces_a_rollout_exactly(scenes):
    a = MPPReplay(data=scenes, predictor=None, agent="random")
    b = MPPReplay(data=scenes, predictor=None, agent="random")
    ra, rb = rollout(a, 7, 60), rollout(b, 7, 60)
    assert same(ra, rb)
    assert not same(ra, rollout(a, 8, 60))


def test_seed_reproduces_with_prediction(scenes, model):
    a = MPPReplay(data=scenes, predictor=model, forecast_horizon=5)
    b = MPPReplay(data=scenes, predictor=model, forecast_horizon=5)
    assert same(rollout(a, 3, 4), rollout(b, 3, 4))


def test_prediction_off_removes_only_prediction(scenes, model):
    on = MPPReplay(data=scenes, predictor=model, forecast_horizon=8)
    off = MPPReplay(data=scenes, predictor=model, forecast_horizon=8, observation={"prediction": False})
    assert set(on.observation_space) - set(off.observation_space) == {"prediction"}
    assert set(off.observation_space) == {"ego", "agents", "agents_mask", "road", "road_mask", "route",
                                          "traffic_lights"}
    ron, roff = rollout(on, 1, 5), rollout(off, 1, 5)
    for x, y in zip(ron, roff):
        ox, oy = (x, y) if isinstance(x, dict) else (x[0], y[0])
        assert same({k: v for k, v in ox.items() if k != "prediction"}, oy)
        assert on.observation_space.contains(ox)
    last = [x for x in ron if isinstance(x, tuple)][-1][0]
    pred = last["prediction"]
    m = on.forecaster.num_modes
    assert pred["means"].shape == (8, m, 8, 2) and pred["covariances"].shape == (8, m, 8, 3)
    assert_finite(pred)
    mask = pred["mask"].astype(bool)
    assert mask.any() and (pred["covariances"][mask][..., :2] > 0).all()
    assert np.allclose(pred["probs"][mask].sum(-1), 1.0, atol=1e-4)
    assert (pred["means"][~mask] == 0).all()
    # Forecasts belong to the same agents as `agents`: the first forecast step is near each agent.
    agents = last["agents"]
    near = np.linalg.norm(pred["means"][mask][:, :, 0] - agents[mask][:, None, :2], axis=-1).min(-1)
    assert (near < 5.0).all()


def test_predictor_none_has_no_prediction_and_default_needs_a_checkpoint(scenes):
    env = MPPReplay(data=scenes, predictor=None)
    assert "prediction" not in env.observation_space
    obs, _ = env.reset(seed=0)
    assert "prediction" not in obs
    with pytest.raises(ValueError, match="needs a predictor"):
        MPPReplay(data=scenes, predictor=None, observation={"prediction": True})
    from mpp_env.envs.prediction import PredictorUnavailableError

    with pytest.raises(PredictorUnavailableError, match="no predictor checkpoint"):
        MPPReplay(data=scenes, predictor="/nonexistent/checkpoint.pt")


def test_forecast_every_reuses_and_shifts_forecasts(scenes, model):
    # No termination: random scenes may put another box on the ego, and this test needs 5 steps of one episode.
    env = MPPReplay(data=scenes, predictor=model, forecast_every=5, forecast_horizon=6, terminate_on=())
    obs, info = env.reset(seed=0)
    calls = env.forecaster.calls
    for _ in range(4):
        obs, *_, info = env.step(info["expert_action"])
    assert env.forecaster.calls == calls  # no refresh before 5 steps
    env.step(info["expert_action"])
    assert env.forecaster.calls == calls + 1


def test_reset_picks_named_scenario_and_agents(scenes):
    env = MPPReplay(data=scenes, predictor=None, agent=3)
    obs, info = env.reset(options={"scenario": scenes[1].scenario_id})
    assert info["scenario_id"] == scenes[1].scenario_id and info["agent_index"] == 3
    with pytest.raises(KeyError):
        env.reset(options={"scenario": "missing"})
    env = MPPReplay(data=scenes, predictor=None, agent="random")
    picked = {env.reset(seed=s)[1]["agent_index"] for s in range(20)}
    assert len(picked) > 1


@pytest.mark.parametrize("sim_agents", ["log", "idm", "constant_velocity"])
@pytest.mark.parametrize("dynamics", ["bicycle", "delta"])
def test_options_run(scenes, sim_agents, dynamics):
    env = MPPReplay(data=scenes, predictor=None, sim_agents=sim_agents, dynamics=dynamics,
                    reward={"progress": 1.0}, max_agents=4, max_road_segments=16, terminate_on=())
    assert env.action_space.shape == ((2,) if dynamics == "bicycle" else (3,))
    obs, info = env.reset(seed=0)
    assert obs["agents"].shape[0] == 4 and obs["road"].shape[0] == 16
    total = 0
    while True:
        obs, reward, terminated, truncated, info = env.step(info["expert_action"])
        assert env.observation_space.contains(obs)
        total += 1
        if terminated or truncated:
            break
    assert truncated and total == scenes[0].num_steps - 1 - scenes[0].current_index
    assert set(info["terms"]) == {"progress", "collision", "offroad", "log_divergence", "comfort", "goal", "ttc"}
    assert info["metrics"]["log_divergence"] < 0.5


def test_idm_agents_brake_for_a_stopped_ego():
    from test_metrics_closed_loop import make_scene, straight_track

    ego = straight_track(20.0, 0.0, 0.0, 10.0)
    follower = straight_track(0.0, 0.0, 0.0, 10.0)
    sc = make_scene([ego, follower])

    def stop_and_stay(env: MPPReplay) -> bool:
        obs, _ = env.reset(seed=0)
        collided = False
        for _ in range(34):  # brake to a standstill (no reversing) and stay there
            brake = np.clip(-obs["ego"][0] / (6.0 * 0.1), -1.0, 0.0)
            obs, *_, info = env.step(np.array([brake, 0.0], np.float32))
            collided |= info["metrics"]["collision"]
        return collided

    env = MPPReplay(data=[sc], predictor=None, sim_agents="idm", terminate_on=())
    assert not stop_and_stay(env)
    assert env.engine.now("speed")[0, 1] < 2.0  # the IDM follower (from 10 m/s) creeps up behind the ego
    # The replayed log drives into it.
    assert stop_and_stay(MPPReplay(data=[sc], predictor=None, sim_agents="log", terminate_on=()))


def test_predictor_sim_agents_run(scenes, model):
    env = MPPReplay(data=scenes, predictor=model, sim_agents="predictor", observation={"prediction": False},
                   terminate_on=())  # random scenes may put a box on the ego at once
    obs, info = env.reset(seed=0)
    for _ in range(3):
        obs, reward, *_ , info = env.step(info["expert_action"])
    assert np.isfinite(reward) and "prediction" not in obs
    moved = env.engine.state.simulated[0] & env.engine.now("valid")[0]
    assert moved.any()


def test_render_rgb_array(scenes):
    env = MPPReplay(data=scenes, predictor=None, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (512, 512, 3) and frame.dtype == np.uint8 and frame.std() > 0


def test_no_arguments_uses_the_default_dataset():
    from mpp_env.data.store import DEFAULT_DATASET_DIR, ScenarioStore
    from mpp_env.predictor import CHECKPOINT_DIR

    if not (DEFAULT_DATASET_DIR / "store.json").exists() or not len(ScenarioStore("default")):
        pytest.fail("the embedded default dataset is missing (mpp_env/data/default)")
    assert (CHECKPOINT_DIR / "default.pt").is_file(), "the shipped predictor checkpoint is missing"
    env = gym.make("MPPReplay-v0")
    obs, _ = env.reset(seed=0)
    assert "prediction" in obs and env.observation_space.contains(obs)
    env = gym.make("MPPReplay-v0", predictor=None)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert info["scenario_id"] in ScenarioStore("default").ids


def test_prediction_matches_the_predictor_in_the_ego_frame(scenes, model):
    """The observed forecasts of an agent = the predictor's own output moved into the ego's frame."""
    import torch

    from mpp_env.envs.observation import nearest_agents
    from mpp_env.envs.prediction import rotate_covariance
    from mpp_env.predictor.features import build_features
    from mpp_env.predictor.output import transform_output

    env = MPPReplay(data=scenes, predictor=model, forecast_horizon=5)
    obs, _ = env.reset(seed=0)
    e = env.engine
    idx, _ = nearest_agents(e, env.cfg.max_agents)
    sc, j, ego = e.scenarios[0], int(idx[0, 0, 0]), int(e.ctrl[0, 0])
    batch = build_features([sc], [np.array([j, ego])], [sc.current_index], model.cfg.features)
    with torch.no_grad():
        out = model(batch)
    moved = transform_output(out[0:1], batch["pose"][0:1], batch["pose"][1:2])
    pred = obs["prediction"]
    np.testing.assert_allclose(pred["means"][0], moved.means[0, :, :5].numpy(), atol=1e-3)
    np.testing.assert_allclose(pred["covariances"][0, ..., 0], moved.sigma_x[0, :, :5].numpy(), atol=1e-4)
    np.testing.assert_allclose(pred["covariances"][0, ..., 2], moved.rho[0, :, :5].numpy(), atol=1e-4)
    np.testing.assert_allclose(pred["probs"][0], moved.log_probs[0].exp().numpy(), atol=1e-5)
    # The closed-form covariance rotation equals R Sigma R^T.
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 2, 2))
    sigma, th = a @ a.transpose(0, 2, 1), rng.uniform(-3, 3, 5)
    rot = np.stack([np.stack([np.cos(th), -np.sin(th)], -1), np.stack([np.sin(th), np.cos(th)], -1)], -2)
    ref = rot @ sigma @ rot.transpose(0, 2, 1)
    got = rotate_covariance(sigma[:, 0, 0], sigma[:, 0, 1], sigma[:, 1, 1], np.cos(th), np.sin(th))
    np.testing.assert_allclose(got, np.stack([ref[:, 0, 0], ref[:, 0, 1], ref[:, 1, 1]], -1), atol=1e-12)


def test_render_human_uses_a_window(scenes):
    env = MPPReplay(data=scenes, predictor=None, render_mode="human")  # SDL dummy driver in tests
    env.reset(seed=0)
    env.step(env.action_space.sample())
    assert env.render() is None and env._window is not None
    env.close()
    assert env._window is None
