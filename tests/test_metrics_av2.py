"""mpp_env.metrics.argoverse against av2 0.3.6's metric functions (the committed fixture of
benchmarks/av2_metrics_parity.py: synthetic forecasts, av2's values per sample) and by hand."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mpp_env.metrics import argoverse as am
from mpp_env.metrics.forecasting import displacement_metrics

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "av2_metrics" / "forecasts.npz"


@pytest.mark.parametrize("k", [6, 1])
def test_equals_av2_per_sample(k):
    data = np.load(FIXTURE)
    ours = am.leaderboard_metrics(data["pred"], data["probs"], data["target"], k=k)
    assert len(data["pred"]) >= 200
    for key in ("min_ade", "min_fde", "miss", "brier_min_fde"):
        np.testing.assert_allclose(ours[key].astype(np.float64), data[f"av2_{key}_k{k}"].astype(np.float64),
                                   rtol=0, atol=1e-5, err_msg=f"K={k} {key}")


def test_leaderboard_min_ade_is_not_the_smallest_ade():
    data = np.load(FIXTURE)
    valid = np.ones(data["target"].shape[:2], bool)
    smallest = displacement_metrics(data["pred"], data["probs"], data["target"], valid, k=6).min_ade
    assert (np.abs(smallest - data["av2_min_ade_k6"]) > 1e-6).sum() >= 10
    assert (smallest <= data["av2_min_ade_k6"] + 1e-9).all()


def test_av2_keys_and_brier_of_one_mode():
    data = np.load(FIXTURE)
    out = am.av2_metrics(data["pred"], data["probs"], data["target"])
    assert sorted(out) == sorted(f"av2_{m}{k}" for m in ("minADE", "minFDE", "MR", "brier_minFDE") for k in (6, 1))
    assert out["av2_brier_minFDE1"] == pytest.approx(out["av2_minFDE1"])  # the kept mode is renormalised to p = 1
    assert out["av2_minADE6"] == pytest.approx(float(data["av2_min_ade_k6"].mean()))
    assert out["av2_brier_minFDE6"] == pytest.approx(float(data["av2_brier_min_fde_k6"].mean()))
