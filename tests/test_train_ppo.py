"""PPO end to end on the batched env (TorchRL Collector or 2 worker processes, GAE, ClipPPOLoss), its
splits and best checkpoint, the multi-episode evaluation, and the TorchRL env under it."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from mpp_env.data import write_store
from mpp_env.data.random_scenario import random_scenario
from mpp_env.data.store import ScenarioStore
from policies import load_policy, make_actor_critic, save_policy
from train.policy_eval import (
    episode_rows,
    evaluation_env,
    evaluation_episodes,
    paired_difference,
    policy_controller,
    summarize,
)
from train.ppo import Config, collector_kind, is_better, run, split_three
from train.torchrl_env import MPPTorchEnv


def tiny_scenarios(n: int = 5, steps: int = 20):
    return [random_scenario(i, num_tracks=6, num_steps=steps, num_map_points=300, num_polylines=12, num_signals=2)
            for i in range(n)]


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    return write_store(tmp_path_factory.mktemp("ppo") / "store", tiny_scenarios())


def test_torchrl_env_specs_and_partial_reset():
    env = MPPTorchEnv(3, seed=0, data=tiny_scenarios(), predictor=None)
    check_env_specs(env)
    td = env.reset()
    assert td["ego"].shape == (3, 10) and td["done"].shape == (3, 1)
    td = env.rand_step(td)
    stepped_ego = td["next", "ego"].clone()
    # As a collector does: the current step's data plus the mask of the scenes to reset.
    state = td["next"].exclude("reward", "done", "terminated", "truncated")
    state["_reset"] = torch.tensor([[True], [False], [False]])
    reset = env.reset(state)
    assert reset["episode", "progress"][0] == 0.0  # slot 0 restarted
    torch.testing.assert_close(reset["ego"][1:], stepped_ego[1:])  # the others untouched


def test_ppo_iterations_end_to_end(tiny_store, tmp_path):
    out = tmp_path / "ppo"
    cfg = Config(data=str(tiny_store.path), out=str(out), predictor="none", use_prediction=False, max_iters=2,
                 num_envs=2, rollout_steps=8, epochs=1, minibatch_size=8, eval_every=1, holdout_fraction=0.4)
    result = run(cfg)
    assert result["iters"] == 2 and result["frames"] == 32
    for key in ("before", "after", "constant_velocity"):
        assert {"return", "progress_ratio", "collision", "log_divergence"} <= set(result[key])
    assert (out / "curves.png").stat().st_size > 0
    assert list((out / "tb").glob("events.*"))
    rows = [json.loads(line) for line in (out / "scalars.jsonl").read_text().splitlines()]
    assert any("train/loss_objective" in r for r in rows)
    _, _, extra = load_policy(out / "policy.pt")
    assert extra["iter"] == 2


def test_ppo_starts_from_a_checkpoint(tiny_store, tmp_path):
    env = MPPTorchEnv(2, seed=0, data=tiny_scenarios(), predictor=None, observation={"prediction": False})
    torch.manual_seed(0)
    actor, critic = make_actor_critic(env.observation_spec, env.action_spec, kind="mlp", use_prediction=False)
    init = save_policy(tmp_path / "bc.pt", actor, critic)
    cfg = Config(data=str(tiny_store.path), out=str(tmp_path / "ppo"), predictor="none", init=str(init),
                 max_iters=1, num_envs=2, rollout_steps=8, epochs=1, minibatch_size=16, critic_warmup_iters=1,
                 holdout_fraction=0.4)
    run(cfg)
    tuned, _, _ = load_policy(tmp_path / "ppo" / "policy.pt")
    assert tuned.policy_config.kind == "mlp"
    # One critic-only iteration: the actor's weights are those of the checkpoint.
    for (n, a), (_, b) in zip(actor.state_dict().items(), tuned.state_dict().items()):
        torch.testing.assert_close(a, b, msg=n)


def seeded_store(path, n: int = 6):
    """Tiny scenes whose metadata carries a generation seed, as the default store's do."""
    scenes = [dataclasses.replace(sc, metadata={"seed": i}) for i, sc in enumerate(tiny_scenarios(n))]
    return write_store(path, scenes)


def test_split_three_by_seed(tmp_path):
    store = ScenarioStore(seeded_store(tmp_path / "store").path)
    cfg = Config(data=str(store.path), holdout_seeds_from=4, val_seeds_from=3)
    train, val, test = split_three(store, cfg)
    seed = {sid: int(store.get(sid).metadata["seed"]) for sid in store.ids}
    assert [seed[i] for i in train] == [0, 1, 2] and [seed[i] for i in val] == [3]
    assert [seed[i] for i in test] == [4, 5]
    with pytest.raises(ValueError, match="validation"):
        split_three(store, Config(data=str(store.path), holdout_seeds_from=4, val_seeds_from=4))


def test_ppo_writes_the_best_validated_checkpoint(tmp_path):
    store = seeded_store(tmp_path / "store")
    out = tmp_path / "ppo"
    cfg = Config(data=str(store.path), out=str(out), predictor="none", use_prediction=False, max_iters=2,
                 num_envs=2, rollout_steps=8, epochs=1, minibatch_size=8, eval_every=1, holdout_seeds_from=4,
                 val_seeds_from=3, eval_per_scene=3)
    result = run(cfg)
    _, _, extra = load_policy(out / "policy_best.pt")
    assert extra["iter"] == result["best_iter"] and extra["val"] == result["best_val"]
    # The best checkpoint is the best validation score seen (the initial policy included).
    scores = [row["return"] for row in result["history"]]
    assert result["best_val"]["return"] >= max(scores) - 1e-9
    assert result["test_episodes"] == result["before"]["episodes"] > 2  # more than one episode per test scene
    assert "return_se" in result["before"] and "return_se" in result["change_best"]


def test_ppo_two_collector_workers(tiny_store, tmp_path):
    """2 MultiSyncCollector worker processes (spawned: each imports torch and torchrl, most of this test's
    time; 88 s measured on the 2 shared cores at load average 11, start-up dominated)."""
    cfg = Config(data=str(tiny_store.path), out=str(tmp_path / "ppo"), predictor="none", use_prediction=False,
                 max_iters=2, num_envs=2, rollout_steps=8, epochs=1, minibatch_size=16, eval_every=2,
                 holdout_fraction=0.4, collector_workers=2, eval_per_scene=1, test_final=False)
    result = run(cfg)
    assert result["collector"] == "multi" and result["collector_workers"] == 2
    assert result["iters"] == 2 and result["frames"] == 2 * 2 * 2 * 8  # iters x workers x envs x steps


def test_collector_kind_is_checked():
    assert collector_kind(Config()) == "single" and collector_kind(Config(collector_workers=3)) == "multi"
    with pytest.raises(ValueError, match="collector_kind"):
        collector_kind(Config(collector_kind="ray"))


def test_evaluation_episodes_several_per_scene_reproducible():
    scenes = [random_scenario(i, num_tracks=12, num_steps=20, num_map_points=300, num_polylines=12)
              for i in range(3)]
    a = evaluation_episodes(scenes, per_scene=3, seed=1)
    assert a == evaluation_episodes(scenes, per_scene=3, seed=1)
    for sc in scenes:
        tracks = [t for sid, t in a if sid == sc.scenario_id]
        # The sdc first, then distinct tracks_to_predict vehicles logged from current_index to the end.
        whole = sc.valid[:, sc.current_index:].all(1) & (sc.object_type == 1)
        eligible = {int(t) for t in sc.tracks_to_predict if whole[t] and t != sc.sdc_index}
        assert tracks[0] == sc.sdc_index and len(set(tracks)) == len(tracks)
        assert set(tracks[1:]) <= eligible and len(tracks) == 1 + min(2, len(eligible))
    assert len(a) > len(scenes)
    draws = {tuple(evaluation_episodes(scenes, per_scene=2, seed=s)) for s in range(6)}
    assert len(draws) > 1  # the seed picks the vehicles


def test_episode_rows_repeat_exactly_with_forecasts(one_torch_thread):
    scenes = tiny_scenarios(2)
    episodes = evaluation_episodes(scenes, per_scene=2, seed=0)
    env = evaluation_env(3, data=scenes, predictor="default", terminate_on=())
    env_blind = MPPTorchEnv(1, seed=0, data=scenes, predictor="default")
    torch.manual_seed(0)
    actor, _ = make_actor_critic(env_blind.observation_spec, env_blind.action_spec, kind="set", use_prediction=True)
    first = episode_rows(env, policy_controller(actor), episodes)
    assert len(first) == len(episodes)
    assert episode_rows(env, policy_controller(actor), episodes) == first


def test_summarize_and_paired_difference():
    rows = [{"return": 1.0}, {"return": 3.0}]
    s = summarize(rows)
    assert s["return"] == 2.0 and s["return_se"] == pytest.approx(1.0) and s["episodes"] == 2.0
    d = paired_difference(rows, [{"return": 2.0}, {"return": 4.0}])
    assert d["return"] == 1.0 and d["return_se"] == 0.0
    with pytest.raises(ValueError, match="same episodes"):
        paired_difference(rows, rows[:1])


def test_best_checkpoint_selection_rule():
    initial = {"return": 1.0, "collision": 0.1}
    riskier = {"return": 3.0, "collision": 0.2}
    assert is_better(riskier, initial, initial, Config(collision_guard=False))
    assert not is_better(riskier, initial, initial, Config(collision_guard=True))
    assert is_better({"return": 2.0, "collision": 0.1}, initial, initial, Config(collision_guard=True))
    assert not is_better({"return": 0.5, "collision": 0.0}, initial, initial, Config(collision_guard=True))
