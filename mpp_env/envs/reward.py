"""The reward: its terms, their clips and default weights, and the weighted sum, over the engine's per-step measures.

The engine (kernels.step_measures) measures each controlled agent's step: progress along its logged route, distance
from the logged position, jerk, collision, offroad, first arrival at the goal. This module defines how the measures
become reward terms (clipped, zero for inactive agents and for NaN) and the reward, sum over terms of weight x term.
`reward_terms` and `total_reward` are that definition in numpy; the engine runs the same operations in one kernel
(kernels.reward_rows, tested against them bit for bit):

| term | what it is | clip |
|---|---|---|
| progress | metres gained along the logged route this step | [-10, 10] |
| collision | 1 on a step with an overlap with another agent | |
| offroad | 1 on a step off the drivable area | |
| log_divergence | metres from the logged position | [0, 100] |
| comfort | abs(jerk), m/s^3 | at most 50 |
| goal | 1 on the step the goal is first reached | |
| ttc | 1 on a step without an overlap that would overlap within 1.5 s at constant velocities (below) | |

`ttc` projects every agent on at its current velocity and tests the boxes at TTC_SAMPLES seconds ahead (nuPlan's
time-to-collision test). It is the collision's early warning: a dense cost a self-play policy can learn to brake
from long before the collision ends its episode. Its default weight is 0 (the engine does not compute it then).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = ["DEFAULT_REWARD", "REWARD_TERMS", "TERM_CLIPS", "TTC_SAMPLES", "reward_terms", "total_reward"]

REWARD_TERMS = ("progress", "collision", "offroad", "log_divergence", "comfort", "goal", "ttc")
DEFAULT_REWARD = {
    "progress": 0.1,
    "collision": -5.0,
    "offroad": -2.0,
    "log_divergence": -0.02,
    "comfort": -0.002,
    "goal": 5.0,
    "ttc": 0.0,
}
# Seconds ahead at which the ttc term projects every agent at its current velocity and tests the boxes for overlap.
TTC_SAMPLES = (0.5, 1.0, 1.5)
# (low, high) of the continuous terms.
TERM_CLIPS = {"progress": (-10.0, 10.0), "log_divergence": (0.0, 100.0), "comfort": (-np.inf, 50.0)}


def _clipped(x: np.ndarray, term: str, active: np.ndarray) -> np.ndarray:
    """x clipped to the term's range; 0 for inactive agents and NaN."""
    low, high = TERM_CLIPS[term]
    return np.where(active & ~np.isnan(x), np.minimum(np.maximum(x, low), high), 0.0)


def reward_terms(progress: np.ndarray, collision: np.ndarray, offroad: np.ndarray, log_divergence: np.ndarray,
                 jerk: np.ndarray, goal_first: np.ndarray, active: np.ndarray,
                 near_collision: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The terms [B, A] (float64, in REWARD_TERMS order) of one step's measures [B, A]: progress gained, collision
    and offroad flags, distance from the log, signed jerk, first arrival at the goal, the time-to-collision flag
    (None: not measured, 0); `active` the agents in play."""
    return {
        "progress": _clipped(progress, "progress", active),
        "collision": (collision & active).astype(np.float64),
        "offroad": (offroad & active).astype(np.float64),
        "log_divergence": _clipped(log_divergence, "log_divergence", active),
        "comfort": _clipped(np.abs(jerk), "comfort", active),
        "goal": (goal_first & active).astype(np.float64),
        "ttc": (np.zeros_like(active) if near_collision is None else near_collision & active).astype(np.float64),
    }


def total_reward(terms: Mapping[str, np.ndarray], weights: Mapping[str, float]) -> np.ndarray:
    """Sum over REWARD_TERMS of weight x term (added in that order, float64)."""
    total = None
    for name in REWARD_TERMS:
        part = weights[name] * terms[name]
        total = part if total is None else total + part
    return total
