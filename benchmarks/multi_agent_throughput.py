"""Self-play throughput: agent-steps/s (controlled vehicles stepped per second) of the batched multi-agent env
(`mpp_env.make_multi_agent_vec`, B scenes x every vehicle up to A, one engine step) against today's PettingZoo
face (`mpp_env.parallel_env(max_controlled=32)`, one scene per step through per-agent dicts), random actions,
autoreset included.

    python benchmarks/multi_agent_throughput.py [--seconds 5] [--rounds 3] [--scenes 16] [--slots 32]
        [--predictor default] [--prediction-seconds 8]

Part 1, no prediction: on the GPUDrive sample scenes ($MPP_REAL_DATA/gpudrive, read with mpp_env.data.read) and on
the default data, the two envs measured in alternating rounds in this one process so that a shared machine's load
falls on both alike; the median of the rounds and the ratio. Target: >= 25,000 agent-steps/s, or >= 5x the
parallel env. Part 2, forecasts every step and every 5 steps (default data): agent-steps/s and the predictor's
share of the time (wall time inside Forecaster._predict: features, encoders and decoder).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


def gpudrive_scenes() -> list:
    from mpp_env.data.formats import read

    root = Path(os.environ.get("MPP_REAL_DATA", Path(__file__).resolve().parents[2] / "shared" / "data" / "real"))
    return list(read(root / "gpudrive", format="gpudrive"))


def default_scenes() -> list:
    from mpp_env.data.store import ScenarioStore

    store = ScenarioStore("default")
    return [store[i] for i in range(len(store))]


class Batched:
    """The batched multi-agent env under random actions; `run(seconds)` -> (agent-steps, seconds)."""

    def __init__(self, scenes: list, num_scenes: int, slots: int, seed: int = 0, **options: Any):
        import mpp_env

        self.env = mpp_env.make_multi_agent_vec(num_scenes, slots, data=scenes, **options)
        self.env.reset(seed=seed)
        self.rng = np.random.default_rng(seed)

    def run(self, seconds: float) -> tuple[int, float]:
        env, steps, start = self.env, 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            steps += int(env.mask.sum())
            env.step(self.rng.uniform(-1, 1, env.action_space.shape))
        return steps, time.perf_counter() - start


class Parallel:
    """`mpp_env.parallel_env` under random actions, reset when its scene's last vehicle is done."""

    def __init__(self, scenes: list, slots: int, seed: int = 0, **options: Any):
        import mpp_env

        self.env = mpp_env.parallel_env(data=scenes, max_controlled=slots, **options)
        self.env.reset(seed=seed)
        self.rng = np.random.default_rng(seed)

    def run(self, seconds: float) -> tuple[int, float]:
        env, steps, start = self.env, 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            if not env.agents:
                env.reset()
            acts = self.rng.uniform(-1, 1, (len(env.agents), 2))
            steps += len(env.agents)
            env.step(dict(zip(env.agents, acts)))
        return steps, time.perf_counter() - start


def alternate(arms: dict[str, Any], rounds: int, seconds: float) -> dict[str, list[float]]:
    """Each arm's agent-steps/s per round, the arms taking turns (after a warm-up round each)."""
    for arm in arms.values():
        arm.run(min(seconds, 2.0))
    rates: dict[str, list[float]] = {k: [] for k in arms}
    for r in range(rounds):
        for name, arm in arms.items():
            steps, took = arm.run(seconds)
            rates[name].append(steps / took)
        print(f"  round {r + 1}: " + "  ".join(f"{k} {v[-1]:,.0f}" for k, v in rates.items()), flush=True)
    return rates


def timed_predictor(forecaster: Any) -> list[float]:
    """Wrap forecaster._predict to add its wall time to the returned one-element list."""
    spent = [0.0]
    inner = forecaster._predict

    def predict(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            spent[0] += time.perf_counter() - start

    forecaster._predict = predict
    return spent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="per round and arm (no prediction)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--scenes", type=int, default=16, help="B: scenes of the batched env")
    parser.add_argument("--slots", type=int, default=32, help="A: vehicle slots per scene (both envs)")
    parser.add_argument("--predictor", default="default")
    parser.add_argument("--prediction-seconds", type=float, default=8.0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the predictor)")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    print(f"load average at start: {', '.join(f'{x:.2f}' for x in os.getloadavg())} ({os.cpu_count()} CPUs)")
    blind = {"predictor": None}
    for label, scenes in (("GPUDrive sample scenes", gpudrive_scenes()), ("default data", default_scenes())):
        print(f"{label} ({len(scenes)} scenes), no prediction; agent-steps/s:", flush=True)
        arms = {f"batched({args.scenes}x{args.slots})": Batched(scenes, args.scenes, args.slots, **blind),
                f"parallel_env({args.slots})": Parallel(scenes, args.slots, **blind)}
        rates = alternate(arms, args.rounds, args.seconds)
        med = {k: statistics.median(v) for k, v in rates.items()}
        (b_name, b), (p_name, p) = med.items()
        mean_agents = arms[b_name].env.mask.sum(1).mean()
        print(f"  median: {b_name} {b:,.0f}  {p_name} {p:,.0f}  ratio {b / p:.1f}x "
              f"(target >= 25,000 or >= 5x: {'met' if b >= 25_000 or b >= 5 * p else 'NOT met'}); "
              f"{mean_agents:.1f} live vehicles per scene at the end", flush=True)
    scenes = default_scenes()
    print(f"default data, forecasts ({args.predictor}); agent-steps/s and the predictor's share of the time:")
    for every in (1, 5):
        arm = Batched(scenes, args.scenes, args.slots, predictor=args.predictor, forecast_every=every)
        arm.run(2.0)
        spent = timed_predictor(arm.env.forecaster)
        calls, rows = arm.env.forecaster.calls, arm.env.forecaster.rows
        steps, took = arm.run(args.prediction_seconds)
        f = arm.env.forecaster
        print(f"  forecast_every={every}: {steps / took:,.0f} agent-steps/s, predictor {100 * spent[0] / took:.0f}% "
              f"of the time ({f.calls - calls} calls, {(f.rows - rows) / max(f.calls - calls, 1):.0f} agents per call)",
              flush=True)
    print(f"load average at the end: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
