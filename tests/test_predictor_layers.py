"""CG / MCG / ablation set functions: permutation equivariance and invariance, masking, running-average skips."""

import os

# Sleeping (not spinning) idle OpenMP threads: on a loaded shared CPU spinning made tiny LSTMs ~200x slower.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest
import torch

from mpp_env.predictor.layers import MCG, CGBlock, make_set_function, masked_pool

KINDS = ["mcg", "maxpool", "deepset", "transformer"]


def _inputs(seed=0, b=3, n=7, d=16, c=8):
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(b, n, d, generator=g)
    mask = torch.rand(b, n, generator=g) > 0.3
    mask[:, 0] = True
    ctx = torch.randn(b, c, generator=g)
    return s, mask, ctx


@pytest.mark.parametrize("kind", KINDS)
def test_set_functions_permutation_equivariant_and_invariant(kind):
    torch.manual_seed(0)
    fn = make_set_function(kind, 16, 8, num_blocks=3).eval()
    s, mask, ctx = _inputs()
    perm = torch.randperm(s.shape[1])
    with torch.no_grad():
        out, pooled = fn(s, mask, ctx)
        out_p, pooled_p = fn(s[:, perm], mask[:, perm], ctx)
    torch.testing.assert_close(out_p, out[:, perm], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(pooled_p, pooled, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("kind", KINDS)
def test_set_functions_ignore_masked_elements(kind):
    torch.manual_seed(0)
    fn = make_set_function(kind, 16, 8, num_blocks=2).eval()
    s, mask, ctx = _inputs(1)
    garbage = torch.where(mask.unsqueeze(-1), s, torch.full_like(s, 1e3))
    with torch.no_grad():
        _, pooled = fn(s, mask, ctx)
        _, pooled_garbage = fn(garbage, mask, ctx)
    torch.testing.assert_close(pooled, pooled_garbage, atol=1e-4, rtol=1e-4)


def test_cg_block_is_gated_product_and_max_pool():
    torch.manual_seed(0)
    block = CGBlock(4, 3, hidden=0, pool="max")
    s, mask, ctx = _inputs(2, d=4, c=3)
    out, pooled = block(s, mask, ctx)
    expected = block.element_mlp(s) * block.context_mlp(ctx).unsqueeze(1) * mask.unsqueeze(-1)
    torch.testing.assert_close(out, expected)
    torch.testing.assert_close(pooled, masked_pool(expected, mask, "max"))


def test_cg_block_without_context_uses_all_ones():
    torch.manual_seed(0)
    block = CGBlock(4, 4, hidden=1)
    s, mask, _ = _inputs(3, d=4)
    a, _ = block(s, mask, None)
    b, _ = block(s, mask, torch.ones(s.shape[0], 4))
    torch.testing.assert_close(a, b)


def test_mcg_running_average_skips():
    torch.manual_seed(0)
    mcg = MCG(4, 4, num_blocks=2, hidden=0)
    s, mask, ctx = _inputs(4, d=4, c=4)
    out, pooled = mcg(s, mask, ctx)
    s1, c1 = mcg.blocks[0](s, mask, ctx)
    s_avg, c_avg = (s + s1) / 2, (ctx + c1) / 2
    s2, c2 = mcg.blocks[1](s_avg, mask, c_avg)
    torch.testing.assert_close(out, (s + s1 + s2) / 3)
    torch.testing.assert_close(pooled, (ctx + c1 + c2) / 3)


def test_masked_pool_all_masked_gives_zeros_and_mean_ignores_masked():
    x = torch.randn(2, 3, 4)
    mask = torch.tensor([[False, False, False], [True, False, True]])
    assert torch.equal(masked_pool(x, mask, "max")[0], torch.zeros(4))
    torch.testing.assert_close(masked_pool(x, mask, "mean")[1], (x[1, 0] + x[1, 2]) / 2)


def test_unknown_set_function_names_the_choices():
    with pytest.raises(ValueError, match="maxpool"):
        make_set_function("nope", 8, 8, 1)


def _stacked_mcg_copies(count: int = 3, **kwargs):
    torch.manual_seed(0)
    copies = [MCG(8, 6, **kwargs).eval() for _ in range(count)]
    params = {k: torch.stack([dict(c.named_parameters())[k].detach() for c in copies])
              for k, _ in copies[0].named_parameters()}
    return copies, params


@pytest.mark.parametrize("pooled_only", [False, True])
@pytest.mark.parametrize("mask_kind", ["partial", "all", "none", "empty_row"])
def test_mcg_vmaps_over_stacked_parameters(pooled_only, mask_kind):
    """torch.func.vmap over a stack of parameters (as torchrl's ensembles/losses do) traces an MCG block
    (no data-dependent Python branch) and gives each copy's own outputs."""
    copies, params = _stacked_mcg_copies(num_blocks=2, hidden=0)
    for c in copies:
        c.pooled_only = pooled_only
    s, mask, ctx = _inputs(5, d=8, c=6)
    mask = {"partial": mask, "all": torch.ones_like(mask), "none": None,
            "empty_row": torch.cat([torch.zeros_like(mask[:1]), mask[1:]])}[mask_kind]

    def run(p):
        elems, pooled = torch.func.functional_call(copies[0], p, (s, mask, ctx))
        return pooled if elems is None else (elems, pooled)

    result = torch.func.vmap(run)(params)
    elems, pooled = (None, result) if pooled_only else result
    for i, c in enumerate(copies):
        want_elems, want_pooled = c(s, mask, ctx)
        torch.testing.assert_close(pooled[i], want_pooled)
        if not pooled_only:
            torch.testing.assert_close(elems[i], want_elems)
    if mask_kind == "empty_row":  # an all-masked set: every block pools zeros, only the context remains
        for i, c in enumerate(copies):
            torch.testing.assert_close(pooled[i, 0], c.context_proj(ctx[:1])[0] / 3)


def test_mcg_vmaps_over_batched_inputs_with_masks():
    torch.manual_seed(0)
    mcg = MCG(8, 6, num_blocks=2, hidden=1).eval()
    s = torch.randn(4, 3, 5, 8)
    mask = torch.rand(4, 3, 5) > 0.4
    ctx = torch.randn(4, 3, 6)
    _, pooled = torch.func.vmap(lambda a, m, c: mcg(a, m, c))(s, mask, ctx)
    torch.testing.assert_close(pooled, torch.stack([mcg(s[i], mask[i], ctx[i])[1] for i in range(4)]))


def test_mcg_masked_elements_do_not_change_outputs_of_kept_ones():
    """The pooled-only fast path skips zeroing masked elements; kept elements and pooled values are unaffected."""
    torch.manual_seed(0)
    mcg = MCG(8, 6, num_blocks=3, hidden=0).eval()
    s, mask, ctx = _inputs(6, d=8, c=6)
    garbage = torch.where(mask.unsqueeze(-1), s, torch.full_like(s, 1e6))
    elems, pooled = mcg(s, mask, ctx)
    elems_g, pooled_g = mcg(garbage, mask, ctx)
    torch.testing.assert_close(pooled_g, pooled)
    torch.testing.assert_close(elems_g[mask], elems[mask])
    mcg.pooled_only = True
    _, pooled_fast = mcg(garbage, mask, ctx)
    torch.testing.assert_close(pooled_fast, pooled)


def test_mcg_shared_elements_equal_expanded_elements():
    """The decoder passes its anchors [L, W] once for all rows: same outputs as expanding them per row."""
    torch.manual_seed(0)
    mcg = MCG(8, 6, num_blocks=2, hidden=0).eval()
    anchors, ctx = torch.randn(5, 8), torch.randn(4, 6)
    shared, pooled = mcg(anchors, None, ctx)
    expanded, pooled_e = mcg(anchors.unsqueeze(0).expand(4, -1, -1), None, ctx)
    torch.testing.assert_close(shared, expanded)
    torch.testing.assert_close(pooled, pooled_e)
    with pytest.raises(ValueError, match="context"):
        mcg(anchors, None, None)
