"""The MultiPath++ predictor as a TorchRL Transform, so that it can be trained jointly with a policy.

`PredictorFeaturesEnv` is MPPTorchEnv built without a predictor that also emits, per scene, the predictor's
INPUT features (`build_features` on the simulated history, as the env's Forecaster builds them) for R = K + 1
rows: the controlled agent (row 0, for its embedding) and its K nearest agents (the `agents` slots), under
("predictor_features", ...), with each row's pose in the ego frame and a row mask.
`PredictionTransform(model)` runs the model on those features and writes the ("prediction", ...) observation
with exactly MPPReplay's layout and values (embedding, means, covariances, probs, mask in the ego frame; the
frame change is the Forecaster's, composed into one rotation), so a `set` policy with use_prediction=True reads
it unchanged. Inside an env (collector side) it runs under no_grad; `forecast(td, grad=True)` recomputes the
same entries with gradients through the predictor, for the policy loss.
Differences from the env's Forecaster: forecasts are fresh every step (no forecast_every, no cached road
encodings), which is what the Forecaster computes with forecast_every=1 and road_refresh=1.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Transform

from mpp_env.envs.batch import SceneBatch, to_frame
from mpp_env.envs.observation import OBS_LIMIT, nearest_agents
from mpp_env.envs.prediction import rotated_covariance_entries, simulated_scenario
from mpp_env.predictor.config import FeatureConfig
from mpp_env.predictor.features import RoadCache, build_features
from mpp_env.predictor.fused import FastPredictor
from mpp_env.predictor.model import MODEL_INPUTS
from train.torchrl_env import MPPTorchEnv

FEATURES = "predictor_features"
PREDICTION = "prediction"
ROW_POSE, ROW_MASK = "row_pose", "row_mask"  # [R, 3] float64 (x, y, heading) in the ego frame; [R] bool
PREDICTION_KEYS = ("embedding", "means", "covariances", "probs", "mask")


def predictor_features(engine: SceneBatch, features: FeatureConfig, max_agents: int, cache: RoadCache | None = None
                       ) -> dict[str, np.ndarray | torch.Tensor]:
    """Predictor inputs [B, K+1, ...] of every scene's first controlled agent (row 0) and its K nearest agents,
    with ROW_POSE (each row agent's pose in the controlled agent's frame) and ROW_MASK."""
    st = engine.state
    idx, mask = nearest_agents(engine, max_agents)  # [B, A, K]: the same K agents as the `agents` observation
    ctrl = np.maximum(engine.ctrl[:, 0], 0)
    rows = np.concatenate([ctrl[:, None], np.where(mask[:, 0], idx[:, 0], ctrl[:, None])], 1)  # [B, R]
    row_mask = np.concatenate([engine.active[:, :1], mask[:, 0]], 1)
    views = [simulated_scenario(engine, b) for b in range(engine.B)]
    batch = build_features(views, list(rows), [int(s) for s in st.step], features, cache=cache)
    b_count, r_count = rows.shape
    out: dict[str, Any] = {k: batch[k].reshape(b_count, r_count, *batch[k].shape[1:]) for k in MODEL_INPUTS}
    bidx = np.arange(b_count)[:, None]
    xy, heading, _ = engine.ctrl_pose()
    pos = to_frame(engine.now("xy")[bidx, rows][:, None], xy[:, :1], heading[:, :1])[:, 0]  # [B, R, 2]
    rel_heading = engine.now("heading")[bidx, rows] - heading[:, :1]
    out[ROW_POSE] = torch.from_numpy(np.concatenate([pos, rel_heading[..., None]], -1).astype(np.float64))
    out[ROW_MASK] = torch.from_numpy(row_mask)
    return out


def _spec_like(t: torch.Tensor, shape: tuple[int, ...], device: Any) -> Any:
    if t.dtype == torch.bool:
        return Categorical(2, shape=shape, dtype=torch.bool, device=device)
    return Unbounded(shape=shape, dtype=t.dtype, device=device)


class PredictorFeaturesEnv(MPPTorchEnv):
    """MPPTorchEnv (predictor=None) whose observation also carries the predictor's inputs under FEATURES."""

    def __init__(self, num_envs: int, features: FeatureConfig, device: Any = "cpu", seed: int | None = None,
                 **env_kwargs: Any):
        if env_kwargs.get("predictor") is not None:
            raise ValueError("PredictorFeaturesEnv runs no predictor itself: pass predictor=None (the "
                             "PredictionTransform runs it)")
        env_kwargs = {**env_kwargs, "predictor": None,
                      "observation": {**dict(env_kwargs.get("observation") or {}), "prediction": False}}
        super().__init__(num_envs, device=device, seed=seed, **env_kwargs)
        self.features = features
        self.max_agents = int(self.venv.cfg.max_agents)
        self.road_cache = RoadCache(max_scenes=64)
        from mpp_env.data.random_scenario import random_scenario

        probe = random_scenario(0, num_tracks=3, num_steps=12, num_map_points=20, num_polylines=4)
        sample = build_features([probe], [np.array([0])], [probe.current_index], features, cache=RoadCache())
        batch, rows = (num_envs,), (num_envs, self.max_agents + 1)
        specs = {k: _spec_like(sample[k], rows + tuple(sample[k].shape[1:]), device) for k in MODEL_INPUTS}
        specs[ROW_POSE] = Unbounded(shape=rows + (3,), dtype=torch.float64, device=device)
        specs[ROW_MASK] = Categorical(2, shape=rows, dtype=torch.bool, device=device)
        self.observation_spec[FEATURES] = Composite(specs, shape=batch, device=device)

    def _observation_td(self) -> Any:
        td = super()._observation_td()
        feats = predictor_features(self.engine, self.features, self.max_agents, self.road_cache)
        td[FEATURES] = {k: torch.as_tensor(v, device=self.device) for k, v in feats.items()}
        return td


def finite_observation(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """observation.finite_observation in torch: clipped to +-OBS_LIMIT, NaN and masked rows zero, float32."""
    keep = mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim)) & ~torch.isnan(x)
    return torch.where(keep, x.clamp(-OBS_LIMIT, OBS_LIMIT), torch.zeros((), dtype=x.dtype)).to(torch.float32)


class PredictionTransform(Transform):
    """Runs a MultiPathPP on ("predictor_features", ...) and writes ("prediction", ...) as MPPReplay observes it.

    `freeze`: the predictor's parameters get requires_grad=False (it is then a fixed part of the env).
    `horizon`: forecast steps observed (the env's forecast_horizon, at most the model's).
    """

    def __init__(self, model: Any, freeze: bool = False, horizon: int = 30):
        super().__init__(in_keys=[FEATURES], out_keys=[PREDICTION])
        self.model = model.eval()
        self.fast = FastPredictor(self.model)  # the fused path with gradients off, the modules with them on
        self.freeze = bool(freeze)
        self.horizon = min(int(horizon), int(model.cfg.horizon))
        if self.freeze:
            self.model.requires_grad_(False)

    # ---- the computation ----------------------------------------------------------------
    def forecast(self, td: TensorDictBase, grad: bool = False, rows: str = "all") -> TensorDictBase:
        """Write td[("prediction", ...)] from td[FEATURES] (any batch shape); with gradients when `grad`.

        `rows="ego"` recomputes only the controlled agent's `embedding` (the encoder alone, about 1/(K+1) of the
        cost) and keeps the K agents' forecasts already in `td`.
        """
        if rows not in ("all", "ego"):
            raise ValueError(f"rows must be 'all' or 'ego', got {rows!r}")
        with torch.set_grad_enabled(grad and torch.is_grad_enabled()):
            if rows == "ego":
                td.set((PREDICTION, "embedding"), self.ego_embedding(td.get(FEATURES), tuple(td.batch_size)))
            else:
                td.set(PREDICTION, self.prediction(td.get(FEATURES), tuple(td.batch_size)))
        return td

    def ego_embedding(self, feats: Any, batch: tuple[int, ...]) -> torch.Tensor:
        """The `embedding` observation [*batch, D]: the predictor's encoding of row 0 (the controlled agent)."""
        ego = {k: feats[k].select(len(batch), 0).reshape(-1, *feats[k].shape[len(batch) + 1:]) for k in MODEL_INPUTS}
        embedding, _ = self.fast.encode(ego)
        return finite_observation(embedding.to(torch.float64).reshape(*batch, -1), feats[ROW_MASK].bool()[..., 0])

    def prediction(self, feats: Any, batch: tuple[int, ...]) -> dict[str, torch.Tensor]:
        """The prediction observation dict [*batch, ...] of the features [*batch, R, ...]."""
        mask = feats[ROW_MASK].bool()
        r = mask.shape[-1]
        flat = {k: feats[k].reshape(-1, *feats[k].shape[len(batch) + 1:]) for k in MODEL_INPUTS}
        was_training = self.model.training
        self.model.eval()  # the env's forecasts: aggregated modes
        out = self.fast(flat)
        self.model.train(was_training)
        h = self.horizon
        pose = feats[ROW_POSE].reshape(-1, 3).to(torch.float64)
        # Agent frame -> ego frame in one rotation by the relative heading (the Forecaster goes through the scene
        # frame: R(-h_ego) (R(h_agent) mu + p_agent - p_ego), the same map).
        c, s = torch.cos(pose[:, 2])[:, None, None], torch.sin(pose[:, 2])[:, None, None]
        mu = out.means[:, :, :h].to(torch.float64)
        means = torch.stack([c * mu[..., 0] - s * mu[..., 1] + pose[:, None, None, 0],
                             s * mu[..., 0] + c * mu[..., 1] + pose[:, None, None, 1]], -1)
        sx, sy = out.sigma_x[:, :, :h].to(torch.float64), out.sigma_y[:, :, :h].to(torch.float64)
        rho = out.rho[:, :, :h].to(torch.float64)
        vxx, vxy, vyy = rotated_covariance_entries(sx**2, rho * sx * sy, sy**2, c, s)
        sx2, sy2 = vxx.clamp(min=1e-12).sqrt(), vyy.clamp(min=1e-12).sqrt()
        cov = torch.stack([sx2, sy2, (vxy / (sx2 * sy2)).clamp(-0.999, 0.999)], -1)
        probs = out.log_probs.to(torch.float64).exp()

        def rows(x: torch.Tensor) -> torch.Tensor:  # [batch*R, ...] -> [*batch, R, ...]
            return x.reshape(*batch, r, *x.shape[1:])

        pmask = mask[..., 1:]
        embedding = rows(out.embedding.to(torch.float64))[..., 0, :]
        return {
            "embedding": finite_observation(embedding, mask[..., 0]),
            "means": finite_observation(rows(means)[..., 1:, :, :, :], pmask),
            "covariances": finite_observation(rows(cov)[..., 1:, :, :, :], pmask),
            "probs": finite_observation(rows(probs)[..., 1:, :], pmask),
            "mask": pmask.to(torch.int8),
        }

    # ---- Transform hooks ------------------------------------------------------------------
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self.forecast(next_tensordict, grad=False)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self.forecast(tensordict_reset, grad=False)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.forecast(tensordict, grad=True)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        feats = observation_spec[FEATURES]
        batch = tuple(observation_spec.shape)
        k = int(feats[ROW_MASK].shape[-1]) - 1
        device = observation_spec.device
        with torch.no_grad():
            probe = {key: torch.zeros((1, 1) + tuple(feats[key].shape[len(batch) + 1:]), dtype=feats[key].dtype)
                     for key in (*MODEL_INPUTS, ROW_POSE)}
            probe[ROW_MASK] = torch.ones(1, 1, dtype=torch.bool)
            probe["neighbors_mask"][:] = False
            d = int(self.prediction(probe, (1,))["embedding"].shape[-1])
        m = int(self.model.cfg.num_output_modes)
        h = self.horizon

        def box(shape: tuple[int, ...], low: float = -OBS_LIMIT, high: float = OBS_LIMIT) -> Any:
            return Bounded(low, high, shape=batch + shape, dtype=torch.float32, device=device)

        observation_spec[PREDICTION] = Composite({
            "embedding": box((d,)), "means": box((k, m, h, 2)), "covariances": box((k, m, h, 3)),
            "probs": box((k, m), 0.0, 1.0), "mask": Binary(n=k, shape=batch + (k,), dtype=torch.int8, device=device),
        }, shape=batch, device=device)
        return observation_spec
