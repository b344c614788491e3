"""Agent-centric MultiPath++ input tensors for every agent of every scene of a batch at once.

Each modelled agent gets, in its own frame at its step (pose at the origin, heading along +x):
its H+1 history states and their step differences, the K nearest neighbours' histories, the
AV's history, and the P closest road segments [||r||, r/||r||, unit(b-a), ||b-a||, ||b-r||,
tangent at a, one-hot type, one-hot signal state]. Per-scene road segment arrays are cached
(`RoadCache`), so repeated calls on one scene only redo the closest-P selection.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mpp_env.data.enums import IS_POLYGON, NUM_POLYLINE_TYPES, ObjectType, SignalState
from mpp_env.data.scenario import Scenario
from mpp_env.predictor.config import FeatureConfig

__all__ = [
    "DIFF_DIM",
    "ROAD_DIM",
    "STATE_DIM",
    "FeatureConfig",
    "RoadCache",
    "RoadSegments",
    "build_features",
    "future_targets",
    "road_segments",
]

NUM_OBJECT_TYPES = len(ObjectType)
NUM_SIGNAL_STATES = len(SignalState)
# state: x, y, vx, vy, cos, sin, length, width, type one-hot, valid
STATE_DIM = 8 + NUM_OBJECT_TYPES + 1
# differences of x, y, vx, vy, cos, sin and "both steps valid"
DIFF_DIM = 7
# ||r||, r/||r|| (2), unit(b-a) (2), ||b-a||, ||b-r||, tangent at a (2), type one-hot, signal one-hot
ROAD_DIM = 9 + NUM_POLYLINE_TYPES + NUM_SIGNAL_STATES
# Columns of each feature that are one-hot or flags: normalisation leaves them untouched.
STATE_CATEGORICAL = tuple(range(8, STATE_DIM))
DIFF_CATEGORICAL = (6,)
ROAD_CATEGORICAL = tuple(range(9, ROAD_DIM))
_EPS = 1e-6


# ---- road segments ---------------------------------------------------------------------------
@dataclass(frozen=True)
class RoadSegments:
    """All segments of one scene's map in its local frame: endpoints, tangent at a, type, signal column."""

    a: np.ndarray  # [S, 2] float32, scene-local like Scenario.points
    b: np.ndarray  # [S, 2]
    tangent: np.ndarray  # [S, 2] unit tangent of the polyline at a
    type: np.ndarray  # [S] int
    signal_column: np.ndarray  # [S] column of Scenario.signal_state controlling the segment's lane, -1 if none
    ab: np.ndarray = None  # [S, 2] b - a (derived)
    inv_len2: np.ndarray = None  # [S] 1 / ||b - a||^2, 0 for zero-length segments (derived)

    def __post_init__(self) -> None:
        for name in ("a", "b", "tangent"):
            object.__setattr__(self, name, np.ascontiguousarray(getattr(self, name), np.float32))
        ab = self.b.astype(np.float64) - self.a
        len2 = (ab * ab).sum(-1)
        object.__setattr__(self, "ab", ab.astype(np.float32))
        inv = np.where(len2 > 1e-12, 1.0 / np.maximum(len2, 1e-12), 0.0)
        object.__setattr__(self, "inv_len2", inv.astype(np.float32))

    @property
    def num_segments(self) -> int:
        return int(self.a.shape[0])


def road_segments(scenario: Scenario) -> RoadSegments:
    """Consecutive point pairs of every polyline (polygons closed, single points as zero-length segments)."""
    q = scenario.num_map_points
    lengths = scenario.polyline_length.astype(np.int64)
    starts = scenario.polyline_start.astype(np.int64)
    if q == 0 or lengths.size == 0:
        z2 = np.zeros((0, 2))
        return RoadSegments(z2, z2, z2, np.zeros(0, np.int64), np.zeros(0, np.int64))
    poly = np.repeat(np.arange(lengths.size), lengths)  # polyline of each listed point
    # Points of each polyline, listed in order (starts may not be sorted): global point index per slot.
    offset_in_poly = np.arange(poly.size) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    idx = starts[poly] + offset_in_poly
    last = offset_in_poly == lengths[poly] - 1
    first_idx = starts[poly]
    polygon = IS_POLYGON[scenario.polyline_type[poly]] & (lengths[poly] > 2)
    single = lengths[poly] == 1
    nxt = np.where(last, np.where(polygon, first_idx, idx), idx + 1)
    keep = ~last | polygon | single
    prv = np.where(offset_in_poly == 0, np.where(polygon, starts[poly] + lengths[poly] - 1, idx), idx - 1)
    pts = scenario.points[:, :2].astype(np.float64)
    a, b, p = pts[idx[keep]], pts[nxt[keep]], pts[prv[keep]]
    tangent = b - p
    norm = np.linalg.norm(tangent, axis=-1, keepdims=True)
    # Fall back to the segment direction, then +x, where the central difference vanishes.
    seg = b - a
    seg_norm = np.linalg.norm(seg, axis=-1, keepdims=True)
    tangent = np.where(norm > _EPS, tangent / np.maximum(norm, _EPS), np.where(seg_norm > _EPS, seg / np.maximum(
        seg_norm, _EPS), np.array([1.0, 0.0])))
    seg_poly = poly[keep]
    polyline_signal = np.full(lengths.size, -1, np.int64)
    lanes = scenario.signal_lane.astype(np.int64)
    ok = lanes >= 0
    # The first signal column naming a lane wins (reverse assignment keeps the first).
    cols = np.nonzero(ok)[0][::-1]
    polyline_signal[lanes[cols]] = cols
    return RoadSegments(a, b, tangent, scenario.polyline_type[seg_poly].astype(np.int64), polyline_signal[seg_poly])


class RoadCache:
    """Per-scene `RoadSegments`, keyed by scenario id and map size, least recently used evicted."""

    def __init__(self, max_scenes: int = 512) -> None:
        self.max_scenes = max_scenes
        self._cache: OrderedDict[tuple, RoadSegments] = OrderedDict()

    def get(self, scenario: Scenario) -> RoadSegments:
        key = (scenario.scenario_id, scenario.num_map_points, scenario.num_polylines)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        segments = road_segments(scenario)
        self._cache[key] = segments
        if len(self._cache) > self.max_scenes:
            self._cache.popitem(last=False)
        return segments

    def clear(self) -> None:
        self._cache.clear()

    def __len__(self) -> int:
        return len(self._cache)


DEFAULT_ROAD_CACHE = RoadCache()


# ---- helpers -----------------------------------------------------------------------------------
def _normalise_inputs(
    scenarios: Sequence[Scenario], agents: Sequence[np.ndarray] | None, steps: Sequence[int] | int | None
) -> tuple[list[np.ndarray], np.ndarray]:
    if agents is None:
        agents = [sc.tracks_to_predict for sc in scenarios]
    if len(agents) != len(scenarios):
        raise ValueError(f"build_features: {len(scenarios)} scenarios but {len(agents)} agent lists")
    if steps is None:
        step_arr = np.array([sc.current_index for sc in scenarios], np.int64)
    elif np.isscalar(steps):
        step_arr = np.full(len(scenarios), int(steps), np.int64)
    else:
        step_arr = np.asarray(steps, np.int64)
        if step_arr.shape != (len(scenarios),):
            raise ValueError(f"build_features: steps has shape {step_arr.shape}, expected ({len(scenarios)},)")
    agent_arrs = []
    for sc, ag, st in zip(scenarios, agents, step_arr):
        ag = np.asarray(ag, np.int64).reshape(-1)
        if not 0 <= st < sc.num_steps:
            raise ValueError(f"scenario {sc.scenario_id!r}: step {st} outside [0, {sc.num_steps})")
        if ag.size and (ag.min() < 0 or ag.max() >= sc.num_tracks):
            raise ValueError(f"scenario {sc.scenario_id!r}: agent index outside [0, {sc.num_tracks}): {ag}")
        bad = ag[~sc.valid[ag, st]]
        if bad.size:
            raise ValueError(f"scenario {sc.scenario_id!r}: agents {bad.tolist()} are not valid at step {st}")
        agent_arrs.append(ag)
    return agent_arrs, step_arr


def _rotate(x: np.ndarray, y: np.ndarray, c: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotate (x, y) by the angle with cosine c and sine s."""
    return c * x - s * y, s * x + c * y


def _stack_tracks(scenarios: Sequence[Scenario], steps: np.ndarray, history: int) -> dict[str, np.ndarray]:
    """Every scene's tracks over its window [step-H, step], padded to one [S, Nmax, H+1] layout."""
    n_max = max(sc.num_tracks for sc in scenarios)
    s_count, w = len(scenarios), history + 1
    out = {
        "xy": np.zeros((s_count, n_max, w, 2)),
        "vel": np.zeros((s_count, n_max, w, 2), np.float32),
        "heading": np.zeros((s_count, n_max, w)),
        "size": np.zeros((s_count, n_max, w, 2), np.float32),
        "valid": np.zeros((s_count, n_max, w), bool),
        "type": np.zeros((s_count, n_max), np.int64),
    }
    offsets = np.arange(-history, 1)
    for i, (sc, st) in enumerate(zip(scenarios, steps)):
        win = st + offsets
        inside = win >= 0
        win = np.maximum(win, 0)
        n = sc.num_tracks
        out["xy"][i, :n] = sc.xy[:, win]
        out["vel"][i, :n] = sc.velocity[:, win]
        out["heading"][i, :n] = sc.heading[:, win]
        out["size"][i, :n] = sc.size[:, win, :2]
        out["valid"][i, :n] = sc.valid[:, win] & inside
        out["type"][i, :n] = sc.object_type
    return out


def _state_features(
    xy: np.ndarray, vel: np.ndarray, heading: np.ndarray, size: np.ndarray, valid: np.ndarray, otype: np.ndarray,
    frame: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
) -> np.ndarray:
    """[..., W, STATE_DIM] states in the frames (x0, y0, cos0, sin0) broadcast over the leading axes."""
    x0, y0, c0, s0 = frame
    px, py = _rotate(xy[..., 0] - x0, xy[..., 1] - y0, c0, -s0)
    vx, vy = _rotate(vel[..., 0], vel[..., 1], c0, -s0)
    hc, hs = np.cos(heading), np.sin(heading)
    rc, rs = hc * c0 + hs * s0, hs * c0 - hc * s0  # cos/sin of heading - heading0
    onehot = np.eye(NUM_OBJECT_TYPES, dtype=np.float32)[otype]
    onehot = np.broadcast_to(onehot[..., None, :], valid.shape + (NUM_OBJECT_TYPES,))
    feats = np.concatenate(
        [np.stack([px, py, vx, vy, rc, rs], -1).astype(np.float32), size.astype(np.float32), onehot,
         valid[..., None].astype(np.float32)], -1)
    return np.where(valid[..., None], feats, np.float32(0.0))


def _diff_features(states: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Step differences of position, velocity and heading (cos, sin); zero where a step is missing."""
    diff = np.zeros(states.shape[:-1] + (DIFF_DIM,), np.float32)
    pair = valid[..., 1:] & valid[..., :-1]
    diff[..., 1:, :6] = np.where(pair[..., None], states[..., 1:, :6] - states[..., :-1, :6], 0.0)
    diff[..., 1:, 6] = pair
    return diff


def _segment_distance2(px: np.ndarray, py: np.ndarray, seg: RoadSegments) -> tuple[np.ndarray, np.ndarray]:
    """Squared distance [n, S] from points (px, py) [n, 1] to every segment, and the clipped projection t."""
    dx, dy = px - seg.a[:, 0], py - seg.a[:, 1]
    t = (dx * seg.ab[:, 0] + dy * seg.ab[:, 1]) * seg.inv_len2
    np.clip(t, 0.0, 1.0, out=t)
    dx -= t * seg.ab[:, 0]
    dy -= t * seg.ab[:, 1]
    return dx * dx + dy * dy, t


def _road_features(
    scenarios: Sequence[Scenario], agent_arrs: list[np.ndarray], steps: np.ndarray, poses: np.ndarray,
    cfg: FeatureConfig, cache: RoadCache,
) -> tuple[np.ndarray, np.ndarray]:
    """[B, P, ROAD_DIM] closest-P road segment features in each agent's frame, and their mask [B, P]."""
    p_count = cfg.num_road_segments
    total = sum(a.size for a in agent_arrs)
    feats = np.zeros((total, p_count, ROAD_DIM), np.float32)
    mask = np.zeros((total, p_count), bool)
    rows = np.zeros(total, bool)
    pick_all = np.zeros((total, p_count), np.int64)
    offset, types, signal, starts = 0, [], [], []
    row = 0
    # Per scene (segment counts differ): the P closest segments of each agent, then one batched feature pass.
    for sc, ag, st in zip(scenarios, agent_arrs, steps):
        n = ag.size
        seg = cache.get(sc)
        if n == 0 or seg.num_segments == 0:
            row += n
            continue
        pos = poses[row:row + n, :2].astype(np.float32)
        dist2, _ = _segment_distance2(pos[:, :1], pos[:, 1:], seg)
        k = min(p_count, seg.num_segments)
        if k < seg.num_segments:
            pick = np.sort(np.argpartition(dist2, k - 1, axis=1)[:, :k], axis=1)
        else:
            pick = np.broadcast_to(np.arange(k), (n, k))
        # Ties (segments sharing the closest vertex) go to the lower segment index.
        pick = np.take_along_axis(pick, np.take_along_axis(dist2, pick, 1).argsort(1, kind="stable"), 1)
        mask[row:row + n, :k] = np.take_along_axis(dist2, pick, 1) <= cfg.road_radius**2
        pick_all[row:row + n, :k] = pick + offset
        rows[row:row + n] = True
        col = seg.signal_column[pick]
        if sc.signal_state.shape[1] > 0:
            c = np.maximum(col, 0)
            state = np.where((col >= 0) & sc.signal_valid[st][c], sc.signal_state[st][c], SignalState.UNKNOWN)
        else:
            state = np.zeros_like(col)
        signal.append((row, n, k, state))
        starts.append(seg)
        offset += seg.num_segments
        row += n
    if not starts:
        return feats, mask
    cat = np.concatenate
    a, b, tangent = cat([s.a for s in starts]), cat([s.b for s in starts]), cat([s.tangent for s in starts])
    ab_all, inv_all = cat([s.ab for s in starts]), cat([s.inv_len2 for s in starts])
    types = cat([s.type for s in starts])
    sel = np.flatnonzero(rows)
    pick = pick_all[sel]  # [R, P] global segment indices (padding rows point at segment 0, masked below)
    pos = poses[sel, None, :2].astype(np.float32)
    pa, pb, pt, ab = a[pick], b[pick], tangent[pick], ab_all[pick]
    t = np.clip(((pos - pa) * ab).sum(-1) * inv_all[pick], 0.0, 1.0)
    closest = np.where(t[..., None] >= 1.0, pb, pa + t[..., None] * ab)  # endpoints exactly
    r = closest - pos
    c0 = np.cos(poses[sel, 2]).astype(np.float32)[:, None]
    s0 = np.sin(poses[sel, 2]).astype(np.float32)[:, None]
    rx, ry = _rotate(r[..., 0], r[..., 1], c0, -s0)
    abx, aby = _rotate(ab[..., 0], ab[..., 1], c0, -s0)
    tx, ty = _rotate(pt[..., 0], pt[..., 1], c0, -s0)
    r_norm = np.hypot(rx, ry)
    ab_norm = np.hypot(abx, aby)
    br_norm = np.hypot(pb[..., 0] - closest[..., 0], pb[..., 1] - closest[..., 1])
    safe_r, safe_ab = np.maximum(r_norm, _EPS), np.maximum(ab_norm, _EPS)
    # Zero-length pieces: unit vectors fall back to the tangent (segment) or zero (agent on the segment).
    ux, uy = np.where(ab_norm > _EPS, abx / safe_ab, tx), np.where(ab_norm > _EPS, aby / safe_ab, ty)
    dx, dy = np.where(r_norm > _EPS, rx / safe_r, 0.0), np.where(r_norm > _EPS, ry / safe_r, 0.0)
    block = np.zeros((sel.size, p_count, ROAD_DIM), np.float32)
    block[..., :9] = np.stack([r_norm, dx, dy, ux, uy, ab_norm, br_norm, tx, ty], -1)
    block[..., 9:9 + NUM_POLYLINE_TYPES] = np.eye(NUM_POLYLINE_TYPES, dtype=np.float32)[types[pick]]
    sig = np.zeros((total, p_count), np.int64)
    for r0, n, k, state in signal:
        sig[r0:r0 + n, :k] = state
    block[..., 9 + NUM_POLYLINE_TYPES:] = np.eye(NUM_SIGNAL_STATES, dtype=np.float32)[sig[sel]]
    feats[sel] = block
    feats[~mask] = 0.0
    return feats, mask


# ---- public API --------------------------------------------------------------------------------
def build_features(
    scenarios: Sequence[Scenario],
    agents: Sequence[np.ndarray] | None = None,
    steps: Sequence[int] | int | None = None,
    cfg: FeatureConfig | None = None,
    *,
    road: bool = True,
    cache: RoadCache | None = None,
) -> dict[str, torch.Tensor]:
    """One row per (scene, agent), B = sum(len(a)): history, neighbours, AV and road tensors in the agent frame.

    `agents[i]` are track indices of scene i (default tracks_to_predict); `steps` the prediction step per
    scene (default current_index). `road=False` skips the road segments (for cached road encodings).
    Keys: history [B,H+1,STATE_DIM], history_diff [B,H+1,DIFF_DIM], history_valid [B,H+1],
    neighbors [B,K,H+1,STATE_DIM], neighbors_valid [B,K,H+1], neighbors_mask [B,K], av [B,H+1,STATE_DIM],
    av_valid [B,H+1], road [B,P,ROAD_DIM], road_mask [B,P], pose [B,3] float64 global (x, y, heading),
    scene_index [B], agent_index [B], step [B], agent_type [B], agent_size [B,2], current_speed [B], is_av [B].
    """
    cfg = cfg or FeatureConfig()
    cache = cache if cache is not None else DEFAULT_ROAD_CACHE
    scenarios = list(scenarios)
    if not scenarios:
        raise ValueError("build_features: no scenarios")
    agent_arrs, step_arr = _normalise_inputs(scenarios, agents, steps)
    h, k_count = cfg.history_steps, cfg.num_neighbors
    tracks = _stack_tracks(scenarios, step_arr, h)
    scene_index = np.concatenate([np.full(a.size, i, np.int64) for i, a in enumerate(agent_arrs)])
    agent_index = np.concatenate(agent_arrs)
    b_count = agent_index.size

    # Agent frames in each scene's local coordinates: (x0, y0, heading0) at the last history slot.
    local = np.concatenate([tracks["xy"][scene_index, agent_index, -1], tracks["heading"][scene_index, agent_index,
                                                                                          -1][:, None]], -1)
    x0, y0, h0 = local[:, 0], local[:, 1], local[:, 2]
    c0, s0 = np.cos(h0), np.sin(h0)

    def frame(extra_axes: int) -> tuple[np.ndarray, ...]:
        shape = (b_count,) + (1,) * extra_axes
        return tuple(v.reshape(shape) for v in (x0, y0, c0, s0))

    def gather(scene_idx: np.ndarray, track_idx: np.ndarray) -> tuple[np.ndarray, ...]:
        return (tracks["xy"][scene_idx, track_idx], tracks["vel"][scene_idx, track_idx],
                tracks["heading"][scene_idx, track_idx], tracks["size"][scene_idx, track_idx],
                tracks["valid"][scene_idx, track_idx], tracks["type"][scene_idx, track_idx])

    own = gather(scene_index, agent_index)
    history = _state_features(*own, frame(1))
    history_valid = own[4]

    # K nearest neighbours valid at the step, within the radius, excluding the agent itself.
    n_max = tracks["xy"].shape[1]
    cur_xy = tracks["xy"][scene_index, :, -1]  # [B, Nmax, 2]
    dist2 = ((cur_xy - local[:, None, :2]) ** 2).sum(-1)
    eligible = tracks["valid"][scene_index, :, -1] & (dist2 <= cfg.neighbor_radius**2)
    eligible[np.arange(b_count), agent_index] = False
    dist2 = np.where(eligible, dist2, np.inf)
    k = min(k_count, n_max)
    if k < n_max:
        pick = np.sort(np.argpartition(dist2, k - 1, axis=1)[:, :k], axis=1)
    else:
        pick = np.broadcast_to(np.arange(n_max), (b_count, n_max))
    pick = np.take_along_axis(pick, np.take_along_axis(dist2, pick, 1).argsort(1, kind="stable"), 1)
    neighbor_mask = np.zeros((b_count, k_count), bool)
    neighbor_mask[:, :k] = np.isfinite(np.take_along_axis(dist2, pick, 1))
    nb = gather(scene_index[:, None], pick)
    nb_valid = nb[4] & neighbor_mask[:, :k, None]
    neighbors = np.zeros((b_count, k_count, h + 1, STATE_DIM), np.float32)
    neighbors[:, :k] = _state_features(*nb[:4], nb_valid, nb[5], frame(2))
    neighbors_valid = np.zeros((b_count, k_count, h + 1), bool)
    neighbors_valid[:, :k] = nb_valid

    # The AV's (sdc's) history in the agent frame; all-invalid when the scene has no sdc.
    sdc = np.array([sc.sdc_index for sc in scenarios], np.int64)[scene_index]
    av_raw = gather(scene_index, np.maximum(sdc, 0))
    av_valid = av_raw[4] & (sdc >= 0)[:, None] & cfg.include_av
    av = _state_features(*av_raw[:4], av_valid, av_raw[5], frame(1))

    # Global poses: origin + R(frame_heading) @ local, heading + frame_heading.
    origin = np.stack([sc.origin for sc in scenarios])[scene_index]
    fh = np.array([sc.frame_heading for sc in scenarios])[scene_index]
    gx, gy = _rotate(x0, y0, np.cos(fh), np.sin(fh))
    gh = (h0 + fh + np.pi) % (2 * np.pi) - np.pi
    pose = np.stack([origin[:, 0] + gx, origin[:, 1] + gy, gh], -1)

    out = {
        "history": history,
        "history_diff": _diff_features(history, history_valid),
        "history_valid": history_valid,
        "neighbors": neighbors,
        "neighbors_valid": neighbors_valid,
        "neighbors_mask": neighbor_mask,
        "av": av,
        "av_valid": av_valid,
    }
    if road:
        out["road"], out["road_mask"] = _road_features(scenarios, agent_arrs, step_arr, local, cfg, cache)
    tensors = {key: torch.from_numpy(np.ascontiguousarray(v)) for key, v in out.items()}
    tensors.update(
        pose=torch.from_numpy(pose),
        scene_index=torch.from_numpy(scene_index),
        agent_index=torch.from_numpy(agent_index),
        step=torch.from_numpy(step_arr[scene_index]),
        agent_type=torch.from_numpy(own[5].astype(np.int64)),
        agent_size=torch.from_numpy(np.ascontiguousarray(own[3][:, -1])),
        current_speed=torch.from_numpy(np.hypot(own[1][:, -1, 0], own[1][:, -1, 1]).astype(np.float32)),
        is_av=torch.from_numpy(agent_index == sdc),
    )
    return tensors


def future_targets(
    scenarios: Sequence[Scenario],
    agents: Sequence[np.ndarray] | None,
    steps: Sequence[int] | int | None,
    horizon: int,
    *,
    return_headings: bool = False,
) -> tuple[torch.Tensor, ...]:
    """Future positions [B,H,2] in each agent's frame at its step and their validity [B,H] (+ headings [B,H])."""
    scenarios = list(scenarios)
    agent_arrs, step_arr = _normalise_inputs(scenarios, agents, steps)
    rows = []
    for sc, ag, st in zip(scenarios, agent_arrs, step_arr):
        fut = st + 1 + np.arange(horizon)
        inside = fut < sc.num_steps
        fut = np.minimum(fut, sc.num_steps - 1)
        x0 = sc.xy[ag, st].astype(np.float64)
        h0 = sc.heading[ag, st].astype(np.float64)
        c0, s0 = np.cos(h0)[:, None], np.sin(h0)[:, None]
        xy = sc.xy[ag][:, fut].astype(np.float64)
        px, py = _rotate(xy[..., 0] - x0[:, None, 0], xy[..., 1] - x0[:, None, 1], c0, -s0)
        valid = sc.valid[ag][:, fut] & inside
        head = (sc.heading[ag][:, fut] - h0[:, None] + np.pi) % (2 * np.pi) - np.pi
        rows.append((np.stack([px, py], -1), valid, head))
    xy = np.concatenate([r[0] for r in rows]).astype(np.float32)
    valid = np.concatenate([r[1] for r in rows])
    head = np.concatenate([r[2] for r in rows]).astype(np.float32)
    xy[~valid] = 0.0
    head[~valid] = 0.0
    result = (torch.from_numpy(xy), torch.from_numpy(valid))
    return result + (torch.from_numpy(head),) if return_headings else result
