"""Inference throughput of the MultiPath++ `small` config on this CPU: agents forecast per second.

Batches of S scenes x A agents (16 x 8 and 16 x 32), with and without cached road encodings;
features (`build_features`) and model (`MultiPathPP.forward` under inference_mode) timed
separately and together, each the fastest of repeated calls. With `--reference` it also times, in
the same run, the issue's yardstick: a straightforward width-64 network with 3-block MCGs, LSTM
neighbour encoder, 16 neighbours, 64 road segments, one head of 6 modes (about 3,000 agents/s on
an idle 2-core machine), so figures on a loaded machine can be read relative to it.
Run: `python benchmarks/predictor_throughput.py [--threads 1 2] [--data STORE] [--reference]`.
"""

from __future__ import annotations

import os

# Idle OpenMP threads sleep instead of spinning: on a shared, loaded CPU the default spin-wait made 2-thread
# LSTMs ~200x slower (451 ms vs 2 ms for 128 sequences here). Must be set before torch loads libgomp.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from mpp_env.data.random_scenario import random_scenario  # noqa: E402
from mpp_env.data.scenario import Scenario  # noqa: E402
from mpp_env.predictor import MultiPathPP, PredictorConfig  # noqa: E402
from mpp_env.predictor.features import RoadCache, build_features  # noqa: E402

# The "straightforward" network: width 64, 3-block MCGs everywhere, LSTM neighbours, no ensemble.
REFERENCE_OVERRIDES = dict(width=64, lstm_width=64, history_blocks=3, neighbor_blocks=3, road_blocks=3,
                           decoder_blocks=3, mlp_layers=1, layer_norm=True, neighbor_encoder="lstm", num_heads=1,
                           num_anchors=6, aggregation="none")


def highway_like_scenes(count: int, agents: int, seed: int = 0) -> list[Scenario]:
    """Random scenes of highway-env size: `agents` + 8 tracks, 60 polylines of ~2,000 map points."""
    return [random_scenario(seed + i, num_tracks=agents + 8, num_map_points=2000, num_polylines=60)
            for i in range(count)]


def pick_agents(scenes: list[Scenario], agents: int) -> list[np.ndarray]:
    """The first `agents` tracks valid at each scene's current step."""
    return [np.flatnonzero(sc.valid[:, sc.current_index])[:agents] for sc in scenes]


def best_time(fn: Callable[[], object], repeats: int, min_seconds: float = 0.5) -> float:
    """Fastest of at least `repeats` calls and `min_seconds` (after one warm-up): the least disturbed by other load."""
    fn()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < repeats or time.perf_counter() - start < min_seconds:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.min(times))


def measure(model: MultiPathPP, scenes: list[Scenario], agents: list[np.ndarray], repeats: int = 10
            ) -> dict[str, float]:
    """Seconds per batch for features, model and both, with and without cached road encodings."""
    cfg = model.cfg
    cache = RoadCache()
    rows = sum(a.size for a in agents)
    with torch.inference_mode():
        full = build_features(scenes, agents, None, cfg.features, cache=cache)
        no_road = build_features(scenes, agents, None, cfg.features, road=False, cache=cache)
        road_encoding = model(full).road_encoding
        t = {
            "features": best_time(lambda: build_features(scenes, agents, None, cfg.features, cache=cache), repeats),
            "model": best_time(lambda: model(full), repeats),
            "features_cached": best_time(
                lambda: build_features(scenes, agents, None, cfg.features, road=False, cache=cache), repeats),
            "model_cached": best_time(lambda: model(no_road, road_encoding=road_encoding), repeats),
        }
        t["total"] = best_time(lambda: model(build_features(scenes, agents, None, cfg.features, cache=cache)), repeats)
        t["total_cached"] = best_time(
            lambda: model(build_features(scenes, agents, None, cfg.features, road=False, cache=cache),
                          road_encoding=road_encoding), repeats)
    return {k: rows / v for k, v in t.items()} | {"rows": rows}


def run(config: str = "small", threads: int = 2, shapes: tuple[tuple[int, int], ...] = ((16, 8), (16, 32)),
        scenes_fn: Callable[[int, int], list[Scenario]] | None = None, checkpoint: str | None = None,
        reference: bool = False, verbose: bool = True) -> dict[str, dict[str, float]]:
    """Agents per second for each (scenes, agents) shape; prints a table when verbose.

    Keys of the result: "<config> SxA" (and "reference SxA" with reference=True), each a dict of
    features, model, total, features_cached, model_cached, total_cached (agents/s) and rows.
    """
    torch.set_num_threads(threads)
    model = MultiPathPP.from_pretrained(checkpoint) if checkpoint else MultiPathPP(PredictorConfig.preset(config))
    models = {model.cfg.name: model.eval()}
    if reference:
        models["reference"] = MultiPathPP(PredictorConfig.preset("small", **REFERENCE_OVERRIDES)).eval()
    scenes_fn = scenes_fn or highway_like_scenes
    results = {}
    for s, a in shapes:
        scenes = scenes_fn(s, a)
        agents = pick_agents(scenes, a)
        for name, m in models.items():
            results[f"{name} {s}x{a}"] = measure(m, scenes, agents)
    if verbose:
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        print(f"agents forecast per second, {threads} threads, {os.cpu_count()} CPUs, load average {load:.1f}, "
              f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}")
        for name, m in models.items():
            print(f"  {name}: {m.num_parameters():,} parameters, {m.cfg.num_heads}x{m.cfg.num_anchors} modes -> "
                  f"{m.cfg.num_output_modes}, horizon {m.cfg.horizon}")
        cols = ["features", "model", "total", "features_cached", "model_cached", "total_cached"]
        print(f"{'batch':>18} " + " ".join(f"{c:>15}" for c in cols))
        for key, r in results.items():
            print(f"{key:>18} " + " ".join(f"{r[c]:15,.0f}" for c in cols))
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="small")
    parser.add_argument("--checkpoint", default=None, help="a checkpoint path or name instead of --config")
    parser.add_argument("--threads", type=int, nargs="+", default=[2],
                        help="torch threads; several values (e.g. 1 2) time each in turn (outputs do not depend on it)")
    parser.add_argument("--data", default=None, help="a ScenarioStore to draw scenes from (default: random scenes)")
    parser.add_argument("--reference", action="store_true", help="also time the issue's straightforward network")
    args = parser.parse_args()
    scenes_fn = None
    if args.data:
        from mpp_env.data.store import ScenarioStore

        store = ScenarioStore(args.data)

        def scenes_fn(count: int, agents: int) -> list[Scenario]:
            return [store[i % len(store)] for i in range(count)]

    for threads in args.threads:
        run(args.config, threads, scenes_fn=scenes_fn, checkpoint=args.checkpoint, reference=args.reference)


if __name__ == "__main__":
    main()
