"""Observations of the controlled agents, each in its own frame (pose at the origin, heading +x), built
for all `[B, A]` controlled agents at once, and the gymnasium space that describes one of them exactly.

Parts (features per row, in this order):
- `ego [10]`: speed, acceleration, yaw rate, length, width, goal x, goal y (the final logged
  position), time left (s), progress ratio along the logged route, distance to the nearest lane
  centre. With `observation={"log_position": True}` (off by default), `ego [12]` also carries the logged
  position now (x, y): the expert's timed plan, for imitation studies only.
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

OBSERVATION_VERSION counts layout changes that make trained policies incompatible (2: no logged position in
`ego` by default).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from mpp_env.data.enums import NUM_POLYLINE_TYPES, ObjectType
from mpp_env.envs import kernels
from mpp_env.envs.batch import SceneBatch
from mpp_env.envs.config import EnvConfig

OBS_LIMIT = kernels.OBS_LIMIT  # one bound for the numpy, numba (kernels._finite32) and torch paths
OBSERVATION_VERSION = 2
EGO_DIM = 10
EGO_LOG_POSITION_DIM = 12  # with observation={"log_position": True}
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
        parts["ego"] = _box((ego_dim(cfg),))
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


def ego_dim(cfg: EnvConfig) -> int:
    """Features of the `ego` row: 10, or 12 with the opt-in logged position."""
    return EGO_LOG_POSITION_DIM if cfg.part("log_position") else EGO_DIM


def finite_observation(x: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """float32 copy with NaN -> 0, values clipped to +-OBS_LIMIT (inf included), masked rows zero: the rule every
    observation value passes (kernels._finite32 is it for one value inside the kernels, prediction_transform's
    `finite_observation` in torch; tests/test_env_observation_rule.py holds the three together)."""
    x = np.minimum(np.maximum(x, -OBS_LIMIT), OBS_LIMIT)  # NaN stays NaN (then zeroed below)
    keep = ~np.isnan(x)
    if mask is not None:
        keep &= mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))
    return np.where(keep, x, 0.0).astype(np.float32)


def nearest_agents(engine: SceneBatch, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices [B,A,K] of the K nearest other valid agents of each controlled agent, and their mask."""
    xy, _, _ = engine.ctrl_pose()
    return kernels.nearest_agents(xy, engine.ctrl, engine.active, engine.now("xy"), engine.now("valid"), k)


def build_observation(engine: SceneBatch, with_prediction: bool) -> dict[str, Any]:
    """The observation dict of every controlled agent: arrays [B,A,...] (see the module docstring)."""
    cfg, st = engine.cfg, engine.state
    xy, heading, speed = engine.ctrl_pose()
    pose = tuple(kernels.ControlledPose(xy, heading, speed))  # plain tuples: see kernels' docstring
    active = engine.active
    obs: dict[str, Any] = {}
    need_agents = cfg.part("agents") or with_prediction
    if need_agents:
        idx, mask = nearest_agents(engine, cfg.max_agents)
    if cfg.part("ego"):
        c = engine.ctrl_log
        lane = engine.step_metrics.get("lane_distance")
        obs["ego"] = np.empty(active.shape + (ego_dim(cfg),), np.float32)
        history = tuple(kernels.SimHistory(st.speed, st.heading, st.valid, st.step, st.start_step, st.last_step,
                                           st.dt))
        kernels.ego_rows(pose, history, engine.ctrl_track,
                         bool(engine.kinematics_from_history), c.size,
                         tuple(kernels.Episode(c.log_xy, c.log_valid, engine.goal_xy, engine.goal_given,
                                               engine.progress, engine.route_s0)),
                         engine.route_len, np.zeros_like(speed) if lane is None else lane, active, obs["ego"])
    if cfg.part("agents"):
        feats = np.empty(idx.shape + (AGENT_DIM,), np.float32)
        agents = tuple(kernels.AgentsNow(engine.now("xy"), engine.now("heading"), engine.now("speed"), st.size,
                                         st.object_type, st.controlled))
        kernels.agent_rows(pose, idx, mask, agents, len(ObjectType), feats)
        obs["agents"] = feats
        obs["agents_mask"] = mask.astype(np.int8)
    if cfg.part("road"):
        d, t = engine.cand_distance()
        cands = engine.candidates
        feats = np.empty(cands.index.shape[:2] + (cfg.max_road_segments, ROAD_DIM), np.float32)
        rmask = np.empty(feats.shape[:3], np.int8)
        order = cands.order
        if order is None or order.index.shape != feats.shape[:3]:
            order = cands.order = kernels.RoadOrder(np.zeros(feats.shape[:3], np.int64),
                                                    np.zeros(feats.shape[:2], np.int64))
        kernels.road_rows(pose, cands.kernel_arrays(), active, d, t, NUM_POLYLINE_TYPES, tuple(order), feats, rmask)
        obs["road"] = feats
        obs["road_mask"] = rmask
    if cfg.part("route"):
        paths = engine.controlled_paths
        obs["route"] = np.empty(active.shape + (cfg.route_points, 2), np.float32)
        kernels.route_rows(xy, heading, paths.xy, paths.s, engine.progress, engine.route_total, cfg.route_spacing,
                           active, obs["route"])
    if cfg.part("traffic_lights"):
        obs["traffic_lights"] = np.empty(active.shape + (cfg.max_traffic_lights, TRAFFIC_LIGHT_DIM), np.float32)
        sg = engine.signals
        kernels.traffic_light_rows(pose, sg.xy, sg.group, sg.valid, st.step, active, obs["traffic_lights"])
    if with_prediction:
        obs["prediction"] = engine.predictor.observe(engine, idx, mask)
    return obs
