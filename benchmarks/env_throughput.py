"""Environment throughput: simulated seconds per wall-clock second of MPPReplay batched with make_vec (1 and 16
scenes) without prediction, with forecasts refreshed every step and every 5 steps, on the default data (the default
store, as `mpp_env.make_vec(16)` reads it) and on WOMD-sized random scenes, as ratios to highway-env's
highway-fast-v0 (default config: 1 s simulated per step) measured in the same process in alternating rounds, so that
the machine's load drifts out of the ratios; random actions, autoreset included; torch at its default threads (what a
user has). With it, for 16 scenes forecasting every step, the env's agent-forecasts per second against the
predictor's alone (features + forward) on the same rows, and each env's memory.

    python benchmarks/env_throughput.py [--seconds 2] [--rounds 3] [--threads N] [--predictor default|random|PATH]
    python benchmarks/env_throughput.py --modes off --batches 16 --data default   # only: no prediction, 16 scenes
    python benchmarks/env_throughput.py --thread-rounds 6   # only: the predictor-thread comparison below
    python benchmarks/env_throughput.py --profile 8         # only: where a forecasting step's CPU goes
    python benchmarks/env_throughput.py --profile-off 8     # only: where a no-prediction step's CPU goes
    python benchmarks/env_throughput.py --aware-blind 3     # only: aware vs blind benchmark episode cost
    python benchmarks/env_throughput.py --aware-blind 3 --sim-agents idm   # the same under issue 12's idm agents
    python benchmarks/env_throughput.py --aware-blind 3 --agents policy a2=runs/a2/policy.pt policy_blind  # others
    python benchmarks/env_throughput.py --config-rounds 8   # only: cheaper predictor configs' cost per step

`--thread-rounds N` measures instead `mpp_env.make_vec(16)` exactly as the README shows (default data and
predictor, forecasts every step, torch left at its default) in N rounds that alternate highway-fast-v0 with the
env under each predictor thread setting (`mpp_env.envs.prediction.PREDICTOR_THREADS`: 1, 2, None = torch's
default).

Targets (issue 16; 16 scenes batched, against highway-fast-v0's simulated s/s): no prediction >= 80x,
prediction every step >= 3x, every 5 steps >= 10x; the env's agent-forecasts/s >= 75% of the predictor's alone.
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


class RandomActions:
    """Random actions drawn once from a seeded action space (256 of them) and served in turn: gymnasium's
    Box.sample costs ~40 us a call for a [16, 2] box, 4% of a no-prediction step, which is the benchmark's random
    policy's cost, not the env's (highway-fast-v0's Discrete sample, ~2 us, is drawn the same way)."""

    def __init__(self, space: object, seed: int = 0, count: int = 256) -> None:
        space.seed(seed)
        self.actions = [space.sample() for _ in range(count)]
        self.i = -1

    def __call__(self) -> object:
        self.i = (self.i + 1) % len(self.actions)
        return self.actions[self.i]


class HighwayFast:
    """One highway-fast-v0 env (default config, random actions) run for a few seconds at a time."""

    def __init__(self) -> None:
        import gymnasium as gym
        import highway_env  # noqa: F401

        self.env = gym.make("highway-fast-v0")
        self.env.reset(seed=0)
        self.action = RandomActions(self.env.action_space)
        self.sim_per_step = 1.0 / self.env.unwrapped.config["policy_frequency"]

    def sim_rate(self, seconds: float) -> float:
        """Simulated seconds per wall-clock second over `seconds` (per thread-CPU second in `cpu_rate`)."""
        steps, start, cpu = 0, time.perf_counter(), time.thread_time()
        while time.perf_counter() - start < seconds:
            _, _, terminated, truncated, _ = self.env.step(self.action())
            steps += 1
            if terminated or truncated:
                self.env.reset()
        self.cpu_rate = steps * self.sim_per_step / max(time.thread_time() - cpu, 1e-9)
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
    action = RandomActions(vec.action_space)
    start = time.perf_counter()
    while time.perf_counter() - start < warmup:
        vec.step(action())

    def vec_sim_rate() -> float:
        steps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            vec.step(action())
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


def rss_mb() -> float:
    """The process's resident memory now (MB)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def load_every_scenario(env: object) -> None:
    """Reset `env` to every scenario of its data once (num_envs at a time): the per-scenario caches (prepared scenes,
    first observations and forecasts, maps) then hold what a long run's would, as in a user's training."""
    ids, n = list(env.source.ids), env.num_envs
    for lo in range(0, len(ids), n):
        chunk = ids[lo: lo + n]
        env.reset(seed=0, options={"scenarios": chunk + [chunk[-1]] * (n - len(chunk))})


class VecRun:
    """One make_vec env with random actions, stepped for a few seconds at a time (autoreset included)."""

    def __init__(self, num_envs: int, data: object, dt: float, options: dict, warmup: float, prefill: bool = True):
        import mpp_env

        before = rss_mb()
        self.env = mpp_env.make_vec(num_envs, data=data, **options)
        if prefill:
            load_every_scenario(self.env)
        self.env.reset(seed=0)
        self.action = RandomActions(self.env.action_space)
        self.dt, self.steps, self.wall, self.resets = dt, 0, 0.0, 0
        f = self.env.forecaster
        self.rows0 = f.rows if f is not None else 0
        start = time.perf_counter()
        for i in range(1_000_000):  # warm up caches (prepared scenes, maps, first-step forecasts, road encodings)
            self.env.step(self.action())
            if i >= 3 and time.perf_counter() - start > warmup:
                break
        self.rows0 = f.rows if f is not None else 0
        self.memory = rss_mb() - before

    def sim_rate(self, seconds: float) -> float:
        """Simulated seconds per wall-clock second over `seconds` (every scene's steps; per thread-CPU second of
        this thread, where the env and its predictor calls run, in `cpu_rate`)."""
        steps, start, cpu = 0, time.perf_counter(), time.thread_time()
        while time.perf_counter() - start < seconds:
            _, _, term, trunc, _ = self.env.step(self.action())
            steps += 1
            self.resets += int((term | trunc).sum())
        wall = time.perf_counter() - start
        self.cpu_rate = steps * self.env.num_envs * self.dt / max(time.thread_time() - cpu, 1e-9)
        self.steps += steps
        self.wall += wall
        return steps * self.env.num_envs * self.dt / wall

    def rows_per_second(self) -> float:
        """Agent-forecasts (predictor rows) per wall second over the measured rounds."""
        f = self.env.forecaster
        return 0.0 if f is None or self.wall == 0 else (f.rows - self.rows0) / self.wall


def warm_up(env: object, seconds: float, prefill: bool) -> RandomActions:
    """Load every scenario once (when `prefill`), reset with seed 0 and step random actions for `seconds`; returns
    the random actions, to go on with."""
    if prefill:
        load_every_scenario(env)
    env.reset(seed=0)
    action = RandomActions(env.action_space)
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.step(action())
    return action


def step_rows(env: object) -> tuple[list, list[np.ndarray], list[int]]:
    """The rows a forecasting step of `env` sends to the predictor now, as the predictor's public inputs: per scene
    its simulated history window (`simulated_scenario`), the agents (the K nearest of the controlled agent and the
    controlled agent itself) and the step within the window."""
    from mpp_env.envs.observation import nearest_agents
    from mpp_env.envs.prediction import simulated_scenario

    engine = env.engine
    history = env.forecaster.model.cfg.features.history_steps
    idx, mask = nearest_agents(engine, engine.cfg.max_agents)
    views, agents, steps = [], [], []
    for b in range(engine.B):
        want = np.unique(np.concatenate([idx[b][mask[b]], engine.ctrl[b][engine.active[b]]]))
        want = want[want < engine.scenarios[b].num_tracks]
        if not want.size:
            continue
        step = int(engine.state.step[b])
        start = max(step - history, 0)
        views.append(simulated_scenario(engine, b, upto=step, start=start))
        agents.append(want)
        steps.append(step - start)
    return views, agents, steps


def predictor_rate(env: object, seconds: float) -> float:
    """Agent-forecasts per wall second of the predictor alone on `env`'s current rows (`step_rows`): features
    (road included) and the model's forward (every row decoded and aggregated), as benchmarks/predictor_throughput.py
    times them, one torch thread (the env's setting)."""
    import torch

    from mpp_env.envs.prediction import PREDICTOR_THREADS, torch_threads
    from mpp_env.predictor.features import RoadCache, build_features

    views, agents, steps = step_rows(env)
    model, fcfg, cache = env.forecaster.model, env.forecaster.model.cfg.features, RoadCache()
    rows = sum(a.size for a in agents)
    with torch.inference_mode(), torch_threads(torch, PREDICTOR_THREADS):
        model(build_features(views, agents, steps, fcfg, cache=cache))  # the maps' segments cached, as in the env
        calls, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            model(build_features(views, agents, steps, fcfg, cache=cache))
            calls += 1
    return calls * rows / (time.perf_counter() - start)


def alternating_table(groups: dict, batches: list[int], modes: dict, rounds: int, seconds: float, warmup: float,
                      hw: HighwayFast, share: bool, prefill: bool = True) -> None:
    """Per data set and scene count: the three modes' envs and highway-fast-v0 in alternating rounds (the modes'
    order reversed every other round); prints each mode's median ratio to highway-fast-v0 over the rounds."""
    import gc

    header = (f"{'data':<11} {'scenes':>6} {'prediction':<12} {'x highway':>9} {'(rounds)':>13} {'x hw CPU':>8} "
              f"{'sim s/s':>8} {'scene st/s':>10} {'resets':>6} {'env MB':>7} {'peak MB':>8} {'load':>5}")
    print(header)
    print("-" * len(header))
    for dname, (data, dt) in groups.items():
        for b in batches:
            runs = {mode: VecRun(b, data, dt, kwargs, warmup, prefill) for mode, kwargs in modes.items()}
            ratios: dict[str, list[float]] = {m: [] for m in modes}
            cpu_ratios: dict[str, list[float]] = {m: [] for m in modes}
            rates: dict[str, list[float]] = {m: [] for m in modes}
            share_rounds: list[tuple[float, float]] = []
            for r in range(rounds):
                hw_rate = hw.sim_rate(seconds)
                for mode in (list(modes) if r % 2 == 0 else list(modes)[::-1]):
                    rate = runs[mode].sim_rate(seconds)
                    rates[mode].append(rate)
                    ratios[mode].append(rate / hw_rate)
                    cpu_ratios[mode].append(runs[mode].cpu_rate / hw.cpu_rate)
                if share and b == max(batches) and dname == next(iter(groups)) and "every step" in runs:
                    env_run = runs["every step"]
                    rows0, wall0 = env_run.env.forecaster.rows, env_run.wall
                    env_run.sim_rate(seconds)
                    env_rows = (env_run.env.forecaster.rows - rows0) / (env_run.wall - wall0)
                    share_rounds.append((env_rows, predictor_rate(env_run.env, seconds)))
            load = os.getloadavg()[0]
            for mode, run in runs.items():
                v = ratios[mode]
                print(f"{dname:<11} {b:>6} {mode:<12} {np.median(v):>8.2f}x {min(v):>6.2f}-{max(v):<6.2f} "
                      f"{np.median(cpu_ratios[mode]):>7.2f}x {np.median(rates[mode]):>8.1f} "
                      f"{run.steps * b / run.wall:>10.1f} {run.resets:>6} "
                      f"{run.memory:>7.0f} {peak_rss_mb():>8.0f} {load:>5.2f}", flush=True)
            if share_rounds:
                env_rows = [e for e, _ in share_rounds]
                alone = [p for _, p in share_rounds]
                rel = [e / p for e, p in share_rounds]
                print(f"  agent-forecasts/s, {b} scenes every step: env {np.median(env_rows):.0f}, the predictor "
                      f"alone on the same rows {np.median(alone):.0f} (features with road + forward, every row "
                      f"decoded); env / predictor {np.median(rel):.0%} (rounds {min(rel):.0%}-{max(rel):.0%}; "
                      "target >= 75%)", flush=True)
            del runs
            gc.collect()


def profile(seconds: float, warmup: float, terminate: bool, prefill: bool = True) -> None:
    """CPU per vector step of each part of a forecasting step: make_vec(16) on the default data, forecasts every
    step, random actions (`terminate`: episodes end at collisions and offroad exits as by default, else only at
    the log's end, the steady state without reloads; `prefill`: every scenario loaded once first, see
    `load_every_scenario`). Thread CPU time (one torch thread in the predictor calls),
    timers around the Forecaster's, the fused predictor's and the engine's methods; nested parts are included in
    their callers' figures."""
    from collections import defaultdict

    import mpp_env
    from mpp_env.envs import prediction, vector

    spent: dict[str, float] = defaultdict(float)

    def timed(owner: object, name: str, label: str | None = None) -> None:
        inner = getattr(owner, name)

        def wrapper(*a: object, **k: object) -> object:
            start = time.thread_time()
            try:
                return inner(*a, **k)
            finally:
                spent[label or name] += time.thread_time() - start

        setattr(owner, name, wrapper)

    env = mpp_env.make_vec(16, **({} if terminate else {"terminate_on": ()}))
    f, model = env.forecaster, env.forecaster.model
    parts = {
        "Forecaster.observe (forecasts + serving)": (prediction.Forecaster, "observe"),
        "  Forecaster._predict (one predictor call)": (prediction.Forecaster, "_predict"),
        "    features: engine arrays -> windows": (f, "simulated_windows"),
        "    features: history, neighbours, AV": (f, "build_features"),
        "    road: stored / refreshed encodings": (prediction.Forecaster, "_road_encodings"),
        "      road features of stale rows": (f, "road_features_at"),
        "      road encoder on stale rows": (model, "road_encodings"),
        "    network: history encoder (state)": (model, "state_embedding"),
        "    network: interaction encoder + concat": (model, "encode"),
        "    network: decoder + trajectories + aggregation": (model, "decode"),
        "      aggregation (EM, numba)": (model.model, "_mix"),
        "    scene-frame tables (_store_forecasts)": (prediction.Forecaster, "_store_forecasts"),
        "observation (all parts, prediction included)": (vector, "build_observation"),
        "engine step": (env.engine, "step"),
        "engine load (autoresets)": (env.engine, "load"),
    }
    for label, (owner, name) in parts.items():
        timed(owner, name, label)
    action = warm_up(env, warmup, prefill)
    spent.clear()
    steps, rows, calls, cpu0, start = 0, f.rows, f.calls, time.thread_time(), time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.step(action())
        steps += 1
    cpu = time.thread_time() - cpu0
    rows, calls = f.rows - rows, f.calls - calls
    print(f"make_vec(16), forecasts every step, {'default terminations' if terminate else 'no terminations'}, "
          f"{'every scenario loaded first' if prefill else 'cold caches'}; "
          f"load {os.getloadavg()[0]:.2f}; {steps} steps: {1e3 * cpu / steps:.1f} ms CPU per vector step, "
          f"{rows / steps:.1f} forecast rows and {calls / steps:.2f} predictor calls per step, "
          f"{rows / cpu:,.0f} agent-forecasts per CPU second")
    for label in parts:
        print(f"  {label:<52} {1e3 * spent[label] / steps:6.2f} ms")
    network = sum(spent[k] for k in parts if k.strip().startswith(("network", "features", "road:")))
    print(f"  predictor (features + road + network, as timed above) {1e3 * network / steps:6.2f} ms = "
          f"{network / cpu:.0%} of the step")


def profile_off(seconds: float, warmup: float) -> None:
    """CPU per vector step of each part of a no-prediction step: make_vec(16, predictor=None) on the default data,
    every scenario loaded first, random actions, default terminations (autoresets included). Thread CPU time of
    the vector env's, the engine's and the kernels' calls; nested parts are included in their callers' figures."""
    from collections import defaultdict

    import mpp_env
    from mpp_env.envs import batch, kernels, vector

    spent: dict[str, float] = defaultdict(float)

    def timed(owner: object, name: str, label: str) -> None:
        inner = getattr(owner, name, None)
        if inner is None:  # not in this version of the engine (its figure stays 0)
            return

        def wrapper(*a: object, **k: object) -> object:
            start = time.thread_time()
            try:
                return inner(*a, **k)
            finally:
                spent[label] += time.thread_time() - start

        setattr(owner, name, wrapper)

    parts = {
        "engine step (dynamics, log replay, measures, reward)": (batch.SceneBatch, "step"),
        "  refresh_candidates (kernel)": (kernels, "refresh_candidates"),
        "  advance_log (kernel)": (kernels, "advance_log"),
        "  collisions + offroad + step_measures (kernels)": None,
        "autoreset: vector _load (draw, controlled agent, engine load)": (vector.MPPVectorEnv, "_load"),
        "  engine load from images": (batch.SceneBatch, "_load_images"),
        "    copy_rows (kernel: the image bytes)": (kernels, "copy_rows"),
        "  engine _after_load": (batch.SceneBatch, "_after_load"),
        "autoreset: cached first observation / info spliced in": (vector.MPPVectorEnv, "_after_autoreset"),
        "observation (all parts)": (vector.MPPVectorEnv, "_observation"),
        "  road_rows (kernel)": (kernels, "road_rows"),
        "  nearest_agents + agent/ego/route/traffic-light rows (kernels)": None,
        "info (expert action, metrics, terms)": (vector.MPPVectorEnv, "_info"),
    }
    small = {"  collisions + offroad + step_measures (kernels)": ("collisions", "offroad", "step_measures"),
             "  nearest_agents + agent/ego/route/traffic-light rows (kernels)": (
                 "nearest_agents", "agent_rows", "ego_rows", "route_rows", "traffic_light_rows")}
    for label, where in parts.items():
        if where is not None:
            timed(*where, label)
        else:
            for name in small[label]:
                timed(kernels, name, label)
    env = mpp_env.make_vec(16, predictor=None)
    action = warm_up(env, warmup, True)
    spent.clear()
    steps, resets, cpu0, start = 0, 0, time.thread_time(), time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, term, trunc, _ = env.step(action())
        steps += 1
        resets += int((term | trunc).sum())
    cpu = time.thread_time() - cpu0
    print(f"make_vec(16) without prediction, default terminations, every scenario loaded first; load "
          f"{os.getloadavg()[0]:.2f}; {steps} steps: {1e3 * cpu / steps:.3f} ms CPU per vector step (timers "
          f"included), {resets / steps:.2f} scene resets per step")
    for label in parts:
        print(f"  {label:<66} {1e3 * spent[label] / steps:6.3f} ms")
    top = sum(spent[k] for k in parts if not k.startswith(" "))
    print(f"  {'the rest of MPPVectorEnv.step (its own numpy, final_obs, dicts)':<66} "
          f"{1e3 * (cpu - top) / steps:6.3f} ms")


def aware_blind(rounds: int, scenarios: int, sim_agents: str = "log",
                specs: tuple[str, ...] = ("policy", "policy_blind")) -> None:
    """The closed-loop benchmark's episodes of the agents `specs` (`mpp bench agents --agents` specs; by default the
    shipped aware policy and its blind twin; the last is the baseline the others are divided by): default data,
    `scenarios` held-out scenarios, seed 0, `sim_agents` the other agents (`log` is the bench's default, `idm` issue
    12's protocol), each `evaluate_agent` timed in alternating rounds in one process after one warm-up run of each;
    wall and process CPU. Each policy is evaluated as the bench evaluates it: with the forecast refresh its
    checkpoint says it is served with (`policies.serving_env_options`)."""
    from mpp_env.bench.agents import build_agent, parse_agent
    from mpp_env.bench.runner import BenchConfig, benchmark_scenarios, evaluate_agent

    cfg = BenchConfig(data="default", scenarios=scenarios, seeds=1, sim_agents=sim_agents)
    scenes = benchmark_scenarios(cfg, lambda text: None)
    agents = {}
    for text in specs:
        spec = parse_agent(text)
        agents[spec.name] = build_agent(spec)
    for agent in agents.values():  # imports, the predictor's load, first compiles
        evaluate_agent(cfg, agent, scenes)
    wall: dict[str, list[float]] = {n: [] for n in agents}
    cpu: dict[str, list[float]] = {n: [] for n in agents}
    for r in range(rounds):
        for name in (list(agents) if r % 2 == 0 else list(agents)[::-1]):
            t0, c0 = time.perf_counter(), time.process_time()
            evaluate_agent(cfg, agents[name], scenes)
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
        print(f"round {r}: " + "; ".join(f"{n} {wall[n][-1]:.2f} s wall, {cpu[n][-1]:.2f} s CPU" for n in agents)
              + f"; load {os.getloadavg()[0]:.2f}", flush=True)
    base = list(agents)[-1]
    for name in list(agents)[:-1]:
        every = (agents[name].env_options or {}).get("forecast_every", 1)
        rel_wall = [a / b for a, b in zip(wall[name], wall[base])]
        rel_cpu = [a / b for a, b in zip(cpu[name], cpu[base])]
        wall_text = f"{np.median(rel_wall):.2f}x ({min(rel_wall):.2f}-{max(rel_wall):.2f})"
        cpu_text = f"{np.median(rel_cpu):.2f}x ({min(rel_cpu):.2f}-{max(rel_cpu):.2f})"
        print(f"{name} (forecast_every {every}) / {base} episode cost ({scenarios} scenarios, {sim_agents} sim agents, "
              f"median of {rounds} rounds): wall {wall_text}, CPU {cpu_text}; target (issue 16) <= 1.5x")


# Cheaper variants of the shipped predictor's config (changes to it; "features": changes to its FeatureConfig),
# timed with random weights (cost does not depend on the weights): what a retrained, cheaper default would cost per
# step. Since session 11 the shipped config is small-e1-l6 (session 10 timed that one here as a variant: 0.78-0.80x).
CONFIG_VARIANTS = {
    "1-block neighbour and road MCGs": dict(neighbor_blocks=1, road_blocks=1),
    "8 neighbours, 32 road segments": dict(features=dict(num_neighbors=8, num_road_segments=32)),
    "history LSTM width 16": dict(lstm_width=16),
}


def config_rounds(rounds: int, steps: int, every: int) -> None:
    """make_vec(16) on the default data, forecasts every `every` steps, with the shipped predictor and with
    random-weight variants of its config (CONFIG_VARIANTS), in alternating rounds of `steps` steps in one process:
    thread CPU per vector step and its ratio to the shipped predictor's in the same round."""
    import dataclasses

    import mpp_env
    from mpp_env.predictor import MultiPathPP

    shipped = MultiPathPP.from_pretrained("default")
    models = {"shipped checkpoint": shipped}
    for label, change in CONFIG_VARIANTS.items():
        change = dict(change)
        if "features" in change:
            change["features"] = dataclasses.replace(shipped.cfg.features, **change["features"])
        models[label] = MultiPathPP(dataclasses.replace(shipped.cfg, **change)).eval()
    envs = {label: mpp_env.make_vec(16, predictor=m, forecast_every=every) for label, m in models.items()}
    actions = {}
    for label, env in envs.items():
        env.reset(seed=0)
        actions[label] = RandomActions(env.action_space)
        for _ in range(max(steps, 30)):
            env.step(actions[label]())
    cpu: dict[str, list[float]] = {label: [] for label in envs}
    order = list(envs)
    for r in range(rounds):
        for label in order if r % 2 == 0 else order[::-1]:
            env, act, start = envs[label], actions[label], time.thread_time()
            for _ in range(steps):
                env.step(act())
            cpu[label].append((time.thread_time() - start) / steps * 1e3)
    print(f"make_vec(16), default data, forecasts every {every} step(s); {rounds} alternating rounds of {steps} steps; "
          f"load {os.getloadavg()[0]:.2f}")
    base = cpu["shipped checkpoint"]
    for label, values in cpu.items():
        rel = [v / b for v, b in zip(values, base)]
        params = sum(p.numel() for p in models[label].parameters())
        print(f"  {label:<52} {np.median(values):6.2f} ms CPU per step, x shipped {np.median(rel):.3f} "
              f"({min(rel):.3f}-{max(rel):.3f}), {params:,} parameters")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="wall time per round and setting")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds per data set and scene count")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch intra-op threads for the whole process (default: torch's own, as a user has)")
    parser.add_argument("--predictor", default="default", help="'default' checkpoint, a path, or 'random' init")
    parser.add_argument("--batches", default="1,16")
    parser.add_argument("--data", default="default,womd-sized")
    parser.add_argument("--warmup", type=float, default=2.0, help="seconds of warm-up per env (caches fill)")
    parser.add_argument("--cold", action="store_true",
                        help="do not load every scenario once before measuring (per-scenario caches start empty)")
    parser.add_argument("--no-share", action="store_true", help="skip the env-vs-predictor forecasts/s comparison")
    parser.add_argument("--modes", default="off,every step,every 5",
                        help="which prediction modes to measure (comma-separated: off, every step, every 5)")
    parser.add_argument("--profile", type=float, default=0.0, metavar="SECONDS",
                        help="only: where a forecasting step's CPU goes (16 scenes, every step), this many seconds "
                             "with and without terminations")
    parser.add_argument("--profile-off", type=float, default=0.0, metavar="SECONDS",
                        help="only: where a no-prediction step's CPU goes (16 scenes, default data), this many seconds")
    parser.add_argument("--aware-blind", type=int, default=0, metavar="ROUNDS",
                        help="only: the aware and blind policies' benchmark episode cost, this many rounds")
    parser.add_argument("--agents", nargs="+", default=["policy", "policy_blind"], metavar="SPEC",
                        help="--aware-blind's agents (mpp bench agents specs, NAME=PATH for a checkpoint); the last is "
                             "the baseline")
    parser.add_argument("--sim-agents", default="log", choices=("log", "idm"),
                        help="the other agents for --aware-blind (log: the bench default; idm: issue 12's protocol)")
    parser.add_argument("--thread-rounds", type=int, default=0,
                        help="only the alternating predictor-thread comparison, this many rounds")
    parser.add_argument("--config-rounds", type=int, default=0, metavar="ROUNDS",
                        help="only: CPU per forecasting step of cheaper predictor configs against the shipped one, "
                             "this many alternating rounds of 25 steps (with --every)")
    parser.add_argument("--every", type=int, default=1, help="forecast_every for --config-rounds")
    args = parser.parse_args()
    if args.thread_rounds:
        thread_rounds(args.thread_rounds, args.seconds, args.warmup)
        return
    if args.config_rounds:
        config_rounds(args.config_rounds, 25, args.every)
        return
    if args.profile_off:
        profile_off(args.profile_off, max(args.warmup, 4.0))
        return
    if args.aware_blind:
        aware_blind(args.aware_blind, 20, args.sim_agents, tuple(args.agents))
        return
    if args.profile:
        for terminate in (False, True):
            profile(args.profile, max(args.warmup, 4.0), terminate, not args.cold)
        return

    import torch

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    from mpp_env.predictor import CHECKPOINT_DIR, MultiPathPP, PredictorConfig

    predictor: object = "default"
    pname = "the shipped checkpoint ('default', loaded by each env as make_vec does)"
    if args.predictor == "random" or (args.predictor == "default" and not (CHECKPOINT_DIR / "default.pt").exists()):
        torch.manual_seed(0)
        predictor, pname = MultiPathPP(PredictorConfig.preset("small")).eval(), "small config, random weights"
    elif args.predictor != "default":
        predictor, pname = MultiPathPP.from_pretrained(args.predictor), f"checkpoint {args.predictor}"

    hw = HighwayFast()
    groups: dict[str, tuple[object, float]] = {}
    names = args.data.split(",")
    scenes, dname = default_scenes(16)
    dt = float(np.mean([s.dt for s in scenes]))
    if "default" in names:
        # The default store as a user's make_vec(N) reads it (all of it); the synthetic scenes where it is missing.
        groups["default"] = ("default" if dname.startswith("default store") else scenes, dt)
    if "womd-sized" in names:
        womd = womd_sized(16)
        groups["womd-sized"] = (womd, float(np.mean([s.dt for s in womd])))
    print(f"make_vec(N, data=...) with predictor: {pname}; torch threads {torch.get_num_threads()} (the env's "
          f"predictor calls: prediction.PREDICTOR_THREADS); random actions, autoreset included")
    store = "default" in groups and groups["default"][0] == "default"
    print(f"data: default = {'the default store (all its scenes)' if store else dname}; "
          "womd-sized = random_scenario(num_tracks=100, num_map_points=30000) x 16")
    print(f"{args.rounds} rounds per row group, each highway-fast-v0 for {args.seconds:g} s then every mode for "
          f"{args.seconds:g} s (order reversed every other round); ratios are to that round's highway-fast-v0. "
          "x hw CPU: the same ratio in simulated seconds per thread-CPU second of each side (median of the rounds; "
          "time-slicing by other processes does not enter it, cache and memory contention do). "
          "env MB: resident memory the env added (built and warmed); peak MB: the process's max RSS so far")
    print("caches: " + ("cold (--cold): each env starts with empty per-scenario caches\n" if args.cold else
                        "each env first loads every scenario once (the per-scenario caches of a long run; --cold: "
                        "not)\n"))
    modes = {"off": dict(predictor=None), "every step": dict(predictor=predictor, forecast_every=1),
             "every 5": dict(predictor=predictor, forecast_every=5)}
    wanted = [m.strip() for m in args.modes.split(",")]
    if unknown := set(wanted) - set(modes):
        parser.error(f"unknown --modes {sorted(unknown)}; known: {', '.join(modes)}")
    modes = {m: modes[m] for m in wanted}
    alternating_table(groups, [int(x) for x in args.batches.split(",")], modes, args.rounds, args.seconds,
                      args.warmup, hw, not args.no_share, not args.cold)
    print("\ntargets (issue 16; make_vec(16) on the default data, x highway-fast-v0's simulated s/s): off >= 80x, "
          "every step >= 3x, every 5 >= 10x; env agent-forecasts/s >= 75% of the predictor's alone")


if __name__ == "__main__":
    main()
