"""MPPReplay's batched engine as a native TorchRL env: batch [num_envs], the observation's nested keys intact,
and per-scene partial resets (what TorchRL's collectors send).

Why not `GymWrapper(make_vec(...))`: TorchRL accepts only SAME_STEP or DISABLED autoreset from a gymnasium
VectorEnv, and MPPVectorEnv autoresets on the next step. This env drives the vector env's SceneBatch
directly (the same engine, observation builder and forecaster), so nothing is simulated differently.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from mpp_env.envs.batch import choose_controlled
from mpp_env.envs.observation import build_observation
from mpp_env.envs.vector import make_vec

# Episode metrics copied into every step's output (read where an episode ends), under ("episode", name).
EPISODE_METRICS = ("collision", "offroad", "goal_reached", "progress", "progress_ratio", "log_divergence")


def spec_from_space(space: spaces.Space, batch: tuple[int, ...], device: Any = "cpu") -> Any:
    """A TorchRL spec of gymnasium `space` with leading `batch` dims (Dict -> Composite, nested)."""
    if isinstance(space, spaces.Dict):
        return Composite({k: spec_from_space(v, batch, device) for k, v in space.spaces.items()},
                         shape=torch.Size(batch), device=device)
    if isinstance(space, spaces.Box):
        low = torch.as_tensor(np.broadcast_to(space.low, batch + space.shape).copy())
        high = torch.as_tensor(np.broadcast_to(space.high, batch + space.shape).copy())
        return Bounded(low, high, shape=batch + space.shape, dtype=torch.float32, device=device)
    if isinstance(space, spaces.MultiBinary):
        n = int(np.prod(space.shape))
        return Binary(n=n, shape=batch + tuple(space.shape), dtype=torch.int8, device=device)
    raise TypeError(f"unsupported observation space {space!r}")


class MPPTorchEnv(EnvBase):
    """`num_envs` MPPReplay scenes as one TorchRL env; keyword arguments as for `mpp_env.make_vec`.

    Each (partial) reset draws the next scenarios with the env's seed. Outputs per step: the observation
    keys, `reward`, `done`/`terminated`/`truncated` and ("episode", metric) for the episode so far.
    """

    def __init__(self, num_envs: int = 8, device: Any = "cpu", seed: int | None = None, **env_kwargs: Any):
        self.venv = make_vec(num_envs, **env_kwargs)
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        self.num_envs = num_envs
        self.engine = self.venv.engine
        batch = (num_envs,)
        observation = spec_from_space(self.venv.single_observation_space, batch, device)
        observation["episode"] = Composite({m: Unbounded(shape=batch, dtype=torch.float32, device=device)
                                            for m in EPISODE_METRICS}, shape=batch, device=device)
        self.observation_spec = observation
        adim = int(self.venv.single_action_space.shape[0])
        self.action_spec = Bounded(-1.0, 1.0, shape=(num_envs, adim), dtype=torch.float32, device=device)
        self.reward_spec = Unbounded(shape=(num_envs, 1), dtype=torch.float32, device=device)
        self.done_spec = Composite(
            {k: Categorical(2, shape=(num_envs, 1), dtype=torch.bool, device=device)
             for k in ("done", "terminated", "truncated")}, shape=batch, device=device,
        )
        self._rng = np.random.default_rng(seed)
        self._loaded = False

    # ---- helpers ------------------------------------------------------------------------
    def _observation_td(self) -> TensorDict:
        obs = build_observation(self.engine, self.venv.with_prediction)
        metrics = self.engine.metrics.result()

        def first_agent(tree: Any) -> Any:
            if isinstance(tree, dict):
                return {k: first_agent(v) for k, v in tree.items()}
            return torch.as_tensor(np.ascontiguousarray(tree[:, 0]))

        data = first_agent(obs)
        data["episode"] = {m: torch.as_tensor(np.asarray(metrics[m][:, 0], np.float32)) for m in EPISODE_METRICS}
        return TensorDict(data, batch_size=self.batch_size, device=self.device)

    def _load(self, slots: list[int]) -> None:
        source = self.venv.source
        scenarios = [source[int(i)] for i in self._rng.integers(len(source), size=len(slots))]
        ctrl = [choose_controlled(sc, self.venv.cfg.agent, self._rng) for sc in scenarios]
        self.engine.load(slots, scenarios, ctrl)

    # ---- EnvBase ------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        if tensordict is not None and "_reset" in tensordict.keys() and self._loaded:
            slots = torch.nonzero(tensordict["_reset"].reshape(self.num_envs)).reshape(-1).tolist()
        else:
            slots = list(range(self.num_envs))
        if slots:
            self._load(slots)
            self._loaded = True
        out = self._observation_td()
        false = torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict["action"].detach().cpu().numpy().astype(np.float64)
        result = self.engine.step(actions.reshape(self.num_envs, 1, -1))
        out = self._observation_td()
        terminated = torch.as_tensor(result["terminated"][:, :1].copy(), device=self.device)
        truncated = torch.as_tensor(result["truncated"][:, :1].copy(), device=self.device)
        out.update({
            "reward": torch.as_tensor(result["reward"][:, :1], dtype=torch.float32, device=self.device),
            "terminated": terminated, "truncated": truncated, "done": terminated | truncated,
        })
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
