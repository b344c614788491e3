"""Dynamics: forward/inverse round trips, and expert actions that replay the logged sdc trajectory."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mpp_env.data.random_scenario import random_scenario
from mpp_env.data.scenario import Scenario
from mpp_env.envs.batch import choose_controlled
from mpp_env.sim.dynamics import (
    AgentPose,
    BicycleModel,
    DeltaModel,
    expert_action,
    expert_actions,
    make_dynamics,
    next_valid_indices,
    valid_index,
)

# format -> folder under the real-data root
REAL_SOURCES = {
    "womd": "womd",
    "av2": "av2",
    "gpudrive": "gpudrive",
    "scenarionet": "scenarionet",
    "interaction": "interaction",
}


def _random_pose(rng: np.random.Generator, n: int) -> AgentPose:
    return AgentPose(rng.uniform(-50, 50, n), rng.uniform(-50, 50, n), rng.uniform(-np.pi, np.pi, n),
                     rng.uniform(-2, 20, n))


@pytest.mark.parametrize("model", [BicycleModel(), DeltaModel()])
def test_forward_inverse_round_trip(model):
    rng = np.random.default_rng(0)
    pose = _random_pose(rng, 256)
    action = rng.uniform(-1, 1, (256, len(model.action_names)))
    nxt = model.step(pose, action)
    back = model.inverse(pose, nxt)
    # Bicycle: travelled distances near zero leave curvature unobservable; compare where it is defined.
    moving = np.abs(pose.speed * model.dt + 0.5 * back[:, 0] * model.dt**2 * 6.0) > 1e-2
    if isinstance(model, BicycleModel):
        np.testing.assert_allclose(back[:, 0], action[:, 0], atol=1e-9)
        np.testing.assert_allclose(back[moving, 1], action[moving, 1], atol=1e-6)
    else:
        np.testing.assert_allclose(back, action, atol=1e-9)
    again = model.step(pose, back)
    np.testing.assert_allclose(again.xy, nxt.xy, atol=1e-6)


def test_actions_are_clipped_to_limits():
    model = BicycleModel()
    pose = AgentPose(np.zeros(1), np.zeros(1), np.zeros(1), np.full(1, 10.0))
    fast = model.step(pose, np.array([[5.0, 0.0]]))
    assert fast.speed[0] == pytest.approx(10.0 + model.max_accel * model.dt)
    assert make_dynamics("delta").max_step > 0
    with pytest.raises(ValueError, match="unknown dynamics"):
        make_dynamics("teleport")


def _sdc_replay_error(sc: Scenario, model=None) -> float:
    """Mean distance over the episode between the log and the replayed expert actions of the controlled agent."""
    model = model or BicycleModel(dt=sc.dt)
    i = int(choose_controlled(sc, "sdc", np.random.default_rng(0))[0])
    t0 = sc.current_index
    actions, positions = expert_actions(model, sc.xy[i], sc.heading[i], sc.velocity[i], sc.valid[i], t0)
    assert np.all(np.abs(actions) <= 1.0)
    # Replaying the actions from the logged start state reproduces the positions expert_actions reports.
    from mpp_env.sim.dynamics import pose_from_log

    pose = pose_from_log(sc.xy[i, t0], sc.heading[i, t0], sc.velocity[i, t0])
    replay = [pose.xy]
    for a in actions:
        pose = model.step(pose, a)
        replay.append(pose.xy)
    np.testing.assert_allclose(np.stack(replay), positions, atol=1e-9)
    valid = sc.valid[i, t0:]
    err = np.linalg.norm(positions - sc.xy[i, t0:], axis=-1)
    return float(err[valid].mean())


def test_expert_replay_random_scenarios():
    for seed in range(5):
        sc = random_scenario(seed, num_tracks=10, num_map_points=50, num_polylines=5)
        assert _sdc_replay_error(sc) < 0.05
        assert _sdc_replay_error(sc, DeltaModel(dt=sc.dt)) < 0.05


def test_expert_replay_synthetic_default():
    from mpp_env.data.store import ScenarioStore

    scenarios = list(ScenarioStore("default"))  # the embedded dataset ships: its absence is a failure
    assert scenarios
    # Every scene's sdc at once: expert_actions is vectorised over leading axes (scenes of one length).
    groups: dict[tuple, list[Scenario]] = {}
    for sc in scenarios:
        groups.setdefault((sc.num_steps, sc.current_index, sc.dt), []).append(sc)
    for (_, t0, dt), group in groups.items():
        idx = [int(choose_controlled(sc, "sdc", np.random.default_rng(0))[0]) for sc in group]
        track = {name: np.stack([getattr(sc, name)[i] for sc, i in zip(group, idx)])
                 for name in ("xy", "heading", "velocity", "valid")}
        _, positions = expert_actions(BicycleModel(dt=dt), track["xy"], track["heading"], track["velocity"],
                                      track["valid"], t0)
        valid = track["valid"][:, t0:]
        err = np.linalg.norm(positions - track["xy"][:, t0:], axis=-1)
        per_scene = (err * valid).sum(1) / np.maximum(valid.sum(1), 1)
        assert per_scene.max() < 0.5, dict(zip([sc.scenario_id for sc in group], per_scene.round(3)))


@pytest.mark.parametrize("fmt", sorted(REAL_SOURCES))
def test_expert_replay_real_data(real_data: Path, fmt: str):
    from mpp_env.data.formats import read

    scenarios = list(read(real_data / REAL_SOURCES[fmt], format=fmt))
    assert scenarios, f"no {fmt} scenarios under {real_data / REAL_SOURCES[fmt]}"
    errors = np.array([_sdc_replay_error(sc) for sc in scenarios])
    assert errors.max() < 0.5, f"{fmt}: mean replay error per scenario {errors}"


def test_valid_index_and_precomputed_expert_action():
    """valid_index: next valid step at or after each step (T where none) and the last valid step; passing it to
    expert_action (as the env does, once per episode) changes nothing."""
    valid = np.array([[False, True, False, False, True, False], [False] * 6])
    first, last = valid_index(valid)
    assert first.tolist() == [[1, 1, 4, 4, 4, 6], [6] * 6] and last.tolist() == [4, 0]
    assert [j.tolist() for j in next_valid_indices(valid, 1)] == [[4, 0], [4, 0]]
    rng = np.random.default_rng(0)
    xy = np.cumsum(rng.normal(1, 0.3, (5, 20, 2)), 1)
    heading = np.arctan2(np.gradient(xy[..., 1], axis=1), np.gradient(xy[..., 0], axis=1))
    ok = rng.random((5, 20)) > 0.3
    pose = AgentPose(xy[:, 3, 0] + 0.2, xy[:, 3, 1], heading[:, 3], np.full(5, 8.0))
    for model in (BicycleModel(), DeltaModel()):
        for step in (3, 18):
            want = expert_action(model, pose, xy, heading, ok, step)
            got = expert_action(model, pose, xy, heading, ok, step, index=valid_index(ok))
            assert np.array_equal(want, got)
