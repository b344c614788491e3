"""How noisy is the self-play trainer's training collision rate? Collects `mpp train mappo`'s batches (default data, 8
scenes x 32 slots, 32 steps per iteration) with a FROZEN policy and prints the windowed collision rate the trainer
logs (`train/collision_rate`: collided / finished vehicles over the last 5 iterations) at every iteration: any
drift in it is scene-draw noise, not learning.

    python benchmarks/selfplay_metric_noise.py --iters 30
"""

from __future__ import annotations

import argparse
import functools

import numpy as np
import torch


def main() -> None:
    """Print the frozen policy's windowed training collision rate per iteration, then its range."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--init", default="policies/checkpoints/set_blind.pt")
    parser.add_argument("--log-std", type=float, default=-1.5, help="the exploration noise the trainer samples with")
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from mpp_env.data.store import ScenarioStore
    from policies import load_policy
    from train.common import seed_everything, split_store
    from train.mappo import (
        CollisionRate,
        Config,
        SharedGroupActor,
        env_kwargs,
        episode_stats,
        make_group_collector,
        make_train_env,
    )

    torch.set_num_threads(1)
    seed_everything(args.seed)
    cfg = Config(predictor="none", num_scenes=8, max_controlled=32, rollout_steps=32, seed=args.seed)
    store = ScenarioStore(cfg.data)
    train_ids, _ = split_store(store, cfg.holdout_fraction)
    actor, _, _ = load_policy(args.init)
    with torch.no_grad():
        for name, param in actor.named_parameters():
            if name.endswith("log_std"):
                param.fill_(args.log_std)
    kwargs = env_kwargs(cfg, actor.policy_config.use_prediction)

    def env_fn(worker: int):
        return functools.partial(make_train_env, str(store.path), tuple(train_ids), cfg.num_scenes, cfg.seed, "cpu",
                                 kwargs)

    collector = make_group_collector(cfg, env_fn, SharedGroupActor(actor), cfg.num_scenes * cfg.rollout_steps)
    window = CollisionRate(-(-160 // cfg.rollout_steps))  # the trainer's window
    rates = []
    for it, data in enumerate(collector, 1):
        stats = episode_stats(data)
        rate = window.update(stats)
        rates.append(rate)
        print(f"iter {it}: finished {stats['train/vehicles_finished']:.0f} collided "
              f"{stats['train/vehicles_collided']:.0f} windowed collision rate {rate:.3f}", flush=True)
        if it >= args.iters:
            break
    collector.shutdown()
    valid = np.array([r for r in rates if np.isfinite(r)])
    print(f"frozen policy: windowed training collision rate {valid.min():.3f} .. {valid.max():.3f} "
          f"(mean {valid.mean():.3f}) over {len(valid)} iterations")


if __name__ == "__main__":
    main()
