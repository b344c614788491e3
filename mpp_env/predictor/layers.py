"""Set functions of MultiPath++: the context-gating (CG) block, MCG_N stacks, and ablation alternatives.

Every set function maps (elements [B, N, D], mask [B, N], context [B, C]) to
(elements' [B, N, D], pooled context' [B, D]), is permutation-equivariant in the elements and
invariant in the pooled output, and ignores masked elements.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["MLP", "CGBlock", "MCG", "MaxPoolSet", "DeepSet", "TransformerSet", "make_set_function", "masked_pool"]


class MLP(nn.Sequential):
    """(Linear, [LayerNorm], ReLU) x hidden -> Linear; `hidden=0` is a single Linear (+ReLU if `final_act`)."""

    def __init__(self, in_dim: int, out_dim: int, hidden: int = 1, width: int | None = None, final_act: bool = False,
                 layer_norm: bool = True):
        width = width or out_dim
        layers: list[nn.Module] = []
        dim = in_dim
        for _ in range(hidden):
            layers += [nn.Linear(dim, width)] + ([nn.LayerNorm(width)] if layer_norm else []) + [nn.ReLU()]
            dim = width
        layers.append(nn.Linear(dim, out_dim))
        if final_act:
            layers.append(nn.ReLU())
        super().__init__(*layers)


def masked_pool(x: torch.Tensor, mask: torch.Tensor | None, mode: str = "max") -> torch.Tensor:
    """Pool [B, N, D] over N ignoring masked elements; all-masked sets pool to zeros.

    No data-dependent Python branches (torch.func.vmap traces it): a mask is always applied when given.
    """
    if mask is None:
        return x.amax(1) if mode == "max" else x.mean(1)
    if mode == "max":
        return _masked_max(x, mask, _mask_bias(mask, x.dtype))
    m = mask.unsqueeze(-1)
    total = (x * m).sum(1)
    return total / m.sum(1).clamp(min=1)


def _mask_bias(mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """[B, N, 1]: 0 for kept elements, the dtype's lowest value for masked ones (added before a max: one fast
    elementwise add, where `where`/`masked_fill` with a broadcast mask are ~6x slower on CPU)."""
    return (~mask).unsqueeze(-1).to(dtype) * torch.finfo(dtype).min


def _masked_max(x: torch.Tensor, mask: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """Max over N of [B, N, D] skipping masked elements (bias from `_mask_bias`); all-masked rows give zeros."""
    pooled = (x + bias).amax(1)  # an all-masked row may reach -inf in float16 (x + lowest overflows)
    return torch.where(mask.any(1, keepdim=True), pooled, torch.zeros((), dtype=x.dtype, device=x.device))


class CGBlock(nn.Module):
    """Context gating: s'_i = MLP(s_i) * MLP(c), c' = pool_i(s'_i)."""

    def __init__(self, dim: int, context_dim: int | None = None, hidden: int = 1, pool: str = "max",
                 layer_norm: bool = True):
        super().__init__()
        self.element_mlp = MLP(dim, dim, hidden, layer_norm=layer_norm)
        self.context_mlp = MLP(context_dim or dim, dim, hidden, layer_norm=layer_norm)
        self.pool = pool

    def forward(
        self, s: torch.Tensor, mask: torch.Tensor | None, c: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if c is None:  # no context: the paper's all-ones context
            c = s.new_ones(s.shape[0], self.context_mlp[0].in_features)
        gated = self.element_mlp(s) * self.context_mlp(c).unsqueeze(1)
        if mask is not None:  # masked elements output zeros and never reach the pooled output
            gated = gated * mask.unsqueeze(-1)
        return gated, masked_pool(gated, mask, self.pool)


class MCG(nn.Module):
    """MCG_N: N CG blocks, each fed the running average of all previous outputs (the paper's skips).

    With `pooled_only` set, forward returns (None, pooled) and skips the last elements' average.
    Elements `s` may be [N, D], shared by every row of the context (the decoder's anchors): the first
    block's element MLP then runs once instead of once per row (same values, broadcast).
    """

    def __init__(self, dim: int, context_dim: int | None = None, num_blocks: int = 3, hidden: int = 1,
                 pool: str = "max", layer_norm: bool = True):
        super().__init__()
        context_dim = context_dim or dim
        # The first block sees the given context; later ones the running average of pooled outputs (width dim).
        self.blocks = nn.ModuleList(
            [CGBlock(dim, context_dim if i == 0 else dim, hidden, pool, layer_norm) for i in range(num_blocks)]
        )
        self.context_proj = nn.Linear(context_dim, dim) if context_dim != dim else nn.Identity()
        # Set by encoders that use only the pooled output: forward then returns (None, pooled), skipping
        # the last running average over the elements (identical pooled values, less work).
        self.pooled_only = False

    def forward(
        self, s: torch.Tensor, mask: torch.Tensor | None, c: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if c is None:
            if s.dim() == 2:
                raise ValueError("MCG: shared elements [N, D] need a context [B, C]")
            c = s.new_ones(s.shape[0], self.blocks[0].context_mlp[0].in_features)
        s_sum, c_sum = s, self.context_proj(c)
        s_avg, c_avg, c_in = s, c_sum, c
        last = len(self.blocks) - 1
        m = bias = None
        if mask is not None:
            m, bias = mask.unsqueeze(-1).to(s.dtype), _mask_bias(mask, s.dtype)
        for k, block in enumerate(self.blocks):
            if m is not None and block.pool == "max":
                s_new, c_new = self._masked_max_block(block, s_avg, mask, m, bias, c_in)
            else:
                s_new, c_new = block(s_avg, mask, c_in)
            c_sum = c_sum + c_new
            c_avg = c_sum * (1.0 / (k + 2))
            c_in = c_avg
            if k < last or not self.pooled_only:  # the last elements' average is only needed when returned
                s_sum = s_sum + s_new
                s_avg = s_sum * (1.0 / (k + 2))
            else:
                s_avg = None
        return s_avg, c_avg

    def _masked_max_block(self, block: CGBlock, s: torch.Tensor, mask: torch.Tensor, m: torch.Tensor,
                          bias: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`block(s, mask, c)` with max pooling, minus work the MCG does not need: with `pooled_only` the
        masked elements are never zeroed (elements interact only through the pooling, which skips them, so
        the pooled outputs are identical), and the mask is applied as a precomputed additive bias."""
        gated = block.element_mlp(s) * block.context_mlp(c).unsqueeze(1)
        pooled = _masked_max(gated, mask, bias)
        return (gated if self.pooled_only else gated * m), pooled


class MaxPoolSet(nn.Module):
    """Ablation: MLP([s_i, c]) then max pooling (PointNet style)."""

    def __init__(self, dim: int, context_dim: int | None = None, num_blocks: int = 3, hidden: int = 1,
                 pool: str = "max", layer_norm: bool = True):
        super().__init__()
        self.mlp = MLP(dim + (context_dim or dim), dim, max(num_blocks - 1, 0) + hidden, width=dim,
                       layer_norm=layer_norm)
        self.context_dim = context_dim or dim

    def forward(self, s, mask, c):
        if c is None:
            c = s.new_ones(s.shape[0], self.context_dim)
        out = self.mlp(torch.cat([s, c.unsqueeze(1).expand(-1, s.shape[1], -1)], -1))
        if mask is not None:
            out = out * mask.unsqueeze(-1)
        return out, masked_pool(out, mask, "max")


class DeepSet(nn.Module):
    """Ablation: pooled = rho([sum_i phi(s_i), c]) (Zaheer et al.); element i's output = psi([phi(s_i), pooled]),
    so that, as in an MCG, every element output sees the context (the decoder's anchors read the scene
    embedding through it; outputs of phi alone would ignore it). `pool="mean"` averages over the valid elements
    instead of summing (the sum keeps how many there are, the mean does not); any other value sums."""

    def __init__(self, dim: int, context_dim: int | None = None, num_blocks: int = 3, hidden: int = 1,
                 pool: str = "max", layer_norm: bool = True):
        super().__init__()
        self.mean = pool == "mean"
        self.context_dim = context_dim or dim
        self.phi = MLP(dim, dim, max(num_blocks - 1, 0) + hidden, width=dim, final_act=True, layer_norm=layer_norm)
        self.rho = MLP(dim + self.context_dim, dim, hidden, width=dim, layer_norm=layer_norm)
        self.psi = MLP(2 * dim, dim, hidden, width=dim, layer_norm=layer_norm)

    def forward(self, s, mask, c):
        if c is None:
            c = s.new_ones(s.shape[0], self.context_dim)
        if s.dim() == 2:  # elements shared by every row (the decoder's anchors)
            s = s.unsqueeze(0).expand(c.shape[0], -1, -1)
        phi = self.phi(s)
        if mask is not None:
            phi = phi * mask.unsqueeze(-1)
        total = phi.sum(1)
        if self.mean:
            count = mask.sum(1, keepdim=True).clamp(min=1).to(phi.dtype) if mask is not None else phi.shape[1]
            total = total / count
        pooled = self.rho(torch.cat([total, c], -1))
        out = self.psi(torch.cat([phi, pooled.unsqueeze(1).expand(-1, phi.shape[1], -1)], -1))
        if mask is not None:
            out = out * mask.unsqueeze(-1)
        return out, pooled


class TransformerSet(nn.Module):
    """Ablation: self-attention over the elements plus one context token; pooled = the context token."""

    def __init__(self, dim: int, context_dim: int | None = None, num_blocks: int = 3, hidden: int = 1,
                 pool: str = "max", layer_norm: bool = True):
        super().__init__()
        self.context_dim = context_dim or dim
        self.context_in = nn.Linear(self.context_dim, dim)
        heads = 4 if dim % 4 == 0 else 1
        layer = nn.TransformerEncoderLayer(dim, heads, dim_feedforward=2 * dim, dropout=0.0, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, num_blocks, enable_nested_tensor=False)

    def forward(self, s, mask, c):
        if c is None:
            c = s.new_ones(s.shape[0], self.context_dim)
        tokens = torch.cat([self.context_in(c).unsqueeze(1), s], 1)
        pad = None
        if mask is not None:
            pad = torch.cat([mask.new_zeros(mask.shape[0], 1), ~mask], 1)  # the context token is always present
        out = self.encoder(tokens, src_key_padding_mask=pad)
        elems = out[:, 1:]
        if mask is not None:
            elems = elems * mask.unsqueeze(-1)
        return elems, out[:, 0]


SET_FUNCTION_CLASSES = {"mcg": MCG, "maxpool": MaxPoolSet, "deepset": DeepSet, "transformer": TransformerSet}


def make_set_function(kind: str, dim: int, context_dim: int | None, num_blocks: int, hidden: int = 1,
                      pool: str = "max", layer_norm: bool = True) -> nn.Module:
    """A set function by config name ("mcg", "maxpool", "deepset", "transformer")."""
    if kind not in SET_FUNCTION_CLASSES:
        raise ValueError(f"unknown set function {kind!r}; known: {sorted(SET_FUNCTION_CLASSES)}")
    return SET_FUNCTION_CLASSES[kind](dim, context_dim, max(num_blocks, 1), hidden, pool, layer_norm)
