"""Soak test: the batched env with forecasts every step and autoreset, driven for a long time by random,
expert and hostile actions (NaN, inf, 1e30 every so often), watching for NaN, exceptions and memory growth.

    python benchmarks/soak.py                       # 10 minutes, 8 scenes, the default data and predictor
    python benchmarks/soak.py --minutes 30          # or --scene-steps 200000 (whichever comes first)
    python benchmarks/soak.py --json runs/soak.json --plot runs/soak.png

Prints one line per interval: elapsed, scene-steps, scene-steps/s, episodes ended, NaN/inf values seen in
observations and rewards, exceptions, RSS (MB). RSS growth is reported over the second half of the run: the
first half is warm-up (numba specialisations, the bounded road and first-step forecast caches filling),
which on a loaded machine takes minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


def rss_mb() -> float:
    """Resident set size now (not the peak), from /proc."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def non_finite(tree: Any) -> int:
    """Count of NaN/inf values in a nested dict of arrays."""
    if isinstance(tree, dict):
        return sum(non_finite(v) for v in tree.values())
    arr = np.asarray(tree)
    return int((~np.isfinite(arr)).sum()) if arr.dtype.kind == "f" else 0


def actions(rng: np.random.Generator, info: dict[str, Any], shape: tuple[int, ...], step: int) -> np.ndarray:
    """Mostly the expert and uniform noise; every 97th step a hostile batch (NaN, inf, huge values)."""
    if step % 97 == 96:
        return rng.choice(np.array([np.nan, np.inf, -np.inf, 1e30, -1e30]), shape)
    if step % 3 == 0:
        return np.asarray(info["expert_action"], np.float64)
    return rng.uniform(-1.0, 1.0, shape)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0, help="wall-clock budget (default 10)")
    p.add_argument("--scene-steps", type=int, default=0, help="stop after this many scene-steps (0: no limit)")
    p.add_argument("--num-envs", type=int, default=8, help="scenes stepped together (default 8)")
    p.add_argument("--data", default="default", help="store path or dataset name (default: the embedded set)")
    p.add_argument("--predictor", default="default", help="predictor checkpoint (default: the shipped one)")
    p.add_argument("--interval", type=float, default=30.0, help="seconds between report lines (default 30)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default="", help="write the time series and summary here")
    p.add_argument("--plot", default="", help="write RSS and scene-steps/s over time as a PNG here")
    args = p.parse_args()

    import mpp_env

    env = mpp_env.make_vec(args.num_envs, data=args.data, predictor=args.predictor)
    rng = np.random.default_rng(args.seed)
    obs, info = env.reset(seed=args.seed)
    shape = (args.num_envs, env.engine.action_dim)
    budget = args.minutes * 60.0
    start = last = time.perf_counter()
    steps = episodes = bad_values = 0
    errors: list[str] = []
    rows: list[dict[str, float]] = []
    print(f"soak: make_vec({args.num_envs}) on {args.data}, predictor {args.predictor}, forecasts every step, "
          f"autoreset; {args.minutes:g} min" + (f" or {args.scene_steps} scene-steps" if args.scene_steps else ""),
          flush=True)
    print(f"{'s':>7} {'scene-steps':>12} {'steps/s':>9} {'episodes':>9} {'nan/inf':>8} {'errors':>7} {'rss MB':>8}",
          flush=True)
    while True:
        now = time.perf_counter()
        if now - start >= budget or (args.scene_steps and steps >= args.scene_steps):
            break
        try:
            obs, reward, terminated, truncated, info = env.step(actions(rng, info, shape, steps // args.num_envs))
            bad_values += non_finite(obs) + non_finite({"r": reward})
            episodes += int(np.sum(np.asarray(terminated) | np.asarray(truncated)))
        except Exception:  # noqa: BLE001 - a soak counts failures and goes on from a fresh reset
            errors.append(traceback.format_exc(limit=3))
            obs, info = env.reset()
        steps += args.num_envs
        if now - last >= args.interval:
            elapsed = now - start
            row = {"s": elapsed, "scene_steps": steps, "steps_per_s": steps / elapsed, "episodes": episodes,
                   "non_finite": bad_values, "errors": len(errors), "rss_mb": rss_mb()}
            rows.append(row)
            print(f"{elapsed:7.0f} {steps:12d} {row['steps_per_s']:9.1f} {episodes:9d} {bad_values:8d} "
                  f"{len(errors):7d} {row['rss_mb']:8.1f}", flush=True)
            last = now
    elapsed = time.perf_counter() - start
    warm = [r for r in rows if r["s"] >= 0.5 * elapsed]
    growth = (warm[-1]["rss_mb"] - warm[0]["rss_mb"]) if len(warm) >= 2 else float("nan")
    summary = {"seconds": elapsed, "scene_steps": steps, "scene_steps_per_s": steps / elapsed, "episodes": episodes,
               "non_finite": bad_values, "errors": len(errors), "rss_mb_end": rss_mb(),
               "rss_growth_second_half_mb": growth, "num_envs": args.num_envs, "data": args.data,
               "predictor": args.predictor}
    print("soak summary: " + ", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}"
                                       for k, v in summary.items()), flush=True)
    for e in errors[:3]:
        print("soak error:\n" + e, flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"summary": summary, "rows": rows, "errors": errors[:20]}, indent=1))
    if args.plot and rows:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.5))
        t = [r["s"] / 60 for r in rows]
        a.plot(t, [r["rss_mb"] for r in rows])
        a.set(xlabel="minutes", ylabel="RSS (MB)", title="memory")
        b.plot(t, [r["steps_per_s"] for r in rows])
        b.set(xlabel="minutes", ylabel="scene-steps/s (cumulative)", title="throughput")
        fig.tight_layout()
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=100)
    raise SystemExit(1 if errors or bad_values else 0)


if __name__ == "__main__":
    main()
