"""Joint predictor + policy training: the transform IS the env's predictor, the trainer runs and writes both
checkpoints, --freeze-predictor keeps the predictor bit-identical, and the policy loss alone reaches the encoder."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from mpp_env.data import write_store
from mpp_env.data.random_scenario import random_scenario
from mpp_env.predictor import MultiPathPP
from policies import load_policy, make_actor_critic
from train.joint import Config, joint_loss, run
from train.prediction_transform import FEATURES, PREDICTION, PREDICTION_KEYS, PredictionTransform, PredictorFeaturesEnv
from train.torchrl_env import MPPTorchEnv


def tiny_scenarios(n: int = 5, steps: int = 50):
    return [random_scenario(i, num_tracks=10, num_steps=steps, num_map_points=300, num_polylines=12, num_signals=2)
            for i in range(n)]


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    return write_store(tmp_path_factory.mktemp("joint") / "store", tiny_scenarios())


def transformed_env(model, num_envs: int = 3, freeze: bool = False, seed: int = 0):
    base = PredictorFeaturesEnv(num_envs, model.cfg.features, seed=seed, data=tiny_scenarios())
    return TransformedEnv(base, PredictionTransform(model, freeze=freeze))


def test_transform_output_equals_the_env_prediction_observation(one_torch_thread):
    model = MultiPathPP.from_pretrained("default")
    env = transformed_env(model)
    check_env_specs(env)
    env.set_seed(0)
    reference = MPPTorchEnv(3, seed=0, data=tiny_scenarios(), predictor=model)
    reference.venv.forecaster.road_refresh = 1  # fresh road encodings every step, as the transform computes them
    td, ref = env.reset(), reference.reset()
    torch.manual_seed(0)
    for step in range(4):
        assert td[PREDICTION, "mask"].sum() > 0
        for key in PREDICTION_KEYS:
            torch.testing.assert_close(td[PREDICTION, key], ref[PREDICTION, key], atol=1e-5, rtol=0,
                                       msg=f"{key} at step {step}")
        action = torch.rand(3, 2) * 2 - 1
        td["action"], ref["action"] = action, action.clone()
        td, ref = env.step(td)["next"], reference.step(ref)["next"]
    assert set(env.observation_spec[PREDICTION].keys()) == set(PREDICTION_KEYS)


def small_run_config(tiny_store, out, **changes) -> Config:
    fields = dict(data=str(tiny_store.path), out=str(out), init="", width=16, num_blocks=1, max_iters=2, num_envs=2,
                  rollout_steps=8, epochs=1, minibatch_size=8, predictor_batch_size=8, eval_every=1,
                  holdout_fraction=0.4, max_val_windows=20)
    return Config(**{**fields, **changes})


def test_joint_run_writes_both_checkpoints_with_finite_losses_and_trains_the_predictor(tiny_store, tmp_path,
                                                                                    one_torch_thread):
    out = tmp_path / "joint"
    result = run(small_run_config(tiny_store, out, lambda_nll=1.0))
    assert result["iters"] == 2 and result["frames"] == 32
    for key in ("before", "after"):
        assert {"return", "collision", "predictor_minFDE6", "predictor_minADE6"} <= set(result[key])
        assert np.isfinite(result[key]["predictor_minFDE6"])
    rows = [json.loads(line) for line in (out / "scalars.jsonl").read_text().splitlines()]
    train_rows = [r for r in rows if "train/loss_critic" in r]
    assert len(train_rows) == 2
    for r in train_rows:
        for k in ("train/loss_objective", "train/loss_critic", "train/predictor_nll"):
            assert np.isfinite(r[k]), k
    assert any("eval/predictor_minFDE6" in r for r in rows)
    _, _, extra = load_policy(out / "policy.pt")
    assert extra["iter"] == 2
    trained = MultiPathPP.from_pretrained(out / "predictor.pt")
    pretrained = MultiPathPP.from_pretrained("default")
    changed = [k for k, v in pretrained.state_dict().items() if not torch.equal(v, trained.state_dict()[k])]
    assert any(k.startswith("history_encoder") for k in changed)


def test_frozen_predictor_stays_bit_identical(tiny_store, tmp_path, one_torch_thread):
    out = tmp_path / "frozen"
    run(small_run_config(tiny_store, out, freeze_predictor=True, max_iters=1, critic_warmup_iters=0))
    trained = MultiPathPP.from_pretrained(out / "predictor.pt").state_dict()
    for k, v in MultiPathPP.from_pretrained("default").state_dict().items():
        assert torch.equal(v, trained[k]), k


def _minibatch_loss(freeze: bool, rows: str = "ego"):
    torch.manual_seed(0)
    model = MultiPathPP.from_pretrained("default")
    env = transformed_env(model, num_envs=2, freeze=freeze)
    actor, critic = make_actor_critic(env.observation_spec, env.action_spec, kind="set", use_prediction=True,
                                      width=16, num_blocks=1, read_embedding=rows == "ego")
    with torch.no_grad():
        data = env.rollout(6, actor)
        GAE(gamma=0.99, lmbda=0.95, value_network=critic, average_gae=False, deactivate_vmap=True)(data)
    loss_module = ClipPPOLoss(actor, critic, normalize_advantage=True)
    transform = env.transform
    flat = data.exclude(("next", FEATURES)).reshape(-1)
    # Recomputed with gradients, the forecasts are the collected ones (same weights; other batch sizes round apart).
    again = transform.forecast(flat.clone(), grad=True, rows=rows)
    for key in PREDICTION_KEYS:
        torch.testing.assert_close(again[PREDICTION, key].detach(), flat[PREDICTION, key], atol=1e-4, rtol=1e-4)
    loss, terms = joint_loss(flat, loss_module, transform, predictor_batch=None, lambda_nll=0.0, rows=rows)
    loss.backward()
    return model, terms


@pytest.mark.parametrize("rows", ["ego", "all"])
def test_policy_loss_alone_reaches_the_predictor_encoder(rows, one_torch_thread):
    model, terms = _minibatch_loss(freeze=False, rows=rows)
    assert "predictor_nll" not in terms  # lambda 0: the gradient comes from the PPO loss only
    grads = [p.grad for n, p in model.named_parameters() if n.startswith(("history_encoder", "road_encoder"))]
    assert grads and all(g is not None for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0
    decoder = [p.grad for n, p in model.named_parameters() if n.startswith("decoder")]
    # Only `all` recomputes the K agents' forecasts, so only then does the policy loss reach the decoder.
    assert any(g is not None and float(g.abs().sum()) > 0 for g in decoder) == (rows == "all")


def test_policy_grad_rows_follow_what_the_policy_reads():
    from types import SimpleNamespace

    from train.joint import policy_grad_rows

    reads, ignores = (SimpleNamespace(policy_config=SimpleNamespace(read_embedding=r)) for r in (True, False))
    assert policy_grad_rows("auto", reads) == "ego" and policy_grad_rows("auto", ignores) == "all"
    assert policy_grad_rows("all", reads) == "all"
    with pytest.raises(ValueError, match="cannot reach the predictor"):
        policy_grad_rows("ego", ignores)


def test_frozen_predictor_gets_no_gradient(one_torch_thread):
    frozen, _ = _minibatch_loss(freeze=True)
    assert all(p.grad is None and not p.requires_grad for p in frozen.parameters())
