"""MPPReplay's batched engine as native TorchRL envs: batch [num_envs], the observation's nested keys intact,
and per-scene partial resets (what TorchRL's collectors send). `MPPTorchEnv` drives one vehicle per scene;
`MPPMultiAgentTorchEnv` every vehicle of each scene (the batched multi-agent env) as one masked group.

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
from mpp_env.envs.batched_multi_agent import make_multi_agent_vec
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


GROUP = "vehicle"  # the multi-agent env's one group
# Per-vehicle episode metrics under (GROUP, "info", "metric_<name>") (read where a vehicle finishes).
AGENT_METRICS = ("collision", "offroad", "goal_reached", "progress", "progress_ratio", "log_divergence",
                 "max_log_divergence")


def _as_tensors(tree: Any) -> Any:
    """Nested dict of numpy arrays -> of tensors (shared memory; float64 -> float32)."""
    if isinstance(tree, dict):
        return {k: _as_tensors(v) for k, v in tree.items()}
    t = torch.from_numpy(np.ascontiguousarray(tree))
    return t.float() if t.dtype == torch.float64 else t


class MPPMultiAgentTorchEnv(EnvBase):
    """`num_scenes` scenes x `max_controlled` vehicle slots (`mpp_env.make_multi_agent_vec`, keyword arguments as
    there) as one TorchRL env of batch [num_scenes] with one group `vehicle` of batch [num_scenes, max_controlled].

    Keys (PettingZooWrapper's layout, so MAPPO code reads either): (vehicle, observation, ...), (vehicle, mask)
    (live vehicles: True where the slot's vehicle acts at this step), (vehicle, action), (vehicle, reward),
    (vehicle, done / terminated / truncated) (per slot; done stays True once its vehicle finished, and for empty
    slots), (vehicle, info, metric_<name>) (the vehicle's episode so far) and the scene's done / terminated /
    truncated at the root: True when every vehicle of the scene finished, and only then is a scene reset. With
    `expert_actions=True`, (vehicle, expert_action) is the action that takes each vehicle back toward its log from
    where it is now (the label of train.mappo's log anchor).
    """

    def __init__(self, num_scenes: int = 16, max_controlled: int = 32, device: Any = "cpu", seed: int | None = None,
                 **env_kwargs: Any):
        self.venv = make_multi_agent_vec(num_scenes, max_controlled, autoreset_mode="disabled", **env_kwargs)
        super().__init__(batch_size=torch.Size([num_scenes]), device=device)
        self.num_scenes, self.max_controlled = num_scenes, max_controlled
        b, a = num_scenes, max_controlled
        scene, slots = torch.Size([b]), torch.Size([b, a])
        info = Composite({f"metric_{m}": Unbounded(shape=slots, dtype=torch.float32, device=device)
                          for m in AGENT_METRICS}, shape=slots, device=device)
        group_obs = Composite(observation=spec_from_space(self.venv.single_observation_space, (b, a), device),
                              mask=Categorical(2, shape=slots, dtype=torch.bool, device=device), info=info,
                              shape=slots, device=device)
        adim = int(self.venv.single_action_space.shape[0])
        if self.venv.expert_actions:
            group_obs["expert_action"] = Bounded(-1.0, 1.0, shape=(b, a, adim), dtype=torch.float32, device=device)
        self.observation_spec = Composite({GROUP: group_obs}, shape=scene, device=device)
        self.action_spec = Composite({GROUP: Composite(
            action=Bounded(-1.0, 1.0, shape=(b, a, adim), dtype=torch.float32, device=device), shape=slots,
            device=device)}, shape=scene, device=device)
        self.reward_spec = Composite({GROUP: Composite(
            reward=Unbounded(shape=(b, a, 1), dtype=torch.float32, device=device), shape=slots, device=device)},
            shape=scene, device=device)

        def flags(shape: tuple[int, ...]) -> dict[str, Any]:
            return {k: Categorical(2, shape=shape + (1,), dtype=torch.bool, device=device)
                    for k in ("done", "terminated", "truncated")}

        self.done_spec = Composite({**flags((b,)), GROUP: Composite(flags((b, a)), shape=slots, device=device)},
                                   shape=scene, device=device)
        self._seed = seed
        self._loaded = False

    def _group_td(self, obs: dict[str, Any], info: dict[str, Any]) -> dict[str, Any]:
        group = {"observation": _as_tensors(obs), "mask": torch.from_numpy(self.venv.mask.copy()),
                 "info": {f"metric_{m}": torch.from_numpy(np.asarray(info[f"metric_{m}"], np.float32))
                          for m in AGENT_METRICS}}
        if self.venv.expert_actions:
            group["expert_action"] = torch.from_numpy(np.asarray(info["expert_action"], np.float32))
        return group

    # ---- EnvBase ------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        b, a = self.num_scenes, self.max_controlled
        partial = tensordict is not None and "_reset" in tensordict.keys() and self._loaded
        if partial:
            mask = tensordict["_reset"].reshape(b).cpu().numpy()
            obs, info = self.venv.reset(options={"reset_mask": mask})
        else:
            obs, info = self.venv.reset(seed=self._seed)
            self._seed = None  # later full resets continue the same draw
            self._loaded = True
        group = self._group_td(obs, info)
        false = torch.zeros(b, a, 1, dtype=torch.bool)
        group.update(done=false, terminated=false.clone(), truncated=false.clone())
        root = torch.zeros(b, 1, dtype=torch.bool)
        return TensorDict({GROUP: TensorDict(group, batch_size=[b, a]), "done": root, "terminated": root.clone(),
                           "truncated": root.clone()}, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        b, a = self.num_scenes, self.max_controlled
        before = self.venv.mask.copy()
        actions = tensordict[GROUP, "action"].detach().cpu().numpy().astype(np.float64)
        obs, reward, terminated, truncated, info = self.venv.step(actions)
        group = self._group_td(obs, info)
        term = torch.from_numpy(terminated | ~before).unsqueeze(-1)
        trunc = torch.from_numpy(truncated.copy()).unsqueeze(-1)
        group.update(reward=torch.from_numpy(reward).unsqueeze(-1), done=~group["mask"].unsqueeze(-1),
                     terminated=term, truncated=trunc)
        scene_done = torch.from_numpy(info["scene_done"].copy()).unsqueeze(-1)
        scene_trunc = scene_done & torch.from_numpy(truncated.any(1)).unsqueeze(-1)
        return TensorDict({GROUP: TensorDict(group, batch_size=[b, a]), "done": scene_done,
                           "terminated": scene_done & ~scene_trunc, "truncated": scene_trunc},
                          batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        self._seed = seed
        self._loaded = False
