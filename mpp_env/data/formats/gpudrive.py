"""GPUDrive processed-WOMD JSON reader (`objects`, `roads`, `tl_states`, `metadata`); Nocturne shares it.

One JSON file is one scene. Invalid steps carry the sentinel -10000 in position, heading and velocity:
they become valid=False with zeros. GPUDrive headings are radians; Nocturne's are degrees, possibly
unwrapped past 180 (see `nocturne.py`). Road types come from GPUDrive's `map_element_id` (Waymax's
MapElementIds) when present, else from the `type` string; the table is in docs/type_mapping.md.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from itertools import chain
from operator import itemgetter
from pathlib import Path
from typing import Any

import numpy as np

from mpp_env.data.enums import ObjectType, PolylineType, SignalState
from mpp_env.data.formats import RecordError
from mpp_env.data.formats.sizes import DEFAULT_SIZES
from mpp_env.data.scenario import Scenario, wrap_angle

NAME = "gpudrive"
HEADING_IN_DEGREES = False
SENTINEL = -10000.0
DT = 0.1
CURRENT_INDEX = 10  # WOMD scenes: 10 past steps, then the current one
NOT_SCENES = frozenset({"valid_files.json", "dataset_info.json"})
# A radian heading never exceeds 2 pi in magnitude (WOMD's lie in [-pi, pi]); degrees soon do.
MAX_RADIANS = 2 * np.pi + 1e-3
GPUDRIVE_ONLY_KEYS = ("scenario_id", "metadata")  # Nocturne files have neither

OBJECT_TYPES = {
    "unset": ObjectType.UNSET,
    "vehicle": ObjectType.VEHICLE,
    "pedestrian": ObjectType.PEDESTRIAN,
    "cyclist": ObjectType.CYCLIST,
    "other": ObjectType.OTHER,
}
# GPUDrive / Waymax MapElementIds -> project enum.
MAP_ELEMENT_IDS = {
    0: PolylineType.LANE_UNDEFINED,
    1: PolylineType.LANE_FREEWAY,
    2: PolylineType.LANE_SURFACE_STREET,
    3: PolylineType.LANE_BIKE,
    **{5 + k: PolylineType(PolylineType.ROAD_LINE_UNKNOWN + k) for k in range(9)},
    14: PolylineType.ROAD_EDGE_UNKNOWN,
    15: PolylineType.ROAD_EDGE_BOUNDARY,
    16: PolylineType.ROAD_EDGE_MEDIAN,
    17: PolylineType.STOP_SIGN,
    18: PolylineType.CROSSWALK,
    19: PolylineType.SPEED_BUMP,
    20: PolylineType.DRIVEWAY,
}
# `type` string -> (generic project type, the map_element_id range that refines it)
ROAD_TYPES = {
    "lane": (PolylineType.LANE_UNDEFINED, range(0, 4)),
    "road_line": (PolylineType.ROAD_LINE_UNKNOWN, range(5, 14)),
    "road_edge": (PolylineType.ROAD_EDGE_UNKNOWN, range(14, 17)),
    "stop_sign": (PolylineType.STOP_SIGN, range(17, 18)),
    "crosswalk": (PolylineType.CROSSWALK, range(18, 19)),
    "speed_bump": (PolylineType.SPEED_BUMP, range(19, 20)),
    "driveway": (PolylineType.DRIVEWAY, range(20, 21)),
}
SIGNAL_STATES = {s.name.lower(): s for s in SignalState}


class SceneError(ValueError):
    """A JSON scene with a missing or malformed field (the message names it)."""


def discover(path: Path) -> list[Path]:
    """A JSON file, or the scene JSON files under a folder."""
    path = Path(path)
    if path.is_file():
        return [path]
    return sorted(p for p in path.rglob("*.json") if p.is_file() and p.name not in NOT_SCENES)


def read_unit(unit: Path, **options: Any) -> Iterator[Scenario | RecordError]:
    """The one scene of a JSON file (or its RecordError, record 0)."""
    yield from read_json_unit(unit, NAME, HEADING_IN_DEGREES, **options)


def read_json_unit(unit: Path, name: str, heading_in_degrees: bool, **options: Any) -> Iterator[Scenario | RecordError]:
    """Shared by the gpudrive and nocturne readers: one file, one scene."""
    if options:
        raise RecordError(unit, None, f"the {name} reader takes no options, got {sorted(options)}")
    try:
        with open(unit, "rb") as f:
            scene = json.load(f)
    except OSError as e:
        raise RecordError(unit, None, f"cannot open the file ({e.strerror})") from e
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        yield RecordError(unit, 0, f"malformed JSON ({e}; expected a {name} scene JSON)")
        return
    if not isinstance(scene, dict) or "objects" not in scene or "roads" not in scene:
        yield RecordError(unit, 0, f"not a {name} scene (expected a JSON object with keys 'objects' and 'roads')")
        return
    if heading_in_degrees and any(k in scene for k in GPUDRIVE_ONLY_KEYS):
        keys = " and ".join(repr(k) for k in GPUDRIVE_ONLY_KEYS if k in scene)
        yield RecordError(unit, 0, f"has {keys}: a GPUDrive scene (headings in radians), but a Nocturne one is "
                          "expected (no scenario_id or metadata, headings in degrees); use --format gpudrive")
        return
    try:
        yield scene_to_scenario(scene, Path(unit).stem, name, heading_in_degrees)
    except SceneError as e:
        yield RecordError(unit, 0, str(e))


def _need(obj: Any, key: str, where: str) -> Any:
    if not isinstance(obj, dict):
        raise SceneError(f"field {where!r} is not an object")
    if key not in obj:
        raise SceneError(f"missing key {where + '.' + key if where else key!r}")
    return obj[key]


def _xy_list(points: Any, where: str, dims: int) -> np.ndarray:
    """[n, dims] float64 from a list of {x, y[, z]} dicts (missing z = 0), or a dict of x/y/z lists."""
    try:
        if isinstance(points, dict):  # early Nocturne layout: {"x": [...], "y": [...]}
            columns = [points["x"], points["y"]] + ([points.get("z") or [0.0] * len(points["x"])] if dims == 3 else [])
            return np.array(columns, np.float64).T.reshape(-1, dims)
        if dims == 2:
            return np.array([(p["x"], p["y"]) for p in points], np.float64).reshape(-1, 2)
        return np.array([(p["x"], p["y"], p.get("z", 0.0)) for p in points], np.float64).reshape(-1, 3)
    except (KeyError, TypeError, ValueError) as e:
        raise SceneError(f"field {where!r} is not a list of {{x, y}} points ({e!r})") from None


_GET_XY = itemgetter("x", "y")
_GET_XYZ = itemgetter("x", "y", "z")


def _coords(lists: list[Any], where: str, dims: int) -> tuple[np.ndarray, np.ndarray]:
    """Every point list at once: ([total, dims] float64, points per list).

    The fast path reads all {x, y[, z]} dicts in one C-level pass; anything else (a missing z, the
    dict-of-lists layout, a bad value) goes list by list, which also names the offending field.
    `where` is a format string of the list index, e.g. "objects[{}].position".
    """
    if all(isinstance(p, list) for p in lists):
        flat = list(chain.from_iterable(lists))
        try:
            values = np.fromiter(
                chain.from_iterable(map(_GET_XYZ if dims == 3 else _GET_XY, flat)), np.float64, count=dims * len(flat)
            )
            return values.reshape(-1, dims), np.array([len(p) for p in lists], np.int64)
        except (KeyError, TypeError, ValueError):
            pass
    arrays = [_xy_list(p, where.format(i), dims) for i, p in enumerate(lists)]
    total = np.concatenate(arrays) if arrays else np.zeros((0, dims))
    return total, np.array([len(a) for a in arrays], np.int64)


def scene_to_scenario(scene: Any, fallback_id: str, name: str = NAME, heading_in_degrees: bool = False) -> Scenario:
    """One decoded JSON scene -> canonical Scenario."""
    objects = _need(scene, "objects", "")
    roads = _need(scene, "roads", "")
    if not isinstance(objects, list) or not objects:
        raise SceneError("field 'objects' is empty or not a list")
    tracks = _objects(objects, heading_in_degrees)
    metadata = scene.get("metadata") or {}
    steps = tracks["valid"].shape[1]
    current = CURRENT_INDEX if steps > CURRENT_INDEX else 0
    sdc = int(metadata.get("sdc_track_index", -1))
    origin = _origin(tracks["position"], tracks["valid"], sdc, current)
    valid = tracks["valid"]
    xy = np.where(valid[..., None], tracks["position"][..., :2] - origin, 0.0)
    polylines = _roads(roads, origin)
    signals = _signals(scene.get("tl_states") or {}, steps, origin, polylines["polyline_id"])
    to_predict = [t["track_index"] if isinstance(t, dict) else t for t in metadata.get("tracks_to_predict", [])]
    interest = np.asarray(metadata.get("objects_of_interest", []), np.int64)
    expert = [bool(o.get("mark_as_expert", False)) for o in objects]
    return Scenario(
        scenario_id=str(scene.get("scenario_id") or fallback_id),
        source=name,
        dt=DT,
        current_index=current,
        sdc_index=sdc,
        xy=xy,
        z=np.where(valid, tracks["position"][..., 2], 0.0),
        heading=tracks["heading"],
        velocity=tracks["velocity"],
        size=np.where(valid[..., None], tracks["size"][:, None, :], 0.0),
        valid=valid,
        object_type=tracks["object_type"],
        track_id=tracks["id"],
        tracks_to_predict=np.asarray(to_predict, np.int32),
        objects_of_interest=np.nonzero(np.isin(tracks["id"], interest))[0],
        origin=origin,
        metadata={"mark_as_expert": np.nonzero(expert)[0].tolist()} if any(expert) else {},
        **polylines,
        **signals,
    )


def _objects(objects: list[Any], heading_in_degrees: bool) -> dict[str, np.ndarray]:
    """[N, T] track arrays; steps flagged invalid or holding the sentinel become valid=False, zeros."""
    positions, velocities, headings, valids, sizes, types, ids = [], [], [], [], [], [], []
    for i, obj in enumerate(objects):
        where = f"objects[{i}]"
        positions.append(_need(obj, "position", where))
        velocities.append(_need(obj, "velocity", where))
        headings.append(_need(obj, "heading", where))
        valids.append(_need(obj, "valid", where))
        kind = obj.get("type", "other")
        types.append(OBJECT_TYPES.get(str(kind).lower(), ObjectType.OTHER))
        # Nocturne files carry no height: the type's default, as for any format without one
        height = obj["height"] if "height" in obj else DEFAULT_SIZES[types[-1]][2]
        sizes.append((_need(obj, "length", where), _need(obj, "width", where), height))
        ids.append(obj.get("id", i))
    position, position_counts = _coords(positions, "objects[{}].position", 3)
    velocity, velocity_counts = _coords(velocities, "objects[{}].velocity", 2)
    steps = len(valids[0])
    lengths = set(position_counts.tolist()) | set(velocity_counts.tolist())
    lengths |= {len(h) for h in headings} | {len(v) for v in valids}
    if lengths != {steps}:
        raise SceneError(f"objects have differing numbers of steps {sorted(lengths)} (position/velocity/heading/valid)")
    position = position.reshape(len(objects), steps, 3)
    velocity = velocity.reshape(len(objects), steps, 2)
    try:
        heading = np.array(headings, np.float64)
        valid = np.array(valids, bool)
        size = np.array(sizes, np.float64)
    except (TypeError, ValueError) as e:
        raise SceneError(f"field 'objects[*].heading/valid/length/width' is not numeric ({e})") from None
    sentinel = (
        (position[..., :2] <= SENTINEL + 1).any(-1) | (velocity <= SENTINEL + 1).any(-1) | (heading <= SENTINEL + 1)
    )
    finite = np.isfinite(position).all(-1) & np.isfinite(velocity).all(-1) & np.isfinite(heading)
    valid &= ~sentinel & finite
    if heading_in_degrees:
        heading = np.deg2rad(heading)
    elif valid.any() and np.abs(heading[valid]).max() > MAX_RADIANS:
        raise SceneError(f"headings reach {np.abs(heading[valid]).max():.1f}, beyond 2 pi: degrees, but a GPUDrive "
                         "scene is expected to hold radians (a Nocturne file? use --format nocturne)")
    return {
        "position": np.where(valid[..., None], position, 0.0),
        "velocity": np.where(valid[..., None], velocity, 0.0),
        "heading": np.where(valid, wrap_angle(np.where(valid, heading, 0.0)), 0.0),
        "valid": valid,
        "size": size,  # implausible sizes: repaired and reported by formats.sizes
        "object_type": np.array(types, np.int8),
        "id": np.array(ids, np.int64),
    }


def _origin(position: np.ndarray, valid: np.ndarray, sdc: int, current: int) -> np.ndarray:
    """The SDC position at the current step; else the mean valid position there; else of all steps."""
    if 0 <= sdc < valid.shape[0] and valid[sdc, current]:
        return position[sdc, current, :2].astype(np.float64).copy()
    if valid[:, current].any():
        return position[valid[:, current], current, :2].mean(0)
    return position[valid][:, :2].mean(0) if valid.any() else np.zeros(2)


def _road_type(road: dict[str, Any], where: str) -> PolylineType:
    kind = str(_need(road, "type", where)).lower()
    generic, refined = ROAD_TYPES.get(kind, (PolylineType.UNSET, range(0)))
    element = road.get("map_element_id")
    try:
        element = int(element) if element is not None else None
    except (TypeError, ValueError):
        element = None
    return MAP_ELEMENT_IDS[element] if element in refined else generic


def _roads(roads: Any, origin: np.ndarray) -> dict[str, np.ndarray]:
    if not isinstance(roads, list):
        raise SceneError("field 'roads' is not a list")
    geometries, types, ids = [], [], []
    for j, road in enumerate(roads):
        where = f"roads[{j}]"
        geometries.append(_need(road, "geometry", where))
        types.append(_road_type(road, where))
        ids.append(road.get("id", j))
    points, lengths = _coords(geometries, "roads[{}].geometry", 3)
    bad = (points[:, :2] <= SENTINEL + 1).any(-1) | ~np.isfinite(points).all(-1)
    if bad.any():
        road = int(np.searchsorted(np.cumsum(lengths), np.argmax(bad), side="right"))
        raise SceneError(f"field 'roads[{road}].geometry' holds a sentinel or non-finite coordinate")
    keep = lengths > 0  # a road without points has no polyline
    lengths = lengths[keep].astype(np.int32)
    types = [t for t, k in zip(types, keep) if k]
    ids = [i for i, k in zip(ids, keep) if k]
    points[:, :2] -= origin
    return {
        "points": points.astype(np.float32),
        "polyline_start": (np.cumsum(lengths) - lengths).astype(np.int32),
        "polyline_length": lengths,
        "polyline_type": np.array(types, np.int8),
        "polyline_id": np.array(ids, np.int64),
        "speed_limit": np.zeros(len(lengths), np.float32),  # not in the JSON
    }


def _signals(tl_states: Any, steps: int, origin: np.ndarray, road_ids: np.ndarray) -> dict[str, np.ndarray]:
    """GPUDrive `tl_states`: {lane id: {state: [..], x: [..], y: [..], z: [..], time_index: [..]}}."""
    if not isinstance(tl_states, dict) or not tl_states:
        return {}
    lanes = list(tl_states)
    state = np.zeros((steps, len(lanes)), np.int8)
    valid = np.zeros((steps, len(lanes)), bool)
    stop = np.zeros((len(lanes), 3), np.float32)
    for s, lane in enumerate(lanes):
        where = f"tl_states.{lane}"
        entry = tl_states[lane]
        names = _need(entry, "state", where)
        times = np.asarray(entry.get("time_index", range(len(names))), np.int64)
        codes = np.array([SIGNAL_STATES.get(str(n).lower(), SignalState.UNKNOWN) for n in names], np.int8)
        if len(codes) != len(times):
            raise SceneError(f"field '{where}' has {len(codes)} states but {len(times)} time indices")
        ok = (times >= 0) & (times < steps)
        state[times[ok], s] = codes[ok]
        valid[times[ok], s] = True
        xs, ys, zs = (np.asarray(entry.get(k) or [0.0], np.float64) for k in ("x", "y", "z"))
        stop[s] = (xs[0] - origin[0], ys[0] - origin[1], zs[0])  # the first observed: nothing from later steps
    try:
        lane_ids = np.array([int(lane) for lane in lanes], np.int64)
    except ValueError:
        raise SceneError("field 'tl_states' has a non-integer lane id") from None
    index = {int(r): i for i, r in enumerate(road_ids)}
    return {
        "signal_lane": np.array([index.get(int(i), -1) for i in lane_ids], np.int32),
        "signal_state": state,
        "signal_valid": valid,
        "signal_stop_point": stop,
    }
