"""SAC on MPPReplay with TorchRL: a Collector over the batched env, a replay buffer, SACLoss, SoftUpdate.

    python -m train.sac --minutes 10 --init policies/checkpoints/set_aware.pt --out runs/sac

Twin Q-networks (policies.qvalue: the policy's encoder family with the action joined before the head) with
soft-updated targets, entropy temperature tuned towards -action_dim. Without `--init` the first
`warmup_frames` are random actions; with `--init` (a behaviour-cloned checkpoint) the actor itself collects
them, the Q-networks start from the actor's encoder and are fitted alone for `q_warmup_updates` updates
so that the actor's first gradients come from a Q that means something, and the actor loss then keeps
`bc_coeff` x the squared distance of its mean action to the initial policy's (SAC + a behaviour-cloning
anchor). Measured on the 2-core CPU, 10 minutes from set_aware.pt (~650 updates of batch 64): with
`--bc-coeff 0` the held-out return fell from 5.0 to -64.8 (collision 0.08 -> 0.75: Q-networks fitted on
~3k transitions steer the actor off the road); with the default 1.0 it went 4.8 -> 5.1 (collision 0.10 -> 0.06).
Evaluation: closed loop on held-out scenarios (deterministic actions) before training, every
`eval_every` iterations, and at the end; curves in TensorBoard and as a PNG (train.ppo.plot_curves).
"""

from __future__ import annotations

import copy
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from train.common import RunConfig, SceneSettings, format_metrics


@dataclass
class Config(RunConfig, SceneSettings):
    """SAC (TorchRL Collector + replay buffer + SACLoss) on the batched MPPReplay env."""

    out: str = "runs/sac"
    kind: str = "set"  # without --init: set | mlp
    use_prediction: bool = True  # without --init
    steps_per_iter: int = 8  # steps per env per iteration: frames_per_batch = num_envs x steps_per_iter
    updates_per_iter: int = 16  # gradient steps per iteration (update-to-data ratio = this / frames_per_batch)
    buffer_size: int = 20_000  # transitions (one with forecasts holds ~80 kB: observation and next observation)
    batch_size: int = 64  # transitions per gradient step
    warmup_frames: int = 512  # frames collected before the first update (random actions without --init)
    q_warmup_updates: int = 200  # with --init: updates fitting only the Q-networks (and alpha)
    bc_coeff: float = 1.0  # with --init: weight of |mean action - initial policy's mean action|^2 (0: plain SAC)
    actor_lr: float = 3e-5  # Adam learning rate of the actor
    q_lr: float = 3e-4  # Adam learning rate of the Q-networks
    alpha_lr: float = 3e-4  # Adam learning rate of the entropy temperature
    alpha_init: float = 0.01  # initial entropy temperature
    gamma: float = 0.99  # discount per env step
    tau: float = 0.005  # target-network soft update rate
    q_hidden: int = 256  # width of the two hidden layers of the Q head
    q_encoder_from_actor: bool = True  # start the Q encoders from the actor's encoder weights
    max_grad_norm: float = 1.0  # gradient norm clip
    vmap_q: bool = True  # vmap over the twin Q parameters (False: SACLoss's plain loop, deactivate_vmap)
    eval_every: int = 40  # iterations between closed-loop evaluations
    width: int = 64  # policy encoder width (without --init)
    num_blocks: int = 2  # policy encoder blocks (without --init)


def run(cfg: Config) -> dict[str, Any]:
    """Train for `cfg.minutes`; returns before/after held-out metrics (also in out/metrics.json)."""
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.objectives import SACLoss, SoftUpdate, ValueEstimators

    from policies import load_policy, make_actor_critic
    from policies.qvalue import copy_actor_encoder, qvalue_network
    from train.common import open_run
    from train.policy_eval import constant_velocity_controller, evaluate, evaluation_env, policy_controller
    from train.ppo import env_kwargs, plot_curves
    from train.torchrl_env import MPPTorchEnv

    out, logger, store, train_ids, eval_ids = open_run(cfg)

    if cfg.init:
        actor, _, _ = load_policy(cfg.init)
        use_prediction = actor.policy_config.use_prediction
        print(f"sac: initialised from {cfg.init} ({actor.policy_config.kind}, use_prediction={use_prediction})")
    else:
        actor = None
        use_prediction = cfg.use_prediction
    kwargs = env_kwargs(cfg, use_prediction)
    env = MPPTorchEnv(min(cfg.num_envs, len(train_ids)), device=cfg.device, seed=cfg.seed,
                      data=[store.get(i) for i in train_ids], **kwargs)
    if actor is None:
        actor, _ = make_actor_critic(env.observation_spec, env.action_spec, kind=cfg.kind,
                                     use_prediction=use_prediction, width=cfg.width, num_blocks=cfg.num_blocks)
    config = actor.policy_config
    if config.action["type"] != "continuous":
        raise ValueError(f"train.sac needs a continuous (tanh-normal) actor; {cfg.init or 'the policy'} is discrete")
    # Two separately built Q-networks: SACLoss would otherwise clone one and re-draw its weights uniformly.
    qnets = [qvalue_network(config, (cfg.q_hidden, cfg.q_hidden)) for _ in range(2)]
    if cfg.q_encoder_from_actor:
        for q in qnets:
            copy_actor_encoder(q, actor)
    actor.to(cfg.device)
    for q in qnets:
        q.to(cfg.device)
    # A frozen copy of the initial (behaviour-cloned) actor: the anchor that keeps early, noisy Q gradients from
    # dragging the actor off the states and actions its Q-networks have data on.
    anchor = copy.deepcopy(actor).requires_grad_(False) if cfg.init and cfg.bc_coeff > 0 else None

    eval_scenes = [store.get(i) for i in eval_ids]
    eval_env = evaluation_env(min(16, len(eval_ids)), data=eval_scenes, **kwargs)
    blind_env = evaluation_env(min(16, len(eval_ids)), data=eval_scenes,  # same episodes, no forecasts needed
                               **{**kwargs, "predictor": None, "observation": {"prediction": False}})

    def run_eval(it: int, tag: str = "eval") -> dict[str, float]:
        metrics = evaluate(eval_env, policy_controller(actor, cfg.device), eval_ids)
        logger.log(it, {f"{tag}/{k}": v for k, v in metrics.items()})
        print(f"sac: iter {it} {tag}: {format_metrics(metrics)}", flush=True)
        return metrics

    baseline = evaluate(blind_env, constant_velocity_controller(), eval_ids)
    logger.log(0, {f"baseline_constant_velocity/{k}": v for k, v in baseline.items()})
    before = run_eval(0)

    # SACLoss vmaps over the stacked Q parameters (the MCG layers are vmap-safe); `vmap_q false` is the plain loop.
    loss_module = SACLoss(actor, qnets, num_qvalue_nets=2, loss_function="l2", alpha_init=cfg.alpha_init,
                          target_entropy=-float(config.action["dim"]), deactivate_vmap=not cfg.vmap_q)
    loss_module.make_value_estimator(ValueEstimators.TD0, gamma=cfg.gamma)
    target_update = SoftUpdate(loss_module, tau=cfg.tau)
    actor_params = list(loss_module.actor_network_params.values(True, True))
    q_params = list(loss_module.qvalue_network_params.values(True, True))
    actor_optim = torch.optim.Adam(actor_params, lr=cfg.actor_lr)
    q_optim = torch.optim.Adam(q_params, lr=cfg.q_lr)
    alpha_optim = torch.optim.Adam([loss_module.log_alpha], lr=cfg.alpha_lr)

    buffer = ReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size, device=cfg.device), batch_size=cfg.batch_size)
    stored_keys = loss_module.in_keys  # observation, action, next observation, reward, done, terminated
    frames_per_batch = env.num_envs * cfg.steps_per_iter
    collector = Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=-1, device=cfg.device,
                          init_random_frames=0 if cfg.init else cfg.warmup_frames,
                          auto_register_policy_transforms=False)
    start, frames, it, updates = time.time(), 0, 0, 0
    history = []
    for data in collector:
        it += 1
        frames += data.numel()
        buffer.extend(data.reshape(-1).select(*stored_keys))
        stats: dict[str, list[float]] = {}
        if frames >= cfg.warmup_frames:
            for _ in range(cfg.updates_per_iter):
                mb = buffer.sample()
                losses = loss_module(mb)
                train_actor = not cfg.init or updates >= cfg.q_warmup_updates
                q_optim.zero_grad()
                actor_optim.zero_grad()
                alpha_optim.zero_grad()
                loss = losses["loss_qvalue"] + losses["loss_alpha"]
                if train_actor:
                    loss = loss + losses["loss_actor"]
                    if anchor is not None:
                        obs = mb.select(*actor.in_keys)
                        bc = (mean_action(actor, obs) - mean_action(anchor, obs)).pow(2).sum(-1).mean()
                        loss = loss + cfg.bc_coeff * bc
                        stats.setdefault("bc_anchor", []).append(float(bc.detach()))
                loss.backward()  # the actor loss reads detached Q-parameters, the Q loss a no-grad target
                torch.nn.utils.clip_grad_norm_(q_params, cfg.max_grad_norm)
                q_optim.step()
                if train_actor:
                    torch.nn.utils.clip_grad_norm_(actor_params, cfg.max_grad_norm)
                    actor_optim.step()
                alpha_optim.step()
                target_update.step()
                updates += 1
                for k in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"):
                    stats.setdefault(k, []).append(float(losses[k].detach()))
                stats.setdefault("td_error", []).append(float(mb["td_error"].mean()))
        collector.update_policy_weights_()
        elapsed = time.time() - start
        done = data["next", "done"].squeeze(-1)
        scalars = {f"train/{k}": sum(v) / len(v) for k, v in stats.items()}
        scalars.update({"train/reward": float(data["next", "reward"].mean()), "train/fps": frames / elapsed,
                        "train/frames": frames, "train/updates": updates, "train/buffer": len(buffer)})
        if done.any():
            for name in ("progress_ratio", "collision", "log_divergence"):
                scalars[f"train/episode_{name}"] = float(data["next", "episode", name][done].mean())
        logger.log(it, scalars)
        q_loss = scalars.get("train/loss_qvalue", float("nan"))
        print(f"sac: iter {it} frames {frames} fps {frames / elapsed:.0f} updates {updates} reward "
              f"{scalars['train/reward']:.3f} loss_q {q_loss:.4f}", flush=True)
        out_of_time = elapsed >= cfg.minutes * 60 or (cfg.max_iters and it >= cfg.max_iters)
        if it % cfg.eval_every == 0 and not out_of_time:
            history.append({"iter": it, "frames": frames, **run_eval(it)})
            save_checkpoint(out, actor, loss_module, {"iter": it, "frames": frames, "updates": updates})
        if out_of_time:
            break
    collector.shutdown()
    seconds = time.time() - start
    after = run_eval(it)
    save_checkpoint(out, actor, loss_module, {"iter": it, "frames": frames, "updates": updates, "eval": after})
    result = {"iters": it, "frames": frames, "updates": updates, "seconds": seconds, "fps": frames / seconds,
              "before": before, "after": after, "constant_velocity": baseline, "history": history,
              "init": cfg.init, "config": asdict(cfg)}
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    plot_curves(out)
    logger.close()
    print(f"sac: before: {format_metrics(before)}\nsac: after:  {format_metrics(after)}", flush=True)
    return result


def mean_action(actor: Any, observation: Any) -> torch.Tensor:
    """The actor's deterministic action (tanh of the mean) with gradients, for the anchor term."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return actor(observation.clone(False))["action"]


def save_checkpoint(out: Path, actor: Any, loss_module: Any, extra: dict[str, Any]) -> None:
    """out/policy.pt: the actor as policies.save_policy writes it (what load_policy and `mpp bench` read; no V
    critic); out/sac_state.pt: the SAC loss module's state (twin Q, their targets, log alpha)."""
    from policies import save_policy

    save_policy(out / "policy.pt", actor, None, extra=extra)
    tmp = out / "sac_state.pt.tmp"
    torch.save({"loss_module": loss_module.state_dict(), "extra": extra}, tmp)
    tmp.replace(out / "sac_state.pt")


def main(argv: Sequence[str] | None = None) -> int:
    from train.config import parse_config

    run(parse_config(Config, argv, prog="python -m train.sac"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
