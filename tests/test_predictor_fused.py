"""The fused inference path (mpp_env/predictor/fused.py) against the modules it replaces with gradients off."""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest
import torch

from mpp_env.data.random_scenario import random_scenario
from mpp_env.predictor import MultiPathPP, PredictorConfig
from mpp_env.predictor.decoder import kmeans_anchors
from mpp_env.predictor.features import RoadCache, build_features, future_targets
from mpp_env.predictor.fused import FastPredictor, FusedPredictor

FIELDS = ("embedding", "road_encoding", "raw_means", "raw_sigma_x", "raw_sigma_y", "raw_rho", "raw_log_probs",
          "raw_headings", "means", "sigma_x", "sigma_y", "rho", "log_probs", "headings")


def _scenes():
    """Scenes covering the masked paths: sparse maps (fewer segments than P, far segments), fewer tracks than K,
    late-appearing tracks (invalid history steps), a scene without an sdc."""
    scenes, agents = [], []
    for seed, tracks, points in ((0, 30, 3000), (1, 6, 40), (2, 12, 400), (3, 20, 2000)):
        sc = random_scenario(seed, num_tracks=tracks, num_steps=40, num_map_points=points,
                             num_polylines=max(points // 50, 2))
        scenes.append(sc.replace(sdc_index=-1) if seed == 2 else sc)
        agents.append(np.flatnonzero(sc.valid[:, sc.current_index])[:6])
    return scenes, agents


def _model(name: str, **overrides) -> tuple[MultiPathPP, dict[str, torch.Tensor]]:
    torch.manual_seed(0)
    cfg = PredictorConfig.preset(name, **overrides)
    model = MultiPathPP(cfg)
    scenes, agents = _scenes()
    batch = build_features(scenes, agents, None, cfg.features, cache=RoadCache())
    if cfg.anchor_kind == "kmeans":
        targets, _ = future_targets(scenes, agents, None, cfg.horizon)
        model.set_anchor_trajectories(kmeans_anchors(targets, None, cfg.num_anchors))
    model.fit_normalization([batch])
    return model.eval(), batch


def _module_path(model: MultiPathPP, batch: dict[str, torch.Tensor], **kwargs):
    """The forward pass through the modules (the model itself, gradients on)."""
    with torch.enable_grad():
        assert FastPredictor(model).fused() is None
        return model(batch, **kwargs).detach()


@pytest.mark.parametrize("name", ["small", "small-mcg1", "small-mcg5", "small-kmeans-anchors", "small-e1-l6",
                                  "small-e5-l64", "small-traj-raw"])
def test_fused_forward_matches_the_modules(name, one_torch_thread):
    model, batch = _model(name)
    assert FusedPredictor.supports(model.cfg)
    want = _module_path(model, batch)
    fast = FastPredictor(model)
    with torch.inference_mode():
        assert fast.fused() is not None
        got = fast(batch)
        cached = fast(batch, road_encoding=want.road_encoding)
        road = fast.road_encodings(batch)
        plain = model(batch)  # the model alone never takes the fused path: its modules, gradients off
    torch.testing.assert_close(plain.means, want.means, atol=1e-5, rtol=1e-5)
    for field in FIELDS:
        a, b = getattr(got, field), getattr(want, field)
        if b is None:
            assert a is None, field
            continue
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6, msg=field)
        torch.testing.assert_close(getattr(cached, field), b, atol=1e-6, rtol=1e-6, msg=field)
    torch.testing.assert_close(road, want.road_encoding, atol=1e-6, rtol=1e-6)


def test_fused_path_follows_weight_changes(one_torch_thread):
    model, batch = _model("small")
    fast = FastPredictor(model)
    with torch.no_grad():
        first = fast.fused()
        assert fast.fused() is first  # cached while the weights stay
        before = fast(batch).embedding.clone()
        model.road_encoder.segment_in[0].weight.mul_(1.5)  # an in-place update (as an optimiser step)
        model.norm_road_std.mul_(2.0)
        assert fast.fused() is not first
        after = fast(batch).embedding
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, _module_path(model, batch).embedding, atol=1e-6, rtol=1e-6)


def test_gradients_still_flow_through_the_modules():
    model, batch = _model("small")
    model.train()
    out = model(batch, aggregate=False)
    out.raw_means.sum().backward()
    assert model.road_encoder.segment_in[0].weight.grad is not None
    assert model.history_encoder.state_lstm.weight_ih_l0.grad is not None


@pytest.mark.parametrize("name, overrides", [("paper", {}), ("small-transformer", {}), ("small-deepset", {}),
                                             ("small", {"pool": "mean"}), ("small", {"mlp_layers": 1})])
def test_unsupported_configs_use_the_modules(name, overrides):
    cfg = PredictorConfig.preset(name, **overrides)
    assert not FusedPredictor.supports(cfg)
    with torch.no_grad():
        assert FastPredictor(MultiPathPP(cfg)).fused() is None


def test_fully_masked_sets_pool_to_zero(one_torch_thread):
    """Rows without any neighbour or road segment: the fused pooling gives what the modules give (zeros pooled)."""
    model, batch = _model("small")
    batch = dict(batch)
    batch["neighbors_mask"] = batch["neighbors_mask"].clone()
    batch["neighbors_mask"][:3] = False
    batch["road_mask"] = batch["road_mask"].clone()
    batch["road_mask"][2:5] = False
    batch["road_mask"][5, 1:] = False
    want = _module_path(model, batch)
    with torch.inference_mode():
        got = FastPredictor(model)(batch)
    torch.testing.assert_close(got.embedding, want.embedding, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(got.means, want.means, atol=1e-5, rtol=1e-5)


def test_road_features_alone_equal_those_of_build_features(one_torch_thread):
    """build_road_features (the Forecaster's road refresh) gives build_features' road entries, also for subsets
    of rows and scenes without rows; model.road_encodings on them gives forward's road encodings."""
    from mpp_env.predictor.features import build_road_features

    model, _ = _model("small")
    scenes, agents = _scenes()
    cfg = model.cfg.features
    for subset in (agents, [a[::2] for a in agents[:2]] + [agents[2][:0], agents[3][1:]]):
        full = build_features(scenes, subset, None, cfg, cache=RoadCache())
        road = build_road_features(scenes, subset, None, cfg, cache=RoadCache())
        assert set(road) == {"road", "road_mask"}
        assert torch.equal(road["road"], full["road"]) and torch.equal(road["road_mask"], full["road_mask"])
        with torch.inference_mode():
            sub = {k: full[k] for k in ("history", "history_diff", "history_valid")} | road
            fast = FastPredictor(model)
            torch.testing.assert_close(fast.road_encodings(sub), fast(full).road_encoding, atol=0, rtol=0)


def test_fused_path_after_copies_and_dtype_changes(one_torch_thread):
    import copy
    import pickle

    model, batch = _model("small")
    fast = FastPredictor(model)
    with torch.no_grad():
        fast.fused()
    twin = copy.deepcopy(fast)
    assert twin._fused is None and twin.model is not model  # copies rebuild it from their own weights
    assert pickle.loads(pickle.dumps(fast))._fused is None
    before = model.weights_version()
    model.double()  # moved tensors: rebuilt in float64
    assert model.weights_version() != before
    model.load_state_dict(model.state_dict())
    loaded = model.weights_version()
    assert loaded != before and model.weights_version() == loaded
    batch64 = {k: v.double() if v.is_floating_point() and k != "pose" else v for k, v in batch.items()}
    want = _module_path(model, batch64)
    with torch.inference_mode():
        got = fast(batch64)
        assert fast.fused().decoder[0][0].dtype == torch.float64
    torch.testing.assert_close(got.embedding, want.embedding, atol=1e-9, rtol=1e-9)
    with torch.inference_mode():
        torch.testing.assert_close(twin(batch).embedding, want.embedding.float(), atol=1e-5, rtol=1e-5)
    assert fast.cfg is model.cfg and fast.road_encoder is model.road_encoder  # the model's other attributes


def test_the_model_does_not_know_its_fast_path():
    """One way: fused.py reads the model; model.py imports nothing of it."""
    import ast
    from pathlib import Path

    import mpp_env.predictor.model as model_module

    tree = ast.parse(Path(model_module.__file__).read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert "mpp_env.predictor.fused" not in imported
    assert not hasattr(MultiPathPP, "fused")


def test_normalisation_kernel_is_the_torch_formula_bit_for_bit(one_torch_thread):
    """fused_kernels.normalise_rows (the fused path's float32 normalisation) against MultiPathPP.normalize's torch
    formula on every input of a batch, with values beyond the clip range and invalid rows: equal bit for bit."""
    model, batch = _model("small")
    batch = dict(batch)
    gen = torch.Generator().manual_seed(0)
    for name in ("history", "neighbors", "road"):  # push some entries past the statistics' clip range
        x = batch[name].clone()
        x.view(-1)[torch.randint(0, x.numel(), (x.numel() // 7,), generator=gen)] *= 1e4
        batch[name] = x
    assert not bool(batch["neighbors_valid"].all()) and not bool(batch["road_mask"].all())  # invalid rows too
    fused = FusedPredictor.from_model(model)
    assert set(fused._norm_arrays) == {"history", "history_diff", "neighbors", "av", "road"}
    with torch.inference_mode():
        plain = model.normalize(batch)
        for name, valid in (("history", "history_valid"), ("history_diff", "history_valid"),
                            ("neighbors", "neighbors_valid"), ("av", "av_valid"), ("road", "road_mask")):
            got = fused._normalised(batch, name, valid)
            assert got.shape == plain[name].shape and got.dtype == torch.float32
            assert torch.equal(got, plain[name]), name


def test_padded_decoder_output_layer_gives_the_unpadded_columns(one_torch_thread):
    """The fused decoder's output layer is padded with zero rows to a multiple of 8 outputs (a faster GEMM): its
    parameters and logits equal, bit for bit, those of the unpadded layer."""
    from torch.nn import functional as F

    for name in ("small", "small-e5-l64", "small-traj-raw"):
        model, batch = _model(name)
        fused = FusedPredictor.from_model(model)
        with torch.inference_mode():
            embedding, _ = fused.encode(batch)
            params, logits = fused.decode(embedding)
            outs = []
            for (anchors, element, context, w1, b1, _, _), out in zip(fused.decoder, model.decoder.outs):
                s_sum = (element * context(embedding).unsqueeze(1)).add_(anchors)
                outs.append(F.linear(F.linear(s_sum, w1, b1).relu_(), out[2].weight, out[2].bias))
            raw = torch.stack(outs, 1)
        assert fused.decoder[0][5].shape[0] % 8 == 0 and fused.decoder_outputs == raw.shape[-1]
        assert torch.equal(params, raw[..., :-1]) and torch.equal(logits, raw[..., -1]), name


def _padded_interaction(fused, batch, state):
    """The interaction encoding over every neighbour slot, masked ones filled (the fused path before compaction)."""
    from torch.nn import functional as F

    from mpp_env.predictor.fused import _last_hidden

    inter = fused.interaction
    first, second = inter.neighbor_in[0], inter.neighbor_in[2]
    mean, std, low, high = fused.norm["neighbors"]
    x = torch.clamp(batch["neighbors"], low, high)
    nb = x.sub_(mean).div_(std).mul_(batch["neighbors_valid"].unsqueeze(-1).to(x.dtype))
    b, k, t, f = nb.shape
    elems = F.linear(F.linear(nb.view(b, k, t * f), first.weight, first.bias).relu_(), second.weight, second.bias)
    context = torch.cat([state, _last_hidden(inter.av_lstm, fused._normalised(batch, "av", "av_valid"))], -1)
    return fused.interaction_set(elems, batch["neighbors_mask"], context)


@pytest.mark.parametrize("name", ["small", "small-mcg5"])
def test_interaction_on_valid_neighbours_only_equals_the_padded_sets(name, one_torch_thread):
    """The fused interaction encoder runs the neighbour MLP and its set function's element work on the valid
    neighbour slots only (FusedPredictor.interaction_encoding, _PooledMCG.compact): the encoding equals, bit for
    bit, that over every slot with masked ones filled, also with rows without neighbours and masks that are not
    a prefix; below 4 valid slots it takes the padded path."""
    model, batch = _model(name)
    fused = FusedPredictor.from_model(model)
    gen = torch.Generator().manual_seed(1)
    variants = [batch["neighbors_mask"]]
    holes = batch["neighbors_mask"] & (torch.rand(batch["neighbors_mask"].shape, generator=gen) > 0.4)
    holes[:2] = False  # rows without any neighbour
    variants.append(holes)
    few = torch.zeros_like(holes)
    few[3, :2] = True  # 2 valid slots: the padded path
    variants.append(few)
    with torch.inference_mode():
        state = fused.state(batch)
        for mask in variants:
            b = dict(batch, neighbors_mask=mask)
            assert 0 < int(mask.sum()) < mask.numel()
            got = fused.interaction_encoding(b, state)
            want = _padded_interaction(fused, b, state)
            assert torch.equal(got, want)
