"""The batched vector env: matches single envs step for step, autoresets, one predictor call per step."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

import mpp_env
from mpp_env.data.random_scenario import random_scenario
from mpp_env.envs.replay import MPPReplay

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see tests/conftest.py


@pytest.fixture(scope="module")
def scenes():
    # Different sizes, so the batch pads and re-pads on autoreset.
    return [random_scenario(i, num_tracks=8 + 4 * i, num_steps=30 + 5 * i, num_map_points=300 + 200 * i,
                            num_polylines=20) for i in range(4)]


def test_vector_matches_single_envs(scenes):
    ids = [s.scenario_id for s in scenes[:3]]
    vec = mpp_env.make_vec(3, data=scenes, predictor=None, terminate_on=())
    obs, info = vec.reset(seed=0, options={"scenarios": ids})
    singles = [MPPReplay(data=scenes, predictor=None, terminate_on=()) for _ in ids]
    sobs = [env.reset(options={"scenario": i})[0] for env, i in zip(singles, ids)]
    rng = np.random.default_rng(0)
    for _ in range(19):  # the shortest episode has 19 steps
        for k in obs:
            np.testing.assert_allclose(obs[k], np.stack([o[k] for o in sobs]), atol=1e-5, err_msg=k)
        actions = rng.uniform(-1, 1, (3, 2)).astype(np.float32)
        obs, reward, term, trunc, info = vec.step(actions)
        outs = [env.step(a) for env, a in zip(singles, actions)]
        sobs = [o[0] for o in outs]
        np.testing.assert_allclose(reward, [o[1] for o in outs], atol=1e-6)
        assert vec.observation_space.contains(obs)


def test_autoreset_next_step(scenes):
    vec = mpp_env.make_vec(4, data=scenes, predictor=None, autoreset_mode="NextStep")
    obs, info = vec.reset(seed=3)
    done_seen = np.zeros(4, bool)
    episodes = 0
    for _ in range(120):
        obs, reward, term, trunc, info = vec.step(vec.action_space.sample())
        assert np.isfinite(reward).all() and vec.observation_space.contains(obs)
        # The step after an episode ends is a reset: zero reward, not done, a fresh episode.
        assert (reward[done_seen] == 0).all() and not (term | trunc)[done_seen].any()
        assert (info["metric_steps"][done_seen] == 0).all()
        done_seen = term | trunc
        episodes += done_seen.sum()
    assert episodes > 4


def test_autoreset_same_step_and_seeding(scenes):
    vec = mpp_env.make_vec(4, data=scenes, predictor=None)
    obs, info = vec.reset(seed=3)
    episodes = 0
    for _ in range(120):
        obs, reward, term, trunc, info = vec.step(vec.action_space.sample())
        done = term | trunc
        assert np.isfinite(reward).all() and vec.observation_space.contains(obs)
        if done.any():
            episodes += done.sum()
            assert (info["_final_obs"] == done).all() and (info["metric_steps"][done] == 0).all()
            assert info["final_info"]["metric_steps"][done].min() > 0
            b = int(np.nonzero(done)[0][0])
            assert vec.single_observation_space.contains(info["final_obs"][b])
    assert episodes > 4
    a = mpp_env.make_vec(2, data=scenes, predictor=None)
    b = mpp_env.make_vec(2, data=scenes, predictor=None)
    oa, _ = a.reset(seed=5)
    ob, _ = b.reset(seed=5)
    for i in range(50):
        act = np.random.default_rng(i).uniform(-1, 1, (2, 2))
        ra, rb = a.step(act), b.step(act)
        for k in oa:
            assert np.array_equal(ra[0][k], rb[0][k])
        assert np.array_equal(ra[1], rb[1])


def test_scenario_draws_follow_the_seeded_generator(scenes):
    # One scene drawn (the usual autoreset) takes the generator's scalar path: the same stream as the batched
    # draw of a seeded numpy generator, so that seeds keep meaning what they meant.
    vec = mpp_env.make_vec(3, data=scenes, predictor=None)
    vec.reset(seed=11)
    ref = copy.deepcopy(vec._rng)
    for count in (1, 1, 2, 1, 3, 1):
        drawn = [sc.scenario_id for sc in vec._draw(count)]
        assert drawn == [scenes[int(i)].scenario_id for i in ref.integers(len(scenes), size=count)]
    assert vec._rng.random() == ref.random()


def test_autoreset_disabled_resets_by_mask(scenes):
    vec = mpp_env.make_vec(2, data=scenes, predictor=None, autoreset_mode="Disabled", terminate_on=())
    vec.reset(seed=0)
    for _ in range(60):
        obs, reward, term, trunc, info = vec.step(vec.action_space.sample())
        if (term | trunc).any():
            break
    done = term | trunc
    obs, info = vec.reset(options={"reset_mask": done})
    assert (info["metric_steps"][done] == 0).all() and (info["metric_steps"][~done] > 0).all()


def test_one_predictor_call_per_step_for_all_scenes(scenes):
    from mpp_env.predictor import MultiPathPP, PredictorConfig

    cfg = dataclasses.replace(PredictorConfig.preset("small"), num_heads=1, num_anchors=6, aggregation="topk",
                              horizon=10)
    vec = mpp_env.make_vec(4, data=scenes, predictor=MultiPathPP(cfg), forecast_horizon=10, max_agents=4,
                           terminate_on=())
    obs, info = vec.reset(seed=0)
    calls, rows = vec.forecaster.calls, vec.forecaster.rows
    obs, *_ = vec.step(info["expert_action"])
    assert vec.forecaster.calls == calls + 1
    assert vec.forecaster.rows - rows > 4  # the K nearest of every scene and the egos, in one batch
    assert obs["prediction"]["means"].shape[:3] == (4, 4, cfg.num_modes)
    assert vec.observation_space.contains(obs)


def test_cached_first_observations_and_forecasts_equal_built_ones(scenes):
    """Autoresets splice cached first observations / forecasts in: identical to building them again."""
    from mpp_env.predictor import MultiPathPP, PredictorConfig

    cfg = dataclasses.replace(PredictorConfig.preset("small"), num_heads=1, num_anchors=6, aggregation="topk",
                              horizon=10)
    model = MultiPathPP(cfg).eval()
    envs = [mpp_env.make_vec(3, data=scenes, predictor=model, forecast_horizon=10, forecast_every=3, max_agents=4)
            for _ in range(2)]
    envs[1].reset_obs_size = 0
    envs[1].forecaster.reset_cache_size = 0
    outs = [env.reset(seed=3) for env in envs]
    rng = np.random.default_rng(0)
    resets = 0
    for _ in range(40):
        action = rng.uniform(-1, 1, envs[0].action_space.shape)  # random actions: frequent resets
        outs = [env.step(action) for env in envs]
        (obs_a, r_a, term_a, trunc_a, info_a), (obs_b, r_b, term_b, trunc_b, info_b) = outs
        resets += int((term_a | trunc_a).sum())
        assert (term_a == term_b).all() and np.allclose(r_a, r_b)
        for key in ("ego", "agents", "road", "route", "traffic_lights"):
            np.testing.assert_allclose(obs_a[key], obs_b[key], atol=1e-5, err_msg=key)
        for key, value in obs_a["prediction"].items():
            np.testing.assert_allclose(value, obs_b["prediction"][key], atol=1e-4, err_msg=key)
        assert set(info_a) == set(info_b)
        for key, value in info_a.items():  # every info array (the spliced info's names, values and dtypes)
            if not key.startswith(("final_", "_final_")):
                assert np.asarray(value).dtype == np.asarray(info_b[key]).dtype, key
                np.testing.assert_allclose(value, info_b[key], atol=1e-6, err_msg=key)
        if "final_info" in info_a:
            for key, value in info_a["final_info"].items():
                np.testing.assert_allclose(value, info_b["final_info"][key], atol=1e-6, err_msg=key)
    assert resets > 5 and envs[0].reset_obs_hits > 0 and envs[0].forecaster.reset_hits > 0
    assert envs[1].reset_obs_hits == 0 and envs[1].forecaster.reset_hits == 0


def test_reloading_slots_with_other_controlled_agents_equals_a_fresh_load() -> None:
    """One SceneBatch.load of several slots whose controlled track changed gives the same observation and step as
    loading them into a new env (the trainers used to load twice to dodge stale cached poses)."""
    from mpp_env.data.store import ScenarioStore
    from mpp_env.envs.observation import build_observation

    store = ScenarioStore("default")
    first, second = [store.get(i) for i in store.ids[:3]], [store.get(i) for i in store.ids[3:6]]
    ctrl = [np.array([t], np.int64) for t in (0, 1, 2)]
    used = mpp_env.make_vec(3, data=first + second, predictor=None, autoreset_mode="Disabled")
    used.engine.load([0, 1, 2], first, [np.array([t], np.int64) for t in (2, 0, 1)])
    used.engine.step(np.zeros((3, 1, 2)))
    fresh = mpp_env.make_vec(3, data=first + second, predictor=None, autoreset_mode="Disabled")
    outs = []
    for env in (used, fresh):
        env.engine.load([0, 1, 2], second, ctrl)
        outs.append((build_observation(env.engine, False), env.engine.step(np.full((3, 1, 2), 0.2))["reward"]))
    (obs_a, r_a), (obs_b, r_b) = outs
    for key in ("ego", "agents", "road", "route"):
        np.testing.assert_array_equal(obs_a[key], obs_b[key], err_msg=key)
    np.testing.assert_array_equal(r_a, r_b)


def test_an_episode_driven_twice_on_one_env_repeats_exactly(scenes):
    """The second drive serves its first forecast from the reset cache; road encodings reused between refreshes
    must then be the same ones as in the first drive, or the forecasts (and a policy's actions) drift."""
    from mpp_env.predictor import MultiPathPP, PredictorConfig

    cfg = dataclasses.replace(PredictorConfig.preset("small"), num_heads=1, num_anchors=6, aggregation="topk",
                              horizon=10)
    vec = mpp_env.make_vec(2, data=scenes, predictor=MultiPathPP(cfg).eval(), forecast_horizon=10, max_agents=4,
                           terminate_on=(), autoreset_mode="Disabled")
    ids = [scenes[0].scenario_id, scenes[1].scenario_id]

    def drive() -> list[np.ndarray]:
        vec.reset(options={"scenarios": ids})
        steps = vec.forecaster.road_refresh + 5
        return [vec.step(np.full((2, 2), 0.3))[0]["prediction"]["means"] for _ in range(steps)]

    first, hits = drive(), vec.forecaster.reset_hits
    second = drive()
    assert vec.forecaster.reset_hits > hits
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a, b)


def test_first_step_forecast_cache_follows_the_weights(scenes):
    import torch

    from mpp_env.predictor import MultiPathPP, PredictorConfig

    cfg = dataclasses.replace(PredictorConfig.preset("small"), num_heads=1, num_anchors=6, aggregation="topk",
                              horizon=10)
    model = MultiPathPP(cfg).eval()
    vec = mpp_env.make_vec(2, data=scenes, predictor=model, forecast_horizon=10, max_agents=4)
    first, _ = vec.reset(seed=1)
    again, _ = vec.reset(seed=1)
    assert vec.forecaster.reset_hits == 2
    np.testing.assert_array_equal(first["prediction"]["means"], again["prediction"]["means"])
    with torch.no_grad():  # a training step changes the weights in place: cached forecasts are stale
        for p in model.parameters():
            p.mul_(1.5)
    changed, _ = vec.reset(seed=1)
    assert vec.forecaster.reset_hits == 2
    assert not np.allclose(changed["prediction"]["means"], first["prediction"]["means"])


@pytest.mark.parametrize("agent", ["sdc", "random"])
def test_controlled_agent_choice_is_choose_controlled(scenes, agent):
    """The vector env keeps each scenario's controlled agent where the choice draws nothing (sdc, a track index):
    every reload picks what choose_controlled picks; `random` still draws from the env's generator each time."""
    from mpp_env.envs.batch import choose_controlled

    vec = mpp_env.make_vec(2, data=scenes, predictor=None, agent=agent)
    vec.reset(seed=3)
    rng = np.random.default_rng(3)
    rng.integers(len(vec.source), size=2)  # the reset's draws: scenarios, then their controlled agents
    for sc in vec.engine.scenarios:
        choose_controlled(sc, agent, rng)
    for _ in range(5):
        slots = [0, 1]
        scenarios = [vec.engine.scenarios[b] for b in slots]
        want = [choose_controlled(sc, agent, rng) for sc in scenarios]
        vec._load(slots, scenarios)
        for b, w in zip(slots, want):
            np.testing.assert_array_equal(vec.engine.ctrl[b, : len(w)], w)


def _served_numpy(f, engine, idx: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forecaster.observe's means and covariances before kernels.served_forecasts: its numpy formulas (stored
    steps still ahead with the last held, to_frame, rotate_covariance, sqrt / clip, finite_observation)."""
    from mpp_env.envs.batch import to_frame
    from mpp_env.envs.observation import finite_observation
    from mpp_env.envs.prediction import rotate_covariance

    st = engine.state
    age = np.clip(st.step - f.refresh_step, 0, None)
    bidx = np.arange(engine.B)[:, None, None]
    pmask = mask & f.has_forecast[bidx, idx]
    bi, ai = np.nonzero(pmask.any(-1))
    row_mask = pmask[bi, ai]
    t = np.minimum(age[bi][:, None] + np.arange(f.horizon), f.stored - 1)  # [n,H]
    agent = idx[bi, ai]  # [n,K]
    means = f.means[bi[:, None, None, None], agent[:, :, None, None], np.arange(f.means.shape[2])[:, None],
                    t[:, None, None]]  # [n,K,M,H,2]
    covs = f.covs[bi[:, None, None, None], agent[:, :, None, None], np.arange(f.covs.shape[2])[:, None],
                  t[:, None, None]]
    xy, heading, _ = engine.ctrl_pose()
    hd = heading[bi, ai]
    means = to_frame(means[:, None], xy[bi, ai][:, None], hd[:, None])[:, 0]
    c = np.cos(-hd)[:, None, None, None]
    s = np.sin(-hd)[:, None, None, None]
    var = rotate_covariance(covs[..., 0], covs[..., 1], covs[..., 2], c, s)
    sx = np.sqrt(np.maximum(var[..., 0], 1e-12))
    sy = np.sqrt(np.maximum(var[..., 2], 1e-12))
    rho = np.clip(var[..., 1] / (sx * sy), -0.999, 0.999)

    def served(rows: np.ndarray) -> np.ndarray:
        full = np.zeros(pmask.shape + rows.shape[2:], np.float32)
        full[bi, ai] = finite_observation(rows, row_mask)
        return full

    return served(means), served(np.stack([sx, sy, rho], -1))


@pytest.mark.parametrize("every", [1, 3])
def test_served_forecasts_equal_the_numpy_formulas(scenes, every):
    """The `prediction` means / covariances (one kernel) equal Forecaster.observe's numpy formulas before it, bit
    for bit, on steps that refresh and steps that serve older forecasts (the steps already past dropped)."""
    from mpp_env.envs.observation import nearest_agents
    from mpp_env.predictor import MultiPathPP, PredictorConfig

    cfg = dataclasses.replace(PredictorConfig.preset("small"), num_heads=1, num_anchors=6, aggregation="topk",
                              horizon=10)
    vec = mpp_env.make_vec(3, data=scenes, predictor=MultiPathPP(cfg).eval(), forecast_horizon=8,
                           forecast_every=every, max_agents=4)
    obs, _ = vec.reset(seed=1)
    rng = np.random.default_rng(1)
    served = 0
    for _ in range(25):
        obs, *_ = vec.step(rng.uniform(-1, 1, vec.action_space.shape))
        idx, mask = nearest_agents(vec.engine, vec.cfg.max_agents)
        want_means, want_covs = _served_numpy(vec.forecaster, vec.engine, idx, mask)
        got = vec.forecaster.observe(vec.engine, idx, mask)
        np.testing.assert_array_equal(got["means"], want_means)
        np.testing.assert_array_equal(got["covariances"], want_covs)
        served += int(got["mask"].sum())
    assert served > 0


@pytest.mark.parametrize("short", [False, True])
def test_stored_forecasts_equal_the_numpy_formulas(scenes, short):
    """Forecaster._store_forecasts (one kernel) writes the scene-frame tables its numpy formulas wrote (rotation and
    shift of the means, R Sigma R^T, a shorter model horizon's last step held), bit for bit."""
    import types

    import torch

    from mpp_env.envs.prediction import rotate_covariance
    from mpp_env.predictor import MultiPathPP, PredictorConfig

    cfg = dataclasses.replace(PredictorConfig.preset("small"), num_heads=1, num_anchors=6, aggregation="topk",
                              horizon=10)
    vec = mpp_env.make_vec(3, data=scenes, predictor=MultiPathPP(cfg).eval(), forecast_horizon=8, max_agents=4)
    vec.reset(seed=2)
    vec.step(np.zeros(vec.action_space.shape))
    f, st = vec.forecaster, vec.engine.state
    gen = torch.Generator().manual_seed(0)
    n, m, h = 7, f.means.shape[2], f.stored - 3 if short else f.stored + 2
    slot = np.array([0, 0, 1, 2, 2, 1, 0])
    agent = np.array([0, 1, 2, 1, 3, 0, 2])
    out = types.SimpleNamespace(means=torch.randn(n, m, h, 2, generator=gen) * 20,
                                sigma_x=torch.rand(n, m, h, generator=gen) * 3 + 0.1,
                                sigma_y=torch.rand(n, m, h, generator=gen) * 3 + 0.1,
                                rho=torch.rand(n, m, h, generator=gen) * 1.8 - 0.9,
                                log_probs=torch.log_softmax(torch.randn(n, m, generator=gen), -1))
    f._store_forecasts(st, slot, agent, out)
    # The numpy formulas _store_forecasts had.
    pos, hd = st.at("xy")[slot, agent], st.at("heading")[slot, agent]
    c, s = np.cos(hd)[:, None, None], np.sin(hd)[:, None, None]
    mu = out.means[:, :, : f.stored].double().numpy()
    means = np.stack([c * mu[..., 0] - s * mu[..., 1], s * mu[..., 0] + c * mu[..., 1]], -1) + pos[:, None, None]
    sx, sy = out.sigma_x[:, :, : f.stored].double().numpy(), out.sigma_y[:, :, : f.stored].double().numpy()
    rho = out.rho[:, :, : f.stored].double().numpy()
    cov = rotate_covariance(sx**2, rho * sx * sy, sy**2, np.cos(hd)[:, None, None], np.sin(hd)[:, None, None])
    if means.shape[2] < f.stored:
        pad = ((0, 0), (0, 0), (0, f.stored - means.shape[2]))
        means = np.pad(means, pad + ((0, 0),), mode="edge")
        cov = np.pad(cov, pad + ((0, 0),), mode="edge")
    np.testing.assert_array_equal(f.means[slot, agent], means)
    np.testing.assert_array_equal(f.covs[slot, agent], cov)
