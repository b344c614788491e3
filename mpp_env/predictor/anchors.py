"""Static anchor trajectories by k-means over future trajectories (MultiPath's anchors): one implementation,
used by the k-means-anchor MultiPath++ ablation and the KMeansAnchorModel baseline."""

from __future__ import annotations

import numpy as np


def kmeans_anchors(futures: np.ndarray, k: int, iters: int = 30, seed: int = 0) -> np.ndarray:
    """K anchor trajectories [k, H, 2] by k-means (k-means++ seeding) over futures [N, H, 2]."""
    x = np.asarray(futures, np.float64).reshape(len(futures), -1)
    if len(x) < k:
        raise ValueError(f"kmeans_anchors: {len(x)} futures for {k} anchors")
    rng = np.random.default_rng(seed)
    centers = [x[rng.integers(len(x))]]
    d2 = ((x - centers[0]) ** 2).sum(1)
    for _ in range(1, k):  # k-means++: next centre drawn proportional to squared distance
        p = d2 / d2.sum() if d2.sum() > 0 else np.full(len(x), 1 / len(x))
        centers.append(x[rng.choice(len(x), p=p)])
        d2 = np.minimum(d2, ((x - centers[-1]) ** 2).sum(1))
    c = np.stack(centers)
    for _ in range(iters):
        dist = (x**2).sum(1)[:, None] - 2 * x @ c.T + (c**2).sum(1)[None]
        assign = dist.argmin(1)
        counts = np.bincount(assign, minlength=k)
        sums = np.zeros_like(c)
        np.add.at(sums, assign, x)
        c = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], c)
    return c.reshape(k, -1, 2).astype(np.float32)
