"""The canonical Scenario: one frozen layout of numpy arrays that every reader produces.

Positions are float32 offsets from a float64 `origin` (WOMD coordinates run to thousands of
metres), optionally rotated by `frame_heading`: global = origin + R(frame_heading) @ local.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpp_env.data.enums import NUM_POLYLINE_TYPES, LaneRelation, ObjectType, SignalState


class ScenarioError(ValueError):
    """A Scenario that would poison training; the message names the scenario, field and index."""


# name -> (dtype, shape spec). Shape letters: N tracks, T steps, Q map points, L polylines,
# E lane edges, S signal lanes, P tracks to predict, O objects of interest.
ARRAY_FIELDS: dict[str, tuple[np.dtype, tuple[Any, ...]]] = {
    "origin": (np.dtype(np.float64), (2,)),
    "xy": (np.dtype(np.float32), ("N", "T", 2)),
    "z": (np.dtype(np.float32), ("N", "T")),
    "heading": (np.dtype(np.float32), ("N", "T")),
    "velocity": (np.dtype(np.float32), ("N", "T", 2)),
    "size": (np.dtype(np.float32), ("N", "T", 3)),
    "valid": (np.dtype(bool), ("N", "T")),
    "object_type": (np.dtype(np.int8), ("N",)),
    "track_id": (np.dtype(np.int64), ("N",)),
    "tracks_to_predict": (np.dtype(np.int32), ("P",)),
    "objects_of_interest": (np.dtype(np.int32), ("O",)),
    "points": (np.dtype(np.float32), ("Q", 3)),
    "polyline_start": (np.dtype(np.int32), ("L",)),
    "polyline_length": (np.dtype(np.int32), ("L",)),
    "polyline_type": (np.dtype(np.int8), ("L",)),
    "polyline_id": (np.dtype(np.int64), ("L",)),
    "speed_limit": (np.dtype(np.float32), ("L",)),
    "lane_edges": (np.dtype(np.int32), ("E", 3)),
    "signal_lane": (np.dtype(np.int32), ("S",)),
    "signal_state": (np.dtype(np.int8), ("T", "S")),
    "signal_stop_point": (np.dtype(np.float32), ("S", 3)),
    "signal_valid": (np.dtype(bool), ("T", "S")),
}
SCALAR_FIELDS = ("scenario_id", "source", "dt", "current_index", "sdc_index", "frame_heading")


def _empty(name: str) -> np.ndarray:
    dtype, spec = ARRAY_FIELDS[name]
    return np.zeros(tuple(0 if isinstance(s, str) else s for s in spec), dtype=dtype)


@dataclass(frozen=True)
class Scenario:
    """One logged scene: N tracks over T steps, a map of L typed polylines, signal states.

    Tracks: `xy [N,T,2]`, `z`, `heading [N,T]` (rad), `velocity [N,T,2]` (m/s),
    `size [N,T,3]` (length, width, height), `valid [N,T]`, `object_type [N]` (ObjectType),
    `track_id [N]`. Map: `points [Q,3]` (x, y relative to origin; z), polyline i is
    `points[polyline_start[i]: polyline_start[i] + polyline_length[i]]` of `polyline_type[i]`
    (PolylineType), `speed_limit [L]` m/s (0 = unknown), `lane_edges [E,3]` rows
    (lane a, lane b, LaneRelation) as polyline indices. Signals: `signal_lane [S]` polyline index
    of the controlled lane (-1 when not in the map), `signal_state [T,S]` (SignalState),
    `signal_stop_point [S,3]`, `signal_valid [T,S]`. Invalid entries hold zeros, never sentinels.
    """

    scenario_id: str
    source: str
    dt: float
    current_index: int
    sdc_index: int
    xy: np.ndarray
    z: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray
    size: np.ndarray
    valid: np.ndarray
    object_type: np.ndarray
    track_id: np.ndarray
    tracks_to_predict: np.ndarray
    origin: np.ndarray = field(default_factory=lambda: np.zeros(2, np.float64))
    frame_heading: float = 0.0
    objects_of_interest: np.ndarray = field(default_factory=lambda: _empty("objects_of_interest"))
    points: np.ndarray = field(default_factory=lambda: _empty("points"))
    polyline_start: np.ndarray = field(default_factory=lambda: _empty("polyline_start"))
    polyline_length: np.ndarray = field(default_factory=lambda: _empty("polyline_length"))
    polyline_type: np.ndarray = field(default_factory=lambda: _empty("polyline_type"))
    polyline_id: np.ndarray = field(default_factory=lambda: _empty("polyline_id"))
    speed_limit: np.ndarray = field(default_factory=lambda: _empty("speed_limit"))
    lane_edges: np.ndarray = field(default_factory=lambda: _empty("lane_edges"))
    signal_lane: np.ndarray = field(default_factory=lambda: _empty("signal_lane"))
    signal_state: np.ndarray | None = None
    signal_stop_point: np.ndarray = field(default_factory=lambda: _empty("signal_stop_point"))
    signal_valid: np.ndarray | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # Coerce every array to its canonical dtype once, so consumers never need to.
        for name, (dtype, _) in ARRAY_FIELDS.items():
            value = getattr(self, name)
            if value is None:  # signal arrays default to [T, 0]
                value = np.zeros((np.asarray(self.valid).shape[-1], 0), dtype=dtype)
            arr = np.asarray(value)
            if arr.dtype != dtype:
                arr = arr.astype(dtype)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "current_index", int(self.current_index))
        object.__setattr__(self, "sdc_index", int(self.sdc_index))
        object.__setattr__(self, "frame_heading", float(self.frame_heading))

    # ---- sizes -------------------------------------------------------------------------
    @property
    def num_tracks(self) -> int:
        return int(self.xy.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.xy.shape[1])

    @property
    def num_polylines(self) -> int:
        return int(self.polyline_start.shape[0])

    @property
    def num_map_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_signal_steps(self) -> int:
        """Steps with at least one valid signal state."""
        return int(self.signal_valid.any(axis=1).sum()) if self.signal_valid.size else 0

    def polyline(self, i: int) -> np.ndarray:
        """Points [n, 3] of polyline i."""
        s = int(self.polyline_start[i])
        return self.points[s : s + int(self.polyline_length[i])]

    def replace(self, **changes: Any) -> Scenario:
        return dataclasses.replace(self, **changes)

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array field by name (the store writes exactly these)."""
        return {name: getattr(self, name) for name in ARRAY_FIELDS}

    # ---- validation --------------------------------------------------------------------
    def validate(self) -> Scenario:
        """Raise ScenarioError naming the field and index of the first bad value; return self."""
        sizes: dict[str, int] = {}
        where = f"scenario {self.scenario_id!r}"
        for name, (_, spec) in ARRAY_FIELDS.items():
            arr = getattr(self, name)
            if arr.ndim != len(spec):
                raise ScenarioError(f"{where}: field {name!r} has {arr.ndim} dims, expected {len(spec)} {spec}")
            for axis, (want, got) in enumerate(zip(spec, arr.shape)):
                if isinstance(want, str):
                    if sizes.setdefault(want, got) != got:
                        raise ScenarioError(
                            f"{where}: field {name!r} axis {axis} has size {got}, "
                            f"but {want}={sizes[want]} from the other fields"
                        )
                elif want != got:
                    raise ScenarioError(f"{where}: field {name!r} axis {axis} has size {got}, expected {want}")
            if arr.dtype.kind == "f" and not np.isfinite(arr).all():
                bad = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
                raise ScenarioError(f"{where}: field {name!r} has a non-finite value {arr[bad]} at index {bad}")
        n, t, q, num_l = sizes["N"], sizes["T"], sizes["Q"], sizes["L"]
        if not (self.dt > 0 and np.isfinite(self.dt)):
            raise ScenarioError(f"{where}: field 'dt' must be positive and finite, got {self.dt}")
        if not np.isfinite(self.frame_heading):
            raise ScenarioError(f"{where}: field 'frame_heading' is not finite")
        if not 0 <= self.current_index < t:
            raise ScenarioError(f"{where}: field 'current_index' = {self.current_index} outside [0, {t})")
        if not -1 <= self.sdc_index < n:
            raise ScenarioError(f"{where}: field 'sdc_index' = {self.sdc_index} outside [-1, {n})")
        _check_range(where, "tracks_to_predict", self.tracks_to_predict, 0, n)
        _check_range(where, "objects_of_interest", self.objects_of_interest, 0, n)
        _check_range(where, "object_type", self.object_type, 0, len(ObjectType))
        _check_range(where, "polyline_type", self.polyline_type, 0, NUM_POLYLINE_TYPES)
        _check_range(where, "polyline_start", self.polyline_start, 0, max(q, 1))
        _check_range(where, "polyline_length", self.polyline_length, 1, q + 1)
        ends = self.polyline_start.astype(np.int64) + self.polyline_length
        _check_range(where, "polyline_start + polyline_length", ends, 1, q + 1)
        _check_range(where, "lane_edges[:, :2]", self.lane_edges[:, :2], 0, num_l)
        _check_range(where, "lane_edges[:, 2]", self.lane_edges[:, 2], 0, len(LaneRelation))
        _check_range(where, "signal_lane", self.signal_lane, -1, num_l)
        _check_range(where, "signal_state", self.signal_state, 0, len(SignalState))
        if (self.size[self.valid] < 0).any():
            bad = tuple(int(i) for i in np.argwhere((self.size < 0).any(-1) & self.valid)[0])
            raise ScenarioError(f"{where}: field 'size' is negative at index {bad}")
        return self

    # ---- frames ------------------------------------------------------------------------
    def agent_pose(self, agent: int, step: int | None = None) -> tuple[np.ndarray, float]:
        """Global (x, y) float64 and heading of `agent` at `step` (default current_index)."""
        step = self.current_index if step is None else step
        if not self.valid[agent, step]:
            raise ScenarioError(f"scenario {self.scenario_id!r}: agent {agent} is not valid at step {step}")
        local = self.xy[agent, step].astype(np.float64)
        c, s = np.cos(self.frame_heading), np.sin(self.frame_heading)
        xy = self.origin + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])
        return xy, float(self.heading[agent, step] + self.frame_heading)

    def in_frame(self, origin: np.ndarray, heading: float) -> Scenario:
        """The same scenario expressed in the frame with global pose (origin, heading)."""
        # Old local -> global: g = o_old + R_old @ p. New local: p' = R_new^T (g - o_new).
        shift = rotate(self.origin - np.asarray(origin, np.float64), -heading)
        rot = self.frame_heading - heading
        c, s = np.cos(rot), np.sin(rot)

        def move(p: np.ndarray) -> np.ndarray:
            x, y = p[..., 0].astype(np.float64), p[..., 1].astype(np.float64)
            return np.stack([c * x - s * y + shift[0], s * x + c * y + shift[1]], -1).astype(np.float32)

        def turn(v: np.ndarray) -> np.ndarray:
            return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1).astype(np.float32)

        valid = self.valid[..., None]
        points = self.points.copy()
        points[:, :2] = move(self.points[:, :2])
        stop = self.signal_stop_point.copy()
        stop[:, :2] = move(self.signal_stop_point[:, :2])
        return self.replace(
            xy=np.where(valid, move(self.xy), 0.0),
            velocity=np.where(valid, turn(self.velocity), 0.0),
            heading=np.where(self.valid, wrap_angle(self.heading + rot), 0.0),
            points=points,
            signal_stop_point=stop,
            origin=np.asarray(origin, np.float64).copy(),
            frame_heading=float(heading),
        )

    def in_agent_frame(self, agent: int, step: int | None = None) -> Scenario:
        """The scenario in `agent`'s frame at `step`: its pose at the origin, heading along +x."""
        xy, heading = self.agent_pose(agent, step)
        return self.in_frame(xy, heading)

    def equals(self, other: Scenario) -> bool:
        """Array-for-array equality (NaN-free by validate, so plain equality is exact)."""
        if any(getattr(self, f) != getattr(other, f) for f in SCALAR_FIELDS):
            return False
        if self.metadata != other.metadata:
            return False
        return all(
            a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b)
            for a, b in zip(self.arrays().values(), other.arrays().values())
        )


def _check_range(where: str, name: str, arr: np.ndarray, lo: int, hi: int) -> None:
    if arr.size == 0:
        return
    bad = (arr < lo) | (arr >= hi)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ScenarioError(f"{where}: field {name!r} = {arr[idx]} at index {idx} outside [{lo}, {hi})")


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def rotate(xy: np.ndarray, angle: float) -> np.ndarray:
    """Rotate points [..., 2] counter-clockwise by `angle`."""
    c, s = np.cos(angle), np.sin(angle)
    xy = np.asarray(xy)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def polylines_from_list(
    polylines: list[np.ndarray], types: list[int], ids: list[int] | None = None
) -> dict[str, np.ndarray]:
    """Flat `points`/`polyline_start`/`polyline_length`/`polyline_type`/`polyline_id` from a list.

    Readers collect per-feature point arrays [n, 2 or 3] and call this once.
    """
    keep = [i for i, p in enumerate(polylines) if len(p) > 0]
    lengths = np.array([len(polylines[i]) for i in keep], np.int32)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int32) if keep else lengths
    pts = [np.asarray(polylines[i], np.float64) for i in keep]
    pts = [np.pad(p, ((0, 0), (0, 3 - p.shape[1]))) if p.shape[1] < 3 else p[:, :3] for p in pts]
    points = np.concatenate(pts).astype(np.float32) if pts else np.zeros((0, 3), np.float32)
    return {
        "points": points,
        "polyline_start": starts,
        "polyline_length": lengths,
        "polyline_type": np.array([types[i] for i in keep], np.int8),
        "polyline_id": np.array([ids[i] if ids is not None else i for i in keep], np.int64),
    }
