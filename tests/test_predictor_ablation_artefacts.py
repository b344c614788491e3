"""The ablation rows measure what they name: no artefact of the set function, the anchors, the training
cache's precision, masked pooling or the control decoder decides a row."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mpp_env.data.random_scenario import random_scenario
from mpp_env.predictor import MultiPathPP, PredictorConfig
from mpp_env.predictor.decoder import kmeans_anchors
from mpp_env.predictor.evaluate import prediction_windows
from mpp_env.predictor.features import RoadCache, build_features
from mpp_env.predictor.layers import masked_pool
from mpp_env.predictor.trajectory import integrate_controls, path_headings


def _embedding_width(model: MultiPathPP) -> int:
    sc = random_scenario(0, num_tracks=4, num_steps=12, num_map_points=30, num_polylines=4)
    batch = build_features([sc], [np.array([0])], [sc.current_index], model.cfg.features, cache=RoadCache())
    with torch.no_grad():
        return int(model(batch).embedding.shape[1])


def test_deepset_decoder_outputs_depend_on_the_scene_embedding():
    torch.manual_seed(0)
    model = MultiPathPP(PredictorConfig.preset("small-deepset")).eval()
    d = _embedding_width(model)
    with torch.no_grad():
        a = model.decoder(torch.randn(1, d))
        b = model.decoder(torch.randn(1, d))
    assert not torch.allclose(a[0], b[0]) and not torch.allclose(a[1], b[1])


def test_kmeans_anchor_modes_start_at_the_agent_and_do_not_double_its_speed():
    torch.manual_seed(0)
    cfg = PredictorConfig.preset("small-kmeans-anchors")
    model = MultiPathPP(cfg).eval()
    t = torch.arange(1, cfg.horizon + 1, dtype=torch.float32) * 0.1
    speeds = torch.linspace(0.0, 20.0, 40)
    bend = torch.linspace(-0.05, 0.05, 40)
    xs = speeds[:, None] * t
    futures = torch.stack([xs, bend[:, None] * xs**2], -1)  # straight and gently curving paths up to 20 m/s
    model.set_anchor_trajectories(kmeans_anchors(futures, None, cfg.num_anchors))
    anchors = model.decoder.anchor_trajectories
    d = _embedding_width(model)
    with torch.no_grad():
        out = model.decode(torch.randn(4, d) * 0.1, torch.full((4,), 19.0), torch.tensor([[4.5, 2.0]] * 4),
                           aggregate=False)
    ends = out.raw_means[:, :, :, -1].norm(dim=-1)
    assert out.raw_means[:, :, :, 0].norm(dim=-1).max() < 3.0  # the first step is near the agent
    assert ends.max() < anchors[..., -1, :].norm(dim=-1).max() * 1.3 + 5.0  # not anchor + a 19 m/s rollout
    # Headings follow the anchor's path: a curving anchor turns the mode's heading.
    turn = path_headings(anchors)[..., -1].abs().max()
    assert turn > 0.1 and out.raw_headings.abs().max() > 0.5 * turn


def test_kmeans_empty_clusters_keep_their_centre():
    pts = torch.cat([torch.full((50, 3, 2), 40.0), torch.full((50, 3, 2), 80.0)])
    centres = kmeans_anchors(pts, None, 3)
    assert centres.reshape(3, -1).norm(dim=-1).min() > 30.0  # never sent to the origin


def test_training_cache_features_equal_inference_features_to_float32():
    from train.predictor import FeatureCache

    cfg = PredictorConfig.preset("small")
    scenes = [random_scenario(s, num_tracks=8, num_steps=50, num_map_points=400, num_polylines=12) for s in range(3)]
    scenes = [sc.replace(xy=sc.xy + np.float32(120.0)) for sc in scenes]  # far from the origin, as real maps are
    windows = prediction_windows(scenes, cfg.horizon, stride=10)
    cache = FeatureCache(scenes, windows, cfg)
    feats = cache.batch(torch.arange(cache.size), torch.device("cpu"))[0]
    direct = build_features([scenes[w.scene] for w in windows], [w.agents for w in windows],
                            [w.step for w in windows], cfg.features, cache=RoadCache())
    for key in cache.input_keys:
        assert feats[key].dtype == direct[key].dtype, key
        torch.testing.assert_close(feats[key], direct[key], rtol=0, atol=0, msg=key)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("mode", ["max", "mean"])
def test_all_masked_pooling_is_zero_not_nan_in_every_precision(dtype, mode):
    x = -torch.full((2, 5, 4), 1000.0, dtype=dtype)  # x + the dtype's lowest overflows to -inf in float16
    mask = torch.zeros(2, 5, dtype=torch.bool)
    mask[0, 2] = True
    pooled = masked_pool(x, mask, mode)
    assert torch.isfinite(pooled).all()
    assert torch.equal(pooled[1], torch.zeros(4, dtype=dtype)) and pooled[0, 0] == -1000.0


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_a_lone_agent_on_no_road_gives_finite_forecasts(dtype):
    torch.manual_seed(0)
    model = MultiPathPP(PredictorConfig.preset("small")).eval().to(dtype)
    sc = random_scenario(1, num_tracks=1, num_steps=12, num_map_points=20, num_polylines=2)
    points = sc.points.copy()
    points[:, :2] += 1e4  # the road 10 km away: no segment within reach
    sc = sc.replace(points=points)
    batch = build_features([sc], [np.array([0])], [sc.current_index], model.cfg.features, cache=RoadCache())
    assert not batch["neighbors_mask"].any() and not batch["road_mask"].any()
    batch = {k: v.to(dtype) if v.is_floating_point() else v for k, v in batch.items()}
    with torch.no_grad():
        out = model(batch)
    assert all(torch.isfinite(v.float()).all() for v in (out.means, out.sigma_x, out.log_probs))


def test_braking_stops_the_vehicle_and_never_reverses():
    accel = torch.full((1, 30), -4.0)
    x, _, _ = integrate_controls(accel, torch.zeros(1, 30), torch.tensor([2.0]), torch.tensor([4.5]), 0.1)
    assert (x.diff() >= -1e-6).all() and x.min() >= 0.0
    torch.testing.assert_close(x[0, -1], torch.tensor(0.5))  # v^2 / (2 a): 2 m/s stops in 0.5 m


def test_deepset_mean_pooling_ignores_how_many_elements_there_are():
    """`small-deepset-mean` averages phi over the valid elements: duplicating every element leaves its pooled output
    unchanged, while the sum (`small-deepset`) changes; masked elements count in neither."""
    from mpp_env.predictor.layers import DeepSet

    torch.manual_seed(0)
    s, c = torch.randn(3, 5, 8), torch.randn(3, 8)
    mask = torch.tensor([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1], [1, 0, 0, 0, 0]], dtype=torch.bool)
    doubled, doubled_mask = torch.cat([s, s], 1), torch.cat([mask, mask], 1)
    for pool, same in (("mean", True), ("max", False)):
        torch.manual_seed(1)
        layer = DeepSet(8, 8, pool=pool, layer_norm=False).eval()
        with torch.no_grad():
            once, twice = layer(s, mask, c)[1], layer(doubled, doubled_mask, c)[1]
        assert torch.allclose(once, twice, atol=1e-6) is same, pool
    assert PredictorConfig.preset("small-deepset-mean").pool == "mean"
