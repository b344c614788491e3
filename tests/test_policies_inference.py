"""policies.inference: a checkpoint's deterministic actor as plain PyTorch gives the TorchRL actor's actions
(under `deterministic()`) exactly, and loads without importing TorchRL or TensorDict."""

import pytest
import torch
from gymnasium import spaces
from helpers import modules_loaded_after
from test_policies import ACTION_SPACE, observation_space, observation_td

from policies import deterministic, load_inference_actor, load_policy, make_actor_critic, save_policy
from policies.checkpoint import PolicyCheckpointError


def torchrl_action(actor, td):
    with deterministic():
        return actor(td.clone())["action"]


@pytest.mark.parametrize("kind", ["set", "mlp"])
@pytest.mark.parametrize("use_prediction", [True, False])
def test_inference_actor_gives_the_torchrl_actors_deterministic_action(tmp_path, kind, use_prediction):
    torch.manual_seed(0)
    actor, critic = make_actor_critic(observation_space(), ACTION_SPACE, kind=kind, use_prediction=use_prediction)
    with torch.no_grad():  # one action dim far enough out that tanh saturates, where the safe tanh's clip matters
        actor.module[0].module.loc.bias.copy_(torch.tensor([12.0, 0.0]))
    path = save_policy(tmp_path / "p.pt", actor, critic)
    fast = load_inference_actor(path)
    td = observation_td((7,), seed=3)
    want = torchrl_action(actor, td)
    assert (want.abs() == 1.0 - torch.finfo(torch.float32).resolution).any()
    assert torch.equal(fast(td.to_dict()), want)
    assert fast.policy_config == actor.policy_config


def test_bounded_actions_are_scaled_as_torchrl_scales_them(tmp_path):
    torch.manual_seed(1)
    box = spaces.Box(torch.tensor([-2.0, 0.0]).numpy(), torch.tensor([3.0, 0.5]).numpy())
    actor, critic = make_actor_critic(observation_space(), box, kind="set")
    fast = load_inference_actor(save_policy(tmp_path / "p.pt", actor, critic))
    td = observation_td((9,), seed=4)
    assert torch.equal(fast(td.to_dict()), torchrl_action(actor, td))


@pytest.mark.parametrize("one_hot", [False, True])
def test_discrete_policies_take_the_most_likely_action(tmp_path, one_hot):
    from torchrl.data import Categorical, OneHot

    torch.manual_seed(2)
    actor, critic = make_actor_critic(observation_space(), OneHot(5) if one_hot else Categorical(5), kind="set")
    fast = load_inference_actor(save_policy(tmp_path / "p.pt", actor, critic))
    td = observation_td((6,), seed=5)
    assert torch.equal(fast(td.to_dict()), torchrl_action(actor, td))


def test_the_shipped_policies_load_as_they_drive(tmp_path):
    from mpp_env.cli.demo_job import shipped_checkpoint

    for name in ("set_aware.pt", "set_blind.pt"):
        actor, _, _ = load_policy(shipped_checkpoint(name))
        fast = load_inference_actor(shipped_checkpoint(name))
        assert fast.policy_config == actor.policy_config
        torchrl_params = dict(actor.module[0].module.named_parameters())
        assert all(torch.equal(p, torchrl_params[k]) for k, p in fast.head.named_parameters())


def test_a_file_that_is_not_a_policy_is_named_in_the_error(tmp_path):
    bad = tmp_path / "bad.pt"
    torch.save({"version": 2, "config": {"observation": {}, "action": {"type": "continuous", "dim": 2,
                                                                      "low": [-1, -1], "high": [1, 1]}},
                "actor": {"nope": torch.zeros(1)}}, bad)
    with pytest.raises(PolicyCheckpointError, match="bad.pt"):
        load_inference_actor(bad)


def test_loading_the_inference_actor_imports_neither_torchrl_nor_tensordict():
    code = ("from policies import load_inference_actor\nfrom mpp_env.cli.demo_job import shipped_checkpoint\n"
            "load_inference_actor(shipped_checkpoint('set_aware.pt'))")
    assert modules_loaded_after(code, ("torchrl", "tensordict")) == [False, False]
    code = code.replace("load_inference_actor", "load_policy")  # the TorchRL actor, for contrast
    assert modules_loaded_after(code, ("torchrl", "tensordict")) == [True, True]


def test_a_policy_is_served_the_forecast_refresh_its_checkpoint_names(tmp_path):
    """`serving_env_options`: the checkpoint's serving choice (`extra["env_options"]`), else its training config's
    forecast_every, carried by the inference actor, the benchmark's agent and the demo's env."""
    from mpp_env.bench.agents import build_agent, parse_agent
    from mpp_env.cli.demo_job import make_env
    from policies import serving_env_options

    torch.manual_seed(0)
    actor, critic = make_actor_critic(observation_space(), ACTION_SPACE, kind="set")
    every3 = save_policy(tmp_path / "e3.pt", actor, critic, extra={"config": {"forecast_every": 3, "seed": 0}})
    plain = save_policy(tmp_path / "plain.pt", actor, critic, extra={"steps": 10})
    assert load_inference_actor(every3).env_options == {"forecast_every": 3}
    assert load_inference_actor(plain).env_options == {}
    assert serving_env_options(load_policy(every3)[2]) == {"forecast_every": 3}
    assert serving_env_options({"config": {"forecast_every": 0}}) == {} == serving_env_options(None)
    served = {"config": {"forecast_every": 1}, "env_options": {"forecast_every": 2}}
    assert serving_env_options(served) == {"forecast_every": 2}
    assert serving_env_options({"config": {"forecast_every": 3}, "env_options": {}}) == {"forecast_every": 3}
    assert build_agent(parse_agent(f"a={every3}")).env_options == {"forecast_every": 3}
    env, why = make_env("default", True, load_inference_actor(every3).env_options)
    assert env is not None, why
    assert env.unwrapped.cfg.forecast_every == 3
    env.close()
