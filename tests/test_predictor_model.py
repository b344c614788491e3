"""MultiPathPP end to end: presets, forward/backward, loss safety, trajectory decoders, frames, checkpoints."""

import os

# Sleeping (not spinning) idle OpenMP threads: on a loaded shared CPU spinning made tiny LSTMs ~200x slower.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import math

import numpy as np
import pytest
import torch

from mpp_env.data.random_scenario import random_scenario
from mpp_env.predictor import MultiPathPP, PredictorConfig, PredictorOutput, RoadEncodingCache, transform_output
from mpp_env.predictor.decoder import kmeans_anchors
from mpp_env.predictor.features import build_features, future_targets
from mpp_env.predictor.loss import mixture_loss
from mpp_env.predictor.trajectory import MAX_STEER, integrate_controls, wheelbase_from_length

TINY = dict(width=16, lstm_width=8, horizon=12, features={"num_neighbors": 4, "num_road_segments": 8})


def _scenes(n=2, seed=0):
    out = []
    for i in range(n):
        sc = random_scenario(seed + i, num_tracks=10, num_steps=25, num_map_points=300, num_polylines=12)
        valid = sc.valid.copy()
        valid[:4, sc.current_index] = True
        out.append(sc.replace(valid=valid))
    return out


def _batch(cfg, scenes=None):
    scenes = scenes or _scenes()
    agents = [np.arange(4), np.arange(3)][: len(scenes)]
    batch = build_features(scenes, agents, None, cfg.features)
    targets, valid, heads = future_targets(scenes, agents, None, cfg.horizon, return_headings=True)
    return batch, targets, valid, heads


@pytest.mark.parametrize("name", PredictorConfig.presets())
def test_every_preset_runs_forward_backward(name):
    torch.manual_seed(0)
    cfg = PredictorConfig.preset(name, **TINY)
    model = MultiPathPP(cfg)
    batch, targets, valid, heads = _batch(cfg)
    if cfg.anchor_kind == "kmeans":
        model.set_anchor_trajectories(kmeans_anchors(targets, valid, cfg.num_anchors))
    model.fit_normalization([batch])
    model.train()
    out = model(batch)
    losses = model.loss(out, targets, valid, heads)
    assert torch.isfinite(losses["loss"]) and {"nll", "classification", "loss"} <= set(losses)
    losses["loss"].backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    model.eval()
    with torch.inference_mode():
        out = model(batch)
    b, m = 7, cfg.num_output_modes
    assert out.means.shape == (b, m, cfg.horizon, 2)
    assert out.covariances.shape == (b, m, cfg.horizon, 2, 2)
    assert out.log_probs.shape == (b, m) and out.embedding.shape == (b, model.embed_dim)
    torch.testing.assert_close(out.probs.sum(-1), torch.ones(b))
    assert (torch.linalg.eigvalsh(out.covariances.double()) > 0).all()
    assert (out.headings is not None) == (cfg.trajectory in ("heading", "control"))
    assert out.raw_means.shape == (b, cfg.num_heads, cfg.num_anchors, cfg.horizon, 2)


def test_paper_and_small_presets_follow_the_paper_structure():
    paper = PredictorConfig.preset("paper")
    assert (paper.num_heads, paper.num_anchors, paper.num_modes, paper.road_blocks) == (5, 64, 6, 5)
    assert PredictorConfig.preset("small").features.num_road_segments == 64
    assert PredictorConfig.preset("small-mcg5").decoder_blocks == 5
    assert PredictorConfig.preset("small", horizon=50).horizon == 50
    with pytest.raises(KeyError, match="small"):
        PredictorConfig.preset("nope")
    with pytest.raises(ValueError, match="trajectory"):
        PredictorConfig(trajectory="spline")
    assert PredictorConfig.from_dict(paper.to_dict()) == paper


def test_control_decoder_integrates_known_controls_exactly():
    h, dt = 20, 0.1
    # constant acceleration, no turning: x = v0 t + a t^2 / 2 exactly (midpoint speed is exact for linear v)
    accel = torch.full((1, h), 1.5, dtype=torch.float64)
    x, y, th = integrate_controls(accel, torch.zeros_like(accel), torch.tensor([4.0], dtype=torch.float64),
                                  torch.tensor([4.5], dtype=torch.float64), dt)
    t = torch.arange(1, h + 1, dtype=torch.float64) * dt
    torch.testing.assert_close(x[0], 4.0 * t + 0.75 * t**2)
    assert torch.all(y == 0) and torch.all(th == 0)
    # general controls against a step-by-step loop of Algorithm 1 (rear axle, midpoint speed and heading, cap);
    # the random accelerations brake the slow vehicles to a stop, which must hold them there (no reversing)
    g = torch.Generator().manual_seed(0)
    a = torch.randn(3, h, generator=g, dtype=torch.float64)
    w = torch.randn(3, h, generator=g, dtype=torch.float64)
    v0 = torch.tensor([0.0, 5.0, 12.0], dtype=torch.float64)
    length = torch.tensor([0.5, 4.5, 12.0], dtype=torch.float64)
    x, y, th = integrate_controls(a, w, v0, length, dt)
    for i in range(3):
        wb = float(wheelbase_from_length(length[i]))
        kmax = math.tan(MAX_STEER) / wb
        v, theta = float(v0[i]), 0.0
        rx, ry = -wb / 2, 0.0
        for k in range(h):
            v_next = max(v + float(a[i, k]) * dt, 0.0)  # forward only
            v_mid = 0.5 * (v + v_next)
            omega = max(min(float(w[i, k]), kmax * abs(v_mid)), -kmax * abs(v_mid))
            theta_next = theta + omega * dt
            theta_mid = 0.5 * (theta + theta_next)
            rx += v_mid * math.cos(theta_mid) * dt
            ry += v_mid * math.sin(theta_mid) * dt
            v, theta = v_next, theta_next
            assert abs(float(x[i, k]) - (rx + wb / 2 * math.cos(theta))) < 1e-9
            assert abs(float(y[i, k]) - (ry + wb / 2 * math.sin(theta))) < 1e-9
            assert abs(float(th[i, k]) - theta) < 1e-9


def test_curvature_cap_limits_turning():
    h = 10
    x, y, th = integrate_controls(torch.zeros(1, h), torch.full((1, h), 10.0), torch.tensor([10.0]),
                                  torch.tensor([4.5]), 0.1)
    kmax = math.tan(MAX_STEER) / float(wheelbase_from_length(torch.tensor(4.5)))
    torch.testing.assert_close(th[0, -1], torch.tensor(kmax * 10.0 * 0.1 * h))


def test_poly_decoder_starts_at_origin_and_is_polynomial():
    cfg = PredictorConfig.preset("small-traj-poly", **TINY)
    model = MultiPathPP(cfg)
    params = torch.randn(2, 1, 3, model.trajectory.num_params)
    out = model.trajectory(params, torch.zeros(2), torch.full((2,), 4.0))
    assert out["means"].shape == (2, 1, 3, cfg.horizon, 2)
    d = cfg.poly_degree
    # (d+1)-th finite differences of a degree-d polynomial vanish
    diffs = torch.diff(out["means"][..., 0], n=d + 1, dim=-1)
    assert diffs.abs().max() < 1e-2 * out["means"].abs().max().clamp(min=1)


def _adversarial_loss(means, targets, valid, sigma_raw=0.0):
    b, e, l, h = means.shape[:4]
    sx = torch.full((b, e, l, h), 0.05).requires_grad_(True)
    rho = torch.full((b, e, l, h), 0.95).requires_grad_(True)
    logp = torch.log_softmax(torch.randn(b, e, l), -1).requires_grad_(True)
    means = means.clone().requires_grad_(True)
    out = mixture_loss(means, sx, sx, rho, logp, targets, valid)
    out["loss"].backward()
    return out, [means.grad, sx.grad, rho.grad, logp.grad]


def test_loss_gradients_finite_on_adversarial_inputs():
    b, e, l, h = 3, 2, 4, 6
    means = torch.randn(b, e, l, h, 2)
    # huge coordinates, NaN in invalid steps, and one row with no valid future at all
    targets = torch.full((b, h, 2), 1e9)
    targets[1, 3:] = float("nan")
    valid = torch.ones(b, h, dtype=torch.bool)
    valid[1, 3:] = False
    valid[2] = False
    out, grads = _adversarial_loss(means, targets, valid)
    assert torch.isfinite(out["loss"])
    assert all(torch.isfinite(g).all() for g in grads)
    # all-invalid futures everywhere: loss zero, gradients zero (not NaN)
    out, grads = _adversarial_loss(means, torch.zeros(b, h, 2), torch.zeros(b, h, dtype=torch.bool))
    assert float(out["loss"]) == 0.0 and all(torch.isfinite(g).all() for g in grads)


def test_model_loss_finite_on_adversarial_scene():
    # zero-length road segments, huge global coordinates, all-invalid futures, nonzero frame heading
    torch.manual_seed(0)
    cfg = PredictorConfig.preset("small", **TINY)
    sc = _scenes(1)[0]
    q = sc.num_map_points
    sc = sc.replace(points=np.zeros((q, 3)) + 3.0, origin=np.array([1e7, -1e7]), frame_heading=2.0,
                    xy=sc.xy + 5e4)
    agents = [np.arange(4)]
    batch = build_features([sc], agents, None, cfg.features)
    targets, valid = future_targets([sc], agents, None, cfg.horizon)
    valid[:] = False
    model = MultiPathPP(cfg)
    model.fit_normalization([batch])
    model.train()
    for tgt, val in ((targets, valid), (targets * 1e4, ~valid)):
        model.zero_grad()
        out = model(batch)
        loss = model.loss(out, tgt, val)["loss"]
        loss.backward()
        assert torch.isfinite(loss)
        assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_bootstrap_masks_heads_in_training_only():
    torch.manual_seed(0)
    cfg = PredictorConfig.preset("small", **TINY)
    model = MultiPathPP(cfg)
    mask = model.bootstrap_mask(10_000)
    assert mask.shape == (10_000, cfg.num_heads) and abs(mask.float().mean() - 0.5) < 0.02
    assert MultiPathPP(PredictorConfig.preset("small-e1-l6", **TINY)).bootstrap_mask(5) is None
    batch, targets, valid, _ = _batch(cfg)
    model.eval()
    out = model(batch, aggregate=False)
    a = model.loss(out, targets, valid)["loss"]
    b = model.loss(out, targets, valid)["loss"]
    assert torch.equal(a, b)  # eval: no random mask
    zero = model.loss(out, targets, valid, head_mask=torch.zeros(7, cfg.num_heads, dtype=torch.bool))
    assert float(zero["loss"]) == 0.0


def test_fit_normalization_standardises_inputs():
    cfg = PredictorConfig.preset("small", **TINY)
    model = MultiPathPP(cfg)
    batch, *_ = _batch(cfg)
    stats = model.fit_normalization([batch])
    assert bool(model.normalization_fitted)
    nb = model.normalize(batch)
    hist = nb["history"][batch["history_valid"]]
    torch.testing.assert_close(hist[:, :2].mean(0), torch.zeros(2), atol=1e-4, rtol=0)
    assert torch.all(stats["history_std"][8:] == 1) and torch.all(stats["history_mean"][8:] == 0)
    assert (nb["road"][~batch["road_mask"]] == 0).all()


def test_inputs_are_clipped_to_their_training_range_in_both_paths():
    """A column that never varied in training (every vehicle 5 x 2 m in highway-env logs) cannot move the forecast;
    values beyond a column's training range act like its edge. The plain and the fused path agree."""
    torch.manual_seed(0)
    cfg = PredictorConfig.preset("small", **TINY)
    model = MultiPathPP(cfg).eval()
    batch, *_ = _batch(cfg)
    batch["history"][..., 6:8] = torch.tensor([5.0, 2.0])  # a constant size in training
    stats = model.fit_normalization([batch])
    assert torch.equal(stats["history_low"][6:8], torch.tensor([5.0, 2.0]))
    assert torch.equal(stats["history_high"][6:8], torch.tensor([5.0, 2.0]))
    assert torch.all(stats["road_low"] <= stats["road_high"])
    bigger = {k: v.clone() for k, v in batch.items()}
    bigger["history"][..., 6:8] = torch.tensor([12.0, 2.6])  # a bus: outside the training range
    beyond = {k: v.clone() for k, v in batch.items()}
    beyond["road"][..., 5] = stats["road_high"][5] + 40.0  # a 40 m longer road segment than any in training
    edge = {k: v.clone() for k, v in batch.items()}
    edge["road"][..., 5] = stats["road_high"][5]
    from mpp_env.predictor.fused import FastPredictor

    fast = FastPredictor(model)
    for forward in (model, fast):  # the modules; the fused path
        with torch.no_grad():
            ref, bus = forward(batch).means, forward(bigger).means
            far, at_edge = forward(beyond).means, forward(edge).means
        torch.testing.assert_close(bus, ref, rtol=0, atol=0)
        torch.testing.assert_close(far, at_edge, rtol=0, atol=0)
    with torch.no_grad():
        assert fast.fused() is not None


def test_checkpoints_without_input_ranges_load_unbounded(tmp_path):
    cfg = PredictorConfig.preset("small", **TINY)
    model = MultiPathPP(cfg)
    batch, *_ = _batch(cfg)
    stats = model.fit_normalization([batch])
    old = {k: v for k, v in stats.items() if k.endswith(("_mean", "_std"))}  # as written before the ranges
    path = model.save(tmp_path / "old.pt", normalization=old)
    state = torch.load(path, weights_only=True)
    state["state_dict"] = {k: v for k, v in state["state_dict"].items() if not k.endswith(("_low", "_high"))}
    torch.save(state, path)
    loaded = MultiPathPP.from_pretrained(path)
    assert torch.isinf(loaded.norm_history_low).all() and torch.isinf(loaded.norm_road_high).all()
    torch.testing.assert_close(loaded.norm_history_std, stats["history_std"])
    refit = loaded.fit_input_ranges([batch])
    torch.testing.assert_close(refit["history_low"], stats["history_low"])
    torch.testing.assert_close(refit["history_mean"], stats["history_mean"])


def test_save_load_round_trip_weights_only(tmp_path):
    torch.manual_seed(0)
    cfg = PredictorConfig.preset("small-kmeans-anchors", **TINY)
    model = MultiPathPP(cfg)
    batch, targets, valid, _ = _batch(cfg)
    model.set_anchor_trajectories(kmeans_anchors(targets, valid, cfg.num_anchors))
    stats = model.fit_normalization([batch])
    path = model.save(tmp_path / "m.pt", normalization=stats, steps=3)
    raw = torch.load(path, weights_only=True)
    assert raw["config"]["name"] == "small-kmeans-anchors" and raw["metadata"] == {"steps": 3}
    loaded = MultiPathPP.from_pretrained(path)
    assert loaded.cfg == cfg and not loaded.training
    model.eval()
    with torch.inference_mode():
        a, b = model(batch), loaded(batch)
    torch.testing.assert_close(a.means, b.means)
    torch.testing.assert_close(a.log_probs, b.log_probs)
    with pytest.raises(FileNotFoundError):
        MultiPathPP.from_pretrained(tmp_path / "missing.pt")
    torch.save({"format": "other"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="bad.pt"):
        MultiPathPP.from_pretrained(tmp_path / "bad.pt")


def test_cached_road_encoding_reproduces_the_full_forward():
    torch.manual_seed(0)
    cfg = PredictorConfig.preset("small", **TINY)
    model = MultiPathPP(cfg).eval()
    scenes = _scenes()
    agents = [np.arange(4), np.arange(3)]
    full = build_features(scenes, agents, None, cfg.features)
    no_road = build_features(scenes, agents, None, cfg.features, road=False)
    cache = RoadEncodingCache(refresh_interval=5)
    keys = [(scenes[s].scenario_id, a) for s, a in zip(full["scene_index"].tolist(), full["agent_index"].tolist())]
    with torch.inference_mode():
        out = model(full)
        assert cache.get(keys, [10] * 7) is None
        cache.put(keys, [10] * 7, out.road_encoding)
        enc = cache.get(keys, [14] * 7)
        assert enc is not None and cache.get(keys, [15] * 7) is None
        cached = model(no_road, road_encoding=enc)
    torch.testing.assert_close(cached.means, out.means)


def test_transform_output_round_trip_and_rotation():
    g = torch.Generator().manual_seed(0)
    b, m, h = 3, 2, 4
    sx = torch.rand(b, m, h, generator=g) + 0.5
    out = PredictorOutput(embedding=torch.zeros(b, 1), means=torch.randn(b, m, h, 2, generator=g), sigma_x=sx,
                          sigma_y=sx * 2, rho=torch.full((b, m, h), 0.3), log_probs=torch.zeros(b, m),
                          headings=torch.zeros(b, m, h))
    src = torch.tensor([[1e6, 2e6, 0.5], [0.0, 0.0, 0.0], [5.0, 5.0, -3.0]], dtype=torch.float64)
    dst = torch.tensor([[1e6 + 3, 2e6 - 1, -1.0], [1.0, 0.0, math.pi / 2], [0.0, 0.0, 0.0]], dtype=torch.float64)
    there = out.to_frame(src, dst)
    back = transform_output(there, dst, src)
    torch.testing.assert_close(back.means, out.means, atol=1e-4, rtol=0)
    torch.testing.assert_close(back.covariances, out.covariances, atol=1e-5, rtol=1e-4)
    # row 1: a point at (1, 0) in the identity frame is at (0, 0) seen from (1, 0) heading +y
    p = out.means[1, 0, 0]
    torch.testing.assert_close(there.means[1, 0, 0], torch.stack([p[1], -(p[0] - 1)]), atol=1e-5, rtol=0)
    torch.testing.assert_close(there.headings[1], torch.full((m, h), -math.pi / 2))
    glob = out.to_global(src)
    assert glob.means.dtype == torch.float64
    assert abs(float(glob.means[0, 0, 0, 0]) - 1e6) < 10


def test_forward_batch_from_random_scenarios_uses_tracks_to_predict():
    torch.manual_seed(0)
    cfg = PredictorConfig.preset("small", **TINY)
    scenes = [random_scenario(i, num_tracks=12, num_steps=30, num_map_points=400, num_polylines=10) for i in range(3)]
    agents = [sc.tracks_to_predict[sc.valid[sc.tracks_to_predict, sc.current_index]] for sc in scenes]
    batch = build_features(scenes, agents, None, cfg.features)
    targets, valid = future_targets(scenes, agents, None, cfg.horizon)
    model = MultiPathPP(cfg)
    model.fit_normalization([batch])
    opt = torch.optim.Adam(model.parameters(), 3e-3)
    all_heads = torch.ones(targets.shape[0], cfg.num_heads, dtype=torch.bool)

    def eval_loss() -> float:
        model.eval()
        with torch.no_grad():
            return float(model.loss(model(batch, aggregate=False), targets, valid, head_mask=all_heads)["loss"])

    before = eval_loss()
    for _ in range(10):
        model.train()
        opt.zero_grad()
        model.loss(model(batch), targets, valid)["loss"].backward()
        opt.step()
    assert eval_loss() < before  # it learns
