"""Constant-velocity and k-means-anchor baselines: exactness on constant motion, shapes, fitting."""

from __future__ import annotations

import numpy as np
import torch
from helpers import constant_motion_scenario

from mpp_env.data.random_scenario import random_scenario
from mpp_env.predictor.baselines import ConstantVelocity, KMeansAnchorModel, fit_kmeans_anchor_model, kmeans_anchors
from mpp_env.predictor.config import FeatureConfig
from mpp_env.predictor.features import build_features, future_targets


def test_constant_velocity_is_exact_on_constant_motion():
    sc = constant_motion_scenario()
    cfg = FeatureConfig(num_road_segments=8)
    batch = build_features([sc], None, None, cfg)
    targets, valid = future_targets([sc], None, None, 30)
    out = ConstantVelocity(horizon=30, dt=0.1)(batch)
    assert out.means.shape == (3, 1, 30, 2) and out.log_probs.shape == (3, 1)
    assert valid.all()
    torch.testing.assert_close(out.means[:, 0], targets, atol=1e-3, rtol=0)
    assert (out.covariances.det() > 0).all()
    torch.testing.assert_close(out.headings[:, 0, 0], torch.zeros(3), atol=1e-5, rtol=0)


def test_constant_velocity_with_many_modes_repeats_the_mean():
    sc = constant_motion_scenario()
    batch = build_features([sc], None, None, FeatureConfig(num_road_segments=8))
    out = ConstantVelocity(horizon=12, num_modes=6)(batch)
    assert out.means.shape == (3, 6, 12, 2)
    torch.testing.assert_close(out.means[:, 0], out.means[:, 5])
    torch.testing.assert_close(out.log_probs.exp().sum(1), torch.ones(3))


def test_kmeans_anchors_recover_separated_clusters():
    rng = np.random.default_rng(0)
    t = np.arange(1, 11)[:, None] * 1.0
    prototypes = np.stack([t * [1.0, 0.0], t * [0.0, 1.0], t * [-1.0, 0.0]])  # [3,10,2]
    futures = np.concatenate([p + rng.normal(0, 0.05, (50, 10, 2)) for p in prototypes])
    anchors = kmeans_anchors(futures, 3, seed=1)
    # Each prototype has an anchor within a few centimetres.
    dist = np.linalg.norm(anchors[None] - prototypes[:, None], axis=-1).mean(-1)
    assert dist.min(1).max() < 0.05


def _random_batch():
    scenes = [random_scenario(seed=s, num_tracks=12, num_steps=50, num_map_points=200, num_polylines=10)
              for s in range(6)]
    cfg = FeatureConfig(num_neighbors=4, num_road_segments=8)
    agents = [sc.tracks_to_predict[sc.valid[sc.tracks_to_predict, sc.current_index]] for sc in scenes]
    batch = build_features(scenes, agents, None, cfg)
    targets, valid = future_targets(scenes, agents, None, 20)
    return batch, targets, valid


def test_kmeans_anchor_model_fits_and_round_trips(tmp_path):
    batch, targets, valid = _random_batch()
    torch.manual_seed(0)
    anchors = kmeans_anchors(targets.numpy(), 4)
    untrained = KMeansAnchorModel(anchors, batch["history"].shape[1], batch["history"].shape[2], width=32)
    untrained.fit_normalization(KMeansAnchorModel.inputs(batch))
    loss0 = untrained.loss(untrained(batch), targets, valid)["loss"].item()
    model = fit_kmeans_anchor_model(batch, targets, valid, num_anchors=4, steps=60, width=32, batch_size=32)
    out = model(batch)
    assert out.means.shape == (targets.shape[0], 4, 20, 2)
    torch.testing.assert_close(out.log_probs.exp().sum(1), torch.ones(targets.shape[0]))
    loss1 = model.loss(out, targets, valid)["loss"].item()
    assert np.isfinite(loss1) and loss1 < loss0
    path = tmp_path / "anchors.pt"
    model.save(path)
    again = KMeansAnchorModel.load(path)
    torch.testing.assert_close(again(batch).means, out.means)


def test_kmeans_anchor_loss_is_finite_without_valid_futures():
    batch, targets, valid = _random_batch()
    model = KMeansAnchorModel(kmeans_anchors(targets.numpy(), 4), batch["history"].shape[1],
                              batch["history"].shape[2], width=16)
    losses = model.loss(model(batch), targets, torch.zeros_like(valid))
    losses["loss"].backward()
    assert torch.isfinite(losses["loss"]) and all(torch.isfinite(p.grad).all() for p in model.parameters()
                                                  if p.grad is not None)
