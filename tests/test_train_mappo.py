"""MAPPO (train/mappo.py): the batched, masked multi-agent TorchRL env, the shared-parameter group actor, GAE and
the PPO loss over live agent-steps only, the batched held-out evaluation, and the trainer end to end (one and two
collector processes)."""

from __future__ import annotations

import dataclasses
import functools
import json

import numpy as np
import pytest
import torch
from gymnasium import spaces
from helpers import constant_motion_scenario
from tensordict import TensorDict
from torchrl.objectives import ClipPPOLoss

import mpp_env
from policies import load_policy, make_actor_critic, save_policy
from train.mappo import (
    GROUP,
    CollisionRate,
    Config,
    HumanAnchor,
    LogAnchor,
    SharedGroupActor,
    agent_samples,
    constant_velocity,
    env_kwargs,
    eval_trend,
    evaluate_batched,
    evaluation_env,
    explained_variance,
    fill_values,
    gaussian_kl,
    main,
    make_env,
    make_gae,
    make_group_collector,
    make_train_env,
    reward_weights,
    run,
)

BLIND = {"predictor": None, "observation": {"prediction": False}}
TINY = dict(data="default", predictor="none", use_prediction=False, width=16, num_blocks=1, max_controlled=3,
            num_scenes=2, max_train_scenarios=3, max_eval_scenarios=2, eval_steps=6, rollout_steps=4, epochs=1,
            minibatch_size=8)


def staggered_scene():
    """Two vehicles at constant velocity (tracks 0, 1) and a pedestrian standing on vehicle 1's path 1.5 s
    ahead: driven at constant velocity, vehicle 1 collides and leaves the scene while vehicle 0 drives on."""
    sc = constant_motion_scenario(41)
    xy, velocity = sc.xy.copy(), sc.velocity.copy()
    xy[2] = sc.xy[1, sc.current_index + 15]
    velocity[2] = 0.0
    object_type = sc.object_type.copy()
    object_type[2] = 2  # ObjectType.PEDESTRIAN
    return dataclasses.replace(sc, xy=xy, velocity=velocity, object_type=object_type).validate()


def test_env_masks_padding_and_finished_vehicles():
    env = make_env([staggered_scene()], seed=0, max_controlled=4, terminate_on=("collision",), **BLIND)
    rollout = env.rollout(40, policy=lambda td: td.set((GROUP, "action"), torch.zeros(1, 4, 2)),
                          break_when_any_done=True)[0]  # the one scene of the batch
    live = rollout[GROUP, "mask"]
    done = rollout["next", GROUP, "done"].squeeze(-1)
    terminated = rollout["next", GROUP, "terminated"].squeeze(-1)
    assert live[0].tolist() == [True, True, False, False]  # 2 vehicles in 4 slots: the others are padding
    assert done[:, 2:].all() and not live[:, 2:].any()
    # Vehicle 1 collides first (terminated); afterwards it is masked while vehicle 0 drives on.
    end = int(done[:, 1].nonzero()[0])
    assert terminated[end, 1] and rollout["next", GROUP, "info", "metric_collision"][end, 1] == 1
    assert 0 < end < len(rollout) - 1 and not done[end, 0]
    assert not live[end + 1 :, 1].any() and live[:, 0].all()
    # The scene ends (root done) only when every slot is done: vehicle 0 at the end of its log (truncated).
    assert rollout["next", "done"].squeeze(-1).nonzero().flatten().tolist() == [len(rollout) - 1]
    assert done[-1].all() and rollout["next", GROUP, "truncated"][-1, 0]
    assert rollout["next", "truncated"][-1] and not rollout["next", "terminated"][-1]


def tiny_actor_critic(seed: int = 0):
    torch.manual_seed(seed)
    obs = spaces.Dict({"ego": spaces.Box(-10, 10, (4,), np.float32)})
    return make_actor_critic(obs, spaces.Box(-1, 1, (2,), np.float32), kind="mlp", hidden=[16])


def group_batch(actor, t: int = 6, n: int = 3, seed: int = 0) -> TensorDict:
    """A collected-like batch [T] with a group of n slots: slot 0 lives throughout, slot 1 finishes (terminated)
    at step 2 and is masked after, slot 2 is padding."""
    g = torch.Generator().manual_seed(seed)
    mask = torch.zeros(t, n, dtype=torch.bool)
    mask[:, 0] = True
    mask[:3, 1] = True
    done = ~mask.clone()
    done[2, 1] = True
    obs = torch.randn(t, n, 4, generator=g)
    now = TensorDict({"observation": {"ego": obs}, "mask": mask}, batch_size=[t, n])
    after = TensorDict({"observation": {"ego": torch.randn(t, n, 4, generator=g)},
                        "reward": torch.randn(t, n, 1, generator=g), "done": done.unsqueeze(-1),
                        "terminated": done.unsqueeze(-1).clone()}, batch_size=[t, n])
    data = TensorDict({GROUP: now, "next": TensorDict({GROUP: after}, [t])}, batch_size=[t], names=["time"])
    with torch.no_grad():  # as the collector runs it
        SharedGroupActor(actor)(data)
    return data


def corrupt_masked(data: TensorDict) -> TensorDict:
    """The same batch with every masked slot's inputs replaced by NaN or huge numbers."""
    bad = data.clone()
    dead = ~bad[GROUP, "mask"]
    for key in [(GROUP, "observation", "ego"), ("next", GROUP, "observation", "ego"), (GROUP, "action")]:
        bad[key][dead] = float("nan")
    bad["next", GROUP, "reward"][dead] = 1e6
    bad[GROUP, "action_log_prob"][dead] = -1e6
    return bad


def test_shared_group_actor_runs_the_same_actor_on_live_slots_only():
    actor, _ = tiny_actor_critic()
    data = group_batch(actor)
    live = data[GROUP, "mask"]
    assert (data[GROUP, "action"][~live] == 0).all() and (data[GROUP, "action_log_prob"][~live] == 0).all()
    from policies import deterministic

    with deterministic():
        det = SharedGroupActor(actor)(data.clone())[GROUP, "action"]
        alone = actor(TensorDict({"ego": data[GROUP, "observation", "ego"][live]}, [int(live.sum())]))["action"]
    torch.testing.assert_close(det[live], alone)  # shared parameters: one forward over the live agents


def test_gae_per_agent_with_masks_matches_a_manual_gae():
    actor, critic = tiny_actor_critic()
    data = group_batch(actor)
    gae = make_gae(0.9, 0.8)
    with torch.no_grad():
        fill_values(critic, data)
        gae(data)
    live = data[GROUP, "mask"]
    adv = data[GROUP, "advantage"].squeeze(-1)
    assert (adv[~live] == 0).all()
    v, nv = data[GROUP, "state_value"].squeeze(-1), data["next", GROUP, "state_value"].squeeze(-1)
    r, d = data["next", GROUP, "reward"].squeeze(-1), data["next", GROUP, "done"].squeeze(-1).float()
    for i in (0, 1):  # each live agent on its own: delta_t + gamma lambda (1 - done_t) A_{t+1}
        steps = live[:, i].nonzero().flatten().tolist()
        running, want = 0.0, {}
        for t in reversed(steps):
            delta = r[t, i] + 0.9 * nv[t, i] * (1 - d[t, i]) - v[t, i]
            running = delta + 0.9 * 0.8 * (1 - d[t, i]) * running
            want[t] = running
        torch.testing.assert_close(adv[steps, i], torch.stack([want[t] for t in steps]))
    # Whatever the masked slots hold, the live agents' advantages do not change.
    bad = corrupt_masked(data)
    with torch.no_grad():
        fill_values(critic, bad)
        gae(bad)
    torch.testing.assert_close(bad[GROUP, "advantage"][live], data[GROUP, "advantage"][live])


def test_masked_agents_contribute_nothing_to_the_loss():
    actor, critic = tiny_actor_critic()
    data = group_batch(actor)
    with torch.no_grad():
        fill_values(critic, data)
        make_gae(0.99, 0.95)(data)
    loss_module = ClipPPOLoss(actor, critic, loss_critic_type="l2", normalize_advantage=True)
    samples = agent_samples(data)
    live = data[GROUP, "mask"]
    assert samples.batch_size == (int(live.sum()),)
    torch.testing.assert_close(samples["ego"], data[GROUP, "observation", "ego"][live])

    def loss_and_grads(batch: TensorDict):
        actor.zero_grad()
        critic.zero_grad()
        losses = loss_module(agent_samples(batch))
        (losses["loss_objective"] + losses["loss_critic"]).backward()
        return losses, [p.grad.clone() for p in loss_module.parameters() if p.grad is not None]

    clean, clean_grads = loss_and_grads(data)
    bad = corrupt_masked(data)
    bad[GROUP, "advantage"] = data[GROUP, "advantage"].masked_fill(~live.unsqueeze(-1), 1e6)
    bad[GROUP, "value_target"] = data[GROUP, "value_target"].masked_fill(~live.unsqueeze(-1), float("nan"))
    dirty, dirty_grads = loss_and_grads(bad)
    for k in ("loss_objective", "loss_critic"):
        assert torch.isfinite(dirty[k]).all()
        torch.testing.assert_close(dirty[k], clean[k])
    assert clean_grads and all(torch.isfinite(g).all() for g in dirty_grads)
    for a, b in zip(clean_grads, dirty_grads):
        torch.testing.assert_close(a, b)


def test_evaluate_batched_averages_over_vehicles():
    plain = dataclasses.replace(constant_motion_scenario(41), scenario_id="plain")  # 3 vehicles, no collision
    env = evaluation_env([staggered_scene(), plain], max_controlled=4, **BLIND)
    metrics = evaluate_batched(env, constant_velocity, ["constant", "plain"])
    assert metrics["vehicles"] == 5 and metrics["scenes"] == 2
    assert metrics["collision"] == 0.2  # vehicle 1 of the first scene runs into the pedestrian
    assert metrics["log_divergence"] < 0.05  # constant velocity replays these logs
    assert {"return", "progress_ratio", "offroad", "max_log_divergence"} <= set(metrics)
    short = evaluate_batched(env, constant_velocity, ["constant", "plain"], max_steps=3)
    assert short["progress_ratio"] < metrics["progress_ratio"]
    one = evaluate_batched(evaluation_env([staggered_scene()], max_controlled=4, **BLIND), constant_velocity,
                           ["constant"])
    assert one["collision"] == 0.5 and one["vehicles"] == 2


def test_mappo_two_iterations_end_to_end(tmp_path, one_torch_thread):
    out = tmp_path / "mappo"
    argv = [f"--{k.replace('_', '-')}={v}" for k, v in TINY.items()]
    assert main([*argv, "--out", str(out), "--max-iters", "2", "--eval-every", "1"]) == 0
    result = json.loads((out / "metrics.json").read_text())
    # 2 iterations x 2 scenes x 4 steps; up to 3 vehicles each
    assert result["iters"] == 2 and result["frames"] == 16 and 16 <= result["agent_frames"] <= 48
    for key in ("before", "after", "constant_velocity"):
        assert {"return", "progress_ratio", "collision", "log_divergence", "vehicles"} <= set(result[key])
        assert result[key]["vehicles"] == 6  # 2 held-out scenes x 3 slots
    rows = [json.loads(line) for line in (out / "scalars.jsonl").read_text().splitlines()]
    losses = [r[k] for r in rows for k in ("train/loss_objective", "train/loss_critic") if k in r]
    assert len(losses) == 4 and all(np.isfinite(losses))
    assert any("eval/collision" in r for r in rows) and (out / "curves.png").stat().st_size > 0
    assert list((out / "tb").glob("events.*"))
    actor, critic, extra = load_policy(out / "policy.pt")
    assert extra["iter"] == 2 and extra["trainer"] == "mappo" and actor.policy_config.kind == "set"


def test_mappo_first_iteration_is_reproducible_from_its_seed(tmp_path, one_torch_thread):
    def first_iteration(name: str, seed: int):
        cfg = Config(**{**TINY, "max_eval_scenarios": 1}, out=str(tmp_path / name), seed=seed, max_iters=1,
                     eval_every=100)
        result = run(cfg)
        actor, _, _ = load_policy(tmp_path / name / "policy.pt")
        rows = [json.loads(line) for line in (tmp_path / name / "scalars.jsonl").read_text().splitlines()]
        row = next(r for r in rows if "train/loss_objective" in r)
        return result, actor.state_dict(), row

    a, wa, ra = first_iteration("a", 3)
    b, wb, rb = first_iteration("b", 3)
    c, wc, _ = first_iteration("c", 4)
    assert a["after"] == b["after"] and a["agent_frames"] == b["agent_frames"]
    for k in ("train/loss_objective", "train/loss_critic", "train/reward"):
        assert ra[k] == rb[k]
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], msg=k)
    assert any(not torch.equal(wa[k], wc[k]) for k in wa)


@pytest.mark.parametrize("kind", ["mlp"])
def test_mappo_starts_from_a_single_agent_checkpoint(tmp_path, kind, one_torch_thread):
    env = mpp_env.parallel_env(max_controlled=2, **BLIND)
    torch.manual_seed(0)
    actor, critic = make_actor_critic(env.observation_space("vehicle_0"), env.action_space("vehicle_0"), kind=kind,
                                      use_prediction=False, hidden=[32])
    init = save_policy(tmp_path / "bc.pt", actor, critic)
    cfg = Config(**{**TINY, "use_prediction": True}, out=str(tmp_path / "mappo"), init=str(init), max_iters=1,
                 critic_warmup_iters=1, init_log_std=-2.0)
    result = run(cfg)
    assert result["init"] == str(init)
    tuned, _, _ = load_policy(tmp_path / "mappo" / "policy.pt")
    assert tuned.policy_config.kind == kind and not tuned.policy_config.use_prediction  # read from the checkpoint
    for (n, a), (_, b) in zip(actor.state_dict().items(), tuned.state_dict().items()):
        if n.endswith("log_std"):
            assert (b == -2.0).all()  # narrowed exploration noise
        else:
            torch.testing.assert_close(a, b, msg=n)  # one critic-only iteration: the actor is the checkpoint's


def test_mappo_collects_in_two_processes(tmp_path, one_torch_thread):
    cfg = Config(**TINY, out=str(tmp_path / "multi"), collector_workers=2, max_iters=1, eval_every=100)
    result = run(cfg)
    assert result["collector"] == "multi" and result["collector_workers"] == 2
    assert result["frames"] == 2 * 2 * 4 and result["agent_frames"] >= 16


def test_two_collector_processes_give_the_same_first_batch_for_the_same_seed(one_torch_thread):
    from mpp_env.data.store import ScenarioStore

    store = ScenarioStore("default")
    ids = tuple(store.ids[:3])
    env_options = {**BLIND, "max_controlled": 3, "terminate_on": ("collision",)}
    probe = make_train_env(str(store.path), ids, 1, 0, "cpu", env_options)
    torch.manual_seed(0)
    actor, _ = make_actor_critic(probe.venv.single_observation_space, probe.venv.single_action_space, kind="mlp",
                                 use_prediction=False, hidden=[16])

    def collector(seed: int):
        def env_fn(worker: int):
            return functools.partial(make_train_env, str(store.path), ids, 2, seed + 1000 * worker, "cpu",
                                     env_options)

        cfg = Config(**TINY, seed=seed, collector_workers=2)
        return make_group_collector(cfg, env_fn, SharedGroupActor(actor), frames_per_batch=2 * 2 * 4)

    first, second = collector(5), collector(5)  # two runs, the same seed
    try:
        batches = iter(second)
        a, b = next(iter(first)).clone(), next(batches).clone()
        second.set_seed(6)  # what a run with seed 6 does once it has built its collector
        c = next(batches).clone()
    finally:
        first.shutdown()
        second.shutdown()
    assert a.batch_size == (2, 2, 4)  # workers x scenes x steps
    # ("collector", "traj_ids") numbers trajectories from a counter the workers share, in the order they reach it:
    # bookkeeping, not data; everything else (observations, actions, log-probs, rewards, dones) must repeat.
    a, b = a.exclude("collector"), b.exclude("collector")
    assert (a == b).all(), "the same seed collected different batches"
    assert not torch.equal(a[GROUP, "action"], c[GROUP, "action"])


def test_human_anchor_is_the_kl_to_the_initial_policy_and_trains_the_actor_only():
    loc, scale = torch.tensor([[0.3, -0.2]]), torch.tensor([[0.5, 0.2]])
    ref = torch.distributions.Normal(torch.zeros(1, 2), torch.tensor([[0.4, 0.3]]))
    expected = torch.distributions.kl_divergence(torch.distributions.Normal(loc, scale), ref).sum(-1)
    torch.testing.assert_close(gaussian_kl(loc, scale, ref.loc, ref.scale), expected)
    actor, _ = tiny_actor_critic()
    anchor = HumanAnchor(actor, coeff=2.0)
    batch = TensorDict({"ego": torch.randn(32, 4)}, batch_size=[32])
    assert float(anchor.loss(batch)) == 0.0  # the policy is still the one it started from
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.1 * torch.randn_like(p))
    loss = anchor.loss(batch)
    assert float(loss) > 0
    loss.backward()
    assert all(p.grad is not None for p in actor.parameters())
    assert all(p.grad is None for p in anchor.reference.parameters())


def test_mappo_from_a_checkpoint_adds_the_anchor_to_the_loss(tmp_path, one_torch_thread):
    env = mpp_env.parallel_env(max_controlled=2, **BLIND)
    torch.manual_seed(0)
    actor, critic = make_actor_critic(env.observation_space("vehicle_0"), env.action_space("vehicle_0"), kind="mlp",
                                      use_prediction=False, hidden=[32])
    init = save_policy(tmp_path / "bc.pt", actor, critic)
    cfg = Config(**TINY, out=str(tmp_path / "mappo"), init=str(init), max_iters=2, critic_warmup_iters=1,
                 anchor_kl=0.5, eval_every=100)
    run(cfg)
    rows = [json.loads(line) for line in (tmp_path / "mappo" / "scalars.jsonl").read_text().splitlines()]
    anchored = [r["train/loss_anchor"] for r in rows if "train/loss_anchor" in r]
    assert len(anchored) == 1 and anchored[0] >= 0  # the critic-only warm-up iteration has none


def test_torchrl_face_carries_each_vehicles_expert_action_and_passes_check_env_specs():
    from torchrl.envs.utils import check_env_specs

    env = make_env([staggered_scene()], seed=0, num_scenes=1, max_controlled=3, expert_actions=True, **BLIND)
    check_env_specs(env)
    td = env.reset()
    venv_info = env.venv._info(None)
    torch.testing.assert_close(td[GROUP, "expert_action"], torch.from_numpy(venv_info["expert_action"]))
    assert td[GROUP, "expert_action"][td[GROUP, "mask"]].abs().sum() > 0
    assert (GROUP, "expert_action") not in make_env([staggered_scene()], seed=0, **BLIND).reset().keys(True)


def test_log_anchor_is_the_squared_distance_of_the_deterministic_action_from_the_expert():
    actor, _ = tiny_actor_critic()
    obs = torch.randn(32, 4)
    with torch.no_grad():
        loc = actor.get_dist_params(TensorDict({"ego": obs}, batch_size=[32]))["loc"]
    anchor = LogAnchor(actor, coeff=3.0)
    same = TensorDict({"ego": obs, "expert_action": torch.tanh(loc)}, batch_size=[32])
    assert float(anchor.loss(same)) == pytest.approx(0.0, abs=1e-10)
    off = torch.tanh(loc) + 0.1
    loss = anchor.loss(TensorDict({"ego": obs, "expert_action": off}, batch_size=[32]))
    assert float(loss) == pytest.approx(3.0 * 0.02, rel=1e-5)  # 2 action dims x 0.1^2
    loss.backward()
    grads = {name: p.grad for name, p in actor.named_parameters()}
    assert all(g is not None for name, g in grads.items() if not name.endswith("log_std"))
    assert all(g is None for name, g in grads.items() if name.endswith("log_std"))  # the mean's term, not the spread's


def test_mappo_with_a_log_anchor_collects_expert_actions_and_adds_the_term(tmp_path, one_torch_thread):
    cfg = Config(**TINY, out=str(tmp_path / "mappo"), kind="mlp", max_iters=2, log_anchor=1.0, eval_every=100)
    run(cfg)
    rows = [json.loads(line) for line in (tmp_path / "mappo" / "scalars.jsonl").read_text().splitlines()]
    terms = [r["train/loss_log_anchor"] for r in rows if "train/loss_log_anchor" in r]
    assert len(terms) == 2 and all(t > 0 for t in terms)


def test_collision_rate_pools_the_vehicles_finished_over_its_window():
    rate = CollisionRate(2)
    assert np.isnan(rate.update({"train/vehicles_collided": 3.0, "train/vehicles_finished": 3.0}))  # not full yet
    assert np.isnan(CollisionRate(1).update({"train/vehicles_collided": 0.0, "train/vehicles_finished": 0.0}))
    rate = CollisionRate(2)
    rate.update({"train/vehicles_collided": 0.0, "train/vehicles_finished": 0.0})
    assert rate.update({"train/vehicles_collided": 3.0, "train/vehicles_finished": 3.0}) == 1.0
    assert rate.update({"train/vehicles_collided": 1.0, "train/vehicles_finished": 9.0}) == 4 / 12
    assert rate.update({"train/vehicles_collided": 0.0, "train/vehicles_finished": 4.0}) == 1 / 13  # first one left


def test_self_play_reward_defaults_make_colliding_and_leaving_the_road_end_at_a_cost():
    kwargs = env_kwargs(Config(), use_prediction=False)
    assert kwargs["terminate_on"] == ("collision", "offroad")
    weights = {**mpp_env.envs.config.DEFAULT_REWARD, **kwargs["reward"]}
    assert weights["collision"] <= -weights["goal"] < 0 and weights["offroad"] <= -weights["goal"]
    assert weights["progress"] == 0 and weights["log_divergence"] == 0  # the goal is the one positive reward
    # In the scene: vehicle 1 collides (its episode ends with the collision's cost), vehicle 0 drives to its goal.
    env = make_env([staggered_scene()], seed=0, **{**kwargs, "max_controlled": 4})
    rollout = env.rollout(60, policy=lambda td: td.set((GROUP, "action"), torch.zeros(1, 4, 2)),
                          break_when_any_done=True)[0]
    reward = rollout["next", GROUP, "reward"].squeeze(-1)
    end = int(rollout["next", GROUP, "terminated"].squeeze(-1)[:, 1].nonzero()[0])
    assert reward[end, 1] == pytest.approx(weights["collision"], abs=0.2)  # (plus the small comfort term)
    assert float(reward[:, 0].sum()) == pytest.approx(weights["goal"], abs=0.2)


def test_reward_overrides_reach_the_env():
    assert reward_weights(" collision=-25, offroad=-4 ") == {"collision": -25.0, "offroad": -4.0}
    assert reward_weights("") == {}
    with pytest.raises(ValueError, match="term=weight"):
        reward_weights("collision")
    env = make_env([staggered_scene()], seed=0, max_controlled=4, reward=reward_weights("collision=-25"), **BLIND)
    assert env.venv.cfg.reward_weights["collision"] == -25.0


def test_config_takes_the_scene_and_split_fields_from_the_shared_settings():
    from train.common import SceneSettings, SceneSplitSettings

    assert issubclass(Config, SceneSplitSettings) and not issubclass(Config, SceneSettings)  # num_scenes, no num_envs
    shared = {f.name for f in dataclasses.fields(SceneSplitSettings)}
    own = set(Config.__annotations__)  # fields mappo declares itself: only the defaults it changes
    assert shared & own == {"terminate_on", "max_eval_scenarios"}
    cfg = Config()
    assert (cfg.predictor, cfg.forecast_every, cfg.holdout_fraction, cfg.holdout_seeds_from,
            cfg.max_train_scenarios) == ("default", 1, 0.2, -1, 0)
    assert (cfg.terminate_on, cfg.max_eval_scenarios) == ("collision,offroad", 12)  # self-play's own defaults


def test_eval_trend_is_the_least_squares_slope_per_15_minutes_with_its_standard_error():
    rng = np.random.default_rng(0)
    minutes = np.linspace(0, 15, 12)
    rate = 0.17 - 0.004 * minutes + rng.normal(0, 0.005, 12)
    rows = [{"time": 60 * m, "eval/collision": r} for m, r in zip(minutes, rate)]
    rows += [{"time": 30.0, "train/reward": 1.0}]  # rows without the key are not points
    trend = eval_trend(rows, "eval/collision")
    (slope, _), cov = np.polyfit(minutes, rate, 1, cov=True)
    assert trend["slope"] == pytest.approx(15 * slope) and trend["evaluations"] == 12
    assert trend["stderr"] == pytest.approx(15 * np.sqrt(cov[0, 0]))  # residual variance over n - 2
    assert trend["slope"] < -5 * trend["stderr"]  # a clear fall: -0.06 per 15 minutes against scatter 0.005
    assert np.isnan(eval_trend(rows[:2], "eval/collision")["slope"])


def values_of_every_row(critic, data):
    """The reference fill_values: the critic on every live row's observation and on its next observation."""
    live = data[GROUP, "mask"]
    with torch.no_grad():
        now = critic(data[GROUP, "observation"][live].select(*critic.in_keys))["state_value"]
        after = critic(data["next", GROUP, "observation"][live].select(*critic.in_keys))["state_value"]
    return now, after


@pytest.mark.parametrize("source", ["staggered", "store"])
def test_fill_values_reuses_the_next_steps_value_and_matches_evaluating_every_next_observation(source,
                                                                                                one_torch_thread):
    from torchrl.collectors import Collector

    if source == "staggered":  # vehicle 1 collides and leaves mid-batch, vehicle 0 drives on, the scene resets
        env = make_env([staggered_scene()], seed=0, max_controlled=4, terminate_on=("collision",), **BLIND)
    else:  # default data, 2 scenes x 6 slots, untrained policy: vehicles leave the road and end at different steps
        from mpp_env.data.store import ScenarioStore

        store = ScenarioStore("default")
        env = make_train_env(str(store.path), tuple(store.ids[:4]), 2, 0, "cpu",
                             {**BLIND, "max_controlled": 6, "terminate_on": ("collision", "offroad")})
    torch.manual_seed(0)
    actor, critic = make_actor_critic(env.venv.single_observation_space, env.venv.single_action_space, kind="mlp",
                                      use_prediction=False, hidden=[16])
    steps = 120 if source == "staggered" else 40
    collector = Collector(env, SharedGroupActor(actor), frames_per_batch=env.batch_size[0] * steps, total_frames=-1,
                          auto_register_policy_transforms=False)
    data = next(iter(collector)).clone()
    collector.shutdown()
    live, done = data[GROUP, "mask"], data["next", GROUP, "done"].squeeze(-1)
    ended = live & done
    assert ended.any() and (live & ~done)[..., :-1, :].any()  # both kinds of row are in the batch
    with torch.no_grad():
        fill_values(critic, data)
    now, after = values_of_every_row(critic, data)
    torch.testing.assert_close(data[GROUP, "state_value"][live], now)
    torch.testing.assert_close(data["next", GROUP, "state_value"][live], after)
    assert (data["next", GROUP, "state_value"][~live] == 0).all()


def test_gradient_clip_is_per_group_so_a_large_critic_gradient_leaves_the_actor_step_alone():
    from train.common import clip_grad_norm_per_group

    actor_w, critic_w = torch.zeros(3, requires_grad=True), torch.zeros(4, requires_grad=True)
    optim = torch.optim.Adam([{"params": [actor_w]}, {"params": [critic_w]}])
    actor_w.grad = torch.tensor([0.3, 0.0, 0.4])  # norm 0.5: at the clip, untouched
    critic_w.grad = torch.full((4,), 50.0)  # norm 100: clipped to 0.5 on its own
    norms = clip_grad_norm_per_group(optim, 0.5)
    assert norms == pytest.approx([0.5, 100.0])
    assert torch.allclose(actor_w.grad, torch.tensor([0.3, 0.0, 0.4]))
    assert float(critic_w.grad.norm()) == pytest.approx(0.5, rel=1e-5)


def test_explained_variance_of_the_live_agent_steps():
    mask = torch.tensor([[True, True, True, False]])
    target = torch.tensor([[[1.0], [2.0], [3.0], [100.0]]])
    data = TensorDict({GROUP: TensorDict({"mask": mask, "value_target": target,
                                          "state_value": target.clone()}, batch_size=(1, 4))}, batch_size=(1,))
    assert explained_variance(data) == pytest.approx(1.0)  # the masked slot's 100 is not counted
    data.set((GROUP, "state_value"), torch.full_like(target, 2.0))  # the mean of the live targets
    assert explained_variance(data) == pytest.approx(0.0)
    data.set((GROUP, "state_value"), torch.tensor([[[3.0], [2.0], [1.0], [0.0]]]))
    assert explained_variance(data) == pytest.approx(-3.0)


def test_reward_scale_reaches_the_critics_targets_only(tmp_path, one_torch_thread):
    def first_iteration(name: str, scale: float) -> dict:
        run(Config(**{**TINY, "max_eval_scenarios": 1}, out=str(tmp_path / name), seed=3, max_iters=1,
                   eval_every=100, reward_scale=scale))
        rows = [json.loads(line) for line in (tmp_path / name / "scalars.jsonl").read_text().splitlines()]
        return next(r for r in rows if "train/loss_objective" in r)

    plain, scaled = first_iteration("plain", 1.0), first_iteration("scaled", 0.1)
    assert plain["train/reward"] == scaled["train/reward"]  # logged in the env's units, the same batch
    assert plain["train/loss_critic"] != scaled["train/loss_critic"]
    assert "train/explained_variance" in scaled


def test_lr_annealing_falls_linearly_over_the_budget():
    from train.mappo import budget_left, set_lr_fraction

    by_iters = Config(**TINY, max_iters=4)
    assert [budget_left(by_iters, it, 0.0) for it in (1, 2, 3, 4, 5)] == [1.0, 0.75, 0.5, 0.25, 0.0]
    by_clock = Config(**TINY, minutes=2.0)
    assert budget_left(by_clock, 9, 30.0) == pytest.approx(0.75) and budget_left(by_clock, 9, 500.0) == 0.0
    w = torch.zeros(1, requires_grad=True)
    optim = torch.optim.Adam([{"params": [w], "lr": 3e-4}, {"params": [torch.zeros(1, requires_grad=True)],
                                                             "lr": 5e-4}])
    set_lr_fraction(optim, [3e-4, 5e-4], 0.5)
    assert [g["lr"] for g in optim.param_groups] == pytest.approx([1.5e-4, 2.5e-4])


def test_mappo_with_lr_annealing_logs_the_falling_rate(tmp_path, one_torch_thread):
    out = tmp_path / "anneal"
    run(Config(**{**TINY, "max_eval_scenarios": 1}, out=str(out), max_iters=2, eval_every=100, anneal_lr=True,
               lr=1e-3))
    rows = [json.loads(line) for line in (out / "scalars.jsonl").read_text().splitlines()]
    assert [r["train/lr"] for r in rows if "train/lr" in r] == pytest.approx([1e-3, 5e-4])
