"""Frames per second of the top-down renderer at 512x512: a default-data scene and a WOMD-sized random one,
without forecasts, with GMM forecasts (K=8 agents, M=6 modes, H=80 steps) and with their covariance ellipses.

    python benchmarks/render.py [--frames 182] [--size 512] [--data default]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from mpp_env.data.random_scenario import random_scenario  # noqa: E402
from mpp_env.data.scenario import Scenario  # noqa: E402
from mpp_env.data.store import ScenarioStore, StoreError  # noqa: E402
from mpp_env.visualization.render import Renderer  # noqa: E402


def synthetic_forecasts(sc: Scenario, step: int, k: int = 8, m: int = 6, h: int = 80, seed: int = 0) -> dict:
    """Smooth fanned-out GMM forecasts of the K agents nearest the sdc, in the scene frame."""
    rng = np.random.default_rng(seed + step)
    sdc = max(sc.sdc_index, 0)
    dist = np.linalg.norm(sc.xy[:, step] - sc.xy[sdc, step], axis=-1) + np.where(sc.valid[:, step], 0, 1e9)
    agents = np.argsort(dist)[:k]
    k = len(agents)
    t = np.arange(1, h + 1) * sc.dt
    speed = np.linalg.norm(sc.velocity[agents, step], axis=-1)[:, None, None] + rng.uniform(-2, 2, (k, m, 1))
    yaw = sc.heading[agents, step][:, None, None] + rng.normal(0, 0.04, (k, m, 1)) * np.arange(1, h + 1)
    steps = np.stack([np.cos(yaw), np.sin(yaw)], -1) * (np.maximum(speed, 0) * sc.dt)[..., None]
    means = sc.xy[agents, step][:, None, None] + np.cumsum(steps, axis=2)
    sigma = np.broadcast_to((0.3 + 0.25 * t)[None, None, :, None], (k, m, h, 2))
    covariances = np.concatenate([sigma, np.full((k, m, h, 1), 0.2)], -1)
    return {"means": means, "probs": rng.dirichlet(np.ones(m), k), "covariances": covariances}


def measure(name: str, sc: Scenario, frames: int, size: int) -> None:
    renderer = Renderer()
    controlled = [max(sc.sdc_index, 0)]
    t0 = time.perf_counter()
    renderer.render(sc, sc.current_index, controlled=controlled, width=size, height=size)
    first_ms = (time.perf_counter() - t0) * 1e3
    steps = [i % sc.num_steps for i in range(frames)]
    forecasts = {s: synthetic_forecasts(sc, s) for s in set(steps)}
    print(f"{name}: {sc.num_tracks} tracks, {sc.num_polylines} polylines, {sc.num_map_points} map points; "
          f"first frame (map background drawn) {first_ms:.0f} ms")
    for label, kwargs in (
        ("no forecasts", lambda s: {}),
        ("forecasts K=8 M=6 H=80", lambda s: {"forecasts": forecasts[s]}),
        ("forecasts + covariance ellipses", lambda s: {"forecasts": forecasts[s], "show_covariance": True}),
    ):
        t0 = time.perf_counter()
        for s in steps:
            renderer.render(sc, s, controlled=controlled, width=size, height=size, **kwargs(s))
        dt = time.perf_counter() - t0
        print(f"  {label:34s} {frames / dt:7.1f} frames/s ({dt / frames * 1e3:.2f} ms/frame)")
    info = renderer.cache_info()
    print(f"  background cache: {info['misses']} drawn, {info['hits']} reused")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=182, help="frames per measurement (default: 2 replays)")
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--data", default="default", help="store whose first scenario is measured (default: default)")
    args = parser.parse_args()
    print(f"renderer at {args.size}x{args.size}, {args.frames} frames each (following the sdc)")
    try:
        store = ScenarioStore(args.data)
        if len(store) == 0:
            raise StoreError(f"{store.path}: empty")
        measure(f"{args.data}[0] {store.ids[0]!r}", store[0], args.frames, args.size)
    except StoreError as e:
        print(f"dataset {args.data!r} not available ({e}): skipped")
    measure("WOMD-sized random_scenario", random_scenario(0, num_tracks=100, num_map_points=30_000),
            args.frames, args.size)


if __name__ == "__main__":
    main()
