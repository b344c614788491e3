"""PPO on MPPReplay with TorchRL: a Collector over the batched env (or several worker processes), GAE,
ClipPPOLoss.

    python -m train.ppo --minutes 15 --init policies/checkpoints/set_blind.pt --holdout-seeds-from 192 \
        --val-seeds-from 168 --lr 3e-5 --critic-warmup-iters 5 --eval-per-scene 4 --max-val-scenarios 24 \
        --eval-every 5 --collision-guard true --out runs/ppo

Optionally starts from a behaviour-cloned checkpoint (`--init`): the actor keeps its weights, the critic
is fitted alone for `critic_warmup_iters` iterations first so that early advantages are not noise; an
iteration's epochs stop early once the approximate KL to the collecting policy exceeds `target_kl`.
Three splits: train, validation (picks the best checkpoint, `policy_best.pt`) and test (evaluated only
before training and after it). Each held-out scene gives `eval_per_scene` episodes (the sdc and other
logged vehicles), so the metrics come with standard errors and the before/after change with a paired one.
Collection: `--collector-kind single` (torchrl Collector), `multi` (MultiSyncCollector, `collector_workers`
processes with `num_envs` scenes each) or `distributed` (train.distributed, torch.distributed workers).
Curves in TensorBoard and as a PNG.
"""

from __future__ import annotations

import functools
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from train.common import PPOSettings, SceneSettings, actor_critic_groups, format_metrics, ppo_loss


@dataclass
class Config(PPOSettings, SceneSettings):
    """PPO (TorchRL Collector + GAE + ClipPPOLoss) on the batched MPPReplay env."""

    out: str = "runs/ppo"
    minutes: float = 15.0  # wall-clock budget of the training loop
    kind: str = "set"  # without --init: set | mlp
    use_prediction: bool = True  # without --init
    val_fraction: float = 0.1  # of the training scenes, the last ones validate (when val_seeds_from < 0)
    val_seeds_from: int = -1  # >= 0: validate instead on the training scenes whose seed is >= this
    max_val_scenarios: int = 24  # (0 = all; never more than max_eval_scenarios)
    eval_per_scene: int = 4  # episodes per held-out scene: the sdc, then other logged vehicles
    eval_seed: int = 0  # draws those vehicles (the same episodes before and after)
    eval_envs: int = 16  # scenes evaluated together
    test_final: bool = True  # also test the last weights (besides the best validated ones)
    select_on: str = "return"  # validation metric (higher is better) that picks policy_best.pt
    collision_guard: bool = True  # only checkpoints whose validation collision rate is <= the initial one's
    collector_kind: str = "auto"  # single | multi | distributed (auto: single for 1 worker, else multi)
    collector_workers: int = 1  # collection processes (multi / distributed), num_envs scenes each
    rollout_steps: int = 64  # steps per env per iteration: frames_per_batch = num_envs x rollout_steps
    target_kl: float = 0.02  # stop an iteration's epochs once the mean approximate KL exceeds this (0 = off)
    critic_warmup_iters: int = 5  # with --init: iterations fitting only the critic
    eval_every: int = 5  # iterations between closed-loop evaluations
    width: int = 64  # policy encoder width (without --init)
    num_blocks: int = 2  # policy encoder blocks (without --init)


def env_kwargs(cfg: Config, use_prediction: bool) -> dict[str, Any]:
    predictor = None if cfg.predictor.lower() == "none" or not use_prediction else cfg.predictor
    return {"predictor": predictor, "observation": {"prediction": bool(use_prediction)},
            "forecast_every": cfg.forecast_every,
            "terminate_on": tuple(t for t in cfg.terminate_on.split(",") if t)}


def make_train_env(store_path: str, scenario_ids: Sequence[str], num_envs: int, seed: int, device: str,
                   env_options: dict[str, Any]) -> Any:
    """An MPPTorchEnv over the named scenarios of a store: module level, so that a `functools.partial` of it
    pickles into collector worker processes (which open the store themselves)."""
    from mpp_env.data.store import ScenarioStore
    from train.torchrl_env import MPPTorchEnv

    torch.set_num_threads(1)
    store = ScenarioStore(store_path)
    return MPPTorchEnv(min(num_envs, len(scenario_ids)), device=device, seed=seed,
                       data=[store.get(i) for i in scenario_ids], **env_options)


def collector_kind(cfg: Config) -> str:
    kind = cfg.collector_kind
    if kind == "auto":
        kind = "single" if cfg.collector_workers <= 1 else "multi"
    if kind not in ("single", "multi", "distributed"):
        raise ValueError(f"collector_kind must be auto, single, multi or distributed, got {cfg.collector_kind!r}")
    if cfg.collector_workers < 1:
        raise ValueError(f"collector_workers must be at least 1, got {cfg.collector_workers}")
    return kind


def make_collector(cfg: Config, env_fn: Callable[[int], Callable[[], Any]], actor: Any, frames_per_batch: int
                   ) -> Any:
    """The collector `cfg.collector_kind` names; `env_fn(worker)` is a picklable factory of worker's env."""
    kind = collector_kind(cfg)
    if kind == "single":
        from torchrl.collectors import Collector

        return Collector(env_fn(0)(), actor, frames_per_batch=frames_per_batch, total_frames=-1, device=cfg.device,
                         auto_register_policy_transforms=False)
    if kind == "multi":
        from torchrl.collectors import MultiSyncCollector

        collector = MultiSyncCollector([env_fn(w) for w in range(cfg.collector_workers)], actor,
                                       frames_per_batch=frames_per_batch, total_frames=-1, device=cfg.device,
                                       cat_results="stack", num_threads=1, num_sub_threads=1,
                                       auto_register_policy_transforms=False)
        # Each worker process starts with its own torch/numpy RNG state, so its action sampling (and its env's
        # draws) would differ run to run: seed them from the run's seed (worker i: the i-th seed of torchrl's
        # chain, its env reset with it).
        collector.set_seed(cfg.seed)
        return collector
    try:
        from train.distributed import make_distributed_collector
    except ImportError as e:
        raise RuntimeError(f"collector_kind distributed needs train.distributed.make_distributed_collector ({e})"
                           ) from e
    return make_distributed_collector(env_fn(0), actor, frames_per_batch, cfg.collector_workers, device="cpu",
                                      backend="gloo", seed=cfg.seed)


def split_three(store: Any, cfg: Config) -> tuple[list[str], list[str], list[str]]:
    """(train, validation, test) scenario ids: test by `split_store`, validation carved out of the rest."""
    from train.common import split_ids, split_store

    rest, test = split_store(store, cfg.holdout_fraction, cfg.holdout_seeds_from)
    if cfg.val_seeds_from >= 0:
        seeds = {store.ids[i]: int(store[i].metadata.get("seed", -1)) for i in range(len(store))}
        train = [sid for sid in rest if seeds[sid] < cfg.val_seeds_from]
        val = [sid for sid in rest if seeds[sid] >= cfg.val_seeds_from]
    else:
        train, val = split_ids(rest, cfg.val_fraction)
    if not train or not val or not test:
        raise ValueError(f"split of {store.path}: {len(train)} train, {len(val)} validation, {len(test)} test"
                         " scenes; each needs at least one")
    return train, val, test


def run(cfg: Config) -> dict[str, Any]:
    """Train for `cfg.minutes` of collection + updates; returns test metrics before (init), after (the best
    validated checkpoint) and final, with standard errors and paired changes (also in out/metrics.json)."""
    from torchrl.objectives.value import GAE

    from mpp_env.data.store import ScenarioStore
    from policies import load_policy, make_actor_critic, save_policy
    from train.common import RunLogger, seed_everything
    from train.policy_eval import (
        constant_velocity_controller,
        episode_rows,
        evaluation_env,
        evaluation_episodes,
        paired_difference,
        policy_controller,
        summarize,
    )

    seed_everything(cfg.seed)
    torch.set_num_threads(cfg.threads)
    kind = collector_kind(cfg)
    out = Path(cfg.out)
    logger = RunLogger(out, cfg)
    store = ScenarioStore(cfg.data)
    train_ids, val_ids, test_ids = split_three(store, cfg)
    if cfg.max_train_scenarios:
        train_ids = train_ids[: cfg.max_train_scenarios]
    test_ids = test_ids[: cfg.max_eval_scenarios] if cfg.max_eval_scenarios else test_ids
    val_cap = min(c for c in (cfg.max_val_scenarios, cfg.max_eval_scenarios, len(val_ids)) if c > 0)
    val_ids = val_ids[:val_cap]  # validation at most as large as the test split

    if cfg.init:
        actor, critic, extra = load_policy(cfg.init)
        use_prediction = actor.policy_config.use_prediction
        print(f"ppo: initialised from {cfg.init} ({actor.policy_config.kind}, use_prediction={use_prediction})")
    else:
        actor = critic = None
        use_prediction = cfg.use_prediction
    kwargs = env_kwargs(cfg, use_prediction)
    workers = 1 if kind == "single" else cfg.collector_workers

    def env_fn(worker: int) -> Callable[[], Any]:
        return functools.partial(make_train_env, str(store.path), tuple(train_ids), cfg.num_envs,
                                 cfg.seed + 1000 * worker, cfg.device, kwargs)

    if actor is None:
        probe = make_train_env(str(store.path), train_ids, cfg.num_envs, cfg.seed, cfg.device, kwargs)
        actor, critic = make_actor_critic(probe.observation_spec, probe.action_spec, kind=cfg.kind,
                                          use_prediction=use_prediction, width=cfg.width, num_blocks=cfg.num_blocks)
        probe.close()
    actor.to(cfg.device)
    critic.to(cfg.device)

    def episodes_of(ids: Sequence[str]) -> tuple[Any, list[tuple[str, int]]]:
        scenes = [store.get(i) for i in ids]
        return scenes, evaluation_episodes(scenes, cfg.eval_per_scene, cfg.eval_seed)

    test_scenes, test_episodes = episodes_of(test_ids)
    val_scenes, val_episodes = episodes_of(val_ids)
    test_env = evaluation_env(min(cfg.eval_envs, len(test_episodes)), data=test_scenes, **kwargs)
    val_env = evaluation_env(min(cfg.eval_envs, len(val_episodes)), data=val_scenes, **kwargs)
    print(f"ppo: {len(train_ids)} train scenes, validation {len(val_episodes)} episodes ({len(val_ids)} scenes),"
          f" test {len(test_episodes)} episodes ({len(test_ids)} scenes); collector {kind} x{workers}", flush=True)

    def test_rows(tag: str, it: int) -> list[dict[str, float]]:
        rows = episode_rows(test_env, policy_controller(actor, cfg.device), test_episodes)
        metrics = summarize(rows)
        logger.log(it, {f"{tag}/{k}": v for k, v in metrics.items()})
        print(f"ppo: iter {it} {tag}: {format_metrics(metrics)}  (± {format_metrics(_se(metrics))})", flush=True)
        return rows

    def validate(it: int) -> dict[str, float]:
        metrics = summarize(episode_rows(val_env, policy_controller(actor, cfg.device), val_episodes))
        logger.log(it, {f"eval/{k}": v for k, v in metrics.items()})
        print(f"ppo: iter {it} validation: {format_metrics(metrics)}", flush=True)
        return metrics

    blind_env = evaluation_env(min(cfg.eval_envs, len(test_episodes)), data=test_scenes,  # no forecasts needed
                               **{**kwargs, "predictor": None, "observation": {"prediction": False}})
    baseline = summarize(episode_rows(blind_env, constant_velocity_controller(), test_episodes))
    logger.log(0, {f"baseline_constant_velocity/{k}": v for k, v in baseline.items()})
    before_rows = test_rows("test_before", 0)
    best = initial = validate(0)
    best_iter = 0
    save_policy(out / "policy_best.pt", actor, critic, extra={"iter": 0, "frames": 0, "val": best})

    frames_per_batch = workers * min(cfg.num_envs, len(train_ids)) * cfg.rollout_steps
    collector = make_collector(cfg, env_fn, actor, frames_per_batch)
    advantage = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=critic, average_gae=False)
    loss_module = ppo_loss(cfg, actor, critic)
    optim = torch.optim.Adam(actor_critic_groups(cfg, actor, critic))
    warmup = cfg.critic_warmup_iters if cfg.init else 0
    train_seconds, frames, it = 0.0, 0, 0
    wall_start, cpu_start = time.time(), time.process_time()
    history = []
    tick = time.time()
    for data in collector:
        it += 1
        frames += data.numel()
        collect_seconds = time.time() - tick
        with torch.no_grad():
            advantage(data)
        stats, epochs_run = ppo_update(data.reshape(-1), loss_module, optim, cfg, actor_too=it > warmup)
        collector.update_policy_weights_()
        train_seconds += time.time() - tick
        done = data["next", "done"].squeeze(-1)
        scalars = {f"train/{k}": sum(v) / len(v) for k, v in stats.items()}
        scalars.update({"train/reward": float(data["next", "reward"].mean()), "train/fps": frames / train_seconds,
                        "train/collect_fps": data.numel() / max(collect_seconds, 1e-9), "train/frames": frames,
                        "train/epochs": epochs_run, "train/critic_only": float(it <= warmup)})
        if done.any():
            for name in ("progress_ratio", "collision", "log_divergence"):
                scalars[f"train/episode_{name}"] = float(data["next", "episode", name][done].mean())
        logger.log(it, scalars)
        print(f"ppo: iter {it} frames {frames} fps {frames / train_seconds:.0f} reward {scalars['train/reward']:.3f}"
              f" kl {scalars.get('train/kl_approx', 0.0):.4f} epochs {epochs_run}"
              f" {'(critic warm-up)' if it <= warmup else ''}", flush=True)
        out_of_time = train_seconds >= cfg.minutes * 60 or (cfg.max_iters and it >= cfg.max_iters)
        if it % cfg.eval_every == 0 or out_of_time:
            metrics = validate(it)
            history.append({"iter": it, "frames": frames, **metrics})
            save_policy(out / "policy.pt", actor, critic, extra={"iter": it, "frames": frames, "val": metrics})
            if is_better(metrics, best, initial, cfg):
                best, best_iter = metrics, it
                save_policy(out / "policy_best.pt", actor, critic, extra={"iter": it, "frames": frames, "val": best})
        if out_of_time:
            break
        tick = time.time()
    collector.shutdown()
    wall_train, cpu_train = time.time() - wall_start, time.process_time() - cpu_start
    final_rows = test_rows("test_final", it) if cfg.test_final or best_iter == it else None
    if best_iter == it:
        after_rows = final_rows
    else:
        tuned, _, _ = load_policy(out / "policy_best.pt")
        actor.load_state_dict(tuned.state_dict())
        after_rows = test_rows("test_best", it) if best_iter else before_rows
    before, after = summarize(before_rows), summarize(after_rows)
    final = summarize(final_rows) if final_rows else None
    result = {"iters": it, "frames": frames, "seconds": train_seconds, "loop_seconds": wall_train,
              "loop_cpu_seconds": cpu_train, "load_average": list(os.getloadavg()),
              "best_iter": best_iter, "best_val": best, "collector": kind, "collector_workers": workers,
              "test_episodes": len(test_episodes), "val_episodes": len(val_episodes),
              "before": before, "after": after, "final": final,
              "change_best": paired_difference(before_rows, after_rows),
              "change_final": paired_difference(before_rows, final_rows) if final_rows else None,
              "constant_velocity": baseline, "history": history, "init": cfg.init, "config": asdict(cfg)}
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    plot_curves(out)
    logger.close()
    print(f"ppo: test before: {format_metrics(before)}\nppo: test after (best, iter {best_iter}):"
          f" {format_metrics(after)}\nppo: paired change: {format_metrics(result['change_best'])}"
          f"  (± {format_metrics(_se(result['change_best']))})", flush=True)
    return result


def is_better(candidate: dict[str, float], best: dict[str, float], initial: dict[str, float], cfg: Config) -> bool:
    """Whether a validated checkpoint replaces the best: a higher `select_on`, and with `collision_guard`
    a collision rate no higher than the initial policy's."""
    if cfg.collision_guard and candidate["collision"] > initial["collision"]:
        return False
    return candidate[cfg.select_on] > best[cfg.select_on]


def _se(metrics: dict[str, float]) -> dict[str, float]:
    return {k[:-3]: v for k, v in metrics.items() if k.endswith("_se")}


def ppo_update(flat: Any, loss_module: Any, optim: torch.optim.Optimizer, cfg: Config, actor_too: bool
               ) -> tuple[dict[str, list[float]], int]:
    """`cfg.epochs` passes of minibatch PPO over one batch (critic only unless `actor_too`); stops after an
    epoch whose mean approximate KL exceeds `cfg.target_kl`. Returns the loss statistics and epochs run."""
    stats: dict[str, list[float]] = {}
    for epoch in range(cfg.epochs):
        perm = torch.randperm(flat.numel())
        kls = []
        for i in range(0, flat.numel(), cfg.minibatch_size):
            mb = flat[perm[i : i + cfg.minibatch_size]]
            losses = loss_module(mb)
            loss = losses["loss_critic"]
            if actor_too:
                loss = loss + losses["loss_objective"] + losses.get("loss_entropy", torch.zeros(()))
            optim.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(loss_module.parameters(), cfg.max_grad_norm)
            optim.step()
            for k in ("loss_objective", "loss_critic", "entropy", "kl_approx", "clip_fraction"):
                if k in losses.keys():
                    stats.setdefault(k, []).append(float(losses[k].detach().mean()))
            if "kl_approx" in losses.keys():
                kls.append(float(losses["kl_approx"].detach().mean()))
        if actor_too and cfg.target_kl > 0 and kls and sum(kls) / len(kls) > cfg.target_kl:
            return stats, epoch + 1
    return stats, cfg.epochs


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
            ax.plot(*zip(*pts), marker="o" if key.startswith("eval") else None, label="validation")
        if key.startswith("eval/"):  # the test split: before training and the best checkpoint after it
            name = key.split("/", 1)[1]
            for tag, style in (("test_before", "s"), ("test_best", "*"), ("test_final", "x")):
                hit = [(r["step"], r[f"{tag}/{name}"], r.get(f"{tag}/{name}_se", 0.0)) for r in rows
                       if f"{tag}/{name}" in r]
                for step, value, se in hit:
                    ax.errorbar([step], [value], yerr=[se], fmt=style, capsize=3, label=tag.replace("_", " "))
            ax.legend(fontsize=7)
        ax.set_title(title)
        ax.set_xlabel("iteration")
    fig.tight_layout()
    path = out / "curves.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    from train.config import parse_config

    run(parse_config(Config, argv, prog="python -m train.ppo"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
