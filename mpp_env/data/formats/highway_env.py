"""Live highway-env state -> canonical arrays: lane/line/edge polylines of a road, states of vehicles.

Used by the synthetic dataset generator and by anything that wraps a live highway-env simulation.

Frame: highway-env draws its world with y pointing down, so its "right" lane (higher lane index,
positive lateral offset) lies at +y. Mirroring y (x, y) -> (x, -y), heading -> -heading turns this
into the right-handed frame of every other source: traffic keeps right and a lane's right
neighbour lies to the driver's right. Every function here returns mirrored, canonical values;
use `to_canonical_xy` / `to_canonical_heading` for anything else taken from the simulator.

Type mapping (highway-env -> PolylineType):
  lane centre                                  -> LANE_FREEWAY or LANE_SURFACE_STREET (`lane_type`)
  side line STRIPED                            -> ROAD_LINE_BROKEN_SINGLE_WHITE
  side line CONTINUOUS / CONTINUOUS_LINE with a lane of the same road beside it
                                               -> ROAD_LINE_SOLID_SINGLE_WHITE
  side line CONTINUOUS / CONTINUOUS_LINE with no lane of the same road beside it, split where the
  ground just beyond it is another lane's surface (an entry, exit or merge joins there):
      stretches beside another lane             -> ROAD_LINE_BROKEN_SINGLE_WHITE (crossed legitimately)
      stretches with no lane beyond (kerb)      -> ROAD_EDGE_BOUNDARY
  side line NONE                               -> nothing (the neighbour lane draws the shared line)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from mpp_env.data.enums import LaneRelation, PolylineType
from mpp_env.data.scenario import polylines_from_list, wrap_angle

NAME = "highway-env"
# highway-env has no vehicle height; a typical passenger-car height keeps `size` fully positive.
VEHICLE_HEIGHT = 1.5
# Lanes at least this fast (m/s) count as freeway when no lane type is given.
FREEWAY_SPEED = 25.0
# highway-env's LineType values (highway_env.road.lane.LineType), kept here so importing this
# module does not import highway-env.
LINE_NONE, LINE_STRIPED, LINE_CONTINUOUS, LINE_CONTINUOUS_LINE = 0, 1, 2, 3
# m beyond a continuous side line probed for another lane: a lane there means the line is crossed
# (an entry, exit or merge), not a road edge.
EDGE_PROBE = 1.0


def to_canonical_xy(xy: np.ndarray) -> np.ndarray:
    """highway-env positions [..., 2] -> canonical (right-handed) positions, float64."""
    out = np.array(xy, dtype=np.float64, copy=True)
    out[..., 1] *= -1.0
    return out


def to_canonical_heading(heading: np.ndarray | float) -> np.ndarray:
    """highway-env headings -> canonical headings wrapped to [-pi, pi)."""
    return wrap_angle(-np.asarray(heading, dtype=np.float64))


def lane_points(lane: Any, s: np.ndarray, lateral: float = 0.0) -> np.ndarray:
    """World points [n, 2] (highway-env frame) of `lane` at longitudinal coordinates `s`, offset `lateral`."""
    s = np.asarray(s, dtype=np.float64)
    if hasattr(lane, "center") and hasattr(lane, "radius") and hasattr(lane, "start_phase"):
        # CircularLane.position, vectorised (its own implementation only takes scalars).
        phi = lane.direction * s / lane.radius + lane.start_phase
        r = lane.radius - lateral * lane.direction
        return np.asarray(lane.center, np.float64) + r * np.stack([np.cos(phi), np.sin(phi)], -1)
    try:  # StraightLane and SineLane broadcast over a column of longitudinal coordinates.
        pts = np.asarray(lane.position(s[:, None], lateral), dtype=np.float64)
        if pts.shape == (len(s), 2):
            return pts
    except (TypeError, ValueError):
        pass
    return np.array([lane.position(float(si), lateral) for si in s], dtype=np.float64).reshape(-1, 2)


def _sample_stations(length: float, spacing: float) -> np.ndarray:
    """Evenly spaced longitudinal coordinates from 0 to `length`, both ends included, about `spacing` apart."""
    count = max(int(np.ceil(length / spacing)), 1) + 1
    return np.linspace(0.0, float(length), count)


def _lane_width(lane: Any) -> float:
    return float(lane.width_at(lane.length / 2))


def _side_neighbours(lanes: dict[Any, Any]) -> dict[Any, dict[int, Any]]:
    """For each lane index, its left (-1) and right (+1) neighbour in the same road, found geometrically."""
    groups: dict[tuple[str, str], list[Any]] = {}
    for index in lanes:
        groups.setdefault(index[:2], []).append(index)
    neighbours: dict[Any, dict[int, Any]] = {index: {} for index in lanes}
    for members in groups.values():
        for a in members:
            lane_a = lanes[a]
            width = _lane_width(lane_a)
            for b in members:
                if a == b:
                    continue
                lane_b = lanes[b]
                mid_b = lane_points(lane_b, np.array([lane_b.length / 2]))[0]
                lateral = float(lane_a.local_coordinates(mid_b)[1])
                if 0.5 * width <= abs(lateral) <= 1.5 * width:
                    neighbours[a][1 if lateral > 0 else -1] = b
    return neighbours


def _successors(lanes: dict[Any, Any], graph: dict[str, dict[str, list[Any]]]) -> list[tuple[Any, Any]]:
    """(lane, next lane) pairs: for each road leaving a lane's end node, its lane(s) starting closest to that end."""
    pairs = []
    for a, lane_a in lanes.items():
        end = lane_points(lane_a, np.array([lane_a.length]))[0]
        for next_to, next_lanes in graph.get(a[1], {}).items():
            starts = np.array([lane_points(lane, np.array([0.0]))[0] for lane in next_lanes])
            dist = np.linalg.norm(starts - end, axis=1)
            for j in np.flatnonzero(dist <= dist.min() + 0.5):
                pairs.append((a, (a[1], next_to, int(j))))
    return pairs


def _on_other_lane(
    points: np.ndarray, index: Any, lanes: dict[Any, Any], centres: dict[Any, np.ndarray]
) -> np.ndarray:
    """[n] bool: each point (canonical frame) lies on the surface of a lane other than `index`.

    A point is on a lane when it is closer than half the lane's width to its centreline; only
    lanes whose centreline's bounding box comes within reach are tested.
    """
    hw_points = to_canonical_xy(points)  # the mirror is its own inverse
    lo, hi = hw_points.min(0), hw_points.max(0)
    covered = np.zeros(len(points), bool)
    for other, centre in centres.items():
        if other == index or len(centre) < 2:
            continue
        half = 0.5 * _lane_width(lanes[other])
        if (centre.min(0) > hi + half).any() or (centre.max(0) < lo - half).any():
            continue
        a, b = centre[:-1], centre[1:]
        ab = b - a
        t = np.einsum("pkd,kd->pk", hw_points[:, None] - a[None], ab) / np.maximum((ab * ab).sum(-1), 1e-12)
        nearest = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
        covered |= (np.linalg.norm(hw_points[:, None] - nearest, axis=-1) < half).any(-1)
    return covered


def _edge_runs(points: np.ndarray, beside_lane: np.ndarray) -> list[tuple[np.ndarray, PolylineType]]:
    """A continuous side line split into runs: ROAD_LINE_BROKEN_SINGLE_WHITE over the segments with an
    end point beside another lane, ROAD_EDGE_BOUNDARY over the rest. Consecutive runs share their
    boundary point, so the line stays unbroken and every run has at least 2 points."""
    if len(points) < 2:
        return [(points, PolylineType.ROAD_LINE_BROKEN_SINGLE_WHITE if beside_lane.any()
                 else PolylineType.ROAD_EDGE_BOUNDARY)]
    crossed = beside_lane[:-1] | beside_lane[1:]  # per segment
    change = np.flatnonzero(crossed[1:] != crossed[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(crossed)]])  # segment runs [start, end): points [start, end]
    return [
        (points[a : b + 1],
         PolylineType.ROAD_LINE_BROKEN_SINGLE_WHITE if crossed[a] else PolylineType.ROAD_EDGE_BOUNDARY)
        for a, b in zip(starts, ends)
    ]


def _crop_span(points: np.ndarray, bounds: Sequence[float] | None) -> slice | None:
    """The index span from the first to the last point inside `bounds` (xmin, ymin, xmax, ymax); None if none."""
    if bounds is None:
        return slice(0, len(points))
    xmin, ymin, xmax, ymax = bounds
    inside = (points[:, 0] >= xmin) & (points[:, 0] <= xmax) & (points[:, 1] >= ymin) & (points[:, 1] <= ymax)
    hits = np.flatnonzero(inside)
    if len(hits) == 0:
        return None
    return slice(int(hits[0]), int(hits[-1]) + 1)


def road_polylines(
    road: Any,
    crop_bounds: Sequence[float] | None = None,
    lane_type: PolylineType | None = None,
    spacing: float = 1.5,
) -> dict[str, np.ndarray]:
    """Canonical map arrays of a highway-env `Road`: lane centres, road lines, road edges and lane connectivity.

    Each lane is sampled every ~`spacing` m along its centre and both sides. `crop_bounds`
    (xmin, ymin, xmax, ymax, canonical frame) keeps, per polyline, the span between its first and
    last point inside the box. `lane_type` types every lane centre; by default lanes with a speed
    limit of at least FREEWAY_SPEED are LANE_FREEWAY, others LANE_SURFACE_STREET. Returns the
    `polylines_from_list` fields plus `speed_limit [L]` and `lane_edges [E, 3]` (polyline indices).
    """
    lanes = road.network.lanes_dict()
    neighbours = _side_neighbours(lanes)
    centres = {index: lane_points(lane, _sample_stations(lane.length, spacing)) for index, lane in lanes.items()}
    polylines: list[np.ndarray] = []
    types: list[int] = []
    ids: list[int] = []
    speeds: list[float] = []
    lane_polyline: dict[Any, int] = {}
    for lane_number, (index, lane) in enumerate(lanes.items()):
        s = _sample_stations(lane.length, spacing)
        width = _lane_width(lane)
        centre = to_canonical_xy(lane_points(lane, s))
        span = _crop_span(centre, crop_bounds)
        if span is not None:
            speed = float(lane.speed_limit or 0.0)
            kind = lane_type if lane_type is not None else (
                PolylineType.LANE_FREEWAY if speed >= FREEWAY_SPEED else PolylineType.LANE_SURFACE_STREET
            )
            lane_polyline[index] = len(polylines)
            polylines.append(centre[span])
            types.append(int(kind))
            ids.append(3 * lane_number)
            speeds.append(speed)
        for side, sign in ((0, -1), (1, 1)):
            line = lane.line_types[side] if lane.line_types is not None else LINE_NONE
            if line == LINE_NONE:
                continue
            points = to_canonical_xy(lane_points(lane, s, sign * width / 2))
            line_span = _crop_span(points, crop_bounds)
            if line_span is None:
                continue
            line_id = 3 * lane_number + 1 + side
            if line == LINE_STRIPED or sign in neighbours[index]:
                kind = (PolylineType.ROAD_LINE_BROKEN_SINGLE_WHITE if line == LINE_STRIPED
                        else PolylineType.ROAD_LINE_SOLID_SINGLE_WHITE)
                runs = [(points[line_span], kind)]
            else:
                beyond = to_canonical_xy(lane_points(lane, s[line_span], sign * (width / 2 + EDGE_PROBE)))
                runs = _edge_runs(points[line_span], _on_other_lane(beyond, index, lanes, centres))
            for run, (run_points, kind) in enumerate(runs):
                polylines.append(run_points)
                types.append(int(kind))
                # The first run keeps the line's id; later runs of a split edge get ids past every lane's.
                ids.append(line_id + 3 * len(lanes) * run)
                speeds.append(0.0)

    edges: list[tuple[int, int, int]] = []
    for a, b in _successors(lanes, road.network.graph):
        if a in lane_polyline and b in lane_polyline:
            edges.append((lane_polyline[a], lane_polyline[b], int(LaneRelation.SUCCESSOR)))
            edges.append((lane_polyline[b], lane_polyline[a], int(LaneRelation.PREDECESSOR)))
    for a, sides in neighbours.items():
        for sign, b in sides.items():
            if a in lane_polyline and b in lane_polyline:
                relation = LaneRelation.RIGHT_NEIGHBOR if sign > 0 else LaneRelation.LEFT_NEIGHBOR
                edges.append((lane_polyline[a], lane_polyline[b], int(relation)))

    out = polylines_from_list(polylines, types, ids)
    out["speed_limit"] = np.array(speeds, np.float32)
    out["lane_edges"] = np.array(sorted(set(edges)), np.int32).reshape(-1, 3)
    return out


def vehicle_states(vehicles: Sequence[Any]) -> dict[str, np.ndarray]:
    """Canonical states of highway-env vehicles: `xy [n,2]` float64, `heading [n]`, `velocity [n,2]`, `size [n,3]`.

    Velocity includes the bicycle model's slip angle (the direction the centre actually moves),
    so displacement / dt matches it; size is the class constants LENGTH, WIDTH and VEHICLE_HEIGHT.
    Also `crashed [n]` (bool) and `speed [n]`.
    """
    n = len(vehicles)
    if n == 0:
        empty2 = np.zeros((0, 2))
        return {"xy": empty2, "heading": np.zeros(0), "velocity": empty2, "size": np.zeros((0, 3)),
                "crashed": np.zeros(0, bool), "speed": np.zeros(0)}
    position = np.array([v.position for v in vehicles], dtype=np.float64)
    heading = np.array([v.heading for v in vehicles], dtype=np.float64)
    speed = np.array([v.speed for v in vehicles], dtype=np.float64)
    steering = np.array([float(getattr(v, "action", {}).get("steering", 0.0)) for v in vehicles])
    length = np.array([v.LENGTH for v in vehicles], dtype=np.float64)
    width = np.array([v.WIDTH for v in vehicles], dtype=np.float64)
    crashed = np.array([bool(getattr(v, "crashed", False)) for v in vehicles])
    beta = np.where(crashed, 0.0, np.arctan(0.5 * np.tan(steering)))
    course = heading + beta
    velocity = speed[:, None] * np.stack([np.cos(course), np.sin(course)], -1)
    return {
        "xy": to_canonical_xy(position),
        "heading": to_canonical_heading(heading),
        "velocity": to_canonical_xy(velocity),
        "size": np.stack([length, width, np.full(n, VEHICLE_HEIGHT)], -1),
        "crashed": crashed,
        "speed": speed,
    }
