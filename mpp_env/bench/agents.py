"""The agents the benchmark drives: specs parsed from the command line, and the controllers they build.

Built-in agents (all drive the bicycle model's normalised (acceleration, curvature) action):
- `expert`: the inverse-dynamics expert action toward the log (`info["expert_action"]`): the reference.
- `constant_velocity`: zero acceleration and zero curvature: keeps its initial speed and heading.
- `idm`: route following on the controlled vehicle's logged path: IDM longitudinal control toward the
  nearest agent ahead on that path, pure pursuit of a point on the path for the curvature.
- `policy` / `policy_blind`: the shipped prediction-aware `set` policy and its prediction-blind twin
  (looked up in SHIPPED_POLICY_DIRS); `NAME=PATH` names any `policies.save_policy` checkpoint.
- `NAME=PATH1,PATH2,...`: a group of checkpoints of one recipe trained with different seeds (training
  seeds); each is evaluated, the report averages over them (see mpp_env.bench.stats).
A controller maps (env, observation, info) of a batched MPPReplay to actions [num_envs, action_dim].
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpp_env.sim.agents import IDMParams, path_position
from mpp_env.sim.dynamics import pure_pursuit_curvature

Controller = Callable[[Any, dict[str, Any], dict[str, Any]], np.ndarray]
BUILTIN = ("expert", "constant_velocity", "idm")
SHIPPED = ("policy", "policy_blind")
DEFAULT_AGENTS = ("expert", "constant_velocity", "idm", "policy", "policy_blind")
RESERVED_NAMES = ("scenes", "paired", "n")  # keys beside the agent names in the report's JSON blocks
REPO_ROOT = Path(__file__).resolve().parents[2]
# Where the shipped policies are looked for, first hit wins: file names per shipped agent, in these folders.
SHIPPED_POLICY_DIRS = (REPO_ROOT / "policies" / "checkpoints", REPO_ROOT / "mpp_env" / "policies" / "checkpoints")
SHIPPED_POLICY_FILES = {
    "policy": ("policy.pt", "set_aware.pt", "aware.pt", "set.pt"),
    "policy_blind": ("policy_blind.pt", "set_blind.pt", "blind.pt"),
}


class CheckpointMissingError(FileNotFoundError):
    """A policy agent's checkpoint does not exist (yet): the agent is reported as missing, never faked."""


@dataclass(frozen=True)
class AgentSpec:
    """One benchmarked agent: its report name, its kind (a built-in name or `policy`) and checkpoint path;
    `group` lists every checkpoint of a training-seed group (`path` is its first), empty for one checkpoint."""

    name: str
    kind: str
    path: Path | None = None
    group: tuple[Path, ...] = ()

    @property
    def training_seeds(self) -> int:
        """How many checkpoints (training seeds) the agent stands for."""
        return max(len(self.group), 1)

    def members(self) -> list[AgentSpec]:
        """One single-checkpoint spec per training seed (the spec itself when it is not a group)."""
        if not self.group:
            return [self]
        return [AgentSpec(self.name, self.kind, p) for p in self.group]


def parse_agent(text: str) -> AgentSpec:
    """`expert`, `constant_velocity`, `idm`, `policy`, `policy_blind`, `NAME=BUILTIN`, `NAME=PATH` or
    `NAME=PATH1,PATH2,...` (a training-seed group; each item a path or a shipped policy name)."""
    name, sep, target = text.partition("=")
    name, target = name.strip(), target.strip()
    if not name or (sep and not target) or any(c in name for c in "[],") or name in RESERVED_NAMES:
        raise ValueError(f"agent spec {text!r}: expected NAME, NAME=BUILTIN, NAME=PATH or NAME=PATH1,PATH2,... "
                         f"(NAME without brackets or commas, not {' or '.join(RESERVED_NAMES)})")
    target = target if sep else name
    if sep and "," in target:
        items = [t.strip() for t in target.split(",") if t.strip()]
        if any(t in BUILTIN for t in items):
            raise ValueError(f"agent spec {text!r}: a training-seed group lists policy checkpoints, not built-ins")
        paths = tuple(shipped_policy_path(t) if t in SHIPPED else Path(t).expanduser() for t in items)
        if len(paths) == 1:
            return AgentSpec(name, "policy", paths[0])
        return AgentSpec(name, "policy", paths[0], paths)
    if target in BUILTIN:
        return AgentSpec(name, target)
    if target in SHIPPED:
        return AgentSpec(name, "policy", shipped_policy_path(target))
    if not sep:
        raise ValueError(f"agent spec {text!r}: unknown agent; use one of {', '.join(BUILTIN + SHIPPED)} "
                         "or NAME=PATH of a policy checkpoint")
    return AgentSpec(name, "policy", Path(target).expanduser())


def shipped_policy_path(which: str) -> Path:
    """The first existing file for shipped policy `which`, or the first candidate (checked when built)."""
    candidates = [d / f for d in SHIPPED_POLICY_DIRS for f in SHIPPED_POLICY_FILES[which]]
    for path in candidates:
        if path.is_file():
            return path
    return candidates[0]


def check_available(spec: AgentSpec) -> None:
    """Raise CheckpointMissingError when a policy agent's checkpoint file (any of a group's) does not exist."""
    for member in spec.members() if spec.group else ():
        check_available(member)
    if spec.kind == "policy" and (spec.path is None or not spec.path.is_file()):
        searched = ""
        if spec.path is not None and spec.path.parent in SHIPPED_POLICY_DIRS:
            which = "policy_blind" if "blind" in spec.path.name else "policy"
            searched = " (searched " + ", ".join(str(d / f) for d in SHIPPED_POLICY_DIRS
                                                 for f in SHIPPED_POLICY_FILES[which]) + ")"
        raise CheckpointMissingError(f"agent {spec.name!r}: policy checkpoint {spec.path} does not exist{searched}")


@dataclass
class LoadedAgent:
    """A built agent: its controller and what its environment must provide (forecasts or not)."""

    spec: AgentSpec
    controller: Controller
    uses_prediction: bool = False
    env_options: dict[str, Any] | None = None


def build_agent(spec: AgentSpec, device: str = "cpu") -> LoadedAgent:
    """The controller of `spec` (of its first checkpoint for a group); policy checkpoints are loaded here
    (CheckpointMissingError if absent, or a shipped one made for another observation layout)."""
    if spec.kind == "expert":
        return LoadedAgent(spec, expert_controller)
    if spec.kind == "constant_velocity":
        return LoadedAgent(spec, constant_velocity_controller)
    if spec.kind == "idm":
        return LoadedAgent(spec, IDMController())
    if spec.kind == "policy":
        check_available(spec)
        from policies import load_inference_actor

        try:
            actor = load_inference_actor(spec.path, map_location=device)
        except ValueError as e:
            if spec.path is not None and spec.path.parent in SHIPPED_POLICY_DIRS:
                # A shipped checkpoint for another observation layout: not available, like a missing one.
                raise CheckpointMissingError(f"agent {spec.name!r}: {e}") from e
            raise
        return LoadedAgent(spec, PolicyController(actor.to(device), device), bool(actor.policy_config.use_prediction),
                           dict(actor.env_options))
    raise ValueError(f"agent {spec.name!r}: unknown kind {spec.kind!r}")


# ---- controllers ------------------------------------------------------------------------------
def expert_controller(env: Any, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
    """The inverse-dynamics expert action (the reference: replays the log up to the dynamics' limits)."""
    return np.asarray(info["expert_action"], np.float32)


def constant_velocity_controller(env: Any, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
    """Zero acceleration and curvature: the initial speed and heading, kept."""
    _require_bicycle(env, "constant_velocity")
    return np.zeros((env.num_envs, env.engine.action_dim), np.float32)


def _require_bicycle(env: Any, name: str) -> Any:
    dyn = env.engine.dynamics
    if getattr(dyn, "action_names", None) != ("acceleration", "curvature"):
        raise ValueError(f"agent {name!r} drives the bicycle model; the env uses {type(dyn).__name__}")
    return dyn


@dataclass
class IDMController:
    """Route following on the logged path: IDM speed toward the nearest agent ahead, pure-pursuit steering.

    The leader is the nearest valid agent within `lane_half_width` of the path ahead (up to
    `params.lookahead` metres, sampled every lookahead / samples) or of the straight line ahead (the
    path ends where the log stops). Free-road speed: the vehicle's highest logged speed; a vehicle
    parked in the log stays parked; it never reverses. Pure pursuit aims at the path point
    `max(min_lookahead, lookahead_time * v)` ahead (3 m, 0.4 s: chosen on training scenes of the default store;
    longer lookaheads cut roundabout corners).
    """

    params: IDMParams = None  # type: ignore[assignment]
    min_lookahead: float = 3.0
    lookahead_time: float = 0.4
    samples: int = 20

    def __post_init__(self) -> None:
        if self.params is None:
            self.params = IDMParams()

    def __call__(self, env: Any, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        from mpp_env.envs.batch import take
        from mpp_env.metrics.closed_loop import route_progress

        dyn = _require_bicycle(env, "idm")
        e, p = env.engine, self.params
        xy, heading, speed = e.ctrl_pose()  # [B,A]
        path = e.controlled_paths  # [B,A,...]: each controlled agent's logged path and desired speed
        s_now = route_progress(xy, path.xy, path.s, path.count)  # [B,A]
        v = np.maximum(speed, 0.0)
        # Lateral: pure pursuit of the path point one lookahead distance ahead.
        look = np.maximum(self.min_lookahead, self.lookahead_time * v)
        target, _ = path_position(path, (s_now + look)[..., None])
        curvature = pure_pursuit_curvature(xy, heading, target[..., 0, :], 1e-3)
        c, s = np.cos(heading), np.sin(heading)
        # Longitudinal: IDM toward the nearest agent on the path ahead.
        spacing = p.lookahead / self.samples
        ahead = spacing * np.arange(1, self.samples + 1)
        sample_xy, _ = path_position(path, s_now[..., None] + ahead)  # [B,A,K,2]
        others, valid, size = e.now("xy"), e.now("valid"), e.state.size
        n = others.shape[1]
        not_self = np.arange(n)[None, None, :] != e.ctrl[..., None]  # [B,A,N]
        near = np.linalg.norm(sample_xy[:, :, :, None] - others[:, None, None], axis=-1)  # [B,A,K,N]
        on_path = (near < p.lane_half_width) & (valid[:, None, None] & not_self[:, :, None])
        first_k = np.where(on_path.any(2), np.argmax(on_path, 2), -1)  # [B,A,N] first sample it occupies
        own_len = take(size, e.ctrl)[..., 0]
        half_lengths = 0.5 * (own_len[..., None] + size[:, None, :, 0])
        gap = np.where(first_k >= 0, (first_k + 1) * spacing - half_lengths, np.inf)
        # Also whatever is straight ahead in the lane's width: the logged path can end (a stop) short of it.
        rel = others[:, None] - xy[:, :, None]  # [B,A,N,2]
        fwd = rel[..., 0] * c[..., None] + rel[..., 1] * s[..., None]
        side = -rel[..., 0] * s[..., None] + rel[..., 1] * c[..., None]
        in_front = (fwd > 0) & (fwd < p.lookahead) & (np.abs(side) < p.lane_half_width) & valid[:, None] & not_self
        gap = np.minimum(gap, np.where(in_front, fwd - half_lengths, np.inf))
        leader = np.argmin(gap, -1)  # [B,A]
        lead_gap = np.take_along_axis(gap, leader[..., None], -1)[..., 0]
        lead_speed = np.abs(take(e.now("speed"), leader))
        v0 = np.maximum(path.desired_speed, 0.5)
        s_star = p.min_gap + v * p.headway + v * (v - lead_speed) / (2 * np.sqrt(p.max_accel * p.comfortable_decel))
        has_leader = np.isfinite(lead_gap)
        interact = np.where(has_leader, (np.maximum(s_star, 0.0) / np.maximum(np.where(has_leader, lead_gap, 1.0),
                                                                             0.1)) ** 2, 0.0)
        accel = p.max_accel * (1.0 - (v / v0) ** p.delta - interact)
        # A vehicle parked in the log (route under half a metre, as the progress metric judges) stays parked.
        route_total = np.take_along_axis(path.s, np.maximum(path.count - 1, 0)[..., None], -1)[..., 0]
        parked = (route_total < 0.5) | (path.desired_speed < 0.5)
        stop = -speed / dyn.dt  # the acceleration that brings the (signed) speed to zero in one step
        accel = np.where(parked, stop, np.maximum(accel, stop))  # stop, never reverse
        curvature = np.where(parked, 0.0, curvature)
        action = np.stack([accel / dyn.max_accel, curvature / dyn.max_curvature], -1)
        action = np.where(e.active[..., None], np.clip(action, -1.0, 1.0), 0.0)
        return action[:, 0].astype(np.float32)


class PolicyController:
    """A policy checkpoint's deterministic action (tanh of the mean) on the env's observation, through
    `policies.InferenceActor`: the TorchRL actor's action under `deterministic()`, bit for bit
    (tests/test_policies_inference.py), without TensorDict's per-call cost (~1.1-1.8 ms a step at 20 scenes)."""

    def __init__(self, actor: Any, device: str = "cpu"):
        self.actor, self.device = actor, device

    def __call__(self, env: Any, obs: dict[str, Any], info: dict[str, Any]) -> np.ndarray:
        import torch

        def convert(value: Any) -> Any:
            if isinstance(value, dict):
                return {k: convert(v) for k, v in value.items()}
            t = torch.as_tensor(np.asarray(value))
            return (t.to(torch.float32) if t.dtype == torch.float64 else t).to(self.device)

        with torch.inference_mode():
            return self.actor(convert(obs)).cpu().numpy().astype(np.float32)
