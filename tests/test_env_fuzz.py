"""Fuzz: random actions through scenes of every source (real logs, synthetic, random, degenerate) for
thousands of steps; no NaN, inf or exception anywhere in observations, rewards or infos."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

import mpp_env
from mpp_env.data.enums import ObjectType, PolylineType
from mpp_env.data.random_scenario import random_scenario

REAL = {"womd": "womd", "av2": "av2", "gpudrive": "gpudrive", "scenarionet": "scenarionet",
        "interaction": "interaction"}


def degenerate_scenes() -> list:
    """Scenes that break naive code: no map, one agent, zero sizes, huge offsets, stationary agents."""
    base = random_scenario(0, num_tracks=6, num_steps=25, num_map_points=40, num_polylines=4)
    no_map = base.replace(scenario_id="no-map", points=np.zeros((0, 3)), polyline_start=np.zeros(0),
                          polyline_length=np.zeros(0), polyline_type=np.zeros(0), polyline_id=np.zeros(0),
                          speed_limit=np.zeros(0), lane_edges=np.zeros((0, 3)), signal_lane=np.zeros(0),
                          signal_state=np.zeros((25, 0)), signal_stop_point=np.zeros((0, 3)),
                          signal_valid=np.zeros((25, 0), bool))
    alone = random_scenario(1, num_tracks=1, num_steps=20, num_map_points=10, num_polylines=10, num_signals=0)
    zero = base.replace(scenario_id="zero-size", size=np.zeros_like(base.size))
    stopped = base.replace(scenario_id="stopped", xy=np.repeat(base.xy[:, :1], 25, 1),
                           velocity=np.zeros_like(base.velocity), valid=np.ones_like(base.valid))
    far = base.replace(scenario_id="far", xy=base.xy + 5000.0, points=base.points + np.float32(-5000.0))
    points = base.replace(scenario_id="points", polyline_length=np.ones(4), polyline_start=np.arange(4) * 10,
                          polyline_type=np.full(4, int(PolylineType.STOP_SIGN)))
    peds = base.replace(scenario_id="pedestrians", object_type=np.full(6, int(ObjectType.PEDESTRIAN)))
    return [s.validate() for s in (no_map, alone, zero, stopped, far, points, peds)]


@pytest.fixture(scope="module")
def sources(real_data: Path) -> dict[str, list]:
    from mpp_env.data.formats import read
    from mpp_env.data.synthetic import simulate_scene

    out = {fmt: list(itertools.islice(read(real_data / folder, format=fmt), 3)) for fmt, folder in REAL.items()}
    out["highway-env"] = [simulate_scene("merge", 0)]
    out["random"] = [random_scenario(i, num_tracks=40, num_map_points=3000, num_polylines=80) for i in range(2)]
    out["degenerate"] = degenerate_scenes()
    return out


def check_finite(tree, where: str) -> None:
    if isinstance(tree, dict):
        for k, v in tree.items():
            check_finite(v, f"{where}/{k}")
    elif isinstance(tree, np.ndarray) and tree.dtype.kind in "fiub":
        assert np.isfinite(tree).all(), where


def test_every_source_present(sources):
    assert all(sources[fmt] for fmt in REAL), {k: len(v) for k, v in sources.items()}


@pytest.mark.parametrize("dynamics,sim_agents",
                         [("bicycle", "log"), ("delta", "idm"), ("bicycle", "constant_velocity")])
def test_random_actions_every_source(sources, dynamics, sim_agents):
    scenes = [s for group in sources.values() for s in group]
    vec = mpp_env.make_vec(8, data=scenes, predictor=None, dynamics=dynamics, sim_agents=sim_agents,
                           max_agents=6, max_road_segments=24)
    rng = np.random.default_rng(0)
    obs, info = vec.reset(seed=0)
    steps = 0
    for _ in range(130):
        # Mostly uniform actions, sometimes saturated or wildly out of range (the env clips them).
        actions = rng.uniform(-1, 1, vec.action_space.shape) * rng.choice([1.0, 1.0, 5.0, 1e6])
        obs, reward, term, trunc, info = vec.step(actions)
        check_finite(obs, "obs")
        check_finite(info, "info")
        assert np.isfinite(reward).all()
        assert vec.observation_space.contains(obs)
        steps += vec.num_envs
    assert steps >= 1000


def test_every_scene_replays_in_the_single_env(sources):
    env = mpp_env.envs.MPPReplay(data=[s for g in sources.values() for s in g], predictor=None, terminate_on=())
    for sid in env.source.ids:
        obs, info = env.reset(options={"scenario": sid})
        for _ in range(5):
            obs, reward, term, trunc, info = env.step(env.action_space.sample())
            check_finite(obs, sid)
            assert np.isfinite(reward)
            if term or trunc:
                break
