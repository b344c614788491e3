"""Multi-agent PPO (MAPPO) self-play on the batched multi-agent env (`mpp_env.make_multi_agent_vec`): many scenes per
batch, every eligible vehicle of each driven by one shared policy.

    python -m train.mappo --minutes 15 --num-scenes 16 --max-controlled 32 --out runs/mappo
    python -m train.mappo --minutes 10 --init policies/checkpoints/set_aware.pt --out runs/mappo

Agents: every eligible vehicle of a scene, up to `max_controlled` slots (the sdc first), form one TorchRL group
`vehicle` whose tensors carry the scene and the slot as dims ([num_scenes, max_controlled, ...]); `num_scenes` scenes
step together in one engine call (train.torchrl_env.MPPMultiAgentTorchEnv). Slots without a vehicle and vehicles
that collided or reached the end of their log are masked (`("vehicle", "mask")` False, done True); a scene resets
when every one of its vehicles is done. `collector_workers` > 1 collects in that many processes
(MultiSyncCollector), `num_scenes` scenes each.
(This replaces the earlier path through PettingZooWrapper over one `parallel_env` scene per step: the same
per-vehicle episodes, checked step by step in tests/test_env_batched_multi_agent.py, at several times the
agent-steps per second.)

Policy: the single-agent `policies/` actor and critic, their parameters shared by every vehicle, the scene and slot
dims batch dims (`SharedGroupActor` runs them on the live rows only). The critic is decentralised: V(o_i) from
each vehicle's own observation. GAE runs on the group's per-agent reward/done/terminated keys with the mask as its
`valid` key; ClipPPOLoss sees only the live agent-steps (`agent_samples`), so masked slots contribute nothing to
the loss, its gradients or its advantage normalisation.

Self-play defaults: GPUDrive/PufferDrive's reward (SELF_PLAY_REWARD: the goal the one positive term, a collision or
leaving the road costing 10 goals and ending the vehicle's episode) and, from a checkpoint, the HR-PPO anchor
(`anchor_kl` x KL to the initial policy). Collection in several processes is seeded from `seed` (the same seed, the
same batches).

Evaluation: every held-out scene in one batched env (deterministic actions, `evaluate_batched`), metrics averaged
over vehicles; before training, every `eval_every` iterations and at the end; curves in TensorBoard and PNG.
"""

from __future__ import annotations

import collections
import functools
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from train.common import (
    PPOSettings,
    SceneSplitSettings,
    actor_critic_groups,
    clip_grad_norm_per_group,
    format_metrics,
    ppo_loss,
)
from train.torchrl_env import GROUP  # "vehicle"

# Self-play reward, after GPUDrive / PufferDrive: the goal (the end of the vehicle's log, reached within goal_radius)
# is the one positive reward; a collision and leaving the road each end the vehicle's episode (GPUDrive's
# collision_behavior "remove") at a cost; no per-metre progress reward (GPUDrive's sparse_on_goal_achieved) and no
# distance-to-log term (PufferDrive's reward_ade = 0): with them self-play learnt to drive faster and leave the road
# more, not to collide less. The cost is 10 goals, not PufferDrive's 1.5 (drive.ini: goal 1.0, vehicle and offroad
# collision 1.5): in 15 minutes from the BC policy 1.5 goals left the held-out collision rate where it was, 10 goals
# brought it down a little (docs/BENCHMARKS.md, "Self-play scale", runs D and F). With the env's own defaults
# (collision -5 ending the episode, offroad -2 per step not ending it) a vehicle drifting off the road earns more by
# colliding. Single-agent MPPReplay keeps DEFAULT_REWARD; this is the trainer's default only.
SELF_PLAY_REWARD = "goal=5,collision=-50,offroad=-50,progress=0,log_divergence=0"


@dataclass
class Config(PPOSettings, SceneSplitSettings):
    """MAPPO (batched multi-agent TorchRL env + Collector + GAE + ClipPPOLoss, shared parameters), self-play."""

    out: str = "runs/mappo"
    init: str = ""  # a single-agent policy checkpoint (train.bc / train.ppo) to start from
    kind: str = "set"  # without --init: set | mlp
    use_prediction: bool = True  # without --init
    terminate_on: str = "collision,offroad"  # comma-separated per-vehicle ends: collision, offroad, goal ("" = none)
    reward: str = SELF_PLAY_REWARD  # comma-separated weights over mpp_env's DEFAULT_REWARD ("" = the env's own)
    num_scenes: int = 16  # scenes stepped together per collector process
    max_controlled: int = 32  # vehicle slots per scene (the group's size); more vehicles are not controlled
    late_entrants: str = "replay"  # tracks entering after the first step: replay (their log) | remove (never exist)
    collector_kind: str = "auto"  # single | multi (auto: single for 1 worker, else multi)
    collector_workers: int = 1  # collection processes, num_scenes scenes each
    max_eval_scenarios: int = 12  # held-out scenarios per evaluation (0 = all)
    eval_steps: int = 0  # steps per evaluation episode (0 = to the end of the log)
    rollout_steps: int = 32  # steps per scene per iteration: frames_per_batch = workers x num_scenes x this
    minibatch_size: int = 1024  # live agent-steps per gradient step
    lr: float = 1e-4
    critic_warmup_iters: int = 2  # with --init: iterations fitting only the critic
    init_log_std: float = 0.0  # with --init, if < 0: the actor's log-std set to this (BC's own spread is wide)
    anchor_kl: float = 0.5  # with --init: weight of KL(policy || the initial policy) in the loss (HumanAnchor)
    log_anchor: float = 0.0  # weight of the closed-loop imitation term toward each vehicle's log (LogAnchor)
    log_anchor_target: str = "track"  # its teacher: the smooth tracker (track) or the inverse-dynamics expert (time)
    anneal_lr: bool = False  # both learning rates fall linearly to 0 over the budget (minutes, or max_iters if set);
    # from scratch, three seeds each, the held-out collision over the last 5 evaluations 0.083 / 0.086 / 0.130 with
    # it, 0.112 / 0.117 / 0.098 without: no clear difference (docs/BENCHMARKS.md, runs WA0-WA2, W-W3)
    reward_scale: float = 0.02  # the critic's targets are the scaled reward's returns (the actor's advantages are
    # normalised, so only the critic's fit sees it): at 0.02 the self-play returns are O(1), which Adam's steps fit
    # within ~10 iterations (explained variance 0.5-0.85; unscaled ~0 for the first ~8); logged rewards stay unscaled
    eval_every: int = 10  # iterations between evaluations
    width: int = 64  # policy encoder width (without --init)
    num_blocks: int = 2  # policy encoder blocks (without --init)


def env_kwargs(cfg: Config, use_prediction: bool) -> dict[str, Any]:
    """Keyword arguments of `mpp_env.make_multi_agent_vec` for the config (forecasts on or off)."""
    predictor = None if cfg.predictor.lower() == "none" or not use_prediction else cfg.predictor
    return {"predictor": predictor, "observation": {"prediction": bool(use_prediction)},
            "forecast_every": cfg.forecast_every, "max_controlled": cfg.max_controlled,
            "late_entrants": cfg.late_entrants,
            "terminate_on": tuple(t for t in cfg.terminate_on.split(",") if t), "reward": reward_weights(cfg.reward)}


def reward_weights(text: str) -> dict[str, float]:
    """"collision=-25,offroad=-4" -> {"collision": -25.0, "offroad": -4.0} (the env checks the names)."""
    weights = {}
    for item in (t.strip() for t in text.split(",") if t.strip()):
        name, sep, value = item.partition("=")
        try:
            weights[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise ValueError(f"reward: expected term=weight items separated by commas, got {item!r}")
    return weights


def make_env(scenes: Sequence[Any], seed: int, device: str = "cpu", num_scenes: int = 1, **kwargs: Any) -> Any:
    """The batched multi-agent env over `scenes` as a TorchRL env: `num_scenes` scenes, one group of all their
    vehicle slots, masked; a scene resets when all its vehicles are done."""
    from train.torchrl_env import MPPMultiAgentTorchEnv

    return MPPMultiAgentTorchEnv(num_scenes, device=device, seed=seed, data=list(scenes), **kwargs)


def make_train_env(store_path: str, scenario_ids: Sequence[str], num_scenes: int, seed: int, device: str,
                   env_options: dict[str, Any]) -> Any:
    """`make_env` over the named scenarios of a store: module level, so that a `functools.partial` of it pickles
    into collector worker processes (which open the store themselves)."""
    from mpp_env.data.store import ScenarioStore

    torch.set_num_threads(1)
    store = ScenarioStore(store_path)
    return make_env([store.get(i) for i in scenario_ids], seed, device, num_scenes, **env_options)


def scatter_rows(rows: TensorDictBase, live: torch.Tensor) -> TensorDict:
    """[n_live] rows -> [*live.shape] with zeros where `live` is False."""
    full = TensorDict({k: v.new_zeros(*live.shape, *v.shape[1:]) for k, v in rows.items(include_nested=True,
                                                                                         leaves_only=True)},
                      batch_size=live.shape, device=rows.device)
    full[live] = rows
    return full


class SharedGroupActor(TensorDictModuleBase):
    """A single-agent actor applied to every live agent of a group: reads `(group, "observation", ...)`,
    writes its outputs (action, log-prob, loc, scale) under `group`, zeros for masked slots."""

    def __init__(self, actor: TensorDictModuleBase, group: str = GROUP):
        super().__init__()
        self.actor = actor
        self.group = group
        self.in_keys = [(group, "observation", *((k,) if isinstance(k, str) else k)) for k in actor.in_keys]
        self.in_keys.append((group, "mask"))
        self.out_keys = [(group, k) for k in actor.out_keys]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        group = tensordict.get(self.group)
        live = group.get("mask")
        obs = group.get("observation").select(*self.actor.in_keys)
        # With no live agent (never inside an episode) one row still runs, for the output shapes.
        rows = obs[live] if live.any() else obs.reshape(-1)[:1]
        out = self.actor(rows).select(*self.actor.out_keys)
        group.update(scatter_rows(out[: int(live.sum())], live))
        return tensordict


def fill_values(critic: TensorDictModuleBase, data: TensorDictBase, group: str = GROUP) -> None:
    """Write `(group, "state_value")` and `("next", group, "state_value")` for the agents live at each step
    (one critic pass; the next value of a vehicle that just finished bootstraps truncations).

    A vehicle that goes on to the next step of the batch observes there what it observed as its `next` (its scene
    did not reset: that waits for all of the scene's vehicles to be done), so its next value is its value one step
    later: the critic runs on the live rows and on the next observations of the rows that end a vehicle's stretch in
    the batch only (done, or the batch's last step), about half the rows of two passes."""
    live = data.get((group, "mask"))
    done = data.get(("next", group, "done")).squeeze(-1)
    t_dim = data.ndim - 1  # the collector's time dim, also in the group's [*batch, T, A] tensors
    steps = live.shape[t_dim]
    carried = torch.zeros_like(live)
    carried.narrow(t_dim, 0, steps - 1).copy_((live & ~done).narrow(t_dim, 0, steps - 1)
                                              & live.narrow(t_dim, 1, steps - 1))
    last = live & ~carried
    obs = data.get((group, "observation"))[live].select(*critic.in_keys)
    next_obs = data.get(("next", group, "observation"))[last].select(*critic.in_keys)
    n = obs.batch_size[0]
    values = critic(torch.cat([obs, next_obs], 0)).get("state_value")
    zeros = torch.zeros(*live.shape, 1, device=values.device)
    value = zeros.masked_scatter(live.unsqueeze(-1), values[:n])
    following = torch.zeros_like(value)
    following.narrow(t_dim, 0, steps - 1).copy_(value.narrow(t_dim, 1, steps - 1))
    next_value = torch.where(carried.unsqueeze(-1), following, zeros).masked_scatter(last.unsqueeze(-1), values[n:])
    data.set((group, "state_value"), value)
    data.set(("next", group, "state_value"), next_value)


def make_gae(gamma: float, lmbda: float, group: str = GROUP) -> Any:
    """GAE on the group's per-agent keys, the agent mask as its validity mask (values come from `fill_values`)."""
    from torchrl.objectives.value import GAE

    gae = GAE(gamma=gamma, lmbda=lmbda, value_network=None, average_gae=False)
    gae.set_keys(reward=(group, "reward"), done=(group, "done"), terminated=(group, "terminated"),
                 value=(group, "state_value"), advantage=(group, "advantage"),
                 value_target=(group, "value_target"), valid=(group, "mask"))
    return gae


SAMPLE_KEYS = ("action", "action_log_prob", "advantage", "value_target", "state_value", "expert_action")


def agent_samples(data: TensorDictBase, group: str = GROUP) -> TensorDict:
    """A collected batch [*B, T] -> its live agent-steps [N]: each vehicle's observation at the root (the keys the
    single-agent actor and critic read) with its action, log-prob, advantage and value target. Masked slots are
    not in it, so they contribute nothing to the loss."""
    g = data.get(group)
    flat = g.get("observation").clone(False)
    for key in SAMPLE_KEYS:
        if key in g.keys():
            flat.set(key, g.get(key))
    return flat[g.get("mask")]


def explained_variance(data: TensorDictBase, group: str = GROUP) -> float:
    """1 - Var(value target - value) / Var(value target) over the live agent-steps: how much of the returns the
    critic predicts (1 perfect, 0 no better than their mean, negative worse)."""
    live = data.get((group, "mask"))
    target = data.get((group, "value_target"))[live]
    value = data.get((group, "state_value"))[live]
    spread = float(target.var()) if target.numel() > 1 else 0.0
    return 1.0 - float((target - value).var()) / spread if spread > 0 else float("nan")


def episode_stats(data: TensorDictBase, group: str = GROUP) -> dict[str, float]:
    """Mean live-agent reward per step, and the episode metrics of the vehicles that finished in this batch."""
    live = data.get((group, "mask"))
    reward = data.get(("next", group, "reward")).squeeze(-1)
    stats = {"train/reward": float(reward[live].mean()) if live.any() else 0.0,
             "train/live_agents": float(live.float().sum(-1).mean())}
    ended = live & data.get(("next", group, "done")).squeeze(-1)
    stats["train/vehicles_finished"] = float(ended.sum())
    stats["train/vehicles_collided"] = float(data.get(("next", group, "info", "metric_collision"))[ended].sum())
    if ended.any():
        for name in ("progress_ratio", "collision", "log_divergence"):
            stats[f"train/episode_{name}"] = float(data.get(("next", group, "info", f"metric_{name}"))[ended].mean())
    return stats


class CollisionRate:
    """The collision rate of the vehicles that finished over the last `window` iterations: a batch shorter than an
    episode ends mostly collided vehicles (the others finish with their log), so one batch alone is biased."""

    def __init__(self, window: int):
        self.rows: collections.deque[tuple[float, float]] = collections.deque(maxlen=max(window, 1))

    def update(self, stats: dict[str, float]) -> float:
        """Add one iteration's counts; the rate over the window (NaN until it is full or when nothing finished)."""
        self.rows.append((stats["train/vehicles_collided"], stats["train/vehicles_finished"]))
        finished = sum(r[1] for r in self.rows)
        if len(self.rows) < self.rows.maxlen or not finished:
            return float("nan")
        return sum(r[0] for r in self.rows) / finished


# ---- evaluation: every held-out scene at once in the batched env -------------------------------------------
Controller = Callable[[TensorDict], np.ndarray]  # stacked observations [n_live] -> actions [n_live, A]
EVAL_METRICS = ("collision", "offroad", "goal_reached", "progress_ratio", "log_divergence", "max_log_divergence")


def actor_controller(actor: TensorDictModuleBase, device: str = "cpu") -> Controller:
    """The actor's deterministic action for every live vehicle (one batched forward)."""
    from policies import deterministic

    def act(obs: TensorDict) -> np.ndarray:
        with deterministic(), torch.no_grad():
            return actor(obs.to(device))["action"].cpu().numpy()

    return act


def constant_velocity(obs: TensorDict) -> np.ndarray:
    """Zero acceleration and curvature for every vehicle (bicycle model): the reference controller."""
    return np.zeros((obs.batch_size[0], 2), np.float32)


def evaluation_env(scenes: Sequence[Any], **kwargs: Any) -> Any:
    """A batched multi-agent env with one scene slot per held-out scene (no autoreset)."""
    import mpp_env

    return mpp_env.make_multi_agent_vec(len(scenes), data=list(scenes), autoreset_mode="disabled", **kwargs)


def evaluate_batched(env: Any, controller: Controller, scenario_ids: Sequence[str], max_steps: int = 0
                     ) -> dict[str, float]:
    """Drive every scene once (all in one batch, `env.num_scenes` = len(scenario_ids)) with every vehicle under
    `controller`; metrics at each vehicle's last step and its return, averaged over vehicles (per-vehicle collision
    rate, offroad rate, progress ratio, mean log divergence in m)."""
    from train.common import observation_to_td

    obs, info = env.reset(options={"scenarios": list(scenario_ids)})
    vehicles = info["mask"].copy()
    returns = np.zeros(vehicles.shape)
    final = {k: np.zeros(vehicles.shape) for k in EVAL_METRICS}
    steps = 0
    while env.mask.any() and (max_steps <= 0 or steps < max_steps):
        live = env.mask.copy()
        rows = observation_to_td(obs, live.shape)[torch.from_numpy(live)]
        actions = np.zeros(env.action_space.shape, np.float32)
        actions[live] = controller(rows)
        obs, reward, _, _, info = env.step(actions)
        steps += 1
        returns += reward
        for k in EVAL_METRICS:  # the episode so far of every vehicle that stepped (kept once it finished)
            final[k][live] = info[f"metric_{k}"][live]
    if not vehicles.any():
        raise ValueError(f"evaluation on {len(scenario_ids)} scenes drove no vehicle")
    out = {k: float(v[vehicles].mean()) for k, v in final.items()}
    out.update({"return": float(returns[vehicles].mean()), "vehicles": float(vehicles.sum()),
                "scenes": float(len(scenario_ids))})
    return out


# ---- training ----------------------------------------------------------------------------------------------
def make_group_collector(cfg: Config, env_fn: Callable[[int], Callable[[], Any]], policy: TensorDictModuleBase,
                         frames_per_batch: int) -> Any:
    """The collector of `cfg` (train.ppo's collector kinds) over `env_fn(worker)` envs: one process without a copy
    of each batch, or `collector_workers` processes whose action sampling and scene draws are seeded from
    `cfg.seed` (the same seed, the same batches)."""
    from train.ppo import collector_kind, make_collector

    if collector_kind(cfg) == "single":  # each batch is consumed before the next: no copy (~0.3 GB at 16 x 32)
        from torchrl.collectors import Collector

        return Collector(env_fn(0)(), policy, frames_per_batch=frames_per_batch, total_frames=-1, device=cfg.device,
                         auto_register_policy_transforms=False, return_same_td=True)
    return make_collector(cfg, env_fn, policy, frames_per_batch)


def run(cfg: Config) -> dict[str, Any]:
    """Train for `cfg.minutes` (or `cfg.max_iters`); returns before/after held-out metrics (also out/metrics.json)."""
    from policies import load_policy, make_actor_critic, save_policy
    from train.common import open_run
    from train.ppo import collector_kind

    out, logger, store, train_ids, eval_ids = open_run(cfg)
    kind = collector_kind(cfg)
    if kind == "distributed":
        raise ValueError("collector_kind must be auto, single or multi for mappo")
    workers = 1 if kind == "single" else cfg.collector_workers

    if cfg.init:
        actor, critic, _ = load_policy(cfg.init)
        use_prediction = actor.policy_config.use_prediction
        if cfg.init_log_std < 0:
            with torch.no_grad():
                for name, param in actor.named_parameters():
                    if name.endswith("log_std"):
                        param.fill_(cfg.init_log_std)
        print(f"mappo: initialised from {cfg.init} ({actor.policy_config.kind}, use_prediction={use_prediction})")
    else:
        actor = critic = None
        use_prediction = cfg.use_prediction
    kwargs = env_kwargs(cfg, use_prediction)
    eval_scenes = [store.get(i) for i in eval_ids]
    eval_env = evaluation_env(eval_scenes, **kwargs)
    if actor is None:  # the single-agent layout: one vehicle slot of the group
        actor, critic = make_actor_critic(eval_env.single_observation_space, eval_env.single_action_space,
                                          kind=cfg.kind, use_prediction=use_prediction, width=cfg.width,
                                          num_blocks=cfg.num_blocks)
    actor.to(cfg.device)
    critic.to(cfg.device)
    blind_env = evaluation_env(eval_scenes, **{**kwargs, "predictor": None, "observation": {"prediction": False}})
    num_scenes = min(cfg.num_scenes, len(train_ids))

    train_kwargs = {**kwargs, "expert_actions": cfg.log_anchor_target} if cfg.log_anchor > 0 else kwargs  # labels

    def env_fn(worker: int) -> Callable[[], Any]:
        return functools.partial(make_train_env, str(store.path), tuple(train_ids), num_scenes,
                                 cfg.seed + 1000 * worker, cfg.device, train_kwargs)

    def run_eval(it: int, tag: str = "eval") -> dict[str, float]:
        metrics = evaluate_batched(eval_env, actor_controller(actor, cfg.device), eval_ids, cfg.eval_steps)
        logger.log(it, {f"{tag}/{k}": v for k, v in metrics.items()})
        print(f"mappo: iter {it} {tag} ({metrics['vehicles']:.0f} vehicles): {format_metrics(metrics)}", flush=True)
        return metrics

    baseline = evaluate_batched(blind_env, constant_velocity, eval_ids, cfg.eval_steps)
    logger.log(0, {f"baseline_constant_velocity/{k}": v for k, v in baseline.items()})
    print(f"mappo: {len(train_ids)} train scenes, {len(eval_ids)} held out; collector {kind} x{workers}, "
          f"{num_scenes} scenes x {cfg.max_controlled} slots each", flush=True)
    print(f"mappo: constant velocity: {format_metrics(baseline)}", flush=True)
    before = run_eval(0)

    policy = SharedGroupActor(actor)
    frames_per_batch = workers * num_scenes * cfg.rollout_steps
    collector = make_group_collector(cfg, env_fn, policy, frames_per_batch)
    torch.set_num_threads(cfg.threads)  # an in-process env set 1 for its own steps; the update takes cfg's threads
    advantage = make_gae(cfg.gamma, cfg.gae_lambda)
    loss_module = ppo_loss(cfg, actor, critic)
    optim = torch.optim.Adam(actor_critic_groups(cfg, actor, critic))
    base_lrs = [group["lr"] for group in optim.param_groups]
    warmup = cfg.critic_warmup_iters if cfg.init else 0
    anchors = [HumanAnchor(actor, cfg.anchor_kl)] if cfg.init and cfg.anchor_kl > 0 else []
    if cfg.log_anchor > 0:
        anchors.append(LogAnchor(actor, cfg.log_anchor))
    start, frames, agent_frames, it = time.time(), 0, 0, 0
    collect_total = 0.0
    # The training collision rate over about two episodes' worth of iterations (episodes are ~80 steps long).
    collision_rate = CollisionRate(-(-160 // cfg.rollout_steps))
    history = []
    collected = time.time()
    for data in collector:
        it += 1
        update_start = time.time()
        collect_total += update_start - collected
        frames += data.numel()
        episode = episode_stats(data)  # in the env's reward units, before any scaling
        with torch.no_grad():
            if cfg.reward_scale != 1.0:
                reward_key = ("next", GROUP, "reward")
                data.set(reward_key, data.get(reward_key) * cfg.reward_scale)
            fill_values(critic, data)
            advantage(data)
        fitted = explained_variance(data)
        samples = agent_samples(data)
        agent_frames += samples.numel()
        if cfg.anneal_lr:
            set_lr_fraction(optim, base_lrs, budget_left(cfg, it, time.time() - start))
        stats = ppo_update(loss_module, optim, samples, cfg, critic_only=it <= warmup, anchors=anchors)
        collector.update_policy_weights_()
        elapsed = time.time() - start
        scalars = {f"train/{k}": v for k, v in stats.items()}
        scalars.update({"train/collect_seconds": update_start - collected,
                        "train/update_seconds": time.time() - update_start})
        scalars.update(episode)
        scalars["train/explained_variance"] = fitted
        scalars["train/collision_rate"] = collision_rate.update(scalars)
        scalars.update({"train/fps": frames / elapsed, "train/agent_fps": agent_frames / elapsed,
                        "train/collect_agent_fps": agent_frames / collect_total,
                        "train/frames": frames, "train/agent_frames": agent_frames,
                        "train/critic_only": float(it <= warmup), "train/load_average": os.getloadavg()[0],
                        "train/lr": optim.param_groups[0]["lr"]})
        logger.log(it, scalars)
        print(f"mappo: iter {it} frames {frames} (agent-steps {agent_frames}) fps {frames / elapsed:.1f} "
              f"agent-fps {agent_frames / elapsed:.1f} (collecting {agent_frames / collect_total:.0f}) reward "
              f"{scalars['train/reward']:.3f} collision rate {scalars['train/collision_rate']:.3f} "
              f"explained variance {fitted:.2f} "
              f"(collect {scalars['train/collect_seconds']:.1f} s, update {scalars['train/update_seconds']:.1f} s, "
              f"load average {scalars['train/load_average']:.1f})"
              f"{' (critic warm-up)' if it <= warmup else ''}", flush=True)
        out_of_time = elapsed >= cfg.minutes * 60 or (cfg.max_iters and it >= cfg.max_iters)
        if it % cfg.eval_every == 0 and not out_of_time:
            history.append({"iter": it, "frames": frames, **run_eval(it)})
            save_policy(out / "policy.pt", actor, critic, extra={"iter": it, "frames": frames})
        if out_of_time:
            break
        collected = time.time()
    collector.shutdown()
    seconds = time.time() - start
    after = run_eval(it)
    save_policy(out / "policy.pt", actor, critic, extra={"iter": it, "frames": frames, "eval": after,
                                                          "trainer": "mappo"})
    result = {"iters": it, "frames": frames, "agent_frames": agent_frames, "seconds": seconds,
              "fps": frames / seconds, "agent_fps": agent_frames / seconds, "collect_seconds": collect_total,
              "collect_agent_fps": agent_frames / max(collect_total, 1e-9), "collector": kind,
              "collector_workers": workers, "load_average": list(os.getloadavg()), "before": before, "after": after,
              "constant_velocity": baseline, "history": history, "init": cfg.init, "config": asdict(cfg)}
    rows = read_scalars(out)
    result["trend_per_15_min"] = {k: eval_trend(rows, f"eval/{k}") for k in ("collision", "offroad", "goal_reached",
                                                                             "progress_ratio")}
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    plot_curves(out)
    logger.close()
    slope, stderr, n = (result["trend_per_15_min"]["collision"][k] for k in ("slope", "stderr", "evaluations"))
    trend = (f"{slope:+.4f} per 15 minutes (standard error {stderr:.4f}, {n:.0f} evaluations)" if np.isfinite(slope)
             else f"not measured ({n:.0f} held-out evaluations; it takes at least 3)")
    print(f"mappo: held-out collision trend {trend}", flush=True)
    print(f"mappo: {it} iterations, {frames} scene-steps, {agent_frames} agent-steps in {seconds:.0f} s "
          f"({frames / seconds:.1f} scene-steps/s, {agent_frames / seconds:.1f} agent-steps/s; collection alone "
          f"{agent_frames / max(collect_total, 1e-9):.0f} agent-steps/s)\n"
          f"mappo: constant velocity: {format_metrics(baseline)}\n"
          f"mappo: before: {format_metrics(before)}\nmappo: after:  {format_metrics(after)}", flush=True)
    return result


def read_scalars(out: Any) -> list[dict[str, float]]:
    """The rows of out/scalars.jsonl (one per logged step: its wall-clock `time` in s and the scalars)."""
    from pathlib import Path

    text = (Path(out) / "scalars.jsonl").read_text()
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def eval_trend(rows: Sequence[dict[str, float]], key: str = "eval/collision", minutes: float = 15.0
               ) -> dict[str, float]:
    """Least-squares slope of `key` over wall-clock time across the rows holding it (the held-out evaluations),
    per `minutes`, with its standard error: whether a curve falls by more than its scatter (NaN below 3 points)."""
    pts = np.array([(r["time"] / 60.0, r[key]) for r in rows if key in r and np.isfinite(r[key])], float)
    n = len(pts)
    if n < 3:
        return {"slope": float("nan"), "stderr": float("nan"), "evaluations": float(n)}
    t, y = pts[:, 0], pts[:, 1]
    tc = t - t.mean()
    slope = float((tc * (y - y.mean())).sum() / (tc**2).sum())
    resid = y - y.mean() - slope * tc
    stderr = float(np.sqrt((resid**2).sum() / (n - 2) / (tc**2).sum()))
    return {"slope": slope * minutes, "stderr": stderr * minutes, "evaluations": float(n)}


def plot_curves(out: Any) -> Any:
    """Self-play curves from out/scalars.jsonl -> out/curves.png: the collision rate of every controlled vehicle
    (finished in training batches, and held out), reward, progress ratio, offroad rate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_scalars(out)
    panels = [("train/collision_rate", "eval/collision", "collision rate per vehicle"),
              ("train/reward", None, "train reward / live vehicle-step"),
              (None, "eval/progress_ratio", "progress ratio (o) / goal rate (x), held out"),
              (None, "eval/offroad", "offroad rate per vehicle")]
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.4))
    for ax, (train_key, eval_key, title) in zip(axes, panels):
        for key, label, style in ((train_key, "self-play (finished vehicles)", "-"), (eval_key, "held out", "o-")):
            pts = [(r["time"] / 60, r[key]) for r in rows if key and key in r and np.isfinite(r[key])]
            if pts:
                ax.plot(*zip(*pts), style, label=label, markersize=4)
        goal = [(r["time"] / 60, r["eval/goal_reached"]) for r in rows if eval_key == "eval/progress_ratio"
                and "eval/goal_reached" in r]
        if goal:
            ax.plot(*zip(*goal), "x--", label="goal rate, held out", markersize=4)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("minutes")
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = out / "curves.png"
    fig.savefig(path, dpi=70)
    plt.close(fig)
    return path


def gaussian_kl(loc: torch.Tensor, scale: torch.Tensor, ref_loc: torch.Tensor, ref_scale: torch.Tensor
                ) -> torch.Tensor:
    """KL(N(loc, scale) || N(ref_loc, ref_scale)) summed over the last (action) dim: the KL of the two TanhNormal
    policies too (tanh is invertible)."""
    var, ref_var = scale.pow(2), ref_scale.pow(2)
    return (torch.log(ref_scale / scale) + (var + (loc - ref_loc).pow(2)) / (2 * ref_var) - 0.5).sum(-1)


class HumanAnchor:
    """The human-regularised PPO term (HR-PPO, Cornelisse & Vinitsky 2024, GPUDrive's group): `coeff` x
    KL(policy || frozen copy of the initial, behaviour-cloned policy) on every minibatch, so that self-play improves
    collisions without drifting away from the logged driving it started from."""

    def __init__(self, actor: TensorDictModuleBase, coeff: float, max_rows: int = 256):
        import copy

        self.coeff = coeff
        self.stat = "loss_anchor"
        self.max_rows = max_rows  # of each (shuffled) minibatch: an unbiased estimate at a quarter of the cost
        self.actor = actor
        self.reference = copy.deepcopy(actor).requires_grad_(False)

    def loss(self, batch: TensorDictBase) -> torch.Tensor:
        """coeff x mean KL over the batch's first `max_rows` agent-steps (gradients reach the actor only)."""
        batch = batch[: self.max_rows]
        with torch.no_grad():
            ref = self.reference.get_dist_params(batch.select(*self.reference.in_keys).clone(False))
        cur = self.actor.get_dist_params(batch.select(*self.actor.in_keys).clone(False))
        return self.coeff * gaussian_kl(cur["loc"], cur["scale"], ref["loc"], ref["scale"]).mean()


class LogAnchor:
    """Closed-loop imitation of the log beside PPO (BC-SAC's idea, Lu et al. 2022, with PPO): `coeff` x the squared
    distance of the policy's deterministic action from the expert action at every visited state, the action that takes
    the vehicle back toward its log from where self-play put it (DAgger's labels; the env's `expert_actions`). Unlike
    HumanAnchor, whose teacher is the behaviour-cloned policy with its own compounding errors, this teacher is the
    log itself, which (expert in every vehicle) collides at 0.015 on the held-out scenes.

    Measured (docs/BENCHMARKS.md, runs N and O): off by default, and harmful as it stands. The expert is a one-step
    deadbeat tracker of the timed log (all of the position error within 0.1 s), so a vehicle half a metre off its
    log gets saturated labels (full throttle or full brake: the BC policy's squared action error from them is ~1.0
    after ten steps against 0.04 at the first), and self-play with coefficient 1 or 10 left the road at 0.66-0.73
    within ten iterations. With the smooth tracker as the teacher (`log_anchor_target="track"`, the default: labels
    that stay small off the log) the vehicles came closer to their logs and faster but left the road at 0.16-0.25,
    also at lr 3e-5 (runs Q and R): no fall in collisions either."""

    def __init__(self, actor: TensorDictModuleBase, coeff: float, max_rows: int = 512):
        self.coeff = coeff
        self.stat = "loss_log_anchor"
        self.max_rows = max_rows  # of each (shuffled) minibatch
        self.actor = actor

    def loss(self, batch: TensorDictBase) -> torch.Tensor:
        """coeff x mean over the batch's first `max_rows` agent-steps of |tanh(loc) - expert action|^2 (in action
        space, so that a saturated expert action does not dominate as its atanh would)."""
        batch = batch[: self.max_rows]
        cur = self.actor.get_dist_params(batch.select(*self.actor.in_keys).clone(False))
        return self.coeff * ((torch.tanh(cur["loc"]) - batch.get("expert_action")) ** 2).sum(-1).mean()


def budget_left(cfg: Config, it: int, elapsed: float) -> float:
    """The fraction of the run's budget still ahead at iteration `it` (1-based): by iterations when `max_iters` is
    set, else by the wall clock; never below 0."""
    if cfg.max_iters:
        return max(0.0, 1.0 - (it - 1) / cfg.max_iters)
    return max(0.0, 1.0 - elapsed / (cfg.minutes * 60.0))


def set_lr_fraction(optim: torch.optim.Optimizer, base_lrs: Sequence[float], fraction: float) -> None:
    """Each parameter group's learning rate set to `fraction` of its base (PPO's linear annealing)."""
    for group, base in zip(optim.param_groups, base_lrs):
        group["lr"] = base * fraction


def ppo_update(loss_module: Any, optim: torch.optim.Optimizer, samples: TensorDict, cfg: Config,
               critic_only: bool = False, anchors: Sequence[Any] = ()) -> dict[str, float]:
    """`cfg.epochs` passes of clipped PPO over shuffled minibatches of live agent-steps (plus each anchor's term:
    HumanAnchor's KL to the initial policy, LogAnchor's pull toward the log); mean loss statistics."""
    stats: dict[str, list[float]] = {}
    for _ in range(cfg.epochs):
        perm = torch.randperm(samples.numel())
        for i in range(0, samples.numel(), cfg.minibatch_size):
            batch = samples[perm[i : i + cfg.minibatch_size]]
            losses = loss_module(batch)
            loss = losses["loss_critic"]
            if not critic_only:
                loss = loss + losses["loss_objective"] + losses.get("loss_entropy", torch.zeros(()))
                for anchor in anchors:
                    anchor_loss = anchor.loss(batch)
                    loss = loss + anchor_loss
                    stats.setdefault(anchor.stat, []).append(float(anchor_loss.detach()))
            optim.zero_grad()
            loss.backward()
            actor_norm, critic_norm = clip_grad_norm_per_group(optim, cfg.max_grad_norm)
            optim.step()
            stats.setdefault("grad_norm_actor", []).append(actor_norm)
            stats.setdefault("grad_norm_critic", []).append(critic_norm)
            for k in ("loss_objective", "loss_critic", "entropy", "kl_approx", "clip_fraction"):
                if k in losses.keys():
                    stats.setdefault(k, []).append(float(losses[k].detach().mean()))
    return {k: sum(v) / len(v) for k, v in stats.items()}


def main(argv: Sequence[str] | None = None) -> int:
    from train.config import parse_config

    run(parse_config(Config, argv, prog="python -m train.mappo"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
