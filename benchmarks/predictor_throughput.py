"""Inference throughput of the MultiPath++ `small` config on this CPU: agents forecast per second.

Batches of S scenes x A agents (16 x 8 and 16 x 32), with and without cached road encodings;
features (`build_features`) and model (`MultiPathPP.forward` under inference_mode) timed
separately and together, each the fastest of repeated calls. With `--reference` it also times, in
the same run, the issue's yardstick: a straightforward width-64 network with 3-block MCGs, LSTM
neighbour encoder, 16 neighbours, 64 road segments, one head of 6 modes (about 3,000 agents/s on
an idle 2-core machine), so figures on a loaded machine can be read relative to it.
With `--breakdown` it also prints milliseconds per batch of each stage (features with and without road,
each encoder (with its inputs' normalisation on the fused inference path forward takes; a separate normalisation
row otherwise), decoder, trajectory, aggregation), fastest of repeated calls.
With `--reference` the two networks are measured in `--rounds` (3) alternating rounds, each figure the best of
its rounds, and the ratio of their totals is printed.
Run: `python benchmarks/predictor_throughput.py [--threads 1 2] [--data STORE] [--reference] [--breakdown]`.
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
from mpp_env.predictor.fused import FastPredictor  # noqa: E402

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


# "wall" (default) or "cpu": process CPU time, which on a shared, loaded machine estimates what one thread
# takes on an idle core (with 1 thread; with more it sums the threads). Set by --clock.
CLOCK = {"wall": time.perf_counter, "cpu": time.process_time}
clock = CLOCK["wall"]


def best_time(fn: Callable[[], object], repeats: int, min_seconds: float = 0.5) -> float:
    """Fastest of at least `repeats` calls and `min_seconds` (after one warm-up): the least disturbed by other load."""
    fn()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < repeats or time.perf_counter() - start < min_seconds:
        t0 = clock()
        fn()
        times.append(clock() - t0)
    return float(np.min(times))


def measure(model: MultiPathPP | FastPredictor, scenes: list[Scenario], agents: list[np.ndarray], repeats: int = 10
            ) -> dict[str, float]:
    """Seconds per batch for features, model and both, with and without cached road encodings (`model`: a
    FastPredictor for the fused inference path, a bare MultiPathPP for its plain PyTorch modules)."""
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


def breakdown(model: MultiPathPP, scenes: list[Scenario], agents: list[np.ndarray], repeats: int = 10
              ) -> dict[str, float]:
    """Milliseconds per batch of each stage of features + forward (each timed alone, fastest of repeats)."""
    cfg, cache = model.cfg, RoadCache()
    t: dict[str, float] = {}
    with torch.inference_mode():
        full = build_features(scenes, agents, None, cfg.features, cache=cache)
        t["features (no road)"] = best_time(
            lambda: build_features(scenes, agents, None, cfg.features, road=False, cache=cache), repeats)
        t["features (road part)"] = best_time(
            lambda: build_features(scenes, agents, None, cfg.features, cache=cache), repeats) - t["features (no road)"]
        fused = FastPredictor(model).fused()  # the env's inference path (None for configs it does not cover)
        if fused is not None:  # each encoder normalises its own inputs there
            state = fused.state(full)
            t["history encoder"] = best_time(lambda: fused.state(full), repeats)
            if fused.interaction is not None:
                t["interaction encoder"] = best_time(lambda: fused.interaction_encoding(full, state), repeats)
            if fused.road is not None:
                t["road encoder"] = best_time(lambda: fused.road_encoding(full, state), repeats)
        else:
            t["normalize"] = best_time(lambda: model.normalize(full), repeats)
            nb = model.normalize(full)
            hist = model.history_encoder
            t["history encoder"] = best_time(lambda: hist(nb["history"], nb["history_diff"], nb["history_valid"]),
                                             repeats)
            state = hist(nb["history"], nb["history_diff"], nb["history_valid"])
            if model.interaction_encoder is not None:
                t["interaction encoder"] = best_time(lambda: model.interaction_encoder(
                    state, nb["neighbors"], nb["neighbors_mask"], nb["av"]), repeats)
            if model.road_encoder is not None:
                t["road encoder"] = best_time(lambda: model.encode_road(nb, state), repeats)
        embedding, _ = model.encode(full)
        decode = fused.decode if fused is not None and fused.decoder else model.decoder
        t["decoder"] = best_time(lambda: decode(embedding), repeats)
        params, _ = model.decoder(embedding)
        speed, length = full["current_speed"], full["agent_size"][:, 0]
        t["trajectory"] = best_time(lambda: model.trajectory(params, speed, length), repeats)
        raw = model(full, aggregate=False)
        t["aggregation"] = best_time(lambda: model._mix(raw, True), repeats)
        fast = FastPredictor(model)
        t["forward (all)"] = best_time(lambda: fast(full), repeats)
    return {k: v * 1e3 for k, v in t.items()}


def run(config: str = "small", threads: int = 2, shapes: tuple[tuple[int, int], ...] = ((16, 8), (16, 32)),
        scenes_fn: Callable[[int, int], list[Scenario]] | None = None, checkpoint: str | None = None,
        reference: bool = False, verbose: bool = True, show_breakdown: bool = False, rounds: int = 1
        ) -> dict[str, dict[str, float]]:
    """Agents per second for each (scenes, agents) shape; prints a table when verbose.

    Keys of the result: "<config> SxA" (and "reference SxA" with reference=True), each a dict of
    features, model, total, features_cached, model_cached, total_cached (agents/s) and rows. With `rounds` > 1
    the models are measured in that many alternating rounds (the order reversed every other round) and each
    figure is the best of its rounds, so that a phase of load on a shared machine hits both sides alike.
    """
    torch.set_num_threads(threads)
    model = MultiPathPP.from_pretrained(checkpoint) if checkpoint else MultiPathPP(PredictorConfig.preset(config))
    # The config under test through its fused inference path (what the env runs); the reference as plain PyTorch.
    models: dict[str, MultiPathPP | FastPredictor] = {model.cfg.name: FastPredictor(model.eval())}
    if reference:
        models["reference"] = MultiPathPP(PredictorConfig.preset("small", **REFERENCE_OVERRIDES)).eval()
    scenes_fn = scenes_fn or highway_like_scenes
    results: dict[str, dict[str, float]] = {}
    for s, a in shapes:
        scenes = scenes_fn(s, a)
        agents = pick_agents(scenes, a)
        for r in range(max(rounds, 1)):
            for name, m in (list(models.items()) if r % 2 == 0 else list(models.items())[::-1]):
                got = measure(m, scenes, agents)
                key = f"{name} {s}x{a}"
                results[key] = {k: max(v, results.get(key, {}).get(k, 0.0)) for k, v in got.items()}
    if verbose:
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        kind = "CPU" if clock is CLOCK["cpu"] else "wall"
        print(f"agents forecast per {kind} second, {threads} threads, {os.cpu_count()} CPUs, load average {load:.1f}, "
              f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}")
        for name, m in models.items():
            print(f"  {name}: {m.num_parameters():,} parameters, {m.cfg.num_heads}x{m.cfg.num_anchors} modes -> "
                  f"{m.cfg.num_output_modes}, horizon {m.cfg.horizon}")
        cols = ["features", "model", "total", "features_cached", "model_cached", "total_cached"]
        print(f"{'batch':>18} " + " ".join(f"{c:>15}" for c in cols))
        for key, r in results.items():
            print(f"{key:>18} " + " ".join(f"{r[c]:15,.0f}" for c in cols))
        if reference:
            for s, a in shapes:
                mine, ref = results[f"{model.cfg.name} {s}x{a}"], results[f"reference {s}x{a}"]
                print(f"  {model.cfg.name} / reference at {s}x{a}, {threads} thread(s), {max(rounds, 1)} alternating "
                      f"round(s): total {mine['total'] / ref['total']:.2f}x, cached "
                      f"{mine['total_cached'] / ref['total_cached']:.2f}x (issue 16's target: >= 3x)")
    if show_breakdown:
        s, a = shapes[0]
        scenes = scenes_fn(s, a)
        parts = breakdown(model, scenes, pick_agents(scenes, a))
        print(f"  breakdown, {model.cfg.name} {s}x{a}, ms per batch: "
              + ", ".join(f"{k} {v:.2f}" for k, v in parts.items()))
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="small")
    parser.add_argument("--checkpoint", default=None, help="a checkpoint path or name instead of --config")
    parser.add_argument("--threads", type=int, nargs="+", default=[2],
                        help="torch threads; several values (e.g. 1 2) time each in turn (outputs do not depend on it)")
    parser.add_argument("--data", default=None, help="a ScenarioStore to draw scenes from (default: random scenes)")
    parser.add_argument("--reference", action="store_true", help="also time the issue's straightforward network")
    parser.add_argument("--breakdown", action="store_true", help="also print ms per batch of each stage")
    parser.add_argument("--rounds", type=int, default=3,
                        help="alternating rounds of the models (with --reference), each figure the best of them")
    parser.add_argument("--clock", choices=sorted(CLOCK), default="wall",
                        help="wall time, or process CPU time (with --threads 1: an idle core's time under load)")
    args = parser.parse_args()
    global clock
    clock = CLOCK[args.clock]
    scenes_fn = None
    if args.data:
        from mpp_env.data.store import ScenarioStore

        store = ScenarioStore(args.data)

        def scenes_fn(count: int, agents: int) -> list[Scenario]:
            return [store[i % len(store)] for i in range(count)]

    for threads in args.threads:
        run(args.config, threads, scenes_fn=scenes_fn, checkpoint=args.checkpoint, reference=args.reference,
            show_breakdown=args.breakdown, rounds=args.rounds if args.reference else 1)


if __name__ == "__main__":
    main()
