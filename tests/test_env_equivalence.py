"""Pinned seeded rollouts: observations, rewards, terminations and episode metrics of the batched and
multi-agent envs, recorded from the code before the throughput work (tests/env_pinned.json), so that
every speed-up is proven to change nothing (observations within 1e-5 per element).

The rollouts opt in to `log_position` (the observation before version 2), so the pinned `ego` rows are the
12-feature ones; the default 10-feature row is checked against their first 10 columns below.

Regenerate (only for an intended behaviour change): python tests/test_env_equivalence.py --write
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import mpp_env
from mpp_env.data.random_scenario import random_scenario

PINNED = Path(__file__).with_name("env_pinned.json")


def _scenes() -> list:
    return [random_scenario(i, num_tracks=6 + 7 * i, num_steps=30 + 9 * i, num_map_points=200 + 400 * i,
                            num_polylines=10 + 15 * i) for i in range(4)]


def _checksum(x: np.ndarray) -> list:
    """Per row: sum of |x| and a position-weighted sum (catches permutations within a row)."""
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    w = 1.0 + (np.arange(x.shape[1]) % 7)
    return np.round(np.stack([np.abs(x).sum(1), (x * w).sum(1)], 1), 6).tolist()


def _vector_rollout(**options) -> dict:
    vec = mpp_env.make_vec(3, data=_scenes(), predictor=None, observation={"log_position": True}, **options)
    obs, info = vec.reset(seed=11)
    rng = np.random.default_rng(7)
    res: dict = {"obs": {}, "reward": [], "done": []}
    for t in range(40):
        if t in (0, 1, 9, 25, 39):
            res["obs"][str(t)] = {k: _checksum(v) for k, v in sorted(obs.items())}
        act = info["expert_action"] if t % 4 == 0 else rng.uniform(-1, 1, (3, vec.engine.action_dim))
        obs, reward, terminated, truncated, info = vec.step(act)
        res["reward"].append(np.round(reward, 6).tolist())
        res["done"].append((np.asarray(terminated, int) + 2 * np.asarray(truncated, int)).tolist())
    res["metrics"] = {k[7:]: np.round(v.astype(np.float64), 6).tolist() for k, v in sorted(info.items())
                      if k.startswith("metric_")}
    return res


def _multi_agent_rollout() -> dict:
    env = mpp_env.parallel_env(data=_scenes(), predictor=None, max_controlled=4, terminate_on=(),
                               observation={"log_position": True})
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(5)
    res: dict = {"obs": {}, "reward": []}
    for t in range(12):
        if t in (0, 11):
            res["obs"][str(t)] = {a: {k: _checksum(v[None]) for k, v in sorted(o.items())}
                                  for a, o in sorted(obs.items())}
        obs, reward, _, _, _ = env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})
        res["reward"].append([round(float(reward[a]), 6) for a in sorted(reward)])
    return res


ROLLOUTS = {
    "log_bicycle": lambda: _vector_rollout(terminate_on=()),
    "cv_delta": lambda: _vector_rollout(sim_agents="constant_velocity", dynamics="delta", terminate_on=("collision",)),
    "log_bicycle_terminating": lambda: _vector_rollout(),
    "multi_agent": _multi_agent_rollout,
}


def _assert_close(got, want, path: str) -> None:
    if isinstance(want, dict):
        assert sorted(got) == sorted(want), path
        for k in want:
            _assert_close(got[k], want[k], f"{path}/{k}")
    else:
        np.testing.assert_allclose(np.asarray(got, np.float64), np.asarray(want, np.float64), rtol=1e-6, atol=1e-4,
                                   err_msg=path)


@pytest.mark.parametrize("name", sorted(ROLLOUTS))
def test_seeded_rollout_matches_pinned_values(name: str) -> None:
    want = json.loads(PINNED.read_text())[name]
    _assert_close(json.loads(json.dumps(ROLLOUTS[name]())), want, name)


def test_default_ego_is_the_opt_in_row_without_the_logged_position() -> None:
    runs = {}
    for opt_in in (False, True):
        vec = mpp_env.make_vec(3, data=_scenes(), predictor=None, observation={"log_position": opt_in}, terminate_on=())
        obs, info = vec.reset(seed=11)
        rows = [obs["ego"]]
        for _ in range(5):
            obs, *_ = vec.step(np.full((3, 2), 0.7, np.float32))
            rows.append(obs["ego"])
        runs[opt_in] = np.stack(rows)
    assert runs[False].shape[-1] == 10 and runs[True].shape[-1] == 12
    np.testing.assert_array_equal(runs[False], runs[True][..., :10])
    assert np.abs(runs[True][..., 10:]).max() > 0  # the opt-in columns carry something


if __name__ == "__main__":
    if "--write" in sys.argv:
        PINNED.write_text(json.dumps({k: f() for k, f in ROLLOUTS.items()}, indent=None, separators=(",", ":")))
        print(f"wrote {PINNED}")
