"""MultiPathPP: encoders -> embedding -> E heads x L anchors -> per-mode GMM trajectories -> aggregation to M.

Feature normalisation statistics live in buffers (fitted by `fit_normalization`) and travel in
checkpoints with the config, loadable with `torch.load(weights_only=True)`. Besides each column's mean and
std they hold its training range: inputs are clipped into it before standardising, because a network
cannot extrapolate along a feature it never saw vary (highway-env logs have every vehicle 5 x 2 m, so a
5.3 m WOMD car would otherwise enter as 30 standard deviations and send forecasts kilometres away).
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Iterable, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mpp_env.checkpoint_io import load_checkpoint
from mpp_env.predictor.aggregation import aggregate_gmm
from mpp_env.predictor.config import DEFAULT_PRESET, PredictorConfig
from mpp_env.predictor.decoder import AnchorDecoder
from mpp_env.predictor.encoders import HistoryEncoder, InteractionEncoder, RoadEncoder
from mpp_env.predictor.features import (
    DIFF_CATEGORICAL,
    DIFF_DIM,
    ROAD_CATEGORICAL,
    ROAD_DIM,
    STATE_CATEGORICAL,
    STATE_DIM,
)
from mpp_env.predictor.loss import gaussian_nll, mixture_loss
from mpp_env.predictor.output import PredictorOutput
from mpp_env.predictor.trajectory import TrajectoryDecoder

__all__ = ["MultiPathPP", "RoadEncodingCache", "CHECKPOINT_DIR", "CHECKPOINT_FORMAT", "MODEL_INPUTS"]

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
CHECKPOINT_FORMAT = "mpp-predictor-checkpoint"
CHECKPOINT_VERSION = 1
# feature key -> (width, categorical columns left unnormalised, validity key)
NORMALIZED_INPUTS = {
    "history": (STATE_DIM, STATE_CATEGORICAL, "history_valid"),
    "history_diff": (DIFF_DIM, DIFF_CATEGORICAL, "history_valid"),
    "neighbors": (STATE_DIM, STATE_CATEGORICAL, "neighbors_valid"),
    "av": (STATE_DIM, STATE_CATEGORICAL, "av_valid"),
    "road": (ROAD_DIM, ROAD_CATEGORICAL, "road_mask"),
}
# What forward reads from a build_features batch (the keys a training cache or an env transform must carry).
MODEL_INPUTS = ("history", "history_diff", "history_valid", "neighbors", "neighbors_valid", "neighbors_mask", "av",
                "av_valid", "road", "road_mask", "agent_size", "current_speed", "agent_type")
# Per column: mean and std (standardisation), low and high (the range seen in training; inputs are clipped to it).
NORMALIZATION_STATS = ("mean", "std", "low", "high")
UNBOUNDED = {"low": -math.inf, "high": math.inf}


class MultiPathPP(nn.Module):
    """The MultiPath++ predictor (Varadarajan et al. 2021); `forward(batch)` -> PredictorOutput."""

    def __init__(self, cfg: PredictorConfig | str | None = None):
        super().__init__()
        if cfg is None or isinstance(cfg, str):
            cfg = PredictorConfig.preset(cfg or DEFAULT_PRESET)
        self.cfg = cfg
        self.history_encoder = HistoryEncoder(cfg)
        state_dim = self.history_encoder.out_dim
        embed_dim = state_dim
        self.interaction_encoder = InteractionEncoder(cfg, state_dim) if cfg.use_neighbors else None
        self.road_encoder = RoadEncoder(cfg, state_dim) if cfg.use_road else None
        embed_dim += self.interaction_encoder.out_dim if self.interaction_encoder else 0
        embed_dim += self.road_encoder.out_dim if self.road_encoder else 0
        self.embed_dim = embed_dim
        self.trajectory = TrajectoryDecoder(cfg.trajectory, cfg.horizon, cfg.dt, cfg.position_scale,
                                            cfg.poly_degree, cfg.min_sigma, cfg.max_rho)
        self.decoder = AnchorDecoder(cfg, embed_dim, self.trajectory.num_params, self.trajectory.initial_bias())
        for name, (width, _, _) in NORMALIZED_INPUTS.items():
            self.register_buffer(f"norm_{name}_mean", torch.zeros(width))
            self.register_buffer(f"norm_{name}_std", torch.ones(width))
            self.register_buffer(f"norm_{name}_low", torch.full((width,), -math.inf))
            self.register_buffer(f"norm_{name}_high", torch.full((width,), math.inf))
        self.register_buffer("normalization_fitted", torch.zeros((), dtype=torch.bool))
        self._weights_tensors: list[torch.Tensor] | None = None
        self._weights_epoch = 0  # counts moves and loads (they replace tensors): part of weights_version

    def weights_version(self) -> tuple:
        """A key that changes whenever a parameter or buffer is modified in place, loaded or moved (followed by
        the fast inference path and by the env's forecast caches). Parameters replaced by attribute assignment
        are not tracked: load them with load_state_dict."""
        tensors = self.__dict__.get("_weights_tensors")  # absent on models unpickled from older versions
        if tensors is None:
            tensors = [t for m in self.modules() for d in (m._parameters, m._buffers) for t in d.values()
                       if t is not None]
            self._weights_tensors = tensors
        return (id(self), self.__dict__.get("_weights_epoch", 0)) + tuple([t._version for t in tensors])

    def __getstate__(self) -> dict[str, Any]:  # pickles and deep copies list their own tensors on first use
        state = self.__dict__.copy()
        state["_weights_tensors"] = None
        return state

    def _apply(self, fn, recurse=True):  # .to(), .double(), ...: new tensors, a new weights_version
        self._weights_tensors = None
        self._weights_epoch = self.__dict__.get("_weights_epoch", 0) + 1
        return super()._apply(fn, recurse)

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        self._weights_tensors = None
        self._weights_epoch = self.__dict__.get("_weights_epoch", 0) + 1
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    # ---- normalisation -------------------------------------------------------------------
    @property
    def normalization(self) -> dict[str, torch.Tensor]:
        """Feature means, standard deviations and training ranges by input key ("history_mean", "history_std",
        "history_low", "history_high", ...)."""
        return {f"{name}_{stat}": getattr(self, f"norm_{name}_{stat}") for name in NORMALIZED_INPUTS
                for stat in NORMALIZATION_STATS}

    def set_normalization(self, stats: dict[str, torch.Tensor]) -> None:
        """Load fitted statistics; a checkpoint from before the training ranges existed leaves them unbounded."""
        for name in NORMALIZED_INPUTS:
            if f"{name}_mean" not in stats:
                continue
            for stat in NORMALIZATION_STATS:
                buffer = getattr(self, f"norm_{name}_{stat}")
                if f"{name}_{stat}" in stats:
                    buffer.copy_(torch.as_tensor(stats[f"{name}_{stat}"]))
                elif stat in UNBOUNDED:
                    buffer.fill_(UNBOUNDED[stat])
        self.normalization_fitted.fill_(True)

    @staticmethod
    def _column_moments(batches: Iterable[dict[str, torch.Tensor]]) -> dict[str, list[torch.Tensor]]:
        """Per input key: [count, sum, sum of squares, min, max] of every column over the valid entries (float64)."""
        acc: dict[str, list[torch.Tensor]] = {}
        for batch in batches:
            for name, (width, _, valid_key) in NORMALIZED_INPUTS.items():
                if name not in batch:
                    continue
                x = batch[name].reshape(-1, width).to(torch.float64)[batch[valid_key].reshape(-1).bool()]
                a = acc.setdefault(name, [torch.zeros((), dtype=torch.float64), torch.zeros(width, dtype=torch.float64),
                                          torch.zeros(width, dtype=torch.float64),
                                          torch.full((width,), math.inf, dtype=torch.float64),
                                          torch.full((width,), -math.inf, dtype=torch.float64)])
                a[0] += x.shape[0]
                a[1] += x.sum(0)
                a[2] += x.square().sum(0)
                if x.shape[0]:
                    a[3], a[4] = torch.minimum(a[3], x.amin(0)), torch.maximum(a[4], x.amax(0))
        return acc

    @torch.no_grad()
    def fit_normalization(self, batches: Iterable[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        """Masked per-column mean, std and range of every input over the training batches; stored in the model."""
        moments = self._column_moments(batches)
        stats = {}
        for name, (width, categorical, _) in NORMALIZED_INPUTS.items():
            mean, std = torch.zeros(width, dtype=torch.float64), torch.ones(width, dtype=torch.float64)
            low = torch.full((width,), -math.inf, dtype=torch.float64)
            high = torch.full((width,), math.inf, dtype=torch.float64)
            if name in moments and moments[name][0] > 0:
                n, total, squares, low, high = moments[name]
                mean = total / n
                std = (squares / n - mean.square()).clamp(min=0).sqrt().clamp(min=1e-2)
            mean[list(categorical)] = 0.0
            std[list(categorical)] = 1.0
            for stat, value in zip(NORMALIZATION_STATS, (mean, std, low, high)):
                stats[f"{name}_{stat}"] = value.float()
        self.set_normalization(stats)
        return stats

    @torch.no_grad()
    def fit_input_ranges(self, batches: Iterable[dict[str, torch.Tensor]], widen: bool = False
                         ) -> dict[str, torch.Tensor]:
        """Only the training ranges (low/high) from the batches, keeping the fitted means and stds: the whole
        training set's range (fit_normalization sees a sample), or a checkpoint trained before ranges existed.
        `widen`: the union with the ranges already held (fine-tuning on new data, whose values must reach the
        network)."""
        moments = self._column_moments(batches)
        for name, values in moments.items():
            if values[0] > 0:
                low, high = getattr(self, f"norm_{name}_low"), getattr(self, f"norm_{name}_high")
                new_low, new_high = values[3].to(low.dtype), values[4].to(high.dtype)
                low.copy_(torch.minimum(low, new_low) if widen else new_low)
                high.copy_(torch.maximum(high, new_high) if widen else new_high)
        return self.normalization

    def normalize(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The batch with every input clipped to its training range, standardised, and invalid entries zeroed."""
        out = dict(batch)
        for name, (_, _, valid_key) in NORMALIZED_INPUTS.items():
            if name in batch:
                mean, std = getattr(self, f"norm_{name}_mean"), getattr(self, f"norm_{name}_std")
                low, high = getattr(self, f"norm_{name}_low"), getattr(self, f"norm_{name}_high")
                x = (torch.clamp(batch[name].to(mean.dtype), low, high) - mean) / std
                out[name] = x * batch[valid_key].unsqueeze(-1).to(x.dtype)
        return out

    # ---- forward -------------------------------------------------------------------------
    def encode_road(self, batch: dict[str, torch.Tensor], state: torch.Tensor) -> torch.Tensor:
        """Road encoding [B, width] of a normalised batch given the state embedding."""
        return self.road_encoder(state, batch["road"], batch["road_mask"])

    def state_embedding(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The history encoder's state embedding [B, S] of a raw `build_features` batch (the context of the road
        encoder: computed once, it can serve both `road_encodings` and `encode`)."""
        nb = self.normalize(batch)
        return self.history_encoder(nb["history"], nb["history_diff"], nb["history_valid"])

    def road_encodings(self, batch: dict[str, torch.Tensor], state: torch.Tensor | None = None) -> torch.Tensor:
        """Road encodings [B, width] of a raw `build_features` batch (what `forward` returns as road_encoding),
        without the interaction encoder and decoder; `state` = `state_embedding(batch)` when already known."""
        nb = self.normalize(batch)
        if state is None:
            state = self.history_encoder(nb["history"], nb["history_diff"], nb["history_valid"])
        return self.encode_road(nb, state)

    def encode(self, batch: dict[str, torch.Tensor], road_encoding: torch.Tensor | None = None,
               normalized: bool = False, state: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The agent embedding [B, D] (and the road part, reusable as `road_encoding`); `state` =
        `state_embedding(batch)` when already computed."""
        nb = batch if normalized else self.normalize(batch)
        if state is None:
            state = self.history_encoder(nb["history"], nb["history_diff"], nb["history_valid"])
        parts = [state]
        if self.interaction_encoder is not None:
            parts.append(self.interaction_encoder(state, nb["neighbors"], nb["neighbors_mask"], nb["av"]))
        road = None
        if self.road_encoder is not None:
            road = road_encoding if road_encoding is not None else self.encode_road(nb, state)
            parts.append(road.to(state.dtype))
        return torch.cat(parts, -1), road

    def forward(self, batch: dict[str, torch.Tensor], road_encoding: torch.Tensor | None = None,
                aggregate: bool | None = None) -> PredictorOutput:
        """Forecasts for every row of a `build_features` batch.

        `road_encoding` [B, width] (e.g. `out.road_encoding` of an earlier call) skips the road encoder, so
        the batch needs no "road" entries. `aggregate` defaults to True in eval mode (and in training when
        the aggregated mixture has a loss weight); otherwise the output modes are the M most probable raw modes.
        """
        embedding, road = self.encode(batch, road_encoding)
        return self.decode(embedding, batch["current_speed"], batch["agent_size"], aggregate, road)

    def decode(self, embedding: torch.Tensor, current_speed: torch.Tensor, agent_size: torch.Tensor,
               aggregate: bool | None = None, road_encoding: torch.Tensor | None = None) -> PredictorOutput:
        """Forecasts from agent embeddings [B, D] (rows of `encode`) given each row's current speed [B] and size
        [B, 2] (`forward` = `encode` + `decode`; rows that need only their embedding can skip this)."""
        params, logits = self.decoder(embedding)
        return self.outputs(embedding, params, logits, current_speed, agent_size, aggregate, road_encoding)

    def outputs(self, embedding: torch.Tensor, params: torch.Tensor, logits: torch.Tensor,
                current_speed: torch.Tensor, agent_size: torch.Tensor, aggregate: bool | None = None,
                road_encoding: torch.Tensor | None = None) -> PredictorOutput:
        """Forecasts from the decoder's per-mode parameters [B, E, L, P] and logits [B, E, L]: trajectories, their
        probabilities, and the aggregation to M modes (the part of `decode` after the decoder)."""
        cfg = self.cfg
        speed = current_speed.to(params.dtype)
        traj = self.trajectory(params, speed, agent_size[:, 0].to(params.dtype))
        if self.decoder.kmeans:
            traj = self.trajectory.around_anchors(traj, self.decoder.anchor_trajectories.unsqueeze(0), speed)
        means = traj["means"]
        raw_log_probs = torch.log_softmax(logits, -1)
        out = PredictorOutput(
            embedding=embedding, means=means, sigma_x=traj["sigma_x"], sigma_y=traj["sigma_y"], rho=traj["rho"],
            log_probs=raw_log_probs, headings=traj["headings"], raw_means=means, raw_sigma_x=traj["sigma_x"],
            raw_sigma_y=traj["sigma_y"], raw_rho=traj["rho"], raw_log_probs=raw_log_probs,
            raw_headings=traj["headings"], road_encoding=road_encoding,
        )
        if aggregate is None:
            aggregate = (not self.training) or cfg.aggregate_loss_weight > 0
        return self._mix(out, aggregate)

    def _mix(self, out: PredictorOutput, aggregate: bool) -> PredictorOutput:
        """Flatten the E*L per-head modes into one mixture (weights / E) and reduce it to M modes."""
        cfg = self.cfg
        b, e, n = out.raw_log_probs.shape
        h = cfg.horizon
        means = out.raw_means.reshape(b, e * n, h, 2)
        sx, sy, rho = (t.reshape(b, e * n, h) for t in (out.raw_sigma_x, out.raw_sigma_y, out.raw_rho))
        logw = out.raw_log_probs.reshape(b, e * n) - math.log(e)
        heads = out.raw_headings.reshape(b, e * n, h) if out.raw_headings is not None else None
        m = cfg.num_output_modes
        if cfg.aggregation == "none" or e * n <= m:
            pass
        elif cfg.aggregation == "em" and aggregate:
            means, sx, sy, rho, logw, heads = aggregate_gmm(means, sx, sy, rho, logw, m, cfg.aggregation_tau,
                                                            cfg.aggregation_em_iters, heads)
        else:
            top = logw.topk(m, -1).indices
            means = torch.gather(means, 1, top[:, :, None, None].expand(-1, -1, h, 2))
            sx, sy, rho = (torch.gather(t, 1, top[:, :, None].expand(-1, -1, h)) for t in (sx, sy, rho))
            heads = torch.gather(heads, 1, top[:, :, None].expand(-1, -1, h)) if heads is not None else None
            logw = torch.log_softmax(torch.gather(logw, 1, top), -1)
        out.means, out.sigma_x, out.sigma_y, out.rho, out.log_probs, out.headings = means, sx, sy, rho, logw, heads
        return out

    # ---- loss ----------------------------------------------------------------------------
    def bootstrap_mask(self, rows: int, device: torch.device | None = None) -> torch.Tensor | None:
        """[B, E] bool: which heads each example updates (probability bootstrap_prob); None with one head."""
        e = self.cfg.num_heads
        if e == 1 or self.cfg.bootstrap_prob >= 1.0:
            return None
        return torch.rand(rows, e, device=device) < self.cfg.bootstrap_prob

    def loss(self, out: PredictorOutput, targets: torch.Tensor, target_valid: torch.Tensor,
             target_headings: torch.Tensor | None = None, head_mask: torch.Tensor | None = None
             ) -> dict[str, torch.Tensor]:
        """Per-head hard-assignment GMM NLL + classification (+ heading term, + aggregated NLL if weighted).

        In training mode, without an explicit head_mask, each example updates each head with
        probability bootstrap_prob.
        """
        targets = targets.to(out.raw_means.dtype)
        target_valid = target_valid.bool()
        if head_mask is None and self.training:
            head_mask = self.bootstrap_mask(targets.shape[0], targets.device)
        result = mixture_loss(
            out.raw_means, out.raw_sigma_x, out.raw_sigma_y, out.raw_rho, out.raw_log_probs, targets, target_valid,
            head_mask=head_mask, headings=out.raw_headings, target_headings=target_headings,
            classification_weight=self.cfg.classification_weight,
        )
        if self.cfg.aggregate_loss_weight > 0:
            agg = self._aggregate_nll(out, targets, target_valid)
            result["aggregate_nll"] = agg
            result["loss"] = result["loss"] + self.cfg.aggregate_loss_weight * agg
        return result

    @staticmethod
    def _aggregate_nll(out: PredictorOutput, targets: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Full-mixture NLL of the aggregated output (log-sum-exp over modes), mean over rows with a future."""
        diff = out.means - targets.unsqueeze(1)
        step = gaussian_nll(diff, out.sigma_x, out.sigma_y, out.rho)
        v = valid.unsqueeze(1)
        per_mode = torch.where(v, step, torch.zeros_like(step)).sum(-1)
        nll = -torch.logsumexp(out.log_probs - per_mode, -1)
        has = valid.any(-1)
        return torch.where(has, nll, torch.zeros_like(nll)).sum() / has.sum().clamp(min=1)

    # ---- anchors -------------------------------------------------------------------------
    def set_anchor_trajectories(self, anchors: torch.Tensor) -> None:
        """Fixed anchors [L, H, 2] (shared by the heads) or [E, L, H, 2], for anchor_kind="kmeans"."""
        if not self.decoder.kmeans:
            raise ValueError(f"config {self.cfg.name!r} has learned anchors (anchor_kind={self.cfg.anchor_kind!r})")
        buf = self.decoder.anchor_trajectories
        anchors = torch.as_tensor(anchors, dtype=buf.dtype)
        if anchors.dim() == 3:
            anchors = anchors.unsqueeze(0).expand(buf.shape[0], -1, -1, -1)
        if anchors.shape != buf.shape:
            raise ValueError(f"anchor trajectories have shape {tuple(anchors.shape)}, expected {tuple(buf.shape)}")
        buf.copy_(anchors)

    # ---- checkpoints ---------------------------------------------------------------------
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def checkpoint(self, normalization: dict[str, torch.Tensor] | None = None, **metadata: Any) -> dict[str, Any]:
        """The checkpoint dict: format, config, state_dict, normalisation and JSON-able metadata."""
        if normalization is not None:
            self.set_normalization(normalization)
        return {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": self.cfg.to_dict(),
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
            "normalization": {k: v.detach().cpu() for k, v in self.normalization.items()},
            "metadata": metadata,
        }

    def save(self, path: str | Path, normalization: dict[str, torch.Tensor] | None = None, **metadata: Any) -> Path:
        """Write a checkpoint loadable with torch.load(weights_only=True) (atomically: temp file, rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(self.checkpoint(normalization, **metadata), tmp)
        tmp.replace(path)
        return path

    @classmethod
    def from_checkpoint(cls, ckpt: dict[str, Any], source: str = "checkpoint") -> MultiPathPP:
        if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
            found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
            raise ValueError(f"{source}: not a MultiPathPP checkpoint (format {found!r}, want {CHECKPOINT_FORMAT!r})")
        try:
            model = cls(PredictorConfig.from_dict(ckpt["config"]))
            missing, unexpected = model.load_state_dict(ckpt["state_dict"], strict=False)
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise ValueError(f"{source}: a MultiPathPP checkpoint whose config or weights do not build a model "
                             f"({type(e).__name__}: {e})") from e
        if unexpected or [k for k in missing if not k.startswith("norm")]:
            raise ValueError(f"{source}: state_dict mismatch: missing {missing}, unexpected {unexpected}")
        if ckpt.get("normalization"):
            model.set_normalization(ckpt["normalization"])
        model.metadata = dict(ckpt.get("metadata", {}))
        return model.eval()

    @classmethod
    def from_pretrained(cls, name_or_path: str | Path = "default", map_location: str | torch.device = "cpu"
                        ) -> MultiPathPP:
        """Load "default" (the shipped checkpoint), another name in checkpoints/, or a file path; in eval mode."""
        path = Path(name_or_path)
        if not path.suffix and not path.exists():
            path = CHECKPOINT_DIR / f"{name_or_path}.pt"
        if not path.exists():
            raise FileNotFoundError(f"no predictor checkpoint at {path}")
        ckpt = load_checkpoint(path, "predictor checkpoint", map_location)
        return cls.from_checkpoint(ckpt, str(path))


class RoadEncodingCache:
    """Road encodings per key (e.g. (scenario_id, agent)), reused until `refresh_interval` steps old.

    The road encoder depends on the agent's frame and state, so a cached encoding is an approximation
    that trades a little accuracy for skipping road features and the road encoder on most steps.
    """

    def __init__(self, refresh_interval: int = 10, max_entries: int = 100_000):
        self.refresh_interval = refresh_interval
        self.max_entries = max_entries
        self._store: dict[Hashable, tuple[int, torch.Tensor]] = {}

    def get(self, keys: Sequence[Hashable], steps: Sequence[int]) -> torch.Tensor | None:
        """Stacked encodings [B, W] when every key has one at most refresh_interval - 1 steps old, else None."""
        rows = []
        for key, step in zip(keys, steps):
            hit = self._store.get(key)
            if hit is None or not 0 <= int(step) - hit[0] < self.refresh_interval:
                return None
            rows.append(hit[1])
        return torch.stack(rows) if rows else None

    def put(self, keys: Sequence[Hashable], steps: Sequence[int], encodings: torch.Tensor) -> None:
        if len(self._store) + len(keys) > self.max_entries:
            self._store.clear()
        for key, step, enc in zip(keys, steps, encodings.detach()):
            self._store[key] = (int(step), enc)

    def clear(self) -> None:
        self._store.clear()

    def __len__(self) -> int:
        return len(self._store)
