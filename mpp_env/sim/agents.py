"""Sim agents: how the agents the policy does not control move, vectorised over scenes and agents.

- `log`: replay the log (the default; not reactive).
- `constant_velocity`: keep the velocity of the episode's first step.
- `idm`: follow the agent's own logged path with Intelligent Driver Model speed control, yielding
  to the nearest agent ahead on that path (reactive: it brakes for the policy's vehicle).
- `predictor`: move to the predictor's most likely forecast one step ahead, refreshed each step
  (reactive, learned); the forecasts come from the environment, which owns the predictor.
Each returns the next step's (xy, heading, speed, valid) as [B,N,...] arrays for every agent; the
caller keeps those of the agents it simulates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
    """Intelligent Driver Model parameters (Treiber et al. 2000), shared by every IDM agent."""

    max_accel: float = 2.0  # m/s^2
    comfortable_decel: float = 3.0  # m/s^2
    headway: float = 1.2  # s
    min_gap: float = 2.0  # m
    delta: float = 4.0
    lookahead: float = 40.0  # m searched for a leader along the path
    samples: int = 10
    lane_half_width: float = 1.8  # m: an agent this close to the path ahead is on it
    candidates: int = 8  # nearest agents considered as leaders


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
    t = paths.s.shape[-1]
    i = np.clip((paths.s[:, :, None, :] <= s[..., None]).sum(-1) - 1, 0, max(t - 2, 0))
    j = np.minimum(i + 1, t - 1)
    s0, s1 = gather(paths.s, i, -1), gather(paths.s, j, -1)
    a = gather(paths.xy, i[..., None], 2)
    b = gather(paths.xy, j[..., None], 2)
    direction = b - a
    norm = np.linalg.norm(direction, axis=-1)
    unit = np.where(norm[..., None] > 1e-6, direction / np.maximum(norm, 1e-6)[..., None], 0.0)
    frac = np.clip(np.where(s1 - s0 > 1e-6, (s - s0) / np.maximum(s1 - s0, 1e-6), 0.0), 0.0, 1.0)
    over = np.maximum(s - s1, 0.0)  # past the path's end: straight on along the last piece
    xy = a + frac[..., None] * direction + over[..., None] * unit
    return xy, np.arctan2(unit[..., 1], unit[..., 0])


def idm_start(state: SimState, paths: LoggedPaths) -> tuple[np.ndarray, np.ndarray]:
    """Arc position and speed [B,N] of every agent at its current step (the IDM state to carry)."""
    before = (state.log_valid & (np.arange(state.num_steps) < state.step[:, None, None])).sum(-1)
    idx = np.minimum(before, np.maximum(paths.count - 1, 0))
    return gather(paths.s, idx[..., None], -1)[..., 0], np.abs(state.at("speed"))


def idm_step(
    state: SimState, paths: LoggedPaths, s: np.ndarray, speed: np.ndarray, params: IDMParams | None = None
) -> tuple[NextStep, np.ndarray, np.ndarray]:
    """One IDM step of every agent along its logged path -> (next step, new arc position, new speed)."""
    p = params or IDMParams()
    dt = state.dt[:, None]
    xy_now, valid_now = state.at("xy"), state.at("valid")
    length = state.size[..., 0]
    spacing = p.lookahead / p.samples
    ahead = s[..., None] + spacing * np.arange(1, p.samples + 1)
    sample_xy, _ = path_position(paths, ahead)  # [B,N,K,2]
    n = state.num_agents
    # Leader candidates: the M nearest other valid agents within reach of the lookahead.
    d_all = np.linalg.norm(xy_now[:, :, None] - xy_now[:, None, :], axis=-1)
    ok = valid_now[:, None, :] & ~np.eye(n, dtype=bool)[None] & (d_all < p.lookahead + 10.0)
    d_all = np.where(ok, d_all, np.inf)
    m = min(p.candidates, n)
    cand = np.argpartition(d_all, m - 1, axis=-1)[..., :m] if m < n else np.broadcast_to(np.arange(n), d_all.shape)
    cand_ok = np.isfinite(gather(d_all, cand, -1))  # [B,N,M]
    bidx = np.arange(state.batch_size)[:, None, None]
    cand_xy = xy_now[bidx, cand]  # [B,N,M,2]
    # Distance of each candidate to agent i's path samples: [B,N,K,M].
    d = np.linalg.norm(sample_xy[:, :, :, None, :] - cand_xy[:, :, None, :, :], axis=-1)
    k_best = np.argmin(d, axis=2)  # [B,N,M]
    d_best = gather(d, k_best[:, :, None, :], 2)[:, :, 0]
    on_path = (d_best < p.lane_half_width) & cand_ok
    gap = (k_best + 1) * spacing - 0.5 * (length[:, :, None] + length[bidx, cand])
    gap = np.where(on_path, gap, np.inf)
    leader = np.argmin(gap, axis=-1)
    lead_gap = gather(gap, leader[..., None], -1)[..., 0]
    lead_speed = np.abs(state.at("speed"))[bidx[..., 0], gather(cand, leader[..., None], -1)[..., 0]]
    v0 = np.maximum(paths.desired_speed, 1e-3)
    free = 1.0 - (speed / v0) ** p.delta
    s_star = p.min_gap + speed * p.headway + speed * (speed - lead_speed) / (
        2 * np.sqrt(p.max_accel * p.comfortable_decel))
    ratio = np.maximum(s_star, 0.0) / np.maximum(np.where(np.isfinite(lead_gap), lead_gap, 1.0), 0.1)
    interact = np.where(np.isfinite(lead_gap), ratio**2, 0.0)
    accel = np.clip(p.max_accel * (free - interact), -9.0, p.max_accel)
    new_speed = np.maximum(speed + accel * dt, 0.0)
    new_s = s + 0.5 * (speed + new_speed) * dt
    xy, heading = path_position(paths, new_s[..., None])
    xy, heading = xy[:, :, 0], heading[:, :, 0]
    moved = np.linalg.norm(xy - xy_now, axis=-1) > 1e-3
    heading = np.where(moved, heading, state.at("heading"))
    return (xy, heading, new_speed, valid_now), new_s, new_speed


def next_sim_agent_step(kind: str, state: SimState) -> NextStep:
    """The next state of every agent under the stateless sim agents `log` and `constant_velocity`."""
    if kind == "log":
        return log_replay(state)
    if kind == "constant_velocity":
        return constant_velocity(state)
    raise ValueError(f"sim agents {kind!r} are not stateless; use one of log, constant_velocity")
