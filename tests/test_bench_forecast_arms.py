"""mpp_env.bench.forecast_arms and the benchmark's forecast arms, training-seed groups and hierarchical
bootstrap: each arm's transform against an independent reading of its definition, open-loop action deltas,
the JSON keys, and the intervals."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from helpers import constant_motion_scenario

from mpp_env.bench import BenchConfig, parse_agent, run_benchmark
from mpp_env.bench.agents import AgentSpec, LoadedAgent
from mpp_env.bench.forecast_arms import (
    CV_SIGMA0,
    CV_SIGMA_GROWTH,
    ORACLE_SIGMA,
    ActionDeltaProbe,
    derangement,
    parse_arms,
    replace_forecasts,
)
from mpp_env.bench.runner import METRICS, evaluate_agent
from mpp_env.bench.stats import hierarchical_ci, paired_difference

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see tests/conftest.py
H = 20  # forecast horizon of the tiny predictor


@pytest.fixture(scope="module")
def predictor():
    import torch

    from mpp_env.predictor import MultiPathPP, PredictorConfig

    torch.manual_seed(0)
    cfg = dataclasses.replace(PredictorConfig.preset("small"), num_heads=1, num_anchors=6, aggregation="topk",
                              horizon=H)
    return MultiPathPP(cfg).eval()


@pytest.fixture(scope="module")
def scenes():
    """Two constant-motion scenes (three vehicles, exact constant velocity) under different ids."""
    sc = constant_motion_scenario()
    return [sc, dataclasses.replace(sc, scenario_id="constant-b", sdc_index=1)]


def _env(scenes, predictor, num_envs=2):
    from gymnasium.vector import AutoresetMode

    from mpp_env.envs.vector import make_vec

    return make_vec(num_envs, data=scenes, predictor=predictor, observation={"prediction": True},
                    forecast_horizon=H, autoreset_mode=AutoresetMode.DISABLED)


def _step(env, obs, info, steps):
    for _ in range(steps):
        obs, _, _, _, info = env.step(np.asarray(info["expert_action"], np.float32))
    return obs, info


@pytest.fixture(scope="module")
def stepped(scenes, predictor):
    """An env and its observation 5 expert steps into both scenes (log replay)."""
    env = _env(scenes, predictor)
    obs, info = env.reset(seed=0, options={"scenarios": [s.scenario_id for s in scenes]})
    obs, info = _step(env, obs, info, 5)
    yield env, obs, info
    env.close()


def test_parse_arms():
    assert parse_arms("intact") == ("intact",)
    assert parse_arms("cv, zeros,cv") == ("intact", "cv", "zeros")  # intact always first
    with pytest.raises(ValueError, match="unknown forecast arm"):
        parse_arms("intact,nope")


def test_zeros_arm_masks_everything_off(stepped):
    env, obs, _ = stepped
    assert obs["prediction"]["mask"].sum() > 0
    new = replace_forecasts("zeros", obs, env, np.random.default_rng(0))["prediction"]
    assert set(new) == set(obs["prediction"])
    for key, value in new.items():
        assert value.shape == obs["prediction"][key].shape and value.dtype == obs["prediction"][key].dtype
        assert not value.any(), key


def test_cv_arm_is_the_extrapolation_of_the_agent_rows(stepped):
    env, obs, _ = stepped
    pred = obs["prediction"]
    new = replace_forecasts("cv", obs, env, np.random.default_rng(0))
    assert new is not obs and new["agents"] is obs["agents"]
    cv = new["prediction"]
    mask = pred["mask"].astype(bool)
    np.testing.assert_array_equal(cv["mask"], pred["mask"])
    np.testing.assert_array_equal(cv["embedding"], pred["embedding"])
    t = 0.1 * np.arange(1, H + 1)
    a = obs["agents"]
    for b, k in zip(*np.nonzero(mask)):
        want = a[b, k, None, :2] + a[b, k, None, 4:6] * t[:, None]  # x + vx t, y + vy t
        for m in range(cv["means"].shape[2]):
            np.testing.assert_allclose(cv["means"][b, k, m], want, atol=1e-4)
        np.testing.assert_allclose(cv["covariances"][b, k, :, :, 0], np.broadcast_to(CV_SIGMA0 + CV_SIGMA_GROWTH * t,
                                                                                      (cv["means"].shape[2], H)))
        assert (cv["covariances"][b, k, :, :, 2] == 0).all()
        assert cv["probs"][b, k, 0] == 1 and cv["probs"][b, k, 1:].sum() == 0
    assert not cv["means"][~mask].any() and not cv["probs"][~mask].any()
    # The scene moves at exact constant velocity: the agents' cv paths are their logged futures (the oracle's).
    oracle = replace_forecasts("oracle", obs, env, np.random.default_rng(0))["prediction"]
    np.testing.assert_allclose(oracle["means"][mask], cv["means"][mask], atol=1e-3)


def test_oracle_arm_is_the_log_in_the_ego_frame(scenes, predictor):
    from mpp_env.envs.observation import nearest_agents

    sc = scenes[0]
    # Track 1 bends away (not constant velocity) and track 2 has no logged future after step 12.
    xy = sc.xy.copy()
    xy[1, 11:] += np.stack([np.zeros(30), 0.02 * np.arange(30) ** 2], -1)
    valid = sc.valid.copy()
    valid[2, 13:] = False
    zero = lambda arr: np.where(valid.reshape(valid.shape + (1,) * (arr.ndim - 2)), arr, 0)  # noqa: E731
    bent = dataclasses.replace(sc, scenario_id="bent", xy=zero(xy), valid=valid, heading=zero(sc.heading),
                               velocity=zero(sc.velocity), size=zero(sc.size)).validate()
    env = _env([bent], predictor, 1)
    obs, info = env.reset(seed=0, options={"scenarios": ["bent"]})
    obs, info = _step(env, obs, info, 2)  # step 12: track 2 is still valid now, never again
    e = env.engine
    step = int(e.state.step[0])
    assert step == 12
    oracle = replace_forecasts("oracle", obs, env, np.random.default_rng(0))["prediction"]
    idx, near = nearest_agents(e, obs["agents"].shape[1])
    origin, heading, _ = e.ctrl_pose()
    c, s = np.cos(heading[0, 0]), np.sin(heading[0, 0])
    rows = {int(idx[0, 0, j]): j for j in np.nonzero(near[0, 0])[0]}
    assert set(rows) == {1, 2}
    j1 = rows[1]
    steps = np.minimum(step + 1 + np.arange(H), sc.num_steps - 1)
    d = bent.xy[1, steps] - origin[0, 0]
    want = np.stack([c * d[:, 0] + s * d[:, 1], c * d[:, 1] - s * d[:, 0]], -1)
    assert oracle["mask"][0, j1] == 1
    np.testing.assert_allclose(oracle["means"][0, j1, 0], want, atol=1e-3)
    np.testing.assert_allclose(oracle["means"][0, j1, 1], want, atol=1e-3)  # other modes: copies
    assert oracle["probs"][0, j1].tolist()[:2] == [1.0, 0.0]
    np.testing.assert_allclose(oracle["covariances"][0, j1, :, :, :2], ORACLE_SIGMA)
    assert oracle["mask"][0, rows[2]] == 0 and not oracle["means"][0, rows[2]].any()  # no logged future
    np.testing.assert_array_equal(oracle["embedding"], obs["prediction"]["embedding"])
    # Near the log's end the last logged point is held.
    obs, info = _step(env, obs, info, 22)
    step = int(e.state.step[0])
    oracle = replace_forecasts("oracle", obs, env, np.random.default_rng(0))["prediction"]
    idx, near = nearest_agents(e, obs["agents"].shape[1])
    j1 = {int(idx[0, 0, j]): j for j in np.nonzero(near[0, 0])[0]}[1]
    past = sc.num_steps - 1 - step
    assert 0 < past < H
    held = oracle["means"][0, j1, 0, past - 1:]
    np.testing.assert_allclose(held, np.broadcast_to(held[0], held.shape))
    env.close()


def test_derangement_and_shuffled_arm(stepped):
    rng = np.random.default_rng(0)
    mask = np.array([[1, 1, 1, 0, 1], [1, 0, 0, 0, 0], [0, 0, 0, 0, 0], [1, 1, 0, 0, 0]], np.int8)
    for _ in range(20):
        src = derangement(mask, rng)
        for row, m in zip(src, mask.astype(bool)):
            assert sorted(row[m]) == sorted(np.nonzero(m)[0])  # a permutation of the valid slots
            assert (row[~m] == np.nonzero(~m)[0]).all()  # invalid slots untouched
            if m.sum() >= 2:
                assert (row[m] != np.nonzero(m)[0]).all()  # nobody keeps its own forecast
    env, obs, _ = stepped
    pred = obs["prediction"]
    a = replace_forecasts("shuffled", obs, env, np.random.default_rng(3))["prediction"]
    b = replace_forecasts("shuffled", obs, env, np.random.default_rng(3))["prediction"]
    np.testing.assert_array_equal(a["means"], b["means"])  # seeded
    np.testing.assert_array_equal(a["mask"], pred["mask"])
    np.testing.assert_array_equal(a["embedding"], pred["embedding"])
    for r in range(pred["mask"].shape[0]):
        valid = np.nonzero(pred["mask"][r])[0]
        assert len(valid) >= 2
        for key in ("means", "covariances", "probs"):
            before = sorted(pred[key][r, valid].reshape(len(valid), -1).tolist())
            after = sorted(a[key][r, valid].reshape(len(valid), -1).tolist())
            assert before == after, key  # the same forecasts ...
        for j in valid:  # ... each on another agent's row
            assert not np.allclose(a["means"][r, j], pred["means"][r, j])


def test_action_delta_is_zero_for_an_agent_that_ignores_forecasts(scenes, predictor):
    def expert(env, obs, info):
        assert "prediction" in obs
        return np.asarray(info["expert_action"], np.float32)

    agent = LoadedAgent(AgentSpec("ignores", "policy"), expert, uses_prediction=True)
    cfg = BenchConfig(data=scenes, holdout_fraction=0.0, scenarios=0, num_envs=2, predictor=predictor,
                      env_options={"forecast_horizon": H})
    probe = ActionDeltaProbe(expert, ("intact", "zeros", "cv", "shuffled", "oracle"))
    evaluate_agent(cfg, agent, scenes, probe)
    use = probe.result()
    assert set(use) == {"zeros", "cv", "shuffled", "oracle"}
    for u in use.values():
        assert u["action_delta"] == 0.0 and u["states"] == probe.count > 2 * 20


def _tiny_policy(path, scenes, use_prediction: bool, predictor=None, seed: int = 0):
    import torch

    from mpp_env.envs.vector import make_vec
    from policies import make_actor_critic, save_policy

    torch.manual_seed(seed)
    env = make_vec(1, data=scenes, predictor=predictor, observation={"prediction": use_prediction},
                   forecast_horizon=H)
    actor, critic = make_actor_critic(env.single_observation_space, env.single_action_space, kind="set",
                                      use_prediction=use_prediction, width=16, num_blocks=1)
    env.close()
    return save_policy(path, actor, critic)


def test_benchmark_forecast_arms_groups_and_json(scenes, predictor, tmp_path):
    from mpp_env.bench.report import forecast_arms_table, markdown_table, strata_table, summary

    aware = [_tiny_policy(tmp_path / f"aware{i}.pt", scenes, True, predictor, seed=i) for i in range(2)]
    blind = _tiny_policy(tmp_path / "blind.pt", scenes, False)
    specs = [parse_agent(s) for s in ("expert", f"policy={aware[0]},{aware[1]}", f"policy_blind={blind}")]
    assert specs[1].training_seeds == 2 and specs[2].training_seeds == 1
    cfg = BenchConfig(data=scenes, holdout_fraction=0.0, scenarios=0, num_envs=2, predictor=predictor,
                      env_options={"forecast_horizon": H}, forecasts=("intact", "zeros", "cv", "shuffled", "oracle"))
    result = run_benchmark(cfg, specs, log=lambda text: None)
    arms = ["policy[zeros]", "policy[cv]", "policy[shuffled]", "policy[oracle]"]
    assert set(result.agents) == {"expert", "policy", "policy_blind", *arms}  # only forecast readers get arms
    assert result.agents["policy"].values["return"].shape == (2, 2, 1)  # [training seeds, scenarios, seeds]
    assert result.agents["policy_blind"].values["return"].shape == (2, 1)
    stats = summary(result)
    assert stats["agents"]["policy"]["n"] == {"scenes": 2, "seeds": 1, "training_seeds": 2}
    assert stats["agents"]["expert"]["n"] == {"scenes": 2, "seeds": 1, "training_seeds": 1}
    assert set(stats["paired"]) == {"policy-policy_blind"} | {f"policy-{a}" for a in arms}
    assert stats["paired"]["policy-policy_blind"]["n"]["training_seeds"] == [2, 1]
    assert stats["paired"]["policy-policy[cv]"]["n"]["training_seeds"] == 2
    assert set(stats["paired"]["policy-policy[zeros]"]) == set(METRICS) | {"n"}
    use = stats["forecast_use"]["policy"]
    assert set(use) == {"zeros", "cv", "shuffled", "oracle"}
    assert use["zeros"]["action_delta"] > 0  # an untrained aware policy does react to its inputs
    assert all(len(u["action_delta_per_dim"]) == 2 for u in use.values())
    assert set(stats["strata"]) == {"kind=test", "interactive=yes"} or set(stats["strata"]) == {"kind=test",
                                                                                                 "interactive=no"}
    block = stats["strata"]["kind=test"]
    assert block["scenes"] == 2 and set(block) >= {"policy", "policy[cv]", "expert", "paired"}
    assert set(block["policy"]["collision_rate"]) == {"mean", "ci"}
    assert "| policy[cv] |" in markdown_table(stats) and "2x1x2" in markdown_table(stats)
    assert "| policy | oracle |" in forecast_arms_table(stats)
    assert "| kind=test | 2 | expert |" in strata_table(stats)


# ---- hierarchical bootstrap ------------------------------------------------------------------------
def test_hierarchical_interval_covers_training_seeds():
    rng = np.random.default_rng(0)
    scene = rng.normal(0.0, 1.0, 200)
    # Three training seeds that disagree by a lot, on top of the same per-scene values.
    a = scene[None] + np.array([-1.0, 0.0, 1.5])[:, None] + rng.normal(0, 0.1, (3, 200))
    b = scene + rng.normal(0, 0.1, 200)
    flat = paired_difference(a.mean(0), b)  # scene-only: treats the seed average as exact
    hier = paired_difference(a, b)
    assert hier["mean"] == pytest.approx(flat["mean"])
    assert hier["ci"][1] - hier["ci"][0] > 3 * (flat["ci"][1] - flat["ci"][0])
    assert hier["ci"][0] <= hier["mean"] <= hier["ci"][1]
    m, lo, hi = hierarchical_ci(a)
    _, lo1, hi1 = hierarchical_ci(a.mean(0))
    assert m == pytest.approx(a.mean()) and hi - lo > 2 * (hi1 - lo1)
    # Training seeds that agree: the hierarchical interval is about the scene-only one.
    same = scene[None] + rng.normal(0, 0.01, (3, 200))
    h, f = paired_difference(same, b), paired_difference(same.mean(0), b)
    assert (h["ci"][1] - h["ci"][0]) < 1.3 * (f["ci"][1] - f["ci"][0])
    # Single checkpoints: exactly the scene-only bootstrap.
    assert paired_difference(b[None] + 1, b[None]) == paired_difference(b + 1, b)
    assert hierarchical_ci(b[None]) == hierarchical_ci(b)
    # Groups of the same size pair by position: a constant per-checkpoint offset shared by both cancels.
    offsets = np.array([-3.0, 0.0, 3.0])[:, None]
    paired = paired_difference(scene[None] + offsets + 0.5, scene[None] + offsets)
    assert paired["ci"] == pytest.approx([0.5, 0.5])
    unpaired = paired_difference(scene[None] + offsets + 0.5, scene[None] + offsets[:2])
    assert unpaired["ci"][1] - unpaired["ci"][0] > 1.0
