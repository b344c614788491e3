"""Mixture aggregation: never more modes than given, recovers well-separated clusters, differentiable, stable."""

import os

# Sleeping (not spinning) idle OpenMP threads: on a loaded shared CPU spinning made tiny LSTMs ~200x slower.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch
from helpers import random_gmm

from mpp_env.predictor.aggregation import aggregate_gmm, aggregate_mixture, greedy_coverage_centroids
from mpp_env.predictor.output import covariance_from_sigmas


def _clusters(b=2, per=10, h=8, centres=((0, 0), (30, 10), (-20, 25)), weights=(0.5, 0.3, 0.2), seed=0):
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0.1, 1, h)[:, None]
    mus, lw = [], []
    for (cx, cy), w in zip(centres, weights):
        line = t * torch.tensor([cx, cy], dtype=torch.float32)  # a straight trajectory towards the centre
        mus.append(line + 0.2 * torch.randn(b, per, h, 2, generator=g))
        lw.append(torch.full((b, per), w / per).log())
    means = torch.cat(mus, 1)
    log_w = torch.cat(lw, 1)
    sig = torch.full(means.shape[:-1], 0.5)
    return means, covariance_from_sigmas(sig, sig, torch.zeros_like(sig)), log_w


def test_recovers_well_separated_clusters_and_their_mass():
    means, cov, log_w = _clusters()
    out_mu, out_cov, out_lw, _ = aggregate_mixture(means, cov, log_w, num_modes=3, tau=2.0, em_iters=5)
    assert out_mu.shape == (2, 3, 8, 2) and out_cov.shape == (2, 3, 8, 2, 2)
    finals = out_mu[:, :, -1]
    for b in range(2):
        for (cx, cy), w in zip(((0, 0), (30, 10), (-20, 25)), (0.5, 0.3, 0.2)):
            d = (finals[b] - torch.tensor([cx, cy], dtype=torch.float32)).norm(dim=-1)
            j = int(d.argmin())
            assert d[j] < 0.5
            assert abs(float(out_lw[b, j].exp()) - w) < 0.02
    torch.testing.assert_close(out_lw.exp().sum(-1), torch.ones(2))


def test_never_increases_the_number_of_modes():
    means, cov, log_w = _clusters(per=1)  # 3 input modes
    for m in (1, 2, 3, 6):
        out_mu, out_cov, out_lw, _ = aggregate_mixture(means, cov, log_w, num_modes=m, em_iters=3)
        assert out_mu.shape[1] == min(m, 3) == out_lw.shape[1] == out_cov.shape[1]


def test_greedy_picks_the_heaviest_cluster_first_and_never_twice():
    means, _, log_w = _clusters()
    chosen, gains = greedy_coverage_centroids(means, log_w.exp(), 3, 2.0)
    assert chosen.shape == (2, 3)
    assert all(len(set(row.tolist())) == 3 for row in chosen)
    assert (chosen[:, 0] < 10).all()  # first cluster (mass 0.5) covered first
    assert torch.allclose(gains.sum(-1), torch.ones(2), atol=1e-4)


def test_fitted_covariances_positive_definite_and_include_spread():
    means, cov, log_w = _clusters()
    _, out_cov, _, _ = aggregate_mixture(means, cov, log_w, num_modes=3, em_iters=5)
    eig = torch.linalg.eigvalsh(out_cov)
    assert (eig > 0).all()
    assert (out_cov[..., 0, 0] >= 0.25 - 1e-4).all()  # at least the input variance 0.5^2


def test_differentiable_and_finite_with_large_coordinates():
    means, cov, log_w = _clusters()
    means = (means + 1e5).requires_grad_(True)
    log_w = log_w.clone().requires_grad_(True)
    out_mu, out_cov, out_lw, _ = aggregate_mixture(means, cov, log_w, num_modes=3, em_iters=5)
    assert torch.isfinite(out_mu).all() and torch.isfinite(out_cov).all()
    (out_mu.sum() + out_cov.sum() + out_lw.sum()).backward()
    assert torch.isfinite(means.grad).all() and torch.isfinite(log_w.grad).all()
    assert means.grad.abs().sum() > 0


def test_headings_averaged_on_the_circle():
    means, cov, log_w = _clusters(per=4, centres=((0, 0), (40, 0)), weights=(0.5, 0.5))
    headings = torch.where(torch.arange(8)[None, :, None] < 4, torch.tensor(3.1), torch.tensor(-3.1))
    headings = headings.expand(2, 8, 8).clone()
    headings[:, :4] = torch.tensor([3.1, -3.1, 3.1, -3.1])[None, :, None]
    _, _, _, out_h = aggregate_mixture(means, cov, log_w, 2, em_iters=3, headings=headings)
    assert (out_h.abs() > 3.0).all()  # mean of +-3.1 is pi, not 0


def _random_mixture(b=16, n=24, h=30, seed=3):
    """Far from the origin too (offset 100 m), wide sigma and correlation ranges."""
    return random_gmm(seed, b, n, h, step=3.0, offset=100.0, sigma_min=0.05, rho_max=0.9)


def test_inference_kernel_equals_the_differentiable_path():
    """Without gradients aggregate_gmm runs the numba kernel; with them the torch ops: same mixture."""
    means, sx, sy, rho, log_w, headings = _random_mixture()
    for em_iters in (0, 1, 3):
        for heads in (None, headings):
            with torch.no_grad():
                fast = aggregate_gmm(means, sx, sy, rho, log_w, 6, 2.0, em_iters, heads)
            grad_means = means.clone().requires_grad_(True)
            slow = aggregate_gmm(grad_means, sx, sy, rho, log_w, 6, 2.0, em_iters, heads)
            assert slow[0].requires_grad and not fast[0].requires_grad
            for name, a, b in zip(("means", "sx", "sy", "rho", "log_w", "headings"), fast, slow):
                if b is None:
                    assert a is None
                    continue
                assert a.shape == b.shape and a.dtype == b.dtype, name
                torch.testing.assert_close(a, b.detach(), atol=1e-5, rtol=1e-5, msg=name)


def test_inference_kernel_with_fewer_modes_than_asked():
    means, sx, sy, rho, log_w, _ = _random_mixture(b=3, n=4)
    with torch.no_grad():
        out = aggregate_gmm(means, sx, sy, rho, log_w, 6, 2.0, 2)
    assert out[0].shape == (3, 4, 30, 2) and torch.isfinite(out[0]).all()
    torch.testing.assert_close(out[4].exp().sum(-1), torch.ones(3))
