"""The optimised EM aggregation against a slow, direct recomputation (explicit 2x2 inverses, float64, loops)."""

from __future__ import annotations

import math

import torch
from helpers import random_gmm

from mpp_env.predictor.aggregation import aggregate_gmm, greedy_coverage_centroids


def _inputs(seed: int, b: int = 4, n: int = 24, h: int = 30):
    return random_gmm(seed, b, n, h)


def _slow_greedy(mu: torch.Tensor, p: torch.Tensor, m: int, tau: float) -> list[int]:
    """Greedy coverage for one row with Python loops."""
    n, h = mu.shape[:2]
    dist = [[float(((mu[i] - mu[j]) ** 2).sum(-1).mean().sqrt()) for j in range(n)] for i in range(n)]
    free, chosen = p.tolist(), []
    for _ in range(m):
        gains = [-1.0 if j in chosen else sum(free[i] for i in range(n) if dist[i][j] <= tau) + 1e-6 * float(p[j])
                 for j in range(n)]
        pick = max(range(n), key=lambda j: gains[j])
        chosen.append(pick)
        free = [0.0 if dist[i][pick] <= tau else free[i] for i in range(n)]
    return chosen


def _slow_em(mu, cov, p, chosen, gains, iters):
    """EM of the paper's Appendix A for one row, float64, explicit 2x2 inverses per step."""
    mx, sx = mu[chosen].clone(), cov[chosen].clone()
    q = gains.clamp(min=1e-6) / gains.clamp(min=1e-6).sum()
    resp = None
    for _ in range(iters):
        d = mu[:, None] - mx[None]  # [n, M, H, 2]
        inv = torch.linalg.inv(sx)  # [M, H, 2, 2]
        maha = torch.einsum("nmhi,mhij,nmhj->nm", d, inv, d)
        logdet = torch.logdet(sx).sum(-1)
        logn = -0.5 * (maha + logdet + 2 * mu.shape[1] * math.log(2 * math.pi))
        resp = torch.softmax(q.log() + logn, -1)
        w = p[:, None] * resp
        qn = w.sum(0)
        mx = torch.einsum("nm,nhi->mhi", w, mu) / qn[:, None, None]
        d = mu[:, None] - mx[None]
        outer = d[..., :, None] * d[..., None, :]
        sx = torch.einsum("nm,nmhij->mhij", w, cov[:, None] + outer) / qn[:, None, None, None]
        sx = sx + 1e-4 * torch.eye(2, dtype=sx.dtype)
        q = qn / qn.sum()
    return mx, sx, q.log(), resp


def test_greedy_matches_loop_reference():
    means, _, _, _, logw, _ = _inputs(1)
    p = torch.softmax(logw, -1)
    chosen, _ = greedy_coverage_centroids(means, p, 6, 2.0)
    for r in range(means.shape[0]):
        assert chosen[r].tolist() == _slow_greedy(means[r].double(), p[r].double(), 6, 2.0)


def test_aggregate_matches_slow_em():
    means, sx, sy, rho, logw, heads = _inputs(2)
    out_m, out_sx, out_sy, out_rho, out_lq, out_h = aggregate_gmm(means, sx, sy, rho, logw, 6, 2.0, 2, heads)
    p = torch.softmax(logw, -1)
    centre = means.mean(1, keepdim=True)
    chosen, gains = greedy_coverage_centroids(means - centre, p, 6, 2.0)
    off = rho * sx * sy
    cov = torch.stack([torch.stack([sx * sx, off], -1), torch.stack([off, sy * sy], -1)], -2).double()
    for r in range(means.shape[0]):
        mu = (means[r] - centre[r]).double()
        mx, s, lq, resp = _slow_em(mu, cov[r], p[r].double(), chosen[r], gains[r].double(), 2)
        torch.testing.assert_close(out_m[r].double(), mx + centre[r].double(), atol=1e-4, rtol=0)
        torch.testing.assert_close(out_sx[r].double(), s[..., 0, 0].sqrt(), atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(out_sy[r].double(), s[..., 1, 1].sqrt(), atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(out_rho[r].double(), s[..., 0, 1] / (s[..., 0, 0] * s[..., 1, 1]).sqrt(),
                                   atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(out_lq[r].double(), lq, atol=1e-4, rtol=0)
        w = p[r].double()[:, None] * resp
        h = torch.atan2(w.T @ torch.sin(heads[r].double()), w.T @ torch.cos(heads[r].double()))
        torch.testing.assert_close(out_h[r].double(), h, atol=1e-4, rtol=0)


def test_mcg_pooled_only_gives_identical_pooled_output():
    from mpp_env.predictor.layers import MCG

    torch.manual_seed(0)
    mcg = MCG(16, 8, num_blocks=3, hidden=0).eval()
    s, c = torch.randn(5, 7, 16), torch.randn(5, 8)
    mask = torch.rand(5, 7) > 0.3
    elems, pooled = mcg(s, mask, c)
    mcg.pooled_only = True
    none, pooled_fast = mcg(s, mask, c)
    assert none is None and elems.shape == s.shape
    assert torch.equal(pooled, pooled_fast)


def test_encoders_mark_only_discarded_sets_pooled_only():
    from mpp_env.predictor import MultiPathPP

    model = MultiPathPP("small")
    assert model.road_encoder.set.pooled_only and model.interaction_encoder.set.pooled_only
    assert model.history_encoder.point_set.pooled_only
    assert not any(s.pooled_only for s in model.decoder.sets)  # the decoder needs the anchors' outputs


def test_elu_plus_one_equals_elu():
    from torch.nn import functional as F

    from mpp_env.predictor.trajectory import _elu_plus_one

    x = torch.linspace(-30, 30, 10_001)
    torch.testing.assert_close(_elu_plus_one(x), F.elu(x) + 1, atol=1e-7, rtol=1e-6)
    assert (_elu_plus_one(x) > 0).all()


def test_aggregation_in_float64_matches_float64_inputs():
    """float32 inputs are aggregated in float64 internally: the same result as handing it float64 inputs."""
    means, sx, sy, rho, logw, heads = _inputs(3)
    out32 = aggregate_gmm(means, sx, sy, rho, logw, 6, 2.0, 2, heads)
    out64 = aggregate_gmm(*(t.double() for t in (means, sx, sy, rho, logw)), 6, 2.0, 2, heads.double())
    for a, b in zip(out32, out64):
        assert a.dtype == torch.float32
        torch.testing.assert_close(a.double(), b, atol=1e-5, rtol=1e-6)
