"""What every trainer script shares: dataclass -> command line, seeding, the held-out split of a store,
TensorBoard logging with the run's config, and observation dicts -> TensorDicts."""

from __future__ import annotations

import dataclasses
import json
import random
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from tensordict import TensorDict

from mpp_env.data.splits import split_ids


@dataclasses.dataclass
class RunConfig:
    """The settings every RL trainer shares (each trainer's Config subclasses it, overriding defaults)."""

    data: str = "default"  # scenario store folder, or `default` (the embedded synthetic scenes) or `bench`
    out: str = "runs/run"  # run folder: checkpoints, TensorBoard logs, config.json, scalars.jsonl
    seed: int = 0  # seeds Python, numpy and torch (the same seed gives the same run)
    device: str = "cpu"  # torch device of the learner: cpu | cuda | cuda:N
    threads: int = 1  # torch CPU threads (the CPUs are shared)
    minutes: float = 10.0  # wall-clock budget of the training loop
    max_iters: int = 0  # stop after this many iterations (0 = time budget only)
    init: str = ""  # a policy checkpoint (e.g. from train.bc) to start from


@dataclasses.dataclass
class SceneSplitSettings:
    """The env and scene-split settings every trainer shares, train.mappo's too (mixed into their Config)."""

    predictor: str = "default"  # predictor checkpoint for the env's forecasts ("none": no predictor)
    forecast_every: int = 1  # the env forecasts every N steps
    terminate_on: str = "collision"  # comma-separated episode ends: collision, offroad, goal ("" = none)
    holdout_fraction: float = 0.2  # the last fraction of the store's scenarios is held out
    holdout_seeds_from: int = -1  # >= 0: hold out instead the scenes whose metadata seed is >= this
    max_train_scenarios: int = 0  # 0 = all training scenarios
    max_eval_scenarios: int = 48  # held-out scenarios per closed-loop evaluation (0 = all)


@dataclasses.dataclass
class SceneSettings(SceneSplitSettings):
    """SceneSplitSettings + the scene count of the single-agent trainers' collector (train.mappo has its own,
    `num_scenes`, per collector process)."""

    num_envs: int = 8  # scenes stepped together by the collector


@dataclasses.dataclass
class PPOSettings(RunConfig):
    """RunConfig + the clipped-PPO hyperparameters train.ppo, train.mappo and train.joint share."""

    epochs: int = 4  # PPO epochs over each collected batch
    minibatch_size: int = 256  # transitions per gradient step
    lr: float = 3e-5  # fine-tuning a BC policy: 1e-4 traded collisions for speed in train.ppo's measured runs
    critic_lr: float = 5e-4  # Adam learning rate of the critic
    gamma: float = 0.99  # discount per env step
    gae_lambda: float = 0.95  # GAE lambda of the advantages
    clip_epsilon: float = 0.2  # PPO ratio clip
    entropy_coeff: float = 0.0  # weight of the entropy bonus (0: off)
    critic_coeff: float = 0.5  # weight of the critic's l2 loss
    max_grad_norm: float = 0.5  # gradient norm clip


def ppo_loss(cfg: PPOSettings, actor: torch.nn.Module, critic: torch.nn.Module) -> torch.nn.Module:
    """TorchRL's ClipPPOLoss with the config's clip, entropy and critic weights (l2 critic, normalised advantages)."""
    from torchrl.objectives import ClipPPOLoss

    return ClipPPOLoss(actor, critic, clip_epsilon=cfg.clip_epsilon, entropy_bonus=cfg.entropy_coeff > 0,
                       entropy_coeff=cfg.entropy_coeff, critic_coeff=cfg.critic_coeff,
                       loss_critic_type="l2", normalize_advantage=True)


def actor_critic_groups(cfg: PPOSettings, actor: torch.nn.Module, critic: torch.nn.Module) -> list[dict]:
    """Adam parameter groups: the actor at `lr`, the critic at `critic_lr`."""
    return [{"params": list(actor.parameters()), "lr": cfg.lr},
            {"params": list(critic.parameters()), "lr": cfg.critic_lr}]


def clip_grad_norm_per_group(optim: torch.optim.Optimizer, max_norm: float) -> list[float]:
    """Clip each parameter group's gradient to `max_norm` on its own (MAPPO's separate actor and critic clips), so
    that the critic's gradient, large on batches with costly collisions, does not shrink the actor's step on exactly
    those batches, as one joint clip does; returns each group's norm before clipping."""
    return [float(torch.nn.utils.clip_grad_norm_(group["params"], max_norm)) for group in optim.param_groups]


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def split_store(store: Any, holdout_fraction: float, holdout_seeds_from: int = -1) -> tuple[list[str], list[str]]:
    """(train ids, held-out ids) of a ScenarioStore: by `split_ids`, or by generation seed when
    `holdout_seeds_from` >= 0 (held out: scenes whose `metadata["seed"]` is at least that)."""
    if holdout_seeds_from < 0:
        return split_ids(store.ids, holdout_fraction)
    seeds = [int(store[i].metadata.get("seed", -1)) for i in range(len(store))]
    train = [sid for sid, s in zip(store.ids, seeds) if s < holdout_seeds_from]
    held = [sid for sid, s in zip(store.ids, seeds) if s >= holdout_seeds_from]
    return train, held


class RunStart(NamedTuple):
    """What every trainer opens first: its output folder and logger, the store, and the train/held-out ids."""

    out: Path
    logger: RunLogger
    store: Any
    train_ids: list[str]
    eval_ids: list[str]


def open_run(cfg: Any) -> RunStart:
    """Seed, set torch's threads, open the logger and the store of `cfg`, and split it (cfg's fields `seed`,
    `threads`, `out`, `data`, `holdout_fraction`, `holdout_seeds_from`, `max_train_scenarios`,
    `max_eval_scenarios`)."""
    from mpp_env.data.store import ScenarioStore

    seed_everything(cfg.seed)
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    logger = RunLogger(out, cfg)
    store = ScenarioStore(cfg.data)
    train_ids, heldout_ids = split_store(store, cfg.holdout_fraction, cfg.holdout_seeds_from)
    if cfg.max_train_scenarios:
        train_ids = train_ids[: cfg.max_train_scenarios]
    eval_ids = heldout_ids[: cfg.max_eval_scenarios] if cfg.max_eval_scenarios else heldout_ids
    return RunStart(out, logger, store, train_ids, eval_ids)


class RunLogger:
    """TensorBoard scalars (and a JSON-lines copy) under `out`, with the config written once as text and JSON."""

    def __init__(self, out: str | Path, config: Any):
        from torch.utils.tensorboard import SummaryWriter

        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        cfg = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)
        (self.out / "config.json").write_text(json.dumps(cfg, indent=2, default=str))
        self.writer = SummaryWriter(str(self.out / "tb"))
        table = "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in cfg.items())
        self.writer.add_text("config", table)
        self._jsonl = open(self.out / "scalars.jsonl", "a")
        self.start = time.time()

    def log(self, step: int, scalars: Mapping[str, float]) -> None:
        for name, value in scalars.items():
            self.writer.add_scalar(name, float(value), step)
        row = {"step": int(step), "time": round(time.time() - self.start, 2)}
        row.update({k: float(v) for k, v in scalars.items()})
        self._jsonl.write(json.dumps(row) + "\n")
        self._jsonl.flush()

    def close(self) -> None:
        self.writer.close()
        self._jsonl.close()


def observation_to_td(obs: Mapping[str, Any], batch_size: Sequence[int] = ()) -> TensorDict:
    """A (nested) dict of numpy arrays -> TensorDict; float64 becomes float32."""

    def convert(value: Any) -> Any:
        if isinstance(value, Mapping):
            return {k: convert(v) for k, v in value.items()}
        t = torch.as_tensor(np.asarray(value))
        return t.to(torch.float32) if t.dtype == torch.float64 else t

    return TensorDict(convert(obs), batch_size=list(batch_size))


METRIC_KEYS = ("return", "progress_ratio", "collision", "offroad", "log_divergence")


def format_metrics(metrics: Mapping[str, float], keys: Sequence[str] = METRIC_KEYS) -> str:
    """One line of the closed-loop metrics the trainers print."""
    return "  ".join(f"{k} {metrics[k]:.3f}" for k in keys if k in metrics)
