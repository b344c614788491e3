"""Seeded percentile-bootstrap confidence intervals over scenarios, and paired differences between agents.

Scenarios are the resampled unit (an agent's per-scenario values, already averaged over seeds): two
agents evaluated on the same scenarios are compared by resampling the per-scenario differences, which
removes the between-scenario variance that unpaired intervals would carry.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

CONFIDENCE = 0.95
RESAMPLES = 4000


def bootstrap_means(values: np.ndarray, resamples: int = RESAMPLES, seed: int = 0) -> np.ndarray:
    """Means [resamples] of `values [S]` resampled with replacement (one vectorised draw, seeded)."""
    values = np.asarray(values, np.float64).reshape(-1)
    if values.size == 0:
        raise ValueError("bootstrap of an empty sample")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, values.size, size=(resamples, values.size))
    return values[idx].mean(1)


def bootstrap_ci(values: np.ndarray, confidence: float = CONFIDENCE, resamples: int = RESAMPLES, seed: int = 0
                 ) -> tuple[float, float, float]:
    """(mean, lo, hi): the sample mean and its percentile-bootstrap interval (widened to contain the mean)."""
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    values = np.asarray(values, np.float64).reshape(-1)
    means = bootstrap_means(values, resamples, seed)
    alpha = 0.5 * (1.0 - confidence)
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    mean = float(values.mean())
    return mean, float(min(lo, mean)), float(max(hi, mean))


def summarize(per_scenario: Mapping[str, np.ndarray], confidence: float = CONFIDENCE, seed: int = 0
              ) -> dict[str, dict[str, float | list[float]]]:
    """{metric: {"mean": x, "ci": [lo, hi]}} of per-scenario values."""
    out: dict[str, dict[str, float | list[float]]] = {}
    for name, values in per_scenario.items():
        mean, lo, hi = bootstrap_ci(values, confidence, seed=seed)
        out[name] = {"mean": mean, "ci": [lo, hi]}
    return out


def paired_difference(a: np.ndarray, b: np.ndarray, confidence: float = CONFIDENCE, resamples: int = RESAMPLES,
                      seed: int = 0) -> dict[str, float | list[float]]:
    """Mean of a - b over paired scenarios with its bootstrap interval, and the share of resamples above 0.

    `p_greater` near 1 (or 0) says a is higher (lower) than b in nearly every resample; the interval
    excluding 0 is the usual reading of "significant at 1 - confidence".
    """
    a, b = np.asarray(a, np.float64).reshape(-1), np.asarray(b, np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"paired samples differ in size: {a.size} vs {b.size}")
    diff = a - b
    mean, lo, hi = bootstrap_ci(diff, confidence, resamples, seed)
    means = bootstrap_means(diff, resamples, seed)
    return {"mean": mean, "ci": [lo, hi], "p_greater": float((means > 0).mean()),
            "wins": int((diff > 0).sum()), "losses": int((diff < 0).sum()), "ties": int((diff == 0).sum())}
