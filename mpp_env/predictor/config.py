"""Configuration dataclasses of the MultiPath++ predictor: features, architecture, named presets.

A config round-trips through `to_dict`/`from_dict` (plain JSON types) so checkpoints can carry it
and load with `torch.load(weights_only=True)`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

SET_FUNCTIONS = ("mcg", "maxpool", "deepset", "transformer")
TRAJECTORY_KINDS = ("raw", "heading", "control", "poly")
ANCHOR_KINDS = ("learned", "kmeans")
AGGREGATIONS = ("em", "topk", "none")


@dataclass(frozen=True)
class FeatureConfig:
    """What `build_features` extracts: history length, neighbour count, road segment count."""

    history_steps: int = 10  # H: H+1 states per history, the last at the prediction step
    num_neighbors: int = 16  # K nearest other agents (valid at the step), excluding the agent itself
    num_road_segments: int = 128  # P closest road segments
    neighbor_radius: float = 100.0  # metres; farther agents are masked out
    road_radius: float = 200.0  # metres; farther segments are masked out
    include_av: bool = True  # the sdc's history as its own input

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FeatureConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


@dataclass(frozen=True)
class PredictorConfig:
    """Architecture of MultiPathPP; `preset(name)` gives the paper, small and ablation variants."""

    name: str = "small"
    features: FeatureConfig = field(default_factory=FeatureConfig)
    horizon: int = 80  # future steps predicted
    dt: float = 0.1  # seconds between future steps (control/poly representations use it)
    width: int = 64  # hidden width of every MLP/MCG
    lstm_width: int = 64
    history_blocks: int = 3  # MCG blocks over the history points
    neighbor_blocks: int = 3
    road_blocks: int = 3
    decoder_blocks: int = 3
    mlp_layers: int = 1  # hidden layers inside each CG block's MLPs
    layer_norm: bool = True  # LayerNorm inside MLP hidden layers
    neighbor_encoder: str = "lstm"  # "lstm" (the paper) or "mlp" over the flattened history (faster on CPU)
    pool: str = "max"  # CG pooling: "max" or "mean"
    set_function: str = "mcg"  # "mcg" | "maxpool" | "deepset" | "transformer"
    use_history_mcg: bool = True
    use_neighbors: bool = True
    use_road: bool = True
    num_heads: int = 5  # E ensemble heads
    num_anchors: int = 64  # L anchors per head
    num_modes: int = 6  # M modes after aggregation
    anchor_kind: str = "learned"  # "learned" embeddings or fixed "kmeans" trajectories
    trajectory: str = "raw"  # "raw" | "heading" | "control" | "poly"
    poly_degree: int = 5
    position_scale: float = 10.0  # raw/heading outputs are in units of this many metres
    aggregation: str = "em"  # "em" (greedy coverage + EM) | "topk" | "none"
    aggregation_tau: float = 2.0  # metres (coverage radius of the greedy selection)
    aggregation_em_iters: int = 5
    bootstrap_prob: float = 0.5  # probability that an example updates a head in training
    min_sigma: float = 0.05  # metres; lower bound of the predicted standard deviations
    max_rho: float = 0.95
    classification_weight: float = 1.0
    aggregate_loss_weight: float = 0.0  # optional NLL on the aggregated mixture (aggregation as last layer)

    def __post_init__(self) -> None:
        if isinstance(self.features, dict):
            object.__setattr__(self, "features", FeatureConfig.from_dict(self.features))
        checks = {
            "set_function": SET_FUNCTIONS,
            "trajectory": TRAJECTORY_KINDS,
            "anchor_kind": ANCHOR_KINDS,
            "aggregation": AGGREGATIONS,
            "pool": ("max", "mean"),
            "neighbor_encoder": ("lstm", "mlp"),
        }
        for name, allowed in checks.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"PredictorConfig.{name} = {getattr(self, name)!r}, expected one of {allowed}")
        for name in ("horizon", "width", "num_heads", "num_anchors", "num_modes"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"PredictorConfig.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def num_raw_modes(self) -> int:
        return self.num_heads * self.num_anchors

    @property
    def num_output_modes(self) -> int:
        """Modes in PredictorOutput.means: M, or E*L without aggregation, never more than E*L."""
        if self.aggregation == "none":
            return self.num_raw_modes
        return min(self.num_modes, self.num_raw_modes)

    def replace(self, **changes: Any) -> PredictorConfig:
        if "features" in changes and isinstance(changes["features"], dict):
            changes["features"] = dataclasses.replace(self.features, **changes["features"])
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["features"] = self.features.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PredictorConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        d = {k: v for k, v in d.items() if k in known}
        d["features"] = FeatureConfig.from_dict(d.get("features", {}))
        return cls(**d)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> PredictorConfig:
        """A named config ("paper", "small", "small-<ablation>"), with keyword overrides."""
        if name not in PRESETS:
            raise KeyError(f"unknown predictor preset {name!r}; known: {sorted(PRESETS)}")
        return PRESETS[name]().replace(name=name, **overrides)

    @staticmethod
    def presets() -> list[str]:
        return sorted(PRESETS)


def _paper() -> PredictorConfig:
    # The paper's widths and depths: 5-block MCGs, E=5 heads of L=64 anchors, M=6 after aggregation.
    return PredictorConfig(
        name="paper",
        features=FeatureConfig(history_steps=10, num_neighbors=32, num_road_segments=128),
        horizon=80,
        width=256,
        lstm_width=64,
        history_blocks=5,
        neighbor_blocks=5,
        road_blocks=5,
        decoder_blocks=5,
        mlp_layers=1,
        num_heads=5,
        num_anchors=64,
        num_modes=6,
    )


def _small() -> PredictorConfig:
    # Tuned for CPU throughput at 16 scenes x 8 agents on 2 cores (benchmarks/predictor_throughput.py): one
    # MLP over each neighbour's history instead of B*K LSTM runs, single-Linear MLPs without LayerNorm,
    # 1-2 block MCGs, 2 heads x 12 anchors aggregated to 6 with 1 EM iteration (each costs ~4 ms per 128 agents;
    # on the embedded default with the checkpoint shipped then, 1 vs 2 iterations: minFDE6 1.2035 vs 1.2021,
    # minADE6 0.4644 vs 0.4626, mAP 0.236 vs 0.199). Kinematic controls: they start from constant speed and learned
    # far faster than raw positions. What ships is DEFAULT_PRESET (below), this with one head of 6 anchors.
    return PredictorConfig(
        name="small",
        trajectory="control",
        features=FeatureConfig(history_steps=10, num_neighbors=16, num_road_segments=64),
        horizon=30,
        width=64,
        lstm_width=32,
        history_blocks=1,
        neighbor_blocks=2,
        road_blocks=2,
        decoder_blocks=1,
        mlp_layers=0,
        layer_norm=False,
        neighbor_encoder="mlp",
        num_heads=2,
        num_anchors=12,
        num_modes=6,
        aggregation_em_iters=1,
    )


def _ablation(**changes: Any) -> Any:
    return lambda: _small().replace(**changes)


PRESETS = {
    "paper": _paper,
    "small": _small,
    "small-mcg1": _ablation(history_blocks=1, neighbor_blocks=1, road_blocks=1, decoder_blocks=1),
    "small-mcg5": _ablation(history_blocks=5, neighbor_blocks=5, road_blocks=5, decoder_blocks=5),
    "small-maxpool": _ablation(set_function="maxpool"),
    "small-deepset": _ablation(set_function="deepset"),
    "small-deepset-mean": _ablation(set_function="deepset", pool="mean"),  # is the element count DeepSet's edge?
    "small-transformer": _ablation(set_function="transformer"),
    "small-kmeans-anchors": _ablation(anchor_kind="kmeans"),
    # k-means anchors with per-step offsets, as MultiPath regresses them: compare with small-traj-raw (learned
    # anchors, the same offsets) to read the anchors alone, without the control decoder's residual.
    "small-kmeans-anchors-raw": _ablation(anchor_kind="kmeans", trajectory="raw"),
    "small-e1-l6": _ablation(num_heads=1, num_anchors=6, aggregation="none"),
    "small-e5-l6": _ablation(num_heads=5, num_anchors=6),
    "small-e1-l64": _ablation(num_heads=1, num_anchors=64),
    "small-e5-l64": _ablation(num_heads=5, num_anchors=64),
    "small-traj-raw": _ablation(trajectory="raw"),
    "small-traj-heading": _ablation(trajectory="heading"),
    "small-traj-control": _ablation(trajectory="control"),
    "small-traj-poly": _ablation(trajectory="poly"),
}

# What `MultiPathPP()` builds, `mpp predictor train` trains and the shipped checkpoint is: `small` with one head
# of 6 anchors and no aggregation. Trained 22 min on the same 192 scenes and scored on the default store it is
# the more accurate (minFDE6 0.514 m against `small`'s 0.612) and its forecasting step costs 0.78-0.80x
# (docs/BENCHMARKS.md, "What a cheaper predictor would buy").
DEFAULT_PRESET = "small-e1-l6"
