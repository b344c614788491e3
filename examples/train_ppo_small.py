"""Small PPO run on a laptop CPU with train/ppo.py's `Config` and `run`: fine-tune the shipped BC policy (or
train from scratch) on the embedded default data for a few minutes, then compare held-out metrics before and
after, beside the constant-velocity controller. Curves go to TensorBoard (`tensorboard --logdir OUT/tb`) and
OUT/curves.png; the tuned policy to OUT/policy.pt (load it with `policies.load_policy`).

    python examples/train_ppo_small.py                    # 3 minutes from set_aware.pt
    python examples/train_ppo_small.py --init scratch     # a fresh `set` policy instead
    python examples/train_ppo_small.py --quick            # one tiny iteration (seconds; what the tests run)

Measured here with the observation-version-1 set_aware.pt (2 shared CPU cores, 3 minutes, 30 iterations, 15,360
frames, 200 s in all):
held-out return 5.82 -> 1.92, collision 0.000 -> 0.062, offroad 0.125 -> 0.188 (constant velocity: -6.82, 0.688):
a 3-minute fine-tune does not beat the BC initialisation; the example shows the workflow, not a better policy.

The same run from the console: `mpp train ppo --init policies/checkpoints/set_aware.pt --minutes 3 ...`.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from train.ppo import Config, run

CHECKPOINTS = Path(__file__).resolve().parents[1] / "policies" / "checkpoints"
INITS = {"aware": CHECKPOINTS / "set_aware.pt", "blind": CHECKPOINTS / "set_blind.pt", "scratch": None}
SHOWN = ("return", "progress_ratio", "collision", "offroad", "log_divergence")


def small_config(init: str, minutes: float, out: str, seed: int, quick: bool) -> Config:
    """A PPO config sized for a laptop CPU (or, `quick`, for a few seconds: 1 iteration, 2 scenes, 2 eval scenes)."""
    path = INITS[init]
    cfg = Config(out=out, seed=seed, minutes=minutes, init=str(path) if path else "", kind="set",
                 use_prediction=True, num_envs=8, rollout_steps=64, epochs=4, minibatch_size=256,
                 max_eval_scenarios=16, max_val_scenarios=16, eval_per_scene=2, eval_every=5,
                 holdout_seeds_from=192, val_seeds_from=168)
    if quick:
        cfg.minutes, cfg.max_iters = 0.5, 1
        cfg.num_envs, cfg.rollout_steps, cfg.epochs, cfg.minibatch_size = 2, 8, 1, 16
        cfg.max_train_scenarios, cfg.max_eval_scenarios, cfg.critic_warmup_iters = 4, 2, 0
        cfg.max_val_scenarios, cfg.eval_per_scene = 2, 1
        cfg.width, cfg.num_blocks = (cfg.width, cfg.num_blocks) if path else (16, 1)
    return cfg


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Train, print before/after held-out metrics; returns train.ppo.run's result."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--init", choices=sorted(INITS), default="aware",
                        help="start from a shipped BC policy (aware/blind) or from scratch")
    parser.add_argument("--minutes", type=float, default=3.0, help="training budget (wall clock)")
    parser.add_argument("--out", default="runs/ppo_small")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="one tiny iteration (for tests)")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    cfg = small_config(args.init, args.minutes, args.out, args.seed, args.quick)
    result = run(cfg)
    print(f"\n{result['iters']} iterations, {result['frames']} frames in {result['seconds']:.0f} s of training "
          f"({time.perf_counter() - t0:.0f} s in all, with evaluations)")
    print(f"held-out ({int(result['after'].get('episodes', 0))} scenes)  " + "  ".join(f"{k:>15}" for k in SHOWN))
    for name in ("constant_velocity", "before", "after"):
        row = result[name]
        print(f"{name:>28}  " + "  ".join(f"{row.get(k, float('nan')):15.3f}" for k in SHOWN))
    out = Path(cfg.out)
    print(f"policy: {out / 'policy.pt'}; curves: {out / 'curves.png'}; TensorBoard: tensorboard --logdir {out / 'tb'}")
    return result


if __name__ == "__main__":
    main()
