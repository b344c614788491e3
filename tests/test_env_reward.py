"""mpp_env/envs/reward.py: the reward's terms from the engine's per-step measures, their clips, and the sum."""

import numpy as np
import pytest

from mpp_env.envs import config, reward


def _measures():
    active = np.array([[True, True, True, False]])
    return dict(progress=np.array([[25.0, -0.5, np.nan, 3.0]]), collision=np.array([[True, False, False, True]]),
                offroad=np.array([[False, True, False, True]]), log_divergence=np.array([[150.0, 2.0, 0.0, 1.0]]),
                jerk=np.array([[-80.0, 3.0, 10.0, 9.0]]), goal_first=np.array([[False, False, True, True]]),
                active=active)


def test_terms_are_clipped_and_zero_for_inactive_agents_and_nan():
    terms = reward.reward_terms(**_measures())
    assert list(terms) == list(reward.REWARD_TERMS)
    np.testing.assert_array_equal(terms["progress"], [[10.0, -0.5, 0.0, 0.0]])
    np.testing.assert_array_equal(terms["collision"], [[1.0, 0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(terms["offroad"], [[0.0, 1.0, 0.0, 0.0]])
    np.testing.assert_array_equal(terms["log_divergence"], [[100.0, 2.0, 0.0, 0.0]])
    np.testing.assert_array_equal(terms["comfort"], [[50.0, 3.0, 10.0, 0.0]])
    np.testing.assert_array_equal(terms["goal"], [[0.0, 0.0, 1.0, 0.0]])


def test_total_is_the_weighted_sum_in_term_order():
    terms = reward.reward_terms(**_measures())
    weights = reward.DEFAULT_REWARD
    want = sum(weights[k] * terms[k] for k in reward.REWARD_TERMS)
    np.testing.assert_allclose(reward.total_reward(terms, weights), want, rtol=0, atol=1e-12)
    assert reward.total_reward(terms, dict.fromkeys(reward.REWARD_TERMS, 0.0)).tolist() == [[0.0] * 4]


def test_the_env_config_uses_these_terms_and_weights():
    assert config.EnvConfig().reward_weights == reward.DEFAULT_REWARD
    assert config.EnvConfig(reward={"goal": 1.0}).reward_weights["goal"] == 1.0
    with pytest.raises(ValueError, match="unknown reward terms"):
        config.EnvConfig(reward={"speed": 1.0})


def test_the_env_reports_the_terms_it_sums():
    """MPPReplay's info terms are this module's, and the reward is their weighted sum."""
    import gymnasium as gym

    import mpp_env  # noqa: F401  (registers the env)

    env = gym.make("MPPReplay-v0", predictor=None, observation={"prediction": False}, reward={"log_divergence": -1.0})
    env.reset(seed=0)
    for _ in range(5):
        _, r, term, trunc, info = env.step(np.array([1.0, 0.0], np.float32))
        weights = env.unwrapped.cfg.reward_weights
        assert r == pytest.approx(sum(weights[k] * float(np.asarray(info["terms"][k]).ravel()[0])
                                      for k in reward.REWARD_TERMS), abs=1e-9)
        if term or trunc:
            break


def test_the_engine_kernel_gives_the_numpy_terms_and_sum_bit_for_bit():
    """kernels.reward_rows (what the engine runs) against reward_terms + total_reward on random measures with NaN,
    infinities, inactive agents, the ttc flag and random weights."""
    from mpp_env.envs import kernels

    rng = np.random.default_rng(3)
    b, a = 7, 5
    values = rng.normal(0, 60, (6, b, a))
    values[rng.random(values.shape) < 0.1] = np.nan
    values[rng.random(values.shape) < 0.05] = np.inf
    values[rng.random(values.shape) < 0.05] = -np.inf
    flags = rng.random((5, b, a)) < 0.4
    active = rng.random((b, a)) < 0.7
    near = rng.random((b, a)) < 0.3
    clips = np.array([reward.TERM_CLIPS[k] for k in ("progress", "log_divergence", "comfort")])
    for trial in range(3):
        weights = dict(zip(reward.REWARD_TERMS, rng.normal(0, 3, len(reward.REWARD_TERMS)).tolist()))
        if trial == 0:
            weights = reward.DEFAULT_REWARD
        want = reward.reward_terms(progress=values[5], collision=flags[0], offroad=flags[1],
                                   log_divergence=values[1], jerk=values[2], goal_first=flags[4], active=active,
                                   near_collision=near)
        terms, total = np.empty((7, b, a)), np.empty((b, a))
        kernels.reward_rows(values, flags, active, near, clips,
                            np.array([weights[k] for k in reward.REWARD_TERMS]), terms, total)
        for i, name in enumerate(reward.REWARD_TERMS):
            np.testing.assert_array_equal(terms[i], want[name], err_msg=name)
        assert np.array_equal(total, reward.total_reward(want, weights)), trial
