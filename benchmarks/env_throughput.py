"""Environment throughput: simulated seconds per wall-clock second and steps per second of MPPReplay
(batched with make_vec: 1 and 16 scenes) without prediction, with forecasts refreshed every step and
every 5 steps, on the default data and on WOMD-sized random scenes, beside highway-env's
highway-fast-v0 (default config: 1 s simulated per step) measured in the same run; random actions.

    python benchmarks/env_throughput.py [--seconds 5] [--threads 1] [--predictor default|random]

Targets (16 scenes batched, against highway-fast-v0's simulated s/s): no prediction >= 50x,
prediction every step >= 2x, every 5 steps >= 6x. Peak memory is the process's max RSS so far.
"""

from __future__ import annotations

import argparse
import os
import resource
import time

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def highway_fast(seconds: float) -> tuple[float, float]:
    """(steps/s, simulated s/s) of highway-fast-v0 with its default config and random actions."""
    import gymnasium as gym
    import highway_env  # noqa: F401

    env = gym.make("highway-fast-v0")
    env.reset(seed=0)
    env.action_space.seed(0)
    sim_per_step = 1.0 / env.unwrapped.config["policy_frequency"]
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps += 1
        if terminated or truncated:
            env.reset()
    rate = steps / (time.perf_counter() - start)
    return rate, rate * sim_per_step


def default_scenes(count: int) -> tuple[list, str]:
    from mpp_env.data.store import DEFAULT_DATASET_DIR, ScenarioStore

    if (DEFAULT_DATASET_DIR / "store.json").exists() and len(ScenarioStore("default")):
        store = ScenarioStore("default")
        count = min(len(store), 64)
        return [store[i] for i in range(count)], f"default store, its first {count} of {len(store)} scenes"
    from mpp_env.data.synthetic import KINDS, simulate_scene

    return [simulate_scene(KINDS[i % len(KINDS)], i) for i in range(count)], f"synthetic ({count} recorded now)"


def womd_sized(count: int) -> list:
    from mpp_env.data.random_scenario import random_scenario

    return [random_scenario(i, num_tracks=100, num_map_points=30000) for i in range(count)]


def measure(num_envs: int, scenes: list, options: dict, seconds: float, warmup: float) -> tuple[float, float, int]:
    """(vector steps/s, scene steps/s, resets) of make_vec(num_envs) over `seconds` of random actions
    (autoreset included), after `warmup` seconds that fill the per-scenario caches."""
    import mpp_env

    env = mpp_env.make_vec(num_envs, data=scenes, **options)
    env.reset(seed=0)
    env.action_space.seed(0)
    start = time.perf_counter()
    for i in range(1_000_000):  # warm up caches (prepared scenes, maps, first-step forecasts, road encodings)
        env.step(env.action_space.sample())
        if i >= 3 and time.perf_counter() - start > warmup:
            break
    steps, resets, start = 0, 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        steps += 1
        resets += int((term | trunc).sum())
    wall = time.perf_counter() - start
    return steps / wall, steps * env.num_envs / wall, resets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="wall time per measurement")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1 is fastest here)")
    parser.add_argument("--predictor", default="default", help="'default' checkpoint, a path, or 'random' init")
    parser.add_argument("--batches", default="1,16")
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds of warm-up per row (caches fill)")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from mpp_env.predictor import CHECKPOINT_DIR, MultiPathPP, PredictorConfig

    if args.predictor == "random" or (args.predictor == "default" and not (CHECKPOINT_DIR / "default.pt").exists()):
        torch.manual_seed(0)
        predictor, pname = MultiPathPP(PredictorConfig.preset("small")).eval(), "small config, random weights"
    else:
        predictor, pname = MultiPathPP.from_pretrained(args.predictor), f"checkpoint {args.predictor}"

    hw_steps, hw_sim = highway_fast(args.seconds)
    print(f"highway-fast-v0 (default config, random actions): {hw_steps:.1f} steps/s, {hw_sim:.1f} simulated s/s")
    print(f"predictor: {pname}; torch threads {args.threads}; {args.seconds:.0f} s per row; random actions\n")
    datasets = {}
    datasets["default"], dname = default_scenes(16)
    datasets["womd-sized"] = womd_sized(16)
    print(f"data: default = {dname}; womd-sized = random_scenario(num_tracks=100, num_map_points=30000) x 16\n")
    header = (f"{'data':<11} {'scenes':>6} {'prediction':<12} {'vec steps/s':>11} {'scene steps/s':>13} "
              f"{'sim s/s':>9} {'x highway':>9} {'resets':>6} {'peak MB':>8}")
    print(header)
    print("-" * len(header))
    modes = {"off": dict(predictor=None), "every step": dict(predictor=predictor, forecast_every=1),
             "every 5": dict(predictor=predictor, forecast_every=5)}
    for dname_, scenes in datasets.items():
        dt = float(np.mean([s.dt for s in scenes]))
        for b in (int(x) for x in args.batches.split(",")):
            for mode, kwargs in modes.items():
                vec_rate, scene_rate, resets = measure(b, scenes, kwargs, args.seconds, args.warmup)
                sim = scene_rate * dt
                print(f"{dname_:<11} {b:>6} {mode:<12} {vec_rate:>11.1f} {scene_rate:>13.1f} {sim:>9.1f} "
                      f"{sim / hw_sim:>8.1f}x {resets:>6} {peak_rss_mb():>8.0f}", flush=True)
    # Steady state without terminations (episodes still truncate at the end of each log): the step
    # cost alone, without the resets that random actions cause about once per vector step.
    print("\nsteady state, no termination (terminate_on=(); random actions; NOT the target measurement):")
    dt = float(np.mean([s.dt for s in datasets["default"]]))
    for mode, kwargs in modes.items():
        vec_rate, scene_rate, resets = measure(16, datasets["default"], {**kwargs, "terminate_on": ()}, args.seconds,
                                               args.warmup)
        sim = scene_rate * dt
        print(f"{'default':<11} {16:>6} {mode:<12} {vec_rate:>11.1f} {scene_rate:>13.1f} {sim:>9.1f} "
              f"{sim / hw_sim:>8.1f}x {resets:>6} {peak_rss_mb():>8.0f}", flush=True)
    hw_steps_end, hw_sim_end = highway_fast(args.seconds)
    print(f"\nhighway-fast-v0 again at the end: {hw_sim_end:.1f} simulated s/s (the machine's load drifts; the "
          f"'x highway' column uses the first measurement, {hw_sim:.1f})")
    print("targets at 16 scenes: off >= 50x, every step >= 2x, every 5 >= 6x highway-fast-v0's simulated s/s")


if __name__ == "__main__":
    main()
