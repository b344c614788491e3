"""Joint training of a prediction-aware policy and its MultiPath++ predictor (PPO + lambda x predictor NLL).

    python -m train.joint --minutes 10 --lambda-nll 1          # predictor trained jointly
    python -m train.joint --minutes 10 --freeze-predictor true  # the same run, predictor fixed

Design. The env (`PredictorFeaturesEnv`) emits the predictor's input features for the controlled agent and its K
nearest agents; `PredictionTransform` (a TorchRL Transform on the collector side, no_grad) runs the predictor on
them and writes the `prediction` observation exactly as MPPReplay does, so the `set` policy (use_prediction=True,
e.g. policies/checkpoints/set_aware.pt) reads it unchanged. In the loss, each PPO minibatch recomputes its
forecasts WITH gradients from the stored features, so the clipped PPO objective and the critic loss reach the
predictor's encoder (the encoder shared by the policy, through `embedding`, and the forecast heads); a predictor
batch of windows replayed from the training split of the store (train/predictor.py's FeatureCache) adds
lambda x its GMM NLL, one batch per minibatch. `--freeze-predictor true` keeps the predictor fixed (no
recomputation: the collected forecasts are exact). Both checkpoints are saved (policy.pt, predictor.pt).
Evaluation before training, every `eval_every` iterations and at the end: the policy in closed loop on held-out
scenes (the eval env runs the live predictor) and the predictor's minADE6/minFDE6 on held-out windows.
`--policy-grad ego` recomputes with gradients only the controlled agent's embedding (the predictor's
encoder: about 1/(K+1) of the cost); `all` also recomputes the K agents' forecasts, so the policy loss reaches
the decoder too (on this CPU ~7x slower per iteration: 2 critic warm-up iterations in 10 minutes). `auto` (the
default) is `ego` for a policy that reads the embedding and `all` for one that reads the forecasts only (the
shipped policies since observation version 2), so that the policy loss always reaches the predictor.

When it helps (default store, set_aware init, seed 0, 1 thread on a CPU shared by ~7 jobs, 10-minute budgets,
48 held-out scenes in closed loop, 400 held-out predictor windows; one seed, so policy figures are noisy):
- lambda 0 (the policy loss alone trains the predictor) degrades it: minFDE6 0.957 -> 1.112 (ego, 30 iterations),
  held-out NLL -52.8 -> -40.2; with `all` rows, NLL -52.8 -> +1825 after two critic-only iterations.
- lambda 1 with --predictor-lr 1e-4 keeps it close but not better: minFDE6 0.957 -> 0.978 (ego, 30 iterations),
  0.988 (all, 2). With --predictor-lr 2e-5 (the default now) and --lr 3e-5, 83 iterations / 42,496 frames on a
  quieter machine: minFDE6 0.959 -> 0.946, minADE6 0.381 -> 0.383: the forecasts do not get worse while the
  policy trains (closed loop return 5.68 -> 5.89, collision 0.083 -> 0.104 on 48 episodes: within noise).
- a frozen predictor is exact by construction and the cheapest. On this synthetic data, with a predictor pretrained
  on the same distribution, joint training does not improve the forecasts within minutes, and no policy gain
  could be told apart from PPO's run-to-run noise. Use it when the predictor was pretrained on other data than
  the policy drives on (it fine-tunes on the replayed logs while the policy adapts), with lambda >= 1 and a low
  --predictor-lr; otherwise freeze it.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from train.common import PPOSettings, SceneSettings, actor_critic_groups, format_metrics, ppo_loss

PREDICTOR_METRICS = ("minADE6", "minFDE6", "miss_rate6", "loss")


@dataclass
class Config(PPOSettings, SceneSettings):
    """PPO + lambda x predictor NLL, the predictor as a TorchRL Transform (or frozen) on the batched MPPReplay env."""

    out: str = "runs/joint"
    init: str = "policies/checkpoints/set_aware.pt"  # policy checkpoint to start from ("" = fresh set policy)
    predictor: str = "default"  # the predictor to train jointly: "default" or a checkpoint path
    lambda_nll: float = 1.0  # weight of the predictor's NLL on replayed log windows
    freeze_predictor: bool = False  # keep the predictor fixed (no gradient, no NLL)
    policy_grad: str = "auto"  # recomputed with gradients: ego (embedding) | all (~9x cost) | auto (ego if read)
    predictor_lr: float = 2e-5  # 1e-4 drifted the forecasts (minFDE6 +2% in 10 minutes); 2e-5 did not
    predictor_batch_size: int = 64  # predictor windows per PPO minibatch
    predictor_grad_clip: float = 5.0  # gradient norm clip of the predictor's update
    window_stride: int = 10  # sliding windows over the logs (train/predictor.py)
    max_cache_samples: int = 20_000  # predictor training samples whose features are cached
    max_val_windows: int = 400  # held-out predictor windows evaluated
    forecast_every: int = 1  # kept for the eval env; the transform forecasts every step
    rollout_steps: int = 64  # steps per env per PPO iteration
    critic_warmup_iters: int = 2  # with --init: iterations fitting only the critic (and the predictor)
    eval_every: int = 10  # iterations between closed-loop evaluations
    width: int = 64  # without --init
    num_blocks: int = 2  # policy encoder blocks (without --init)


def env_options(cfg: Config) -> dict[str, Any]:
    """MPPReplay options shared by the training env and the evaluation env."""
    return {"forecast_every": cfg.forecast_every, "terminate_on": tuple(t for t in cfg.terminate_on.split(",") if t)}


class PredictorBatches:
    """Random batches (features, targets, valid, headings) of the cached predictor windows of some scenes."""

    def __init__(self, scenes: list, model: Any, stride: int, max_samples: int, seed: int):
        from mpp_env.predictor.evaluate import prediction_windows
        from train.predictor import FeatureCache, subsample_windows

        windows = prediction_windows(scenes, model.cfg.horizon, stride=stride)
        if not windows:
            raise ValueError("no predictor training windows: no tracks_to_predict valid with a future")
        windows = subsample_windows(windows, max_samples, np.random.default_rng(seed))
        self.cache = FeatureCache(scenes, windows, model.cfg)
        self.generator = torch.Generator().manual_seed(seed)

    def sample(self, size: int, device: Any) -> tuple[dict[str, torch.Tensor], ...]:
        rows = torch.randint(self.cache.size, (size,), generator=self.generator)
        return self.cache.batch(rows, torch.device(device))


def predictor_nll(model: Any, batch: tuple[dict[str, torch.Tensor], ...]) -> torch.Tensor:
    """The predictor's training loss (per-head hard-assignment GMM NLL + mode classification, bootstrapped)."""
    feats, targets, valid, headings = batch
    was_training = model.training
    model.train()
    out = model(feats)
    loss = model.loss(out, targets, valid, target_headings=headings)["loss"]
    model.train(was_training)
    return loss


def policy_grad_rows(policy_grad: str, actor: Any) -> str:
    """The forecast rows recomputed with gradients: `auto` -> `ego` when the policy reads the predictor's embedding,
    else `all`; `ego` for a policy that does not read it is an error (no path from its loss to the predictor)."""
    reads_embedding = bool(getattr(actor.policy_config, "read_embedding", True))
    if policy_grad == "auto":
        return "ego" if reads_embedding else "all"
    if policy_grad == "ego" and not reads_embedding:
        raise ValueError("--policy-grad ego: this policy does not read prediction/embedding, so its loss cannot reach "
                         "the predictor through it; use --policy-grad all (or auto)")
    if policy_grad not in ("ego", "all"):
        raise ValueError(f"--policy-grad must be auto, ego or all, got {policy_grad!r}")
    return policy_grad


def joint_loss(mb: Any, loss_module: Any, transform: Any, predictor_batch: Any, lambda_nll: float,
               policy_terms: bool = True, rows: str = "ego") -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """PPO loss of minibatch `mb` on forecasts recomputed with gradients (unless the predictor is frozen; `rows`
    as PredictionTransform.forecast), plus lambda x the predictor NLL of `predictor_batch`.
    `policy_terms=False`: the critic loss only (warm-up)."""
    if not transform.freeze:
        mb = transform.forecast(mb, grad=True, rows=rows)
    losses = loss_module(mb)
    loss = losses["loss_critic"]
    if policy_terms:
        loss = loss + losses["loss_objective"] + losses.get("loss_entropy", torch.zeros(()))
    terms = {k: losses[k].detach() for k in ("loss_objective", "loss_critic", "entropy", "kl_approx",
                                              "clip_fraction") if k in losses.keys()}
    if not transform.freeze and lambda_nll > 0 and predictor_batch is not None:
        nll = predictor_nll(transform.model, predictor_batch)
        loss = loss + lambda_nll * nll
        terms["predictor_nll"] = nll.detach()
    return loss, terms


def run(cfg: Config) -> dict[str, Any]:
    """Train for `cfg.minutes`; returns before/after held-out policy and predictor metrics (also out/metrics.json)."""
    from torchrl.collectors import Collector
    from torchrl.envs import TransformedEnv
    from torchrl.objectives.value import GAE

    from mpp_env.predictor import MultiPathPP
    from mpp_env.predictor.evaluate import prediction_windows
    from policies import load_policy, make_actor_critic
    from train.common import open_run, split_store
    from train.policy_eval import evaluate, evaluation_env, policy_controller
    from train.prediction_transform import FEATURES, PredictionTransform, PredictorFeaturesEnv
    from train.predictor import FeatureCache, validate

    out, logger, store, train_ids, eval_ids = open_run(cfg)
    heldout_ids = split_store(store, cfg.holdout_fraction, cfg.holdout_seeds_from)[1]  # predictor eval: all of them
    train_scenes = [store.get(i) for i in train_ids]
    eval_scenes = [store.get(i) for i in eval_ids]
    heldout_scenes = [store.get(i) for i in heldout_ids]

    model = MultiPathPP.from_pretrained(cfg.predictor).to(cfg.device)
    transform = PredictionTransform(model, freeze=cfg.freeze_predictor)
    options = env_options(cfg)
    base = PredictorFeaturesEnv(min(cfg.num_envs, len(train_ids)), model.cfg.features, device=cfg.device,
                                seed=cfg.seed, data=train_scenes, **options)
    env = TransformedEnv(base, transform)
    if cfg.init:
        actor, critic, _ = load_policy(cfg.init)
        if not actor.policy_config.use_prediction:
            raise ValueError(f"--init {cfg.init}: a prediction-blind policy; joint training needs use_prediction=True")
        print(f"joint: policy from {cfg.init} ({actor.policy_config.kind})")
    else:
        actor, critic = make_actor_critic(env.observation_spec, env.action_spec, kind="set", use_prediction=True,
                                          width=cfg.width, num_blocks=cfg.num_blocks)
    actor.to(cfg.device)
    critic.to(cfg.device)
    cfg.policy_grad = policy_grad_rows(cfg.policy_grad, actor)
    print(f"joint: the policy loss reaches the predictor through rows={cfg.policy_grad}")

    # Held-out evaluation: closed loop (the eval env runs the live predictor) and open-loop forecasting.
    eval_env = evaluation_env(min(16, len(eval_ids)), data=eval_scenes, predictor=model,
                              observation={"prediction": True}, **options)
    val_windows = prediction_windows(heldout_scenes, model.cfg.horizon, stride=cfg.window_stride)
    val_windows = [val_windows[i] for i in np.random.default_rng(cfg.seed).permutation(len(val_windows))
                   [: cfg.max_val_windows]]
    val_cache = FeatureCache(heldout_scenes, val_windows, model.cfg) if val_windows else None
    nll_batches = None
    if not cfg.freeze_predictor and cfg.lambda_nll > 0:
        nll_batches = PredictorBatches(train_scenes, model, cfg.window_stride, cfg.max_cache_samples, cfg.seed)
        print(f"joint: {nll_batches.cache.size} predictor training samples from {len(train_scenes)} scenes")

    def run_eval(it: int) -> dict[str, float]:
        metrics = evaluate(eval_env, policy_controller(actor, cfg.device), eval_ids)
        fcst = validate(model, heldout_scenes, val_windows, torch.device(cfg.device), val_cache) if val_windows \
            else {}
        model.eval()
        metrics.update({f"predictor_{k}": float(fcst[k]) for k in PREDICTOR_METRICS if k in fcst})
        logger.log(it, {f"eval/{k}": v for k, v in metrics.items()})
        pred = "  ".join(f"{k} {fcst[k]:.3f}" for k in PREDICTOR_METRICS if k in fcst)
        print(f"joint: iter {it} eval: {format_metrics(metrics)} | predictor {pred}", flush=True)
        return metrics

    before = run_eval(0)
    collector = Collector(env, actor, frames_per_batch=base.num_envs * cfg.rollout_steps, total_frames=-1,
                          device=cfg.device, auto_register_policy_transforms=False)
    advantage = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=critic, average_gae=False)
    loss_module = ppo_loss(cfg, actor, critic)
    policy_params = list(actor.parameters()) + list(critic.parameters())
    groups = actor_critic_groups(cfg, actor, critic)
    if not cfg.freeze_predictor:
        groups.append({"params": list(model.parameters()), "lr": cfg.predictor_lr})
    optim = torch.optim.Adam(groups)
    warmup = cfg.critic_warmup_iters if cfg.init else 0
    start, frames, it = time.time(), 0, 0
    history = []
    for data in collector:
        it += 1
        frames += data.numel()
        with torch.no_grad():
            advantage(data)
        flat = data.exclude(("next", FEATURES)).reshape(-1)  # the next states' inputs are not needed any more
        stats: dict[str, list[float]] = {}
        for _ in range(cfg.epochs):
            perm = torch.randperm(flat.numel())
            for i in range(0, flat.numel(), cfg.minibatch_size):
                mb = flat[perm[i : i + cfg.minibatch_size]]
                pbatch = nll_batches.sample(cfg.predictor_batch_size, cfg.device) if nll_batches else None
                loss, terms = joint_loss(mb, loss_module, transform, pbatch, cfg.lambda_nll, policy_terms=it > warmup,
                                         rows=cfg.policy_grad)
                optim.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(policy_params, cfg.max_grad_norm)
                if not cfg.freeze_predictor:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.predictor_grad_clip)
                optim.step()
                for k, v in terms.items():
                    stats.setdefault(k, []).append(float(v.mean()))
        model.eval()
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
        nll = f" predictor_nll {scalars['train/predictor_nll']:.3f}" if "train/predictor_nll" in scalars else ""
        print(f"joint: iter {it} frames {frames} fps {frames / elapsed:.0f} reward {scalars['train/reward']:.3f}"
              f"{nll}{' (critic warm-up)' if it <= warmup else ''}", flush=True)
        out_of_time = elapsed >= cfg.minutes * 60 or (cfg.max_iters and it >= cfg.max_iters)
        if it % cfg.eval_every == 0 and not out_of_time:
            history.append({"iter": it, "frames": frames, **run_eval(it)})
            save_checkpoints(out, actor, critic, model, cfg, {"iter": it, "frames": frames})
        if out_of_time:
            break
    collector.shutdown()
    after = run_eval(it)
    save_checkpoints(out, actor, critic, model, cfg, {"iter": it, "frames": frames, "eval": after})
    result = {"iters": it, "frames": frames, "seconds": time.time() - start, "before": before, "after": after,
              "history": history, "config": asdict(cfg)}
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    logger.close()
    for tag, m in (("before", before), ("after", after)):
        print(f"joint: {tag}: {format_metrics(m)}  predictor minFDE6 {m.get('predictor_minFDE6', float('nan')):.3f}"
              f" minADE6 {m.get('predictor_minADE6', float('nan')):.3f}", flush=True)
    return result


def save_checkpoints(out: Path, actor: Any, critic: Any, model: Any, cfg: Config, extra: dict[str, Any]) -> None:
    """out/policy.pt (policies.save_policy) and out/predictor.pt (MultiPathPP.save, loadable by from_pretrained)."""
    from policies import save_policy

    save_policy(out / "policy.pt", actor, critic, extra=extra)
    meta = {k: v for k, v in extra.items() if k != "eval"}
    model.save(out / "predictor.pt", normalization=model.normalization, joint_from=cfg.predictor,
               lambda_nll=cfg.lambda_nll, frozen=cfg.freeze_predictor, **meta)


def main(argv: Sequence[str] | None = None) -> int:
    from train.config import parse_config

    run(parse_config(Config, argv, prog="python -m train.joint"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
