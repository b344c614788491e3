"""Vehicle dynamics over batched numpy arrays: an invertible kinematic bicycle and a delta model.

Both act on `AgentPose` arrays (x, y, heading, signed speed, any leading shape) with actions in
[-1, 1] scaled to physical limits. Each model has `step` (forward), `inverse` (the exact action
between two states that `step` produced) and `track` (the expert action: the bounded action that
drives a state back onto a logged trajectory; rolled out in closed loop by `expert_actions`, it
reproduces the log up to the limits, which is what behaviour cloning needs).
The bicycle model's step, track and expert action run as numba kernels over the flattened agents (the same
floating-point operations as the array formulas they replaced, bit for bit: tests/test_env_kernels.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from mpp_env.data.scenario import wrap_angle
from mpp_env.sim.arrays import clip_float, gather, key_cache_on_sources, wrap_angle_value

_EPS = 1e-3


@dataclass
class AgentPose:
    """Kinematic state of a batch of agents: x, y, heading (rad), signed speed (m/s), shape [...]."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray

    @property
    def xy(self) -> np.ndarray:
        return np.stack([self.x, self.y], -1)

    @property
    def velocity(self) -> np.ndarray:
        return np.stack([np.cos(self.heading), np.sin(self.heading)], -1) * self.speed[..., None]


def pose_from_log(xy: np.ndarray, heading: np.ndarray, velocity: np.ndarray) -> AgentPose:
    """AgentPose from logged arrays; speed is |velocity| signed by its direction against the heading."""
    vx, vy = velocity[..., 0], velocity[..., 1]
    along = vx * np.cos(heading) + vy * np.sin(heading)
    speed = np.hypot(vx, vy) * np.where(along < 0, -1.0, 1.0)
    return AgentPose(xy[..., 0].astype(np.float64), xy[..., 1].astype(np.float64),
                     heading.astype(np.float64), speed.astype(np.float64))


class FlatPoses(NamedTuple):
    """x, y, heading, speed of M agents as flat [M] float64 arrays: the bicycle kernels' pose argument."""

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray


class FlatTargets(NamedTuple):
    """Per agent [M]: the logged point to reach (x, y) in `steps` steps and the point to aim at (pure pursuit)."""

    x: np.ndarray
    y: np.ndarray
    steps: np.ndarray  # int64
    aim_x: np.ndarray
    aim_y: np.ndarray


class BicycleLimits(NamedTuple):
    """BicycleModel's step and limits as the kernels take them."""

    dt: float
    max_accel: float
    max_curvature: float
    max_speed: float


@dataclass(frozen=True)
class BicycleModel:
    """Kinematic bicycle: action (acceleration, curvature) in [-1, 1] x (max_accel, max_curvature).

    One step integrates the arc exactly: travelled distance d = v dt + a dt^2 / 2, heading change
    k d, position moved by d along the mid-step heading (the chord of the arc).
    """

    dt: float = 0.1
    max_accel: float = 6.0  # m/s^2
    max_curvature: float = 0.3  # 1/m (a 3.3 m turning radius)
    max_speed: float = 50.0  # m/s, forward or reverse

    action_names = ("acceleration", "curvature")

    @property
    def limits(self) -> BicycleLimits:
        return BicycleLimits(float(self.dt), float(self.max_accel), float(self.max_curvature), float(self.max_speed))

    def step(self, pose: AgentPose, action: np.ndarray) -> AgentPose:
        """The next state after `action` [..., 2] in [-1, 1] (clipped)."""
        action = np.asarray(action, np.float64)
        fields = np.broadcast_arrays(pose.x, pose.y, pose.heading, pose.speed, action[..., 0], action[..., 1])
        shape = fields[0].shape
        out = np.empty((4,) + shape)
        x, y, heading, speed, accel, curvature = (np.ravel(f) for f in fields)
        _bicycle_step(FlatPoses(x, y, heading, speed), accel, curvature, self.limits, out.reshape(4, -1))
        return AgentPose(out[0], out[1], out[2], out[3])

    def inverse(self, pose: AgentPose, next_pose: AgentPose) -> np.ndarray:
        """The action [..., 2] (unclipped, normalised) taking `pose` to `next_pose`'s speed and heading."""
        accel = (next_pose.speed - pose.speed) / self.dt
        dist = pose.speed * self.dt + 0.5 * accel * self.dt**2
        dyaw = wrap_angle(next_pose.heading - pose.heading)
        safe = np.where(np.abs(dist) > _EPS, dist, 1.0)
        curvature = np.where(np.abs(dist) > _EPS, dyaw / safe, 0.0)
        return np.stack([accel / self.max_accel, curvature / self.max_curvature], -1)

    def track(self, pose: AgentPose, target1: np.ndarray, target2: np.ndarray,
              steps2: np.ndarray | int = 2, aim: np.ndarray | None = None) -> np.ndarray:
        """Expert action [..., 2] in [-1, 1] toward logged positions one (`target1`) and `steps2` steps ahead.

        Longitudinal: the constant acceleration that covers the (signed) distance to `target2` in
        `steps2` steps (with two, a law whose tracking error halves every step). Lateral: pure pursuit
        of `aim` (default `target2`): the arc through it, curvature 2 sin(alpha) / distance.
        """
        aim = target2 if aim is None else aim
        x, y, heading, speed, t2x, t2y, n, aim_x, aim_y = np.broadcast_arrays(
            pose.x, pose.y, pose.heading, pose.speed, target2[..., 0], target2[..., 1], np.asarray(steps2, np.int64),
            aim[..., 0], aim[..., 1])
        out = np.empty((x.size, 2))
        x, y, heading, speed, t2x, t2y, n, aim_x, aim_y = (np.ravel(v) for v in (x, y, heading, speed, t2x, t2y, n,
                                                                                 aim_x, aim_y))
        _bicycle_track_all(FlatPoses(x, y, heading, speed), FlatTargets(t2x, t2y, n, aim_x, aim_y), self.limits, out)
        out = out.reshape(x.shape + (2,))
        del target1  # the two-step law only needs the farther target
        return out

    def accel_curvature(self, action: np.ndarray) -> np.ndarray:
        """Physical (acceleration, curvature) of a normalised action."""
        action = np.clip(action, -1.0, 1.0)
        return action * np.array([self.max_accel, self.max_curvature])


@dataclass(frozen=True)
class DeltaModel:
    """Delta model: action (dx, dy, dyaw) in the agent's frame, in [-1, 1] x (max_step, max_lateral, max_yaw)."""

    dt: float = 0.1
    max_step: float = 6.0  # m per step forward/backward (60 m/s at 10 Hz)
    max_lateral: float = 2.0  # m per step sideways
    max_yaw: float = 0.6  # rad per step

    action_names = ("dx", "dy", "dyaw")

    @property
    def _scale(self) -> np.ndarray:
        return np.array([self.max_step, self.max_lateral, self.max_yaw])

    def step(self, pose: AgentPose, action: np.ndarray) -> AgentPose:
        """The next state after `action` [..., 3] in [-1, 1] (clipped); speed = forward displacement / dt."""
        d = np.clip(np.asarray(action, np.float64), -1.0, 1.0) * self._scale
        c, s = np.cos(pose.heading), np.sin(pose.heading)
        return AgentPose(pose.x + c * d[..., 0] - s * d[..., 1], pose.y + s * d[..., 0] + c * d[..., 1],
                         wrap_angle(pose.heading + d[..., 2]), np.hypot(d[..., 0], d[..., 1])
                         * np.where(d[..., 0] < 0, -1.0, 1.0) / self.dt)

    def inverse(self, pose: AgentPose, next_pose: AgentPose) -> np.ndarray:
        """The action [..., 3] (unclipped, normalised) taking `pose` to `next_pose`."""
        dx, dy = next_pose.x - pose.x, next_pose.y - pose.y
        c, s = np.cos(pose.heading), np.sin(pose.heading)
        d = np.stack([dx * c + dy * s, -dx * s + dy * c, wrap_angle(next_pose.heading - pose.heading)], -1)
        return d / self._scale

    def track(self, pose: AgentPose, target1: np.ndarray, target2: np.ndarray,
              target_heading: np.ndarray | None = None, steps1: np.ndarray | int = 1) -> np.ndarray:
        """Expert action [..., 3] in [-1, 1]: toward `target1`, `steps1` steps ahead (exact within the limits)."""
        heading = pose.heading if target_heading is None else target_heading
        frac = 1.0 / np.maximum(steps1, 1)
        goal = pose.xy + frac[..., None] * (target1 - pose.xy) if np.ndim(frac) else pose.xy + frac * (
            target1 - pose.xy)
        dyaw = wrap_angle(heading - pose.heading) * frac
        nxt = AgentPose(goal[..., 0], goal[..., 1], pose.heading + dyaw, pose.speed)
        del target2
        return np.clip(self.inverse(pose, nxt), -1.0, 1.0)


Dynamics = BicycleModel | DeltaModel


def pure_pursuit_curvature(xy: np.ndarray, heading: np.ndarray, target: np.ndarray, min_distance: float
                           ) -> np.ndarray:
    """Curvature [...] of the circle from pose (xy [...,2], heading [...]) through `target [...,2]`: 2 x its lateral
    offset / its squared distance (the distance floored at `min_distance`): pure pursuit's steering law."""
    d = target - xy
    c, s = np.cos(heading), np.sin(heading)
    lateral = -d[..., 0] * s + d[..., 1] * c
    return 2.0 * lateral / np.maximum(np.hypot(d[..., 0], d[..., 1]), min_distance) ** 2


def make_dynamics(name: str | Dynamics, dt: float = 0.1) -> Dynamics:
    """A dynamics model by name (`bicycle`, `delta`) or an instance passed through."""
    if isinstance(name, BicycleModel | DeltaModel):
        return name
    if name == "bicycle":
        return BicycleModel(dt=dt)
    if name == "delta":
        return DeltaModel(dt=dt)
    raise ValueError(f"unknown dynamics {name!r}; use 'bicycle' or 'delta'")


def valid_index(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For `valid [..., T]`: the first valid step at or after each step ([..., T], T where none) and the last
    valid step ([...], 0 if never valid); fixed per log, so callers stepping many times compute it once."""
    t = valid.shape[-1]
    later = np.where(valid, np.arange(t), t)
    first_at_or_after = np.flip(np.minimum.accumulate(np.flip(later, -1), -1), -1)
    last_valid = np.where(valid.any(-1), t - 1 - np.argmax(np.flip(valid, -1), -1), 0)
    return first_at_or_after, last_valid


def next_valid_indices(valid: np.ndarray, step: int | np.ndarray,
                       index: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Indices [...] of the logged steps one and two after `step` (the next valid ones; the last valid if none).

    `valid [..., T]`; a track with no valid step after `step` gets its last valid step (0 if never valid).
    `index`: `valid_index(valid)` when the caller has it.
    """
    t = valid.shape[-1]
    step = np.broadcast_to(np.asarray(step), valid.shape[:-1])
    first_at_or_after, last_valid = valid_index(valid) if index is None else index

    def pick(offset: int) -> np.ndarray:
        k = np.minimum(step + offset, t - 1)
        j = gather(first_at_or_after, k[..., None], -1)[..., 0]
        return np.where(j >= t, last_valid, j)

    return pick(1), pick(2)


def expert_action(
    model: Dynamics, pose: AgentPose, xy: np.ndarray, heading: np.ndarray, valid: np.ndarray, step: int | np.ndarray,
    min_lookahead: float = 3.0, max_lookahead_steps: int = 10, index: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """The expert action [..., A] from `pose` toward logged tracks `xy [..., T, 2]`, `heading/valid [..., T]`.

    The bicycle steers toward the first logged point at least `min_lookahead` metres away (within
    `max_lookahead_steps`): pure pursuit of a point only a step or two ahead oscillates at low speed.
    `index`: `valid_index(valid)` when the caller has it (saves recomputing it per step).
    """
    first_at_or_after, last_valid = valid_index(valid) if index is None else index
    step = np.asarray(step)
    if isinstance(model, DeltaModel):
        j1, j2 = next_valid_indices(valid, step, (first_at_or_after, last_valid))
        step = np.broadcast_to(step, j1.shape)
        target1 = gather(xy, j1[..., None, None], -2)[..., 0, :]
        target2 = gather(xy, j2[..., None, None], -2)[..., 0, :]
        h1 = gather(heading, j1[..., None], -1)[..., 0]
        return model.track(pose, target1, target2, h1, np.maximum(j1 - step, 1))
    lead = np.broadcast_shapes(pose.x.shape, pose.y.shape, pose.heading.shape, pose.speed.shape, xy.shape[:-2],
                               valid.shape[:-1], step.shape)
    flat = [_flat(v, lead, extra) for v, extra in ((pose.x, 0), (pose.y, 0), (pose.heading, 0), (pose.speed, 0),
                                                    (xy, 2), (first_at_or_after, 1), (last_valid, 0), (step, 0))]
    out = np.empty((flat[0].shape[0], 2))
    x, y, heading, speed, log_xy, first, last, steps = flat
    _bicycle_expert(FlatPoses(x, y, heading, speed), log_xy, (first, last), steps, model.limits,
                    (float(min_lookahead), max(max_lookahead_steps, 2)), out)
    return out.reshape(lead + (2,))


class PoseArrays(NamedTuple):
    """Agents' xy [B,A,2], heading [B,A] and signed speed [B,A] (an engine's controlled agents): the batch
    kernels' pose argument."""

    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray


@njit(cache=True, inline="always")
def _bicycle_next(x: float, y: float, heading: float, v: float, action0: float, action1: float,
                  limits: BicycleLimits) -> tuple[float, float, float, float]:
    """BicycleModel.step of one agent: its next x, y, heading, speed."""
    dt, max_accel, max_curvature, max_speed = limits
    dt2 = dt * dt
    accel = clip_float(action0, -1.0, 1.0) * max_accel
    curvature = clip_float(action1, -1.0, 1.0) * max_curvature
    new_speed = clip_float(v + accel * dt, -max_speed, max_speed)
    accel = (new_speed - v) / dt
    dist = v * dt + 0.5 * accel * dt2
    dyaw = curvature * dist
    mid = heading + 0.5 * dyaw
    return x + dist * math.cos(mid), y + dist * math.sin(mid), wrap_angle_value(heading + dyaw), new_speed


@njit(cache=True)
def _bicycle_step(pose: FlatPoses, action0: np.ndarray, action1: np.ndarray, limits: BicycleLimits,
                  out: np.ndarray) -> None:
    """BicycleModel.step of M agents (flat [M] arrays) into out [4,M] = x, y, heading, speed."""
    x, y, heading, speed = pose
    for m in range(x.shape[0]):
        out[0, m], out[1, m], out[2, m], out[3, m] = _bicycle_next(x[m], y[m], heading[m], speed[m], action0[m],
                                                                   action1[m], limits)


@njit(cache=True)
def bicycle_step_rows(pose: PoseArrays, actions: np.ndarray, limits: BicycleLimits, out: PoseArrays) -> None:
    """BicycleModel.step of [B,A] agents (actions [B,A,2]) written into `out`'s arrays: what `step` returns,
    without its broadcasting and flattening (the engine's per-step call)."""
    xy, heading, speed = pose
    out_xy, out_heading, out_speed = out
    for b in range(xy.shape[0]):
        for a in range(xy.shape[1]):
            out_xy[b, a, 0], out_xy[b, a, 1], out_heading[b, a], out_speed[b, a] = _bicycle_next(
                xy[b, a, 0], xy[b, a, 1], heading[b, a], speed[b, a], actions[b, a, 0], actions[b, a, 1], limits)


def _flat(v: np.ndarray, lead: tuple[int, ...], extra: int) -> np.ndarray:
    """v [..., *tail] (its last `extra` axes) broadcast to lead + tail, flattened to [M, *tail]."""
    tail = v.shape[v.ndim - extra:]
    if v.shape != lead + tail:
        v = np.broadcast_to(v, lead + tail)
    return v.reshape((-1,) + tail)


@njit(cache=True)
def _bicycle_track(x: float, y: float, heading: float, speed: float, target: tuple[float, float, int],
                   aim: tuple[float, float], limits: BicycleLimits) -> tuple[float, float]:
    """BicycleModel.track of one agent toward `target` (x, y, steps ahead) aiming at `aim` (x, y): (acceleration,
    curvature) normalised and clipped to [-1, 1]."""
    t2x, t2y, steps2 = target
    aim_x, aim_y = aim
    dt, max_accel, max_curvature, _ = limits
    ax, ay = aim_x - x, aim_y - y
    aim_dist = math.hypot(ax, ay)
    dx, dy = t2x - x, t2y - y
    dist = math.hypot(dx, dy)
    c, s = math.cos(heading), math.sin(heading)
    along = dx * c + dy * s
    # Reverse only when the target lies behind and we are not clearly moving forward.
    backwards = along < 0 and speed < 0.5
    signed = -dist if backwards else (along if along < 0 else dist)
    n = max(steps2, 1)
    q = n * dt
    accel = 2.0 * (signed - n * speed * dt) / (q * q)
    aim_lateral = -ax * s + ay * c
    safe = aim_dist if aim_dist > _EPS else 1.0
    # sin(alpha) of the aim direction relative to the travel direction.
    sin_alpha = (-aim_lateral if backwards else aim_lateral) / safe
    curvature = (2.0 * sin_alpha / safe if aim_dist > 0.05 else 0.0) * (-1.0 if backwards else 1.0)
    return min(max(accel / max_accel, -1.0), 1.0), min(max(curvature / max_curvature, -1.0), 1.0)


@njit(cache=True)
def _bicycle_track_all(pose: FlatPoses, targets: FlatTargets, limits: BicycleLimits, out: np.ndarray) -> None:
    """_bicycle_track of M agents (flat [M] arrays) into out [M,2]."""
    x, y, heading, speed = pose
    t2x, t2y, steps2, aim_x, aim_y = targets
    for m in range(x.shape[0]):
        out[m, 0], out[m, 1] = _bicycle_track(x[m], y[m], heading[m], speed[m], (t2x[m], t2y[m], steps2[m]),
                                              (aim_x[m], aim_y[m]), limits)


@njit(cache=True)
def _bicycle_expert(pose: FlatPoses, xy: np.ndarray, index: tuple[np.ndarray, np.ndarray], step: np.ndarray,
                    limits: BicycleLimits, lookahead: tuple[float, int], out: np.ndarray) -> None:
    """expert_action's bicycle loop over M agents (flat [M] poses, logs [M,T,...]): the next valid logged
    steps 1..lookahead_steps ahead (the last valid one past the log's end, then the two-step target past that),
    the first of them at least min_lookahead away as the aim, then BicycleModel.track. `index`: valid_index's
    (first_at_or_after [M,T], last_valid [M]); `lookahead`: (min_lookahead metres, lookahead_steps)."""
    x, y, heading, speed = pose
    first_at_or_after, last_valid = index
    for m in range(x.shape[0]):
        out[m, 0], out[m, 1] = _expert_one(x[m], y[m], heading[m], speed[m], xy[m], first_at_or_after[m],
                                           (last_valid[m], step[m]), limits, lookahead)


@njit(cache=True, inline="always")
def _expert_one(x: float, y: float, heading: float, speed: float, xy: np.ndarray, first_at_or_after: np.ndarray,
                clock: tuple[int, int], limits: BicycleLimits, lookahead: tuple[float, int]) -> tuple[float, float]:
    """_bicycle_expert of one agent (its log xy [T,2], valid_index's first_at_or_after [T]; clock: its last valid
    step and the step now)."""
    last_valid, step = clock
    min_lookahead, lookahead_steps = lookahead
    t = xy.shape[0]
    j2 = first_at_or_after[min(step + 2, t - 1)]
    if j2 >= t:
        j2 = last_valid
    pick = j2
    for k in range(2, lookahead_steps + 1):
        j = first_at_or_after[min(step + k, t - 1)]
        if j >= t:
            j = j2
        pick = j
        if math.hypot(xy[j, 0] - x, xy[j, 1] - y) >= min_lookahead:
            break
    return _bicycle_track(x, y, heading, speed, (xy[j2, 0], xy[j2, 1], max(j2 - step, 1)), (xy[pick, 0], xy[pick, 1]),
                          limits)


@njit(cache=True)
def bicycle_expert_rows(pose: PoseArrays, log_xy: np.ndarray, index: tuple[np.ndarray, np.ndarray], step: np.ndarray,
                        active: np.ndarray, limits: BicycleLimits, lookahead: tuple[float, int], out: np.ndarray
                        ) -> None:
    """expert_action (bicycle) of [B,A] agents at each scene's step [B] (logs [B,A,T,2], index: valid_index's
    [B,A,T] and [B,A]) as float32 out [B,A,2], zero where not `active`: the engine's per-step call."""
    xy, heading, speed = pose
    first_at_or_after, last_valid = index
    for b in range(xy.shape[0]):
        for a in range(xy.shape[1]):
            if not active[b, a]:
                out[b, a, 0] = out[b, a, 1] = 0.0
                continue
            a0, a1 = _expert_one(xy[b, a, 0], xy[b, a, 1], heading[b, a], speed[b, a], log_xy[b, a],
                                 first_at_or_after[b, a], (last_valid[b, a], step[b]), limits, lookahead)
            out[b, a, 0], out[b, a, 1] = a0, a1


def expert_actions(
    model: Dynamics, xy: np.ndarray, heading: np.ndarray, velocity: np.ndarray, valid: np.ndarray, start: int
) -> tuple[np.ndarray, np.ndarray]:
    """Expert actions [..., T-1-start, A] for logged tracks [..., T] and the positions [..., T-start, 2] they yield.

    The actions are computed in closed loop: each from the state the previous ones reached, so
    replaying them with `model.step` reproduces the returned positions exactly (and the log up to
    the dynamics' limits). Vectorised over the leading axes; the loop runs over time only.
    """
    t = xy.shape[-2]
    pose = pose_from_log(xy[..., start, :], heading[..., start], velocity[..., start, :])
    actions, positions = [], [pose.xy]
    for k in range(start, t - 1):
        action = expert_action(model, pose, xy, heading, valid, k)
        pose = model.step(pose, action)
        actions.append(action)
        positions.append(pose.xy)
    width = len(model.action_names)
    acts = np.stack(actions, -2) if actions else np.zeros(xy.shape[:-2] + (0, width))
    return acts, np.stack(positions, -2)


# The kernels above inline clip_float / wrap_angle_value from mpp_env.sim.arrays: re-key their cache on its source too.
key_cache_on_sources(globals(), "mpp_env.sim.arrays")
