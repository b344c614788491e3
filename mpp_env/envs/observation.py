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
from mpp_env.envs.batch import TIE_BREAK, SceneBatch
from mpp_env.envs.config import EnvConfig
from mpp_env.sim.agents import path_position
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


def _features(geo: np.ndarray, kind: np.ndarray, num_kinds: int, flags: np.ndarray | None, mask: np.ndarray
              ) -> np.ndarray:
    """float32 rows [..., G + num_kinds (+F)]: `_finite(geo)`, the one-hot of `kind`, then `flags` (0/1), masked
    rows zero: what `_finite(concatenate([geo, one_hot, flags]))` gives, without the one-hot's float64 copy."""
    g = geo.shape[-1]
    width = g + num_kinds + (0 if flags is None else flags.shape[-1])
    out = np.zeros(geo.shape[:-1] + (width,), np.float32)
    out[..., :g] = _finite(geo, mask)
    rows = np.flatnonzero(mask)
    out.reshape(-1, width)[rows, g + kind.reshape(-1)[rows]] = 1.0
    if flags is not None:
        out[..., g + num_kinds:] = np.where(mask[..., None], flags, 0)
    return out


def nearest_agents(engine: SceneBatch, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices [B,A,K] of the K nearest other valid agents of each controlled agent, and their mask."""
    st = engine.state
    xy, _, _ = engine.ctrl_pose()
    others = engine.now("xy")
    dx = others[:, None, :, 0] - xy[:, :, None, 0]
    dy = others[:, None, :, 1] - xy[:, :, None, 1]
    d = np.sqrt(dx * dx + dy * dy)  # [B,A,N]
    n = st.num_agents
    ok = engine.now("valid")[:, None, :] & (_arange(n) != engine.ctrl[..., None])
    d = np.where(ok, d + TIE_BREAK * _arange(n), np.inf)
    kk = min(k, n)
    pick = np.argpartition(d, kk - 1, axis=-1)[..., :kk] if kk < n else np.broadcast_to(_arange(n), d.shape)
    dp = gather(d, pick, -1)
    order = np.argsort(dp, axis=-1, kind="stable")
    pick = gather(pick, order, -1)
    mask = np.isfinite(gather(dp, order, -1)) & engine.active[..., None]
    if kk < k:
        pick = np.pad(pick, ((0, 0), (0, 0), (0, k - kk)))
        mask = np.pad(mask, ((0, 0), (0, 0), (0, k - kk)))
    return np.where(mask, pick, 0), mask


_ARANGE: dict[int, np.ndarray] = {}
_EYE: dict[int, np.ndarray] = {}


def _arange(n: int) -> np.ndarray:
    """np.arange(n), cached (the hot paths ask for the same few lengths every step)."""
    r = _ARANGE.get(n)
    if r is None:
        r = _ARANGE[n] = np.arange(n)
    return r


def _eye(n: int) -> np.ndarray:
    e = _EYE.get(n)
    if e is None:
        e = _EYE[n] = np.eye(n)
    return e


def _in_frame(x: np.ndarray, y: np.ndarray, ox: np.ndarray, oy: np.ndarray, c: np.ndarray, s: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Points (x, y) [B,A,...] into frames with origin (ox, oy) and heading cos/sin (c, s), all broadcast."""
    dx, dy = x - ox, y - oy
    return c * dx + s * dy, c * dy - s * dx


def build_observation(engine: SceneBatch, with_prediction: bool) -> dict[str, Any]:
    """The observation dict of every controlled agent: arrays [B,A,...] (see the module docstring)."""
    cfg, st = engine.cfg, engine.state
    xy, heading, speed = engine.ctrl_pose()
    active = engine.active
    c, s = np.cos(heading), np.sin(heading)
    ox, oy = xy[..., 0], xy[..., 1]
    obs: dict[str, Any] = {}
    need_agents = cfg.part("agents") or with_prediction
    if need_agents:
        idx, mask = nearest_agents(engine, cfg.max_agents)
    if cfg.part("ego"):
        prev_speed = engine.ctrl_at("speed", -1)
        prev_heading = engine.ctrl_at("heading", -1)
        dt = st.dt[:, None]
        first = (st.step == st.start_step)[:, None] & ~engine.kinematics_from_history
        first = first | ~engine.ctrl_at("valid", -1)
        accel = np.where(first, 0.0, (speed - prev_speed) / dt)
        turn = heading - prev_heading
        yaw_rate = np.where(first, 0.0, np.arctan2(np.sin(turn), np.cos(turn)) / dt)
        size = engine.ctrl_constant("size")
        gx, gy = _in_frame(engine.goal_xy[..., 0], engine.goal_xy[..., 1], ox, oy, c, s)
        log_xy, log_valid = engine.ctrl_log_now()
        lx, ly = _in_frame(log_xy[..., 0], log_xy[..., 1], ox, oy, c, s)
        time_left = np.broadcast_to(((st.last_step - st.step) * st.dt)[:, None], speed.shape)
        ratio = (engine.progress - engine.route_s0) / engine.route_len
        lane = engine.step_metrics.get("lane_distance", np.zeros_like(speed))
        obs["ego"] = _finite(np.stack([speed, accel, yaw_rate, size[..., 0], size[..., 1], gx, gy, time_left, ratio,
                                       lane, np.where(log_valid, lx, 0.0), np.where(log_valid, ly, 0.0)], -1), active)
    if cfg.part("agents"):
        bi = engine.bidx3
        o_xy = engine.now("xy")[bi, idx]
        ax, ay = _in_frame(o_xy[..., 0], o_xy[..., 1], ox[..., None], oy[..., None], c[..., None], s[..., None])
        o_h = engine.now("heading")[bi, idx] - heading[..., None]
        o_sp = engine.now("speed")[bi, idx]
        ch, sh = np.cos(o_h), np.sin(o_h)
        o_size = st.size[bi, idx]
        geo = np.concatenate([np.stack([ax, ay, ch, sh, o_sp * ch, o_sp * sh], -1), o_size,
                              np.sqrt(ax * ax + ay * ay)[..., None]], -1)
        o_type = np.clip(st.object_type[bi, idx], 0, len(ObjectType) - 1)
        obs["agents"] = _features(geo, o_type, len(ObjectType), st.controlled[bi, idx][..., None], mask)
        obs["agents_mask"] = mask.astype(np.int8)
    if cfg.part("road"):
        a, b, types, cmask = engine.candidate_segments()
        d, t = engine.cand_distance()
        d = np.where(cmask, d + TIE_BREAK * engine.cand, np.inf)
        p = cfg.max_road_segments
        n_cand = d.shape[-1]
        pick = np.argpartition(d, p - 1, axis=-1)[..., :p] if p < n_cand else np.broadcast_to(_arange(n_cand), d.shape)
        dp = gather(d, pick, -1)
        order = np.argsort(dp, -1, kind="stable")
        pick = gather(pick, order, -1)
        rmask = np.isfinite(gather(dp, order, -1))
        ga = gather(a, pick[..., None], 2)
        gb = gather(b, pick[..., None], 2)
        gt = gather(t, pick, -1)[..., None]
        closest = ga + gt * (gb - ga)
        pts = np.stack([ga, gb, closest], -2)  # [B,A,P,3,2]
        e = (..., None, None)
        px, py = _in_frame(pts[..., 0], pts[..., 1], ox[e], oy[e], c[e], s[e])
        local = np.stack([px, py], -1).reshape(pts.shape[:-2] + (6,))
        geo = np.concatenate([local, np.sqrt(px[..., 2] * px[..., 2] + py[..., 2] * py[..., 2])[..., None]], -1)
        kinds = np.clip(gather(types, pick, -1), 0, NUM_POLYLINE_TYPES - 1)
        feats = _features(geo, kinds, NUM_POLYLINE_TYPES, None, rmask)
        if p > n_cand:
            feats = np.pad(feats, ((0, 0), (0, 0), (0, p - n_cand), (0, 0)))
            rmask = np.pad(rmask, ((0, 0), (0, 0), (0, p - n_cand)))
        obs["road"] = feats
        obs["road_mask"] = rmask.astype(np.int8)
    if cfg.part("route"):
        paths = engine.controlled_paths
        s_ahead = np.minimum(engine.progress[..., None] + cfg.route_spacing * _arange(cfg.route_points + 1)[1:],
                             engine.route_total)
        pts, _ = path_position(paths, s_ahead)
        rx, ry = _in_frame(pts[..., 0], pts[..., 1], ox[..., None], oy[..., None], c[..., None], s[..., None])
        obs["route"] = _finite(np.stack([rx, ry], -1), active)
    if cfg.part("traffic_lights"):
        obs["traffic_lights"] = _traffic_lights(engine, ox, oy, c, s)
    if with_prediction:
        obs["prediction"] = engine.predictor.observe(engine, idx, mask)
    return obs


def _traffic_lights(engine: SceneBatch, ox: np.ndarray, oy: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
    st, z = engine.state, engine.cfg.max_traffic_lights
    t = np.minimum(st.step, engine.sig_valid.shape[1] - 1)
    bidx = engine.bsel1
    valid = engine.sig_valid[bidx, t]  # [B,S]
    if not valid.any():  # no signal anywhere now (most scenes have none): every slot is masked
        return np.zeros((engine.B, engine.A, z, TRAFFIC_LIGHT_DIM), np.float32)
    group = engine.sig_group[bidx, t]
    sx, sy = engine.sig_xy[:, None, :, 0], engine.sig_xy[:, None, :, 1]  # [B,1,S]
    lx, ly = _in_frame(sx, sy, ox[..., None], oy[..., None], c[..., None], s[..., None])  # [B,A,S]
    dist = np.sqrt(lx * lx + ly * ly)
    d = np.where(valid[:, None], dist, np.inf)
    n_sig = d.shape[-1]
    zz = min(z, n_sig)
    pick = np.argsort(d, axis=-1, kind="stable")[..., :zz]
    ok = np.isfinite(gather(d, pick, -1)) & engine.active[..., None]
    pg = gather(np.broadcast_to(group[:, None], d.shape), pick, -1)
    feats = np.concatenate([np.stack([gather(lx, pick, -1), gather(ly, pick, -1), gather(dist, pick, -1)], -1),
                            _eye(4)[pg], np.ones(pick.shape + (1,))], -1)
    feats = _finite(feats, ok)
    if zz < z:
        feats = np.pad(feats, ((0, 0), (0, 0), (0, z - zz), (0, 0)))
    return feats
