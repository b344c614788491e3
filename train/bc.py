"""Behaviour cloning from the logs: the expert actions of inverse dynamics, over a ScenarioStore.

    python -m train.bc --data default --minutes 5 --out runs/bc

1. Data (offline, no learning in the loop): every training scenario is replayed in the batched MPPReplay
   engine with the expert action of inverse dynamics (`info["expert_action"]`: the bounded bicycle action
   that tracks the logged trajectory), optionally perturbed by Gaussian noise (DART: the expert then labels
   the states a slightly wrong policy visits, which is what closed-loop driving needs). Each step gives
   one (observation, expert action) pair from the env's own observation builder.
2. Training: maximum likelihood of the expert action under the tanh-normal actor, computed on the pre-tanh
   Gaussian (the tanh Jacobian does not depend on the parameters), or MSE on the pre-tanh mean.
3. Evaluation: closed loop on held-out scenarios (the last `holdout_fraction` of the store), against the
   constant-velocity controller; logged to TensorBoard with the config, checkpoints under `out`.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from train.common import SceneSettings, format_metrics


def _check_cache_meta(cache: Path) -> None:
    """Refuse a memmap folder holding anything but tensors and nested TensorDicts (no pickled leaves)."""
    metas = sorted(cache.rglob("meta.json"))
    if not (cache / "meta.json").is_file():
        raise ValueError(f"dataset cache {cache}: not a folder of expert pairs written by train.bc "
                         "(--dataset-cache DIR with --collect-only true)")
    for meta_path in metas:
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"dataset cache {meta_path}: unreadable ({e})") from e
        if meta.get("_class") != "tensordict:TensorDict":
            raise ValueError(f"dataset cache {meta_path}: field _class is {meta.get('_class')!r}, "
                             "expected a plain TensorDict")
        for key, entry in meta.items():
            if key.startswith("_") or key in ("shape", "device"):
                continue
            if not isinstance(entry, dict) or not ("dtype" in entry or entry.get("type") == "TensorDict"):
                raise ValueError(f"dataset cache {meta_path}: entry {key!r} is not a tensor "
                                 f"({entry!r}); only tensors are loaded, never pickled objects")
    pickled = sorted(str(p.relative_to(cache)) for p in cache.rglob("*.pickle"))
    if pickled:
        raise ValueError(f"dataset cache {cache}: holds pickled files {pickled[:3]}; refused")


def load_pair_cache(cache: Path) -> TensorDict:
    """Expert pairs from a memmap folder written by this trainer; nothing in it can run code."""
    if not cache.is_dir():  # only the memmap folder this trainer writes: a pickled file could run code
        raise ValueError(f"dataset cache {cache}: not a folder of expert pairs written by train.bc "
                         "(--dataset-cache DIR with --collect-only true)")
    _check_cache_meta(cache)
    return TensorDict.load_memmap(cache, allow_pickle=False)


@dataclass
class Config(SceneSettings):
    """Behaviour cloning of the MPPReplay expert (inverse-dynamics actions)."""

    data: str = "default"  # store path or dataset name
    out: str = "runs/bc"  # run folder: policy.pt, TensorBoard logs, config.json, scalars.jsonl
    seed: int = 0  # seeds Python, numpy and torch (the same seed gives the same run)
    device: str = "cpu"  # torch device: cpu | cuda | cuda:N
    threads: int = 1  # torch CPU threads (the CPUs are shared)
    minutes: float = 5.0  # training wall-clock budget (collection and evaluation not counted; unused with max_steps)
    kind: str = "set"  # policy encoder: set | mlp
    use_prediction: bool = True  # False: the prediction-blind twin (env built without `prediction`)
    num_envs: int = 16  # scenes replayed / evaluated together
    dart_passes: int = 1  # extra passes over the training scenes with noisy executed actions
    dart_noise: float = 0.15  # std of the executed-action noise in those passes
    loss: str = "nll"  # nll | mse
    batch_size: int = 256  # expert pairs per gradient step
    lr: float = 1e-3  # peak AdamW learning rate
    weight_decay: float = 1e-5  # AdamW weight decay
    width: int = 64  # policy encoder width
    num_blocks: int = 2  # policy encoder blocks
    read_embedding: bool = False  # the aware policy also reads the predictor's embedding (measured: it then reacts
    # to forecasts being present more than to what they say; see policies/checkpoints/README.md)
    eval_every_minutes: float = 2.5  # closed-loop evaluation on the held-out scenes every N training minutes
    max_steps: int = 0  # > 0: exactly this many gradient steps, the lr schedule over them (twins get equal steps)
    forecast_dropout: float = 0.1  # share of agents' forecasts masked in each training batch (aware policy only)
    dataset_cache: str = ""  # a file for the expert pairs: loaded if it exists, else written after collection
    collect_only: bool = False  # stop after writing dataset_cache


# ---- data -----------------------------------------------------------------------------------
def env_kwargs(cfg: Config) -> dict[str, Any]:
    """MPPReplay options of a run: predictor and the observation parts the policy reads."""
    predictor = None if cfg.predictor.lower() == "none" or not cfg.use_prediction else cfg.predictor
    observation = {"prediction": bool(cfg.use_prediction)}
    return {"predictor": predictor, "observation": observation, "forecast_every": cfg.forecast_every,
            "terminate_on": tuple(t for t in cfg.terminate_on.split(",") if t)}


def collect_expert_pairs(env: Any, scenario_ids: Sequence[str], noise: float = 0.0,
                         rng: np.random.Generator | None = None) -> TensorDict:
    """(observation, expert_action) pairs [S] along the expert's replay of each scenario (once each).

    `env`: a batched MPPReplay without autoreset (`train.policy_eval.evaluation_env`).
    With `noise` > 0 the executed action is the expert's plus N(0, noise) (clipped), the label stays the
    expert's action at the state reached.
    """
    from train.common import observation_to_td
    from train.policy_eval import reset_to

    rng = rng or np.random.default_rng(0)
    n = env.num_envs
    chunks: list[TensorDict] = []
    ids = list(scenario_ids)
    for start in range(0, len(ids), n):
        chunk = ids[start : start + n]
        obs, info = reset_to(env, chunk + [chunk[-1]] * (n - len(chunk)))
        alive = np.zeros(n, bool)
        alive[: len(chunk)] = True
        while alive.any():
            expert = np.asarray(info["expert_action"], np.float32)
            td = observation_to_td(obs, batch_size=[n])
            td["expert_action"] = torch.as_tensor(expert)
            chunks.append(td[torch.as_tensor(alive)])
            action = expert + (rng.normal(0.0, noise, expert.shape).astype(np.float32) if noise > 0 else 0.0)
            obs, _, terminated, truncated, info = env.step(np.clip(action, -1.0, 1.0))
            alive &= ~(terminated | truncated)
    return torch.cat(chunks, 0)


def drop_forecasts(batch: TensorDict, rate: float, generator: torch.Generator) -> TensorDict:
    """`batch` with each agent's forecast masked with probability `rate` (`prediction/mask` zeroed): the policy
    learns to drive when a forecast is missing instead of relying on every slot having one."""
    if rate <= 0 or ("prediction", "mask") not in batch.keys(include_nested=True):
        return batch
    mask = batch["prediction", "mask"]
    keep = torch.rand(mask.shape, generator=generator) >= rate
    batch["prediction", "mask"] = mask * keep.to(mask.dtype)
    return batch


def bc_loss(actor: Any, batch: TensorDict, kind: str = "nll") -> tuple[torch.Tensor, dict[str, float]]:
    """Loss of the actor on expert pairs: NLL of atanh(expert) under the pre-tanh Normal, or MSE of its mean."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = actor(batch.exclude("expert_action").clone(False))
    loc, scale = out["loc"], out["scale"]
    target = torch.atanh(batch["expert_action"].clamp(-0.995, 0.995))
    if kind == "nll":
        loss = (0.5 * ((target - loc) / scale) ** 2 + torch.log(scale)).sum(-1).mean() + 0.5 * math.log(2 * math.pi)
    elif kind == "mse":
        loss = ((target - loc) ** 2).sum(-1).mean()
    else:
        raise ValueError(f"unknown BC loss {kind!r}; use nll or mse")
    with torch.no_grad():
        action_mse = ((torch.tanh(loc) - batch["expert_action"]) ** 2).mean().item()
    return loss, {"loss": loss.item(), "action_mse": action_mse, "std": scale.mean().item()}


# ---- run ------------------------------------------------------------------------------------
def run(cfg: Config) -> dict[str, Any]:
    """Collect, train for `cfg.minutes`, evaluate; returns the final metrics (also in out/metrics.json)."""
    import json

    from policies import make_actor_critic, save_policy
    from train.common import open_run
    from train.policy_eval import (
        constant_velocity_controller,
        evaluate,
        evaluation_env,
        expert_controller,
        policy_controller,
    )

    out, logger, store, train_ids, eval_ids = open_run(cfg)
    kwargs = env_kwargs(cfg)
    rng = np.random.default_rng(cfg.seed)

    t0 = time.time()
    train_env = evaluation_env(min(cfg.num_envs, len(train_ids)), data=[store.get(i) for i in train_ids], **kwargs)
    cache = Path(cfg.dataset_cache) if cfg.dataset_cache else None
    loaded = cache is not None and cache.exists()
    if loaded:
        # Pairs collected with forecasts also serve the prediction-blind twin (its observation is a subset).
        data = load_pair_cache(cache)
        if not cfg.use_prediction:
            data = data.exclude("prediction")
        print(f"bc: loaded {len(data)} expert pairs from {cache}", flush=True)
    else:
        passes = [collect_expert_pairs(train_env, train_ids)]
        for _ in range(cfg.dart_passes):
            passes.append(collect_expert_pairs(train_env, train_ids, cfg.dart_noise, rng))
        data = torch.cat(passes, 0)
        if cache is not None:
            data.memmap(cache)
    if cfg.collect_only:
        print(f"bc: wrote {len(data)} expert pairs to {cache}", flush=True)
        logger.close()
        return {"pairs": len(data), "collect_seconds": time.time() - t0}
    data = data.to(cfg.device)
    collect_s = time.time() - t0
    if cache is None or not loaded:
        print(f"bc: {len(data)} expert pairs from {len(train_ids)} scenes x {1 + cfg.dart_passes} passes "
              f"in {collect_s:.0f}s", flush=True)

    eval_scenes = [store.get(i) for i in eval_ids]
    eval_env = evaluation_env(min(cfg.num_envs, len(eval_ids)), data=eval_scenes, **kwargs)
    # The reference controllers read no forecasts and the other agents replay the log: an env without the
    # predictor simulates exactly the same episodes, much faster.
    blind_env = evaluation_env(min(cfg.num_envs, len(eval_ids)), data=eval_scenes,
                               **{**kwargs, "predictor": None, "observation": {"prediction": False}})
    baseline = evaluate(blind_env, constant_velocity_controller(), eval_ids)
    logger.log(0, {f"baseline_constant_velocity/{k}": v for k, v in baseline.items()})
    print("bc: constant velocity on held-out:", format_metrics(baseline), flush=True)
    expert = evaluate(blind_env, expert_controller(), eval_ids)
    logger.log(0, {f"reference_expert/{k}": v for k, v in expert.items()})
    print("bc: inverse-dynamics expert on held-out:", format_metrics(expert), flush=True)

    actor, critic = make_actor_critic(train_env.single_observation_space, train_env.single_action_space,
                                      kind=cfg.kind, use_prediction=cfg.use_prediction,
                                      width=cfg.width, num_blocks=cfg.num_blocks,
                                      **({"read_embedding": cfg.read_embedding} if cfg.kind == "set" else {}))
    actor.to(cfg.device)
    critic.to(cfg.device)
    optim = torch.optim.AdamW(actor.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    budget = cfg.minutes * 60.0
    step, start, next_eval, eval_seconds = 0, time.time(), cfg.eval_every_minutes * 60.0, 0.0
    history: list[dict[str, float]] = []
    g = torch.Generator(device="cpu").manual_seed(cfg.seed)
    bs = min(cfg.batch_size, len(data))
    done = False
    while not done:
        perm = torch.randperm(len(data), generator=g)
        for i in range(0, len(perm) - bs + 1, bs):
            batch = data[perm[i : i + bs].to(cfg.device)]
            elapsed = time.time() - start - eval_seconds  # the budget counts training only
            # Cosine learning-rate decay over the step budget (or the time budget without one).
            progress = step / cfg.max_steps if cfg.max_steps else elapsed / budget
            for group in optim.param_groups:
                group["lr"] = cfg.lr * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
            if cfg.use_prediction:
                batch = drop_forecasts(batch, cfg.forecast_dropout, g)
            loss, stats = bc_loss(actor, batch, cfg.loss)
            optim.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(actor.parameters(), 1.0)
            optim.step()
            step += 1
            if step % 20 == 0:
                logger.log(step, {f"train/{k}": v for k, v in stats.items()})
            if elapsed >= next_eval:
                t_eval = time.time()
                metrics = evaluate(eval_env, policy_controller(actor, cfg.device), eval_ids)
                eval_seconds += time.time() - t_eval
                logger.log(step, {f"eval/{k}": v for k, v in metrics.items()})
                print(f"bc: step {step} ({elapsed / 60:.1f} min) loss {stats['loss']:.3f}  "
                      f"eval: {format_metrics(metrics)}", flush=True)
                history.append({"step": step, **metrics})
                save_policy(out / "policy.pt", actor, critic, extra={"step": step, "config": asdict(cfg)})
                next_eval += cfg.eval_every_minutes * 60.0
            if (step >= cfg.max_steps) if cfg.max_steps else (elapsed >= budget):
                done = True
                break
    final = evaluate(eval_env, policy_controller(actor, cfg.device), eval_ids)
    logger.log(step, {f"eval/{k}": v for k, v in final.items()})
    save_policy(out / "policy.pt", actor, critic, extra={"step": step, "config": asdict(cfg), "eval": final})
    result = {"steps": step, "pairs": len(data), "collect_seconds": collect_s,
              "train_seconds": time.time() - start - eval_seconds, "bc": final, "constant_velocity": baseline,
              "expert": expert,
              "history": history, "train_scenarios": len(train_ids), "eval_scenarios": len(eval_ids)}
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    print(f"bc: final after {step} steps: {format_metrics(final)}", flush=True)
    print(f"bc: constant velocity:        {format_metrics(baseline)}", flush=True)
    print(f"bc: expert (reference):       {format_metrics(expert)}", flush=True)
    logger.close()
    return result


def main(argv: Sequence[str] | None = None) -> int:
    from train.config import parse_config

    run(parse_config(Config, argv, prog="python -m train.bc"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
