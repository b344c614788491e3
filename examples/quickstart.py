"""Quickstart: make MPPReplay-v0, drive one episode with the shipped prediction-aware policy, save a video and
print the episode's closed-loop metrics.

    python examples/quickstart.py                 # the full episode (~8 s on a laptop CPU), mp4 in quickstart_out/
    python examples/quickstart.py --quick         # 10 steps, small frames (seconds; what the tests run)
    python examples/quickstart.py --policy blind  # the prediction-blind twin (no forecasts in the observation)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict

import mpp_env  # noqa: F401  (registers MPPReplay-v0)
from mpp_env.visualization import mp4_available, write_video
from policies import deterministic, load_policy, serving_env_options

CHECKPOINTS = Path(__file__).resolve().parents[1] / "policies" / "checkpoints"


def observation_td(obs: dict[str, Any]) -> TensorDict:
    """A gymnasium observation dict -> a TensorDict with a batch of one, nested keys as TorchRL's GymWrapper has."""

    def convert(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: convert(v) for k, v in value.items()}
        t = torch.as_tensor(np.asarray(value))[None]
        return t.float() if t.dtype == torch.float64 else t

    return TensorDict(convert(obs), batch_size=[1])


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the quickstart; returns the episode's metrics."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", choices=["aware", "blind"], default="aware", help="shipped policy to drive with")
    parser.add_argument("--scenario", default=None, help="scenario id of the default dataset (default: seeded draw)")
    parser.add_argument("--out", default="quickstart_out", help="folder for the video")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="10 steps and 128x128 frames (for tests)")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()

    # 1. The policy: a TorchRL ProbabilisticActor reading the observation keys (use_prediction tells which).
    actor, _critic, extra = load_policy(CHECKPOINTS / f"set_{args.policy}.pt")
    aware = actor.policy_config.use_prediction

    # 2. The env: the default synthetic data, the shipped MultiPath++ predictor (or none for the blind twin), and
    #    the env options its checkpoint says it is served with (how often forecasts refresh).
    env_kwargs: dict[str, Any] = {"render_mode": "rgb_array", **serving_env_options(extra)}
    if not aware:
        env_kwargs.update(predictor=None, observation={"prediction": False})
    env = gymnasium.make("MPPReplay-v0", **env_kwargs)
    options = {"scenario": args.scenario} if args.scenario else None
    obs, info = env.reset(seed=args.seed, options=options)
    print(f"scenario {info['scenario_id']}: controlling track {info['agent_index']}, observation keys "
          f"{sorted(obs)}, action space {env.action_space}")

    # 3. The episode: deterministic actions (tanh of the mean), a frame per step.
    max_steps = 10 if args.quick else 10_000
    frames = [env.render()]
    total_reward, steps, done = 0.0, 0, False
    while not done and steps < max_steps:
        with deterministic():
            action = actor(observation_td(obs))["action"][0].numpy()
        obs, reward, terminated, truncated, info = env.step(action)
        total_reward += float(reward)
        steps += 1
        done = terminated or truncated
        frames.append(env.render())
    env.close()

    # 4. The video (mp4 through imageio-ffmpeg, else a gif) and the metrics.
    if args.quick:  # smaller frames: a quick run writes its video in a blink
        frames = [f[::4, ::4] for f in frames]
    out = Path(args.out)
    video = write_video(frames, out / f"quickstart_{args.policy}.{'mp4' if mp4_available() else 'gif'}", fps=10)
    metrics = dict(info["metrics"])
    print(f"policy set_{args.policy}.pt (BC, use_prediction={aware}): {steps} steps, return {total_reward:.2f}, "
          f"{'terminated' if done and terminated else 'truncated' if done else 'stopped'}")
    print("episode metrics: " + ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                                          for k, v in metrics.items()))
    print(f"wrote {video} ({len(frames)} frames) in {time.perf_counter() - t0:.1f} s")
    return metrics


if __name__ == "__main__":
    main()
