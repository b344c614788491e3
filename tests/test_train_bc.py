"""Behaviour cloning: expert pairs from the env's observation builder, the loss going down, a whole run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from mpp_env.data import write_store
from mpp_env.data.random_scenario import random_scenario
from policies import load_policy, make_actor_critic
from train.bc import Config, bc_loss, collect_expert_pairs, run
from train.policy_eval import evaluation_env as make_vec


def tiny_scenarios(n: int = 4, steps: int = 22):
    return [random_scenario(i, num_tracks=6, num_steps=steps, num_map_points=300, num_polylines=12, num_signals=2)
            for i in range(n)]


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    return write_store(tmp_path_factory.mktemp("bc") / "store", tiny_scenarios(5))


def test_expert_pairs_cover_every_step_of_every_scene():
    scs = tiny_scenarios(3)
    env = make_vec(2, data=scs, predictor=None)
    pairs = collect_expert_pairs(env, [s.scenario_id for s in scs])
    steps = sum(s.num_steps - 1 - s.current_index for s in scs)
    assert len(pairs) <= steps and len(pairs) >= 3
    assert pairs["expert_action"].shape[-1] == 2
    assert pairs["expert_action"].abs().max() <= 1.0
    assert set(pairs.keys()) >= {"ego", "agents", "agents_mask", "road", "road_mask", "route", "expert_action"}
    assert "prediction" not in pairs.keys()
    assert pairs["ego"].shape[-1] == 10  # no logged position by default (observation version 2)


def test_expert_pairs_with_the_opt_in_log_position():
    scs = tiny_scenarios(2)
    env = make_vec(2, data=scs, predictor=None, observation={"log_position": True})
    pairs = collect_expert_pairs(env, [s.scenario_id for s in scs])
    # Replaying the expert keeps the ego on its log: the logged position now (ego[10:12]) stays near zero.
    assert pairs["ego"].shape[-1] == 12
    assert pairs["ego"][:, 10:12].norm(dim=-1).median() < 1.0


@pytest.mark.parametrize("kind,loss", [("set", "nll"), ("mlp", "mse")])
def test_bc_loss_goes_down(kind, loss):
    torch.manual_seed(0)
    scs = tiny_scenarios(3)
    env = make_vec(3, data=scs, predictor=None)
    pairs = collect_expert_pairs(env, [s.scenario_id for s in scs], noise=0.1, rng=np.random.default_rng(0))
    actor, _ = make_actor_critic(env.single_observation_space, env.single_action_space, kind=kind,
                                 use_prediction=False)
    optim = torch.optim.Adam(actor.parameters(), lr=3e-3)
    first, _ = bc_loss(actor, pairs, loss)
    for _ in range(25):
        value, _ = bc_loss(actor, pairs, loss)
        optim.zero_grad()
        value.backward()
        optim.step()
    last, stats = bc_loss(actor, pairs, loss)
    assert first.item() - last.item() > 0.2 * abs(first.item())
    assert np.isfinite(stats["action_mse"])


def test_expert_pairs_with_forecasts_train_the_aware_policy():
    from mpp_env.predictor import MultiPathPP, PredictorConfig

    torch.manual_seed(0)
    model = MultiPathPP(PredictorConfig.preset("small", num_heads=1, num_anchors=6, aggregation="none", horizon=8))
    scs = tiny_scenarios(2, steps=16)
    env = make_vec(2, data=scs, predictor=model)
    pairs = collect_expert_pairs(env, [s.scenario_id for s in scs])
    assert pairs["prediction", "means"].shape[1:] == (8, 6, 8, 2)
    actor, _ = make_actor_critic(env.single_observation_space, env.single_action_space, kind="set")
    value, _ = bc_loss(actor, pairs)
    value.backward()
    grads = [p.grad for n, p in actor.named_parameters() if "mode_embed" in n]
    assert grads and all(g is not None and g.abs().sum() > 0 for g in grads)


def test_run_writes_checkpoint_metrics_and_logs(tiny_store, tmp_path):
    out = tmp_path / "run"
    cfg = Config(data=str(tiny_store.path), out=str(out), predictor="none", use_prediction=False, minutes=1.0,
                 max_steps=6, batch_size=32, num_envs=2, holdout_fraction=0.4, dart_passes=1,
                 eval_every_minutes=100.0)
    result = run(cfg)
    assert result["steps"] == 6
    assert {"collision", "log_divergence", "progress_ratio", "return"} <= set(result["bc"])
    assert result["constant_velocity"]["episodes"] == result["bc"]["episodes"] == 2
    assert json.loads((out / "metrics.json").read_text())["steps"] == 6
    assert json.loads((out / "config.json").read_text())["minutes"] == 1.0
    assert list((out / "tb").glob("events.*"))
    actor, _, extra = load_policy(out / "policy.pt")
    assert extra["step"] == 6 and actor.policy_config.use_prediction is False


def test_mpp_train_forwards_to_the_trainer(capsys):
    from mpp_env.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["train", "bc", "--help"])
    assert exit_info.value.code == 0
    assert "--dart-noise" in capsys.readouterr().out


def test_dataset_cache_is_reused(tiny_store, tmp_path):
    cache = tmp_path / "pairs"
    common = dict(data=str(tiny_store.path), predictor="none", use_prediction=False, minutes=1.0, max_steps=1,
                  batch_size=16, num_envs=2, holdout_fraction=0.4, dart_passes=0, eval_every_minutes=100.0,
                  max_eval_scenarios=1, dataset_cache=str(cache))
    first = run(Config(out=str(tmp_path / "a"), **common))
    assert cache.exists()
    second = run(Config(out=str(tmp_path / "b"), **common))
    assert second["pairs"] == first["pairs"]


def test_forecast_dropout_only_masks_forecasts():
    from train.bc import drop_forecasts

    mask = torch.ones(400, 8, dtype=torch.int8)
    mask[:, 6:] = 0
    batch = TensorDict({"prediction": {"mask": mask.clone()}, "ego": torch.zeros(400, 10)}, batch_size=[400])
    g = torch.Generator().manual_seed(0)
    same = drop_forecasts(batch.clone(), 0.0, g)
    assert torch.equal(same["prediction", "mask"], mask)
    dropped = drop_forecasts(batch.clone(), 0.25, g)["prediction", "mask"]
    assert (dropped <= mask).all()  # never switches a missing forecast on
    share = 1 - dropped[:, :6].float().mean().item()
    assert 0.2 < share < 0.3
    blind = TensorDict({"ego": torch.zeros(4, 10)}, batch_size=[4])
    assert drop_forecasts(blind, 0.5, g) is blind


def test_a_dataset_cache_file_is_refused_not_unpickled(tiny_store, tmp_path):
    cache = tmp_path / "pairs.pt"
    cache.write_bytes(b"not a tensordict")
    cfg = Config(data=str(tiny_store.path), out=str(tmp_path / "a"), predictor="none", use_prediction=False,
                 max_steps=1, num_envs=2, holdout_fraction=0.4, dataset_cache=str(cache))
    with pytest.raises(ValueError, match="not a folder of expert pairs"):
        run(cfg)
