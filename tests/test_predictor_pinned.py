"""Features and forecasts of the shipped checkpoint on seeded scenes, pinned before the speed work.

tests/predictor_pinned.npz holds what the code gave before the throughput optimisations: the features,
the per-head (raw) modes, and the aggregated forecast. The aggregated forecast is pinned as the same
aggregation algorithm evaluated in float64 on those raw modes: the float32 original was itself up to 5e-4
(sigma) and 2e-3 (rho) away from that because of cancellation, so it is no reference at 1e-5. Every
optimisation must reproduce all of them to 1e-5 (absolute plus relative). If the shipped checkpoint is
retrained on purpose, rewrite the file (`python tests/test_predictor_pinned.py --regenerate`).
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest
import torch

from mpp_env.data.enums import ObjectType, PolylineType
from mpp_env.data.random_scenario import random_scenario
from mpp_env.data.scenario import Scenario
from mpp_env.predictor import MultiPathPP
from mpp_env.predictor.features import RoadCache, build_features
from mpp_env.predictor.fused import FastPredictor
from mpp_env.predictor.model import CHECKPOINT_DIR

PINNED = Path(__file__).resolve().parent / "predictor_pinned.npz"
CHECKPOINT = CHECKPOINT_DIR / "default.pt"
OUTPUT_FIELDS = ("embedding", "means", "sigma_x", "sigma_y", "rho", "log_probs", "headings", "road_encoding",
                 "raw_means", "raw_sigma_x", "raw_sigma_y", "raw_rho", "raw_log_probs", "raw_headings")
ATOL, RTOL = 1e-5, 1e-5


def highway_scene(seed: int, num_tracks: int, num_steps: int, num_map_points: int, num_polylines: int) -> Scenario:
    """A `random_scenario` made to look like the checkpoint's highway training data (so forecasts are well
    conditioned): 5 x 2 m vehicles driving along +x in 4 m lanes, lane pieces along x, a few late-appearing tracks."""
    sc = random_scenario(seed, num_tracks=num_tracks, num_steps=num_steps, num_map_points=num_map_points,
                         num_polylines=num_polylines)
    rng = np.random.default_rng(seed + 1000)
    n, t = num_tracks, num_steps
    lane = rng.integers(0, 4, n) * 4.0
    speed = rng.uniform(10.0, 25.0, (n, 1)) + np.cumsum(rng.normal(0, 0.05, (n, t)), 1)
    heading = np.cumsum(rng.normal(0, 0.003, (n, t)), 1)
    x = rng.uniform(-60, 140, (n, 1)) + np.cumsum(speed * np.cos(heading) * 0.1, 1)
    y = lane[:, None] + np.cumsum(speed * np.sin(heading) * 0.1, 1)
    valid = np.ones((n, t), bool)
    valid[rng.choice(n, max(n // 5, 1), replace=False), : t // 3] = False  # appear a third of the way in
    valid[0] = True  # the sdc
    velocity = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[..., None]
    size = np.broadcast_to(np.array([5.0, 2.0, 1.5]), (n, t, 3))
    # Map: each polyline a straight piece of lane line or edge (points every 1.5 m along x, jittered).
    piece = np.repeat(np.arange(sc.num_polylines), sc.polyline_length)
    along = np.arange(sc.num_map_points) - np.repeat(sc.polyline_start, sc.polyline_length)
    px = -200.0 + 50.0 * (piece // 5) + 1.5 * along + rng.normal(0, 0.02, piece.size)
    py = 4.0 * (piece % 5) - 2.0 + rng.normal(0, 0.02, piece.size)
    points = np.stack([px, py, np.zeros_like(px)], -1)
    line = np.where(np.isin(np.arange(sc.num_polylines) % 5, (0, 4)), int(PolylineType.ROAD_EDGE_BOUNDARY),
                    int(PolylineType.ROAD_LINE_BROKEN_SINGLE_WHITE))
    return sc.replace(
        xy=np.where(valid[..., None], np.stack([x, y], -1), 0).astype(np.float32),
        heading=np.where(valid, heading, 0).astype(np.float32),
        velocity=np.where(valid[..., None], velocity, 0).astype(np.float32),
        size=np.where(valid[..., None], size, 0).astype(np.float32), valid=valid,
        object_type=np.full(n, int(ObjectType.VEHICLE)), points=points.astype(sc.points.dtype), polyline_type=line,
    ).validate()


def pinned_scenes() -> tuple[list[Scenario], list[np.ndarray], list[int]]:
    """Seeded scenes covering the feature paths: highway-sized maps, a map smaller than P segments, no sdc,
    fewer tracks than neighbours, a step inside the first H steps, and the sdc itself as a modelled agent."""
    scenes, steps = [], []
    for seed, step in ((11, 10), (12, 25), (13, 17)):
        scenes.append(highway_scene(seed, num_tracks=24, num_steps=40, num_map_points=2000, num_polylines=60))
        steps.append(step)
    scenes.append(highway_scene(14, num_tracks=12, num_steps=30, num_map_points=40, num_polylines=6))  # < P
    steps.append(12)
    no_sdc = highway_scene(15, num_tracks=20, num_steps=30, num_map_points=800, num_polylines=30)
    scenes.append(no_sdc.replace(sdc_index=-1))
    steps.append(20)
    scenes.append(highway_scene(16, num_tracks=5, num_steps=30, num_map_points=500, num_polylines=20))  # < K
    steps.append(3)
    agents = [np.flatnonzero(sc.valid[:, st])[:8] for sc, st in zip(scenes, steps)]
    return scenes, agents, steps


def compute(model: MultiPathPP) -> dict[str, np.ndarray]:
    """Feature tensors (every other row), raw modes (every 4th row) and forecasts (also with the road encodings
    reused), through the inference path the env and the evaluation take (`FastPredictor`)."""
    scenes, agents, steps = pinned_scenes()
    cfg = model.cfg.features
    out: dict[str, np.ndarray] = {}
    with torch.inference_mode():
        full = build_features(scenes, agents, steps, cfg, cache=RoadCache())
        no_road = build_features(scenes, agents, steps, cfg, road=False, cache=RoadCache())
        for key, value in full.items():  # every other row: the feature paths are covered, the file stays small
            out[f"features/{key}"] = value.numpy()[::2]
        fast = FastPredictor(model)
        forecast = fast(full)
        cached = fast(no_road, road_encoding=forecast.road_encoding)
        for name in OUTPUT_FIELDS:  # headings are None for the raw representation: then pinned as absent
            if getattr(forecast, name) is not None:
                rows = slice(None, None, 4) if name.startswith("raw_") else slice(None)  # raw modes: every 4th row
                out[f"forecast/{name}"] = getattr(forecast, name).numpy()[rows]
                out[f"cached/{name}"] = getattr(cached, name).numpy()[rows]  # checked against forecast/, not stored
    return out


def checkpoint_sha() -> str:
    return hashlib.sha256(CHECKPOINT.read_bytes()).hexdigest()


def regenerate() -> None:
    values = {k: v for k, v in compute(MultiPathPP.from_pretrained("default")).items() if not k.startswith("cached/")}
    np.savez_compressed(PINNED, checkpoint_sha=np.array(checkpoint_sha()), **values)
    print(f"wrote {PINNED} ({len(values)} arrays)")


@pytest.fixture(scope="module")
def pinned() -> dict[str, np.ndarray]:
    data = dict(np.load(PINNED))
    if str(data.pop("checkpoint_sha")) != checkpoint_sha():
        pytest.fail(f"{CHECKPOINT} changed since {PINNED.name} was written: if the retraining was intended, run "
                    f"`python tests/test_predictor_pinned.py --regenerate` with the pre-change code's outputs")
    return data


@pytest.fixture(scope="module")
def current(one_torch_thread) -> dict[str, np.ndarray]:
    return compute(MultiPathPP.from_pretrained("default"))


def test_pinned_keys_unchanged(pinned, current):
    assert sorted(k for k in current if not k.startswith("cached/")) == sorted(pinned)


def test_features_match_pinned(pinned, current):
    for key in sorted(k for k in pinned if k.startswith("features/")):
        want, got = pinned[key], current[key]
        assert got.dtype == want.dtype and got.shape == want.shape, key
        if want.dtype.kind in "biu":
            np.testing.assert_array_equal(got, want, err_msg=key)
        else:
            np.testing.assert_allclose(got, want, atol=ATOL, rtol=RTOL, err_msg=key)


def test_features_without_road_are_the_full_features_minus_road():
    scenes, agents, steps = pinned_scenes()
    full = build_features(scenes, agents, steps, cache=RoadCache())
    no_road = build_features(scenes, agents, steps, road=False, cache=RoadCache())
    assert set(full) - set(no_road) == {"road", "road_mask"}
    for key, value in no_road.items():
        assert torch.equal(value, full[key]), key


def test_forecasts_match_pinned(pinned, current):
    names = [n for n in OUTPUT_FIELDS if "forecast/" + n in pinned]
    assert len(names) >= len(OUTPUT_FIELDS) - 2  # only the headings may be absent (raw trajectories)
    for name in names:
        key = "forecast/" + name
        assert current[key].shape == pinned[key].shape, key
        np.testing.assert_allclose(current[key], pinned[key], atol=ATOL, rtol=RTOL, err_msg=key)


def test_reused_road_encodings_give_the_same_forecasts(current):
    """model(no_road, road_encoding=out.road_encoding) reproduces model(full) to float rounding."""
    for key in (k for k in current if k.startswith("cached/")):
        np.testing.assert_allclose(current[key], current[key.replace("cached/", "forecast/")], atol=1e-6, rtol=1e-6,
                                   err_msg=key)


if __name__ == "__main__":
    if "--regenerate" in sys.argv:
        torch.set_num_threads(1)
        regenerate()
    else:
        print(__doc__)
