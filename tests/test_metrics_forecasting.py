"""Track-rate forecasting metrics (minADE/minFDE/miss/brier, realism) against hand-computed cases. The Waymo
metrics are tested in test_metrics_waymo.py, the Argoverse 2 leaderboard's in test_metrics_av2.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mpp_env.metrics import forecasting as fm

# ---- hand-computed cases ----------------------------------------------------------------


def _line(vx: float, vy: float = 0.0, h: int = 4, dt: float = 1.0) -> np.ndarray:
    t = np.arange(1, h + 1)[:, None] * dt
    return (t * np.array([vx, vy])).astype(np.float64)


def test_ade_fde_and_min_over_modes_by_hand():
    target = _line(1.0)[None]  # (1,0),(2,0),(3,0),(4,0)
    pred = np.stack([target[0] + [0, 1.0], target[0] + [0, 3.0]])[None]  # offsets 1 and 3 m
    valid = np.ones((1, 4), bool)
    ade, fde = fm.displacement_errors(pred, target, valid)
    np.testing.assert_allclose(ade, [[1.0, 3.0]])
    np.testing.assert_allclose(fde, [[1.0, 3.0]])
    m = fm.displacement_metrics(pred, np.array([[0.25, 0.75]]), target, valid, k=6)
    assert m.min_ade[0] == pytest.approx(1.0) and m.min_fde[0] == pytest.approx(1.0)
    assert not m.miss[0]
    assert m.brier_min_fde[0] == pytest.approx(1.0 + 0.75**2)  # best mode has p = 0.25
    top = fm.displacement_metrics(pred, np.array([[0.25, 0.75]]), target, valid, k=1)
    assert top.min_fde[0] == pytest.approx(3.0) and top.miss[0]  # top mode is the 3 m one


def test_invalid_steps_are_skipped_and_fde_uses_last_valid_step():
    target = _line(1.0)[None]
    pred = (target + np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 2.0], [0.0, 10.0]]))[:, None]
    valid = np.array([[True, True, True, False]])
    ade, fde = fm.displacement_errors(pred, target, valid)
    assert ade[0, 0] == pytest.approx(2.0 / 3.0) and fde[0, 0] == pytest.approx(2.0)
    ade, fde = fm.displacement_errors(pred, target, np.zeros((1, 4), bool))
    assert np.isnan(ade).all() and np.isnan(fde).all()


def test_top_k_keeps_the_most_probable_modes():
    pred = np.arange(8, dtype=float)[None, :, None, None] * np.ones((1, 8, 3, 2))
    probs = np.array([[0.01, 0.3, 0.02, 0.2, 0.03, 0.1, 0.04, 0.3]])
    top, p, idx = fm.top_k_modes(pred, probs, 3)
    assert idx.tolist() == [[1, 7, 3]] and top.shape == (1, 3, 3, 2) and p[0, 0] == 0.3


def test_probabilities_from_log_probs_and_torch_inputs():
    lp = torch.log(torch.tensor([[0.2, 0.8]]))
    np.testing.assert_allclose(fm.probabilities(lp), [[0.2, 0.8]], rtol=1e-6)


def test_forecasting_metrics_keys_and_perfect_prediction():
    rng = np.random.default_rng(0)
    b, h = 5, 30
    target = np.cumsum(rng.normal(1.0, 0.1, (b, h, 2)), axis=1)
    pred = np.repeat(target[:, None], 6, 1) + np.arange(6)[None, :, None, None]
    valid = np.ones((b, h), bool)
    out = fm.forecasting_metrics(pred, np.log(np.full((b, 6), 1 / 6)), target, valid, dt=0.1,
                                 agent_length=np.full(b, 4.5))
    for key in ("num_samples", "minADE6", "minFDE6", "miss_rate6", "brier_minFDE6", "minADE1", "minFDE1",
                "brier_minFDE1", "tri_h", "tri_c", "tri_hc"):
        assert key in out
    assert not any(key.startswith("womd") or key == "overlap_rate" for key in out)  # metrics/waymo.py's
    assert out["num_samples"] == 5 and out["minFDE6"] == pytest.approx(0.0)
    assert out["brier_minFDE1"] == pytest.approx(out["minFDE1"])  # one kept mode: p renormalised to 1


def test_ade_of_the_min_fde_mode_differs_from_the_smallest_ade():
    target = _line(1.0)[None]
    close_early = target[0] + np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 1.5]])  # ADE 0.375, FDE 1.5
    close_late = target[0] + np.array([[0.0, 1.0]] * 3 + [[0.0, 0.5]])  # ADE 0.875, FDE 0.5
    m = fm.displacement_metrics(np.stack([close_early, close_late])[None], np.array([[0.5, 0.5]]), target,
                                np.ones((1, 4), bool))
    assert m.min_ade[0] == pytest.approx(0.375) and m.min_fde[0] == pytest.approx(0.5)
    assert m.ade_of_min_fde[0] == pytest.approx(0.875)


# ---- realism ------------------------------------------------------------------------------


def _circle(radius: float, speed: float, h: int = 30, dt: float = 0.1) -> np.ndarray:
    ang = speed * dt * np.arange(1, h + 1) / radius
    return np.stack([radius * np.sin(ang), radius * (1 - np.cos(ang))], -1)


def test_trajectory_realism_flags():
    """Checked every 0.5 s: smooth paths pass, over-tight turns and swerves are flagged."""
    straight = _line(10.0, h=30, dt=0.1)
    wide = _circle(30.0, 8.0)  # curvature 0.033, yaw rate 0.27 rad/s: realistic
    tight = _circle(2.0, 5.0)  # curvature 0.5 > tan(0.6)/2.7, yaw rate 2.5 rad/s
    zigzag = _line(5.0, h=30, dt=0.1)
    zigzag[1::2, 1] += 1.5  # +-1.5 m every 0.5 s at 5 m/s: 60 degree swerves
    stopped = np.zeros((30, 2))
    pred = np.stack([straight, wide, tight, zigzag, stopped])[:, None]
    tri = fm.trajectory_realism(pred, 0.1, np.full(5, 4.5))
    assert tri["tri_c"][:, 0].tolist() == [False, False, True, True, False]
    assert tri["tri_h"][:, 0].tolist() == [False, False, True, True, False]
    # Predicted headings that point sideways while moving straight: a heading (slip) violation only.
    tri = fm.trajectory_realism(pred[:1], 0.1, [4.5], headings=np.full((1, 1, 30), np.pi / 2))
    assert tri["tri_h"][0, 0] and not tri["tri_c"][0, 0] and tri["tri_hc"][0, 0]
