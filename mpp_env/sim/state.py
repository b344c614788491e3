"""SimState: a batch of B scenes as padded arrays, the simulated trajectories beside the log.

Every array has the scene axis first: `[B, N, T, ...]` for trajectories (N agents padded with
`agent_mask`, T steps padded past each scene's `last_step`). Positions are each scene's local
frame (Scenario.xy). `step[b]` is the last simulated step: columns <= step hold the simulated
history (the log before the episode's start), columns after it are zeros and invalid.
`advance` writes the next column in place (no copy of the history per step, which is what keeps
batched stepping fast) and returns the same object.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from mpp_env.data.enums import ObjectType
from mpp_env.data.scenario import Scenario
from mpp_env.sim.dynamics import pose_from_log

TRAJECTORY_FIELDS = ("xy", "heading", "speed", "valid")
LOG_FIELDS = ("log_xy", "log_heading", "log_speed", "log_valid")
TIME_FIELDS = TRAJECTORY_FIELDS + LOG_FIELDS


@dataclass
class SimState:
    """Simulated and logged trajectories of B scenes; see the module docstring for the layout."""

    xy: np.ndarray  # [B,N,T,2] float64 simulated positions
    heading: np.ndarray  # [B,N,T] float64
    speed: np.ndarray  # [B,N,T] float64 signed speed along the heading
    valid: np.ndarray  # [B,N,T] bool
    log_xy: np.ndarray  # [B,N,T,2] float64
    log_heading: np.ndarray  # [B,N,T]
    log_speed: np.ndarray  # [B,N,T]
    log_valid: np.ndarray  # [B,N,T] bool
    size: np.ndarray  # [B,N,2] length, width (m), from the first valid step
    object_type: np.ndarray  # [B,N] int8
    agent_mask: np.ndarray  # [B,N] bool: a real agent (not padding)
    controlled: np.ndarray  # [B,N] bool: driven by the policy
    simulated: np.ndarray  # [B,N] bool: driven by a sim agent (not replayed)
    step: np.ndarray  # [B] int64 current step
    start_step: np.ndarray  # [B] int64 the episode's first step (the scenario's current_index)
    last_step: np.ndarray  # [B] int64 last logged step (T_b - 1)
    dt: np.ndarray  # [B] float64

    @property
    def batch_size(self) -> int:
        return int(self.xy.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.xy.shape[1])

    @property
    def num_steps(self) -> int:
        return int(self.xy.shape[2])

    @property
    def velocity(self) -> np.ndarray:
        """[B,N,T,2] simulated velocity vectors (speed along the heading)."""
        return np.stack([np.cos(self.heading), np.sin(self.heading)], -1) * self.speed[..., None]

    def at(self, name: str, offset: int = 0) -> np.ndarray:
        """Field `name` ([B,N,T,...]) at each scene's `step + offset` (clipped to [0, T)) -> [B,N,...]."""
        arr = getattr(self, name)
        t = np.minimum(np.maximum(self.step + offset, 0), arr.shape[2] - 1)  # np.clip's wrapper costs more here
        return arr[_scene_index(arr.shape[0]), :, t]

    @property
    def done(self) -> np.ndarray:
        """[B] bool: the scene reached the end of its log."""
        return self.step >= self.last_step


_SCENE_INDEX: dict[int, np.ndarray] = {}


def _scene_index(b: int) -> np.ndarray:
    idx = _SCENE_INDEX.get(b)
    if idx is None:
        idx = _SCENE_INDEX[b] = np.arange(b)
    return idx


def _pad(arr: np.ndarray, n: int, t: int, has_time: bool) -> np.ndarray:
    widths = [(0, n - arr.shape[0])]
    if has_time:
        widths.append((0, t - arr.shape[1]))
    widths += [(0, 0)] * (arr.ndim - len(widths))
    return np.pad(arr, widths)


def _track_size(sc: Scenario) -> np.ndarray:
    """[N,2] length and width at each track's first valid step (a 1 m box when never valid)."""
    first = np.argmax(sc.valid, axis=1)
    size = sc.size[np.arange(sc.num_tracks), first, :2].astype(np.float64)
    return np.where(sc.valid.any(1)[:, None] & (size > 0), size, 1.0)


def single_scene(sc: Scenario, controlled: np.ndarray, simulated: np.ndarray) -> dict[str, np.ndarray]:
    """Unbatched SimState fields of one scenario (history up to current_index filled from the log)."""
    n, t = sc.num_tracks, sc.num_steps
    start = sc.current_index
    log_pose = pose_from_log(sc.xy, sc.heading, sc.velocity)
    hist = np.arange(t) <= start
    log_valid = sc.valid.copy()
    out = {
        "xy": np.where((log_valid & hist)[..., None], sc.xy, 0.0).astype(np.float64),
        "heading": np.where(log_valid & hist, sc.heading, 0.0).astype(np.float64),
        "speed": np.where(log_valid & hist, log_pose.speed, 0.0),
        "valid": log_valid & hist,
        "log_xy": sc.xy.astype(np.float64),
        "log_heading": sc.heading.astype(np.float64),
        "log_speed": log_pose.speed,
        "log_valid": log_valid,
        "size": _track_size(sc),
        "object_type": sc.object_type.copy(),
        "agent_mask": np.ones(n, bool),
        "controlled": np.asarray(controlled, bool).copy(),
        "simulated": np.asarray(simulated, bool).copy(),
        "step": np.int64(start),
        "start_step": np.int64(start),
        "last_step": np.int64(t - 1),
        "dt": np.float64(sc.dt),
    }
    # A controlled agent must exist at the start even where the log has a gap there.
    return out


def remove_late_entrants(scene: dict[str, np.ndarray], start: int) -> None:
    """Make the tracks not valid at step `start` never valid in a single_scene dict (in place): they do not exist in
    the episode, as in GPUDrive and PufferDrive, instead of appearing later and replaying their log."""
    absent = ~scene["log_valid"][:, start]
    scene["log_valid"][absent] = False
    scene["valid"][absent] = False
    scene["simulated"][absent] = False


def stack_scenes(scenes: list[dict[str, np.ndarray]], num_agents: int = 0, num_steps: int = 0) -> SimState:
    """A SimState from single-scene field dicts, padded to the largest N and T (or the given minimum)."""
    n = max([num_agents] + [len(s["agent_mask"]) for s in scenes])
    t = max([num_steps] + [s["valid"].shape[1] for s in scenes])
    kwargs = {}
    for f in fields(SimState):
        vals = [s[f.name] for s in scenes]
        if np.ndim(vals[0]) == 0:
            kwargs[f.name] = np.array(vals)
        else:
            kwargs[f.name] = np.stack([_pad(v, n, t, f.name in TIME_FIELDS) for v in vals])
    return SimState(**kwargs)


def put_scene(state: SimState, b: int, scene: dict[str, np.ndarray]) -> SimState:
    """Write one scene into slot b; returns a re-padded new state when the scene does not fit."""
    n, t = len(scene["agent_mask"]), scene["valid"].shape[1]
    if n > state.num_agents or t > state.num_steps:
        singles = [unstack_scene(state, i) for i in range(state.batch_size)]
        singles[b] = scene
        # Grow with headroom so that a stream of ever larger scenes re-pads the batch only a few times.
        grow_n = max(n, int(1.25 * state.num_agents)) if n > state.num_agents else state.num_agents
        grow_t = max(t, state.num_steps)
        return stack_scenes(singles, grow_n, grow_t)
    for f in fields(SimState):
        arr = getattr(state, f.name)
        val = scene[f.name]
        if arr.ndim == 1:
            arr[b] = val
        else:
            arr[b] = 0
            arr[(b,) + tuple(slice(0, s) for s in np.shape(val))] = val
    return state


def unstack_scene(state: SimState, b: int) -> dict[str, np.ndarray]:
    """Slot b's fields (still padded)."""
    return {f.name: getattr(state, f.name)[b] for f in fields(SimState)}


def advance(
    state: SimState, xy: np.ndarray, heading: np.ndarray, speed: np.ndarray, valid: np.ndarray,
    active: np.ndarray | None = None,
) -> SimState:
    """Write the next step's simulated state ([B,N,...]) for every scene and move `step` on by one.

    Scenes not `active` ([B] bool, default those not done) are left unchanged.
    """
    active = ~state.done if active is None else active & ~state.done
    b = np.nonzero(active)[0]
    t = state.step[b] + 1
    state.xy[b, :, t] = xy[b]
    state.heading[b, :, t] = heading[b]
    state.speed[b, :, t] = speed[b]
    state.valid[b, :, t] = valid[b] & state.agent_mask[b]
    state.step[b] = t
    return state


def is_vehicle(state: SimState) -> np.ndarray:
    """[B,N] bool: vehicle agents."""
    return state.object_type == int(ObjectType.VEHICLE)
