"""MultiPath++ behaviour predictor (Varadarajan et al. 2021): PyTorch modules, numpy features, and two numba
kernels (the closest road segments, the mixture aggregation).

    from mpp_env.predictor import FastPredictor, MultiPathPP, PredictorConfig, PredictorOutput
    from mpp_env.predictor.features import build_features, future_targets
    cfg = PredictorConfig.preset("small-e1-l6")   # DEFAULT_PRESET: what ships
    batch = build_features(scenarios, agents, steps, cfg.features)
    model = MultiPathPP(cfg)                 # or MultiPathPP.from_pretrained("default")
    out = model(batch)                       # the modules (training, gradients)
    out = FastPredictor(model)(batch)        # the fused inference path: the same forecasts, faster
"""

from __future__ import annotations

from mpp_env.lazy_exports import lazy_exports

# Public name -> the submodule that defines it. Loaded on first use (PEP 562), so that importing a torch-free
# submodule (road_kernels, config, road_index: what the env's numba kernels and the demo's kernel-compiling helper
# need) does not import torch through model.py / fused.py.
_EXPORTS = {
    "CHECKPOINT_DIR": "model",
    "FastPredictor": "fused",
    "FeatureConfig": "config",
    "MultiPathPP": "model",
    "PredictorConfig": "config",
    "PredictorOutput": "output",
    "RoadEncodingCache": "model",
    "transform_output": "output",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
