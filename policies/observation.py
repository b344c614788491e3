"""The shape of an MPPReplay observation as policies see it: leaf keys (nested as TorchRL nests them) and
their per-sample feature shapes, read from a gymnasium Dict space or a TorchRL Composite spec.

A layout is plain data (JSON round-trip) so that a checkpoint can rebuild its policy without the env.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import torch

Key = tuple[str, ...]
PREDICTION = "prediction"
# The top-level parts of an MPPReplay observation; other keys of a TorchRL spec (info read into the tensordict,
# episode metrics, ...) are not observations and policies must not read them.
OBSERVATION_PARTS = ("ego", "agents", "agents_mask", "road", "road_mask", "route", "traffic_lights", PREDICTION)


def _key_str(key: Key) -> str:
    return "/".join(key)


@dataclass(frozen=True)
class ObservationLayout:
    """Leaf observation keys -> feature shape (without batch dims), in a fixed (sorted) order."""

    shapes: tuple[tuple[Key, tuple[int, ...]], ...]

    def __post_init__(self) -> None:
        ordered = tuple(sorted(((tuple(k), tuple(int(d) for d in s)) for k, s in self.shapes), key=lambda kv: kv[0]))
        object.__setattr__(self, "shapes", ordered)

    # ---- construction ---------------------------------------------------------------------
    @classmethod
    def from_shapes(cls, shapes: Mapping[Any, Any]) -> ObservationLayout:
        """From {key or "a/b" string: shape}."""
        items = []
        for key, shape in shapes.items():
            key = tuple(key.split("/")) if isinstance(key, str) else tuple(key)
            items.append((key, tuple(shape)))
        return cls(tuple(items))

    @classmethod
    def from_space(cls, space: Any) -> ObservationLayout:
        """From a gymnasium Dict observation space (Box, MultiBinary, MultiDiscrete, Discrete leaves)."""
        from gymnasium import spaces

        items: list[tuple[Key, tuple[int, ...]]] = []

        def walk(sp: Any, prefix: Key) -> None:
            if isinstance(sp, spaces.Dict):
                for name, sub in sp.spaces.items():
                    walk(sub, prefix + (name,))
            elif isinstance(sp, spaces.Discrete):
                items.append((prefix, ()))
            elif isinstance(sp, spaces.Box | spaces.MultiBinary | spaces.MultiDiscrete):
                items.append((prefix, tuple(sp.shape)))
            else:
                raise TypeError(f"observation space at {_key_str(prefix) or '<root>'}: unsupported space {sp!r}")

        if not isinstance(space, spaces.Dict):
            raise TypeError(f"observation space must be a gymnasium Dict, got {type(space).__name__}")
        walk(space, ())
        return cls(tuple(items))

    @classmethod
    def from_spec(cls, spec: Any, parts: tuple[str, ...] = OBSERVATION_PARTS) -> ObservationLayout:
        """From a TorchRL Composite observation spec (batched or not: the spec's own batch dims are dropped).

        Only the keys under `parts` are kept (MPPReplay's observation parts by default).
        """
        batch_dims = len(spec.shape)
        items = []
        for key in spec.keys(include_nested=True, leaves_only=True):
            key = (key,) if isinstance(key, str) else tuple(key)
            if key[0] not in parts:
                continue
            items.append((key, tuple(spec[key].shape[batch_dims:])))
        if not items:
            raise ValueError("observation spec has no leaf keys")
        return cls(tuple(items))

    @classmethod
    def from_any(cls, obj: Any) -> ObservationLayout:
        """A layout, a gymnasium Dict space, a TorchRL spec or {key: shape}."""
        from gymnasium import spaces

        if isinstance(obj, ObservationLayout):
            return obj
        if isinstance(obj, spaces.Space):
            return cls.from_space(obj)
        if hasattr(obj, "keys") and hasattr(obj, "shape") and hasattr(obj, "is_in"):  # TorchRL Composite
            return cls.from_spec(obj)
        if isinstance(obj, Mapping):
            return cls.from_shapes(obj)
        return cls.from_space(obj)

    # ---- access ---------------------------------------------------------------------------
    @property
    def keys(self) -> list[Key]:
        return [k for k, _ in self.shapes]

    def __contains__(self, key: Any) -> bool:
        key = (key,) if isinstance(key, str) else tuple(key)
        return any(k == key for k, _ in self.shapes)

    def __iter__(self) -> Iterator[tuple[Key, tuple[int, ...]]]:
        return iter(self.shapes)

    def shape(self, key: Any) -> tuple[int, ...]:
        key = (key,) if isinstance(key, str) else tuple(key)
        for k, s in self.shapes:
            if k == key:
                return s
        raise KeyError(f"observation has no key {_key_str(key)!r}; it has {[_key_str(k) for k in self.keys]}")

    @property
    def has_prediction(self) -> bool:
        return any(k[0] == PREDICTION for k in self.keys)

    def without_prediction(self) -> ObservationLayout:
        """The prediction-blind layout: every `prediction/*` key removed."""
        return ObservationLayout(tuple((k, s) for k, s in self.shapes if k[0] != PREDICTION))

    def num_features(self, key: Any) -> int:
        n = 1
        for d in self.shape(key):
            n *= d
        return n

    def to_dict(self) -> dict[str, list[int]]:
        return {_key_str(k): list(s) for k, s in self.shapes}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ObservationLayout:
        return cls.from_shapes(d)


def nested_key(key: Key) -> str | tuple[str, ...]:
    """The TensorDict key of a layout key: a string at the top level, a tuple when nested."""
    return key[0] if len(key) == 1 else key


def leading_shape(tensor: torch.Tensor, feature_shape: tuple[int, ...]) -> torch.Size:
    """The batch dims of `tensor` whose trailing dims are `feature_shape`."""
    nd = len(feature_shape)
    if tuple(tensor.shape[tensor.ndim - nd :]) != tuple(feature_shape) or tensor.ndim < nd:
        raise ValueError(f"observation tensor of shape {tuple(tensor.shape)} does not end in {tuple(feature_shape)}")
    return tensor.shape[: tensor.ndim - nd]


def symlog(x: torch.Tensor) -> torch.Tensor:
    """sign(x) log(1 + |x|): squashes metres and m/s of any magnitude into a range MLPs train well on."""
    if x.requires_grad:
        return torch.sign(x) * torch.log1p(x.abs())
    return x.abs().log1p_().copysign_(x)  # the same values in one buffer: the update's largest elementwise cost
