"""Closed-loop driving metrics over batched numpy arrays: collision, offroad, progress, log divergence,
kinematic infeasibility, jerk and goal reached, per step and accumulated per episode.

Shapes: the controlled agents are `[B, A]` (scenes x controlled slots), the other agents `[B, N]`,
map segments gathered per controlled agent `[B, A, C]`. Every function is pure except
`EpisodeMetrics`, which accumulates the per-step values of an episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from mpp_env.data.scenario import wrap_angle


# ---- geometry ------------------------------------------------------------------------------
def box_corners(xy: np.ndarray, heading: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Corners [..., 4, 2] of oriented boxes: centre `xy [...,2]`, `heading [...]`, `size [...,2]` (length, width)."""
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    half_l, half_w = 0.5 * size[..., 0:1], 0.5 * size[..., 1:2]
    sign_l = np.array([1.0, 1.0, -1.0, -1.0])
    sign_w = np.array([1.0, -1.0, -1.0, 1.0])
    lx, ly = sign_l * half_l, sign_w * half_w
    return np.stack([xy[..., 0:1] + c * lx - s * ly, xy[..., 1:2] + s * lx + c * ly], -1)


def boxes_overlap(
    xy_a: np.ndarray, heading_a: np.ndarray, size_a: np.ndarray,
    xy_b: np.ndarray, heading_b: np.ndarray, size_b: np.ndarray, positive_area: bool = False,
) -> np.ndarray:
    """Separating-axis test of two sets of oriented boxes (broadcast against each other) -> bool [...].
    Boxes that only touch overlap, unless `positive_area` (the WOMD op: intersection area > 0)."""
    ca, cb = box_corners(xy_a, heading_a, size_a), box_corners(xy_b, heading_b, size_b)
    ha, hb = np.broadcast_arrays(heading_a, heading_b)
    # The four candidate axes: each box's heading and its normal.
    angles = np.stack([ha, ha + np.pi / 2, hb, hb + np.pi / 2], -1)
    ax, ay = np.cos(angles)[..., :, None], np.sin(angles)[..., :, None]  # [..., 4, 1]
    proj_a = ax * ca[..., None, :, 0] + ay * ca[..., None, :, 1]  # [..., 4 axes, 4 corners]
    proj_b = ax * cb[..., None, :, 0] + ay * cb[..., None, :, 1]
    if positive_area:
        overlap = np.minimum(proj_a.max(-1), proj_b.max(-1)) - np.maximum(proj_a.min(-1), proj_b.min(-1))
        return (overlap > 1e-9).all(-1)
    separated = (proj_a.max(-1) < proj_b.min(-1)) | (proj_b.max(-1) < proj_a.min(-1))
    return ~separated.any(-1)


@dataclass(frozen=True)
class Segments:
    """Segments a-b prepared for repeated distance queries: a's coordinates, the vector a->b and its squared
    length (floored at 1e-12), each [...] (what point_segment_distance would recompute per call)."""

    ax: np.ndarray
    ay: np.ndarray
    abx: np.ndarray
    aby: np.ndarray
    ab2: np.ndarray


def segments(a: np.ndarray, b: np.ndarray) -> Segments:
    """Segments from end points a, b [..., 2]."""
    abx, aby = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return Segments(a[..., 0], a[..., 1], abx, aby, np.maximum(abx * abx + aby * aby, 1e-12))


def distance_to_segments(p: np.ndarray, seg: Segments) -> tuple[np.ndarray, np.ndarray]:
    """Distance [...] from points p [..., 2] to prepared segments (broadcast) and the closest point's fraction t."""
    apx, apy = p[..., 0] - seg.ax, p[..., 1] - seg.ay
    t = np.minimum(np.maximum((apx * seg.abx + apy * seg.aby) / seg.ab2, 0.0), 1.0)
    return np.sqrt((apx - t * seg.abx) ** 2 + (apy - t * seg.aby) ** 2), t


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance [...] from points to segments a-b (broadcast) and the fraction t [...] of the closest point."""
    return distance_to_segments(p, segments(a, b))


def segments_intersect(p0: np.ndarray, p1: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether segment p0-p1 properly crosses segment a-b (broadcast) -> bool [...]."""

    def cross(o: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return (u[..., 0] - o[..., 0]) * (v[..., 1] - o[..., 1]) - (u[..., 1] - o[..., 1]) * (v[..., 0] - o[..., 0])

    d1, d2 = cross(a, b, p0), cross(a, b, p1)
    d3, d4 = cross(p0, p1, a), cross(p0, p1, b)
    return (d1 * d2 < 0) & (d3 * d4 < 0)


# ---- per-step metrics -----------------------------------------------------------------------
def collisions(
    xy: np.ndarray, heading: np.ndarray, size: np.ndarray, index: np.ndarray,
    all_xy: np.ndarray, all_heading: np.ndarray, all_size: np.ndarray, all_valid: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Controlled boxes `[B,A]` against every valid agent `[B,N]` (itself excluded by `index [B,A]`).

    Returns (collided [B,A] bool, overlapping [B,A,N] bool).
    """
    n = all_xy.shape[1]
    others = all_valid[:, None, :] & (np.arange(n)[None, None, :] != index[..., None])
    # Only pairs whose bounding circles touch can overlap: the separating-axis test runs on those alone.
    dx = xy[:, :, None, 0] - all_xy[:, None, :, 0]
    dy = xy[:, :, None, 1] - all_xy[:, None, :, 1]
    reach = 0.5 * (np.hypot(size[..., 0], size[..., 1])[:, :, None] + np.hypot(all_size[..., 0],
                                                                              all_size[..., 1])[:, None, :])
    bi, ai, ni = np.nonzero(others & (dx * dx + dy * dy <= reach * reach))
    overlap = np.zeros(others.shape, bool)
    if bi.size:
        overlap[bi, ai, ni] = boxes_overlap(xy[bi, ai], heading[bi, ai], size[bi, ai], all_xy[bi, ni],
                                            all_heading[bi, ni], all_size[bi, ni])
    return overlap.any(-1), overlap


# Offroad: farther than this from every lane centre (m) ...
MAX_LANE_DISTANCE = 3.0
# ... or crossing a road edge farther than this from a lane centre (m; edges crossed closer are legitimate).
EDGE_LANE_DISTANCE = 1.5


def offroad(
    xy: np.ndarray, prev_xy: np.ndarray, lane_a: np.ndarray, lane_b: np.ndarray, lane_mask: np.ndarray,
    edge_a: np.ndarray, edge_b: np.ndarray, edge_mask: np.ndarray, max_lane_distance: float = MAX_LANE_DISTANCE,
    edge_lane_distance: float = EDGE_LANE_DISTANCE,
) -> tuple[np.ndarray, np.ndarray]:
    """Offroad [B,A]: farther than `max_lane_distance` from every lane centre, or crossing a road edge
    while more than `edge_lane_distance` from a lane centre (edges drawn across lanes where roads
    join, as at roundabout entries, are crossed legitimately close to a lane centre).

    Lane and edge segments are those near each agent, `[B,A,C,2]` with masks `[B,A,C]`. Scenes with
    no lane centre nearby judge by the road edges alone. Returns (offroad, lane distance [B,A]).
    """
    d, _ = point_segment_distance(xy[:, :, None], lane_a, lane_b)
    crossed = (segments_intersect(prev_xy[:, :, None], xy[:, :, None], edge_a, edge_b) & edge_mask).any(-1)
    return offroad_from(d, lane_mask, crossed, max_lane_distance, edge_lane_distance)


def offroad_from(lane_distance: np.ndarray, lane_mask: np.ndarray, crossed_edge: np.ndarray,
                 max_lane_distance: float = MAX_LANE_DISTANCE, edge_lane_distance: float = EDGE_LANE_DISTANCE
                 ) -> tuple[np.ndarray, np.ndarray]:
    """`offroad`'s verdict from distances to the nearby segments [B,A,C] (lanes where `lane_mask`) and whether
    the step crossed a road edge [B,A]: for callers that already hold those distances."""
    d = np.where(lane_mask, lane_distance, np.inf)
    lane_dist = d.min(-1) if d.shape[-1] else np.full(crossed_edge.shape, np.inf)
    has_lanes = lane_mask.any(-1)
    far = has_lanes & (lane_dist > max_lane_distance)
    crossed = crossed_edge & (~has_lanes | (lane_dist > edge_lane_distance))
    return far | crossed, np.where(has_lanes, lane_dist, 0.0)


def route_progress(xy: np.ndarray, route_xy: np.ndarray, route_s: np.ndarray, route_count: np.ndarray) -> np.ndarray:
    """Arc length [B,A] of the projection of `xy` onto the logged route `route_xy [B,A,T,2]` (s `[B,A,T]`)."""
    return progress_on_route(xy, Route.of(route_xy, route_s, route_count))


@dataclass(frozen=True)
class Route:
    """A logged route prepared for repeated projections: its segments [B,A,T-1], which of them are real
    (`ok`), and the arc length at each segment's ends (`s0`, `s1`)."""

    seg: Segments
    ok: np.ndarray
    s0: np.ndarray
    s1: np.ndarray

    @staticmethod
    def of(route_xy: np.ndarray, route_s: np.ndarray, route_count: np.ndarray) -> Route:
        """From `route_progress`'s arguments."""
        seg = segments(route_xy[:, :, :-1], route_xy[:, :, 1:])
        ok = np.arange(route_xy.shape[2] - 1)[None, None] < np.maximum(route_count - 1, 1)[..., None]
        return Route(seg, ok, route_s[:, :, :-1], route_s[:, :, 1:])


def progress_on_route(xy: np.ndarray, route: Route) -> np.ndarray:
    """`route_progress` on a prepared Route."""
    d, t = distance_to_segments(xy[:, :, None], route.seg)
    i = np.argmin(np.where(route.ok, d, np.inf), -1)[..., None]
    s0 = np.take_along_axis(route.s0, i, -1)[..., 0]
    s1 = np.take_along_axis(route.s1, i, -1)[..., 0]
    frac = np.take_along_axis(t, i, -1)[..., 0]
    return s0 + frac * (s1 - s0)


def log_divergence(xy: np.ndarray, log_xy: np.ndarray, log_valid: np.ndarray) -> np.ndarray:
    """Distance [B,A] to the logged position at the same step (0 where the log is invalid)."""
    return np.where(log_valid, np.linalg.norm(xy - log_xy, axis=-1), 0.0)


@dataclass(frozen=True)
class KinematicLimits:
    """Physical limits beyond which a trajectory is infeasible (defaults: the bicycle model's, 5% slack)."""

    max_accel: float = 6.0
    max_curvature: float = 0.3
    slack: float = 1.05
    min_distance: float = 0.05  # m per step below which curvature is not judged (noise)


def kinematics(
    xy: np.ndarray, heading: np.ndarray, speed: np.ndarray, dt: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Acceleration, curvature and jerk [B,A] at the last of four steps `xy [B,A,4,2]`, `heading/speed [B,A,4]`."""
    dt = dt.reshape((-1,) + (1,) * (speed.ndim - 2))
    accel = np.diff(speed, axis=-1) / dt[..., None]  # [B,A,3]
    jerk = (accel[..., -1] - accel[..., -2]) / dt
    dist = np.linalg.norm(xy[..., -1, :] - xy[..., -2, :], axis=-1)
    dyaw = wrap_angle(heading[..., -1] - heading[..., -2])
    curvature = np.where(dist > 1e-6, dyaw / np.maximum(dist, 1e-6), 0.0)
    return accel[..., -1], curvature, jerk


def infeasible(accel: np.ndarray, curvature: np.ndarray, step_distance: np.ndarray,
               limits: KinematicLimits = KinematicLimits()) -> np.ndarray:
    """Acceleration or curvature beyond the limits [B,A] bool."""
    over_accel = np.abs(accel) > limits.max_accel * limits.slack
    over_curv = (np.abs(curvature) > limits.max_curvature * limits.slack) & (step_distance > limits.min_distance)
    return over_accel | over_curv


def goal_reached(xy: np.ndarray, goal_xy: np.ndarray, radius: float = 2.0) -> np.ndarray:
    """Within `radius` metres of the goal (the final logged position) [B,A] bool."""
    return np.linalg.norm(xy - goal_xy, axis=-1) < radius


# ---- episodes -------------------------------------------------------------------------------
EPISODE_KEYS = (
    "collision", "offroad", "goal_reached", "progress", "progress_ratio", "log_divergence",
    "max_log_divergence", "infeasible_rate", "mean_abs_jerk", "steps",
)


# EpisodeMetrics.result's names, in its order.
EPISODE_METRICS = ("collision", "offroad", "goal_reached", "progress", "progress_ratio", "log_divergence",
                   "max_log_divergence", "infeasible_rate", "mean_abs_jerk", "steps")


class EpisodeMetrics:
    """Accumulates per-step metrics of `[B, A]` controlled agents into episode metrics.

    Kept packed (sums of divergence, infeasible, |jerk|, steps, then max divergence and progress [6, B, A]; the
    collision / offroad / goal flags [3, B, A]) so that an update is one kernel and a reset two writes."""

    def __init__(self, shape: tuple[int, ...]):
        self.shape = shape
        self._f = np.zeros((6, *shape))
        self._any = np.zeros((3, *shape), bool)
        self._route_length = np.ones(shape)

    def reset(self, where: np.ndarray | slice = slice(None), route_length: np.ndarray | None = None) -> None:
        """Clear the entries `where` (a [B] or [B,A] mask or slice) for a new episode."""
        self._f[:, where] = 0.0
        self._any[:, where] = False
        if route_length is not None:
            self._route_length[where] = np.maximum(route_length[where] if np.ndim(route_length) else route_length, 1e-3)

    def update(self, step: dict[str, np.ndarray], active: np.ndarray) -> None:
        """Add one step's metrics (`collision, offroad, goal_reached, progress, log_divergence,
        infeasible, jerk`: [B,A]) for the `active` [B,A] entries."""
        shape = self.shape

        def flat(x: np.ndarray) -> np.ndarray:
            return x.reshape(-1) if x.shape == shape else np.broadcast_to(x, shape).reshape(-1)

        _episode_update(self._f.reshape(6, -1), self._any.reshape(3, -1), flat(step["collision"]),
                        flat(step["offroad"]), flat(step["goal_reached"]), flat(step["log_divergence"]),
                        flat(step["infeasible"]), flat(step["jerk"]), flat(step["progress"]), flat(np.asarray(active)))

    def result(self) -> dict[str, np.ndarray]:
        """The episode metrics so far, each [B,A] (fresh arrays, filled by one kernel)."""
        values = np.empty((6, *self.shape))
        flags = np.empty((3, *self.shape), bool)
        steps = np.empty(self.shape, np.int64)
        _episode_result(self._f.reshape(6, -1), self._any.reshape(3, -1), self._route_length.reshape(-1),
                        values.reshape(6, -1), flags.reshape(3, -1), steps.reshape(-1))
        # A route shorter than half a metre (a parked vehicle's log) counts as complete (progress_ratio 1).
        return dict(zip(EPISODE_METRICS, (flags[0], flags[1], flags[2], *values, steps)))


@njit(cache=True)
def _episode_result(f: np.ndarray, flags: np.ndarray, route_length: np.ndarray, values: np.ndarray,
                    out_flags: np.ndarray, steps: np.ndarray) -> None:
    """EpisodeMetrics.result on flat [M] entries: values [6,M] = progress, progress ratio (1 for a route under half a
    metre), mean divergence, max divergence, infeasible rate, mean |jerk| (sums over max(steps, 1)); the flags;
    the step counts. The numpy formulas' operations per value."""
    for m in range(f.shape[1]):
        n = max(f[3, m], 1.0)
        values[0, m] = f[5, m]
        values[1, m] = f[5, m] / route_length[m] if route_length[m] > 0.5 else 1.0
        values[2, m] = f[0, m] / n
        values[3, m] = f[4, m]
        values[4, m] = f[1, m] / n
        values[5, m] = f[2, m] / n
        for k in range(3):
            out_flags[k, m] = flags[k, m]
        steps[m] = np.int64(f[3, m])


@njit(cache=True)
def _episode_update(f: np.ndarray, flags: np.ndarray, collision: np.ndarray, offroad: np.ndarray, goal: np.ndarray,
                    divergence: np.ndarray, infeasible: np.ndarray, jerk: np.ndarray, progress: np.ndarray,
                    active: np.ndarray) -> None:
    """EpisodeMetrics.update on flat [M] entries (f [6,M], flags [3,M]): the same sums, in the same order, as
    the numpy formulas (inactive entries add 0.0; the maximum propagates NaN as np.maximum does)."""
    for m in range(active.shape[0]):
        act = active[m]
        flags[0, m] |= collision[m] and act
        flags[1, m] |= offroad[m] and act
        flags[2, m] |= goal[m] and act
        d = divergence[m]
        f[0, m] += d if act else 0.0
        f[1, m] += (1.0 if infeasible[m] else 0.0) if act else 0.0
        f[2, m] += abs(jerk[m]) if act else 0.0
        f[3, m] += 1.0 if act else 0.0
        if act:
            old = f[4, m]
            f[4, m] = d if d != d else (old if old != old or old >= d else d)
            f[5, m] = progress[m]
