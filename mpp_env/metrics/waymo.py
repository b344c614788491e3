"""Waymo Open Motion Dataset metrics exactly as waymo-open-dataset's `motion_metrics` op computes them.

`motion_metrics(config, prediction_trajectory, ...)` takes the op's arrays (numpy, float32 like the op's
tensors) and returns its five outputs per breakdown (object type x measurement step, `breakdown_names`):
- minADE / minFDE: over the first `max_predictions` joint predictions in the given order, the mean
  displacement over the valid prediction steps up to the measurement step (prediction rate: 2 Hz in the
  challenge, not the 10 Hz track rate) / at that step;
- miss rate: no joint prediction within the lateral/longitudinal thresholds (in the ground truth's heading
  frame, scaled by the current speed) at the measurement step;
- overlap rate: the most confident joint prediction's boxes (heading from the predicted positions, size
  from each step's ground truth) intersect a ground-truth box of an agent valid at the current step, at a
  prediction step up to the measurement step;
- mAP: per trajectory-type bucket of the ground truth (`classify_tracks`, the 2024 classifier by default),
  the interpolated average precision of all predictions (only the first hit of a group is a true
  positive), averaged over the non-empty buckets.
A breakdown without any prediction group of its object type reads -1, as in the op. Checked against the
op of waymo-open-dataset-tf-2-12-0 1.6.7 to 1e-5 by benchmarks/waymo_metrics_parity.py and
tests/test_metrics_waymo.py. Joint predictions (N > 1) follow the op's rules too, but the fixtures
exercise N = 1 (marginal prediction) only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpp_env.metrics import closed_loop

__all__ = [
    "MeasurementStep", "MotionMetricsConfig", "TrajectoryType", "average_precision", "box_headings",
    "boxes_overlap", "breakdown_names", "challenge_config", "classify_tracks", "classify_trajectory",
    "mean_over_breakdowns", "motion_metrics", "speed_scale",
]

# Object types (the WOMD Track.ObjectType enum, also the project's ObjectType) and the breakdown order.
TYPE_UNSET, TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST, TYPE_OTHER = 0, 1, 2, 3, 4
OBJECT_TYPE_NAMES = {TYPE_VEHICLE: "TYPE_VEHICLE", TYPE_PEDESTRIAN: "TYPE_PEDESTRIAN", TYPE_CYCLIST: "TYPE_CYCLIST"}
BREAKDOWN_TYPES = (TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST)
# A joint group's object type is its members' type of highest priority (indexed by type value).
_OBJECT_PRIORITY = np.array([0, 2, 3, 4, 1])
_OBJECT_BY_PRIORITY = np.array([TYPE_UNSET, TYPE_OTHER, TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST])
METRIC_KEYS = ("min_ade", "min_fde", "miss_rate", "overlap_rate", "mAP")
CLASSIFIERS = ("2024", "pre2024")


class TrajectoryType:
    """Waymo trajectory-type buckets (ids of waymo-open-dataset's TrajectoryType enum)."""

    STATIONARY = 0
    STRAIGHT = 1
    STRAIGHT_LEFT = 2
    STRAIGHT_RIGHT = 3
    LEFT_U_TURN = 4
    LEFT_TURN = 5
    RIGHT_U_TURN = 6
    RIGHT_TURN = 7
    NUM_TYPES = 8


# A joint group's trajectory type is its members' type of highest priority (indexed by type id).
_TRAJECTORY_PRIORITY = np.array([0, 1, 3, 2, 6, 5, 7, 4])
_TRAJECTORY_BY_PRIORITY = np.argsort(_TRAJECTORY_PRIORITY)


@dataclass(frozen=True)
class MeasurementStep:
    """One `MotionMetricsConfig.MeasurementStepConfig`: prediction step index and miss thresholds (m)."""

    measurement_step: int
    lateral_miss_threshold: float
    longitudinal_miss_threshold: float


CHALLENGE_STEPS = (MeasurementStep(5, 1.0, 2.0), MeasurementStep(9, 1.8, 3.6), MeasurementStep(15, 3.0, 6.0))


@dataclass(frozen=True)
class MotionMetricsConfig:
    """waymo-open-dataset's `MotionMetricsConfig`; the defaults are its challenge config (GetChallengeConfig).

    `trajectory_classifier` is this project's addition (not a proto field): "2024" is the op's
    ClassifyTrack since March 2024 (thresholds 3.0 m stationary, 2.5 m lateral, 0 m U-turn, wrapped heading
    difference); "pre2024" the earlier one (5 m, 5 m, -5 m, raw heading difference), kept to compare
    with results published before 2024.
    """

    track_steps_per_second: int = 10
    prediction_steps_per_second: int = 2
    track_history_samples: int = 10
    track_future_samples: int = 80
    speed_lower_bound: float = 1.4
    speed_upper_bound: float = 11.0
    speed_scale_lower: float = 0.5
    speed_scale_upper: float = 1.0
    step_configurations: tuple[MeasurementStep, ...] = field(default=CHALLENGE_STEPS)
    max_predictions: int = 6
    trajectory_classifier: str = "2024"

    def __post_init__(self) -> None:
        if self.prediction_steps_per_second <= 0 or self.track_steps_per_second % self.prediction_steps_per_second:
            raise ValueError("MotionMetricsConfig: track_steps_per_second must be an integer multiple of "
                             f"prediction_steps_per_second, got {self.track_steps_per_second} and "
                             f"{self.prediction_steps_per_second}")
        for s in self.step_configurations:
            if not 0 <= s.measurement_step <= self.num_prediction_steps:
                raise ValueError(f"MotionMetricsConfig: measurement_step {s.measurement_step} outside "
                                 f"[0, {self.num_prediction_steps}]")
        if self.speed_lower_bound >= self.speed_upper_bound:
            raise ValueError("MotionMetricsConfig: speed_upper_bound must be greater than speed_lower_bound")
        if self.trajectory_classifier not in CLASSIFIERS:
            raise ValueError(f"MotionMetricsConfig: trajectory_classifier must be one of {CLASSIFIERS}, "
                             f"got {self.trajectory_classifier!r}")

    @property
    def num_prediction_steps(self) -> int:
        """Prediction steps per trajectory (16 in the challenge)."""
        return self.track_future_samples * self.prediction_steps_per_second // self.track_steps_per_second

    @property
    def num_track_steps(self) -> int:
        """Ground-truth steps per track: history + current + future (91 in the challenge)."""
        return self.track_history_samples + 1 + self.track_future_samples

    def track_steps(self) -> np.ndarray:
        """Ground-truth step of each prediction step (PredictionToTrackStep): (i + 1) * ratio + current."""
        ratio = self.track_steps_per_second // self.prediction_steps_per_second
        return (np.arange(self.num_prediction_steps) + 1) * ratio + self.track_history_samples

    def to_text_proto(self) -> str:
        """The config in protobuf text format (for waymo-open-dataset's MotionMetricsConfig)."""
        lines = [f"track_steps_per_second: {self.track_steps_per_second}",
                 f"prediction_steps_per_second: {self.prediction_steps_per_second}",
                 f"track_history_samples: {self.track_history_samples}",
                 f"track_future_samples: {self.track_future_samples}",
                 f"speed_lower_bound: {self.speed_lower_bound!r}", f"speed_upper_bound: {self.speed_upper_bound!r}",
                 f"speed_scale_lower: {self.speed_scale_lower!r}", f"speed_scale_upper: {self.speed_scale_upper!r}"]
        for s in self.step_configurations:
            lines.append(f"step_configurations {{ measurement_step: {s.measurement_step} lateral_miss_threshold: "
                         f"{s.lateral_miss_threshold!r} longitudinal_miss_threshold: "
                         f"{s.longitudinal_miss_threshold!r} }}")
        lines.append(f"max_predictions: {self.max_predictions}")
        return "\n".join(lines)


def challenge_config() -> MotionMetricsConfig:
    """The Waymo motion prediction challenge config (8 s at 2 Hz, steps 5/9/15 = 3/5/8 s, K = 6)."""
    return MotionMetricsConfig()


def breakdown_names(config: MotionMetricsConfig | None = None) -> list[str]:
    """Names of the op's output entries in order: `TYPE_VEHICLE_5`, `TYPE_VEHICLE_9`, ... (type x step)."""
    config = config or challenge_config()
    return [f"{OBJECT_TYPE_NAMES[t]}_{s.measurement_step}" for t in BREAKDOWN_TYPES
            for s in config.step_configurations]


def mean_over_breakdowns(result: dict[str, np.ndarray]) -> dict[str, float]:
    """Each metric's mean over the breakdowns that have samples (the leaderboard averages its breakdowns);
    breakdowns reading -1 (no prediction of that object type) are left out, NaN when all are."""
    out = {}
    for key, values in result.items():
        v = np.asarray(values, np.float64)
        present = v != -1.0
        out[key] = float(v[present].mean()) if present.any() else float("nan")
    return out


# ---- the rules, one function each --------------------------------------------------------


def _f32(x: Any) -> np.ndarray:
    """As the op sees an input: float32 values (then computed in float64 where the op uses double)."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, np.float32)


def speed_scale(speed: Any, config: MotionMetricsConfig | None = None) -> np.ndarray:
    """Miss-threshold scale by the current speed (SpeedScaleFactor): scale_lower below the lower bound,
    scale_upper above the upper bound, linear in between. The displacement is divided by it."""
    config = config or challenge_config()
    lo, hi = float(np.float32(config.speed_lower_bound)), float(np.float32(config.speed_upper_bound))
    s_lo, s_hi = float(np.float32(config.speed_scale_lower)), float(np.float32(config.speed_scale_upper))
    speed = np.asarray(speed, np.float64)
    scale = s_lo + (s_hi - s_lo) * ((speed - lo) / (hi - lo))
    return np.where(speed < lo, s_lo, np.where(speed > hi, s_hi, scale))


def _normalize_angle_f32(rad: np.ndarray) -> np.ndarray:
    """waymo's NormalizeAngle<float>: wrap to [-pi, pi) with its float32 PositiveModulo."""
    lo, hi = np.float32(-np.pi), np.float32(np.pi)
    y = np.float32(hi - lo)
    x = (rad.astype(np.float32) - lo).astype(np.float32)
    mod = (x - np.trunc(x * (np.float32(1) / y)).astype(np.float32) * y).astype(np.float32)
    shifted = (y + mod).astype(np.float32)
    wrapped = np.where(mod >= 0, mod, np.where(shifted >= y, np.float32(0), shifted)).astype(np.float32)
    return (wrapped + lo).astype(np.float32)


def classify_trajectory(start: Any, end: Any, classifier: str = "2024") -> np.ndarray:
    """Waymo's ClassifyTrack from the current state and the last valid future state, states [..., 7]
    (x, y, length, width, heading, vx, vy): TrajectoryType ids [...].

    "2024": stationary if max speed < 2 m/s and displacement < 3 m; else straight (|wrapped heading
    change| < pi/6) with lateral offset < 2.5 m, else straight left/right; else a right turn when the end
    lies to the right (a U-turn when it lies behind, longitudinal < 0), else a left turn or U-turn.
    "pre2024": 5 m, 5 m lateral, -5 m U-turn, raw heading difference, right only if also turning right.
    """
    start, end = _f32(start), _f32(end)
    x_delta = end[..., 0].astype(np.float64) - start[..., 0].astype(np.float64)
    y_delta = end[..., 1].astype(np.float64) - start[..., 1].astype(np.float64)
    displacement = np.hypot(x_delta, y_delta)
    raw_diff = (end[..., 4] - start[..., 4]).astype(np.float32)
    h = start[..., 4].astype(np.float64)
    c, s = np.cos(h), np.sin(h)
    lon = x_delta * c + y_delta * s  # rotated by -heading: the start's frame
    lat = -x_delta * s + y_delta * c
    dx, dy = lon.astype(np.float32), lat.astype(np.float32)
    max_speed = np.maximum(np.hypot(start[..., 5], start[..., 6]), np.hypot(end[..., 5], end[..., 6]))
    straight_limit = np.float32(np.pi / 6.0)
    T = TrajectoryType
    if classifier == "2024":
        heading_diff = _normalize_angle_f32(raw_diff)
        stationary = (max_speed < np.float32(2.0)) & (displacement < 3.0)
        straight_lateral, u_turn_lon = 2.5, np.float32(0.0)
        right = dy < 0
        u_right = dx < u_turn_lon
    elif classifier == "pre2024":
        heading_diff = raw_diff
        stationary = (max_speed < np.float32(2.0)) & (displacement < 5.0)
        straight_lateral, u_turn_lon = 5.0, np.float32(-5.0)
        right = (heading_diff < -straight_limit) & (dy < 0)
        u_right = lon < -5.0
    else:
        raise ValueError(f"classify_trajectory: classifier must be one of {CLASSIFIERS}, got {classifier!r}")
    straight = np.abs(heading_diff) < straight_limit
    types = np.where(
        dx < u_turn_lon, T.LEFT_U_TURN, T.LEFT_TURN)
    types = np.where(right, np.where(u_right, T.RIGHT_U_TURN, T.RIGHT_TURN), types)
    types = np.where(straight, np.where(np.abs(lat) < straight_lateral, T.STRAIGHT,
                                        np.where(dy < 0, T.STRAIGHT_RIGHT, T.STRAIGHT_LEFT)), types)
    return np.where(stationary, T.STATIONARY, types).astype(np.int64)


def classify_tracks(track: Any, valid: Any, current: int, classifier: str = "2024") -> np.ndarray:
    """Trajectory type [...] of ground-truth tracks [..., TG, 7] with valid [..., TG]: the state at `current`
    against the last valid one after it; -1 where either is missing."""
    track, valid = _f32(track), np.asarray(valid, bool)
    future = valid[..., current + 1:]
    if future.shape[-1] == 0:
        return np.full(valid.shape[:-1], -1, np.int64)
    last = current + future.shape[-1] - np.argmax(future[..., ::-1], axis=-1)
    end = np.take_along_axis(track, last[..., None, None], axis=-2)[..., 0, :]
    types = classify_trajectory(track[..., current, :], end, classifier)
    return np.where(future.any(-1) & valid[..., current], types, -1)


def box_headings(xy: np.ndarray) -> np.ndarray:
    """Box heading of each predicted position [..., T, 2] -> [..., T] (PredictionToPolygon): the first
    and last segments' directions at the ends, between them the mean angle of the two adjacent segments."""
    seg = np.diff(xy, axis=-2)
    angle = np.arctan2(seg[..., 1], seg[..., 0])  # [..., T-1]
    if angle.shape[-1] == 0:
        return np.zeros(xy.shape[:-1])
    prev, nxt = angle[..., :-1], angle[..., 1:]
    middle = np.arctan2(np.sin(nxt) + np.sin(prev), np.cos(nxt) + np.cos(prev))
    return np.concatenate([angle[..., :1], middle, angle[..., -1:]], axis=-1)


def boxes_overlap(
    center_a: Any, heading_a: Any, length_a: Any, width_a: Any,
    center_b: Any, heading_b: Any, length_b: Any, width_b: Any,
) -> np.ndarray:
    """Whether oriented boxes a and b (broadcast) intersect with positive area, as the op decides it (it
    computes the intersection area and tests > 0): closed_loop's separating-axis test, strict."""
    ca, ha, la, wa, cb, hb, lb, wb = (np.asarray(v, np.float64) for v in (
        center_a, heading_a, length_a, width_a, center_b, heading_b, length_b, width_b))
    return closed_loop.boxes_overlap(ca, ha, np.stack([la, wa], -1), cb, hb, np.stack([lb, wb], -1),
                                     positive_area=True)


def average_precision(confidence: Any, true_positive: Any, num_trajectories: int) -> float:
    """Waymo's AP of one bucket (ComputeMeanAveragePrecision): samples by confidence descending, false
    positives first among ties; precision/recall in float32; area under the interpolated PR curve."""
    conf = np.asarray(confidence, np.float32)
    tp = np.asarray(true_positive, bool)
    if conf.size == 0:
        return 0.0
    order = np.lexsort((tp, -conf))
    positives = np.cumsum(tp[order]).astype(np.float32)
    precision = positives / np.arange(1, conf.size + 1, dtype=np.float32)
    recall = positives / np.float32(num_trajectories)
    # Records: points whose precision beats every point to their right (the last point always counts).
    right_max = np.concatenate([np.maximum.accumulate(precision[::-1])[::-1][1:], [-np.inf]])
    rec = np.flatnonzero(precision > right_max)
    steps = (precision[rec[1:]] * (recall[rec[1:]] - recall[rec[:-1]])).astype(np.float32)
    return float(np.sum(steps[::-1].astype(np.float64)) + float(recall[rec[0]] * precision[rec[0]]))


def _mean_average_precision(conf: np.ndarray, tp: np.ndarray, bucket: np.ndarray) -> float:
    """ComputeMapMetric: mean AP over the non-empty trajectory-type buckets; conf/tp [G,K], bucket [G]."""
    aps = [average_precision(conf[bucket == b].ravel(), tp[bucket == b].ravel(), int((bucket == b).sum()))
           for b in np.unique(bucket)]  # at most 8 buckets
    return float(np.mean(aps)) if aps else 0.0


# ---- the op ------------------------------------------------------------------------------


def _check_inputs(cfg: MotionMetricsConfig, pred, score, gt, gt_valid, idx, mask, otype) -> None:
    def need(ok: bool, what: str) -> None:
        if not ok:
            raise ValueError(f"motion_metrics: {what}")

    need(pred.ndim == 6 and pred.shape[-1] == 2, f"prediction_trajectory must be [B,M,K,N,T,2], got {pred.shape}")
    b, m, k, n, t, _ = pred.shape
    need(score.shape == (b, m, k), f"prediction_score must be [B,M,K]={(b, m, k)}, got {score.shape}")
    need(gt.ndim == 4 and gt.shape[0] == b and gt.shape[3] == 7,
         f"ground_truth_trajectory must be [B,A,TG,7] with B={b}, got {gt.shape}")
    need(gt_valid.shape == gt.shape[:3], f"ground_truth_is_valid must be [B,A,TG]={gt.shape[:3]}, got {gt_valid.shape}")
    need(idx.shape == (b, m, n), f"prediction_ground_truth_indices must be [B,M,N]={(b, m, n)}, got {idx.shape}")
    need(mask.shape == (b, m, n), f"prediction_ground_truth_indices_mask must be [B,M,N], got {mask.shape}")
    need(otype.shape == gt.shape[:2], f"object_type must be [B,A]={gt.shape[:2]}, got {otype.shape}")
    need(t == cfg.num_prediction_steps, f"prediction_trajectory has {t} steps; the config's future of "
         f"{cfg.track_future_samples} track steps at {cfg.prediction_steps_per_second} Hz needs "
         f"{cfg.num_prediction_steps}")
    need(gt.shape[2] == cfg.num_track_steps, f"ground_truth_trajectory has {gt.shape[2]} steps; the config needs "
         f"{cfg.num_track_steps} (history {cfg.track_history_samples} + 1 + future {cfg.track_future_samples})")
    need(bool(np.isfinite(pred).all()), "prediction_trajectory has non-finite values")
    need(bool(((otype >= 0) & (otype <= TYPE_OTHER)).all()), "object_type values must be 0..4 (Track.ObjectType)")
    used = idx[mask]
    need(bool(((used >= 0) & (used < gt.shape[1])).all()),
         f"prediction_ground_truth_indices outside [0, {gt.shape[1]})")
    bi = np.broadcast_to(np.arange(b)[:, None, None], idx.shape)
    need(bool(gt_valid.any(-1)[bi[mask], used].all()),
         "prediction_ground_truth_indices points at an agent without any valid ground-truth step")


def motion_metrics(
    config: MotionMetricsConfig | None,
    prediction_trajectory: Any,
    prediction_score: Any,
    ground_truth_trajectory: Any,
    ground_truth_is_valid: Any,
    prediction_ground_truth_indices: Any,
    prediction_ground_truth_indices_mask: Any,
    object_type: Any,
) -> dict[str, np.ndarray]:
    """The op's metrics: {min_ade, min_fde, miss_rate, overlap_rate, mAP}, each float32 [breakdowns].

    prediction_trajectory [B,M,K,N,T,2] (T prediction steps at the prediction rate, the first at
    1/rate s after the current step), prediction_score [B,M,K], ground_truth_trajectory [B,A,TG,7]
    (x, y, length, width, heading, vx, vy at the track rate, TG = history + 1 + future),
    ground_truth_is_valid [B,A,TG], prediction_ground_truth_indices [B,M,N] (into A) with its mask,
    object_type [B,A]. Each batch entry is one scenario; agent ids are their indices.
    `config=None` is the challenge config.
    """
    cfg = config or challenge_config()
    pred = _f32(prediction_trajectory).astype(np.float64)
    score = _f32(prediction_score)
    gt = _f32(ground_truth_trajectory)
    gt_valid = np.asarray(ground_truth_is_valid, bool)
    idx = np.asarray(prediction_ground_truth_indices, np.int64)
    mask = np.asarray(prediction_ground_truth_indices_mask, bool)
    otype = np.asarray(object_type, np.int64)
    _check_inputs(cfg, pred, score, gt, gt_valid, idx, mask, otype)
    b, m, k, n, t, _ = pred.shape
    kk = min(k, cfg.max_predictions)
    cur = cfg.track_history_samples
    steps = cfg.track_steps()

    group = mask.any(-1)  # [B,M] groups the op evaluates
    bi = np.arange(b)[:, None, None]
    safe = np.where(mask, idx, 0)
    track = gt[bi, safe]  # [B,M,N,TG,7]
    tvalid = gt_valid[bi, safe] & mask[..., None]
    fut = track[:, :, :, steps].astype(np.float64)  # [B,M,N,T,7] ground truth at each prediction step
    fvalid = tvalid[:, :, :, steps]  # [B,M,N,T]
    members = mask.sum(-1)  # [B,M]

    # Group object type: the member type of highest priority.
    prio = np.where(mask, _OBJECT_PRIORITY[otype[bi, safe]], 0).max(-1)
    gtype = np.where(group, _OBJECT_BY_PRIORITY[prio], -1)  # [B,M]

    # Displacements of the first kk joint predictions: [B,M,kk,N,T].
    first = pred[:, :, :kk]
    diff = first - fut[:, :, None, :, :, :2]
    dist = np.hypot(diff[..., 0], diff[..., 1])
    valid_k = fvalid[:, :, None]
    ade_sum = np.cumsum(np.where(valid_k, dist, 0.0), axis=-1)
    ade_cnt = np.cumsum(fvalid, axis=-1)  # [B,M,N,T]

    # Miss thresholds: displacement in the ground truth's heading frame, divided by the speed scale.
    heading = fut[..., 4][:, :, None]
    c, s = np.cos(heading), np.sin(heading)
    lon = diff[..., 0] * c + diff[..., 1] * s
    lat = -diff[..., 0] * s + diff[..., 1] * c
    speed = np.hypot(track[..., cur, 5], track[..., cur, 6]).astype(np.float64)  # float32 hypot, as the op
    scale = speed_scale(speed, cfg)[:, :, None, :, None]
    lat, lon = np.abs(lat / scale), np.abs(lon / scale)

    # Trajectory-type bucket per group (mAP): the member type of highest priority, right U-turns as right turns.
    ttype = classify_tracks(track, tvalid, cur, cfg.trajectory_classifier)  # [B,M,N]
    known = (ttype >= 0) & mask
    tprio = np.where(known, _TRAJECTORY_PRIORITY[np.maximum(ttype, 0)], 0).max(-1)
    bucket = _TRAJECTORY_BY_PRIORITY[tprio]
    bucket = np.where(bucket == TrajectoryType.RIGHT_U_TURN, TrajectoryType.RIGHT_TURN, bucket)
    bucket = np.where(known.any(-1), bucket, -1)  # [B,M]

    # mAP ranking: the first kk predictions by confidence; only a group's first hit is a true positive.
    conf = score[:, :, :kk]
    order = np.argsort(-conf, axis=-1, kind="stable")
    conf_sorted = np.take_along_axis(conf, order, -1)

    overlap_upto = _overlap_up_to_each_step(cfg, pred, score, fut, mask, gt, gt_valid, safe)  # [B,M,T]

    result = {key: [] for key in METRIC_KEYS}
    for btype in BREAKDOWN_TYPES:
        for step_cfg in cfg.step_configurations:
            st = step_cfg.measurement_step
            rows = group & (gtype == btype)
            if not rows.any():
                for key in METRIC_KEYS:
                    result[key].append(-1.0)
                continue
            # minADE / minFDE: groups whose members all have a valid step (up to / at) the measurement step.
            ade_ok = rows & ((ade_cnt[..., st] > 0) | ~mask).all(-1)
            ade = np.where(mask[:, :, None], ade_sum[..., st] / np.maximum(ade_cnt[..., st], 1)[:, :, None], 0.0)
            joint_ade = ade.sum(-1) / np.maximum(members, 1)[..., None]  # [B,M,kk]
            at_step = rows & (fvalid[..., st] | ~mask).all(-1)
            fde = np.where(mask[:, :, None], dist[..., st], 0.0).sum(-1) / np.maximum(members, 1)[..., None]
            hit = ((lat[..., st] <= np.float32(step_cfg.lateral_miss_threshold))
                   & (lon[..., st] <= np.float32(step_cfg.longitudinal_miss_threshold)) | ~mask[:, :, None]).all(-1)
            result["min_ade"].append(_mean(joint_ade.min(-1)[ade_ok]))
            result["min_fde"].append(_mean(fde.min(-1)[at_step]))
            result["miss_rate"].append(_mean((~hit.any(-1))[at_step].astype(np.float64)))
            result["overlap_rate"].append(_mean(overlap_upto[..., st][rows].astype(np.float64)))
            measured = at_step & (bucket >= 0)
            hit_sorted = np.take_along_axis(hit, order, -1)
            first_hit = hit_sorted & (np.cumsum(hit_sorted, axis=-1) == 1)
            result["mAP"].append(_mean_average_precision(conf_sorted[measured], first_hit[measured], bucket[measured]))
    return {key: np.asarray(v, np.float32) for key, v in result.items()}


def _mean(values: np.ndarray) -> float:
    """Accumulator::Mean: the mean, 0 without measurements."""
    return float(values.mean()) if values.size else 0.0


def _overlap_up_to_each_step(cfg, pred, score, fut, mask, gt, gt_valid, safe, max_pairs: int = 4_000_000) -> np.ndarray:
    """[B,M,T]: does the most confident joint prediction's box overlap another agent's ground-truth box at
    some prediction step <= t (ComputeOverlapRate)? Computed in chunks of scenarios to bound memory."""
    b, m, k, n, t, _ = pred.shape
    if t < 2:
        return np.zeros((b, m, t), bool)
    # Most confident: normalised confidences (float32; uniform when they sum to 0) cut to max_predictions.
    total = np.cumsum(score, axis=-1, dtype=np.float32)[..., -1:]
    norm = np.where(total == 0, np.float32(1.0 / k), score / np.where(total == 0, np.float32(1), total))
    kept = np.zeros((b, m, cfg.max_predictions), np.float32)
    kept[..., : min(k, cfg.max_predictions)] = norm[..., : cfg.max_predictions]
    top = np.argmax(kept, axis=-1)  # [B,M]
    xy = np.take_along_axis(pred, top[:, :, None, None, None, None], axis=2)[:, :, 0]  # [B,M,N,T,2]
    heading = box_headings(xy)
    steps = cfg.track_steps()
    cur = cfg.track_history_samples
    others = gt[:, :, steps].astype(np.float64)  # [B,A,T,7]
    a = gt.shape[1]
    others_valid = gt_valid[:, :, steps] & gt_valid[:, :, cur : cur + 1]  # [B,A,T]
    others_t = others.transpose(0, 2, 1, 3)  # [B,T,A,7]
    usable = others_valid.transpose(0, 2, 1)  # [B,T,A]
    # Candidates: pairs whose circumscribed circles meet (a looser form of the op's bounding-box prefilter).
    r_pred = 0.5 * np.hypot(fut[..., 2], fut[..., 3])  # [B,M,N,T]
    r_other = 0.5 * np.hypot(others_t[..., 2], others_t[..., 3])  # [B,T,A]
    hit = np.zeros((b, m, n, t), bool)
    chunk = max(1, max_pairs // max(1, m * n * t * a))
    for lo in range(0, b, chunk):  # chunks of scenarios (bounded memory), not a loop over agents
        sl = slice(lo, lo + chunk)
        dx = xy[sl][..., None, 0] - others_t[sl][:, None, None, :, :, 0]  # [b,M,N,T,A]
        dy = xy[sl][..., None, 1] - others_t[sl][:, None, None, :, :, 1]
        reach = r_pred[sl][..., None] + r_other[sl][:, None, None]
        candidate = ((dx * dx + dy * dy <= reach * reach) & usable[sl][:, None, None]
                     & (safe[sl][..., None, None] != np.arange(a))  # not the predicted agent's own track
                     & mask[sl][..., None, None])
        bb, mm, nn, tt, aa = np.nonzero(candidate)
        bb = bb + lo
        own, other = fut[bb, mm, nn, tt], others_t[bb, tt, aa]
        ok = boxes_overlap(xy[bb, mm, nn, tt], heading[bb, mm, nn, tt], own[:, 2], own[:, 3],
                           other[:, :2], other[:, 4], other[:, 2], other[:, 3])
        hit[bb[ok], mm[ok], nn[ok], tt[ok]] = True
    hit &= mask[..., None]
    return np.logical_or.accumulate(hit.any(2), axis=-1)
