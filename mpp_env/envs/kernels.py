"""Fused numba kernels of the SceneBatch step: candidate road segments, offroad, collisions, route progress
and the `agents` / `road` observation rows, one loop over the [B, A] controlled agents each.

Why numba: at 16 scenes every array is tiny and numpy's per-call cost (~1-3 us per operation, hundreds
of operations per step) was the step's cost. Each kernel performs the same floating-point operations
in the same order as the numpy formulas it replaced (no fastmath, no FMA contraction; libm's sin, cos,
atan2, hypot and sqrt agree bit for bit with numpy's on this platform), so results are bit-identical;
tests/test_env_equivalence.py pins them. Compiled once per machine (`cache=True`).

The NamedTuples below name the layouts of the kernels' grouped arguments; the step passes them as plain tuples
(`tuple(layout)`), which the kernels unpack by position: numba dispatches a plain tuple of arrays in ~0.1 us per
member, a NamedTuple in ~0.4 us (4.2 against 1.2 us for ten arrays), and a step passes ~130 arrays grouped so.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from mpp_env.predictor.road_kernels import quickselect
from mpp_env.sim.agents import path_position_into
from mpp_env.sim.arrays import key_cache_on_sources, wrap_angle_value

TIE_BREAK = 1e-9  # metres per index: breaks exact distance ties deterministically
OBS_LIMIT = 1.0e4
_HALF_PI = math.pi / 2
SEGMENT_BLOCK = 32  # consecutive map segments per bounding box of the candidate search
_PRUNE_MARGIN = 1e-3  # metres: far beyond rounding and the tie-break, so pruning never drops a candidate


@njit(cache=True, inline="always")
def _finite32(x: float) -> np.float32:
    """observation.finite_observation of one value: clipped to +-OBS_LIMIT, NaN -> 0, as float32."""
    if x != x:
        return np.float32(0.0)
    return np.float32(min(max(x, -OBS_LIMIT), OBS_LIMIT))


@njit(cache=True)
def _smallest(keys: np.ndarray, count: int, scratch: np.ndarray, out: np.ndarray) -> int:
    """Write the indices of the `count` smallest finite keys into out, ascending by key (ties: lower index
    first); returns how many (fewer when fewer are finite). scratch: at least len(keys) floats."""
    n = keys.shape[0]
    m = 0
    for i in range(n):
        if np.isfinite(keys[i]):
            scratch[m] = keys[i]
            m += 1
    thr = quickselect(scratch, m, count - 1) if m > count else np.inf
    r = 0
    for i in range(n):  # the selected keys (scratch) and indices (out): those below the threshold ...
        v = keys[i]
        if np.isfinite(v) and v < thr:
            scratch[r] = v
            out[r] = i
            r += 1
    for i in range(n):  # ... then those at it, in index order, up to count
        if r >= count or thr == np.inf:
            break
        if keys[i] == thr:
            scratch[r] = thr
            out[r] = i
            r += 1
    for j in range(1, r):  # insertion sort by key, stable
        v, i = scratch[j], out[j]
        k = j
        while k > 0 and scratch[k - 1] > v:
            scratch[k] = scratch[k - 1]
            out[k] = out[k - 1]
            k -= 1
        scratch[k] = v
        out[k] = i
    return r


@njit(cache=True)
def nearest_agents(xy: np.ndarray, ctrl: np.ndarray, active: np.ndarray, others: np.ndarray, valid: np.ndarray,
                   k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices [B,A,K] of the K nearest other valid agents `others [B,N,2]` of each controlled agent
    (xy [B,A,2], track index ctrl [B,A]), nearest first, and their mask (also False where not `active`)."""
    b_count, a_count, n = xy.shape[0], xy.shape[1], others.shape[1]
    idx = np.zeros((b_count, a_count, k), np.int64)
    mask = np.zeros((b_count, a_count, k), np.bool_)
    keys = np.empty(n)
    scratch = np.empty(n)
    pick = np.empty(k, np.int64)
    for b in range(b_count):
        for a in range(a_count):
            x, y = xy[b, a, 0], xy[b, a, 1]
            for i in range(n):
                if valid[b, i] and i != ctrl[b, a]:
                    dx = others[b, i, 0] - x
                    dy = others[b, i, 1] - y
                    keys[i] = math.sqrt(dx * dx + dy * dy) + TIE_BREAK * i
                else:
                    keys[i] = np.inf
            if not active[b, a]:
                continue
            for j in range(_smallest(keys, k, scratch, pick)):
                idx[b, a, j] = pick[j]
                mask[b, a, j] = True
    return idx, mask


class ControlledPose(NamedTuple):
    """The controlled agents' pose now [B,A] (SceneBatch.ctrl_pose)."""

    xy: np.ndarray  # [B,A,2]
    heading: np.ndarray
    speed: np.ndarray


class AgentsNow(NamedTuple):
    """Every agent of each scene at its current step [B,N,...] (SceneBatch.now) with its constants, for agent_rows."""

    xy: np.ndarray  # [B,N,2]
    heading: np.ndarray  # [B,N]
    speed: np.ndarray  # [B,N]
    size: np.ndarray  # [B,N,2] length, width
    object_type: np.ndarray  # [B,N] int ObjectType
    controlled: np.ndarray  # [B,N] bool, driven by the policy


@njit(cache=True)
def agent_rows(pose: ControlledPose, idx: np.ndarray, mask: np.ndarray, agents: AgentsNow, num_types: int,
               out: np.ndarray) -> None:
    """The `agents` observation rows [B,A,K,9+num_types+1] of the agents idx/mask [B,A,K], in each controlled
    frame."""
    xy, heading, _ = pose
    all_xy, all_heading, all_speed, all_size, object_type, controlled = agents
    out[:] = 0.0
    for b in range(idx.shape[0]):
        for a in range(idx.shape[1]):
            ox, oy, h = xy[b, a, 0], xy[b, a, 1], heading[b, a]
            c, s = math.cos(h), math.sin(h)
            for j in range(idx.shape[2]):
                if not mask[b, a, j]:
                    continue
                o = idx[b, a, j]
                dx, dy = all_xy[b, o, 0] - ox, all_xy[b, o, 1] - oy
                ax, ay = c * dx + s * dy, c * dy - s * dx
                rel = all_heading[b, o] - h
                ch, sh = math.cos(rel), math.sin(rel)
                sp = all_speed[b, o]
                row = out[b, a, j]
                row[0] = _finite32(ax)
                row[1] = _finite32(ay)
                row[2] = _finite32(ch)
                row[3] = _finite32(sh)
                row[4] = _finite32(sp * ch)
                row[5] = _finite32(sp * sh)
                row[6] = _finite32(all_size[b, o, 0])
                row[7] = _finite32(all_size[b, o, 1])
                row[8] = _finite32(math.sqrt(ax * ax + ay * ay))
                row[9 + min(max(object_type[b, o], 0), num_types - 1)] = 1.0
                row[9 + num_types] = 1.0 if controlled[b, o] else 0.0


class MapArrays(NamedTuple):
    """batch.MapAtlas' arrays, as the kernels take them (numba reads a NamedTuple of arrays, not a dataclass): every
    map's segments one after another, scene b's map the `length[b]` from `offset[b]` (a multiple of SEGMENT_BLOCK),
    each seen as if padded to `size` segments (zero-length segments at the origin of type 0, ab2 1e-12)."""

    table: np.ndarray  # [5,S] ax, ay, abx, aby, ab2
    a: np.ndarray  # [S,2]
    b: np.ndarray  # [S,2]
    type: np.ndarray  # [S] int64
    block_box: np.ndarray  # [S / SEGMENT_BLOCK, 4]
    block_count: np.ndarray  # [S / SEGMENT_BLOCK] int64
    offset: np.ndarray  # [B] int64
    length: np.ndarray  # [B] int64
    size: int


class CandidateArrays(NamedTuple):
    """batch.RoadCandidates' arrays (its `segments` as the five distance-table fields), as the kernels take them."""

    index: np.ndarray
    mask: np.ndarray
    center: np.ndarray
    reach: np.ndarray
    a: np.ndarray
    b: np.ndarray
    type: np.ndarray
    lane: np.ndarray
    edge: np.ndarray
    fields: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


class RoadOrder(NamedTuple):
    """What road_rows picked at the last step per controlled agent (index [B,A,P] into the candidates, nearest
    first; count [B,A]): the next step's search starts from it. Only a hint: any content gives the same rows."""

    index: np.ndarray
    count: np.ndarray


@njit(cache=True, inline="always")
def _before(keys: np.ndarray, i: int, j: int) -> bool:
    """Candidate i sorts before j: by key, then by index (the order _smallest gives)."""
    return keys[i] < keys[j] or (keys[i] == keys[j] and i < j)


@njit(cache=True)
def _smallest_from(keys: np.ndarray, count: int, hint: np.ndarray, scratch: np.ndarray, flags: np.ndarray,
                   out: np.ndarray) -> int:
    """_smallest(keys, count) (the same indices in the same order) using `hint`, `count` distinct indices that were
    among the smallest before: the largest of their keys bounds the count-th smallest, so only the keys up to it
    are sorted, starting from the hint's order (nearly sorted when the keys moved little). Returns -1, having
    written nothing, when the hint is of no use (a non-finite key, or many more keys than `count` under the bound).
    scratch: int64, at least len(keys); flags: bool, len(keys), all False (left so)."""
    n = keys.shape[0]
    bound = -np.inf
    for j in range(count):
        v = keys[hint[j]]
        if not np.isfinite(v):
            return -1
        bound = max(bound, v)
    m = 0
    for j in range(count):
        scratch[m] = hint[j]
        flags[hint[j]] = True
        m += 1
    limit = 2 * count
    for i in range(n):
        if not flags[i] and keys[i] <= bound:
            if m >= limit:
                break
            scratch[m] = i
            m += 1
    for j in range(count):
        flags[hint[j]] = False
    if m >= limit:
        return -1
    for j in range(1, m):  # insertion sort by (key, index)
        i = scratch[j]
        k = j
        while k > 0 and _before(keys, i, scratch[k - 1]):
            scratch[k] = scratch[k - 1]
            k -= 1
        scratch[k] = i
    for j in range(count):
        out[j] = scratch[j]
    return count


@njit(cache=True)
def road_rows(pose: ControlledPose, cands: CandidateArrays, active: np.ndarray, dist: np.ndarray, frac: np.ndarray,
              num_types: int, order: RoadOrder, out: np.ndarray, out_mask: np.ndarray) -> None:
    """The `road` observation rows [B,A,P,7+num_types] (and mask [B,A,P]): the P closest candidate segments
    (distance `dist`, closest point's fraction `frac` [B,A,C]), nearest first, in each controlled frame; none
    for agents not `active`. `order` (RoadOrder): the last step's picks, the search's start, rewritten."""
    xy, heading, _ = pose
    cand, cand_mask, _, _, cand_a, cand_b, cand_type, _, _, _ = cands
    order_index, order_count = order
    out[:] = 0.0
    out_mask[:] = 0
    p = out.shape[2]
    c_count = cand.shape[2]
    keys = np.empty(c_count)
    scratch = np.empty(c_count)
    ordered = np.empty(max(c_count, 2 * p), np.int64)
    flags = np.zeros(c_count, np.bool_)
    pick = np.empty(p, np.int64)
    for b in range(cand.shape[0]):
        for a in range(cand.shape[1]):
            for i in range(c_count):
                live = cand_mask[b, a, i] and active[b, a]
                keys[i] = dist[b, a, i] + TIE_BREAK * cand[b, a, i] if live else np.inf
            picked = -1
            if order_count[b, a] == p and p <= c_count:
                picked = _smallest_from(keys, p, order_index[b, a], ordered, flags, pick)
            if picked < 0:
                picked = _smallest(keys, p, scratch, pick)
            order_count[b, a] = picked
            for j in range(picked):
                order_index[b, a, j] = pick[j]
            if picked == 0:
                continue
            ox, oy, h = xy[b, a, 0], xy[b, a, 1], heading[b, a]
            c, s = math.cos(h), math.sin(h)
            for j in range(picked):
                i = pick[j]
                gax, gay = cand_a[b, a, i, 0], cand_a[b, a, i, 1]
                gbx, gby = cand_b[b, a, i, 0], cand_b[b, a, i, 1]
                t = frac[b, a, i]
                qx, qy = gax + t * (gbx - gax), gay + t * (gby - gay)
                dx, dy = gax - ox, gay - oy
                out[b, a, j, 0] = _finite32(c * dx + s * dy)
                out[b, a, j, 1] = _finite32(c * dy - s * dx)
                dx, dy = gbx - ox, gby - oy
                out[b, a, j, 2] = _finite32(c * dx + s * dy)
                out[b, a, j, 3] = _finite32(c * dy - s * dx)
                dx, dy = qx - ox, qy - oy
                lx, ly = c * dx + s * dy, c * dy - s * dx
                out[b, a, j, 4] = _finite32(lx)
                out[b, a, j, 5] = _finite32(ly)
                out[b, a, j, 6] = _finite32(math.sqrt(lx * lx + ly * ly))
                out[b, a, j, 7 + min(max(cand_type[b, a, i], 0), num_types - 1)] = 1.0
                out_mask[b, a, j] = 1


@njit(cache=True)
def traffic_light_rows(pose: ControlledPose, signal_xy: np.ndarray, signal_group: np.ndarray,
                       signal_valid: np.ndarray, step: np.ndarray, active: np.ndarray, out: np.ndarray) -> None:
    """The `traffic_lights` observation rows [B,A,Z,8]: the Z nearest signal stop points (signal_xy [B,G,2]) valid
    at each scene's step (signal_group / signal_valid [B,T,G], the step clipped to T - 1), nearest first (ties:
    lower index), in each controlled frame: x, y, distance, state one-hot (4), 1; zero rows where none or not
    `active` (observation._traffic_lights' numpy formula before this kernel, value for value)."""
    xy, heading, _ = pose
    out[:] = 0.0
    g_count = signal_xy.shape[1]
    z = min(out.shape[2], g_count)
    t_count = signal_valid.shape[1]
    keys = np.empty(g_count)
    lx_all = np.empty(g_count)
    ly_all = np.empty(g_count)
    scratch = np.empty(g_count)
    pick = np.empty(max(z, 1), np.int64)
    for b in range(xy.shape[0] if z > 0 else 0):
        t = min(step[b], t_count - 1)
        for a in range(xy.shape[1]):
            if not active[b, a]:
                continue
            ox, oy, h = xy[b, a, 0], xy[b, a, 1], heading[b, a]
            c, s = math.cos(h), math.sin(h)
            for g in range(g_count):
                dx, dy = signal_xy[b, g, 0] - ox, signal_xy[b, g, 1] - oy
                lx, ly = c * dx + s * dy, c * dy - s * dx
                lx_all[g], ly_all[g] = lx, ly
                keys[g] = math.sqrt(lx * lx + ly * ly) if signal_valid[b, t, g] else np.inf
            for j in range(_smallest(keys, z, scratch, pick)):
                g = pick[j]
                row = out[b, a, j]
                row[0] = _finite32(lx_all[g])
                row[1] = _finite32(ly_all[g])
                row[2] = _finite32(keys[g])
                row[3 + signal_group[b, t, g]] = 1.0
                row[7] = 1.0


@njit(cache=True, inline="always")
def _maximum(x: float, low: float) -> float:
    """np.maximum(x, low) of one value: NaN stays NaN."""
    return x if x != x or x >= low else low


@njit(cache=True)
def served_forecasts(means: np.ndarray, covs: np.ndarray, idx: np.ndarray, mask: np.ndarray, age: np.ndarray,
                     pose: ControlledPose, out_means: np.ndarray, out_covs: np.ndarray) -> None:
    """The `prediction` observation's means [B,A,K,M,H,2] and covariances [B,A,K,M,H,3] (sigma_x, sigma_y, rho) as
    float32, from the stored scene-frame forecasts means [B,N,M,S,2], covs [B,N,M,S,3] (var_x, cov_xy, var_y) of
    the agents idx [B,A,K] where `mask`, made age [B] steps ago (step h shows stored step min(age + h, S - 1)),
    in each controlled agent's frame; zero elsewhere. Forecaster.observe's numpy formulas (to_frame,
    rotate_covariance, the sqrt / clip, finite_observation) value for value."""
    xy, heading, _ = pose
    m_count, h_count = out_means.shape[3], out_means.shape[4]
    last = means.shape[3] - 1
    out_means[:] = 0.0
    out_covs[:] = 0.0
    for b in range(idx.shape[0]):
        for a in range(idx.shape[1]):
            ox, oy, hd = xy[b, a, 0], xy[b, a, 1], heading[b, a]
            c, s = math.cos(hd), math.sin(hd)
            rc, rs = math.cos(-hd), math.sin(-hd)
            cc, ss, cs = rc * rc, rs * rs, rc * rs
            for k in range(idx.shape[2]):
                if not mask[b, a, k]:
                    continue
                o = idx[b, a, k]
                for m in range(m_count):
                    for h in range(h_count):
                        t = min(age[b] + h, last)
                        dx, dy = means[b, o, m, t, 0] - ox, means[b, o, m, t, 1] - oy
                        out_means[b, a, k, m, h, 0] = _finite32(c * dx + s * dy)
                        out_means[b, a, k, m, h, 1] = _finite32(-s * dx + c * dy)
                        vxx, vxy, vyy = covs[b, o, m, t, 0], covs[b, o, m, t, 1], covs[b, o, m, t, 2]
                        rxx = cc * vxx - 2 * cs * vxy + ss * vyy
                        rxy = cs * (vxx - vyy) + (cc - ss) * vxy
                        ryy = ss * vxx + 2 * cs * vxy + cc * vyy
                        sx = math.sqrt(_maximum(rxx, 1e-12))
                        sy = math.sqrt(_maximum(ryy, 1e-12))
                        rho = rxy / (sx * sy)
                        if rho == rho:
                            rho = min(max(rho, -0.999), 0.999)
                        out_covs[b, a, k, m, h, 0] = _finite32(sx)
                        out_covs[b, a, k, m, h, 1] = _finite32(sy)
                        out_covs[b, a, k, m, h, 2] = _finite32(rho)


@njit(cache=True)
def store_forecasts(rows: tuple[np.ndarray, np.ndarray], pos: np.ndarray, heading: np.ndarray, mu: np.ndarray,
                    sigma: tuple[np.ndarray, np.ndarray, np.ndarray], means: np.ndarray, covs: np.ndarray) -> None:
    """Forecaster._store_forecasts' numpy formulas, value for value: forecasts in each row's agent frame (mu
    [n,M,h,2]; sigma = sigma_x, sigma_y, rho [n,M,h]) moved to the scene frame (rotated by the agent's heading
    [n], shifted by its position [n,2]) into the tables means [B,N,M,S,2] and covs [B,N,M,S,3] (var_x, cov_xy,
    var_y) at rows = (slot [n], agent [n]); steps past h hold the last."""
    slot, agent = rows
    sigma_x, sigma_y, rho = sigma
    h_have, stored = mu.shape[2], means.shape[3]
    for r in range(slot.shape[0]):
        b, i = slot[r], agent[r]
        c, s = math.cos(heading[r]), math.sin(heading[r])
        cc, ss, cs = c * c, s * s, c * s
        for m in range(mu.shape[1]):
            for t in range(stored):
                h = min(t, h_have - 1)
                mx, my = mu[r, m, h, 0], mu[r, m, h, 1]
                means[b, i, m, t, 0] = c * mx - s * my + pos[r, 0]
                means[b, i, m, t, 1] = s * mx + c * my + pos[r, 1]
                sx, sy = sigma_x[r, m, h], sigma_y[r, m, h]
                vxx, vxy, vyy = sx * sx, rho[r, m, h] * sx * sy, sy * sy
                covs[b, i, m, t, 0] = cc * vxx - 2 * cs * vxy + ss * vyy
                covs[b, i, m, t, 1] = cs * (vxx - vyy) + (cc - ss) * vxy
                covs[b, i, m, t, 2] = ss * vxx + 2 * cs * vxy + cc * vyy


@njit(cache=True)
def segment_blocks(map_seg: np.ndarray, seg_mask: np.ndarray, rows: np.ndarray, boxes: np.ndarray,
                   counts: np.ndarray) -> None:
    """Bounding boxes [B,NB,4] (x_lo, y_lo, x_hi, y_hi) and real-segment counts [B,NB] of the map's consecutive
    blocks of SEGMENT_BLOCK segments (prepared map_seg [B,5,S], mask [B,S]), written for the scenes `rows`."""
    s_count = map_seg.shape[2]
    for b in rows:
        for k in range(boxes.shape[1]):
            lo_x, lo_y, hi_x, hi_y, n = np.inf, np.inf, -np.inf, -np.inf, 0
            for i in range(k * SEGMENT_BLOCK, min((k + 1) * SEGMENT_BLOCK, s_count)):
                if not seg_mask[b, i]:
                    continue
                n += 1
                ax, ay = map_seg[b, 0, i], map_seg[b, 1, i]
                ex, ey = ax + map_seg[b, 2, i], ay + map_seg[b, 3, i]
                lo_x, hi_x = min(lo_x, ax, ex), max(hi_x, ax, ex)
                lo_y, hi_y = min(lo_y, ay, ey), max(hi_y, ay, ey)
            boxes[b, k, 0], boxes[b, k, 1], boxes[b, k, 2], boxes[b, k, 3] = lo_x, lo_y, hi_x, hi_y
            counts[b, k] = n


@njit(cache=True)
def _search_radius(x: float, y: float, boxes: np.ndarray, counts: np.ndarray, need: int, lower: np.ndarray,
                   upper: np.ndarray) -> float:
    """A radius around (x, y) holding at least `need` segments, from the blocks' bounding boxes [NB,4] (their
    farthest corner), or inf when the blocks hold fewer; writes each block's nearest-point distance into lower."""
    nb = boxes.shape[0]
    for k in range(nb):
        if counts[k] == 0:
            lower[k] = upper[k] = np.inf
            continue
        lo_x, lo_y, hi_x, hi_y = boxes[k, 0], boxes[k, 1], boxes[k, 2], boxes[k, 3]
        dx = max(lo_x - x, 0.0, x - hi_x)
        dy = max(lo_y - y, 0.0, y - hi_y)
        lower[k] = math.sqrt(dx * dx + dy * dy)
        fx, fy = max(abs(x - lo_x), abs(x - hi_x)), max(abs(y - lo_y), abs(y - hi_y))
        upper[k] = math.sqrt(fx * fx + fy * fy)
    # The blocks by ascending farthest corner, one tie group at a time (the smallest value above the last), until
    # they hold `need`: what iterating np.argsort(upper) gave (a tie group's order cannot change the answer), in a
    # few passes for the few blocks needed, and without compiling numba's generic argsort (~3 s on a first run).
    held, last = 0, -np.inf
    while True:
        value = np.inf
        for k in range(nb):
            if last < upper[k] < value:
                value = upper[k]
        if value == np.inf:
            return np.inf
        for k in range(nb):
            if upper[k] == value:
                held += counts[k]
        if held >= need:
            return value
        last = value


@njit(cache=True)
def refresh_candidates(xy: np.ndarray, ctrl_mask: np.ndarray, force: np.ndarray, road: MapArrays,
                       is_lane: np.ndarray, is_edge: np.ndarray, p: int, out: CandidateArrays) -> int:
    """Recompute the C nearest-segment candidates (index order) of the agents that moved beyond the distance
    that keeps the P closest exact (half the gap between the P-th and the last candidate's distance), or
    `force`d; returns how many were refreshed. `out`'s arrays [B,A,...] are written in place.

    Only the blocks of segments (road.block_box, road.block_count: segment_blocks) that may lie within a radius
    holding C + 1 segments are measured; the others' keys are left out (their segments are all farther than the
    C + 1 nearest, so the C nearest, the C-th distance and everything derived from them are unchanged)."""
    map_seg, seg_a, seg_b, seg_type, boxes, counts, offsets, lengths, s_count = road
    cand, cand_mask, cand_center, cand_reach, cand_a, cand_b, cand_type, cand_lane, cand_edge, fields = out
    c_count = cand.shape[2]
    keys = np.empty(s_count)
    scratch = np.empty(max(s_count, c_count))
    lower, upper = np.empty(-(-s_count // SEGMENT_BLOCK)), np.empty(-(-s_count // SEGMENT_BLOCK))
    live = np.empty(s_count, np.int64)
    refreshed = 0
    for b in range(xy.shape[0]):
        o, n_map = offsets[b], lengths[b]
        first, n_blocks = o // SEGMENT_BLOCK, -(-n_map // SEGMENT_BLOCK)
        for a in range(xy.shape[1]):
            x, y = xy[b, a, 0], xy[b, a, 1]
            dx, dy = x - cand_center[b, a, 0], y - cand_center[b, a, 1]
            need = force[b, a] or math.sqrt(dx * dx + dy * dy) > cand_reach[b, a]
            if not need or not (ctrl_mask[b, a] or cand_reach[b, a] < 0):
                continue
            refreshed += 1
            prune = s_count > c_count
            radius = (_search_radius(x, y, boxes[first: first + n_blocks], counts[first: first + n_blocks],
                                     c_count + 1, lower, upper) if prune else np.inf)
            keys[:] = np.inf
            n_live = 0
            for k in range(n_blocks):  # the segments measured (index order): those of the blocks in reach
                if prune and not lower[k] <= radius + _PRUNE_MARGIN:
                    continue
                for i in range(k * SEGMENT_BLOCK, min((k + 1) * SEGMENT_BLOCK, n_map)):
                    apx, apy = x - map_seg[0, o + i], y - map_seg[1, o + i]
                    abx, aby = map_seg[2, o + i], map_seg[3, o + i]
                    t = min(max((apx * abx + apy * aby) / map_seg[4, o + i], 0.0), 1.0)
                    ex, ey = apx - t * abx, apy - t * aby
                    keys[i] = math.sqrt(ex * ex + ey * ey) + TIE_BREAK * i
                    live[n_live] = i
                    n_live += 1
            cand[b, a] = 0
            cand_mask[b, a] = False
            if s_count > c_count:
                # The C smallest keys (every key is unique; padding keys are inf and fill up to C).
                m = 0
                for i in live[:n_live]:
                    if np.isfinite(keys[i]):
                        scratch[m] = keys[i]
                        m += 1
                thr = quickselect(scratch, m, c_count - 1) if m > c_count else np.inf
                m = 0
                for i in live[:n_live]:  # below the threshold, then at it (up to C)
                    if keys[i] < thr:
                        cand[b, a, m] = i
                        cand_mask[b, a, m] = True
                        m += 1
                for i in live[:n_live]:
                    if m >= c_count or not np.isfinite(thr):
                        break
                    if keys[i] == thr:
                        cand[b, a, m] = i
                        cand_mask[b, a, m] = True
                        m += 1
                all_real = m >= c_count
                for i in range(s_count):
                    if m >= c_count:
                        break
                    if not np.isfinite(keys[i]):
                        cand[b, a, m] = i
                        m += 1
                if all_real:
                    for j in range(c_count):
                        scratch[j] = keys[cand[b, a, j]]
                    r_p = quickselect(scratch, c_count, p - 1) if p <= c_count else np.inf
                    r_c = thr
                    gap = r_c - (r_p if np.isfinite(r_p) else r_c)
                    if not np.isfinite(gap):
                        gap = 0.0
                    cand_reach[b, a] = 0.5 * max(gap, 0.0)
                else:
                    cand_reach[b, a] = np.inf
            else:
                for i in range(s_count):
                    cand[b, a, i] = i
                    cand_mask[b, a, i] = np.isfinite(keys[i])
                cand_reach[b, a] = np.inf
            cand_center[b, a, 0], cand_center[b, a, 1] = x, y
            for j in range(c_count):
                i = cand[b, a, j]
                if i < n_map:
                    cand_a[b, a, j, 0], cand_a[b, a, j, 1] = seg_a[o + i, 0], seg_a[o + i, 1]
                    cand_b[b, a, j, 0], cand_b[b, a, j, 1] = seg_b[o + i, 0], seg_b[o + i, 1]
                    kind = seg_type[o + i]
                    for f in range(5):
                        fields[f][b, a, j] = map_seg[f, o + i]
                else:  # the padding the map's row had: a zero-length segment at the origin, of type 0
                    cand_a[b, a, j, 0] = cand_a[b, a, j, 1] = cand_b[b, a, j, 0] = cand_b[b, a, j, 1] = 0.0
                    kind = 0
                    for f in range(4):
                        fields[f][b, a, j] = 0.0
                    fields[4][b, a, j] = 1e-12
                cand_type[b, a, j] = kind
                cand_lane[b, a, j] = is_lane[kind]
                cand_edge[b, a, j] = is_edge[kind]
    return refreshed


@njit(cache=True, inline="always")
def _cross(ox: float, oy: float, ux: float, uy: float, vx: float, vy: float) -> float:
    return (ux - ox) * (vy - oy) - (uy - oy) * (vx - ox)


@njit(cache=True)
def candidate_distance(xy: np.ndarray, fields: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
                       dist: np.ndarray, frac: np.ndarray) -> None:
    """closed_loop.distance_to_segments from each controlled agent xy [B,A,2] to its candidates (prepared
    fields [B,A,C]): distance and the closest point's fraction, written into dist, frac [B,A,C]."""
    ax_, ay_, abx_, aby_, ab2_ = fields
    for b in range(dist.shape[0]):
        for a in range(dist.shape[1]):
            x, y = xy[b, a, 0], xy[b, a, 1]
            for i in range(dist.shape[2]):
                apx, apy = x - ax_[b, a, i], y - ay_[b, a, i]
                abx, aby = abx_[b, a, i], aby_[b, a, i]
                t = min(max((apx * abx + apy * aby) / ab2_[b, a, i], 0.0), 1.0)
                ex, ey = apx - t * abx, apy - t * aby
                dist[b, a, i], frac[b, a, i] = math.sqrt(ex * ex + ey * ey), t


@njit(cache=True)
def offroad(xy: np.ndarray, prev_xy: np.ndarray, dist: np.ndarray, cands: CandidateArrays, ctrl_mask: np.ndarray,
            max_lane_distance: float, edge_lane_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """closed_loop.offroad on the candidate segments (distances `dist` [B,A,C]) of the step prev_xy -> xy:
    (offroad [B,A], distance to the nearest lane centre [B,A], 0 where no lane is near)."""
    _, cand_mask, _, _, cand_a, cand_b, _, cand_lane, cand_edge, _ = cands
    b_count, a_count, c_count = cand_mask.shape
    off = np.zeros((b_count, a_count), np.bool_)
    lane_out = np.zeros((b_count, a_count))
    for b in range(b_count):
        for a in range(a_count):
            if not ctrl_mask[b, a]:
                continue
            x, y = xy[b, a, 0], xy[b, a, 1]
            x0, y0 = prev_xy[b, a, 0], prev_xy[b, a, 1]
            crossed = False
            has_lanes = False
            lane = np.inf
            for i in range(c_count):
                if not cand_mask[b, a, i]:
                    continue
                if cand_lane[b, a, i]:
                    d = dist[b, a, i]
                    has_lanes = True
                    if d != d or lane != lane:
                        lane = np.nan
                    elif d < lane:
                        lane = d
                if cand_edge[b, a, i] and not crossed:
                    px, py = cand_a[b, a, i, 0], cand_a[b, a, i, 1]
                    qx, qy = cand_b[b, a, i, 0], cand_b[b, a, i, 1]
                    d1, d2 = _cross(px, py, qx, qy, x0, y0), _cross(px, py, qx, qy, x, y)
                    d3, d4 = _cross(x0, y0, x, y, px, py), _cross(x0, y0, x, y, qx, qy)
                    crossed = (d1 * d2 < 0) and (d3 * d4 < 0)
            far = has_lanes and lane > max_lane_distance
            off[b, a] = far or (crossed and (not has_lanes or lane > edge_lane_distance))
            lane_out[b, a] = lane if has_lanes else 0.0
    return off, lane_out


@njit(cache=True)
def _box_corners(x: float, y: float, h: float, length: float, width: float, out: np.ndarray) -> None:
    c, s = math.cos(h), math.sin(h)
    half_l, half_w = 0.5 * length, 0.5 * width
    for j, (sl, sw) in enumerate(((1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0))):
        lx, ly = sl * half_l, sw * half_w
        out[j, 0] = x + c * lx - s * ly
        out[j, 1] = y + s * lx + c * ly


@njit(cache=True)
def _overlap(ca: np.ndarray, cb: np.ndarray, ha: float, hb: float) -> bool:
    """closed_loop.boxes_overlap of two boxes' corners [4,2] (headings ha, hb): the separating-axis test."""
    for angle in (ha, ha + _HALF_PI, hb, hb + _HALF_PI):
        ux, uy = math.cos(angle), math.sin(angle)
        a_min, a_max, b_min, b_max = np.inf, -np.inf, np.inf, -np.inf
        for j in range(4):
            pa = ux * ca[j, 0] + uy * ca[j, 1]
            pb = ux * cb[j, 0] + uy * cb[j, 1]
            a_min, a_max = min(a_min, pa), max(a_max, pa)
            b_min, b_max = min(b_min, pb), max(b_max, pb)
        if a_max < b_min or b_max < a_min:
            return False
    return True


@njit(cache=True)
def collisions(xy: np.ndarray, heading: np.ndarray, size: np.ndarray, index: np.ndarray, all_xy: np.ndarray,
               all_heading: np.ndarray, all_size: np.ndarray, all_valid: np.ndarray) -> np.ndarray:
    """closed_loop.collisions' first output: controlled boxes [B,A] against every valid agent [B,N] but themselves."""
    b_count, a_count, n = xy.shape[0], xy.shape[1], all_xy.shape[1]
    out = np.zeros((b_count, a_count), np.bool_)
    ca, cb = np.empty((4, 2)), np.empty((4, 2))
    for b in range(b_count):
        for a in range(a_count):
            x, y, h = xy[b, a, 0], xy[b, a, 1], heading[b, a]
            r_a = math.hypot(size[b, a, 0], size[b, a, 1])
            corners = False
            for i in range(n):
                if not all_valid[b, i] or i == index[b, a]:
                    continue
                dx, dy = x - all_xy[b, i, 0], y - all_xy[b, i, 1]
                reach = 0.5 * (r_a + math.hypot(all_size[b, i, 0], all_size[b, i, 1]))
                if dx * dx + dy * dy > reach * reach:
                    continue
                if not corners:
                    _box_corners(x, y, h, size[b, a, 0], size[b, a, 1], ca)
                    corners = True
                _box_corners(all_xy[b, i, 0], all_xy[b, i, 1], all_heading[b, i], all_size[b, i, 0],
                             all_size[b, i, 1], cb)
                if _overlap(ca, cb, h, all_heading[b, i]):
                    out[b, a] = True
                    break
    return out


@njit(cache=True)
def route_progress(xy: np.ndarray, route_xy: np.ndarray, route_s: np.ndarray, route_count: np.ndarray) -> np.ndarray:
    """closed_loop.route_progress: arc length [B,A] of the projection of xy onto the logged routes [B,A,T,2]."""
    b_count, a_count, t_count = route_s.shape
    out = np.zeros((b_count, a_count))
    if t_count < 2:
        return out
    for b in range(b_count):
        for a in range(a_count):
            x, y = xy[b, a, 0], xy[b, a, 1]
            real = max(route_count[b, a] - 1, 1)
            best, best_i, best_t = np.inf, 0, 0.0
            found_nan = False
            for i in range(t_count - 1):
                ax, ay = route_xy[b, a, i, 0], route_xy[b, a, i, 1]
                abx, aby = route_xy[b, a, i + 1, 0] - ax, route_xy[b, a, i + 1, 1] - ay
                ab2 = max(abx * abx + aby * aby, 1e-12)
                apx, apy = x - ax, y - ay
                t = min(max((apx * abx + apy * aby) / ab2, 0.0), 1.0)
                ex, ey = apx - t * abx, apy - t * aby
                d = math.sqrt(ex * ex + ey * ey) if i < real else np.inf
                if d != d:
                    if not found_nan:
                        best_i, best_t, found_nan = i, t, True
                elif d < best and not found_nan:
                    best, best_i, best_t = d, i, t
            s0, s1 = route_s[b, a, best_i], route_s[b, a, best_i + 1]
            out[b, a] = s0 + best_t * (s1 - s0)
    return out


class StepInputs(NamedTuple):
    """What the engine knows of the controlled agents [B,A] after a step, for step_measures."""

    xy: np.ndarray  # [B,A,2] position now
    prev_xy: np.ndarray  # [B,A,2] position before the step
    active: np.ndarray  # [B,A] bool, in play
    route_position: np.ndarray  # [B,A] arc length along the logged route now
    collided: np.ndarray  # [B,A] bool
    offroad: np.ndarray  # [B,A] bool


class SimTracks(NamedTuple):
    """Every agent's simulated track [B,N,T] and each scene's step and dt [B] (SimState's fields)."""

    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    step: np.ndarray
    dt: np.ndarray


class Episode(NamedTuple):
    """The controlled agents' episode arrays [B,A,...]: their log, goal and route progress (the last two updated
    in place by step_measures)."""

    log_xy: np.ndarray  # [B,A,T,2]
    log_valid: np.ndarray  # [B,A,T]
    goal_xy: np.ndarray  # [B,A,2]
    goal_given: np.ndarray  # [B,A] bool: the goal reward was given
    progress: np.ndarray  # [B,A] route position at the last step
    route_s0: np.ndarray  # [B,A] route position at the episode start


class MeasureLimits(NamedTuple):
    """Thresholds of step_measures: goal radius (m), acceleration (m/s^2), curvature (1/m) and the step length
    (m) below which curvature is not judged."""

    goal_radius: float
    accel: float
    curvature: float
    min_distance: float


@njit(cache=True)
def step_measures(now: StepInputs, sim: SimTracks, csel: np.ndarray, episode: Episode, limits: MeasureLimits,
                  metrics: np.ndarray, flags: np.ndarray) -> None:
    """The per-step closed-loop measures of the controlled agents [B,A] (`csel`: their track index, 0 for empty
    slots; see SceneBatch._evaluate; reward.py makes the reward of them): progress (updates `episode.progress` and
    `episode.goal_given` in place), log divergence, kinematics (acceleration, curvature, jerk from the last three
    simulated steps), infeasibility, goal.

    Writes metrics [6,B,A] = (progress along the route, log_divergence, jerk, accel, curvature, progress gained
    this step) and flags [5,B,A] = (collision, offroad, goal_reached, infeasible, goal first reached)."""
    xy, prev_xy, active, prog, collided, off = now
    sim_xy, sim_heading, sim_speed, step, dt = sim
    log_xy, log_valid, goal_xy, goal_given, progress, route_s0 = episode
    goal_radius, accel_limit, curvature_limit, min_distance = limits
    t_count = sim_speed.shape[2]
    for b in range(xy.shape[0]):
        d_t = dt[b]
        for a in range(xy.shape[1]):
            act = active[b, a]
            x, y = xy[b, a, 0], xy[b, a, 1]
            p = prog[b, a]
            delta = p - progress[b, a] if act else 0.0
            if act:
                progress[b, a] = p
            t_now = step[b]
            if log_valid[b, a, t_now]:
                dx, dy = x - log_xy[b, a, t_now, 0], y - log_xy[b, a, t_now, 1]
                divergence = math.sqrt(dx * dx + dy * dy)
            else:
                divergence = 0.0
            i = csel[b, a]
            t1 = min(max(t_now - 2, 0), t_count - 1)
            t2 = min(max(t_now - 1, 0), t_count - 1)
            t3 = min(max(t_now, 0), t_count - 1)
            a1 = (sim_speed[b, i, t2] - sim_speed[b, i, t1]) / d_t
            a2 = (sim_speed[b, i, t3] - sim_speed[b, i, t2]) / d_t
            jerk = (a2 - a1) / d_t
            ex, ey = sim_xy[b, i, t3, 0] - sim_xy[b, i, t2, 0], sim_xy[b, i, t3, 1] - sim_xy[b, i, t2, 1]
            dist = math.sqrt(ex * ex + ey * ey)
            dyaw = wrap_angle_value(sim_heading[b, i, t3] - sim_heading[b, i, t2])
            curvature = dyaw / max(dist, 1e-6) if dist > 1e-6 else 0.0
            sx, sy = x - prev_xy[b, a, 0], y - prev_xy[b, a, 1]
            step_dist = math.sqrt(sx * sx + sy * sy)
            infeasible = abs(a2) > accel_limit or (abs(curvature) > curvature_limit and step_dist > min_distance)
            gx, gy = x - goal_xy[b, a, 0], y - goal_xy[b, a, 1]
            at_goal = math.sqrt(gx * gx + gy * gy) < goal_radius
            goal_now = at_goal and not goal_given[b, a] and act
            if goal_now:
                goal_given[b, a] = True
            collision = collided[b, a] and act
            offroad = off[b, a] and act
            metrics[0, b, a] = p - route_s0[b, a]
            metrics[1, b, a] = divergence
            metrics[2, b, a] = jerk
            metrics[3, b, a] = a2
            metrics[4, b, a] = curvature
            metrics[5, b, a] = delta
            flags[0, b, a] = collision
            flags[1, b, a] = offroad
            flags[2, b, a] = at_goal and act
            flags[3, b, a] = infeasible
            flags[4, b, a] = goal_now


@njit(cache=True, inline="always")
def _clipped_term(x: float, low: float, high: float, live: bool) -> float:
    """reward._clipped of one value: clipped to [low, high]; 0 when not live or NaN."""
    if not live or x != x:
        return 0.0
    return min(max(x, low), high)


@njit(cache=True)
def reward_rows(metrics: np.ndarray, flags: np.ndarray, active: np.ndarray, near: np.ndarray, clips: np.ndarray,
                weights: np.ndarray, terms: np.ndarray, total: np.ndarray) -> None:
    """reward.reward_terms and reward.total_reward of step_measures' outputs (metrics [6,B,A], flags [5,B,A]) in one
    pass: terms [7,B,A] in REWARD_TERMS order (progress = metrics[5], collision, offroad, log divergence =
    metrics[1], comfort = |jerk| (metrics[2]), goal first, ttc = `near`), each clipped by `clips` [3, 2] (progress,
    log divergence, comfort) and zero where not `active`; total [B,A] the weighted sum added in term order. The same
    operations per value as the numpy formulas, bit for bit."""
    for b in range(active.shape[0]):
        for a in range(active.shape[1]):
            live = active[b, a]
            terms[0, b, a] = _clipped_term(metrics[5, b, a], clips[0, 0], clips[0, 1], live)
            terms[1, b, a] = 1.0 if flags[0, b, a] and live else 0.0
            terms[2, b, a] = 1.0 if flags[1, b, a] and live else 0.0
            terms[3, b, a] = _clipped_term(metrics[1, b, a], clips[1, 0], clips[1, 1], live)
            terms[4, b, a] = _clipped_term(abs(metrics[2, b, a]), clips[2, 0], clips[2, 1], live)
            terms[5, b, a] = 1.0 if flags[4, b, a] and live else 0.0
            terms[6, b, a] = 1.0 if near[b, a] and live else 0.0
            acc = weights[0] * terms[0, b, a]
            for k in range(1, terms.shape[0]):
                acc = acc + weights[k] * terms[k, b, a]
            total[b, a] = acc


class SimHistory(NamedTuple):
    """Every agent's simulated speed, heading and validity [B,N,T], and each scene's clock [B]."""

    speed: np.ndarray
    heading: np.ndarray
    valid: np.ndarray
    step: np.ndarray
    start_step: np.ndarray
    last_step: np.ndarray
    dt: np.ndarray


@njit(cache=True)
def ego_rows(pose: ControlledPose, sim: SimHistory, csel: np.ndarray, kinematics_from_history: bool,
             size: np.ndarray, episode: Episode, route_len: np.ndarray, lane: np.ndarray, active: np.ndarray,
             out: np.ndarray) -> None:
    """The `ego` observation rows [B,A,10] (see observation.py's docstring), zero where not `active`; rows of
    width 12 also get the logged position now (the opt-in `log_position` part). `csel`: the controlled agents'
    track index; `size` [B,A,2]; `route_len` [B,A]; `lane` [B,A] distance to the nearest lane centre."""
    xy, heading, speed = pose
    sim_speed, sim_heading, sim_valid, step, start_step, last_step, dt = sim
    log_xy, log_valid, goal_xy, _, progress, route_s0 = episode
    t_count = sim_speed.shape[2]
    with_log = out.shape[2] > 10
    for b in range(xy.shape[0]):
        d_t = dt[b]
        t_now = step[b]
        t_prev = min(max(t_now - 1, 0), t_count - 1)
        for a in range(xy.shape[1]):
            row = out[b, a]
            if not active[b, a]:
                row[:] = 0.0
                continue
            i = csel[b, a]
            first = (t_now == start_step[b] and not kinematics_from_history) or not sim_valid[b, i, t_prev]
            ox, oy, h, v = xy[b, a, 0], xy[b, a, 1], heading[b, a], speed[b, a]
            c, s = math.cos(h), math.sin(h)
            turn = h - sim_heading[b, i, t_prev]
            gx, gy = goal_xy[b, a, 0] - ox, goal_xy[b, a, 1] - oy
            row[0] = _finite32(v)
            row[1] = _finite32(0.0 if first else (v - sim_speed[b, i, t_prev]) / d_t)
            row[2] = _finite32(0.0 if first else wrap_angle_value(turn) / d_t)
            row[3] = _finite32(size[b, a, 0])
            row[4] = _finite32(size[b, a, 1])
            row[5] = _finite32(c * gx + s * gy)
            row[6] = _finite32(c * gy - s * gx)
            row[7] = _finite32((last_step[b] - t_now) * d_t)
            row[8] = _finite32((progress[b, a] - route_s0[b, a]) / route_len[b, a])
            row[9] = _finite32(lane[b, a])
            if not with_log:
                continue
            if log_valid[b, a, t_now]:
                lx, ly = log_xy[b, a, t_now, 0] - ox, log_xy[b, a, t_now, 1] - oy
                row[10] = _finite32(c * lx + s * ly)
                row[11] = _finite32(c * ly - s * lx)
            else:
                row[10] = 0.0
                row[11] = 0.0


@njit(cache=True)
def route_rows(xy: np.ndarray, heading: np.ndarray, path_xy: np.ndarray, path_s: np.ndarray, progress: np.ndarray,
               route_total: np.ndarray, spacing: float, active: np.ndarray, out: np.ndarray) -> None:
    """The `route` observation rows [B,A,R,2]: points every `spacing` metres ahead of `progress` along each
    controlled agent's logged path (the last one repeated past its end), zero where not `active`."""
    b_count, a_count, r_count = out.shape[0], out.shape[1], out.shape[2]
    s_ahead = np.empty((b_count, a_count, r_count))
    for b in range(b_count):
        for a in range(a_count):
            for k in range(r_count):
                s_ahead[b, a, k] = min(progress[b, a] + spacing * (k + 1), route_total[b, a, 0])
    pts = np.empty((b_count, a_count, r_count, 2))
    path_position_into(path_xy, path_s, s_ahead, pts, np.empty((b_count, a_count, r_count)))
    for b in range(b_count):
        for a in range(a_count):
            if not active[b, a]:
                out[b, a] = 0.0
                continue
            ox, oy, h = xy[b, a, 0], xy[b, a, 1], heading[b, a]
            c, s = math.cos(h), math.sin(h)
            for k in range(r_count):
                dx, dy = pts[b, a, k, 0] - ox, pts[b, a, k, 1] - oy
                out[b, a, k, 0] = _finite32(c * dx + s * dy)
                out[b, a, k, 1] = _finite32(c * dy - s * dx)


@njit(cache=True)
def current(xy: np.ndarray, heading: np.ndarray, speed: np.ndarray, valid: np.ndarray, step: np.ndarray,
            csel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                       np.ndarray]:
    """Every agent's simulated xy [B,N,2], heading, speed, valid [B,N] at each scene's step (clipped to the
    padding), and the controlled agents' (csel [B,A]) xy [B,A,2], heading and speed [B,A]."""
    b_count, n, t_count = heading.shape
    a_count = csel.shape[1]
    o_xy, o_h, o_s, o_v = np.empty((b_count, n, 2)), np.empty((b_count, n)), np.empty((b_count, n)), \
        np.empty((b_count, n), np.bool_)
    c_xy, c_h, c_s = np.empty((b_count, a_count, 2)), np.empty((b_count, a_count)), np.empty((b_count, a_count))
    for b in range(b_count):
        t = min(max(step[b], 0), t_count - 1)
        for i in range(n):
            o_xy[b, i, 0], o_xy[b, i, 1] = xy[b, i, t, 0], xy[b, i, t, 1]
            o_h[b, i], o_s[b, i], o_v[b, i] = heading[b, i, t], speed[b, i, t], valid[b, i, t]
        for a in range(a_count):
            i = csel[b, a]
            c_xy[b, a, 0], c_xy[b, a, 1] = xy[b, i, t, 0], xy[b, i, t, 1]
            c_h[b, a], c_s[b, a] = heading[b, i, t], speed[b, i, t]
    return o_xy, o_h, o_s, o_v, c_xy, c_h, c_s


class Tracks(NamedTuple):
    """Agents' positions, headings, speeds and validity: [B,N,T] tracks (the state's, the log's), or [B,N] states of
    one step (the sim agents' next)."""

    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    valid: np.ndarray


class ControlledMoves(NamedTuple):
    """The controlled agents' next states [B,A] (ctrl: their track index where ctrl_mask; valid where active)."""

    ctrl: np.ndarray
    ctrl_mask: np.ndarray
    active: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray


@njit(cache=True)
def _write_controlled(sim: Tracks, agent_mask: np.ndarray, b: int, t: int, moves: ControlledMoves) -> None:
    xy, heading, speed, valid = sim
    ctrl, ctrl_mask, active, new_xy, new_heading, new_speed = moves
    for a in range(ctrl.shape[1]):
        if ctrl_mask[b, a]:
            i = ctrl[b, a]
            xy[b, i, t, 0], xy[b, i, t, 1] = new_xy[b, a, 0], new_xy[b, a, 1]
            heading[b, i, t], speed[b, i, t] = new_heading[b, a], new_speed[b, a]
            valid[b, i, t] = active[b, a] and agent_mask[b, i]


@njit(cache=True)
def advance_log(sim: Tracks, log: Tracks, agent_mask: np.ndarray, step: np.ndarray, last_step: np.ndarray,
                scenes: np.ndarray, moves: ControlledMoves) -> None:
    """sim.state.advance of the `scenes` not done: the state's tracks `sim` [B,N,T] get step + 1, every agent
    replaying its `log` but the controlled ones, which take `moves`."""
    xy, heading, speed, valid = sim
    log_xy, log_heading, log_speed, log_valid = log
    for b in range(step.shape[0]):
        if not scenes[b] or step[b] >= last_step[b]:
            continue
        t = step[b] + 1
        for i in range(xy.shape[1]):
            xy[b, i, t, 0], xy[b, i, t, 1] = log_xy[b, i, t, 0], log_xy[b, i, t, 1]
            heading[b, i, t], speed[b, i, t] = log_heading[b, i, t], log_speed[b, i, t]
            valid[b, i, t] = log_valid[b, i, t] and agent_mask[b, i]
        _write_controlled(sim, agent_mask, b, t, moves)
        step[b] = t


@njit(cache=True)
def advance_to(sim: Tracks, following: Tracks, agent_mask: np.ndarray, step: np.ndarray, last_step: np.ndarray,
               scenes: np.ndarray, moves: ControlledMoves) -> None:
    """advance_log with the other agents' next states given (`following` [B,N,...]: the sim agents' and the
    log's)."""
    xy, heading, speed, valid = sim
    next_xy, next_heading, next_speed, next_valid = following
    for b in range(step.shape[0]):
        if not scenes[b] or step[b] >= last_step[b]:
            continue
        t = step[b] + 1
        for i in range(xy.shape[1]):
            xy[b, i, t, 0], xy[b, i, t, 1] = next_xy[b, i, 0], next_xy[b, i, 1]
            heading[b, i, t], speed[b, i, t] = next_heading[b, i], next_speed[b, i]
            valid[b, i, t] = next_valid[b, i] and agent_mask[b, i]
        _write_controlled(sim, agent_mask, b, t, moves)
        step[b] = t


@njit(cache=True)
def _copy_bytes(dst: np.ndarray, src: np.ndarray) -> None:
    """dst[:] = src of two 1-D byte arrays (a separate function: LLVM vectorizes this loop, not the inlined one)."""
    for j in range(dst.shape[0]):
        dst[j] = src[j]


@njit(cache=True)
def _zero_bytes(dst: np.ndarray) -> None:
    for j in range(dst.shape[0]):
        dst[j] = 0


@njit(cache=True)
def copy_rows(tracks: tuple[np.ndarray, ...], widths: np.ndarray, rows: tuple[np.ndarray, ...], b: int,
              image: np.ndarray, offsets: np.ndarray) -> None:
    """A loaded slot's every array from its packed image (SceneBatch._load_images) in one call: of each track view
    tracks[k] ([B, N, bytes per agent] uint8) the first widths[k] bytes of every agent from the image's start,
    one agent after another, and the rest of each agent's bytes zero; then row b of every byte view rows[k]
    ([B, row bytes] uint8) from the image's rest, at offsets[k]:offsets[k + 1] past the tracks' bytes."""
    at = 0
    for k in range(len(tracks)):
        dst = tracks[k][b]
        w = widths[k]
        for i in range(dst.shape[0]):
            _copy_bytes(dst[i, :w], image[at:at + w])
            _zero_bytes(dst[i, w:])
            at += w
    for k in range(len(rows)):
        _copy_bytes(rows[k][b], image[at + offsets[k]:at + offsets[k + 1]])


# These kernels inline / call jitted helpers from mpp_env.sim.agents and mpp_env.sim.arrays: re-key their cache.
key_cache_on_sources(globals(), "mpp_env.sim.agents", "mpp_env.sim.arrays", "mpp_env.predictor.road_kernels")
