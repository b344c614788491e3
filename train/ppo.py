"""PPO on MPPReplay with TorchRL: a Collector over the batched env, GAE, ClipPPOLoss.

    python -m train.ppo --minutes 15 --init runs/bc/policy.pt --out runs/ppo

Optionally starts from a behaviour-cloned checkpoint (`--init`): the actor keeps its weights, the critic
is fitted alone for `critic_warmup_iters` iterations first so that early advantages are not noise.
Evaluation: closed loop on held-out scenarios (deterministic actions) before training, every
`eval_every` iterations, and at the end; curves in TensorBoard and as a PNG.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from train.common import format_metrics


@dataclass
class Config:
    """PPO (TorchRL Collector + GAE + ClipPPOLoss) on the batched MPPReplay env."""

    data: str = "default"
    out: str = "runs/ppo"
    seed: int = 0
    device: str = "cpu"
    threads: int = 1  # torch CPU threads (the CPUs are shared)
    minutes: float = 15.0  # wall-clock budget of the training loop
    max_iters: int = 0  # stop after this many iterations (0 = time budget only)
    init: str = ""  # a policy checkpoint (e.g. from train.bc) to start from
    kind: str = "set"  # without --init: set | mlp
    use_prediction: bool = True  # without --init
    predictor: str = "default"
    forecast_every: int = 1
    terminate_on: str = "collision"  # comma-separated episode ends: collision, offroad, goal ("" = none)
    holdout_fraction: float = 0.2
    holdout_seeds_from: int = -1  # >= 0: hold out instead the scenes whose metadata seed is >= this
    max_train_scenarios: int = 0
    max_eval_scenarios: int = 48
    num_envs: int = 8
    rollout_steps: int = 64  # steps per env per iteration: frames_per_batch = num_envs x rollout_steps
    epochs: int = 4
    minibatch_size: int = 256
    lr: float = 1e-4
    critic_lr: float = 5e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coeff: float = 0.0
    critic_coeff: float = 0.5
    max_grad_norm: float = 0.5
    critic_warmup_iters: int = 2  # with --init: iterations fitting only the critic
    eval_every: int = 10  # iterations between closed-loop evaluations
    width: int = 64
    num_blocks: int = 2


def env_kwargs(cfg: Config, use_prediction: bool) -> dict[str, Any]:
    predictor = None if cfg.predictor.lower() == "none" or not use_prediction else cfg.predictor
    return {"predictor": predictor, "observation": {"prediction": bool(use_prediction)},
            "forecast_every": cfg.forecast_every,
            "terminate_on": tuple(t for t in cfg.terminate_on.split(",") if t)}


def run(cfg: Config) -> dict[str, Any]:
    """Train for `cfg.minutes`; returns before/after held-out metrics (also in out/metrics.json)."""
    from torchrl.collectors import Collector
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    from mpp_env.data.store import ScenarioStore
    from policies import load_policy, make_actor_critic, save_policy
    from train.common import RunLogger, seed_everything, split_store
    from train.policy_eval import constant_velocity_controller, evaluate, evaluation_env, policy_controller
    from train.torchrl_env import MPPTorchEnv

    seed_everything(cfg.seed)
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    logger = RunLogger(out, cfg)
    store = ScenarioStore(cfg.data)
    train_ids, heldout_ids = split_store(store, cfg.holdout_fraction, cfg.holdout_seeds_from)
    if cfg.max_train_scenarios:
        train_ids = train_ids[: cfg.max_train_scenarios]
    eval_ids = heldout_ids[: cfg.max_eval_scenarios] if cfg.max_eval_scenarios else heldout_ids

    if cfg.init:
        actor, critic, extra = load_policy(cfg.init)
        use_prediction = actor.policy_config.use_prediction
        print(f"ppo: initialised from {cfg.init} ({actor.policy_config.kind}, use_prediction={use_prediction})")
    else:
        actor = critic = None
        use_prediction = cfg.use_prediction
    kwargs = env_kwargs(cfg, use_prediction)
    env = MPPTorchEnv(min(cfg.num_envs, len(train_ids)), device=cfg.device, seed=cfg.seed,
                      data=[store.get(i) for i in train_ids], **kwargs)
    if actor is None:
        actor, critic = make_actor_critic(env.observation_spec, env.action_spec, kind=cfg.kind,
                                          use_prediction=use_prediction, width=cfg.width, num_blocks=cfg.num_blocks)
    actor.to(cfg.device)
    critic.to(cfg.device)
    eval_scenes = [store.get(i) for i in eval_ids]
    eval_env = evaluation_env(min(16, len(eval_ids)), data=eval_scenes, **kwargs)
    blind_env = evaluation_env(min(16, len(eval_ids)), data=eval_scenes,  # same episodes, no forecasts needed
                               **{**kwargs, "predictor": None, "observation": {"prediction": False}})

    def run_eval(it: int, tag: str = "eval") -> dict[str, float]:
        metrics = evaluate(eval_env, policy_controller(actor, cfg.device), eval_ids)
        logger.log(it, {f"{tag}/{k}": v for k, v in metrics.items()})
        print(f"ppo: iter {it} {tag}: {format_metrics(metrics)}", flush=True)
        return metrics

    baseline = evaluate(blind_env, constant_velocity_controller(), eval_ids)
    logger.log(0, {f"baseline_constant_velocity/{k}": v for k, v in baseline.items()})
    before = run_eval(0)

    frames_per_batch = env.num_envs * cfg.rollout_steps
    collector = Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=-1, device=cfg.device,
                          auto_register_policy_transforms=False)
    # No vmap over the critic: the MCG layers branch on their masks, which vmap cannot trace.
    advantage = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=critic, average_gae=False,
                    deactivate_vmap=True)
    loss_module = ClipPPOLoss(actor, critic, clip_epsilon=cfg.clip_epsilon, entropy_bonus=cfg.entropy_coeff > 0,
                              entropy_coeff=cfg.entropy_coeff, critic_coeff=cfg.critic_coeff,
                              loss_critic_type="l2", normalize_advantage=True)
    optim = torch.optim.Adam([
        {"params": list(actor.parameters()), "lr": cfg.lr},
        {"params": list(critic.parameters()), "lr": cfg.critic_lr},
    ])
    warmup = cfg.critic_warmup_iters if cfg.init else 0
    start, frames, it = time.time(), 0, 0
    history = []
    for data in collector:
        it += 1
        frames += data.numel()
        with torch.no_grad():
            advantage(data)
        flat = data.reshape(-1)
        stats: dict[str, list[float]] = {}
        for _ in range(cfg.epochs):
            perm = torch.randperm(flat.numel())
            for i in range(0, flat.numel(), cfg.minibatch_size):
                mb = flat[perm[i : i + cfg.minibatch_size]]
                losses = loss_module(mb)
                loss = losses["loss_critic"]
                if it > warmup:
                    loss = loss + losses["loss_objective"] + losses.get("loss_entropy", torch.zeros(()))
                optim.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(loss_module.parameters(), cfg.max_grad_norm)
                optim.step()
                for k in ("loss_objective", "loss_critic", "entropy", "kl_approx", "clip_fraction"):
                    if k in losses.keys():
                        stats.setdefault(k, []).append(float(losses[k].detach().mean()))
        collector.update_policy_weights_()
        elapsed = time.time() - start
        done = data["next", "done"].squeeze(-1)
        scalars = {f"train/{k}": sum(v) / len(v) for k, v in stats.items()}
        scalars.update({"train/reward": float(data["next", "reward"].mean()), "train/fps": frames / elapsed,
                        "train/frames": frames, "train/critic_only": float(it <= warmup)})
        if done.any():
            for name in ("progress_ratio", "collision", "log_divergence"):
                scalars[f"train/episode_{name}"] = float(data["next", "episode", name][done].mean())
        logger.log(it, scalars)
        print(f"ppo: iter {it} frames {frames} fps {frames / elapsed:.0f} reward {scalars['train/reward']:.3f}"
              f" {'(critic warm-up)' if it <= warmup else ''}", flush=True)
        out_of_time = elapsed >= cfg.minutes * 60 or (cfg.max_iters and it >= cfg.max_iters)
        if it % cfg.eval_every == 0 and not out_of_time:
            history.append({"iter": it, "frames": frames, **run_eval(it)})
            save_policy(out / "policy.pt", actor, critic, extra={"iter": it, "frames": frames})
        if out_of_time:
            break
    collector.shutdown()
    after = run_eval(it)
    save_policy(out / "policy.pt", actor, critic, extra={"iter": it, "frames": frames, "eval": after})
    result = {"iters": it, "frames": frames, "seconds": time.time() - start, "before": before, "after": after,
              "constant_velocity": baseline, "history": history, "init": cfg.init, "config": asdict(cfg)}
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    plot_curves(out)
    logger.close()
    print(f"ppo: before: {format_metrics(before)}\nppo: after:  {format_metrics(after)}", flush=True)
    return result


def plot_curves(out: Path) -> Path | None:
    """training and evaluation curves from out/scalars.jsonl -> out/curves.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in (out / "scalars.jsonl").read_text().splitlines() if line.strip()]
    panels = [("train/reward", "train reward / step"), ("train/episode_progress_ratio", "train progress ratio"),
              ("eval/return", "held-out return"), ("eval/progress_ratio", "held-out progress ratio"),
              ("eval/collision", "held-out collision rate"), ("eval/log_divergence", "held-out log divergence (m)")]
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5))
    for ax, (key, title) in zip(axes.ravel(), panels):
        pts = [(r["step"], r[key]) for r in rows if key in r]
        if pts:
            ax.plot(*zip(*pts), marker="o" if key.startswith("eval") else None)
        ax.set_title(title)
        ax.set_xlabel("iteration")
    fig.tight_layout()
    path = out / "curves.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    from train.common import parse_config

    run(parse_config(Config, argv, prog="python -m train.ppo"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
