"""The batched multi-agent env (mpp_env.make_multi_agent_vec): per scene the parallel env's episodes, [B, A] arrays
with an agent mask, per-scene autoreset, forecasts in one predictor call, determinism, a fuzz, the TorchRL face."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import tiny_predictor
from test_env_fuzz import check_finite, degenerate_scenes

import mpp_env
from mpp_env.data.synthetic import KINDS, simulate_scene

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see tests/conftest.py
BLIND = {"predictor": None}


@pytest.fixture(scope="module")
def scenes():
    """Recorded highway-env scenes (4 kinds): many vehicles, some collide or leave the road under random actions."""
    return [simulate_scene(KINDS[i % len(KINDS)], i) for i in range(4)]


@pytest.fixture(scope="module")
def model():
    return tiny_predictor(horizon=10)


def action_sequence(steps: int, b: int, a: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (steps, b, a, 2)) * np.array([0.6, 0.3])


def rollout(env, actions: np.ndarray, seed: int | None = 0, options=None) -> list:
    """(obs, reward, terminated, truncated, info) of each step after a reset."""
    out = [env.reset(seed=seed, options=options)]
    for act in actions:
        out.append(env.step(act))
    return out


def test_each_scene_replays_the_parallel_env_exactly(scenes):
    """B scenes in one engine step give, per scene, the PettingZoo env's observations, rewards and dones."""
    a = 6
    ids = [sc.scenario_id for sc in scenes]
    env = mpp_env.make_multi_agent_vec(len(scenes), a, data=scenes, autoreset_mode="disabled",
                                       terminate_on=("collision", "offroad"), **BLIND)
    steps = 50
    actions = action_sequence(steps, len(scenes), a)
    obs, info = env.reset(options={"scenarios": ids})
    history = [(obs, None, None, None, info)]
    for act in actions:
        history.append(env.step(act))
    finished = 0
    for b, sid in enumerate(ids):
        pz = mpp_env.parallel_env(data=scenes, max_controlled=a, terminate_on=("collision", "offroad"), **BLIND)
        pz_obs, pz_info = pz.reset(options={"scenario": sid})
        agents = list(pz.agents)
        assert info["mask"][b].sum() == len(agents) and info["mask"][b, : len(agents)].all()
        assert [pz_info[n]["agent_index"] for n in agents] == info["agent_index"][b, : len(agents)].tolist()
        for t in range(steps):
            if not pz.agents:
                finished += 1
                assert history[t][4]["scene_done"][b] and not history[t][4]["mask"][b].any()
                break
            live = [int(n.split("_")[1]) for n in pz.agents]
            assert history[t][4]["mask"][b].nonzero()[0].tolist() == live
            for n, i in zip(pz.agents, live):
                for key in pz_obs[n]:
                    np.testing.assert_array_equal(history[t][0][key][b, i], pz_obs[n][key], err_msg=f"{sid} {t} {key}")
            pz_obs, rew, term, trunc, _ = pz.step({n: actions[t, b, i] for n, i in zip(pz.agents, live)})
            _, reward, terminated, truncated, _ = history[t + 1]
            stepped = [int(n.split("_")[1]) for n in rew]
            for n, i in zip(rew, stepped):
                assert reward[b, i] == np.float32(rew[n])
                assert terminated[b, i] == term[n] and truncated[b, i] == trunc[n]
            dead = np.setdiff1d(np.arange(a), stepped)
            assert not reward[b, dead].any() and not terminated[b, dead].any() and not truncated[b, dead].any()
    assert finished >= 1  # some scene ended inside the window (its vehicles all done)


def test_autoreset_per_scene(scenes):
    env = mpp_env.make_multi_agent_vec(3, 8, data=scenes, **BLIND)
    obs, info = env.reset(seed=1)
    ended = 0
    for act in action_sequence(120, 3, 8, seed=1):
        before = env.mask.copy()
        obs, reward, terminated, truncated, info = env.step(act)
        assert not (reward[~before]).any() and not (terminated | truncated)[~before].any()
        gone = ~before & ~info["mask"]  # done before this step (or empty): zero rows, nothing computed for them
        assert not obs["road"][gone].any() and not obs["ego"][gone].any() and not obs["agents"][gone].any()
        final = info.get("_final", np.zeros(3, bool))
        for b in np.nonzero(final)[0]:
            ended += 1
            # Its last vehicles finished in this step; the scene now holds the next scenario's first step.
            assert (terminated | truncated)[b][before[b]].any() and info["final_info"]["scene_done"][b]
            assert info["mask"][b].any() and not info["scene_done"][b]
            assert info["step"][b] == env.engine.scenarios[b].current_index
            assert info["metric_steps"][b].max() == 0
            sc = env.engine.scenarios[b]
            fresh = mpp_env.make_multi_agent_vec(1, 8, data=scenes, **BLIND)
            first, _ = fresh.reset(options={"scenarios": [sc.scenario_id]})
            check_rows_equal(obs, b, first)
        assert (info["mask"] == env.mask).all()
    assert ended >= 2 and env.reset_obs_hits >= 1  # autoresets served first observations from the cache


def check_rows_equal(obs, b: int, single) -> None:
    for key, value in single.items():
        if isinstance(value, dict):
            for k, v in value.items():
                np.testing.assert_allclose(obs[key][k][b], v[0], atol=1e-6, err_msg=f"{key}/{k}")
        else:
            np.testing.assert_array_equal(obs[key][b], value[0], err_msg=key)


def test_same_seed_same_rollout_and_the_reset_cache_changes_nothing(scenes):
    actions = action_sequence(90, 4, 6, seed=2)

    def run(seed: int, cache: int = 2**26):
        env = mpp_env.make_multi_agent_vec(4, 6, data=scenes, **BLIND)
        env.reset_obs_bytes = cache
        return rollout(env, actions, seed=seed)

    a, b, c, uncached = run(5), run(5), run(6), run(5, cache=0)
    assert len(a[0][0]["ego"]) == 4
    for x, y in zip(a, b):
        for key in ("ego", "road", "agents"):
            np.testing.assert_array_equal(x[0][key], y[0][key])
        if len(x) == 5:
            np.testing.assert_array_equal(x[1], y[1])
    for x, y in zip(a, uncached):
        np.testing.assert_array_equal(x[0]["ego"], y[0]["ego"])
        np.testing.assert_array_equal(x[0]["road"], y[0]["road"])
    assert not all(np.array_equal(x[-1]["scenario_index"], y[-1]["scenario_index"]) for x, y in zip(a, c))


def test_arrays_mask_and_bad_input(scenes):
    env = mpp_env.make_multi_agent_vec(2, 40, data=scenes, expert_actions=True, **BLIND)
    obs, info = env.reset(seed=0)
    assert obs["ego"].shape == (2, 40, 10) and obs["road"].shape[:2] == (2, 40)
    assert env.observation_space.contains(obs)
    mask = info["mask"]
    assert mask.any(1).all() and not mask.all()  # fewer vehicles than 40 slots: the rest are empty
    assert (info["agent_index"][~mask] == -1).all()
    assert (obs["ego"][~mask] == 0).all() and (obs["road"][~mask] == 0).all()
    assert info["expert_action"].shape == (2, 40, 2)
    with pytest.raises(ValueError, match="actions must have shape"):
        env.step(np.zeros((2, 3, 2)))
    with pytest.raises(ValueError, match="num_scenes"):
        mpp_env.make_multi_agent_vec(0, 4, data=scenes, **BLIND)
    with pytest.raises(ValueError, match="max_controlled"):
        mpp_env.make_multi_agent_vec(2, 0, data=scenes, **BLIND)
    with pytest.raises(ValueError, match="agent must be 'all'"):
        mpp_env.make_multi_agent_vec(2, 4, data=scenes, agent="sdc", **BLIND)
    with pytest.raises(ValueError, match="autoreset_mode"):
        mpp_env.make_multi_agent_vec(2, 4, data=scenes, autoreset_mode="next_step", **BLIND)
    with pytest.raises(RuntimeError, match="reset"):
        mpp_env.make_multi_agent_vec(2, 4, data=scenes, **BLIND).step(np.zeros((2, 4, 2)))


def test_forecasts_one_predictor_call_per_refresh_in_each_vehicles_frame(scenes, model):
    a = 4
    env = mpp_env.make_multi_agent_vec(3, a, data=scenes, predictor=model, forecast_horizon=10,
                                       autoreset_mode="disabled", terminate_on=())
    ids = [sc.scenario_id for sc in scenes[:3]]
    obs, info = env.reset(options={"scenarios": ids})
    assert env.observation_space.contains(obs)
    calls = env.forecaster.calls
    actions = action_sequence(3, 3, a, seed=3)
    for act in actions:
        obs, *_ = env.step(act)
    assert env.forecaster.calls == calls + 3  # every scene's observed agents in one call per step
    assert obs["prediction"]["mask"][env.mask].any()
    # Each vehicle reads the shared forecasts in its own frame: those of the PettingZoo env of its scene alone.
    pz = mpp_env.parallel_env(data=scenes, predictor=model, max_controlled=a, forecast_horizon=10, terminate_on=())
    pz_obs, _ = pz.reset(options={"scenario": ids[1]})
    for act in actions:
        pz_obs, *_ = pz.step({n: act[1, int(n.split("_")[1])] for n in pz.agents})
    for n in pz.agents:
        i = int(n.split("_")[1])
        for k, v in pz_obs[n]["prediction"].items():
            np.testing.assert_allclose(obs["prediction"][k][1, i], v, rtol=1e-4, atol=1e-4, err_msg=k)

    every = mpp_env.make_multi_agent_vec(3, a, data=scenes, predictor=model, forecast_horizon=10, forecast_every=5,
                                         terminate_on=())
    every.reset(seed=0)
    calls = every.forecaster.calls
    for act in action_sequence(10, 3, a, seed=4):
        every.step(act)
    assert every.forecaster.calls - calls <= 3  # refreshes every 5 steps (and for reloaded scenes only)
    blind = mpp_env.make_multi_agent_vec(2, a, data=scenes, predictor=model, observation={"prediction": False})
    obs, _ = blind.reset(seed=0)
    assert blind.forecaster is None and "prediction" not in obs


@pytest.mark.parametrize("dynamics,sim_agents", [("bicycle", "log"), ("delta", "idm")])
def test_fuzz_no_nan(real_data, dynamics, sim_agents):
    from mpp_env.data.formats import read

    scenes = [*read(real_data / "gpudrive", format="gpudrive"), *degenerate_scenes(),
              simulate_scene("roundabout", 3)]
    env = mpp_env.make_multi_agent_vec(4, 24, data=scenes, predictor=None, dynamics=dynamics, sim_agents=sim_agents,
                                       max_agents=6, max_road_segments=24, expert_actions=True)
    rng = np.random.default_rng(0)
    obs, info = env.reset(seed=0)
    agent_steps = 0
    for _ in range(150):
        actions = rng.uniform(-1, 1, env.action_space.shape) * rng.choice([1.0, 1.0, 5.0, 1e6])
        if rng.random() < 0.05:
            actions[0, 0] = np.nan
        agent_steps += int(env.mask.sum())
        obs, reward, term, trunc, info = env.step(actions)
        check_finite(obs, "obs")
        check_finite({k: v for k, v in info.items() if isinstance(v, np.ndarray)}, "info")
        assert np.isfinite(reward).all()
        assert env.observation_space.contains(obs)
    assert agent_steps >= 2000  # (vehicles leave fast under saturated actions)


def test_torchrl_face_passes_check_env_specs_and_resets_per_scene(scenes):
    from torchrl.envs.utils import check_env_specs

    from train.torchrl_env import GROUP, MPPMultiAgentTorchEnv

    env = MPPMultiAgentTorchEnv(3, 6, data=scenes, seed=0, **BLIND)
    check_env_specs(env, seed=0)

    def seeded_rollout(env):
        env.set_seed(0)
        torch.manual_seed(0)  # the random actions
        return env.rollout(120, break_when_any_done=False)

    td = seeded_rollout(env)
    live = td[GROUP, "mask"]
    done = td["next", GROUP, "done"].squeeze(-1)
    scene_done = td["next", "done"].squeeze(-1)
    assert live.shape == (3, 120, 6) and td[GROUP, "observation", "ego"].shape == (3, 120, 6, 10)
    assert scene_done.any() and (scene_done == done.all(-1)).all()  # a scene ends when every vehicle did
    # Live now and done after the step exactly where the vehicle finished; the next step it is masked.
    nxt = td["next", GROUP, "mask"]
    assert (nxt == (live & ~done)).all()
    b, t = scene_done[:, :-1].nonzero()[0].tolist()
    assert live[b, t + 1].any() and td[GROUP, "info", "metric_progress"][b, t + 1].abs().max() == 0
    assert (td["next", GROUP, "reward"].squeeze(-1)[~live] == 0).all()
    same = seeded_rollout(MPPMultiAgentTorchEnv(3, 6, data=scenes, **BLIND))
    torch.testing.assert_close(same["next", GROUP, "reward"], td["next", GROUP, "reward"])  # seeded: same rollout


def late_tracks(sc) -> np.ndarray:
    """Track indices not valid at the scenario's first step that its log has later (they enter the scene)."""
    t0 = sc.current_index
    return np.nonzero(~sc.valid[:, t0] & sc.valid[:, t0 + 1:].any(1))[0]


@pytest.mark.parametrize("late_entrants", ["replay", "remove"])
def test_late_entrants_replay_their_log_or_never_exist(scenes, late_entrants):
    """`replay`: a track entering later appears at its first logged step; `remove` (GPUDrive / PufferDrive): never,
    so no vehicle observes it, while the controlled vehicles and the tracks valid at the start are the same."""
    sc = next(s for s in scenes if late_tracks(s).size)
    late = late_tracks(sc)
    env = mpp_env.make_multi_agent_vec(1, 8, data=[sc], late_entrants=late_entrants, terminate_on=(), **BLIND)
    ref = mpp_env.make_multi_agent_vec(1, 8, data=[sc], terminate_on=(), **BLIND)
    _, info = env.reset(seed=0)
    _, ref_info = ref.reset(seed=0)
    np.testing.assert_array_equal(info["agent_index"], ref_info["agent_index"])
    seen_late = 0
    for act in action_sequence(sc.num_steps - sc.current_index - 1, 1, 8) * 0:
        env.step(act)
        st = env.engine.state
        seen_late += int(st.valid[0, late, st.step[0]].sum())
        if late_entrants == "remove":
            start_valid = sc.valid[:, sc.current_index]
            np.testing.assert_array_equal(st.valid[0, :sc.num_tracks, st.step[0]] & ~start_valid, False)
    assert (seen_late > 0) == (late_entrants == "replay")


def test_late_entrants_bad_value_is_named():
    with pytest.raises(ValueError, match="late_entrants 'drop'.*replay or remove"):
        mpp_env.make_multi_agent_vec(1, 2, late_entrants="drop", **BLIND)


def test_a_vehicle_whose_log_ends_early_is_truncated_there_and_leaves_the_scene(scenes):
    """A vehicle that leaves the logged scene before its end (a roundabout exit) is done at its last logged step,
    not driven on past it (where it would stand in the others' way)."""
    env = mpp_env.make_multi_agent_vec(1, 32, data=scenes, autoreset_mode="disabled", terminate_on=(), **BLIND)
    for sc in scenes:
        _, info = env.reset(options={"scenarios": [sc.scenario_id]})
        tracks = info["agent_index"][0]
        last = np.array([np.nonzero(sc.valid[i])[0].max() if i >= 0 else -1 for i in tracks])
        early = (tracks >= 0) & (last < sc.num_steps - 1)
        if early.any():
            break
    else:
        raise AssertionError("the fixture's scenes should hold a vehicle whose log ends before the scene's")
    done_at = np.full(32, -1)
    while env.mask.any():
        _, _, terminated, truncated, info = env.step(np.zeros((1, 32, 2), np.float32))
        assert not terminated.any()
        done_at[truncated[0]] = info["step"][0]
    np.testing.assert_array_equal(done_at[early], last[early])
    np.testing.assert_array_equal(done_at[(tracks >= 0) & ~early], sc.num_steps - 1)


def test_ttc_term_flags_the_steps_whose_constant_velocity_projection_overlaps(scenes):
    """term_ttc is 1 exactly where, every agent going on at its velocity, the vehicle's box overlaps another's at
    one of TTC_SAMPLES seconds ahead while not overlapping now (recomputed here with closed_loop's numpy test);
    with its default weight 0 it is never computed."""
    from mpp_env.envs.reward import TTC_SAMPLES
    from mpp_env.metrics import closed_loop as cl

    ids = [sc.scenario_id for sc in scenes]
    env = mpp_env.make_multi_agent_vec(len(scenes), 16, data=scenes, autoreset_mode="disabled", terminate_on=(),
                                       reward={"ttc": -1.0}, **BLIND)
    plain = mpp_env.make_multi_agent_vec(len(scenes), 16, data=scenes, autoreset_mode="disabled", terminate_on=(),
                                         **BLIND)
    env.reset(options={"scenarios": ids})
    plain.reset(options={"scenarios": ids})
    e, flagged = env.engine, 0
    for act in action_sequence(40, len(scenes), 16, seed=3):
        _, reward, terminated, truncated, info = env.step(act)
        _, plain_reward, _, _, plain_info = plain.step(act)
        assert not plain_info["term_ttc"].any()
        xy, heading, speed = e.ctrl_pose()
        all_xy, all_heading, all_speed, all_valid = (e.now(k).copy() for k in ("xy", "heading", "speed", "valid"))
        fb, fa = np.nonzero(terminated | truncated)  # they were in the scene when the step was measured
        all_valid[fb, e.ctrl[fb, fa]] = True
        unit = np.stack([np.cos(heading), np.sin(heading)], -1)
        all_unit = np.stack([np.cos(all_heading), np.sin(all_heading)], -1)
        now, _ = cl.collisions(xy, heading, e.ctrl_log.size, e.ctrl, all_xy, all_heading, e.state.size, all_valid)
        want = np.zeros_like(now)
        for tau in TTC_SAMPLES:
            ahead, _ = cl.collisions(xy + tau * speed[..., None] * unit, heading, e.ctrl_log.size, e.ctrl,
                                     all_xy + tau * all_speed[..., None] * all_unit, all_heading, e.state.size,
                                     all_valid)
            want |= ahead
        live = info["mask"] | terminated | truncated  # the slots that stepped
        want &= ~now & live
        np.testing.assert_array_equal(info["term_ttc"][live] > 0, want[live])
        np.testing.assert_allclose(reward - plain_reward, -info["term_ttc"], atol=1e-5)
        flagged += int(want[live].sum())
    assert flagged > 0


def straight_log(b: int = 1, a: int = 3, t: int = 40, v: float = 10.0, dt: float = 0.1):
    """Logs [b,a,t] of vehicles driving along +x at speed v, 5 m apart in y."""
    x = np.arange(t) * v * dt
    log_xy = np.zeros((b, a, t, 2))
    log_xy[..., 0] = x
    log_xy[..., 1] = 5.0 * np.arange(a)[None, :, None]
    return log_xy, np.full((b, a, t), v), np.ones((b, a, t), bool)


def test_tracking_expert_asks_nothing_on_its_log_and_steers_and_speeds_back_off_it():
    from mpp_env.envs.batch import tracking_action
    from mpp_env.sim.dynamics import BicycleModel, PoseArrays, valid_index

    limits = BicycleModel().limits
    log_xy, log_speed, log_valid = straight_log()
    step = np.array([12])
    xy = log_xy[:, :, 12].copy()
    speed = np.full((1, 3), 10.0)
    heading = np.zeros((1, 3))
    on = tracking_action(PoseArrays(xy, heading, speed), log_xy, log_speed, log_valid, valid_index(log_valid), step,
                         limits)
    np.testing.assert_allclose(on, 0.0, atol=1e-12)
    xy[0, 1, 1] += 1.0  # vehicle 1 a metre left of its log
    speed[0, 2] = 7.0  # vehicle 2 3 m/s slow
    off = tracking_action(PoseArrays(xy, heading, speed), log_xy, log_speed, log_valid, valid_index(log_valid), step,
                          limits)
    assert off[0, 1, 1] < 0 and abs(off[0, 1, 0]) < 1e-12  # steers right, keeps its speed
    np.testing.assert_allclose(off[0, 2], [3.0 / limits.max_accel, 0.0], atol=1e-12)  # closes 3 m/s over 1 s
    assert np.abs(off).max() < 1.0  # nothing saturates this near the log


def test_tracking_expert_actions_in_the_env_drive_every_vehicle_close_to_its_log(scenes):
    """Every vehicle driven by the tracking expert stays within a few metres of its (timed) log, far closer than
    at constant velocity (zero actions)."""
    def median_divergence(use_expert: bool) -> float:
        env = mpp_env.make_multi_agent_vec(len(scenes), 16, data=scenes, autoreset_mode="disabled",
                                           expert_actions="track", terminate_on=(), **BLIND)
        _, info = env.reset(options={"scenarios": [sc.scenario_id for sc in scenes]})
        divergence = []
        while env.mask.any():
            live = env.mask.copy()
            _, _, _, _, info = env.step(info["expert_action"] if use_expert else np.zeros((len(scenes), 16, 2)))
            divergence.append(env.engine.step_metrics["log_divergence"][live])
        return float(np.median(np.concatenate(divergence)))

    tracked, constant = median_divergence(True), median_divergence(False)
    assert tracked < 2.0 and tracked < constant / 2, (tracked, constant)
    with pytest.raises(ValueError, match="expert_actions must be"):
        mpp_env.make_multi_agent_vec(1, 2, data=scenes, expert_actions="path", **BLIND)
