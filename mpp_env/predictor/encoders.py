"""MultiPath++ encoders: agent history, interactions with neighbours and the AV, road segments.

Each takes normalised feature tensors (see `features.py`) and returns a per-agent vector; their
concatenation is the agent's embedding.
"""

from __future__ import annotations

import torch
from torch import nn

from mpp_env.predictor.config import PredictorConfig
from mpp_env.predictor.features import DIFF_DIM, ROAD_DIM, STATE_DIM
from mpp_env.predictor.layers import MCG, MLP, make_set_function

__all__ = ["HistoryEncoder", "InteractionEncoder", "RoadEncoder"]


def _pooled_only(set_fn: nn.Module) -> nn.Module:
    """Mark an MCG whose element outputs are discarded so it skips computing them (no effect on others)."""
    if isinstance(set_fn, MCG):
        set_fn.pooled_only = True
    return set_fn


def _last_hidden(lstm: nn.LSTM, x: torch.Tensor) -> torch.Tensor:
    """Final hidden state [N, W] of an LSTM over [N, T, F]."""
    _, (h, _) = lstm(x)
    return h[-1]


class HistoryEncoder(nn.Module):
    """LSTM(states) + LSTM(differences) + a set function over the history points (time offset, frame id)."""

    def __init__(self, cfg: PredictorConfig):
        super().__init__()
        steps = cfg.features.history_steps + 1
        self.state_lstm = nn.LSTM(STATE_DIM, cfg.lstm_width, batch_first=True)
        self.diff_lstm = nn.LSTM(DIFF_DIM, cfg.lstm_width, batch_first=True)
        self.use_mcg = cfg.use_history_mcg
        if self.use_mcg:
            self.point_in = MLP(STATE_DIM + 1 + steps, cfg.width, 0)
            self.point_set = _pooled_only(make_set_function(cfg.set_function, cfg.width, None, cfg.history_blocks,
                                                            cfg.mlp_layers, cfg.pool, cfg.layer_norm))
            offsets = torch.arange(-(steps - 1), 1, dtype=torch.float32) * cfg.dt
            self.register_buffer("time_features", torch.cat([offsets[:, None], torch.eye(steps)], -1), persistent=False)
        self.out_dim = 2 * cfg.lstm_width + (cfg.width if self.use_mcg else 0)

    def forward(self, history: torch.Tensor, history_diff: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        parts = [_last_hidden(self.state_lstm, history), _last_hidden(self.diff_lstm, history_diff)]
        if self.use_mcg:
            b = history.shape[0]
            points = torch.cat([history, self.time_features.expand(b, -1, -1)], -1)
            _, pooled = self.point_set(self.point_in(points), valid, None)
            parts.append(pooled)
        return torch.cat(parts, -1)


class InteractionEncoder(nn.Module):
    """Neighbour LSTM + set function with context [state embedding, AV interaction embedding]."""

    def __init__(self, cfg: PredictorConfig, state_dim: int):
        super().__init__()
        steps = cfg.features.history_steps + 1
        self.use_lstm = cfg.neighbor_encoder == "lstm"
        if self.use_lstm:
            self.neighbor_lstm = nn.LSTM(STATE_DIM, cfg.lstm_width, batch_first=True)
            self.neighbor_in = MLP(cfg.lstm_width, cfg.width, 0)
        else:  # one MLP over the flattened history: B*K sequences through an LSTM dominate CPU time
            self.neighbor_in = MLP(steps * STATE_DIM, cfg.width, 1, width=cfg.width, layer_norm=cfg.layer_norm)
        self.av_lstm = nn.LSTM(STATE_DIM, cfg.lstm_width, batch_first=True)
        self.set = _pooled_only(make_set_function(cfg.set_function, cfg.width, state_dim + cfg.lstm_width,
                                                  cfg.neighbor_blocks, cfg.mlp_layers, cfg.pool, cfg.layer_norm))
        self.out_dim = cfg.width

    def forward(self, state: torch.Tensor, neighbors: torch.Tensor, neighbors_mask: torch.Tensor,
                av: torch.Tensor) -> torch.Tensor:
        b, k, t, f = neighbors.shape
        if self.use_lstm:
            nb = self.neighbor_in(_last_hidden(self.neighbor_lstm, neighbors.reshape(b * k, t, f)).reshape(b, k, -1))
        else:
            nb = self.neighbor_in(neighbors.reshape(b, k, t * f))
        context = torch.cat([state, _last_hidden(self.av_lstm, av)], -1)
        _, pooled = self.set(nb, neighbors_mask, context)
        return pooled


class RoadEncoder(nn.Module):
    """Road segment MLP + set function with the state embedding as context."""

    def __init__(self, cfg: PredictorConfig, state_dim: int):
        super().__init__()
        # mlp_layers=0 (small): Linear + ReLU; the CG blocks' gating adds the rest of the nonlinearity.
        self.segment_in = MLP(ROAD_DIM, cfg.width, cfg.mlp_layers, final_act=cfg.mlp_layers == 0,
                              layer_norm=cfg.layer_norm)
        self.set = _pooled_only(make_set_function(cfg.set_function, cfg.width, state_dim, cfg.road_blocks,
                                                  cfg.mlp_layers, cfg.pool, cfg.layer_norm))
        self.out_dim = cfg.width

    def forward(self, state: torch.Tensor, road: torch.Tensor, road_mask: torch.Tensor) -> torch.Tensor:
        _, pooled = self.set(self.segment_in(road), road_mask, state)
        return pooled
