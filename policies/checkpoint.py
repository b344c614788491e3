"""Save and load a policy with its config: one torch.save of plain types and tensors, loaded with
`weights_only=True` (no pickled code), rebuilt through `actor_critic_from_config`."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from mpp_env.checkpoint_io import load_checkpoint
from policies.factory import PolicyConfig, actor_critic_from_config

if TYPE_CHECKING:
    from torchrl.modules import ProbabilisticActor, ValueOperator

# 2: MPPReplay observation version 2 (no logged position in `ego`) and forecasts read per agent row.
CHECKPOINT_VERSION = 2
PREDICTOR_CHECKPOINT_FORMAT = "mpp-predictor-checkpoint"  # mpp_env.predictor.model.CHECKPOINT_FORMAT


class PolicyCheckpointError(ValueError):
    """A file that is not a loadable policy checkpoint; the message names the file and what it holds."""


def _what_it_holds(payload: Any) -> str:
    """A short description of a torch file that is not a policy checkpoint, for the error message."""
    if not isinstance(payload, dict):
        return f"a {type(payload).__name__}"
    if payload.get("format") == PREDICTOR_CHECKPOINT_FORMAT:
        return "a MultiPath++ predictor checkpoint (load it with MultiPathPP.from_pretrained)"
    if "format" in payload:
        return f"a {payload['format']!r} file"
    keys = sorted(str(k) for k in payload)
    return f"a dict with keys {keys[:6]}{' ...' if len(keys) > 6 else ''}"


def serving_env_options(extra: Any) -> dict[str, Any]:
    """The env options that change what a policy observes (the forecast refresh interval), as an env serving it
    should be made: the checkpoint's own `extra["env_options"]` where it records a serving choice (measured against
    its training's), else what its training run set (`extra["config"]`); {} where neither says."""
    if not isinstance(extra, dict):
        return {}
    for source in (extra.get("env_options"), extra.get("config")):
        if isinstance(source, dict) and isinstance(source.get("forecast_every"), int) and source["forecast_every"] >= 1:
            return {"forecast_every": int(source["forecast_every"])}
    return {}


def save_policy(
    path: str | os.PathLike[str],
    actor: ProbabilisticActor,
    critic: ValueOperator | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write actor (and critic) weights, the PolicyConfig and `extra` (plain types: step, metrics, ...)."""
    config = getattr(actor, "policy_config", None)
    if not isinstance(config, PolicyConfig):
        raise ValueError("save_policy: the actor has no policy_config; build it with policies.make_actor_critic")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "version": CHECKPOINT_VERSION,
        "config": config.to_dict(),
        "actor": actor.state_dict(),
        "critic": critic.state_dict() if critic is not None else None,
        "extra": extra or {},
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def read_policy_payload(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """`save_policy`'s payload (version, config, actor and critic weights, extra), checked: FileNotFoundError for a
    missing file, PolicyCheckpointError (naming the file) for one that is not a policy checkpoint of this version."""
    path = Path(path)
    try:
        payload = load_checkpoint(path, "policy checkpoint", map_location)
    except ValueError as e:
        raise PolicyCheckpointError(str(e)) from e
    if not isinstance(payload, dict) or "format" in payload or "config" not in payload or "actor" not in payload:
        raise PolicyCheckpointError(f"{path}: not a policy checkpoint: it holds {_what_it_holds(payload)}")
    found = payload.get("version")
    if found != CHECKPOINT_VERSION:
        old = isinstance(found, int) and found < CHECKPOINT_VERSION
        hint = " (an older observation layout: retrain it)" if old else ""
        raise PolicyCheckpointError(
            f"{path}: not a policy checkpoint of version {CHECKPOINT_VERSION}, found {found}{hint}"
        )
    return payload


def load_policy(
    path: str | os.PathLike[str], map_location: str | torch.device = "cpu"
) -> tuple[ProbabilisticActor, ValueOperator, dict[str, Any]]:
    """(actor, critic, extra) from `save_policy`'s file; the critic keeps fresh weights if none were saved.

    Raises FileNotFoundError for a missing file and PolicyCheckpointError (a ValueError naming the file)
    for anything else that is not a loadable policy checkpoint: unreadable, another kind of checkpoint
    (a predictor's), another version, or a config or weights that do not build the policy.
    """
    path = Path(path)
    payload = read_policy_payload(path, map_location)
    try:
        actor, critic = actor_critic_from_config(PolicyConfig.from_dict(payload["config"]))
        actor.load_state_dict(payload["actor"])
        if payload.get("critic") is not None:
            critic.load_state_dict(payload["critic"])
    except LOAD_ERRORS as e:
        raise weights_error(path, e) from e
    return actor, critic, dict(payload.get("extra") or {})


# What building a policy from a checkpoint's config and weights raises when they do not fit each other.
LOAD_ERRORS = (TypeError, KeyError, ValueError, RuntimeError, AttributeError)


def weights_error(path: str | os.PathLike[str], e: Exception) -> PolicyCheckpointError:
    """The error for a checkpoint whose config or weights do not build the policy, naming the file and why."""
    reason = " ".join(f"{type(e).__name__}: {e}".split())
    return PolicyCheckpointError(f"{path}: a policy checkpoint whose config or weights do not load ({reason})")
