"""PPO end to end on the batched env (TorchRL Collector, GAE, ClipPPOLoss), and the TorchRL env under it."""

from __future__ import annotations

import json

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from mpp_env.data import write_store
from mpp_env.data.random_scenario import random_scenario
from policies import load_policy, make_actor_critic, save_policy
from train.ppo import Config, run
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
    assert td["ego"].shape == (3, 12) and td["done"].shape == (3, 1)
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
