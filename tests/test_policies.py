"""Policies: shapes, permutation invariance and masking of the set policy, the prediction-blind twin,
deterministic mode, discrete heads, checkpoints, and TorchRL GymWrapper key compatibility."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from tensordict import TensorDict

from policies import ObservationLayout, deterministic, load_policy, make_actor_critic, save_policy

K, P, M, H = 6, 10, 3, 5


def observation_space() -> spaces.Dict:
    box = lambda *shape: spaces.Box(-100.0, 100.0, shape, np.float32)  # noqa: E731
    return spaces.Dict({
        "ego": box(7),
        "agents": box(K, 9),
        "agents_mask": spaces.MultiBinary(K),
        "road": box(P, 8),
        "road_mask": spaces.MultiBinary(P),
        "route": box(4, 2),
        "traffic_lights": box(2, 4),
        "prediction": spaces.Dict({
            "embedding": box(12),
            "means": box(K, M, H, 2),
            "covariances": box(K, M, H, 3),
            "probs": spaces.Box(0.0, 1.0, (K, M), np.float32),
            "mask": spaces.MultiBinary(K),
        }),
    })


ACTION_SPACE = spaces.Box(-1.0, 1.0, (2,), np.float32)


def observation_td(batch: tuple[int, ...] = (5,), seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)

    def rand(*shape):
        return torch.randn(*batch, *shape, generator=g) * 10

    def mask(n):
        m = torch.rand(*batch, n, generator=g) > 0.4
        m[..., 0] = True
        return m.to(torch.int8)

    agents_mask = mask(K)
    probs = torch.rand(*batch, K, M, generator=g)
    probs = probs / probs.sum(-1, keepdim=True) * agents_mask[..., None]
    td = TensorDict({
        "ego": rand(7), "agents": rand(K, 9) * agents_mask[..., None], "agents_mask": agents_mask,
        "road": rand(P, 8), "road_mask": mask(P), "route": rand(4, 2), "traffic_lights": rand(2, 4),
        "prediction": {
            "embedding": rand(12), "means": rand(K, M, H, 2), "covariances": rand(K, M, H, 3).abs(),
            "probs": probs, "mask": agents_mask.clone(),
        },
    }, batch_size=batch)
    return td


def loc_of(actor, td):
    with deterministic():
        return actor(td.clone())["loc"]


@pytest.mark.parametrize("kind", ["set", "mlp"])
@pytest.mark.parametrize("batch", [(5,), (3, 4)])
def test_shapes(kind, batch):
    torch.manual_seed(0)
    actor, critic = make_actor_critic(observation_space(), ACTION_SPACE, kind=kind)
    td = actor(observation_td(batch))
    assert td["action"].shape == (*batch, 2)
    assert td["action"].abs().max() <= 1.0
    assert td["action_log_prob"].shape == batch
    assert torch.isfinite(td["action_log_prob"]).all()
    assert critic(td)["state_value"].shape == (*batch, 1)


def permute_slots(td: TensorDict, agent_perm: torch.Tensor, road_perm: torch.Tensor) -> TensorDict:
    out = td.clone()
    for key in ["agents", "agents_mask", ("prediction", "means"), ("prediction", "covariances"),
                ("prediction", "probs"), ("prediction", "mask")]:
        out[key] = td[key][:, agent_perm]
    out["road"], out["road_mask"] = td["road"][:, road_perm], td["road_mask"][:, road_perm]
    return out


@pytest.mark.parametrize("use_prediction", [True, False])
def test_set_policy_is_permutation_invariant(use_prediction):
    torch.manual_seed(0)
    actor, critic = make_actor_critic(observation_space(), ACTION_SPACE, kind="set", use_prediction=use_prediction)
    td = observation_td()
    permuted = permute_slots(td, torch.randperm(K), torch.randperm(P))
    torch.testing.assert_close(loc_of(actor, td), loc_of(actor, permuted), rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        torch.testing.assert_close(critic(td.clone())["state_value"], critic(permuted)["state_value"],
                                   rtol=1e-5, atol=1e-5)


def test_set_policy_ignores_masked_slots():
    torch.manual_seed(0)
    actor, _ = make_actor_critic(observation_space(), ACTION_SPACE, kind="set")
    td = observation_td()
    changed = td.clone()
    agent_off = ~td["agents_mask"].bool()
    road_off = ~td["road_mask"].bool()
    assert agent_off.any() and road_off.any()
    changed["agents"][agent_off] = 1e3
    changed["road"][road_off] = -1e3
    changed["prediction", "means"][agent_off] = 500.0
    changed["prediction", "covariances"][agent_off] = 7.0
    torch.testing.assert_close(loc_of(actor, td), loc_of(actor, changed))
    # ...while a valid slot does change the output.
    changed["agents"][~agent_off] += 5.0
    assert not torch.allclose(loc_of(actor, td), loc_of(actor, changed))


def test_blind_twin_ignores_prediction_entirely():
    torch.manual_seed(0)
    aware, _ = make_actor_critic(observation_space(), ACTION_SPACE, kind="set", use_prediction=True)
    torch.manual_seed(0)
    blind, _ = make_actor_critic(observation_space(), ACTION_SPACE, kind="set", use_prediction=False)
    assert not any(isinstance(k, tuple) and k[0] == "prediction" for k in blind.in_keys)
    assert any(isinstance(k, tuple) and k[0] == "prediction" for k in aware.in_keys)
    td = observation_td()
    other = td.clone()
    other["prediction"] = observation_td(seed=1)["prediction"]
    torch.testing.assert_close(loc_of(blind, td), loc_of(blind, other))
    assert not torch.allclose(loc_of(aware, td), loc_of(aware, other))
    # No prediction key at all: the blind twin still runs.
    without = td.exclude("prediction")
    torch.testing.assert_close(loc_of(blind, td), loc_of(blind, without))
    # Same architecture but for the forecast branch.
    blind_names = {n for n, _ in blind.named_parameters()}
    aware_names = {n for n, _ in aware.named_parameters()}
    assert blind_names < aware_names
    assert all("forecast" in n or "mode_embed" in n or "embedding_" in n for n in aware_names - blind_names)


def test_forecasts_are_read_with_the_agent_row_they_describe():
    # Forecasts permuted between agent slots (the agents rows left in place) change the action: each forecast is
    # tied to its agent, not pooled as a separate set.
    from policies.observation import ObservationLayout, nested_key
    from policies.set_policy import SetEncoder

    torch.manual_seed(0)
    encoder = SetEncoder(ObservationLayout.from_space(observation_space())).eval()
    td = observation_td()
    td["agents_mask"][:] = 1
    td["prediction", "mask"][:] = 1
    shuffled = td.clone()
    perm = torch.roll(torch.arange(K), 1)
    for key in ("means", "covariances", "probs"):
        shuffled["prediction", key] = td["prediction", key][:, perm]

    def features(t):
        with torch.no_grad():
            return encoder(*[t[nested_key(k)] for k in encoder.in_keys])

    base = features(td)
    assert (base - features(shuffled)).abs().max() > 1e-3 * base.abs().max()  # exactly equal if not tied
    torch.testing.assert_close(base, features(td.clone()))


def test_forecast_features_show_the_departure_from_constant_velocity():
    from policies.set_policy import FORECAST_DT, forecast_mode_features, forecast_read_steps

    assert forecast_read_steps(30) == [4, 9, 14, 19, 24, 29]
    assert forecast_read_steps(7) == [4, 6]
    agents = torch.zeros(1, 2, 15)
    agents[0, :, 0:2] = torch.tensor([[10.0, 2.0], [-5.0, 0.0]])
    agents[0, :, 4:6] = torch.tensor([[3.0, 0.0], [0.0, 1.0]])
    t = (torch.arange(H) + 1.0) * FORECAST_DT
    cv = agents[0, :, None, 0:2] + agents[0, :, None, 4:6] * t[:, None]  # [K, H, 2]
    means = cv[None, :, None].repeat(1, 1, 3, 1, 1)  # [1, K, M, H, 2]: every mode on the CV path
    cov = torch.ones(1, 2, 3, H, 3) * 0.5
    steps = forecast_read_steps(H)
    feats = forecast_mode_features(agents, means, cov, steps).reshape(1, 2, 3, len(steps), 7)
    torch.testing.assert_close(feats[..., 0:2], torch.zeros_like(feats[..., 0:2]))  # no departure
    # 2 m to the left of the CV path at every step: departure 2 / t (symlog'd) in y.
    bent = means.clone()
    bent[..., 1] += 2.0
    feats = forecast_mode_features(agents, bent, cov, steps).reshape(1, 2, 3, len(steps), 7)
    t_read = t[steps]
    expected = torch.log1p(2.0 / t_read)
    torch.testing.assert_close(feats[0, 0, 0, :, 1], expected)


def test_aware_policy_needs_prediction_keys():
    blind_space = spaces.Dict({k: v for k, v in observation_space().spaces.items() if k != "prediction"})
    with pytest.raises(KeyError, match="use_prediction"):
        make_actor_critic(blind_space, ACTION_SPACE, kind="set", use_prediction=True)


def test_deterministic_mode_is_tanh_of_loc():
    torch.manual_seed(0)
    actor, _ = make_actor_critic(observation_space(), ACTION_SPACE, kind="set")
    td = observation_td()
    with deterministic():
        a1, a2 = actor(td.clone()), actor(td.clone())
    torch.testing.assert_close(a1["action"], a2["action"])
    torch.testing.assert_close(a1["action"], torch.tanh(a1["loc"]))
    sampled = actor(td.clone())["action"]
    assert not torch.allclose(sampled, a1["action"])


@pytest.mark.parametrize("one_hot", [False, True])
def test_categorical_head(one_hot):
    from torchrl.data import Categorical, OneHot

    torch.manual_seed(0)
    spec = OneHot(5) if one_hot else Categorical(5)
    actor, critic = make_actor_critic(observation_space(), spec, kind="set")
    td = actor(observation_td())
    if one_hot:
        assert td["action"].shape == (5, 5) and (td["action"].sum(-1) == 1).all()
    else:
        assert td["action"].shape == (5,) and ((td["action"] >= 0) & (td["action"] < 5)).all()
    with deterministic():
        det = actor(observation_td())
    best = det["logits"].argmax(-1)
    torch.testing.assert_close(det["action"].argmax(-1) if one_hot else det["action"], best)


@pytest.mark.parametrize("kind", ["set", "mlp"])
def test_checkpoint_round_trip(tmp_path, kind):
    torch.manual_seed(0)
    actor, critic = make_actor_critic(observation_space(), ACTION_SPACE, kind=kind, use_prediction=False)
    path = save_policy(tmp_path / "policy.pt", actor, critic, extra={"step": 3})
    actor2, critic2, extra = load_policy(path)
    assert extra == {"step": 3}
    assert actor2.policy_config == actor.policy_config
    td = observation_td()
    torch.testing.assert_close(loc_of(actor, td), loc_of(actor2, td))
    with torch.no_grad():
        torch.testing.assert_close(critic(td.clone())["state_value"], critic2(td.clone())["state_value"])


def test_load_rejects_bad_file(tmp_path):
    bad = tmp_path / "bad.pt"
    torch.save({"hello": 1}, bad)
    with pytest.raises(ValueError, match="bad.pt"):
        load_policy(bad)


class _DictEnv(gym.Env):
    """A tiny env with the MPPReplay observation layout, to check the keys TorchRL's GymWrapper exposes."""

    def __init__(self):
        self.observation_space = observation_space()
        self.action_space = ACTION_SPACE

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.observation_space.seed(seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        assert self.action_space.contains(np.asarray(action, np.float32))
        return self.observation_space.sample(), 0.0, False, False, {}


@pytest.mark.parametrize("kind", ["set", "mlp"])
def test_reads_gymwrapper_keys(kind):
    from torchrl.envs import GymWrapper

    env = GymWrapper(_DictEnv())
    layout = ObservationLayout.from_spec(env.observation_spec)
    assert layout == ObservationLayout.from_space(observation_space())
    actor, critic = make_actor_critic(env.observation_spec, env.action_spec, kind=kind)
    rollout = env.rollout(4, actor)
    assert rollout["action"].shape == (4, 2)
    assert critic(rollout)["state_value"].shape == (4, 1)


@pytest.mark.parametrize("read_embedding", [False, True])
def test_the_predictor_embedding_is_read_only_when_asked(read_embedding):
    torch.manual_seed(0)
    actor, _ = make_actor_critic(observation_space(), ACTION_SPACE, kind="set", read_embedding=read_embedding)
    assert (("prediction", "embedding") in actor.in_keys) == read_embedding
    td = observation_td()
    other = td.clone()
    other["prediction", "embedding"] = observation_td(seed=3)["prediction", "embedding"]
    same = torch.allclose(loc_of(actor, td), loc_of(actor, other))
    assert same != read_embedding


def test_symlog_is_sign_times_log1p_with_and_without_grad():
    from policies.observation import symlog

    x = torch.tensor([-1e6, -3.5, -1e-7, -0.0, 0.0, 2e-9, 0.7, 42.0, 1e30])
    expected = torch.sign(x) * torch.log1p(x.abs())
    assert torch.equal(symlog(x.clone()), expected)
    y = x.clone().requires_grad_(True)
    out = symlog(y)
    out.sum().backward()
    assert torch.equal(out.detach(), expected)
    z = x.clone().requires_grad_(True)
    (torch.sign(z) * torch.log1p(z.abs())).sum().backward()
    assert torch.equal(y.grad, z.grad)
    assert torch.equal(x, torch.tensor([-1e6, -3.5, -1e-7, -0.0, 0.0, 2e-9, 0.7, 42.0, 1e30]))  # input untouched
