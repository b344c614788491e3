"""Scene tags for the benchmark's strata: is a scene `interactive` for its controlled vehicle (the sdc)?

A scene is interactive when some neighbour within NEIGHBOUR_RADIUS (30 m) of the sdc at current_index
1. departs from its constant-velocity extrapolation: its logged position DEVIATION_HORIZON (3 s) later
   (or at its last valid step before that, when its track ends earlier) lies more than
   DEVIATION_THRESHOLD (2 m) from `xy + velocity * t` extrapolated from current_index's logged velocity; or
2. has a time-to-collision with the sdc below TTC_THRESHOLD (3 s) at some logged step from
   current_index to the log's end (both valid). TTC at a step: each vehicle is two discs of radius
   width / 2 centred `length / 2 - width / 2` ahead of and behind its centre along its heading
   (a box's usual two-circle cover; one bounding circle would make every side-by-side pair in adjacent
   lanes collide); both move on at their logged velocities of that step with headings held, and the TTC
   is the first time any disc of one touches a disc of the other (0 when they already overlap, infinite
   when they never close).
Pure numpy over one Scenario: all neighbours and steps at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpp_env.data.scenario import Scenario

NEIGHBOUR_RADIUS = 30.0  # m around the sdc at current_index
DEVIATION_HORIZON = 3.0  # s after current_index
DEVIATION_THRESHOLD = 2.0  # m from the constant-velocity extrapolation
TTC_THRESHOLD = 3.0  # s


@dataclass(frozen=True)
class InteractionTag:
    """A scene's tag and the figures behind it (over the neighbours within the radius)."""

    interactive: bool
    neighbours: int  # valid agents within NEIGHBOUR_RADIUS of the sdc at current_index
    max_cv_deviation: float  # m, the largest departure from constant velocity at the horizon (0 if none)
    min_ttc: float  # s, the smallest time-to-collision with the sdc over the future (inf if none)


def _discs(xy: np.ndarray, heading: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Front and rear disc centres [...,2,2] and radius [...] of boxes at xy [...,2] (size [...,>=2])."""
    length, width = size[..., 0], size[..., 1]
    offset = np.maximum(0.5 * length - 0.5 * width, 0.0)
    d = np.stack([np.cos(heading), np.sin(heading)], -1) * offset[..., None]
    return np.stack([xy + d, xy - d], -2), 0.5 * np.maximum(width, 0.1)


def time_to_collision(p: np.ndarray, w: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """First time >= 0 at which |p + w t| <= radius (0 if already, inf if never), all broadcast ([...,2])."""
    a = (w * w).sum(-1)
    b = 2.0 * (p * w).sum(-1)
    c = (p * p).sum(-1) - radius * radius
    disc = b * b - 4.0 * a * c
    closing = (b < 0) & (disc >= 0) & (a > 1e-12)
    with np.errstate(invalid="ignore", divide="ignore"):
        root = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * np.where(a > 1e-12, a, 1.0))
    return np.where(c <= 0, 0.0, np.where(closing, root, np.inf))


def interaction_tag(sc: Scenario, ego: int | None = None, radius: float = NEIGHBOUR_RADIUS,
                    horizon: float = DEVIATION_HORIZON, deviation: float = DEVIATION_THRESHOLD,
                    ttc: float = TTC_THRESHOLD) -> InteractionTag:
    """The interaction tag of scenario `sc` relative to track `ego` (default the sdc); see the module docstring."""
    e = sc.sdc_index if ego is None else int(ego)
    t0 = sc.current_index
    xy, valid = sc.xy.astype(np.float64), sc.valid
    if not valid[e, t0]:
        return InteractionTag(False, 0, 0.0, float("inf"))
    others = np.arange(sc.num_tracks) != e
    near = others & valid[:, t0] & (np.linalg.norm(xy[:, t0] - xy[e, t0], axis=-1) <= radius)
    nb = np.nonzero(near)[0]
    if nb.size == 0:
        return InteractionTag(False, 0, 0.0, float("inf"))
    # 1. Departure from constant velocity at the horizon (or the last valid step before it).
    t1 = min(t0 + int(round(horizon / sc.dt)), sc.num_steps - 1)
    steps = np.arange(t0 + 1, t1 + 1)
    if steps.size:
        v_nb = valid[nb][:, steps]  # [n,S]
        last = np.where(v_nb.any(1), steps.size - 1 - np.argmax(v_nb[:, ::-1], axis=1), -1)  # [n]
        ts = steps[np.maximum(last, 0)]
        cv = xy[nb, t0] + sc.velocity[nb, t0].astype(np.float64) * ((ts - t0) * sc.dt)[:, None]
        dev = np.where(last >= 0, np.linalg.norm(xy[nb, ts] - cv, axis=-1), 0.0)
    else:
        dev = np.zeros(nb.size)
    # 2. Time-to-collision with the sdc at every future step where both are valid.
    fut = np.arange(t0, sc.num_steps)
    both = valid[nb][:, fut] & valid[e, fut][None]  # [n,F]
    heading, size, vel = sc.heading.astype(np.float64), sc.size.astype(np.float64), sc.velocity.astype(np.float64)
    disc_n, r_n = _discs(xy[nb][:, fut], heading[nb][:, fut], size[nb][:, fut])  # [n,F,2,2], [n,F]
    disc_e, r_e = _discs(xy[e, fut], heading[e, fut], size[e, fut])  # [F,2,2], [F]
    p = disc_n[:, :, :, None] - disc_e[None, :, None]  # [n,F,2(nb disc),2(ego disc),2]
    w = (vel[nb][:, fut] - vel[e, fut][None])[:, :, None, None]  # [n,F,1,1,2]
    t = time_to_collision(p, w, (r_n + r_e[None])[..., None, None]).min((-1, -2))  # [n,F]
    t = np.where(both, t, np.inf)
    max_dev = float(dev.max())
    min_ttc = float(t.min())
    return InteractionTag(bool(max_dev > deviation or min_ttc < ttc), int(nb.size), max_dev, min_ttc)


def is_interactive(sc: Scenario) -> bool:
    """The scene tag with the default thresholds (see the module docstring)."""
    return interaction_tag(sc).interactive
