"""Plausible box sizes: one rule for every reader's output, each fix reported as a warning.

The rule, applied to every valid step of every track (`formats.read_items` calls it once per scenario):
  1. a vehicle or cyclist whose width exceeds its length, both finite and positive, has the two
     swapped: a box's length runs along its heading (a nuScenes ego stored as 1.73 m long and
     4.08 m wide "collides" with a pedestrian 2.4 m beside it);
  2. then a dimension that is not finite, not positive, or outside its type's range
     (SIZE_RANGES, metres) is unknown and becomes its type's default (DEFAULT_SIZES).
Each step is fixed from its own values only, so no fix carries information from later steps.
Invalid steps are left as they are (zeros).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpp_env.data.enums import ObjectType
from mpp_env.data.scenario import Scenario

DIMENSIONS = ("length", "width", "height")
# (length, width, height) per ObjectType, in metres.
DEFAULT_SIZES: dict[ObjectType, tuple[float, float, float]] = {
    ObjectType.UNSET: (1.0, 1.0, 1.0),
    ObjectType.VEHICLE: (4.5, 2.0, 1.6),
    ObjectType.PEDESTRIAN: (0.8, 0.8, 1.7),
    ObjectType.CYCLIST: (2.0, 0.8, 1.7),
    ObjectType.OTHER: (1.0, 1.0, 1.0),
}
# ((low, high) for length, width, height) per ObjectType: beyond these a size is not physical.
SIZE_RANGES: dict[ObjectType, tuple[tuple[float, float], ...]] = {
    ObjectType.UNSET: ((0.05, 50.0), (0.05, 50.0), (0.05, 50.0)),
    ObjectType.VEHICLE: ((0.5, 30.0), (0.3, 5.0), (0.3, 6.0)),
    ObjectType.PEDESTRIAN: ((0.1, 3.0), (0.1, 3.0), (0.3, 3.0)),
    ObjectType.CYCLIST: ((0.3, 5.0), (0.2, 3.0), (0.3, 3.0)),
    ObjectType.OTHER: ((0.05, 50.0), (0.05, 50.0), (0.05, 50.0)),
}
ELONGATED = (ObjectType.VEHICLE, ObjectType.CYCLIST)  # longer than wide by construction

_TYPES = sorted(ObjectType)
_DEFAULT = np.array([DEFAULT_SIZES[t] for t in _TYPES], np.float32)  # [types, 3]
_LOW = np.array([[r[0] for r in SIZE_RANGES[t]] for t in _TYPES], np.float32)
_HIGH = np.array([[r[1] for r in SIZE_RANGES[t]] for t in _TYPES], np.float32)
_ELONGATED = np.isin(np.array(_TYPES), np.array(ELONGATED))


@dataclass(frozen=True)
class SizeFix:
    """One fix: a track's dimension changed at `steps` valid steps, for `reason` (first bad value `was`)."""

    track: int
    track_id: int
    field: str  # "size.length", "size.width", "size.height" or "size.length/width"
    steps: int
    was: float
    reason: str

    def describe(self) -> str:
        return f"track {self.track} (id {self.track_id}): {self.reason} at {self.steps} valid step(s)"


def plausible_sizes(sc: Scenario) -> tuple[Scenario, list[SizeFix]]:
    """`sc` with every implausible size fixed by the module's rule, and the fixes made (empty: unchanged)."""
    size = sc.size.astype(np.float32, copy=True)
    valid = sc.valid
    kind = np.clip(sc.object_type.astype(np.int64), 0, len(_TYPES) - 1)
    fixes: list[SizeFix] = []

    length, width = size[..., 0], size[..., 1]
    usable = np.isfinite(size[..., :2]).all(-1) & (size[..., :2] > 0).all(-1)
    swap = valid & _ELONGATED[kind][:, None] & usable & (width > length)
    if swap.any():
        for i in np.flatnonzero(swap.any(1)):
            t = int(np.argmax(swap[i]))
            fixes.append(_fix(sc, i, "size.length/width", int(swap[i].sum()), float(width[i, t]),
                              f"width {width[i, t]:.2f} m > length {length[i, t]:.2f} m: swapped"))
        size[swap] = size[swap][:, [1, 0, 2]]

    low, high = _LOW[kind][:, None, :], _HIGH[kind][:, None, :]
    with np.errstate(invalid="ignore"):
        checks = (
            ("not finite", ~np.isfinite(size)),
            ("not positive", np.isfinite(size) & (size <= 0)),
            ("below the type's minimum", (size > 0) & (size < low)),
            ("above the type's maximum", np.isfinite(size) & (size > high)),
        )
    default = _DEFAULT[kind]
    replace = np.zeros(size.shape, bool)
    for reason, mask in checks:
        mask = mask & valid[..., None]
        for i, d in np.argwhere(mask.any(1)):
            t = int(np.argmax(mask[i, :, d]))
            bound = f" ({_LOW[kind[i], d]:g}-{_HIGH[kind[i], d]:g} m)" if "type's" in reason else ""
            fixes.append(_fix(sc, i, f"size.{DIMENSIONS[d]}", int(mask[i, :, d].sum()), float(size[i, t, d]),
                              f"{DIMENSIONS[d]} {size[i, t, d]:g} {reason}{bound}: "
                              f"set to the {ObjectType(kind[i]).name.lower()} default {default[i, d]:g} m"))
        replace |= mask
    if not fixes:
        return sc, []
    size = np.where(replace, default[:, None, :], size)
    return sc.replace(size=size), fixes


def _fix(sc: Scenario, track: int, field: str, steps: int, was: float, reason: str) -> SizeFix:
    return SizeFix(int(track), int(sc.track_id[track]), field, steps, was, reason)
