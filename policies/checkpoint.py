"""Save and load a policy with its config: one torch.save of plain types and tensors, loaded with
`weights_only=True` (no pickled code), rebuilt through `actor_critic_from_config`."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from torchrl.modules import ProbabilisticActor, ValueOperator

from mpp_env.checkpoint_io import load_checkpoint
from policies.factory import PolicyConfig, actor_critic_from_config

# 2: MPPReplay observation version 2 (no logged position in `ego`) and forecasts read per agent row.
CHECKPOINT_VERSION = 2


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


def load_policy(
    path: str | os.PathLike[str], map_location: str | torch.device = "cpu"
) -> tuple[ProbabilisticActor, ValueOperator, dict[str, Any]]:
    """(actor, critic, extra) from `save_policy`'s file; the critic keeps fresh weights if none were saved."""
    path = Path(path)
    payload = load_checkpoint(path, "policy checkpoint", map_location)
    if not isinstance(payload, dict) or payload.get("version") != CHECKPOINT_VERSION or "config" not in payload:
        found = payload.get("version") if isinstance(payload, dict) else None
        old = isinstance(found, int) and found < CHECKPOINT_VERSION
        hint = " (an older observation layout: retrain it)" if old else ""
        raise ValueError(f"{path}: not a policy checkpoint of version {CHECKPOINT_VERSION}, found {found}{hint}")
    actor, critic = actor_critic_from_config(PolicyConfig.from_dict(payload["config"]))
    actor.load_state_dict(payload["actor"])
    if payload.get("critic") is not None:
        critic.load_state_dict(payload["critic"])
    return actor, critic, dict(payload.get("extra") or {})
