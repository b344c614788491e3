"""MultiPath++ behaviour predictor (Varadarajan et al. 2021): PyTorch modules, numpy features, and two numba
kernels (the closest road segments, the mixture aggregation).

    from mpp_env.predictor import FastPredictor, MultiPathPP, PredictorConfig, PredictorOutput
    from mpp_env.predictor.features import build_features, future_targets
    cfg = PredictorConfig.preset("small")
    batch = build_features(scenarios, agents, steps, cfg.features)
    model = MultiPathPP(cfg)                 # or MultiPathPP.from_pretrained("default")
    out = model(batch)                       # the modules (training, gradients)
    out = FastPredictor(model)(batch)        # the fused inference path: the same forecasts, faster
"""

from mpp_env.predictor.config import FeatureConfig, PredictorConfig
from mpp_env.predictor.fused import FastPredictor
from mpp_env.predictor.model import CHECKPOINT_DIR, MultiPathPP, RoadEncodingCache
from mpp_env.predictor.output import PredictorOutput, transform_output

__all__ = [
    "CHECKPOINT_DIR",
    "FastPredictor",
    "FeatureConfig",
    "MultiPathPP",
    "PredictorConfig",
    "PredictorOutput",
    "RoadEncodingCache",
    "transform_output",
]
