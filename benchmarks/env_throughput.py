"""Environment throughput: simulated seconds per wall-clock second and steps per second of MPPReplay
(batched with make_vec: 1 and 16 scenes) without prediction, with forecasts refreshed every step and
every 5 steps, on the default data and on WOMD-sized random scenes, beside highway-env's
highway-fast-v0 (default config: 1 s simulated per step) measured in the same run; random actions.

    python benchmarks/env_throughput.py [--seconds 5] [--threads 1] [--predictor default|random]
    python benchmarks/env_throughput.py --thread-rounds 6   # only: the predictor-thread comparison below

`--thread-rounds N` measures instead `mpp_env.make_vec(16)` exactly as the README shows (default data and
predictor, forecasts every step, torch left at its default) in N rounds that alternate highway-fast-v0 with the
env under each predictor thread setting (`mpp_env.envs.prediction.PREDICTOR_THREADS`: 1, 2, None = torch's
default), so that the machine's load drifts out of the ratios.

Targets (issue 16; 16 scenes batched, against highway-fast-v0's simulated s/s): no prediction >= 80x,
prediction every step >= 3x, every 5 steps >= 10x. Peak memory is the process's max RSS so far.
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


class HighwayFast:
    """One highway-fast-v0 env (default config, random actions) run for a few seconds at a time."""

    def __init__(self) -> None:
        import gymnasium as gym
        import highway_env  # noqa: F401

        self.env = gym.make("highway-fast-v0")
        self.env.reset(seed=0)
        self.env.action_space.seed(0)
        self.sim_per_step = 1.0 / self.env.unwrapped.config["policy_frequency"]

    def sim_rate(self, seconds: float) -> float:
        """Simulated seconds per wall-clock second over `seconds`."""
        steps, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            _, _, terminated, truncated, _ = self.env.step(self.env.action_space.sample())
            steps += 1
            if terminated or truncated:
                self.env.reset()
        return steps * self.sim_per_step / (time.perf_counter() - start)


def thread_rounds(rounds: int, seconds: float, warmup: float) -> None:
    """Alternating rounds: highway-fast-v0, then make_vec(16) (as the README calls it) under each predictor
    thread setting, the order reversed every other round; prints each setting's ratio to highway-fast-v0."""
    import torch

    import mpp_env
    from mpp_env.envs import prediction

    settings = {"1": 1, "2": 2, f"default ({torch.get_num_threads()})": None}
    hw = HighwayFast()
    vec = mpp_env.make_vec(16)
    dt = float(np.mean([sc.dt for sc in default_scenes(16)[0]]))  # the default data's step
    vec.reset(seed=0)
    vec.action_space.seed(0)
    start = time.perf_counter()
    while time.perf_counter() - start < warmup:
        vec.step(vec.action_space.sample())

    def vec_sim_rate() -> float:
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            vec.step(vec.action_space.sample())
            steps += 1
        return steps * vec.num_envs * dt / (time.perf_counter() - t0)

    ratios: dict[str, list[float]] = {k: [] for k in settings}
    print(f"make_vec(16), README defaults, forecasts every step; {rounds} rounds of {seconds:g} s per setting "
          f"alternating with highway-fast-v0; torch's own setting: {torch.get_num_threads()} threads")
    for r in range(rounds):
        hw_rate = hw.sim_rate(seconds)
        names = list(settings) if r % 2 == 0 else list(settings)[::-1]
        line = [f"round {r}: highway-fast-v0 {hw_rate:.1f} sim s/s"]
        for name in names:
            prediction.PREDICTOR_THREADS = settings[name]
            rate = vec_sim_rate()
            ratios[name].append(rate / hw_rate)
            line.append(f"threads {name} {rate:.1f} ({rate / hw_rate:.2f}x)")
        print("; ".join(line), flush=True)
    prediction.PREDICTOR_THREADS = 1
    base = ratios[list(settings)[-1]]
    print("\nmedian x highway-fast-v0 per setting (and per round relative to torch's default):")
    for name, values in ratios.items():
        rel = [v / b for v, b in zip(values, base)]
        print(f"  threads {name:<12} {np.median(values):5.2f}x   vs default {np.median(rel):5.2f}x "
              f"(rounds {min(rel):.2f}-{max(rel):.2f})")
    print(f"torch threads after the run: {torch.get_num_threads()} (unchanged by the env)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="wall time per measurement")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1 is fastest here)")
    parser.add_argument("--predictor", default="default", help="'default' checkpoint, a path, or 'random' init")
    parser.add_argument("--batches", default="1,16")
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds of warm-up per row (caches fill)")
    parser.add_argument("--thread-rounds", type=int, default=0,
                        help="only the alternating predictor-thread comparison, this many rounds")
    args = parser.parse_args()
    if args.thread_rounds:
        thread_rounds(args.thread_rounds, args.seconds, args.warmup)
        return

    import torch

    torch.set_num_threads(args.threads)
    from mpp_env.envs import prediction
    from mpp_env.predictor import CHECKPOINT_DIR, MultiPathPP, PredictorConfig

    prediction.PREDICTOR_THREADS = args.threads  # the env's predictor calls too (they default to 1)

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
    print("targets at 16 scenes (issue 16): off >= 80x, every step >= 3x, every 5 >= 10x highway-fast-v0's "
          "simulated s/s")


if __name__ == "__main__":
    main()
