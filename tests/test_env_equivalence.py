"""Pinned seeded rollouts: observations, rewards, terminations and episode metrics of the batched and
multi-agent envs, every element (tests/env_pinned.npz), so that every speed-up is proven to change nothing:
each element within 1e-5 (absolute) of the pinned value.

History: first pinned as row checksums before the throughput work; re-recorded element by element on
8b86315 after that checksum pin still held, so the elements equal the pre-throughput code's to its 1e-4.

The rollouts opt in to `log_position` (the observation before version 2), so the pinned `ego` rows are the
12-feature ones; the default 10-feature row is checked against their first 10 columns below.

Regenerate (only for an intended behaviour change): python tests/test_env_equivalence.py --write
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import mpp_env
from mpp_env.data.random_scenario import random_scenario

PINNED = Path(__file__).with_name("env_pinned.npz")


def _scenes() -> list:
    return [random_scenario(i, num_tracks=6 + 7 * i, num_steps=30 + 9 * i, num_map_points=200 + 400 * i,
                            num_polylines=10 + 15 * i) for i in range(4)]


def _vector_rollout(**options) -> dict:
    vec = mpp_env.make_vec(3, data=_scenes(), predictor=None, observation={"log_position": True}, **options)
    obs, info = vec.reset(seed=11)
    rng = np.random.default_rng(7)
    res: dict = {"obs": {}, "reward": [], "done": []}
    for t in range(40):
        if t in (0, 1, 9, 25, 39):
            res["obs"][str(t)] = {k: np.array(v) for k, v in sorted(obs.items())}
        act = info["expert_action"] if t % 4 == 0 else rng.uniform(-1, 1, (3, vec.engine.action_dim))
        obs, reward, terminated, truncated, info = vec.step(act)
        res["reward"].append(np.asarray(reward, np.float64))
        res["done"].append(np.asarray(terminated, int) + 2 * np.asarray(truncated, int))
    res["reward"], res["done"] = np.stack(res["reward"]), np.stack(res["done"])
    res["metrics"] = {k[7:]: np.asarray(v, np.float64) for k, v in sorted(info.items()) if k.startswith("metric_")}
    return res


def _multi_agent_rollout() -> dict:
    env = mpp_env.parallel_env(data=_scenes(), predictor=None, max_controlled=4, terminate_on=(),
                               observation={"log_position": True})
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(5)
    res: dict = {"obs": {}, "reward": []}
    for t in range(12):
        if t in (0, 11):
            res["obs"][str(t)] = {a: {k: np.array(v) for k, v in sorted(o.items())} for a, o in sorted(obs.items())}
        obs, reward, _, _, _ = env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})
        res["reward"].append(np.array([reward[a] for a in sorted(reward)], np.float64))
    res["reward"] = np.concatenate(res["reward"])  # agents drop out, so rows differ in length
    return res


ROLLOUTS = {
    "log_bicycle": lambda: _vector_rollout(terminate_on=()),
    "cv_delta": lambda: _vector_rollout(sim_agents="constant_velocity", dynamics="delta", terminate_on=("collision",)),
    "log_bicycle_terminating": lambda: _vector_rollout(),
    "multi_agent": _multi_agent_rollout,
}


def _flatten(tree, prefix: str = "") -> dict[str, np.ndarray]:
    """{"a/b/c": array} from nested dicts of arrays (the npz keys)."""
    if isinstance(tree, dict):
        out: dict[str, np.ndarray] = {}
        for k, v in tree.items():
            out.update(_flatten(v, f"{prefix}/{k}" if prefix else str(k)))
        return out
    return {prefix: np.asarray(tree)}


@pytest.fixture(scope="module")
def pinned() -> dict[str, np.ndarray]:
    with np.load(PINNED) as f:
        return {k: f[k] for k in f.files}


@pytest.mark.parametrize("name", sorted(ROLLOUTS))
def test_seeded_rollout_matches_pinned_values(name: str, pinned) -> None:
    got = _flatten(ROLLOUTS[name](), name)
    want = {k: v for k, v in pinned.items() if k.split("/", 1)[0] == name}
    assert sorted(got) == sorted(want)
    for key, value in want.items():
        assert got[key].shape == value.shape, key
        np.testing.assert_allclose(got[key].astype(np.float64), value.astype(np.float64), rtol=0, atol=1e-5,
                                   err_msg=key)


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
        flat = {}
        for name, rollout in ROLLOUTS.items():
            flat.update(_flatten(rollout(), name))
        np.savez_compressed(PINNED, **flat)
        print(f"wrote {PINNED}")
