"""Sim agents: how the agents the policy does not control move, vectorised over scenes and agents.

- `log`: replay the log (the default; not reactive).
- `constant_velocity`: keep the velocity of the episode's first step.
- `idm`: follow the agent's own logged path with Intelligent Driver Model speed control, yielding
  to any agent whose box is on that path ahead and to traffic whose path crosses or merges into it
  and reaches the conflict point first (reactive: it brakes for the policy's vehicle and each other).
- `predictor`: move to the predictor's most likely forecast one step ahead, refreshed each step
  (reactive, learned); the forecasts come from the environment, which owns the predictor.
Each returns the next step's (xy, heading, speed, valid) as [B,N,...] arrays for every agent; the
caller keeps those of the agents it simulates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from mpp_env.sim.arrays import gather
from mpp_env.sim.state import SimState

SIM_AGENTS = ("log", "idm", "constant_velocity", "predictor")
NextStep = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def log_replay(state: SimState) -> NextStep:
    """The logged state at step + 1."""
    return (state.at("log_xy", 1), state.at("log_heading", 1), state.at("log_speed", 1), state.at("log_valid", 1))


def constant_velocity(state: SimState) -> NextStep:
    """Straight ahead at the current speed and heading."""
    xy, heading, speed = state.at("xy"), state.at("heading"), state.at("speed")
    dt = state.dt[:, None, None]
    step = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[..., None] * dt
    return xy + step, heading, speed, state.at("valid")


def follow_forecast(state: SimState, next_xy: np.ndarray, has_forecast: np.ndarray) -> NextStep:
    """Move to the forecast position `next_xy [B,N,2]` (scene frame) where `has_forecast`, else constant velocity.

    Heading follows the displacement when the agent moves more than 5 cm, so a stationary forecast
    keeps the heading instead of spinning on noise.
    """
    cv_xy, cv_heading, cv_speed, valid = constant_velocity(state)
    xy = state.at("xy")
    delta = next_xy - xy
    dist = np.linalg.norm(delta, axis=-1)
    moving = dist > 0.05
    heading = np.where(moving, np.arctan2(delta[..., 1], delta[..., 0]), state.at("heading"))
    speed = dist / state.dt[:, None]
    use = has_forecast & np.isfinite(next_xy).all(-1)
    return (np.where(use[..., None], next_xy, cv_xy), np.where(use, heading, cv_heading),
            np.where(use, speed, cv_speed), valid)


@dataclass
class IDMParams:
    """Intelligent Driver Model parameters (Treiber et al. 2000) and the leader search, shared by every IDM agent."""

    max_accel: float = 2.0  # m/s^2
    comfortable_decel: float = 3.0  # m/s^2
    max_decel: float = 9.0  # m/s^2, the hardest braking
    headway: float = 1.2  # s
    min_gap: float = 2.0  # m
    delta: float = 4.0
    lookahead: float = 40.0  # m of path searched ahead, for the follower's path and each other agent's
    samples: int = 12  # points along each path ahead (the current position excluded)
    lane_half_width: float = 1.8  # m: an agent whose box comes this close to the path is on it
    candidates: int = 8  # nearest agents tested as leaders or conflicting traffic
    clear_buffer: float = 1.0  # s: yield to traffic that leaves the conflict area less than this before we arrive
    controlled_margin: float = 1.0  # s: yield to the controlled vehicle even when it arrives this much later


@dataclass
class LoggedPaths:
    """Each agent's logged path as arc-length-parametrised points: xy [B,N,T,2], s [B,N,T], count [B,N]."""

    xy: np.ndarray
    s: np.ndarray
    count: np.ndarray
    desired_speed: np.ndarray  # [B,N] the highest logged speed: IDM's free-road speed


def logged_paths(state: SimState) -> LoggedPaths:
    """The valid logged positions of each agent in time order, padded by repeating the last one."""
    valid = state.log_valid
    t = state.num_steps
    # Stable sort puts valid steps first, in time order.
    order = np.argsort(~valid, axis=-1, kind="stable")
    xy = gather(state.log_xy, order[..., None].repeat(2, -1), 2)
    count = valid.sum(-1)
    idx = np.minimum(np.arange(t), np.maximum(count - 1, 0)[..., None])
    xy = gather(xy, idx[..., None].repeat(2, -1), 2)
    seg = np.linalg.norm(np.diff(xy, axis=2), axis=-1)
    s = np.concatenate([np.zeros(seg.shape[:2] + (1,)), np.cumsum(seg, -1)], -1)
    desired = np.where(valid, np.abs(state.log_speed), 0.0).max(-1)
    return LoggedPaths(xy, s, count, desired)


def path_position(paths: LoggedPaths, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions [B,N,K,2] and tangent headings [B,N,K] at arc lengths `s [B,N,K]` (straight on past the end)."""
    s = np.broadcast_to(np.asarray(s, np.float64), paths.s.shape[:2] + np.shape(s)[-1:])
    xy = np.empty(s.shape + (2,))
    heading = np.empty(s.shape)
    path_position_into(paths.xy, paths.s, s, xy, heading)
    return xy, heading


@njit(cache=True)
def point_on_path(path_xy: np.ndarray, path_s: np.ndarray, b: int, n: int, k: int, sk: float, count: int,
                  out_xy: np.ndarray, out_heading: np.ndarray) -> None:
    """out_xy[b, n, k], out_heading[b, n, k]: the point at arc length sk of path (b, n), on the piece after its
    `count`-th point (the count of points at or before sk), or straight on past the end along the last piece."""
    t = path_s.shape[-1]
    i = min(max(count - 1, 0), max(t - 2, 0))
    j = min(i + 1, t - 1)
    s0, s1 = path_s[b, n, i], path_s[b, n, j]
    ax, ay = path_xy[b, n, i, 0], path_xy[b, n, i, 1]
    dx, dy = path_xy[b, n, j, 0] - ax, path_xy[b, n, j, 1] - ay
    norm = math.sqrt(dx * dx + dy * dy)
    if norm > 1e-6:
        safe = max(norm, 1e-6)
        ux, uy = dx / safe, dy / safe
    else:
        ux, uy = 0.0, 0.0
    frac = (sk - s0) / max(s1 - s0, 1e-6) if s1 - s0 > 1e-6 else 0.0
    frac = min(max(frac, 0.0), 1.0)
    over = max(sk - s1, 0.0)  # past the path's end: straight on along the last piece
    out_xy[b, n, k, 0] = ax + frac * dx + over * ux
    out_xy[b, n, k, 1] = ay + frac * dy + over * uy
    out_heading[b, n, k] = math.atan2(uy, ux)


@njit(cache=True)
def path_position_into(path_xy: np.ndarray, path_s: np.ndarray, s: np.ndarray, out_xy: np.ndarray,
                   out_heading: np.ndarray) -> None:
    """path_position's loop: the path piece holding each s, the point on it (or straight on past the end). The
    piece is found from the count of path points at or before s: by bisection on a path whose arc lengths are in
    order (as logged_paths builds them), by counting them all otherwise (NaN, or unordered arc lengths)."""
    t = path_s.shape[-1]
    for b in range(s.shape[0]):
        for n in range(s.shape[1]):
            ordered = True
            for m in range(t - 1):
                if not path_s[b, n, m] <= path_s[b, n, m + 1]:
                    ordered = False
                    break
            for k in range(s.shape[2]):
                sk = s[b, n, k]
                if ordered:  # the first point after sk: every point before it is at or before sk
                    lo, hi = 0, t
                    while lo < hi:
                        mid = (lo + hi) // 2
                        if path_s[b, n, mid] <= sk:
                            lo = mid + 1
                        else:
                            hi = mid
                    count = lo
                else:
                    count = 0
                    for m in range(t):
                        if path_s[b, n, m] <= sk:
                            count += 1
                point_on_path(path_xy, path_s, b, n, k, sk, count, out_xy, out_heading)


def idm_start(state: SimState, paths: LoggedPaths) -> tuple[np.ndarray, np.ndarray]:
    """Arc position and speed [B,N] of every agent at its current step (the IDM state to carry)."""
    before = (state.log_valid & (np.arange(state.num_steps) < state.step[:, None, None])).sum(-1)
    idx = np.minimum(before, np.maximum(paths.count - 1, 0))
    return gather(paths.s, idx[..., None], -1)[..., 0], np.abs(state.at("speed"))


def _path_ahead(state: SimState, paths: LoggedPaths, s: np.ndarray, p: IDMParams
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every valid agent's path ahead: points [B,N,K+1,2] and tangent headings [B,N,K+1] at distances d [K+1].

    IDM agents (`state.simulated`) start at their arc position `s`; the others (controlled, replayed)
    at their projection onto their own logged path, or straight ahead along their heading where they
    are farther than a half lane from it (a policy off its route) or have no logged path. Rows of
    agents not valid now are zero.
    """
    d = np.linspace(0.0, p.lookahead, p.samples + 1)
    xy_now, heading_now, valid_now = state.at("xy"), state.at("heading"), state.at("valid")
    start = np.where(state.simulated, s, 0.0)
    straight = np.zeros(start.shape, bool)
    pb, pi = np.nonzero(~state.simulated & valid_now)  # projected onto their logged path: few rows
    if pb.size:
        a, b = paths.xy[pb, pi, :-1], paths.xy[pb, pi, 1:]  # [R,T-1,2]
        ab = b - a
        seg_len2 = (ab * ab).sum(-1)
        rel = xy_now[pb, pi][:, None] - a
        t = np.clip((rel * ab).sum(-1) / np.maximum(seg_len2, 1e-12), 0.0, 1.0)
        lateral = np.linalg.norm(rel - t[..., None] * ab, axis=-1)
        lateral = np.where(np.arange(ab.shape[1]) < paths.count[pb, pi][:, None] - 1, lateral, np.inf)
        seg = np.argmin(lateral, -1)
        rows = np.arange(pb.size)
        start[pb, pi] = paths.s[pb, pi, seg] + t[rows, seg] * np.sqrt(seg_len2[rows, seg])
        straight[pb, pi] = ~(lateral[rows, seg] < p.lane_half_width)
    vb, vi = np.nonzero(valid_now)
    xy = np.zeros(start.shape + (p.samples + 1, 2))
    heading = np.zeros(start.shape + (p.samples + 1,))
    if vb.size:
        one = LoggedPaths(paths.xy[vb, vi][None], paths.s[vb, vi][None], paths.count[vb, vi][None],
                          paths.desired_speed[vb, vi][None])
        xy_v, heading_v = path_position(one, start[vb, vi][None, :, None] + d)
        xy[vb, vi], heading[vb, vi] = xy_v[0], heading_v[0]
    direction = np.stack([np.cos(heading_now), np.sin(heading_now)], -1)
    xy = np.where(straight[..., None, None], xy_now[:, :, None] + d[:, None] * direction[:, :, None], xy)
    heading = np.where(straight[..., None], heading_now[..., None], heading)
    return xy, heading, d


def _arrival_time(distance: np.ndarray, speed: np.ndarray, p: IDMParams) -> np.ndarray:
    """Seconds to cover `distance` from `speed` accelerating at `max_accel` (the earliest arrival), the same
    estimate for every agent so that two agents agree on which of them reaches a conflict first."""
    return (np.sqrt(speed * speed + 2.0 * p.max_accel * distance) - speed) / p.max_accel


def _idm_accel(p: IDMParams, speed: np.ndarray, v0: np.ndarray, gap: np.ndarray, lead_speed: np.ndarray) -> np.ndarray:
    """IDM acceleration toward a leader at `gap` m moving at `lead_speed` (inf gap: the free road)."""
    free = 1.0 - (speed / v0) ** p.delta
    s_star = p.min_gap + speed * p.headway + speed * (speed - lead_speed) / (
        2 * np.sqrt(p.max_accel * p.comfortable_decel))
    has = np.isfinite(gap)
    ratio = np.maximum(s_star, 0.0) / np.maximum(np.where(has, gap, 1.0), 0.1)
    return p.max_accel * (free - np.where(has, ratio**2, 0.0))


@njit(cache=True)
def project_on_paths(f_path: np.ndarray, c_xy: np.ndarray, d: np.ndarray, out_k: np.ndarray, out_lat: np.ndarray,
                     out_along: np.ndarray) -> None:
    """Each candidate's centre c_xy [F,M,2] projected onto its follower's path pieces ahead f_path [F,K+1,2] (points
    at distances d [K+1]): the nearest piece k (first of equals; the first piece only where the centre is not
    behind its start), the lateral distance to it and the distance along the path -> out_k, out_lat, out_along."""
    pieces = f_path.shape[1] - 1
    step = d[1] - d[0]
    for f in range(f_path.shape[0]):
        for m in range(c_xy.shape[1]):
            # Every piece at inf: argmin's first, piece 0. A NaN distance (a candidate without a position, which
            # idm_leaders masks with cand_ok) is skipped here where argmin would return it.
            best, best_k, best_t = np.inf, 0, 0.0
            for j in range(pieces):
                ax, ay = f_path[f, j, 0], f_path[f, j, 1]
                abx, aby = f_path[f, j + 1, 0] - ax, f_path[f, j + 1, 1] - ay
                rx, ry = c_xy[f, m, 0] - ax, c_xy[f, m, 1] - ay
                t_raw = (rx * abx + ry * aby) / max(abx * abx + aby * aby, 1e-12)
                t = min(max(t_raw, 0.0), 1.0)
                ex, ey = rx - t * abx, ry - t * aby
                lateral = math.sqrt(ex * ex + ey * ey)
                if j == 0:
                    best_t = t
                    if t_raw < 0:  # behind the follower
                        lateral = np.inf
                if lateral < best:
                    best, best_k, best_t = lateral, j, t
            out_k[f, m] = best_k
            out_lat[f, m] = best
            out_along[f, m] = d[best_k] + best_t * step


@njit(cache=True)
def first_conflicts(path32: np.ndarray, fb: np.ndarray, fi: np.ndarray, cand: np.ndarray, reach2: np.ndarray,
                    d: np.ndarray, half_len: np.ndarray, cand_ok: np.ndarray, out_k: np.ndarray, out_l: np.ndarray,
                    out_hit: np.ndarray, out_hit_now: np.ndarray) -> None:
    """Each (follower f, candidate m)'s first conflict: the follower's path point k (of K+1, its position now
    first) and the candidate's path point l (1..K, its position now excluded) closer than sqrt(reach2[f, m]),
    float32 squared distances, in row-major (k, l) order over the points k ahead of the follower's front
    (d[k] > half_len[f]) of valid candidates (cand_ok) -> out_k, out_l, out_hit. out_hit_now: any l within reach
    of the follower's position now (k = 0, whatever its front and the candidate's validity). Paths path32
    [B,N,K+1,2]; follower rows (fb, fi) [F]; candidates cand [F,M] (track indices in scene fb)."""
    big_k = path32.shape[2]
    for f in range(fb.shape[0]):
        b, i = fb[f], fi[f]
        for m in range(cand.shape[1]):
            c = cand[f, m]
            r2 = reach2[f, m]
            now = False
            for l in range(1, big_k):
                dx = path32[b, i, 0, 0] - path32[b, c, l, 0]
                dy = path32[b, i, 0, 1] - path32[b, c, l, 1]
                if dx * dx + dy * dy < r2:
                    now = True
                    break
            out_hit_now[f, m] = now
            if not cand_ok[f, m]:
                continue
            found = False
            for k in range(big_k):
                if not d[k] > half_len[f]:
                    continue
                for l in range(1, big_k):
                    dx = path32[b, i, k, 0] - path32[b, c, l, 0]
                    dy = path32[b, i, k, 1] - path32[b, c, l, 1]
                    if dx * dx + dy * dy < r2:
                        out_k[f, m], out_l[f, m] = k, l
                        found = True
                        break
                if found:
                    break
            out_hit[f, m] = found


def kernel_projection(f_path: np.ndarray, c_xy: np.ndarray, d: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(k, lateral, along) [F,M] of `project_on_paths`."""
    shape = c_xy.shape[:2]
    k, lat, along = np.empty(shape, np.int64), np.empty(shape), np.empty(shape)
    project_on_paths(f_path, c_xy, d, k, lat, along)
    return k, lat, along


def kernel_conflicts(path32: np.ndarray, fb: np.ndarray, fi: np.ndarray, cand: np.ndarray, reach2: np.ndarray,
                     d: np.ndarray, half_len: np.ndarray, cand_ok: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(k, l, hit, hit_now) [F,M] of `first_conflicts` (k = 0, l = 1 where nothing is hit)."""
    ki, li = np.zeros(cand.shape, np.int64), np.ones(cand.shape, np.int64)
    any_hit, hit_now = np.zeros(cand.shape, bool), np.zeros(cand.shape, bool)
    first_conflicts(path32, fb, fi, np.ascontiguousarray(cand), reach2, d, half_len, cand_ok, ki, li, any_hit,
                    hit_now)
    return ki, li, any_hit, hit_now


def idm_leaders(state: SimState, paths: LoggedPaths, s: np.ndarray, params: IDMParams | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """The constraints on every IDM agent: (gap [B,N,M] m, lead speed [B,N,M] m/s), one per candidate.

    Candidates are the M nearest other valid agents (controlled, IDM or replayed). A candidate
    constrains the follower as a leader when its box is on the follower's path ahead now (gap along
    the path, speed along the path), and as a conflict when its own path ahead crosses or merges
    into the follower's and it reaches the conflict point first (or is the controlled vehicle and
    arrives less than `controlled_margin` later) without clearing it before the follower arrives:
    the follower then treats the conflict point as a leader moving at the other's speed along its
    path (zero for crossing traffic). Unconstrained pairs, and agents that are not IDM agents, have
    an infinite gap. The work runs on the valid IDM agents alone (padding and replayed rows skipped).
    Its two searches are `kernel_projection` and `kernel_conflicts` (the numpy passes they replaced are in
    tests/idm_reference.py).
    """
    p = params or IDMParams()
    n = state.num_agents
    xy_now, heading_now, valid_now = state.at("xy"), state.at("heading"), state.at("valid")
    speed_now = np.abs(state.at("speed"))
    length, width = state.size[..., 0], state.size[..., 1]
    ahead_xy, ahead_heading, d = _path_ahead(state, paths, s, p)  # [B,N,K+1,2], [B,N,K+1], [K+1]
    m = min(p.candidates, n)
    gap_out = np.full((state.batch_size, n, m), np.inf)
    lead_out = np.zeros((state.batch_size, n, m))
    fb, fi = np.nonzero(state.simulated & valid_now)  # follower rows [F]
    if fb.size == 0 or n < 2:
        return gap_out, lead_out
    # Candidates: the M nearest other valid agents within reach (both paths' lookahead).
    d_all = np.linalg.norm(xy_now[fb, fi][:, None] - xy_now[fb], axis=-1)  # [F,N]
    ok = valid_now[fb] & (np.arange(n) != fi[:, None]) & (d_all < 2 * p.lookahead)
    d_all = np.where(ok, d_all, np.inf)
    cand = np.argpartition(d_all, m - 1, axis=-1)[:, :m] if m < n else np.broadcast_to(np.arange(n), d_all.shape)
    cand_ok = np.isfinite(np.take_along_axis(d_all, cand, -1))  # [F,M]
    cb = fb[:, None]
    c_xy, c_heading, c_speed = xy_now[cb, cand], heading_now[cb, cand], speed_now[cb, cand]
    c_len, c_wid = length[cb, cand], width[cb, cand]
    f_path, f_heading = ahead_xy[fb, fi], ahead_heading[fb, fi]  # [F,K+1,2], [F,K+1]
    half_len = 0.5 * length[fb, fi][:, None]  # [F,1]
    f_speed = speed_now[fb, fi][:, None]

    # Leaders: the candidate's centre projected onto the follower's path pieces ahead (one kernel).
    k, lat, along = kernel_projection(f_path, c_xy, d)
    rel_heading = c_heading - np.take_along_axis(f_heading, k, -1)
    cos, sin = np.abs(np.cos(rel_heading)), np.abs(np.sin(rel_heading))
    on_path = cand_ok & (lat < p.lane_half_width + 0.5 * (c_len * sin + c_wid * cos)) & (along > 0)
    gap = np.where(on_path, along - half_len - 0.5 * (c_len * cos + c_wid * sin), np.inf)
    lead = np.where(on_path, c_speed * np.cos(rel_heading), 0.0)

    # Conflicts: the first point of the follower's path within reach of the candidate's path ahead (float32
    # squared distances; this [F,M,K+1,K] search is the bulk of the work: one kernel, stopping at the first hit).
    path32 = ahead_xy.astype(np.float32)
    reach = (p.lane_half_width + 0.5 * c_wid).astype(np.float32)
    ki, li, any_hit, hit_now = kernel_conflicts(path32, fb, fi, cand, reach * reach, d, half_len[:, 0], cand_ok)
    # A candidate coming up behind the follower (its path ahead runs through the follower's position now)
    # is not yielded to: the follower keeps going, out of its way.
    f_xy, f_dir = xy_now[fb, fi][:, None], heading_now[fb, fi][:, None]
    in_back = ((c_xy - f_xy) * np.stack([np.cos(f_dir), np.sin(f_dir)], -1)).sum(-1) < 0
    behind = hit_now & in_back
    conflict_heading = ahead_heading[cb, cand, li] - np.take_along_axis(f_heading, ki, -1)
    t_follower = _arrival_time(d[ki], f_speed, p)
    t_in = _arrival_time(d[li], c_speed, p)
    t_out = _arrival_time(d[li] + 2 * p.lane_half_width + c_len + width[fb, fi][:, None], c_speed, p)
    first_in = (t_in < t_follower) | ((t_in == t_follower) & (cand < fi[:, None]))
    first_in |= state.controlled[cb, cand] & (t_in < t_follower + p.controlled_margin)
    yield_to = any_hit & first_in & ~behind & (t_out + p.clear_buffer > t_follower)
    # Stop short of the conflict by the other's half length across our path (crossing traffic).
    conflict_gap = np.where(yield_to, d[ki] - half_len - 0.5 * c_len * np.abs(np.sin(conflict_heading)), np.inf)
    conflict_lead = np.where(yield_to, np.maximum(c_speed * np.cos(conflict_heading), 0.0), 0.0)
    use_conflict = conflict_gap < gap
    gap_out[fb, fi] = np.where(use_conflict, conflict_gap, gap)
    lead_out[fb, fi] = np.where(use_conflict, conflict_lead, lead)
    return gap_out, lead_out


def idm_step(
    state: SimState, paths: LoggedPaths, s: np.ndarray, speed: np.ndarray, params: IDMParams | None = None
) -> tuple[NextStep, np.ndarray, np.ndarray]:
    """One IDM step of every agent along its logged path -> (next step, new arc position, new speed).

    Each agent brakes for the most constraining of its leaders and conflicts (`idm_leaders`). An
    agent whose logged track ends before the scene does leaves where its logged path ends.
    """
    p = params or IDMParams()
    dt = state.dt[:, None]
    xy_now, valid_now = state.at("xy"), state.at("valid")
    gap, lead_speed = idm_leaders(state, paths, s, p)
    v0 = np.maximum(paths.desired_speed, 1e-3)
    accel = _idm_accel(p, speed[..., None], v0[..., None], gap, lead_speed).min(-1)
    accel = np.clip(accel, -p.max_decel, p.max_accel)
    new_speed = np.maximum(speed + accel * dt, 0.0)
    new_s = s + 0.5 * (speed + new_speed) * dt
    path_end = gather(paths.s, np.maximum(paths.count - 1, 0)[..., None], -1)[..., 0]
    # A path whose last piece has no length (the logged vehicle stopped, or the track ended and the
    # path is padded) gives no direction to go on in: the agent stops at its end.
    stops = (new_s > path_end) & (np.linalg.norm(paths.xy[:, :, -1] - paths.xy[:, :, -2], axis=-1) < 1e-6)
    reached_end = new_s >= path_end
    new_s = np.where(stops, path_end, new_s)
    new_speed = np.where(stops, 0.0, new_speed)
    xy, heading = path_position(paths, new_s[..., None])
    xy, heading = xy[:, :, 0], heading[:, :, 0]
    moved = np.linalg.norm(xy - xy_now, axis=-1) > 1e-3
    heading = np.where(moved, heading, state.at("heading"))
    # Tracks that end inside the log (the vehicle left the road, or was removed) leave at the path's end.
    t = state.num_steps
    last_valid = t - 1 - np.argmax(state.log_valid[..., ::-1], -1)
    leaves = (last_valid < state.last_step[:, None]) & reached_end
    valid = valid_now & ~(state.simulated & leaves)
    return (xy, heading, new_speed, valid), new_s, new_speed


def next_sim_agent_step(kind: str, state: SimState) -> NextStep:
    """The next state of every agent under the stateless sim agents `log` and `constant_velocity`."""
    if kind == "log":
        return log_replay(state)
    if kind == "constant_velocity":
        return constant_velocity(state)
    raise ValueError(f"sim agents {kind!r} are not stateless; use one of log, constant_velocity")
