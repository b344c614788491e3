"""The numpy passes the IDM leader-search kernels replaced, kept as their reference (tests/test_sim_agents.py holds
`idm_leaders` and `path_position` to them bit for bit): the leader projection and conflict search as whole-array
passes, and the path lookup counting every path point."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mpp_env.sim.agents import IDMParams, LoggedPaths, _arrival_time
from mpp_env.sim.state import SimState


def path_position(paths: LoggedPaths, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """mpp_env.sim.agents.path_position through the linear-count kernel below."""
    s = np.broadcast_to(np.asarray(s, np.float64), paths.s.shape[:2] + np.shape(s)[-1:])
    xy = np.empty(s.shape + (2,))
    heading = np.empty(s.shape)
    path_position_into(paths.xy, paths.s, s, xy, heading)
    return xy, heading


@njit(cache=True)
def path_position_into(path_xy: np.ndarray, path_s: np.ndarray, s: np.ndarray, out_xy: np.ndarray,
                   out_heading: np.ndarray) -> None:
    """The path piece holding each s found by counting every path point at or before it (linear)."""
    t = path_s.shape[-1]
    for b in range(s.shape[0]):
        for n in range(s.shape[1]):
            for k in range(s.shape[2]):
                sk = s[b, n, k]
                count = 0
                for m in range(t):
                    if path_s[b, n, m] <= sk:
                        count += 1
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


def _path_ahead(state: SimState, paths: LoggedPaths, s: np.ndarray, p: IDMParams
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """mpp_env.sim.agents._path_ahead, on this module's path_position."""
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


def idm_leaders(state: SimState, paths: LoggedPaths, s: np.ndarray, params: IDMParams | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """mpp_env.sim.agents.idm_leaders as numpy passes over [F,M,K] and [F,M,K+1,K] arrays."""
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

    # Leaders: the candidate's centre projected onto the follower's path pieces ahead.
    a, b = f_path[:, None, :-1], f_path[:, None, 1:]  # [F,1,K,2]
    ab = b - a
    rel = c_xy[:, :, None] - a  # [F,M,K,2]
    t_raw = (rel * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12)
    t = np.clip(t_raw, 0.0, 1.0)
    lateral = np.linalg.norm(rel - t[..., None] * ab, axis=-1)
    lateral = np.where((np.arange(p.samples) == 0) & (t_raw < 0), np.inf, lateral)  # behind the follower
    k = np.argmin(lateral, -1)  # [F,M]
    lat = np.take_along_axis(lateral, k[..., None], -1)[..., 0]
    along = d[k] + np.take_along_axis(t, k[..., None], -1)[..., 0] * (d[1] - d[0])
    rel_heading = c_heading - np.take_along_axis(f_heading, k, -1)
    cos, sin = np.abs(np.cos(rel_heading)), np.abs(np.sin(rel_heading))
    on_path = cand_ok & (lat < p.lane_half_width + 0.5 * (c_len * sin + c_wid * cos)) & (along > 0)
    gap = np.where(on_path, along - half_len - 0.5 * (c_len * cos + c_wid * sin), np.inf)
    lead = np.where(on_path, c_speed * np.cos(rel_heading), 0.0)

    # Conflicts: the first point of the follower's path within reach of the candidate's path ahead
    # (float32 squared distances: this [F,M,K+1,K] test is the search's bulk).
    path32 = ahead_xy.astype(np.float32)
    c_path = path32[cb, cand][:, :, 1:]  # [F,M,K,2]
    diff = path32[fb, fi][:, None, :, None] - c_path[:, :, None]
    dist2 = np.einsum("...d,...d->...", diff, diff)  # [F,M,K+1,K]
    reach = (p.lane_half_width + 0.5 * c_wid).astype(np.float32)
    hit = dist2 < (reach * reach)[..., None, None]
    # A candidate coming up behind the follower (its path ahead runs through the follower's position now)
    # is not yielded to: the follower keeps going, out of its way.
    f_xy, f_dir = xy_now[fb, fi][:, None], heading_now[fb, fi][:, None]
    in_back = ((c_xy - f_xy) * np.stack([np.cos(f_dir), np.sin(f_dir)], -1)).sum(-1) < 0
    behind = hit[:, :, 0].any(-1) & in_back
    hit &= (d[:, None] > half_len[..., None, None]) & cand_ok[..., None, None]  # ahead of the follower's front
    flat = hit.reshape(hit.shape[:2] + (-1,))
    first = np.argmax(flat, -1)  # row-major: the follower's nearest conflict, then the candidate's
    any_hit = flat.any(-1)
    ki, li = first // p.samples, first % p.samples + 1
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
