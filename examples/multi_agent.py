"""Multi-agent: the PettingZoo parallel env (`mpp_env.parallel_env`) with every eligible vehicle driven by the
shipped prediction-aware policy, parameters shared: each vehicle observes in its own frame (its own forecasts
of its neighbours) and all of them are evaluated in one batched forward pass per step. Saves a video.

    python examples/multi_agent.py            # the full episode, up to 8 vehicles (~20 s on a laptop CPU)
    python examples/multi_agent.py --quick    # 4 vehicles, 8 steps, small frames (seconds; what the tests run)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

import mpp_env
from mpp_env.visualization import mp4_available, write_video
from policies import deterministic, load_policy, serving_env_options

CHECKPOINTS = Path(__file__).resolve().parents[1] / "policies" / "checkpoints"


def stack_observations(observations: dict[str, Any], agents: list[str]) -> TensorDict:
    """{agent: observation dict} -> one TensorDict with a batch dim over `agents` (nested keys kept)."""

    def stack(values: list[Any]) -> Any:
        if isinstance(values[0], dict):
            return {k: stack([v[k] for v in values]) for k in values[0]}
        t = torch.as_tensor(np.stack(values))
        return t.float() if t.dtype == torch.float64 else t

    return TensorDict(stack([observations[a] for a in agents]), batch_size=[len(agents)])


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run one multi-agent episode; returns the per-vehicle episode metrics."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--max-controlled", type=int, default=8, help="vehicle slots (the env's cap)")
    parser.add_argument("--out", default="multi_agent_out", help="folder for the video")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="4 vehicles, 8 steps, 128x128 frames (for tests)")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()

    actor, _critic, extra = load_policy(CHECKPOINTS / "set_aware.pt")  # one actor: shared parameters
    env = mpp_env.parallel_env(max_controlled=4 if args.quick else args.max_controlled, render_mode="rgb_array",
                               **serving_env_options(extra))  # forecasts refreshed as the policy is served
    observations, infos = env.reset(seed=args.seed)
    first = infos[env.agents[0]]
    print(f"scenario index {first['scenario_index']}: {len(env.agents)} vehicles controlled "
          f"({', '.join(env.agents)}), tracks {[infos[a]['agent_index'] for a in env.agents]}")

    max_steps = 8 if args.quick else 10_000
    frames = [env.render()]
    returns = dict.fromkeys(env.agents, 0.0)
    final: dict[str, dict[str, Any]] = {}
    steps = 0
    while env.agents and steps < max_steps:
        agents = list(env.agents)
        with deterministic():
            actions = actor(stack_observations(observations, agents))["action"].numpy()
        observations, rewards, terminations, truncations, infos = env.step(dict(zip(agents, actions)))
        steps += 1
        for a in agents:
            returns[a] += rewards[a]
            final[a] = {k[len("metric_"):]: v for k, v in infos[a].items() if k.startswith("metric_")}
            final[a]["track"] = infos[a]["agent_index"]
        frames.append(env.render())
    env.close()

    if args.quick:
        frames = [f[::4, ::4] for f in frames]
    video = write_video(frames, Path(args.out) / f"multi_agent.{'mp4' if mp4_available() else 'gif'}", fps=10)
    print(f"{steps} steps, {len(final)} vehicles driven by set_aware.pt (shared parameters)")
    for a, m in final.items():
        print(f"  {a} (track {m['track']}): return {returns[a]:.2f}, collision {bool(m['collision'])}, "
              f"offroad {bool(m['offroad'])}, progress_ratio {m['progress_ratio']:.2f}, "
              f"log_divergence {m['log_divergence']:.2f} m")
    means = {k: float(np.mean([m[k] for m in final.values()])) for k in ("collision", "offroad", "progress_ratio",
                                                                         "log_divergence")}
    print("mean over vehicles: " + ", ".join(f"{k} {v:.3f}" for k, v in means.items()))
    print(f"wrote {video} ({len(frames)} frames) in {time.perf_counter() - t0:.1f} s")
    return final


if __name__ == "__main__":
    main()
