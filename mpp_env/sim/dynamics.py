"""Vehicle dynamics over batched numpy arrays: an invertible kinematic bicycle and a delta model.

Both act on `AgentPose` arrays (x, y, heading, signed speed, any leading shape) with actions in
[-1, 1] scaled to physical limits. Each model has `step` (forward), `inverse` (the exact action
between two states that `step` produced) and `track` (the expert action: the bounded action that
drives a state back onto a logged trajectory; rolled out in closed loop by `expert_actions`, it
reproduces the log up to the limits, which is what behaviour cloning needs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpp_env.data.scenario import wrap_angle
from mpp_env.sim.arrays import gather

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

    def step(self, pose: AgentPose, action: np.ndarray) -> AgentPose:
        """The next state after `action` [..., 2] in [-1, 1] (clipped)."""
        action = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        accel = action[..., 0] * self.max_accel
        curvature = action[..., 1] * self.max_curvature
        new_speed = np.clip(pose.speed + accel * self.dt, -self.max_speed, self.max_speed)
        accel = (new_speed - pose.speed) / self.dt
        dist = pose.speed * self.dt + 0.5 * accel * self.dt**2
        dyaw = curvature * dist
        mid = pose.heading + 0.5 * dyaw
        return AgentPose(pose.x + dist * np.cos(mid), pose.y + dist * np.sin(mid),
                         wrap_angle(pose.heading + dyaw), new_speed)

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
        ax, ay = aim[..., 0] - pose.x, aim[..., 1] - pose.y
        aim_dist = np.hypot(ax, ay)
        dx, dy = target2[..., 0] - pose.x, target2[..., 1] - pose.y
        dist = np.hypot(dx, dy)
        c, s = np.cos(pose.heading), np.sin(pose.heading)
        along = dx * c + dy * s
        # Reverse only when the target lies behind and we are not clearly moving forward.
        backwards = (along < 0) & (pose.speed < 0.5)
        signed = np.where(backwards, -dist, np.where(along < 0, along, dist))
        n = np.maximum(steps2, 1)
        accel = 2.0 * (signed - n * pose.speed * self.dt) / (n * self.dt) ** 2
        aim_lateral = -ax * s + ay * c
        safe = np.where(aim_dist > _EPS, aim_dist, 1.0)
        # sin(alpha) of the aim direction relative to the travel direction.
        sin_alpha = np.where(backwards, -aim_lateral, aim_lateral) / safe
        curvature = np.where(aim_dist > 0.05, 2.0 * sin_alpha / safe, 0.0) * np.where(backwards, -1.0, 1.0)
        del target1  # the two-step law only needs the farther target
        return np.clip(np.stack([accel / self.max_accel, curvature / self.max_curvature], -1), -1.0, 1.0)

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
    t = xy.shape[-2]
    step = np.asarray(step)
    if isinstance(model, DeltaModel):
        j1, j2 = next_valid_indices(valid, step, (first_at_or_after, last_valid))
        step = np.broadcast_to(step, j1.shape)
        target1 = gather(xy, j1[..., None, None], -2)[..., 0, :]
        target2 = gather(xy, j2[..., None, None], -2)[..., 0, :]
        h1 = gather(heading, j1[..., None], -1)[..., 0]
        return model.track(pose, target1, target2, h1, np.maximum(j1 - step, 1))
    # The next valid logged steps 1, 2, ..., max_lookahead_steps ahead (the last valid one past the log's end,
    # then the two-step target past that), as next_valid_indices picks the first two.
    ks = np.minimum(step[..., None] + np.arange(1, max(max_lookahead_steps, 2) + 1), t - 1)
    js = gather(first_at_or_after, np.broadcast_to(ks, first_at_or_after.shape[:-1] + ks.shape[-1:]), -1)
    j2 = np.where(js[..., 1] >= t, last_valid, js[..., 1])
    js = np.where(js >= t, j2[..., None], js)
    pts = gather(xy, js[..., None], -2)  # [..., L, 2]
    target1, target2, ahead = pts[..., 0, :], pts[..., 1, :], pts[..., 1:, :]
    far = np.hypot(ahead[..., 0] - pose.x[..., None], ahead[..., 1] - pose.y[..., None]) >= min_lookahead
    pick = np.where(far.any(-1), np.argmax(far, -1), far.shape[-1] - 1)
    aim = gather(ahead, pick[..., None, None], -2)[..., 0, :]
    step = np.broadcast_to(step, j2.shape)
    return model.track(pose, target1, target2, np.maximum(j2 - step, 1), aim)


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
