"""Agent-centric MultiPath++ input tensors for every agent of every scene of a batch at once.

Each modelled agent gets, in its own frame at its step (pose at the origin, heading along +x):
its H+1 history states and their step differences, the K nearest neighbours' histories, the
AV's history, and the P closest road segments [||r||, r/||r||, unit(b-a), ||b-a||, ||b-r||,
tangent at a, one-hot type, one-hot signal state]. The segments and the closest-P search are road_index.py's
(per-scene arrays cached in a `RoadCache`, so repeated calls on one scene only redo the selection).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from mpp_env.data.enums import NUM_POLYLINE_TYPES, ObjectType, SignalState
from mpp_env.data.scenario import Scenario, wrap_angle
from mpp_env.predictor.config import FeatureConfig
from mpp_env.predictor.road_index import DEFAULT_ROAD_CACHE, EPS, RoadCache, closest_segments

__all__ = [
    "DIFF_DIM",
    "ROAD_DIM",
    "STATE_DIM",
    "FeatureConfig",
    "RoadCache",
    "build_features",
    "build_road_features",
    "build_simulated_features",
    "road_features_at",
    "simulated_windows",
    "future_targets",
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


# ---- helpers -----------------------------------------------------------------------------------
def _prepare(scenarios: Sequence[Scenario], agents: Sequence[np.ndarray] | None, steps: Sequence[int] | int | None,
             cfg: FeatureConfig | None, cache: RoadCache | None, caller: str
             ) -> tuple[list[Scenario], list[np.ndarray], np.ndarray, FeatureConfig, RoadCache]:
    """The shared argument handling of the feature builders: defaults, a non-empty scene list, checked agents
    and steps."""
    scenarios = list(scenarios)
    if not scenarios:
        raise ValueError(f"{caller}: no scenarios")
    agent_arrs, step_arr = _normalise_inputs(scenarios, agents, steps, caller)
    return (scenarios, agent_arrs, step_arr, cfg or FeatureConfig(),
            cache if cache is not None else DEFAULT_ROAD_CACHE)


def _normalise_inputs(
    scenarios: Sequence[Scenario], agents: Sequence[np.ndarray] | None, steps: Sequence[int] | int | None,
    caller: str,
) -> tuple[list[np.ndarray], np.ndarray]:
    """Per-scene agent index arrays and one step per scene, checked; errors name `caller`, the scene and the field."""
    if agents is None:
        agents = [sc.tracks_to_predict for sc in scenarios]
    if len(agents) != len(scenarios):
        raise ValueError(f"{caller}: {len(scenarios)} scenarios but {len(agents)} agent lists")
    if steps is None:
        step_arr = np.array([sc.current_index for sc in scenarios], np.int64)
    elif np.isscalar(steps):
        step_arr = np.full(len(scenarios), int(steps), np.int64)
    else:
        step_arr = np.asarray(steps, np.int64)
        if step_arr.shape != (len(scenarios),):
            raise ValueError(f"{caller}: steps has shape {step_arr.shape}, expected ({len(scenarios)},)")
    agent_arrs = []
    for sc, ag, st in zip(scenarios, agents, step_arr):
        ag = np.asarray(ag, np.int64).reshape(-1)
        if not 0 <= st < sc.num_steps:
            raise ValueError(f"{caller}: scenario {sc.scenario_id!r}: step {st} outside [0, {sc.num_steps})")
        if ag.size and (ag.min() < 0 or ag.max() >= sc.num_tracks):
            raise ValueError(f"{caller}: scenario {sc.scenario_id!r}: agent index outside [0, {sc.num_tracks}): {ag}")
        bad = ag[~sc.valid[ag, st]]
        if bad.size:
            raise ValueError(f"{caller}: scenario {sc.scenario_id!r}: agents {bad.tolist()} are not valid at step {st}")
        agent_arrs.append(ag)
    return agent_arrs, step_arr


def _rotate(x: np.ndarray, y: np.ndarray, c: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotate (x, y) by the angle with cosine c and sine s."""
    return c * x - s * y, s * x + c * y


def _stack_tracks(scenarios: Sequence[Scenario], steps: np.ndarray, history: int) -> dict[str, np.ndarray]:
    """Every scene's tracks over its window [step-H, step], padded to one [S, Nmax, H+1] layout, zero where invalid.

    "kinematics" [6, S * Nmax, W] float64 (x, y, vx, vy, cos, sin of heading; component-major, so each gathered
    component is contiguous) are what the frame transform reads;
    "packed" [S, Nmax, W, STATE_DIM] float32 holds the frame-independent state columns (size, type one-hot,
    validity) already in place, so one gather per viewer gives the state rows and only columns 0-5 are computed.
    """
    n_max = max(sc.num_tracks for sc in scenarios)
    s_count, w = len(scenarios), history + 1
    xy = np.zeros((s_count, n_max, w, 2))
    heading = np.zeros((s_count, n_max, w))
    kin = np.zeros((6, s_count, n_max, w))
    packed = np.zeros((s_count, n_max, w, STATE_DIM), np.float32)
    valid = np.zeros((s_count, n_max, w), bool)
    otype = np.zeros((s_count, n_max), np.int64)
    offsets = np.arange(-history, 1)
    for i, (sc, st) in enumerate(zip(scenarios, steps)):
        n = sc.num_tracks
        if st >= history:  # the usual case: a plain slice, no index array
            win = slice(st - history, st + 1)
            valid[i, :n] = sc.valid[:, win]
        else:
            win = np.maximum(st + offsets, 0)
            valid[i, :n] = sc.valid[:, win] & (st + offsets >= 0)
        xy[i, :n] = sc.xy[:, win]
        heading[i, :n] = sc.heading[:, win]
        vel = sc.velocity[:, win]
        kin[2, i, :n], kin[3, i, :n] = vel[..., 0], vel[..., 1]
        packed[i, :n, :, 6:8] = sc.size[:, win, :2]
        otype[i, :n] = sc.object_type
    return _finish_tracks(xy, heading, kin, packed, valid, otype)


def _finish_tracks(xy: np.ndarray, heading: np.ndarray, kin: np.ndarray, packed: np.ndarray, valid: np.ndarray,
                   otype: np.ndarray) -> dict[str, np.ndarray]:
    """The stacked-track dict of `_stack_tracks` from its filled arrays (xy, heading, velocity in kin[2:4], size in
    packed[..., 6:8], valid, type; any values where invalid): invalid steps zeroed, the derived columns written."""
    s_count, n_max, w = valid.shape
    invalid = ~valid
    xy[invalid] = 0.0  # whatever an invalid step holds (even NaN) never reaches a feature
    heading[invalid] = 0.0
    kin[0], kin[1] = xy[..., 0], xy[..., 1]
    kin[4], kin[5] = np.cos(heading), np.sin(heading)  # once per track step, not per viewer
    kin[:, invalid] = 0.0
    packed[..., 8:8 + NUM_OBJECT_TYPES] = (otype[..., None] == np.arange(NUM_OBJECT_TYPES))[:, :, None, :]
    packed[..., STATE_DIM - 1] = valid
    packed[invalid] = 0.0
    return {"xy": xy, "heading": heading, "valid": valid, "type": otype,
            "kinematics": kin.reshape(6, s_count * n_max, w), "packed": packed.reshape(s_count * n_max, w, STATE_DIM)}


def simulated_windows(xy: np.ndarray, heading: np.ndarray, speed: np.ndarray, valid: np.ndarray,
                      object_type: np.ndarray, rows: np.ndarray, steps: np.ndarray, sizes: Sequence[np.ndarray],
                      history: int) -> dict[str, np.ndarray]:
    """`_stack_tracks` of simulated histories held as padded arrays (a SceneBatch's): xy [B,N,T,2], heading,
    speed (signed, along the heading) [B,N,T] float64, valid [B,N,T], object_type [B,N]; scenes `rows` [S] at
    `steps` [S], `sizes` their logged per-step sizes ([n_i, T_i, >=2], n_i tracks each). The same values as stacking
    Scenario views of those arrays (positions and headings as float32, velocity = float32 of (cos, sin)(heading) *
    speed) without building the views: each scene's window [step - H, step] is one slice per array."""
    s_count, w = len(rows), history + 1
    n_max = max(sz.shape[0] for sz in sizes)
    shape = (s_count, n_max, w)
    arrays = (xy, heading, speed, valid)
    if (all(a.flags.c_contiguous for a in arrays) and xy.dtype == heading.dtype == speed.dtype == np.float64
            and valid.dtype == np.bool_):
        # one kernel pass (fused_kernels.window_rows, bit-identical to the numpy below); sizes copied per scene
        from mpp_env.predictor.fused_kernels import window_rows

        pos, hd, kin = np.empty(shape + (2,)), np.empty(shape), np.empty((6,) + shape)
        win_valid = np.empty(shape, bool)
        packed = np.empty(shape + (STATE_DIM,), np.float32)  # the kernel writes every entry but the sizes
        offsets = np.arange(-history, 1)
        for i, (st, sz) in enumerate(zip(steps, sizes)):
            win = slice(st - history, st + 1) if st >= history else np.maximum(st + offsets, 0)
            packed[i, : sz.shape[0], :, 6:8] = sz[:, win, :2]
        types = object_type[rows, :n_max].astype(np.int64)
        window_rows(xy, heading, speed, valid, types, np.asarray(rows, np.int64), np.asarray(steps, np.int64),
                    np.array([sz.shape[0] for sz in sizes], np.int64), history, packed, kin, pos, hd, win_valid)
        return {"xy": pos, "heading": hd, "valid": win_valid, "type": types, "kinematics": kin.reshape(
            6, s_count * n_max, w), "packed": packed.reshape(s_count * n_max, w, STATE_DIM)}
    return _simulated_windows_numpy(xy, heading, speed, valid, object_type, rows, steps, sizes, history)


def _simulated_windows_numpy(xy: np.ndarray, heading: np.ndarray, speed: np.ndarray, valid: np.ndarray,
                             object_type: np.ndarray, rows: np.ndarray, steps: np.ndarray,
                             sizes: Sequence[np.ndarray], history: int) -> dict[str, np.ndarray]:
    """`simulated_windows` in numpy (the kernel's reference)."""
    s_count, w = len(rows), history + 1
    n_max = max(sz.shape[0] for sz in sizes)
    shape = (s_count, n_max, w)
    pos, hd, sp = np.zeros(shape + (2,)), np.zeros(shape), np.zeros(shape)
    win_valid = np.zeros(shape, bool)
    packed = np.zeros(shape + (STATE_DIM,), np.float32)
    offsets = np.arange(-history, 1)
    for i, (b, st, sz) in enumerate(zip(rows, steps, sizes)):
        n = sz.shape[0]
        if st >= history:  # the usual case: a plain slice
            win = slice(st - history, st + 1)
            win_valid[i, :n] = valid[b][:n, win]
        else:  # (row b first: a scalar and an index array apart would put the window's axis first)
            win = np.maximum(st + offsets, 0)
            win_valid[i, :n] = valid[b][:n, win] & (st + offsets >= 0)
        pos[i, :n] = xy[b][:n, win]
        hd[i, :n] = heading[b][:n, win]
        sp[i, :n] = speed[b][:n, win]
        packed[i, :n, :, 6:8] = sz[:, win, :2]
    kin = np.zeros((6,) + shape)
    kin[2] = (np.cos(hd) * sp).astype(np.float32)
    kin[3] = (np.sin(hd) * sp).astype(np.float32)
    return _finish_tracks(pos.astype(np.float32).astype(np.float64), hd.astype(np.float32).astype(np.float64), kin,
                          packed, win_valid, object_type[rows, :n_max].astype(np.int64))


def _state_features(tracks: dict[str, np.ndarray], rows: np.ndarray, keep: np.ndarray | None,
                    frame: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """[..., W, STATE_DIM] states of the stacked tracks `rows` (flat scene * Nmax + track indices) in the frames
    (x0, y0, cos0, sin0) broadcast over the leading axes; rows where `keep` is False are all zero. One gather of
    the packed rows, then columns 0-5 (position, velocity, heading in the frame) written in place; rows [B] or
    [B, K] with frames [B, 1(, 1)] (what `_features` passes) in one kernel pass."""
    if rows.ndim in (1, 2) and all(v.shape == rows.shape[:1] + (1,) * rows.ndim for v in frame):
        # one kernel pass (fused_kernels.state_rows, bit-identical to the numpy below)
        from mpp_env.predictor.fused_kernels import state_rows

        rows2 = rows.reshape(rows.shape[0], -1)
        keep2 = np.ones(rows2.shape, bool) if keep is None else keep.reshape(rows2.shape)
        out = state_rows(np.ascontiguousarray(tracks["packed"]), np.ascontiguousarray(tracks["kinematics"]),
                         np.ascontiguousarray(rows2, np.int64), np.ascontiguousarray(keep2),
                         *(np.ascontiguousarray(v.reshape(-1), np.float64) for v in frame))
        return out.reshape(rows.shape + out.shape[2:])
    return _state_features_numpy(tracks, rows, keep, frame)


def _state_features_numpy(tracks: dict[str, np.ndarray], rows: np.ndarray, keep: np.ndarray | None,
                          frame: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """`_state_features` in numpy, for any row and frame shapes (the kernel's reference)."""
    x0, y0, c0, s0 = frame
    out = tracks["packed"].take(rows, axis=0)
    if keep is not None:
        out[~keep] = 0.0
    x, y, vx, vy, cos_h, sin_h = tracks["kinematics"].take(rows, axis=1)
    valid = out[..., STATE_DIM - 1]
    dx, dy = x - x0, y - y0
    # Rotation by -heading0 (the same float64 arithmetic as rotating by (c0, -s0)); invalid rows give +-0.
    np.multiply(c0 * dx + s0 * dy, valid, out=out[..., 0], casting="same_kind")
    np.multiply(c0 * dy - s0 * dx, valid, out=out[..., 1], casting="same_kind")
    np.add(c0 * vx, s0 * vy, out=out[..., 2], casting="same_kind")
    np.subtract(c0 * vy, s0 * vx, out=out[..., 3], casting="same_kind")
    np.add(cos_h * c0, sin_h * s0, out=out[..., 4], casting="same_kind")  # cos/sin of heading - heading0
    np.subtract(sin_h * c0, cos_h * s0, out=out[..., 5], casting="same_kind")
    if keep is not None:
        out[~keep, :, :6] = 0.0
    return out


def _diff_features(states: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Step differences of position, velocity and heading (cos, sin); zero where a step is missing."""
    diff = np.zeros(states.shape[:-1] + (DIFF_DIM,), np.float32)
    pair = valid[..., 1:] & valid[..., :-1]
    diff[..., 1:, :6] = np.where(pair[..., None], states[..., 1:, :6] - states[..., :-1, :6], 0.0)
    diff[..., 1:, 6] = pair
    return diff


def _road_features(
    scenarios: Sequence[Scenario], agent_arrs: list[np.ndarray], steps: np.ndarray, poses: np.ndarray,
    cfg: FeatureConfig, cache: RoadCache,
) -> tuple[np.ndarray, np.ndarray]:
    """[B, P, ROAD_DIM] closest-P road segment features in each agent's frame, and their mask [B, P]."""
    p_count = cfg.num_road_segments
    total = sum(a.size for a in agent_arrs)
    feats = np.zeros((total, p_count, ROAD_DIM), np.float32)
    batch = cache.batch(scenarios)
    if total == 0 or batch.type.size == 0:
        return feats, np.zeros((total, p_count), bool)
    scene = np.repeat(np.arange(len(scenarios)), [a.size for a in agent_arrs])
    pos = poses[:, :2].astype(np.float32)
    pick, dist = closest_segments(pos, scene, batch, p_count, cfg.road_radius)
    mask = dist <= cfg.road_radius**2  # inf (no segment) is never within
    g = batch.table.take(np.maximum(pick, 0), axis=1)  # [9, B, P]
    pax, pay, abx, aby, inv, pbx, pby, ptx, pty = g  # road_index.RoadSegments.table's rows
    px, py = pos[:, :1], pos[:, 1:]
    t = np.clip(((px - pax) * abx + (py - pay) * aby) * inv, 0.0, 1.0)
    end = t >= 1.0
    cx, cy = np.where(end, pbx, pax + t * abx), np.where(end, pby, pay + t * aby)  # endpoints exactly
    c0 = np.cos(poses[:, 2]).astype(np.float32)[:, None]
    s0 = np.sin(poses[:, 2]).astype(np.float32)[:, None]
    rx, ry = _rotate(cx - px, cy - py, c0, -s0)
    abx, aby = _rotate(abx, aby, c0, -s0)
    tx, ty = _rotate(ptx, pty, c0, -s0)
    r_norm = np.hypot(rx, ry)
    ab_norm = np.hypot(abx, aby)
    br_norm = np.hypot(pbx - cx, pby - cy)
    safe_r, safe_ab = np.maximum(r_norm, EPS), np.maximum(ab_norm, EPS)
    # Zero-length pieces: unit vectors fall back to the tangent (segment) or zero (agent on the segment).
    ux, uy = np.where(ab_norm > EPS, abx / safe_ab, tx), np.where(ab_norm > EPS, aby / safe_ab, ty)
    dx, dy = np.where(r_norm > EPS, rx / safe_r, 0.0), np.where(r_norm > EPS, ry / safe_r, 0.0)
    for j, v in enumerate((r_norm, dx, dy, ux, uy, ab_norm, br_norm, tx, ty)):
        feats[..., j] = v
    # Type and signal one-hots: one write per used slot (flat indices into feats, not a [B, P, types] gather).
    safe_pick = np.maximum(pick, 0)
    signal = None
    for i, (sc, st) in enumerate(zip(scenarios, steps)):
        if sc.signal_state.shape[1] == 0:
            continue
        if signal is None:
            signal = np.full(pick.shape, int(SignalState.UNKNOWN), np.int64)
        rows = scene == i
        col = batch.signal_column[safe_pick[rows]]
        c = np.maximum(col, 0)
        signal[rows] = np.where((col >= 0) & sc.signal_valid[st][c], sc.signal_state[st][c], SignalState.UNKNOWN)
    if mask.all():  # the usual case: every slot is a segment within the radius
        slot = np.arange(mask.size)
        used = safe_pick.ravel()
        sig = signal.ravel() if signal is not None else int(SignalState.UNKNOWN)
    else:
        feats[~mask] = 0.0
        slot = np.flatnonzero(mask)
        used = safe_pick.ravel()[slot]
        sig = signal.ravel()[slot] if signal is not None else int(SignalState.UNKNOWN)
    flat = feats.reshape(-1)
    base = slot * ROAD_DIM + 9
    flat[base + batch.type.take(used)] = 1.0
    flat[base + NUM_POLYLINE_TYPES + sig] = 1.0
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
    scenarios, agent_arrs, step_arr, cfg, cache = _prepare(scenarios, agents, steps, cfg, cache, "build_features")
    tracks = _stack_tracks(scenarios, step_arr, cfg.history_steps)
    return _features(tracks, scenarios, agent_arrs, step_arr, step_arr, cfg, road, cache)


def build_simulated_features(
    tracks: dict[str, np.ndarray],
    scenarios: Sequence[Scenario],
    agents: Sequence[np.ndarray],
    steps: np.ndarray,
    cfg: FeatureConfig,
    *,
    view_steps: np.ndarray | None = None,
    road: bool = True,
    cache: RoadCache | None = None,
) -> dict[str, torch.Tensor]:
    """`build_features` of simulated histories already stacked by `simulated_windows` (one scene per row of
    `tracks`), `scenarios` the logged scenes they run on (their map, signals, sdc and frame), `steps` the
    absolute step of each; the same tensors as `build_features` of each scene's simulated view (`step` then holds
    `view_steps`, the step within such a view, where given). Agents are not checked: the caller's are valid."""
    agent_arrs = [np.asarray(a, np.int64).reshape(-1) for a in agents]
    steps = np.asarray(steps, np.int64)
    return _features(tracks, list(scenarios), agent_arrs, steps if view_steps is None else np.asarray(
        view_steps, np.int64), steps, cfg, road, cache if cache is not None else DEFAULT_ROAD_CACHE)


def _features(tracks: dict[str, np.ndarray], scenarios: list[Scenario], agent_arrs: list[np.ndarray],
              step_arr: np.ndarray, road_steps: np.ndarray, cfg: FeatureConfig, road: bool, cache: RoadCache
              ) -> dict[str, torch.Tensor]:
    """The body of `build_features` on stacked tracks (`step_arr`: the `step` output; `road_steps`: the steps
    the scenarios' signal states are read at)."""
    h, k_count = cfg.history_steps, cfg.num_neighbors
    scene_index = np.repeat(np.arange(len(scenarios)), [a.size for a in agent_arrs])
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

    n_max = tracks["xy"].shape[1]
    own_rows = scene_index * n_max + agent_index
    history = _state_features(tracks, own_rows, None, frame(1))
    history_valid = tracks["valid"][scene_index, agent_index]
    own_velocity = tracks["kinematics"][2:4, own_rows, -1].T.astype(np.float32)  # exact: stored from float32

    # K nearest neighbours valid at the step, within the radius, excluding the agent itself.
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
    nb_rows = scene_index[:, None] * n_max + pick
    nb_keep = neighbor_mask[:, :k]
    nb_states = _state_features(tracks, nb_rows, None if nb_keep.all() else nb_keep, frame(2))
    nb_valid = nb_states[..., STATE_DIM - 1] > 0
    if k == k_count:
        neighbors, neighbors_valid = nb_states, nb_valid
    else:
        neighbors = np.zeros((b_count, k_count, h + 1, STATE_DIM), np.float32)
        neighbors[:, :k] = nb_states
        neighbors_valid = np.zeros((b_count, k_count, h + 1), bool)
        neighbors_valid[:, :k] = nb_valid

    # The AV's (sdc's) history in the agent frame; all-invalid when the scene has no sdc.
    sdc = np.array([sc.sdc_index for sc in scenarios], np.int64)[scene_index]
    has_av = (sdc >= 0) & cfg.include_av
    av = _state_features(tracks, scene_index * n_max + np.maximum(sdc, 0), None if has_av.all() else has_av,
                         frame(1))
    av_valid = av[..., STATE_DIM - 1] > 0

    # Global poses: origin + R(frame_heading) @ local, heading + frame_heading.
    origin = np.stack([sc.origin for sc in scenarios])[scene_index]
    fh = np.array([sc.frame_heading for sc in scenarios])[scene_index]
    gx, gy = _rotate(x0, y0, np.cos(fh), np.sin(fh))
    gh = wrap_angle(h0 + fh)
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
        out["road"], out["road_mask"] = _road_features(scenarios, agent_arrs, road_steps, local, cfg, cache)
    tensors = {key: torch.from_numpy(np.ascontiguousarray(v)) for key, v in out.items()}
    tensors.update(
        pose=torch.from_numpy(pose),
        scene_index=torch.from_numpy(scene_index),
        agent_index=torch.from_numpy(agent_index),
        step=torch.from_numpy(step_arr[scene_index]),
        agent_type=torch.from_numpy(tracks["type"][scene_index, agent_index]),
        agent_size=torch.from_numpy(np.ascontiguousarray(history[:, -1, 6:8])),
        current_speed=torch.from_numpy(np.hypot(*own_velocity.T).astype(np.float32)),
        is_av=torch.from_numpy(agent_index == sdc),
    )
    return tensors


def build_road_features(
    scenarios: Sequence[Scenario],
    agents: Sequence[np.ndarray] | None = None,
    steps: Sequence[int] | int | None = None,
    cfg: FeatureConfig | None = None,
    *,
    cache: RoadCache | None = None,
) -> dict[str, torch.Tensor]:
    """Only the "road" [B,P,ROAD_DIM] and "road_mask" [B,P] entries of `build_features` (same arguments, same
    values): for refreshing road encodings of some rows without rebuilding their histories and neighbours."""
    scenarios, agent_arrs, step_arr, cfg, cache = _prepare(scenarios, agents, steps, cfg, cache,
                                                           "build_road_features")
    # The agent frames exactly as build_features takes them (float64 of the stored float32 pose at the step).
    local = np.concatenate([np.concatenate([sc.xy[ag, st].astype(np.float64), sc.heading[ag, st].astype(np.float64)[
        :, None]], -1) for sc, ag, st in zip(scenarios, agent_arrs, step_arr)]).reshape(-1, 3)
    road, mask = _road_features(scenarios, agent_arrs, step_arr, local, cfg, cache)
    return {"road": torch.from_numpy(road), "road_mask": torch.from_numpy(mask)}


def road_features_at(
    scenarios: Sequence[Scenario], agents: Sequence[np.ndarray], steps: np.ndarray, poses: np.ndarray,
    cfg: FeatureConfig, *, cache: RoadCache | None = None,
) -> dict[str, torch.Tensor]:
    """`build_road_features` for agents whose poses are known: `poses` [B,3] float64 (x, y, heading) in their
    scene's frame, one row per agent of `agents` in order, `steps` the step each scene's signals are read at."""
    agent_arrs = [np.asarray(a, np.int64).reshape(-1) for a in agents]
    road, mask = _road_features(list(scenarios), agent_arrs, np.asarray(steps, np.int64), poses, cfg,
                                cache if cache is not None else DEFAULT_ROAD_CACHE)
    return {"road": torch.from_numpy(road), "road_mask": torch.from_numpy(mask)}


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
    agent_arrs, step_arr = _normalise_inputs(scenarios, agents, steps, "future_targets")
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
        head = wrap_angle(sc.heading[ag][:, fut] - h0[:, None])
        rows.append((np.stack([px, py], -1), valid, head))
    xy = np.concatenate([r[0] for r in rows]).astype(np.float32)
    valid = np.concatenate([r[1] for r in rows])
    head = np.concatenate([r[2] for r in rows]).astype(np.float32)
    xy[~valid] = 0.0
    head[~valid] = 0.0
    result = (torch.from_numpy(xy), torch.from_numpy(valid))
    return result + (torch.from_numpy(head),) if return_headings else result
