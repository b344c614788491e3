"""Open-loop forecasting metrics over batches of multi-modal predictions, vectorised in numpy.

Conventions: B samples (one agent at one time), K modes, H future steps. `pred [B,K,H,2]`,
`probs [B,K]` (or log-probabilities), `target [B,H,2]`, `valid [B,H]`, all in one frame (the
agent's frame at the current step in this project). Torch tensors are accepted and converted.

Definitions (each documented on its function):
- minADE_K / minFDE_K / miss rate (FDE > 2 m) over the K most probable modes; K=1 is the top mode.
- brier-minFDE (Argoverse): minFDE + (1 - p)^2, p the normalised probability of the minFDE mode.
- Waymo Open Motion metrics (minADE, minFDE, miss rate with speed-scaled lateral/longitudinal
  thresholds, mAP over trajectory-type buckets, overlap rate) after waymo-open-dataset's
  `motion_metrics.cc`, on single-agent (marginal) predictions at the 3/5/8 s measurement steps.
- TRI-h / TRI-c / TRI-hc: trajectory realism indicators (fraction of predicted trajectories that
  break a kinematic bound; lower is better), defined on `trajectory_realism`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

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
    """Per-sample results at one K: min over the K best modes, the top mode's, brier."""

    min_ade: np.ndarray
    min_fde: np.ndarray
    miss: np.ndarray
    brier_min_fde: np.ndarray


def displacement_metrics(
    pred: Any, probs: Any, target: Any, valid: Any, k: int = 6, miss_threshold: float = MISS_THRESHOLD_M
) -> DisplacementMetrics:
    """minADE_k, minFDE_k, miss (minFDE_k > threshold) and brier-minFDE_k for each sample [B].

    The k most probable modes are kept; their probabilities are renormalised over those k for
    brier (the Argoverse definition: minFDE + (1 - p_best)^2).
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
    )


# ---- Waymo Open Motion Dataset metrics ------------------------------------------------


@dataclass(frozen=True)
class WaymoStep:
    """One measurement step: time after the current step (s) and miss thresholds (m)."""

    seconds: float
    lateral_threshold: float
    longitudinal_threshold: float


# The challenge configuration of waymo-open-dataset (GetChallengeConfig): 3 s, 5 s, 8 s.
WAYMO_STEPS = (WaymoStep(3.0, 1.0, 2.0), WaymoStep(5.0, 1.8, 3.6), WaymoStep(8.0, 3.0, 6.0))


@dataclass(frozen=True)
class WaymoSpeedScale:
    """Speed scaling of the miss thresholds by the initial speed (challenge defaults)."""

    lower_bound: float = 1.4
    upper_bound: float = 11.0
    scale_lower: float = 0.5
    scale_upper: float = 1.0


def speed_scale_factor(speed: Any, cfg: WaymoSpeedScale = WaymoSpeedScale()) -> np.ndarray:
    """Threshold scale: scale_lower below lower_bound, scale_upper above upper_bound, linear between."""
    speed = as_numpy(speed).astype(np.float64)
    fraction = np.clip((speed - cfg.lower_bound) / (cfg.upper_bound - cfg.lower_bound), 0.0, 1.0)
    return cfg.scale_lower + (cfg.scale_upper - cfg.scale_lower) * fraction


def lateral_longitudinal(pred_xy: Any, target_xy: Any, target_heading: Any) -> tuple[np.ndarray, np.ndarray]:
    """Displacement pred - target rotated into the target's heading frame: (lateral, longitudinal)."""
    pred_xy, target_xy = as_numpy(pred_xy).astype(np.float64), as_numpy(target_xy).astype(np.float64)
    heading = as_numpy(target_heading).astype(np.float64)
    d = pred_xy - target_xy
    c, s = np.cos(heading), np.sin(heading)
    longitudinal = c * d[..., 0] + s * d[..., 1]
    lateral = -s * d[..., 0] + c * d[..., 1]
    return lateral, longitudinal


def waymo_hits(
    pred: Any,
    target: Any,
    target_heading: Any,
    valid: Any,
    initial_speed: Any,
    step: int,
    lateral_threshold: float,
    longitudinal_threshold: float,
    speed_scale: WaymoSpeedScale = WaymoSpeedScale(),
) -> tuple[np.ndarray, np.ndarray]:
    """Which modes are within the scaled thresholds at future index `step`: (hits [B,K], measurable [B]).

    A sample is measurable when its ground truth is valid at `step`; thresholds are multiplied
    by `speed_scale_factor(initial_speed)` (waymo-open-dataset divides the displacement instead).
    """
    pred, target = as_numpy(pred), as_numpy(target)
    valid = as_numpy(valid).astype(bool)
    heading = as_numpy(target_heading)
    lat, lon = lateral_longitudinal(pred[:, :, step], target[:, None, step], heading[:, None, step])
    scale = speed_scale_factor(initial_speed, speed_scale)[:, None]
    hits = (np.abs(lat) / scale <= lateral_threshold) & (np.abs(lon) / scale <= longitudinal_threshold)
    measurable = valid[:, step]
    return hits & measurable[:, None], measurable


class TrajectoryType:
    """Waymo trajectory-type buckets (ids as in waymo-open-dataset's TrajectoryType enum)."""

    STATIONARY = 0
    STRAIGHT = 1
    STRAIGHT_LEFT = 2
    STRAIGHT_RIGHT = 3
    LEFT_U_TURN = 4
    LEFT_TURN = 5
    RIGHT_U_TURN = 6
    RIGHT_TURN = 7
    NUM_TYPES = 8


def trajectory_types(
    start_xy: Any,
    start_heading: Any,
    start_speed: Any,
    future_xy: Any,
    future_heading: Any,
    future_speed: Any,
    future_valid: Any,
) -> np.ndarray:
    """Waymo's ClassifyTrack on the ground truth, per sample [B]; -1 where no future step is valid.

    Compares the current state with the last valid future state (thresholds: 2 m/s and 5 m for
    stationary, 5 m lateral for straight, pi/6 heading change, -5 m longitudinal for U-turns).
    The heading change is wrapped to [-pi, pi) (Waymo's code takes the raw difference).
    """
    start_xy = as_numpy(start_xy).astype(np.float64)
    start_heading = as_numpy(start_heading).astype(np.float64)
    future_xy = as_numpy(future_xy).astype(np.float64)
    valid = as_numpy(future_valid).astype(bool)
    last = last_valid_index(valid)
    idx = np.maximum(last, 0)
    end_xy = np.take_along_axis(future_xy, idx[:, None, None], 1)[:, 0]
    end_heading = np.take_along_axis(as_numpy(future_heading).astype(np.float64), idx[:, None], 1)[:, 0]
    end_speed = np.take_along_axis(as_numpy(future_speed).astype(np.float64), idx[:, None], 1)[:, 0]
    delta = end_xy - start_xy
    displacement = np.linalg.norm(delta, axis=-1)
    heading_diff = (end_heading - start_heading + np.pi) % (2 * np.pi) - np.pi
    c, s = np.cos(start_heading), np.sin(start_heading)
    dx = c * delta[:, 0] + s * delta[:, 1]
    dy = -s * delta[:, 0] + c * delta[:, 1]
    max_speed = np.maximum(as_numpy(start_speed), end_speed)
    straight_heading = np.abs(heading_diff) < np.pi / 6
    types = np.where(
        (max_speed < 2.0) & (displacement < 5.0),
        TrajectoryType.STATIONARY,
        np.where(
            straight_heading,
            np.where(
                np.abs(dy) < 5.0,
                TrajectoryType.STRAIGHT,
                np.where(dy < 0, TrajectoryType.STRAIGHT_RIGHT, TrajectoryType.STRAIGHT_LEFT),
            ),
            np.where(
                (heading_diff < -np.pi / 6) & (dy < 0),
                np.where(dx < -5.0, TrajectoryType.RIGHT_U_TURN, TrajectoryType.RIGHT_TURN),
                np.where(dx < -5.0, TrajectoryType.LEFT_U_TURN, TrajectoryType.LEFT_TURN),
            ),
        ),
    )
    return np.where(last >= 0, types, -1).astype(np.int64)


def precision_recall_curve(confidence: Any, true_positive: Any, num_trajectories: int) -> tuple[np.ndarray, ...]:
    """Waymo's PR curve: samples by confidence descending, false positives first among ties.

    Returns (precision, recall) per sample in that order.
    """
    confidence = as_numpy(confidence).astype(np.float64)
    tp = as_numpy(true_positive).astype(bool)
    order = np.lexsort((tp, -confidence))  # primary: confidence desc; ties: False (FP) first
    cum_tp = np.cumsum(tp[order])
    precision = cum_tp / np.arange(1, len(order) + 1)
    recall = cum_tp / max(num_trajectories, 1)
    return precision, recall


def average_precision(confidence: Any, true_positive: Any, num_trajectories: int) -> float:
    """Area under the interpolated PR curve (precision at recall r = max precision at recall >= r)."""
    if len(as_numpy(confidence)) == 0:
        return 0.0
    precision, recall = precision_recall_curve(confidence, true_positive, num_trajectories)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    recall_step = np.diff(np.concatenate([[0.0], recall]))
    return float((recall_step * envelope).sum())


def mean_average_precision(probs: Any, hits: Any, measurable: Any, types: Any) -> float:
    """Waymo mAP: per trajectory-type bucket the AP of all modes, averaged over non-empty buckets.

    Within a sample only the most confident hit is a true positive; every other mode is a false
    positive. Right U-turns are binned with right turns, as Waymo does.
    """
    probs, hits = as_numpy(probs).astype(np.float64), as_numpy(hits).astype(bool)
    measurable = as_numpy(measurable).astype(bool)
    types = as_numpy(types).astype(np.int64)
    types = np.where(types == TrajectoryType.RIGHT_U_TURN, TrajectoryType.RIGHT_TURN, types)
    keep = measurable & (types >= 0)
    probs, hits, types = probs[keep], hits[keep], types[keep]
    order = np.argsort(-probs, axis=1, kind="stable")
    sorted_hits = np.take_along_axis(hits, order, 1)
    first_hit = sorted_hits & (np.cumsum(sorted_hits, axis=1) == 1)
    sorted_probs = np.take_along_axis(probs, order, 1)
    aps = []
    for bucket in np.unique(types):  # at most 8 buckets
        rows = types == bucket
        aps.append(average_precision(sorted_probs[rows].ravel(), first_hit[rows].ravel(), int(rows.sum())))
    return float(np.mean(aps)) if aps else 0.0


def box_corners(center: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Corners [..., 4, 2] of oriented boxes."""
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = length / 2.0, width / 2.0
    local = np.stack([np.stack([hl, hw], -1), np.stack([-hl, hw], -1), np.stack([-hl, -hw], -1),
                      np.stack([hl, -hw], -1)], -2)  # [...,4,2]
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # [...,2,2]
    return center[..., None, :] + np.einsum("...ij,...kj->...ki", rot, local)


def boxes_overlap(
    center_a: Any, heading_a: Any, length_a: Any, width_a: Any,
    center_b: Any, heading_b: Any, length_b: Any, width_b: Any,
) -> np.ndarray:
    """Whether oriented boxes a and b (broadcast) intersect with positive area (separating axes)."""
    arrays = [as_numpy(v).astype(np.float64) for v in (center_a, heading_a, length_a, width_a,
                                                       center_b, heading_b, length_b, width_b)]
    ca, ha, la, wa, cb, hb, lb, wb = arrays
    corners_a = box_corners(ca, ha, la, wa)
    corners_b = box_corners(cb, hb, lb, wb)
    corners_a, corners_b = np.broadcast_arrays(corners_a, corners_b)
    ha, hb = np.broadcast_arrays(ha, hb)
    axes = np.stack([np.cos(ha), np.sin(ha), -np.sin(ha), np.cos(ha),
                     np.cos(hb), np.sin(hb), -np.sin(hb), np.cos(hb)], -1).reshape(ha.shape + (4, 2))
    proj_a = np.einsum("...pk,...ak->...ap", corners_a, axes)  # [...,4 axes,4 corners]
    proj_b = np.einsum("...pk,...ak->...ap", corners_b, axes)
    overlap = np.minimum(proj_a.max(-1), proj_b.max(-1)) - np.maximum(proj_a.min(-1), proj_b.min(-1))
    return (overlap > 1e-9).all(-1)


def trajectory_headings(xy: np.ndarray, fallback: float | np.ndarray = 0.0) -> np.ndarray:
    """Headings [..., H] of a trajectory from its positions, as Waymo's overlap box uses.

    First step: p1 - p0; last: p_H-1 - p_H-2; between: the mean direction of the two neighbouring
    segments (Waymo averages the two angles; averaging unit vectors avoids the +-pi wrap). Steps
    that do not move keep `fallback`.
    """
    seg = np.diff(xy, axis=-2)  # [...,H-1,2]
    if seg.shape[-2] == 0:
        return np.broadcast_to(np.asarray(fallback, np.float64), xy.shape[:-1]).copy()
    norm = np.linalg.norm(seg, axis=-1, keepdims=True)
    unit = np.where(norm > 1e-6, seg / np.maximum(norm, 1e-12), 0.0)
    both = np.concatenate([unit[..., :1, :], unit[..., :-1, :] + unit[..., 1:, :], unit[..., -1:, :]], axis=-2)
    heading = np.arctan2(both[..., 1], both[..., 0])
    still = np.linalg.norm(both, axis=-1) < 1e-6
    return np.where(still, fallback, heading)


def overlap_flags(
    pred_xy: Any,
    agent_length: Any,
    agent_width: Any,
    others_xy: Any,
    others_heading: Any,
    others_length: Any,
    others_width: Any,
    others_valid: Any,
    last_step: int | None = None,
) -> np.ndarray:
    """Waymo overlap: does the top mode's box [B,H,2] hit any other agent's true box up to last_step? [B].

    The predicted box uses the agent's current length/width and the heading from the positions;
    other agents are `others_* [B,N,H]` (invalid ones masked out), in the same frame.
    """
    pred_xy = as_numpy(pred_xy).astype(np.float64)
    h = pred_xy.shape[1] if last_step is None else last_step + 1
    pred_xy = pred_xy[:, :h]
    heading = trajectory_headings(pred_xy)  # [B,h]
    others_valid = as_numpy(others_valid).astype(bool)[:, :, :h]
    if others_valid.shape[1] == 0:
        return np.zeros(pred_xy.shape[0], bool)
    b = pred_xy.shape[0]
    hit = boxes_overlap(
        pred_xy[:, None], heading[:, None],
        as_numpy(agent_length).reshape(b, 1, 1), as_numpy(agent_width).reshape(b, 1, 1),
        as_numpy(others_xy)[:, :, :h], as_numpy(others_heading)[:, :, :h],
        as_numpy(others_length)[:, :, :h], as_numpy(others_width)[:, :, :h],
    )
    return (hit & others_valid).any(axis=(1, 2))


def waymo_measurement_steps(num_future: int, dt: float) -> list[tuple[int, WaymoStep]]:
    """The challenge's 3/5/8 s steps that fit in `num_future` steps, as (future index, config).

    When the horizon is shorter than 3 s, one step at the horizon with the 3 s thresholds scaled
    by horizon / 3 s.
    """
    steps = [(round(s.seconds / dt) - 1, s) for s in WAYMO_STEPS if round(s.seconds / dt) <= num_future]
    if not steps:
        t = num_future * dt
        f = t / WAYMO_STEPS[0].seconds
        steps = [(num_future - 1, WaymoStep(t, WAYMO_STEPS[0].lateral_threshold * f,
                                            WAYMO_STEPS[0].longitudinal_threshold * f))]
    return steps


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


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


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
    turn = np.abs(_wrap(held - previous))
    wheelbase = np.maximum(bounds.wheelbase_fraction * as_numpy(length).astype(np.float64), 1.0)
    max_curvature = (np.tan(bounds.max_steer) / wheelbase).reshape(b, 1, 1)
    tri_c = (moving & (turn / np.maximum(step_len, 1e-6) > max_curvature)).any(-1)
    if headings is None:
        yaw = turn
        slip = np.zeros_like(moving)
    else:
        psi = as_numpy(headings).astype(np.float64)[:, :, idx]
        prev_psi = np.concatenate([np.full((b, k, 1), start_heading), psi[..., :-1]], axis=-1)
        yaw = np.abs(_wrap(psi - prev_psi))
        # The heading at a segment's end against the segment's direction of motion.
        slip = moving & (np.abs(_wrap(psi - motion)) > bounds.max_slip)
    tri_h = ((moving & (yaw / seg_dt > bounds.max_yaw_rate)) | slip).any(-1)
    return {"tri_h": tri_h, "tri_c": tri_c, "tri_hc": tri_h | tri_c}


# ---- everything at once ----------------------------------------------------------------


def forecasting_metrics(
    pred: Any,
    log_probs: Any,
    target: Any,
    valid: Any,
    dt: float,
    target_heading: Any | None = None,
    target_speed: Any | None = None,
    initial_speed: Any | None = None,
    agent_length: Any | None = None,
    agent_width: Any | None = None,
    others: dict[str, Any] | None = None,
    pred_headings: Any | None = None,
    k: int = 6,
) -> dict[str, float]:
    """All metrics as one flat dict of floats, averaged over the samples with a valid future.

    Keys: num_samples, minADE{k}, minFDE{k}, miss_rate{k}, brier_minFDE{k}, minADE1, minFDE1,
    miss_rate1, womd_minADE, womd_minFDE, womd_miss_rate, womd_mAP (averaged over the measurement
    steps that fit the horizon), overlap_rate (needs `others`: xy, heading, length, width, valid
    [B,N,H]), tri_h, tri_c, tri_hc (over the top-k modes). Waymo metrics need target_heading,
    target_speed [B,H] and initial_speed [B]; missing ones are reported as NaN.
    """
    pred, target, valid = as_numpy(pred), as_numpy(target), as_numpy(valid).astype(bool)
    _check_shapes(pred, target, valid)
    probs = probabilities(log_probs)
    keep = valid.any(-1)
    out: dict[str, float] = {"num_samples": int(keep.sum())}
    nan = float("nan")

    def mean(x: np.ndarray) -> float:
        x = x[keep] if x.shape[0] == keep.shape[0] else x
        return float(np.mean(x)) if x.size else nan

    for kk in sorted({k, 1}, reverse=True):
        m = displacement_metrics(pred, probs, target, valid, k=kk)
        out[f"minADE{kk}"] = mean(m.min_ade)
        out[f"minFDE{kk}"] = mean(m.min_fde)
        out[f"miss_rate{kk}"] = mean(m.miss.astype(np.float64))
        out[f"brier_minFDE{kk}"] = mean(m.brier_min_fde)

    top_pred, top_probs, top_index = top_k_modes(pred, probs, k)
    waymo = {"womd_minADE": nan, "womd_minFDE": nan, "womd_miss_rate": nan, "womd_mAP": nan}
    if target_heading is not None and initial_speed is not None and target_speed is not None:
        heading = as_numpy(target_heading)
        types = trajectory_types(np.zeros((len(pred), 2)), np.zeros(len(pred)), initial_speed,
                                 target, heading, target_speed, valid)
        per_step: dict[str, list[float]] = {key: [] for key in waymo}
        for step, cfg in waymo_measurement_steps(pred.shape[2], dt):
            upto = valid.copy()
            upto[:, step + 1:] = False
            ade, _ = displacement_errors(top_pred[:, :, : step + 1], target[:, : step + 1], upto[:, : step + 1])
            hits, measurable = waymo_hits(top_pred, target, heading, valid, initial_speed, step,
                                          cfg.lateral_threshold, cfg.longitudinal_threshold)
            fde = np.linalg.norm(top_pred[:, :, step] - target[:, None, step], axis=-1)
            per_step["womd_minADE"].append(float(ade[upto.any(-1)].min(1).mean()) if upto.any() else nan)
            per_step["womd_minFDE"].append(float(fde[measurable].min(1).mean()) if measurable.any() else nan)
            per_step["womd_miss_rate"].append(float((~hits[measurable].any(1)).mean()) if measurable.any() else nan)
            per_step["womd_mAP"].append(mean_average_precision(top_probs, hits, measurable, types))
        waymo = {key: float(np.nanmean(v)) if np.isfinite(v).any() else nan for key, v in per_step.items()}
    out.update(waymo)

    out["overlap_rate"] = nan
    if others is not None and agent_length is not None and agent_width is not None:
        last = waymo_measurement_steps(pred.shape[2], dt)[-1][0]
        flags = overlap_flags(top_pred[:, 0], agent_length, agent_width, others["xy"], others["heading"],
                              others["length"], others["width"], others["valid"], last_step=last)
        out["overlap_rate"] = mean(flags.astype(np.float64))

    length = np.full(len(pred), 4.5) if agent_length is None else as_numpy(agent_length)
    top_headings = None
    if pred_headings is not None:
        top_headings = np.take_along_axis(as_numpy(pred_headings), top_index[:, :, None], axis=1)
    tri = trajectory_realism(top_pred, dt, length, headings=top_headings)
    for key, flags in tri.items():
        out[key] = mean(flags.mean(1))
    return out
