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
