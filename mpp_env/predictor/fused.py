"""Inference-only fused form of MultiPathPP's encoders and decoder, built from the model's weights.

The same float operations on the same values as the modules wherever a value reaches the output (the EM
aggregation amplifies rounding differences ~5x, so reassociating sums is not an option), minus work that does
not: the last CG block of a pooled-only MCG pools before gating (max_i g*e_i = g*max_i e_i for g >= 0, g*min_i e_i
for g < 0, exactly, since rounding is monotone), masked set elements are replaced by a valid one (invisible to a
max) instead of biasing every block, running-average factors that are powers of two move into the weights, the
decoder skips its MCG's unused pooled output and context projection, normalisation runs in place. No autograd.

Built from outside the model, one way: `FusedPredictor.from_model(model)` reads a `MultiPathPP`'s weights, and
`FastPredictor(model)` (what the env, the evaluation and the benchmarks call) serves the model's inference methods
through it with gradients off, rebuilding it whenever a weight or buffer changes, and through the model's own
modules otherwise (gradients on, or a config the fused form does not cover).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

if TYPE_CHECKING:
    from mpp_env.predictor.config import PredictorConfig
    from mpp_env.predictor.layers import MCG
    from mpp_env.predictor.model import MultiPathPP

__all__ = ["FastPredictor", "FusedPredictor"]


def _last_hidden(lstm: nn.LSTM, x: torch.Tensor) -> torch.Tensor:
    _, (h, _) = lstm(x)
    return h[-1]


def _first_valid_filled(s: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[B, N, D] with every masked element replaced by the row's first valid one (max pooling cannot tell)."""
    first = mask.to(s.dtype).argmax(1)
    return torch.where(mask.unsqueeze(-1), s, s.gather(1, first[:, None, None].expand(-1, 1, s.shape[-1])))


def _power_of_two(x: float) -> bool:
    return math.frexp(x)[0] == 0.5


def _accumulate(c_sum: torch.Tensor, pooled: torch.Tensor, keep: torch.Tensor | None, k: int
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """One MCG block's context update, shared by the padded and the compact layouts: the pooled set (zeroed for
    empty sets by `keep`) added to the running sum, and the running mean over the k + 2 contexts so far."""
    if keep is not None:
        pooled = pooled * keep
    c_sum = c_sum + pooled
    return c_sum, c_sum * (1.0 / (k + 2))


class _PooledMCG:
    """Pooled output of a max-pooling MCG whose CG MLPs are single Linears."""

    def __init__(self, mcg: MCG):
        self.blocks = []
        for k, block in enumerate(mcg.blocks):
            lin = block.element_mlp[0]
            # Block k sees s_sum * (1 / (k + 1)): the factor moves into the weight where that is exact.
            scale = 1.0 / (k + 1)
            folded = _power_of_two(scale)
            weight = lin.weight.detach() * scale if folded else lin.weight.detach()
            self.blocks.append((weight, lin.bias.detach(), None if folded else scale, block.context_mlp[0]))
        self.proj = None if isinstance(mcg.context_proj, nn.Identity) else mcg.context_proj
        self.context_dim = mcg.blocks[0].context_mlp[0].in_features

    def __call__(self, s: torch.Tensor, mask: torch.Tensor | None, c: torch.Tensor | None) -> torch.Tensor:
        """Pooled [B, D] of elements s [B, N, D] (left unchanged), mask [B, N] or None, context c [B, C] or None."""
        if c is None:  # the paper's all-ones context
            c = s.new_ones(s.shape[0], self.context_dim)
        keep = None
        if mask is not None and not bool(mask.all()):
            s = _first_valid_filled(s, mask)
            keep = mask.any(1, keepdim=True).to(s.dtype)
        c_sum = self.proj(c) if self.proj is not None else c
        s_sum, c_in, last = s, c, len(self.blocks) - 1
        for k, (weight, bias, scale, context) in enumerate(self.blocks):
            g = context(c_in)
            e = F.linear(s_sum if scale is None else s_sum * scale, weight, bias)
            if k == last:  # pooled before gating: no gated elements
                pooled = torch.where(g >= 0, g * e.amax(1), g * e.amin(1))
            else:
                gated = e.mul_(g.unsqueeze(1))
                pooled = gated.amax(1)
                s_sum = gated.add_(s_sum)
            c_sum, c_in = _accumulate(c_sum, pooled, keep, k)
        return c_in

    def compact(self, s: torch.Tensor, row: torch.Tensor, fill: torch.Tensor, keep: torch.Tensor | None,
                c: torch.Tensor) -> torch.Tensor:
        """`self(padded, mask, c)` from the valid elements alone: s [V, D] (left unchanged), row [V] the set of each,
        fill [B, N] the index into s of each slot (masked slots: a valid element of the same set, any row where
        none), keep [B, 1] (0 for sets without elements) or None. Element-wise work and the element Linears run on
        the V valid elements only; each pooling reads them back into the [B, N] layout (`s[fill]`), which holds
        the same values as the padded call's filled elements: the same pooled output."""
        c_sum = self.proj(c) if self.proj is not None else c
        s_sum, c_in, last = s, c, len(self.blocks) - 1
        flat, shape = fill.reshape(-1), fill.shape + (s.shape[-1],)
        for k, (weight, bias, scale, context) in enumerate(self.blocks):
            g = context(c_in)
            e = F.linear(s_sum if scale is None else s_sum * scale, weight, bias)
            if k == last:
                spread = e.index_select(0, flat).view(shape)  # [B, N, D]
                pooled = torch.where(g >= 0, g * spread.amax(1), g * spread.amin(1))
            else:
                gated = e.mul_(g.index_select(0, row))
                pooled = gated.index_select(0, flat).view(shape).amax(1)
                s_sum = gated.add_(s_sum)
            c_sum, c_in = _accumulate(c_sum, pooled, keep, k)
        return c_in


class FusedPredictor:
    """The fused inference path of one MultiPathPP's weights: `encode(batch)` and `decode(embedding)`."""

    @staticmethod
    def supports(cfg: PredictorConfig) -> bool:
        """Configs it covers: MCG set functions with max pooling and single-Linear CG MLPs, MLP neighbours without
        LayerNorm (the small preset and its MCG-depth, anchor, head and trajectory variants)."""
        return (cfg.set_function == "mcg" and cfg.pool == "max" and cfg.mlp_layers == 0 and not cfg.layer_norm
                and cfg.neighbor_encoder == "mlp")

    @classmethod
    def from_model(cls, model: MultiPathPP) -> FusedPredictor:
        """The fused form of the model's current weights (check `supports(model.cfg)` first)."""
        return cls(model)

    @torch.no_grad()
    def __init__(self, model: MultiPathPP):
        with torch.inference_mode(False):
            cfg = model.cfg
            self.norm = {name: tuple(getattr(model, f"norm_{name}_{stat}") for stat in ("mean", "std", "low", "high"))
                         for name in ("history", "history_diff", "neighbors", "av", "road")}
            # float32 CPU statistics as numpy (mean, std, low, high) for the normalisation kernel
            self._norm_arrays = {name: tuple(np.ascontiguousarray(t.detach().numpy()) for t in stats)
                                 for name, stats in self.norm.items()
                                 if all(t.dtype == torch.float32 and t.device.type == "cpu" for t in stats)}
            hist = model.history_encoder
            self.history = hist
            self.point_set = _PooledMCG(hist.point_set) if hist.use_mcg else None
            inter = model.interaction_encoder
            self.interaction = inter
            self.interaction_set = _PooledMCG(inter.set) if inter is not None else None
            road = model.road_encoder
            self.road = road
            self.road_set = _PooledMCG(road.set) if road is not None else None
            self.decoder = None
            if cfg.decoder_blocks == 1:
                dec = model.decoder
                anchors = dec.anchor_embeddings().detach()  # [E, L, W]
                heads = []
                for head, (mcg, out) in enumerate(zip(dec.sets, dec.outs)):
                    block = mcg.blocks[0]
                    # The anchors' element MLP is the same for every row; s_avg = (a + e * g) / 2: the 1/2 goes
                    # into the output MLP's first weight (exact: a power of two).
                    element = block.element_mlp(anchors[head]).detach()
                    # The output layer's P + 1 rows padded with zero rows to a multiple of 8: MKL's GEMM is ~20%
                    # faster at 152 outputs than at 151 here, and the real columns come out bit for bit the same.
                    w2, b2 = out[2].weight.detach(), out[2].bias.detach()
                    pad = -w2.shape[0] % 8
                    if pad:
                        w2 = torch.cat([w2, w2.new_zeros(pad, w2.shape[1])])
                        b2 = torch.cat([b2, b2.new_zeros(pad)])
                    heads.append((anchors[head], element, block.context_mlp[0], out[0].weight.detach() * 0.5,
                                  out[0].bias.detach(), w2, b2))
                self.decoder = heads
                self.decoder_outputs = dec.outs[0][2].out_features  # P + 1 (the rest is padding)

    # ---- encoders ------------------------------------------------------------------------
    def _normalised(self, batch: dict[str, torch.Tensor], name: str, valid_key: str) -> torch.Tensor:
        """valid * (clip(x, low, high) - mean) / std, the same operations as MultiPathPP.normalize: float32 CPU
        inputs through one kernel pass (fused_kernels.normalise_rows, bit-identical), others in place in torch."""
        mean, std, low, high = self.norm[name]
        x, valid = batch[name], batch[valid_key]
        stats = self._norm_arrays.get(name)
        if stats is not None and x.dtype == torch.float32 and x.device.type == "cpu" and valid.dtype == torch.bool:
            from mpp_env.predictor.fused_kernels import normalise_rows

            width = x.shape[-1]
            out = normalise_rows(x.detach().contiguous().numpy().reshape(-1, width),
                                 valid.contiguous().numpy().reshape(-1), *stats)
            return torch.from_numpy(out).view(x.shape)
        x = torch.clamp(x.to(mean.dtype), low, high)
        return x.sub_(mean).div_(std).mul_(valid.unsqueeze(-1).to(x.dtype))

    def state(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The history encoder's state embedding [B, S] of a raw (unnormalised) batch."""
        hist = self.history
        history = self._normalised(batch, "history", "history_valid")
        diff = self._normalised(batch, "history_diff", "history_valid")
        parts = [_last_hidden(hist.state_lstm, history), _last_hidden(hist.diff_lstm, diff)]
        if self.point_set is not None:
            points = torch.cat([history, hist.time_features.expand(history.shape[0], -1, -1)], -1)
            parts.append(self.point_set(hist.point_in(points), batch["history_valid"], None))
        return torch.cat(parts, -1)

    def interaction_encoding(self, batch: dict[str, torch.Tensor], state: torch.Tensor) -> torch.Tensor:
        """InteractionEncoder.forward on the raw batch."""
        inter = self.interaction
        first, second = inter.neighbor_in[0], inter.neighbor_in[2]
        context = torch.cat([state, _last_hidden(inter.av_lstm, self._normalised(batch, "av", "av_valid"))], -1)
        mask = batch["neighbors_mask"]
        b, k, t, f = batch["neighbors"].shape
        flat = mask.reshape(-1)
        valid = flat.nonzero().squeeze(1)
        # Masked neighbour slots only ever repeat a valid one (the pooling cannot tell): the neighbour MLP and the
        # set function's element work run on the valid slots alone (~30% of the slots are empty on the default
        # data). Not below 4 valid rows, where MKL's GEMM takes another path whose rows round differently.
        if 4 <= valid.numel() < flat.numel():
            sub = {"neighbors": batch["neighbors"].reshape(b * k, t, f).index_select(0, valid),
                   "neighbors_valid": batch["neighbors_valid"].reshape(b * k, t).index_select(0, valid)}
            nb = self._normalised(sub, "neighbors", "neighbors_valid").view(-1, t * f)
            elems = F.linear(F.linear(nb, first.weight, first.bias).relu_(), second.weight, second.bias)
            slot = (flat.cumsum(0) - 1).view(b, k)  # the index in `valid` of each valid slot
            first_valid = slot.gather(1, mask.to(torch.uint8).argmax(1, keepdim=True)).clamp_(min=0)
            fill = torch.where(mask, slot, first_valid)
            keep = mask.any(1, keepdim=True).to(elems.dtype)
            return self.interaction_set.compact(elems, valid // k, fill, keep, context)
        nb = self._normalised(batch, "neighbors", "neighbors_valid")
        elems = F.linear(F.linear(nb.view(b, k, t * f), first.weight, first.bias).relu_(), second.weight, second.bias)
        return self.interaction_set(elems, mask, context)

    def road_encoding(self, batch: dict[str, torch.Tensor], state: torch.Tensor) -> torch.Tensor:
        """RoadEncoder.forward on the raw batch: road encodings [B, W]."""
        lin = self.road.segment_in[0]
        elems = F.linear(self._normalised(batch, "road", "road_mask"), lin.weight, lin.bias).relu_()
        return self.road_set(elems, batch["road_mask"], state)

    def encode(self, batch: dict[str, torch.Tensor], road_encoding: torch.Tensor | None = None,
               state: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(embedding [B, D], road encoding or None), as MultiPathPP.encode on the raw batch (`state`: its
        state embedding when already computed)."""
        state = self.state(batch) if state is None else state
        parts = [state]
        if self.interaction is not None:
            parts.append(self.interaction_encoding(batch, state))
        road = None
        if self.road is not None:
            road = road_encoding if road_encoding is not None else self.road_encoding(batch, state)
            parts.append(road.to(state.dtype))
        return torch.cat(parts, -1), road

    # ---- decoder -------------------------------------------------------------------------
    def decode(self, embedding: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(params [B, E, L, P], logits [B, E, L]) as AnchorDecoder.forward (one-block decoder MCGs only)."""
        outs = []
        for anchors, element, context, w1, b1, w2, b2 in self.decoder:
            s_sum = (element * context(embedding).unsqueeze(1)).add_(anchors)  # [B, L, W]
            outs.append(F.linear(F.linear(s_sum, w1, b1).relu_(), w2, b2))
        raw = torch.stack(outs, 1)  # [B, E, L, P + 1 + padding]: later stages are fastest on this layout
        last = self.decoder_outputs - 1
        return raw[..., :last], raw[..., last]


class FastPredictor:
    """A MultiPathPP's inference methods (`forward`, `state_embedding`, `road_encodings`, `encode`, `decode`) through
    the fused form of its current weights where that applies, through its modules otherwise; the same outputs to
    ~1e-6 (tests/test_predictor_fused.py). Any other attribute is the model's (`cfg`, `road_encoder`, ...)."""

    def __init__(self, model: MultiPathPP):
        self.model = model
        self._fused: tuple[tuple, FusedPredictor] | None = None

    def fused(self) -> FusedPredictor | None:
        """The fused form of the current weights (rebuilt when `model.weights_version()` changes), or None where it
        does not apply: gradients on (training needs the modules' graph) or a config it does not cover."""
        if torch.is_grad_enabled() or not FusedPredictor.supports(self.model.cfg):
            return None
        version = self.model.weights_version()
        if self._fused is None or self._fused[0] != version:
            self._fused = (version, FusedPredictor.from_model(self.model))
        return self._fused[1]

    def __call__(self, batch: dict[str, torch.Tensor], road_encoding: torch.Tensor | None = None,
                 aggregate: bool | None = None):
        """MultiPathPP.forward."""
        embedding, road = self.encode(batch, road_encoding)
        return self.decode(embedding, batch["current_speed"], batch["agent_size"], aggregate, road)

    forward = __call__

    def state_embedding(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """MultiPathPP.state_embedding."""
        fused = self.fused()
        return fused.state(batch) if fused is not None else self.model.state_embedding(batch)

    def road_encodings(self, batch: dict[str, torch.Tensor], state: torch.Tensor | None = None) -> torch.Tensor:
        """MultiPathPP.road_encodings."""
        fused = self.fused()
        if fused is None:
            return self.model.road_encodings(batch, state)
        return fused.road_encoding(batch, fused.state(batch) if state is None else state)

    def encode(self, batch: dict[str, torch.Tensor], road_encoding: torch.Tensor | None = None,
               state: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """MultiPathPP.encode of a raw batch."""
        fused = self.fused()
        if fused is None:
            return self.model.encode(batch, road_encoding, state=state)
        return fused.encode(batch, road_encoding, state)

    def decode(self, embedding: torch.Tensor, current_speed: torch.Tensor, agent_size: torch.Tensor,
               aggregate: bool | None = None, road_encoding: torch.Tensor | None = None):
        """MultiPathPP.decode."""
        fused = self.fused()
        if fused is None or not fused.decoder:
            return self.model.decode(embedding, current_speed, agent_size, aggregate, road_encoding)
        params, logits = fused.decode(embedding)
        return self.model.outputs(embedding, params, logits, current_speed, agent_size, aggregate, road_encoding)

    def __getattr__(self, name: str):
        if name.startswith("__") or name in ("model", "_fused"):  # copy/pickle probes before __init__ ran
            raise AttributeError(name)
        return getattr(self.model, name)

    def __getstate__(self) -> dict:
        return {"model": self.model, "_fused": None}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
