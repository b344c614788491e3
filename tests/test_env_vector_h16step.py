"""The vector env keeps the scenarios it read from a store (a store read decompresses every array): the same
rollout as re-reading them, and the kept arrays stay within their byte bound."""

from __future__ import annotations

import numpy as np

import mpp_env


def _rollout(cache_bytes: int) -> tuple[list, object]:
    env = mpp_env.make_vec(4, data="default", predictor=None)
    env.scenario_cache_bytes = cache_bytes
    obs, info = env.reset(seed=3)
    rng = np.random.default_rng(0)
    out = [obs]
    for _ in range(40):
        obs, reward, term, trunc, info = env.step(rng.uniform(-1, 1, env.action_space.shape))
        out.append((obs, reward, term, trunc, info["scenario_index"]))
    return out, env


def _equal(a, b) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _equal(a[k], b[k])
    elif isinstance(a, tuple | list):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _equal(x, y)
    else:
        np.testing.assert_array_equal(a, b)


def test_kept_scenarios_give_the_rollout_of_reading_them_again():
    kept, env = _rollout(256 * 2**20)
    reread, small = _rollout(0)  # at most the last scenario kept
    assert len(env._scenes) > 8 and len(small._scenes) == 1
    _equal(kept, reread)


def test_kept_scenarios_stay_within_their_bytes():
    _, env = _rollout(3 * 2**20)
    sizes = [size for _, size in env._scenes.values()]
    assert env._scene_bytes == sum(sizes) <= 3 * 2**20
    assert 1 < len(sizes) < len(env.source)
    again = env._scenario(next(reversed(env._scenes)))  # a kept one: the same object, no store read
    assert again is env._scenes[next(reversed(env._scenes))][0]
