"""Observations of the controlled agents, each in its own frame (pose at the origin, heading +x), built
for all `[B, A]` controlled agents at once, and the gymnasium space that describes one of them exactly.

Parts (features per row, in this order):
- `ego [12]`: speed, acceleration, yaw rate, length, width, goal x, goal y (the final logged
  position), time left (s), progress ratio along the logged route, distance to the nearest lane
  centre, logged position now x, y.
- `agents [K, 15]` + `agents_mask [K]`: the K nearest other valid agents, nearest first: x, y,
  cos and sin of relative heading, vx, vy, length, width, distance, object type one-hot (5),
  controlled-by-a-policy flag.
- `road [P, 31]` + `road_mask [P]`: the P closest map segments, nearest first: a (x, y), b (x, y),
  closest point (x, y), distance, polyline type one-hot (24).
- `route [R, 2]`: points every `route_spacing` metres ahead along the logged path (the last one
  repeated past its end).
- `traffic_lights [Z, 8]`: the Z nearest signal stop points valid now: x, y, distance, state
  one-hot (stop, caution, go, unknown), valid.
- `prediction`: {`embedding [D]` the predictor's encoding of the controlled agent; `means [K,M,H,2]`,
  `covariances [K,M,H,3]` = (sigma_x, sigma_y, rho) of each Gaussian, `probs [K,M]`, `mask [K]`}
  for the same K agents as `agents`, in the controlled agent's frame, from the simulated history.
Every value is finite and clipped to +-OBS_LIMIT; masked slots are zero.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from mpp_env.data.enums import NUM_POLYLINE_TYPES, ObjectType
from mpp_env.envs.batch import TIE_BREAK, SceneBatch, rotate_vectors, take, to_frame
from mpp_env.envs.config import EnvConfig
from mpp_env.metrics.closed_loop import point_segment_distance
from mpp_env.sim.agents import LoggedPaths, path_position
from mpp_env.sim.arrays import gather

OBS_LIMIT = 1.0e4
EGO_DIM = 12
AGENT_DIM = 9 + len(ObjectType) + 1
ROAD_DIM = 7 + NUM_POLYLINE_TYPES
TRAFFIC_LIGHT_DIM = 8


def _box(shape: tuple[int, ...], low: float = -OBS_LIMIT, high: float = OBS_LIMIT) -> spaces.Box:
    return spaces.Box(low=low, high=high, shape=shape, dtype=np.float32)


def observation_space(cfg: EnvConfig, prediction_dims: tuple[int, int, int] | None) -> spaces.Dict:
    """The Dict space of one controlled agent's observation; `prediction_dims` = (D, M, H) or None."""
    k, p = cfg.max_agents, cfg.max_road_segments
    parts: dict[str, spaces.Space] = {}
    if cfg.part("ego"):
        parts["ego"] = _box((EGO_DIM,))
    if cfg.part("agents"):
        parts["agents"] = _box((k, AGENT_DIM))
        parts["agents_mask"] = spaces.MultiBinary(k)
    if cfg.part("road"):
        parts["road"] = _box((p, ROAD_DIM))
        parts["road_mask"] = spaces.MultiBinary(p)
    if cfg.part("route"):
        parts["route"] = _box((cfg.route_points, 2))
    if cfg.part("traffic_lights"):
        parts["traffic_lights"] = _box((cfg.max_traffic_lights, TRAFFIC_LIGHT_DIM))
    if prediction_dims is not None and cfg.part("prediction"):
        d, m, h = prediction_dims
        parts["prediction"] = spaces.Dict({
            "embedding": _box((d,)),
            "means": _box((k, m, h, 2)),
            "covariances": _box((k, m, h, 3)),
            "probs": _box((k, m), 0.0, 1.0),
            "mask": spaces.MultiBinary(k),
        })
    return spaces.Dict(parts)


def _finite(x: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """float32 copy with NaN -> 0, values clipped to +-OBS_LIMIT (inf included), masked rows zero."""
    x = np.minimum(np.maximum(x, -OBS_LIMIT), OBS_LIMIT)  # NaN stays NaN (then zeroed below)
    keep = ~np.isnan(x)
    if mask is not None:
        keep &= mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))
    return np.where(keep, x, 0.0).astype(np.float32)


def nearest_agents(engine: SceneBatch, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices [B,A,K] of the K nearest other valid agents of each controlled agent, and their mask."""
    st = engine.state
    xy, _, _ = engine.ctrl_pose()
    others = engine.now("xy")
    d = np.linalg.norm(others[:, None] - xy[:, :, None], axis=-1)  # [B,A,N]
    n = st.num_agents
    ok = engine.now("valid")[:, None, :] & (np.arange(n)[None, None] != engine.ctrl[..., None])
    d = np.where(ok, d + TIE_BREAK * np.arange(n), np.inf)
    kk = min(k, n)
    pick = np.argpartition(d, kk - 1, axis=-1)[..., :kk] if kk < n else np.broadcast_to(np.arange(n), d.shape)
    order = np.argsort(gather(d, pick, -1), axis=-1, kind="stable")
    pick = gather(pick, order, -1)
    mask = np.isfinite(gather(d, pick, -1)) & engine.active[..., None]
    if kk < k:
        pick = np.pad(pick, ((0, 0), (0, 0), (0, k - kk)))
        mask = np.pad(mask, ((0, 0), (0, 0), (0, k - kk)))
    return np.where(mask, pick, 0), mask


def _controlled_paths(engine: SceneBatch) -> LoggedPaths:
    p = engine.paths
    return LoggedPaths(take(p.xy, engine.ctrl), take(p.s, engine.ctrl), take(p.count, engine.ctrl),
                       take(p.desired_speed, engine.ctrl))


def build_observation(engine: SceneBatch, with_prediction: bool) -> dict[str, Any]:
    """The observation dict of every controlled agent: arrays [B,A,...] (see the module docstring)."""
    cfg, st = engine.cfg, engine.state
    xy, heading, speed = engine.ctrl_pose()
    active = engine.active
    obs: dict[str, Any] = {}
    need_agents = cfg.part("agents") or with_prediction
    if need_agents:
        idx, mask = nearest_agents(engine, cfg.max_agents)
    if cfg.part("ego"):
        prev_speed = take(st.at("speed", -1), engine.ctrl)
        prev_heading = take(st.at("heading", -1), engine.ctrl)
        dt = st.dt[:, None]
        first = (st.step == st.start_step)[:, None] & ~engine.kinematics_from_history
        first = first | ~take(st.at("valid", -1), engine.ctrl)
        accel = np.where(first, 0.0, (speed - prev_speed) / dt)
        yaw_rate = np.where(first, 0.0, np.angle(np.exp(1j * (heading - prev_heading))) / dt)
        size = take(st.size, engine.ctrl)
        goal = to_frame(engine.goal_xy, xy, heading)
        log_now = to_frame(take(engine.now("log_xy"), engine.ctrl), xy, heading)
        log_now = np.where(take(engine.now("log_valid"), engine.ctrl)[..., None], log_now, 0.0)
        time_left = np.broadcast_to(((st.last_step - st.step) * st.dt)[:, None], speed.shape)
        ratio = (engine.progress - engine.route_s0) / engine.route_len
        lane = engine.step_metrics.get("lane_distance", np.zeros_like(speed))
        obs["ego"] = _finite(np.stack([speed, accel, yaw_rate, size[..., 0], size[..., 1], goal[..., 0],
                                       goal[..., 1], time_left, ratio, lane, log_now[..., 0], log_now[..., 1]],
                                      -1), active)
    if cfg.part("agents"):
        o_xy = to_frame(take(engine.now("xy"), idx), xy, heading)
        o_h = take(engine.now("heading"), idx) - heading[..., None]
        o_hh, o_sp = take(engine.now("heading"), idx), take(engine.now("speed"), idx)
        o_v = rotate_vectors(np.stack([np.cos(o_hh), np.sin(o_hh)], -1) * o_sp[..., None], heading)
        o_size = take(st.size, idx)
        o_type = np.eye(len(ObjectType))[np.clip(take(st.object_type, idx), 0, len(ObjectType) - 1)]
        o_ctrl = take(st.controlled, idx)
        feats = np.concatenate([o_xy, np.cos(o_h)[..., None], np.sin(o_h)[..., None], o_v, o_size,
                                np.linalg.norm(o_xy, axis=-1, keepdims=True), o_type, o_ctrl[..., None]], -1)
        obs["agents"] = _finite(feats, mask)
        obs["agents_mask"] = mask.astype(np.int8)
    if cfg.part("road"):
        a, b, types, cmask = engine.candidate_segments()
        d, t = point_segment_distance(xy[:, :, None], a, b)
        d = np.where(cmask, d + TIE_BREAK * engine.cand, np.inf)
        p = cfg.max_road_segments
        c = d.shape[-1]
        pick = np.argpartition(d, p - 1, axis=-1)[..., :p] if p < c else np.broadcast_to(np.arange(c), d.shape)
        pick = gather(pick, np.argsort(gather(d, pick, -1), -1, kind="stable"), -1)
        rmask = np.isfinite(gather(d, pick, -1))
        ga = gather(a, pick[..., None], 2)
        gb = gather(b, pick[..., None], 2)
        gt = gather(t, pick, -1)
        closest = ga + gt[..., None] * (gb - ga)
        la, lb, lc = (to_frame(v, xy, heading) for v in (ga, gb, closest))
        onehot = np.eye(NUM_POLYLINE_TYPES)[np.clip(gather(types, pick, -1), 0, NUM_POLYLINE_TYPES - 1)]
        feats = np.concatenate([la, lb, lc, np.linalg.norm(lc, axis=-1, keepdims=True), onehot], -1)
        if p > c:
            feats = np.pad(feats, ((0, 0), (0, 0), (0, p - c), (0, 0)))
            rmask = np.pad(rmask, ((0, 0), (0, 0), (0, p - c)))
        obs["road"] = _finite(feats, rmask)
        obs["road_mask"] = rmask.astype(np.int8)
    if cfg.part("route"):
        paths = _controlled_paths(engine)
        total = gather(paths.s, np.maximum(paths.count - 1, 0)[..., None], -1)
        s = np.minimum(engine.progress[..., None] + cfg.route_spacing * np.arange(1, cfg.route_points + 1), total)
        pts, _ = path_position(paths, s)
        obs["route"] = _finite(to_frame(pts, xy, heading), active)
    if cfg.part("traffic_lights"):
        obs["traffic_lights"] = _traffic_lights(engine, xy, heading)
    if with_prediction:
        obs["prediction"] = engine.predictor.observe(engine, idx, mask)
    return obs


def _traffic_lights(engine: SceneBatch, xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    st, z = engine.state, engine.cfg.max_traffic_lights
    t = np.minimum(st.step, engine.sig_valid.shape[1] - 1)
    bidx = np.arange(engine.B)
    valid = engine.sig_valid[bidx, t]  # [B,S]
    group = engine.sig_group[bidx, t]
    local = to_frame(np.broadcast_to(engine.sig_xy[:, None], (engine.B, engine.A) + engine.sig_xy.shape[1:]),
                     xy, heading)  # [B,A,S,2]
    d = np.where(valid[:, None], np.linalg.norm(local, axis=-1), np.inf)
    s = d.shape[-1]
    zz = min(z, s)
    pick = np.argsort(d, axis=-1, kind="stable")[..., :zz]
    ok = np.isfinite(gather(d, pick, -1)) & engine.active[..., None]
    pl = gather(local, pick[..., None], 2)
    pg = gather(np.broadcast_to(group[:, None], d.shape), pick, -1)
    feats = np.concatenate([pl, np.linalg.norm(pl, axis=-1, keepdims=True), np.eye(4)[pg],
                            np.ones(pick.shape + (1,))], -1)
    feats = _finite(feats, ok)
    if zz < z:
        feats = np.pad(feats, ((0, 0), (0, 0), (0, z - zz), (0, 0)))
    return feats
