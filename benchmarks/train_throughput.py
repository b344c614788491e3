"""PPO training throughput: environment frames per second with prediction observations (the shipped
predictor in every env), for 1 collector process (torchrl Collector) and 2 (MultiSyncCollector, one env of
`--num-envs` scenes per worker), collection alone and collection + PPO update (GAE, ClipPPOLoss epochs).

The policy is the shipped prediction-aware `set` checkpoint; each process uses one torch thread. The machine's
load average is printed beside each figure: on a shared CPU the numbers move with it. Run:
    python benchmarks/train_throughput.py [--seconds 60] [--num-envs 8] [--workers 1,2]
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

from mpp_env.data.store import ScenarioStore  # noqa: E402
from policies import load_policy  # noqa: E402
from train.common import split_store  # noqa: E402
from train.ppo import Config, env_kwargs, make_collector, make_train_env, ppo_update  # noqa: E402

POLICY = REPO / "policies" / "checkpoints" / "set_aware.pt"


def measure(cfg: Config, store: ScenarioStore, train_ids: list[str], seconds: float, update: bool) -> dict:
    """Run one collector for `seconds` (after one warm-up batch); frames per second and the load average."""
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    actor, critic, _ = load_policy(POLICY)
    kwargs = env_kwargs(cfg, actor.policy_config.use_prediction)
    workers = cfg.collector_workers

    def env_fn(worker: int):
        return functools.partial(make_train_env, str(store.path), tuple(train_ids), cfg.num_envs,
                                 cfg.seed + 1000 * worker, "cpu", kwargs)

    frames_per_batch = workers * cfg.num_envs * cfg.rollout_steps
    collector = make_collector(cfg, env_fn, actor, frames_per_batch)
    advantage = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=critic, average_gae=False,
                    deactivate_vmap=True)
    loss = ClipPPOLoss(actor, critic, clip_epsilon=cfg.clip_epsilon, entropy_bonus=False, loss_critic_type="l2",
                       normalize_advantage=True)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-5)
    frames, start, batches = 0, None, 0
    for data in collector:
        if start is None:  # the first batch includes process start-up and predictor loading
            start = time.time()
            continue
        frames += data.numel()
        batches += 1
        if update:
            with torch.no_grad():
                advantage(data)
            ppo_update(data.reshape(-1), loss, optim, cfg, actor_too=True)
            collector.update_policy_weights_()
        if time.time() - start >= seconds:
            break
    elapsed = time.time() - start
    collector.shutdown()
    return {"fps": frames / elapsed, "frames": frames, "batches": batches, "seconds": elapsed,
            "load": os.getloadavg()[0]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="measured time per configuration")
    parser.add_argument("--num-envs", type=int, default=8, help="scenes per collector process")
    parser.add_argument("--rollout-steps", type=int, default=32, help="steps per scene per batch")
    parser.add_argument("--workers", default="1,2", help="comma-separated collector process counts")
    parser.add_argument("--data", default="default")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    store = ScenarioStore(args.data)
    train_ids, _ = split_store(store, 0.2)
    print(f"PPO throughput, prediction observations (shipped predictor), policy {POLICY.name}; "
          f"{args.num_envs} scenes x {args.rollout_steps} steps per process per batch; {os.cpu_count()} CPUs; "
          f"load average at start {' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    print(f"{'processes':>9} | {'mode':<19} | {'frames/s':>8} | {'frames':>6} | {'seconds':>7} | {'load 1m':>7}")
    print(f"{'-' * 9}-|-{'-' * 19}-|-{'-' * 8}-|-{'-' * 6}-|-{'-' * 7}-|-{'-' * 7}")
    for workers in (int(w) for w in args.workers.split(",")):
        cfg = Config(data=args.data, num_envs=args.num_envs, rollout_steps=args.rollout_steps,
                     collector_workers=workers, epochs=4, minibatch_size=256, target_kl=0.0)
        for update, mode in ((False, "collection"), (True, "collection + update")):
            r = measure(cfg, store, train_ids, args.seconds, update)
            print(f"{workers:>9} | {mode:<19} | {r['fps']:>8.1f} | {r['frames']:>6} | {r['seconds']:>7.1f} |"
                  f" {r['load']:>7.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
