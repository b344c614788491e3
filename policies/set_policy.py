"""The `set` policy encoder: permutation-invariant MCG encoders over the K nearest agents and the P closest road
segments (masked slots ignored), fused with the ego state.

Forecasts sit with the agent they describe: `prediction/*` slot k is the agent of `agents` row k, so each agent's
token is the embedding of its row plus the embedding of its forecast (zero where the forecast is masked). A
forecast is read where what it says beyond constant velocity is visible: for each mode and a few horizon times t,
the departure of the mode's mean from the agent's constant-velocity extrapolation (x + vx t, y + vy t, from the
same `agents` row) divided by t (m/s, so a 2 m departure at 3 s is 0.67), next to the symlog position, the
log-sigmas, rho and the mode's probability; the modes are pooled by probability. The predictor's own embedding
of the ego agent is read only with `read_embedding=True` (layer-normalised): by default the policy's use of the
predictor is the forecasts alone (with the embedding read, a behaviour-cloned policy reacted mostly to the
embedding and to forecasts being present, not to what they say). The network is deterministic (trainers that
want forecast dropout mask `prediction/mask` in their batches, as train.bc does). `use_prediction=False` builds
the same network without the forecast branch and without reading any `prediction` key: the prediction-blind twin.
"""

from __future__ import annotations

import torch
from torch import nn

from mpp_env.predictor.layers import MCG, MLP
from policies.observation import PREDICTION, Key, ObservationLayout, leading_shape, symlog

AGENTS, AGENTS_MASK = ("agents",), ("agents_mask",)
ROAD, ROAD_MASK = ("road",), ("road_mask",)
P_EMBEDDING, P_MEANS, P_COVARIANCES, P_PROBS, P_MASK = (
    (PREDICTION, "embedding"),
    (PREDICTION, "means"),
    (PREDICTION, "covariances"),
    (PREDICTION, "probs"),
    (PREDICTION, "mask"),
)
SET_KEYS = (AGENTS, AGENTS_MASK, ROAD, ROAD_MASK)
PREDICTION_KEYS = (P_MEANS, P_COVARIANCES, P_PROBS, P_MASK)
AGENT_XY, AGENT_VELOCITY = slice(0, 2), slice(4, 6)  # columns of an `agents` row (observation.py)
FORECAST_DT = 0.1  # s between forecast steps (the predictor's 10 Hz)
FORECAST_READ_EVERY = 5  # forecast steps between the horizon times the policy reads (0.5 s)


def forecast_read_steps(horizon: int, every: int = FORECAST_READ_EVERY) -> list[int]:
    """Forecast step indices the policy reads: every `every`-th step, the last one always included."""
    steps = list(range(every - 1, horizon, every))
    return steps if steps and steps[-1] == horizon - 1 else steps + [horizon - 1]


def forecast_mode_features(agents: torch.Tensor, means: torch.Tensor, covariances: torch.Tensor, steps: list[int],
                           dt: float = FORECAST_DT) -> torch.Tensor:
    """Per-mode forecast features [..., K, M, 7 J] at forecast steps `steps` (J of them): departure from the
    agent's constant-velocity extrapolation / t (2), symlog position (2), log1p sigmas (2), rho (1) per step.

    agents [..., K, F] rows of the same agents; means [..., K, M, H, 2]; covariances [..., K, M, H, 3].
    """
    idx = torch.as_tensor(steps, device=means.device)
    t = (idx.to(means.dtype) + 1.0) * dt  # [J]
    mu = means.index_select(-2, idx)  # [..., K, M, J, 2]
    cov = covariances.index_select(-2, idx)
    xy = agents[..., AGENT_XY].unsqueeze(-2).unsqueeze(-2)  # [..., K, 1, 1, 2]
    vel = agents[..., AGENT_VELOCITY].unsqueeze(-2).unsqueeze(-2)
    cv = xy + vel * t[:, None]
    departure = (mu - cv) / t[:, None]
    sigma = torch.log1p(cov[..., :2].clamp(min=0.0))
    feats = torch.cat([symlog(departure), symlog(mu), sigma, cov[..., 2:3]], -1)  # [..., K, M, J, 7]
    return feats.flatten(-2)


class SetEncoder(nn.Module):
    """Observation -> features [..., width]; `forward(*tensors)` in `in_keys` order (TensorDictModule style).

    Ego vector: `ego` plus every leaf that is not a set or a forecast (route, traffic lights, ...), flattened.
    """

    def __init__(
        self,
        layout: ObservationLayout,
        width: int = 64,
        num_blocks: int = 2,
        use_prediction: bool = True,
        hidden: int = 0,
        read_embedding: bool = False,
    ):
        super().__init__()
        for key in SET_KEYS + (("ego",),):
            if key not in layout:
                raise KeyError(f"set policy needs observation key {'/'.join(key)!r}; layout has {layout.to_dict()}")
        if use_prediction:
            missing = [k for k in PREDICTION_KEYS if k not in layout]
            if missing:
                raise KeyError(
                    f"set policy with use_prediction=True needs {['/'.join(k) for k in missing]}; the observation "
                    f"has no forecasts (build the env with prediction on, or use_prediction=False)"
                )
        self.layout = layout if use_prediction else layout.without_prediction()
        self.use_prediction = use_prediction
        self.width = self.out_features = int(width)
        structured = set(SET_KEYS) | {k for k in self.layout.keys if k[0] == PREDICTION}
        self.ego_keys: list[Key] = [("ego",)] + [k for k in self.layout.keys if k not in structured and k != ("ego",)]
        self.in_keys: list[Key] = list(self.ego_keys) + list(SET_KEYS)
        if use_prediction:
            self.has_embedding = bool(read_embedding) and P_EMBEDDING in layout
            self.in_keys += [k for k in PREDICTION_KEYS] + ([P_EMBEDDING] if self.has_embedding else [])

        ego_dim = sum(self.layout.num_features(k) for k in self.ego_keys)
        agent_dim = self.layout.num_features(AGENTS) // self.layout.shape(AGENTS)[0]
        road_dim = self.layout.num_features(ROAD) // self.layout.shape(ROAD)[0]
        deep = max(hidden, 1)  # per-sample MLPs are cheap: always one hidden layer; per-token ones use `hidden`
        self.ego_encoder = MLP(ego_dim, width, deep, final_act=True)
        self.agent_embed = MLP(agent_dim, width, hidden, final_act=True)
        self.agent_set = MCG(width, width, num_blocks, hidden)
        self.road_embed = MLP(road_dim, width, hidden, final_act=True)
        self.road_set = MCG(width, width, num_blocks, hidden)
        fused = 3 * width
        if use_prediction:
            k, m, h, _ = self.layout.shape(P_MEANS)
            if self.layout.shape(P_MEANS)[0] != self.layout.shape(AGENTS)[0]:
                raise ValueError(f"prediction/means has {k} agent slots, agents has {self.layout.shape(AGENTS)[0]}: "
                                 "forecasts must describe the agents rows, slot by slot")
            self.read_steps = forecast_read_steps(h)
            self.mode_embed = MLP(7 * len(self.read_steps) + 1, width, deep, final_act=True)  # + the mode's prob
            self.forecast_embed = MLP(width, width, hidden)
            if self.has_embedding:
                d = self.layout.num_features(P_EMBEDDING)
                self.embedding_norm = nn.LayerNorm(d)
                self.embedding_encoder = MLP(d, width, deep, final_act=True)
                fused += width
        self.fuse = MLP(fused, width, deep, final_act=True)

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        if len(tensors) != len(self.in_keys):
            raise ValueError(f"SetEncoder expects {len(self.in_keys)} tensors ({self.in_keys}), got {len(tensors)}")
        obs = dict(zip(self.in_keys, tensors))
        batch = leading_shape(obs[("ego",)], self.layout.shape("ego"))
        b = int(torch.Size(batch).numel())

        def flat(key: Key) -> torch.Tensor:  # [b, *feature_shape] float
            return obs[key].reshape(b, *self.layout.shape(key)).to(torch.float32)

        ego_vec = torch.cat([symlog(flat(k).reshape(b, -1)) for k in self.ego_keys], -1)
        ego = self.ego_encoder(ego_vec)
        agent_rows = flat(AGENTS).reshape(b, self.layout.shape(AGENTS)[0], -1)
        agents = self.agent_embed(symlog(agent_rows))
        parts = [ego]
        if self.use_prediction:
            agents = agents + self._encode_forecasts(flat, agent_rows, b)
            if self.has_embedding:
                parts.append(self.embedding_encoder(self.embedding_norm(flat(P_EMBEDDING).reshape(b, -1))))
        _, agents_ctx = self.agent_set(agents, flat(AGENTS_MASK) > 0.5, ego)
        road = self.road_embed(symlog(flat(ROAD).reshape(b, self.layout.shape(ROAD)[0], -1)))
        _, road_ctx = self.road_set(road, flat(ROAD_MASK) > 0.5, ego)
        parts[1:1] = [agents_ctx, road_ctx]
        return self.fuse(torch.cat(parts, -1)).reshape(*batch, self.width)

    def _encode_forecasts(self, flat, agent_rows: torch.Tensor, b: int) -> torch.Tensor:
        """Each agent row's forecast embedding [b, K, W] (zero where its forecast is masked)."""
        modes = forecast_mode_features(agent_rows, flat(P_MEANS), flat(P_COVARIANCES), self.read_steps)
        probs = flat(P_PROBS).clamp(min=0.0)  # [b, K, M]
        modes = self.mode_embed(torch.cat([modes, probs.unsqueeze(-1)], -1))  # [b, K, M, W]
        pooled = (modes * probs.unsqueeze(-1)).sum(2)  # each agent's modes weighted by probability
        keep = flat(P_MASK) > 0.5  # [b, K]
        return self.forecast_embed(pooled) * keep.unsqueeze(-1).to(pooled.dtype)
