"""MultiPath++ behaviour predictor (Varadarajan et al. 2021), pure PyTorch + numpy.

    from mpp_env.predictor import MultiPathPP, PredictorConfig, PredictorOutput
    from mpp_env.predictor.features import build_features, future_targets
    cfg = PredictorConfig.preset("small")
    batch = build_features(scenarios, agents, steps, cfg.features)
    out = MultiPathPP(cfg)(batch)            # or MultiPathPP.from_pretrained("default")
"""

from mpp_env.predictor.config import FeatureConfig, PredictorConfig
from mpp_env.predictor.model import CHECKPOINT_DIR, MultiPathPP, RoadEncodingCache
from mpp_env.predictor.output import PredictorOutput, transform_output

__all__ = [
    "CHECKPOINT_DIR",
    "FeatureConfig",
    "MultiPathPP",
    "PredictorConfig",
    "PredictorOutput",
    "RoadEncodingCache",
    "transform_output",
]
