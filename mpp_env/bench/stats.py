"""Seeded percentile-bootstrap confidence intervals over scenarios, and paired differences between agents.

Scenarios are the resampled unit (an agent's per-scenario values, already averaged over seeds): two
agents evaluated on the same scenarios are compared by resampling the per-scenario differences, which
removes the between-scenario variance that unpaired intervals would carry.

An agent can also be a group of R checkpoints of one training recipe trained with different seeds: its
values are then [R, scenarios] (each checkpoint's per-scenario values) and its headline mean averages
over them. Its intervals come from a hierarchical bootstrap, so they cover the training seed as well as
the scene: every resample draws R training seeds with replacement and, independently, the scenes with
replacement, and takes the mean over the drawn (training seed, scene) cells. A paired difference
resamples the scenes once for both sides (the pairing over scenes); the training seeds of the two sides
are drawn as one index when both are groups of the same size R (checkpoint i of one side paired with
checkpoint i of the other, e.g. an agent and its own forecast arm), else independently for each side (a
single checkpoint, R = 1, always draws itself). Resampling with replacement is drawn as multinomial
counts, so a resample is a weighted mean and nothing of size resamples x R x S is built. With R = 1 on
both sides every function here reduces to the scene-only bootstrap, draw for draw.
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


def _interval(means: np.ndarray, mean: float, confidence: float) -> tuple[float, float, float]:
    """(mean, lo, hi) of a bootstrap distribution `means`, the interval widened to contain `mean`."""
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    alpha = 0.5 * (1.0 - confidence)
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return mean, float(min(lo, mean)), float(max(hi, mean))


def bootstrap_ci(values: np.ndarray, confidence: float = CONFIDENCE, resamples: int = RESAMPLES, seed: int = 0
                 ) -> tuple[float, float, float]:
    """(mean, lo, hi): the sample mean and its percentile-bootstrap interval (widened to contain the mean)."""
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    values = np.asarray(values, np.float64).reshape(-1)
    means = bootstrap_means(values, resamples, seed)
    return _interval(means, float(values.mean()), confidence)


def _weights(rng: np.random.Generator, n: int, resamples: int) -> np.ndarray:
    """[resamples, n] weights of n items resampled n times with replacement (multinomial counts / n)."""
    return rng.multinomial(n, np.full(n, 1.0 / n), size=resamples) / n


def _as_groups(values: np.ndarray) -> np.ndarray:
    """[R, S] from [S] (one training seed) or [R, S]."""
    values = np.asarray(values, np.float64)
    if values.ndim == 1:
        values = values[None]
    if values.ndim != 2 or values.size == 0:
        raise ValueError(f"expected values [S] or [training_seeds, S], got shape {values.shape}")
    return values


def hierarchical_means(values: np.ndarray, resamples: int = RESAMPLES, seed: int = 0) -> np.ndarray:
    """Means [resamples] of `values [R, S]` with training seeds and scenes resampled (see the module docstring)."""
    v = _as_groups(values)
    if v.shape[0] == 1:
        return bootstrap_means(v[0], resamples, seed)
    rng = np.random.default_rng(seed)
    wr, ws = _weights(rng, v.shape[0], resamples), _weights(rng, v.shape[1], resamples)
    return np.einsum("nr,rs,ns->n", wr, v, ws)


def hierarchical_ci(values: np.ndarray, confidence: float = CONFIDENCE, resamples: int = RESAMPLES, seed: int = 0
                    ) -> tuple[float, float, float]:
    """(mean, lo, hi) of `values [R, S]` (or [S]): the grand mean and its hierarchical-bootstrap interval."""
    v = _as_groups(values)
    if v.shape[0] == 1:
        return bootstrap_ci(v[0], confidence, resamples, seed)
    return _interval(hierarchical_means(v, resamples, seed), float(v.mean()), confidence)


def summarize(per_scenario: Mapping[str, np.ndarray], confidence: float = CONFIDENCE, seed: int = 0
              ) -> dict[str, dict[str, float | list[float]]]:
    """{metric: {"mean": x, "ci": [lo, hi]}} of per-scenario values [S] (or [training_seeds, S])."""
    out: dict[str, dict[str, float | list[float]]] = {}
    for name, values in per_scenario.items():
        mean, lo, hi = hierarchical_ci(values, confidence, seed=seed)
        out[name] = {"mean": mean, "ci": [lo, hi]}
    return out


def paired_difference(a: np.ndarray, b: np.ndarray, confidence: float = CONFIDENCE, resamples: int = RESAMPLES,
                      seed: int = 0) -> dict[str, float | list[float]]:
    """Mean of a - b over paired scenarios with its bootstrap interval, and the share of resamples above 0.

    `a`, `b`: per-scenario values [S], or [training_seeds, S] for a group of checkpoints (then the
    interval is the hierarchical bootstrap of the module docstring). `p_greater` near 1 (or 0) says a is
    higher (lower) than b in nearly every resample; the interval excluding 0 is the usual reading of
    "significant at 1 - confidence". wins / losses / ties count scenarios by the sign of the difference
    of the training-seed means.
    """
    ga, gb = _as_groups(a), _as_groups(b)
    if ga.shape[1] != gb.shape[1]:
        raise ValueError(f"paired samples differ in size: {ga.shape[1]} vs {gb.shape[1]}")
    diff = ga.mean(0) - gb.mean(0)
    ra, rb = ga.shape[0], gb.shape[0]
    if ra == 1 and rb == 1:
        mean, lo, hi = bootstrap_ci(diff, confidence, resamples, seed)
        means = bootstrap_means(diff, resamples, seed)
    else:
        rng = np.random.default_rng(seed)
        ws = _weights(rng, ga.shape[1], resamples)  # one scene resample for both sides
        if ra == rb:  # checkpoint i of a paired with checkpoint i of b
            wr = _weights(rng, ra, resamples)
            means = np.einsum("nr,rs,ns->n", wr, ga - gb, ws)
        else:
            wa, wb = _weights(rng, ra, resamples), _weights(rng, rb, resamples)
            means = np.einsum("nr,rs,ns->n", wa, ga, ws) - np.einsum("nr,rs,ns->n", wb, gb, ws)
        mean, lo, hi = _interval(means, float(ga.mean() - gb.mean()), confidence)
    return {"mean": mean, "ci": [lo, hi], "p_greater": float((means > 0).mean()),
            "wins": int((diff > 0).sum()), "losses": int((diff < 0).sum()), "ties": int((diff == 0).sum())}
