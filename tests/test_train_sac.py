"""SAC end to end on the batched env (Collector, replay buffer, SACLoss, SoftUpdate) and its Q-networks."""

from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict

from mpp_env.data import write_store
from mpp_env.data.store import ScenarioStore
from policies import PolicyConfig, load_policy, make_actor_critic, save_policy
from policies.observation import ObservationLayout, nested_key
from policies.qvalue import copy_actor_encoder, qvalue_network
from train.sac import Config, run
from train.torchrl_env import MPPTorchEnv

SET_AWARE = "policies/checkpoints/set_aware.pt"
LOSSES = ("train/loss_actor", "train/loss_qvalue", "train/loss_alpha", "train/alpha", "train/entropy")


@pytest.fixture(scope="module")
def four_scenes(tmp_path_factory):
    default = ScenarioStore("default")
    return write_store(tmp_path_factory.mktemp("sac") / "store", [default[i] for i in range(4)])


def tiny_config(store, out, **overrides) -> Config:
    """3 training scenes, 1 held out, the prediction-blind mlp policy, a few updates of batch 8."""
    base = dict(data=str(store.path), out=str(out), predictor="none", use_prediction=False, kind="mlp",
                max_iters=3, num_envs=2, steps_per_iter=4, updates_per_iter=2, batch_size=8, warmup_frames=8,
                buffer_size=64, q_hidden=16, holdout_fraction=0.25, eval_every=2)
    return Config(**{**base, **overrides})


def scalar_rows(out) -> list[dict]:
    return [json.loads(line) for line in (out / "scalars.jsonl").read_text().splitlines()]


def random_observation(layout: ObservationLayout, batch: int) -> TensorDict:
    data = {}
    for key, shape in layout:
        value = torch.ones(batch, *shape) if key[-1].endswith("mask") else torch.randn(batch, *shape)
        data[nested_key(key)] = value
    return TensorDict(data, batch_size=[batch])


def test_sac_iterations_end_to_end(four_scenes, tmp_path, one_torch_thread):
    out = tmp_path / "sac"
    result = run(tiny_config(four_scenes, out))
    assert result["iters"] == 3 and result["frames"] == 24 and result["updates"] == 6
    for key in ("before", "after", "constant_velocity"):
        assert {"return", "progress_ratio", "collision", "log_divergence"} <= set(result[key])
    assert json.loads((out / "metrics.json").read_text())["updates"] == 6
    rows = [r for r in scalar_rows(out) if "train/loss_qvalue" in r]
    assert len(rows) == 3
    assert all(math.isfinite(r[k]) for r in rows for k in LOSSES)
    assert (out / "curves.png").stat().st_size > 0 and list((out / "tb").glob("events.*"))
    actor, _, extra = load_policy(out / "policy.pt")
    assert extra["iter"] == 3 and actor.policy_config.kind == "mlp"
    state = torch.load(out / "sac_state.pt", weights_only=True)
    assert any("target_qvalue" in k for k in state["loss_module"])


def test_sac_same_seed_same_first_losses(four_scenes, tmp_path, one_torch_thread):
    firsts = []
    for name in ("a", "b"):
        run(tiny_config(four_scenes, tmp_path / name, max_iters=1))
        firsts.append(next(r for r in scalar_rows(tmp_path / name) if "train/loss_qvalue" in r))
    assert all(firsts[0][k] == firsts[1][k] for k in LOSSES)


def test_sac_from_checkpoint_fits_q_first(four_scenes, tmp_path, one_torch_thread):
    env = MPPTorchEnv(2, seed=0, data=[four_scenes[0]], predictor=None, observation={"prediction": False})
    torch.manual_seed(0)
    actor, critic = make_actor_critic(env.observation_spec, env.action_spec, kind="mlp", use_prediction=False)
    init = save_policy(tmp_path / "bc.pt", actor, critic)
    result = run(tiny_config(four_scenes, tmp_path / "sac", init=str(init), max_iters=2, q_warmup_updates=100))
    assert result["updates"] == 4
    tuned, _, _ = load_policy(tmp_path / "sac" / "policy.pt")
    # Only Q-network updates so far: the actor's weights are those of the checkpoint.
    for (n, a), (_, b) in zip(actor.state_dict().items(), tuned.state_dict().items()):
        torch.testing.assert_close(a, b, msg=n)


def test_sac_from_checkpoint_then_trains_the_actor_with_the_anchor(four_scenes, tmp_path, one_torch_thread):
    env = MPPTorchEnv(2, seed=0, data=[four_scenes[0]], predictor=None, observation={"prediction": False})
    torch.manual_seed(0)
    actor, critic = make_actor_critic(env.observation_spec, env.action_spec, kind="mlp", use_prediction=False)
    init = save_policy(tmp_path / "bc.pt", actor, critic)
    run(tiny_config(four_scenes, tmp_path / "sac", init=str(init), max_iters=2, q_warmup_updates=2,
                    max_eval_scenarios=1))
    rows = [r for r in scalar_rows(tmp_path / "sac") if "train/loss_qvalue" in r]
    assert "train/bc_anchor" not in rows[0]  # Q warm-up only
    assert math.isfinite(rows[1]["train/bc_anchor"]) and rows[1]["train/bc_anchor"] >= 0
    tuned, _, _ = load_policy(tmp_path / "sac" / "policy.pt")
    changed = [not torch.equal(a, b) for a, b in zip(actor.state_dict().values(), tuned.state_dict().values())]
    assert any(changed)


@pytest.mark.parametrize("kind", ["set", "mlp"])
def test_qvalue_shape_and_action_dependence(kind, one_torch_thread):
    actor, _, _ = load_policy(SET_AWARE)  # the shipped observation layout, forecasts included
    config = PolicyConfig.from_dict({**actor.policy_config.to_dict(), "kind": kind, "hidden": [32, 32]})
    torch.manual_seed(0)
    q = qvalue_network(config, hidden=(16, 16))
    assert q.out_keys == ["state_action_value"] and q.in_keys[-1] == "action"
    assert (("prediction", "means") in q.in_keys) == config.use_prediction
    td = random_observation(config.layout, 5)
    td["action"] = torch.zeros(5, 2)
    q0 = q(td.clone())["state_action_value"]
    td["action"] = torch.full((5, 2), 0.7)
    q1 = q(td.clone())["state_action_value"]
    assert q0.shape == (5, 1) and torch.isfinite(q0).all()
    assert not torch.allclose(q0, q1)
    with pytest.raises(ValueError, match="action of shape"):
        q(td.set("action", torch.zeros(5, 3)))


def test_qvalue_encoder_copied_from_actor(one_torch_thread):
    actor, _, _ = load_policy(SET_AWARE)
    q = qvalue_network(actor.policy_config)
    copy_actor_encoder(q, actor)
    source = actor.module[0].module.encoder.state_dict()
    for name, value in q.module.encoder.state_dict().items():
        torch.testing.assert_close(value, source[name], msg=name)
    assert value.data_ptr() != source[name].data_ptr()  # a copy, not tied weights


def test_qvalue_rejects_discrete_actions():
    config = PolicyConfig(observation={"ego": [12]}, action={"type": "discrete", "n": 5, "one_hot": False},
                          kind="mlp", use_prediction=False)
    with pytest.raises(ValueError, match="continuous"):
        qvalue_network(config)
