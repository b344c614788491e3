"""Argoverse 2 motion-forecasting leaderboard metrics (the definitions of av2 0.3.6's eval code).

Per agent, over the K most probable modes (K = 6 and K = 1 on the leaderboard), at every future step:
- minFDE: the smallest final displacement; the *minimum-FDE mode* is the first mode reaching it;
- minADE: the ADE of the minimum-FDE mode (not the smallest ADE, which metrics/forecasting.py reports);
- miss rate: minFDE > 2 m;
- brier-minFDE: minFDE + (1 - p)^2 with p the minimum-FDE mode's probability renormalised over the K kept
  modes (av2's `compute_brier_fde(..., normalize=True)`); for K = 1, p = 1 and brier-minFDE1 = minFDE1.
The rules themselves are `forecasting.displacement_metrics`; this module names them as the leaderboard
does. Checked against av2's functions by benchmarks/av2_metrics_parity.py and tests/test_metrics_av2.py.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mpp_env.metrics.forecasting import MISS_THRESHOLD_M, as_numpy, displacement_metrics

__all__ = ["LEADERBOARD_K", "av2_metrics", "leaderboard_metrics"]

LEADERBOARD_K = (6, 1)


def leaderboard_metrics(
    pred: Any, probs: Any, target: Any, valid: Any | None = None, k: int = 6
) -> dict[str, np.ndarray]:
    """Per-sample leaderboard values [B] at K = k: min_ade, min_fde, miss, brier_min_fde.

    pred [B,M,H,2], probs [B,M] (probabilities, not logs), target [B,H,2], valid [B,H] (all True when
    omitted; av2 scores complete futures, a partial one is scored over its valid steps, FDE at the last).
    """
    pred, target = as_numpy(pred), as_numpy(target)
    valid = np.ones(target.shape[:2], bool) if valid is None else as_numpy(valid).astype(bool)
    m = displacement_metrics(pred, as_numpy(probs), target, valid, k=k, miss_threshold=MISS_THRESHOLD_M)
    return {"min_ade": m.ade_of_min_fde, "min_fde": m.min_fde, "miss": m.miss, "brier_min_fde": m.brier_min_fde}


def av2_metrics(pred: Any, probs: Any, target: Any, valid: Any | None = None) -> dict[str, float]:
    """Leaderboard means over the samples with a valid future: av2_minADE{k}, av2_minFDE{k}, av2_MR{k},
    av2_brier_minFDE{k} for k = 6 and 1."""
    target = as_numpy(target)
    valid = np.ones(target.shape[:2], bool) if valid is None else as_numpy(valid).astype(bool)
    keep = valid.any(-1)
    out: dict[str, float] = {}
    for k in LEADERBOARD_K:
        per = leaderboard_metrics(pred, probs, target, valid, k=k)
        for key, name in (("min_ade", "minADE"), ("min_fde", "minFDE"), ("miss", "MR"),
                          ("brier_min_fde", "brier_minFDE")):
            values = per[key][keep].astype(np.float64)
            out[f"av2_{name}{k}"] = float(values.mean()) if values.size else float("nan")
    return out
