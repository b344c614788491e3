"""Train the MultiPath++ predictor on scenario stores (`mpp predictor train` / `python -m train.predictor`).

Reads top to bottom: arguments, data (stores -> split -> windows -> cached features), model,
then the loop (Adam, warm-up then cosine decay over the budget by default, gradient clipping, TensorBoard, periodic
validation and resumable checkpoints). Under `torchrun --nproc_per_node N` it runs
DistributedDataParallel (gloo on CPU, nccl on GPU): each process caches its shard of the windows
and the global batch is split across the processes.

Samples are every tracks_to_predict agent valid at current_index, plus later steps every
`--window-stride` steps in logs long enough for a full horizon (sliding windows). The validation
split is by scenario: random, or by time (`--split time`: earlier scenes train, later validate,
with scenes overlapping the validation period dropped).
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from mpp_env.checkpoint_io import load_checkpoint
from mpp_env.predictor.config import DEFAULT_PRESET
from train.config import add_config_arguments, config_from_namespace, parse_config

if TYPE_CHECKING:  # torch and the model load lazily, so `mpp --help` stays fast
    import torch

    from mpp_env.data.scenario import Scenario
    from mpp_env.predictor import MultiPathPP, PredictorConfig
    from mpp_env.predictor.evaluate import Window


@dataclass
class Args:
    """Train the MultiPath++ predictor on scenario stores (`mpp predictor train` / `python -m train.predictor`).
    Adam, batch 64, lr 1e-3 with a 100-step warm-up then a cosine decay to 1% over the budget (printed at the
    start); TensorBoard logs in CKPT.tb, resumable state in CKPT.state.pt."""

    data: list[str] = field(default_factory=list, metadata={"required": True, "metavar": "STORE",
                                                            "help": "scenario store folders (or `default`)"})
    out: str = field(default="predictor.pt", metadata={"required": True, "metavar": "CKPT",
                                                       "help": "checkpoint to write (training state: CKPT.state.pt)"})
    config: str = DEFAULT_PRESET  # predictor preset (PredictorConfig.presets()); the default is what ships
    max_steps: int | None = None  # stop after this many optimizer steps
    max_minutes: float | None = None  # stop after this much wall-clock time
    epochs: float | None = None  # stop after this many epochs (no budget flag at all: 10 epochs, at least 2,000 steps)
    batch_size: int = 64  # global batch, split across processes (paper: 64)
    lr: float = 1e-3  # peak Adam learning rate of the schedule (paper: 2e-4)
    lr_halve_epochs: float | None = field(default=None, metadata={
        "help": "the paper's schedule, tied to WOMD's size: halve the lr every N epochs (default: cosine decay to 1% "
                "over the budget, whatever the store's size)"})
    warmup_steps: int = 100  # linear warm-up steps of the cosine schedule
    grad_clip: float = 5.0  # gradient norm clip (0: off)
    seed: int = 0  # torch and sampling seed (each process adds its rank)
    device: str = "cpu"  # cpu | cuda | cuda:N
    val_fraction: float = 0.1  # fraction of the scenes held out for validation
    split: Literal["random", "time"] = "random"  # validation split of the scenes (time: the latest scenes)
    window_stride: int = 10  # sliding-window stride in long logs
    max_cache_samples: int = 60_000  # samples whose features are cached per epoch (a random subset beyond that)
    eval_every: int = 1000  # validate every N steps
    checkpoint_every: int = 250  # save every N steps
    max_val_windows: int = 400  # validation windows evaluated
    log_dir: str | None = None  # TensorBoard folder (default: CKPT.tb)
    resume: bool = True  # continue from an existing CKPT.state.pt (`--no-resume`: start afresh)
    init: str | None = None  # start from this checkpoint's weights and normalisation
    threads: int | None = None  # torch threads per process (default: the CPUs divided among the processes)
    quiet: bool = False  # no progress bar


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The trainer's flags (shared by `mpp predictor train` and `python -m train.predictor`)."""
    add_config_arguments(p, Args)


def args_from_namespace(ns: argparse.Namespace) -> Args:
    return config_from_namespace(Args, ns)


# ---- distributed -------------------------------------------------------------------------


@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> Dist:
    """Join the torchrun process group when launched by torchrun with more than one process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    backend = "nccl" if device.startswith("cuda") else "gloo"
    dist.init_process_group(backend=backend)
    return Dist(dist.get_rank(), dist.get_world_size())


def any_rank(flag: bool, d: Dist) -> bool:
    """True on every rank when any rank says so (keeps the ranks stepping in lockstep)."""
    if d.world == 1:
        return flag
    import torch
    import torch.distributed as dist

    t = torch.tensor([1.0 if flag else 0.0])
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


# ---- data --------------------------------------------------------------------------------


def load_scenarios(paths: list[str]) -> list[Scenario]:
    from mpp_env.data.store import ScenarioStore

    scenes: list[Scenario] = []
    for p in paths:
        store = ScenarioStore(p)
        scenes.extend(store)
    if not scenes:
        raise ValueError(f"no scenarios in {paths}")
    return scenes


def split_scenes(scenes: list[Scenario], fraction: float, kind: str, seed: int) -> tuple[list[int], list[int]]:
    """Train and validation scene indices. `time`: ordered by (scene, first frame), the last
    `fraction` validates and training scenes whose frames reach into the validation period are dropped."""
    from mpp_env.data.splits import holdout_count

    n = len(scenes)
    n_val = holdout_count(n, fraction) if n > 1 else 0
    if kind == "random":
        order = np.random.default_rng(seed).permutation(n)
        return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())
    if kind != "time":
        raise ValueError(f"split must be random or time, got {kind!r}")

    def start(i: int) -> float:
        md = scenes[i].metadata
        return float(md.get("first_frame", md.get("start_time", i)))

    order = sorted(range(n), key=lambda i: (start(i), i))
    val = order[n - n_val:]
    if not val:
        return order, []
    val_start = min(start(i) for i in val)
    frames = "first_frame" in scenes[val[0]].metadata
    train = [i for i in order[: n - n_val] if not frames or start(i) + scenes[i].num_steps <= val_start]
    return train, val


def window_samples(windows: list[Window]) -> int:
    return int(sum(len(w.agents) for w in windows))


class FeatureCache:
    """Features and targets of a set of windows, built once and indexed by row, stored exactly as built
    (float32: training sees the features inference computes; float16 lost 0.06-0.125 m at 64-128 m)."""


    def __init__(self, scenes: list[Scenario], windows: list[Window], cfg: PredictorConfig, chunk: int = 64) -> None:
        import torch

        from mpp_env.predictor.features import RoadCache, build_features, future_targets
        from mpp_env.predictor.model import MODEL_INPUTS

        parts: dict[str, list[torch.Tensor]] = {}
        road_cache = RoadCache()
        for s in range(0, len(windows), chunk):
            ws = windows[s : s + chunk]
            sc, ag, st = [scenes[w.scene] for w in ws], [w.agents for w in ws], [w.step for w in ws]
            batch = build_features(sc, ag, st, cfg.features, cache=road_cache)
            targets, valid, headings = future_targets(sc, ag, st, cfg.horizon, return_headings=True)
            for key in MODEL_INPUTS:
                v = batch[key]
                parts.setdefault(key, []).append(v)
            parts.setdefault("targets", []).append(targets)
            parts.setdefault("target_valid", []).append(valid)
            parts.setdefault("target_headings", []).append(headings)
        self.data = {k: torch.cat(v) for k, v in parts.items()}
        self.input_keys = MODEL_INPUTS
        self.size = int(self.data["targets"].shape[0]) if parts else 0

    def batch(self, rows: torch.Tensor, device: torch.device) -> tuple[dict[str, torch.Tensor], ...]:
        feats = {k: self.data[k][rows].to(device) for k in self.input_keys}
        return feats, self.data["targets"][rows].to(device), self.data["target_valid"][rows].to(device), \
            self.data["target_headings"][rows].to(device)


def subsample_windows(windows: list[Window], max_samples: int, rng: np.random.Generator) -> list[Window]:
    """A random subset of windows with at most max_samples agents (all of them if they fit)."""
    if window_samples(windows) <= max_samples:
        return windows
    order = rng.permutation(len(windows))
    counts = np.array([len(windows[i].agents) for i in order])
    keep = order[: int(np.searchsorted(np.cumsum(counts), max_samples, side="right"))]
    return [windows[i] for i in sorted(keep)]


# ---- training ------------------------------------------------------------------------------


MIN_LR_FRACTION = 0.01  # the cosine schedule ends at this fraction of the peak learning rate


DEFAULT_EPOCHS = 10  # the budget when none is given ...
MIN_DEFAULT_STEPS = 2_000  # ... but at least this many steps: 10 epochs of a 600-sample store are ~90 steps


def step_budget(args: Args, steps_per_epoch: int) -> int | None:
    """The step budget: --max-steps and/or --epochs as given (the smaller); with no budget flag at all (nor
    --max-minutes), DEFAULT_EPOCHS epochs but at least MIN_DEFAULT_STEPS steps, so the plain command trains a small
    store (2 GPUDrive scenes, 42 samples: minFDE6 6.64 m after 10 steps, 1.98 m after 1,000) as well as a large one."""
    if args.max_steps is None and args.epochs is None and args.max_minutes is None:
        return max(int(math.ceil(DEFAULT_EPOCHS * steps_per_epoch)), MIN_DEFAULT_STEPS)
    if args.epochs is None:
        return args.max_steps
    return min(args.max_steps or 10**12, int(math.ceil(args.epochs * steps_per_epoch)))


def budget_fraction(step: int, seconds: float, max_steps: int | None, max_minutes: float | None) -> float:
    """How much of the training budget is spent, in [0, 1]: steps or time, whichever runs out first."""
    parts = [step / max_steps if max_steps else 0.0, seconds / (60.0 * max_minutes) if max_minutes else 0.0]
    return min(max(parts), 1.0)


def lr_at(args: Args, step: int, epoch: float, fraction: float) -> float:
    """The learning rate: the paper's halving every `lr_halve_epochs` epochs when asked for; otherwise a linear
    warm-up then cosine decay over the budget `fraction` (so a small store and a huge one get the same shape)."""
    if args.lr_halve_epochs:
        return args.lr * 0.5 ** math.floor(epoch / args.lr_halve_epochs)
    warm = min(1.0, (step + 1) / args.warmup_steps) if args.warmup_steps > 0 else 1.0
    low = args.lr * MIN_LR_FRACTION
    return warm * (low + (args.lr - low) * 0.5 * (1.0 + math.cos(math.pi * fraction)))


def describe_schedule(args: Args, max_steps: int | None, steps_per_epoch: int) -> str:
    """One line saying which schedule and budget the run uses."""
    budget = " or ".join(b for b in (f"{max_steps} steps ({max_steps / steps_per_epoch:.1f} epochs)" if max_steps
                                     else "", f"{args.max_minutes:g} minutes" if args.max_minutes else "") if b)
    if args.lr_halve_epochs:
        return (f"schedule: lr {args.lr:g} halved every {args.lr_halve_epochs:g} epochs ({steps_per_epoch} steps "
                f"per epoch); budget {budget}")
    return (f"schedule: lr {args.lr:g}, {args.warmup_steps} warm-up steps, cosine to {args.lr * MIN_LR_FRACTION:g} "
            f"over {budget}, whichever ends first")


def state_path(out: str | Path) -> Path:
    return Path(str(out) + ".state.pt")


def save_state(path: Path, model: MultiPathPP, opt: torch.optim.Optimizer, step: int, elapsed: float,
               extra: dict[str, Any]) -> None:
    import torch

    tmp = path.with_name(path.name + ".tmp")
    torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step, "elapsed": elapsed,
                "extra": extra}, tmp)
    tmp.replace(path)


def validate(model: MultiPathPP, scenes: list[Scenario], windows: list[Window], device: torch.device,
             val_cache: FeatureCache | None) -> dict[str, float]:
    """Forecasting metrics and the loss on the validation windows (model left in eval mode)."""
    import torch

    from mpp_env.predictor.evaluate import evaluate

    model.eval()
    metrics = evaluate(model, scenes, model.cfg.features, model.cfg.horizon, windows=windows, device=device)
    if val_cache is not None and val_cache.size:
        with torch.no_grad():
            losses = []
            for s in range(0, val_cache.size, 256):
                rows = torch.arange(s, min(s + 256, val_cache.size))
                feats, tg, tv, th = val_cache.batch(rows, device)
                out = model(feats, aggregate=False)
                losses.append(model.loss(out, tg, tv, target_headings=th)["loss"].item() * len(rows))
            metrics["loss"] = float(sum(losses) / val_cache.size)
    return metrics


def train(args: Args) -> dict[str, Any]:
    """Run the training; returns a summary (steps, minutes, final validation metrics, paths)."""
    import torch
    import torch.distributed as dist

    from mpp_env.predictor import MultiPathPP, PredictorConfig
    from mpp_env.predictor.baselines import kmeans_anchors
    from mpp_env.predictor.evaluate import prediction_windows

    d = init_distributed(args.device)
    device = torch.device(args.device if not args.device.startswith("cuda") or d.world == 1
                          else f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}")
    threads = args.threads or max(1, (os.cpu_count() or 1) // d.world)
    torch.set_num_threads(threads)
    torch.manual_seed(args.seed + d.rank)
    rng = np.random.default_rng(args.seed + 1000 * d.rank)
    cfg = PredictorConfig.preset(args.config)
    log = print if d.main and not args.quiet else (lambda *a, **k: None)

    # Data: scenes -> split -> windows; this rank caches its shard of the training windows.
    scenes = load_scenarios(args.data)
    train_idx, val_idx = split_scenes(scenes, args.val_fraction, args.split, args.seed)
    train_scenes = [scenes[i] for i in train_idx]
    val_scenes = [scenes[i] for i in val_idx]
    all_windows = prediction_windows(train_scenes, cfg.horizon, stride=args.window_stride)
    if not all_windows:
        raise ValueError("no training samples: no tracks_to_predict valid at a step with a future")
    shard = all_windows[d.rank :: d.world]
    val_windows = prediction_windows(val_scenes, cfg.horizon)
    val_windows = [val_windows[i] for i in np.random.default_rng(args.seed).permutation(len(val_windows))
                   [: args.max_val_windows]] if val_windows else []
    total_samples = window_samples(all_windows)
    log(f"{len(scenes)} scenes: {len(train_scenes)} train ({len(all_windows)} windows, {total_samples} samples), "
        f"{len(val_scenes)} validation ({len(val_windows)} windows); split {args.split}; {d.world} process(es)")
    per_rank_cap = max(args.max_cache_samples // d.world, 1)
    t0 = time.time()
    cache = FeatureCache(train_scenes, subsample_windows(shard, per_rank_cap, rng), cfg)
    log(f"features of {cache.size} samples cached in {time.time() - t0:.1f} s")
    val_cache = FeatureCache(val_scenes, val_windows, cfg) if d.main and val_windows else None

    # Model: fresh (normalisation fitted on the cache, k-means anchors if configured) or from --init.
    if args.init:
        model = MultiPathPP.from_pretrained(args.init)
        if model.cfg.to_dict() != cfg.replace(name=model.cfg.name).to_dict():
            log(f"--init {args.init}: using its config {model.cfg.name!r}")
        cfg = model.cfg
    else:
        model = MultiPathPP(cfg)
        sample = torch.randperm(cache.size)[: min(cache.size, 8192)]
        model.fit_normalization([cache.batch(sample[i : i + 1024], torch.device("cpu"))[0]
                                 for i in range(0, len(sample), 1024)])
        if cfg.anchor_kind == "kmeans":
            full = cache.data["target_valid"].all(1)
            fut = cache.data["targets"][full] if full.sum() >= cfg.num_anchors else cache.data["targets"]
            model.set_anchor_trajectories(torch.from_numpy(kmeans_anchors(fut[:20000].numpy(), cfg.num_anchors,
                                                                          seed=args.seed)))
    # Input ranges over every cached sample (the normalisation saw at most 8,192); with --init widened to the new
    # data's, so fine-tuning on another store learns the values the checkpoint never saw instead of clipping them.
    model.fit_input_ranges((cache.batch(torch.arange(i, min(i + 4096, cache.size)), torch.device("cpu"))[0]
                            for i in range(0, cache.size, 4096)), widen=bool(args.init))
    model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    step, elapsed_before = 0, 0.0
    spath = state_path(args.out)
    if args.resume and spath.exists():
        st = load_checkpoint(spath, "predictor training state", device)
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        step, elapsed_before = int(st["step"]), float(st["elapsed"])
        log(f"resumed from {spath} at step {step}")
    net: torch.nn.Module = model
    if d.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True)

    writer = None
    if d.main:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(args.log_dir or str(args.out) + ".tb")
        writer.add_text("config", "```\n" + json.dumps({"args": asdict(args), "model": cfg.to_dict()}, indent=1)
                        + "\n```", step)

    local_batch = max(1, args.batch_size // d.world)
    steps_per_epoch = max(1, total_samples // args.batch_size)
    max_steps = step_budget(args, steps_per_epoch)
    log(describe_schedule(args, max_steps, steps_per_epoch))
    progress = None
    if d.main and not args.quiet:
        from tqdm import tqdm

        progress = tqdm(total=max_steps, initial=step, desc="predictor", unit="step", dynamic_ncols=True,
                        file=sys.stderr)

    start = time.time()
    perm, pos = torch.randperm(cache.size), 0
    last_val: dict[str, float] = {}
    stats: dict[str, float] = {}

    def elapsed() -> float:
        return elapsed_before + time.time() - start

    def run_validation() -> None:
        """Validate on the main process and log the headline metrics (kept in `last_val` for the checkpoint)."""
        nonlocal last_val
        if not (d.main and val_windows):
            return
        last_val = validate(model, val_scenes, val_windows, device, val_cache)
        for k in ("loss", "minADE6", "minFDE6", "miss_rate6"):
            if k in last_val and writer is not None:
                writer.add_scalar(f"val/{k}", last_val[k], step)

    def checkpoint(final: bool = False) -> None:
        if not d.main:
            return
        meta = {"steps": step, "train_minutes": round(elapsed() / 60, 2), "data": [str(p) for p in args.data],
                "split": args.split, "seed": args.seed, "val": last_val}
        model.save(args.out, normalization=model.normalization, **meta)
        save_state(spath, model, opt, step, elapsed(), {"final": final})

    while True:
        out_of_budget = (max_steps is not None and step >= max_steps) or (
            args.max_minutes is not None and elapsed() >= args.max_minutes * 60)
        if any_rank(out_of_budget, d):
            break
        if pos + local_batch > cache.size:  # next epoch of this shard: reshuffle (resample if capped)
            if window_samples(shard) > per_rank_cap:
                cache = FeatureCache(train_scenes, subsample_windows(shard, per_rank_cap, rng), cfg)
            perm, pos = torch.randperm(cache.size), 0
        rows = perm[pos : pos + local_batch]
        pos += local_batch
        epoch = step * args.batch_size / max(total_samples, 1)
        lr = lr_at(args, step, epoch, budget_fraction(step, elapsed(), max_steps, args.max_minutes))
        for g in opt.param_groups:
            g["lr"] = lr
        model.train()
        feats, tg, tv, th = cache.batch(rows, device)
        out = net(feats)
        losses = model.loss(out, tg, tv, target_headings=th)
        loss = losses["loss"]
        opt.zero_grad(set_to_none=True)
        if not any_rank(not bool(torch.isfinite(loss)), d):  # every rank skips a non-finite step together
            loss.backward()
            if args.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
            opt.step()
        step += 1
        scalars = {k: float(v.detach()) for k, v in losses.items() if torch.is_tensor(v) and v.dim() == 0}
        for k, v in scalars.items():
            stats[k] = 0.98 * stats.get(k, v) + 0.02 * v
        if writer is not None and step % 10 == 0:
            for k, v in scalars.items():
                writer.add_scalar(f"train/{k}", v, step)
            writer.add_scalar("train/lr", lr, step)
            writer.add_scalar("train/epoch", epoch, step)
        if progress is not None:
            progress.update(1)
            if step % 10 == 0:
                progress.set_postfix(loss=f"{stats.get('loss', float('nan')):.3f}", lr=f"{lr:.1e}",
                                     epoch=f"{epoch:.2f}")
        if args.eval_every > 0 and step % args.eval_every == 0:
            run_validation()
        if args.checkpoint_every > 0 and step % args.checkpoint_every == 0:
            checkpoint()

    if progress is not None:
        progress.close()
    run_validation()
    checkpoint(final=True)
    summary = {"steps": step, "minutes": round(elapsed() / 60, 2), "samples": total_samples,
               "checkpoint": str(args.out), "val": last_val, "world_size": d.world}
    if writer is not None:
        writer.close()
    if d.world > 1:
        dist.barrier()
        # DDP's reducer holds the process group: free both (and gloo's worker threads) now, while the interpreter is
        # alive. Left to the interpreter's final garbage collection, a rank could abort at exit ("terminate called
        # without an active exception", SIGABRT: seen once in CI in test_two_process_ddp_on_cpu).
        del net
        gc.collect()
        dist.destroy_process_group()
    if d.main:
        print(json.dumps(summary), flush=True)
    return summary


def main(argv: list[str] | None = None) -> int:
    train(parse_config(Args, argv, prog="python -m train.predictor"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
