"""The `set` policy encoder: permutation-invariant MCG encoders over the K nearest agents and the P closest road
segments (masked slots ignored), a forecast encoder over `prediction`, all fused with the ego state.

The forecast encoder turns each agent's M modes (means and covariances over H steps) into one vector as the
probability-weighted sum of per-mode encodings, then pools the agents with an MCG; the predictor's own
embedding of the ego agent joins through an MLP. `use_prediction=False` builds the same network without
that branch and without reading any `prediction` key: the prediction-blind twin.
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
            self.in_keys += [k for k in PREDICTION_KEYS] + ([P_EMBEDDING] if P_EMBEDDING in layout else [])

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
            # Per mode: H x (mu_x, mu_y, sigma_x, sigma_y, rho) flattened.
            self.mode_embed = MLP(h * 5, width, hidden, final_act=True)
            self.forecast_set = MCG(width, width, num_blocks, hidden)
            fused += width
            self.has_embedding = P_EMBEDDING in layout
            if self.has_embedding:
                self.embedding_encoder = MLP(self.layout.num_features(P_EMBEDDING), width, deep, final_act=True)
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
        agents = self.agent_embed(symlog(flat(AGENTS).reshape(b, self.layout.shape(AGENTS)[0], -1)))
        _, agents_ctx = self.agent_set(agents, flat(AGENTS_MASK) > 0.5, ego)
        road = self.road_embed(symlog(flat(ROAD).reshape(b, self.layout.shape(ROAD)[0], -1)))
        _, road_ctx = self.road_set(road, flat(ROAD_MASK) > 0.5, ego)
        parts = [ego, agents_ctx, road_ctx]
        if self.use_prediction:
            parts += self._encode_forecasts(flat, b, ego)
        return self.fuse(torch.cat(parts, -1)).reshape(*batch, self.width)

    def _encode_forecasts(self, flat, b: int, ego: torch.Tensor) -> list[torch.Tensor]:
        k, m, h, _ = self.layout.shape(P_MEANS)
        means = flat(P_MEANS)  # [b, K, M, H, 2]
        cov = flat(P_COVARIANCES)  # [b, K, M, H, 3]
        modes = self.mode_embed(symlog(torch.cat([means, cov], -1).reshape(b, k, m, h * 5)))  # [b, K, M, W]
        probs = flat(P_PROBS).clamp(min=0.0)  # [b, K, M]
        weighted = (modes * probs.unsqueeze(-1)).sum(2)  # [b, K, W]: each agent's modes weighted by probability
        _, forecast_ctx = self.forecast_set(weighted, flat(P_MASK) > 0.5, ego)
        out = [forecast_ctx]
        if self.has_embedding:
            out.append(self.embedding_encoder(flat(P_EMBEDDING).reshape(b, -1)))
        return out
