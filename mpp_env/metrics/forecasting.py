"""Open-loop forecasting metrics over batches of multi-modal predictions, vectorised in numpy.

Conventions: B samples (one agent at one time), K modes, H future steps. `pred [B,K,H,2]`,
`probs [B,K]` (or log-probabilities), `target [B,H,2]`, `valid [B,H]`, all in one frame (the
agent's frame at the current step in this project). Torch tensors are accepted and converted.

Definitions (each documented on its function), all at the track rate (every future step):
- minADE_K / minFDE_K / miss rate (FDE > 2 m) over the K most probable modes; K=1 is the top mode.
  minADE_K here is the minimum ADE over the modes (MultiPath++'s convention); the Argoverse 2
  leaderboard's minADE is the ADE of the minimum-FDE mode (`ade_of_min_fde`, see metrics/argoverse.py).
- brier-minFDE (Argoverse): minFDE + (1 - p)^2, p the probability of the minFDE mode renormalised over
  the K kept modes (so K=1 gives p = 1 and brier-minFDE1 = minFDE1).
- TRI-h / TRI-c / TRI-hc: trajectory realism indicators (fraction of predicted trajectories that
  break a kinematic bound; lower is better), defined on `trajectory_realism`.
The Waymo Open Motion metrics (2 Hz, per object type and measurement step, the official op's rules)
live in metrics/waymo.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mpp_env.data.scenario import wrap_angle

MISS_THRESHOLD_M = 2.0


def as_numpy(x: Any) -> np.ndarray:
    """A numpy array from a numpy array, torch tensor (any device) or sequence."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _check_shapes(pred: np.ndarray, target: np.ndarray, valid: np.ndarray) -> None:
    if pred.ndim != 4 or pred.shape[-1] != 2:
        raise ValueError(f"pred must be [B,K,H,2], got shape {pred.shape}")
    if target.shape != (pred.shape[0], pred.shape[2], 2):
        raise ValueError(f"target must be [B,H,2]={pred.shape[0], pred.shape[2], 2}, got {target.shape}")
    if valid.shape != target.shape[:2]:
        raise ValueError(f"valid must be [B,H]={target.shape[:2]}, got {valid.shape}")


def probabilities(scores: Any, log: bool = True) -> np.ndarray:
    """Mode probabilities [B,K] normalised over K, from log-probabilities (or raw scores)."""
    s = as_numpy(scores).astype(np.float64)
    if log:
        s = np.exp(s - s.max(axis=-1, keepdims=True))
    total = s.sum(axis=-1, keepdims=True)
    return np.where(total > 0, s / np.maximum(total, 1e-300), 1.0 / s.shape[-1])


def top_k_modes(pred: Any, probs: Any, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The k most probable modes, most probable first: (pred [B,k,H,2], probs [B,k], index [B,k])."""
    pred, probs = as_numpy(pred), as_numpy(probs)
    k = min(k, pred.shape[1])
    order = np.argsort(-probs, axis=1, kind="stable")[:, :k]
    return (
        np.take_along_axis(pred, order[:, :, None, None], axis=1),
        np.take_along_axis(probs, order, axis=1),
        order,
    )


def last_valid_index(valid: np.ndarray) -> np.ndarray:
    """Index of the last True along the last axis ([...]), -1 where none."""
    h = valid.shape[-1]
    rev = np.argmax(valid[..., ::-1], axis=-1)
    return np.where(valid.any(axis=-1), h - 1 - rev, -1)


def displacement_errors(pred: Any, target: Any, valid: Any) -> tuple[np.ndarray, np.ndarray]:
    """Per mode ADE (mean over valid steps) and FDE (at the last valid step): two [B,K] arrays.

    Samples without any valid future step get NaN (callers drop them via `has_future`).
    """
    pred, target, valid = as_numpy(pred), as_numpy(target), as_numpy(valid).astype(bool)
    _check_shapes(pred, target, valid)
    dist = np.linalg.norm(pred.astype(np.float64) - target[:, None].astype(np.float64), axis=-1)  # [B,K,H]
    count = valid.sum(-1)  # [B]
    ade = (dist * valid[:, None]).sum(-1) / np.maximum(count, 1)[:, None]
    last = np.maximum(last_valid_index(valid), 0)
    fde = np.take_along_axis(dist, np.broadcast_to(last[:, None, None], dist.shape[:2] + (1,)), axis=-1)[..., 0]
    none = count == 0
    ade[none] = np.nan
    fde[none] = np.nan
    return ade, fde


@dataclass(frozen=True)
class DisplacementMetrics:
    """Per-sample results [B] at one K: minADE (min over modes), minFDE, miss, brier-minFDE, and the ADE of
    the minimum-FDE mode (the Argoverse 2 leaderboard's minADE)."""

    min_ade: np.ndarray
    min_fde: np.ndarray
    miss: np.ndarray
    brier_min_fde: np.ndarray
    ade_of_min_fde: np.ndarray


def displacement_metrics(
    pred: Any, probs: Any, target: Any, valid: Any, k: int = 6, miss_threshold: float = MISS_THRESHOLD_M
) -> DisplacementMetrics:
    """minADE_k, minFDE_k, miss (minFDE_k > threshold), brier-minFDE_k and the ADE of the minFDE mode for
    each sample [B].

    The k most probable modes are kept; their probabilities are renormalised over those k for
    brier (the Argoverse definition: minFDE + (1 - p_best)^2). The minFDE mode is the first on ties.
    """
    top_pred, top_probs, _ = top_k_modes(pred, probs, k)
    ade, fde = displacement_errors(top_pred, target, valid)
    best = np.argmin(np.where(np.isnan(fde), np.inf, fde), axis=1)
    min_fde = np.take_along_axis(fde, best[:, None], 1)[:, 0]
    min_ade = ade.min(axis=1)
    p = top_probs / np.maximum(top_probs.sum(1, keepdims=True), 1e-12)
    p_best = np.take_along_axis(p, best[:, None], 1)[:, 0]
    return DisplacementMetrics(
        min_ade=min_ade,
        min_fde=min_fde,
        miss=min_fde > miss_threshold,
        brier_min_fde=min_fde + (1.0 - p_best) ** 2,
        ade_of_min_fde=np.take_along_axis(ade, best[:, None], 1)[:, 0],
    )


# ---- trajectory realism indicators -----------------------------------------------------


@dataclass(frozen=True)
class RealismBounds:
    """Kinematic bounds of the realism indicators.

    Trajectories are checked every `interval` seconds (0.5 s, Waymo's 2 Hz, so that centimetre
    noise at 10 Hz does not read as steering); segments slower than `min_speed` m/s are ignored.
    `max_yaw_rate` rad/s; the curvature bound is tan(max_steer) / wheelbase with wheelbase =
    `wheelbase_fraction` x length (at least 1 m); `max_slip` rad between heading and motion.
    """

    interval: float = 0.5
    max_yaw_rate: float = 1.5
    max_steer: float = 0.6
    wheelbase_fraction: float = 0.6
    max_slip: float = np.pi / 6
    min_speed: float = 2.0


def trajectory_realism(
    pred: Any,
    dt: float,
    length: Any,
    headings: Any | None = None,
    start_heading: float = 0.0,
    bounds: RealismBounds = RealismBounds(),
) -> dict[str, np.ndarray]:
    """Per-trajectory realism violations [B,K]: `tri_h`, `tri_c`, `tri_hc` booleans.

    Our definition of the MultiPath++ realism indicators (the trajectory starts at the origin with
    heading `start_heading`, i.e. the agent frame), on the positions every `bounds.interval`:
    - TRI-h (heading): on some moving segment the heading turns faster than `max_yaw_rate`, or, when
      the model predicts headings, differs from the direction of motion by more than `max_slip`.
      The heading is the predicted one when given, else the direction of motion.
    - TRI-c (curvature): on some moving segment the path curvature |d theta| / |d s| exceeds what the
      vehicle's size allows (bicycle model, `max_steer` at a wheelbase of 0.6 x length).
    - TRI-hc: either. The metrics are the fraction of flagged trajectories (lower is better); the
      logged ground truth of the INTERACTION and synthetic samples scores close to 0.
    """
    pred = as_numpy(pred).astype(np.float64)
    b, k, h, _ = pred.shape
    every = max(1, int(round(bounds.interval / dt)))
    idx = np.arange(every - 1, h, every)
    seg_dt = every * dt
    pts = np.concatenate([np.zeros((b, k, 1, 2)), pred[:, :, idx]], axis=2)
    seg = np.diff(pts, axis=2)  # [B,K,S,2]
    n = seg.shape[2]
    step_len = np.linalg.norm(seg, axis=-1)
    moving = step_len / seg_dt > bounds.min_speed
    motion = np.arctan2(seg[..., 1], seg[..., 0])
    # Hold the last moving direction through stops so a stop does not look like a turn.
    last = np.maximum.accumulate(np.where(moving, np.arange(n), -1), axis=-1)
    held = np.where(last >= 0, np.take_along_axis(motion, np.maximum(last, 0), -1), start_heading)
    previous = np.concatenate([np.full((b, k, 1), start_heading), held[..., :-1]], axis=-1)
    turn = np.abs(wrap_angle(held - previous))
    wheelbase = np.maximum(bounds.wheelbase_fraction * as_numpy(length).astype(np.float64), 1.0)
    max_curvature = (np.tan(bounds.max_steer) / wheelbase).reshape(b, 1, 1)
    tri_c = (moving & (turn / np.maximum(step_len, 1e-6) > max_curvature)).any(-1)
    if headings is None:
        yaw = turn
        slip = np.zeros_like(moving)
    else:
        psi = as_numpy(headings).astype(np.float64)[:, :, idx]
        prev_psi = np.concatenate([np.full((b, k, 1), start_heading), psi[..., :-1]], axis=-1)
        yaw = np.abs(wrap_angle(psi - prev_psi))
        # The heading at a segment's end against the segment's direction of motion.
        slip = moving & (np.abs(wrap_angle(psi - motion)) > bounds.max_slip)
    tri_h = ((moving & (yaw / seg_dt > bounds.max_yaw_rate)) | slip).any(-1)
    return {"tri_h": tri_h, "tri_c": tri_c, "tri_hc": tri_h | tri_c}


# ---- everything at once ----------------------------------------------------------------


def forecasting_metrics(
    pred: Any,
    log_probs: Any,
    target: Any,
    valid: Any,
    dt: float,
    agent_length: Any | None = None,
    pred_headings: Any | None = None,
    k: int = 6,
) -> dict[str, float]:
    """The track-rate metrics as one flat dict of floats, averaged over the samples with a valid future.

    Keys: num_samples, minADE{k}, minFDE{k}, miss_rate{k}, brier_minFDE{k}, minADE1, minFDE1, miss_rate1,
    brier_minFDE1 (minADE: min over modes), tri_h, tri_c, tri_hc (over the top-k modes). The official
    Waymo and Argoverse 2 definitions are `waymo.motion_metrics` and `argoverse.leaderboard_metrics`.
    """
    pred, target, valid = as_numpy(pred), as_numpy(target), as_numpy(valid).astype(bool)
    _check_shapes(pred, target, valid)
    probs = probabilities(log_probs)
    keep = valid.any(-1)
    out: dict[str, float] = {"num_samples": int(keep.sum())}

    def mean(x: np.ndarray) -> float:
        x = x[keep]
        return float(np.mean(x)) if x.size else float("nan")

    for kk in sorted({k, 1}, reverse=True):
        m = displacement_metrics(pred, probs, target, valid, k=kk)
        out[f"minADE{kk}"] = mean(m.min_ade)
        out[f"minFDE{kk}"] = mean(m.min_fde)
        out[f"miss_rate{kk}"] = mean(m.miss.astype(np.float64))
        out[f"brier_minFDE{kk}"] = mean(m.brier_min_fde)

    top_pred, _, top_index = top_k_modes(pred, probs, k)
    length = np.full(len(pred), 4.5) if agent_length is None else as_numpy(agent_length)
    top_headings = None
    if pred_headings is not None:
        top_headings = np.take_along_axis(as_numpy(pred_headings), top_index[:, :, None], axis=1)
    tri = trajectory_realism(top_pred, dt, length, headings=top_headings)
    for key, flags in tri.items():
        out[key] = mean(flags.mean(1))
    return out
