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
