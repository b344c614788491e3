"""Argoverse 2 motion forecasting reader: `scenario_<id>.parquet` + `log_map_archive_<id>.json`.

Needs only pyarrow and json (the av2 package is not used). Parquet rows exist only for observed
states, so the dense [N, T] grid is filled by index and the rest is marked invalid. AV2 gives no
box sizes: every track gets its type's default size (DEFAULT_SIZES, documented in
docs/type_mapping.md).
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mpp_env.data.enums import LaneRelation, ObjectType, PolylineType
from mpp_env.data.formats import RecordError
from mpp_env.data.formats.lane_geometry import centerlines_from_boundaries
from mpp_env.data.scenario import Scenario, polylines_from_list

NAME = "av2"
DT = 0.1
CURRENT_INDEX = 49  # 50 observed steps (5 s), then 60 future steps
AV_TRACK_ID = "AV"

COLUMNS = (
    "track_id",
    "object_type",
    "object_category",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
    "scenario_id",
    "focal_track_id",
    "city",
)

OBJECT_TYPES: dict[str, ObjectType] = {
    "vehicle": ObjectType.VEHICLE,
    "bus": ObjectType.VEHICLE,
    "pedestrian": ObjectType.PEDESTRIAN,
    "motorcyclist": ObjectType.CYCLIST,
    "cyclist": ObjectType.CYCLIST,
    "riderless_bicycle": ObjectType.OTHER,
    "static": ObjectType.OTHER,
    "background": ObjectType.OTHER,
    "construction": ObjectType.OTHER,
    "unknown": ObjectType.OTHER,
}
# (length, width, height) in metres per AV2 object type; AV2 publishes no box sizes.
DEFAULT_SIZES: dict[str, tuple[float, float, float]] = {
    "vehicle": (4.5, 2.0, 1.6),
    "bus": (12.0, 2.6, 3.2),
    "pedestrian": (0.8, 0.8, 1.7),
    "motorcyclist": (2.0, 0.8, 1.6),
    "cyclist": (2.0, 0.8, 1.7),
    "riderless_bicycle": (1.8, 0.6, 1.1),
}
OTHER_SIZE = (1.0, 1.0, 1.0)
# object_category: 0 track fragment, 1 unscored, 2 scored, 3 focal.
SCORED, FOCAL = 2, 3

LANE_TYPES: dict[str, PolylineType] = {
    "VEHICLE": PolylineType.LANE_SURFACE_STREET,
    "BUS": PolylineType.LANE_SURFACE_STREET,
    "BIKE": PolylineType.LANE_BIKE,
}
MARK_TYPES: dict[str, PolylineType] = {
    "DASHED_WHITE": PolylineType.ROAD_LINE_BROKEN_SINGLE_WHITE,
    "DASHED_YELLOW": PolylineType.ROAD_LINE_BROKEN_SINGLE_YELLOW,
    "SOLID_WHITE": PolylineType.ROAD_LINE_SOLID_SINGLE_WHITE,
    "SOLID_YELLOW": PolylineType.ROAD_LINE_SOLID_SINGLE_YELLOW,
    "DOUBLE_SOLID_WHITE": PolylineType.ROAD_LINE_SOLID_DOUBLE_WHITE,
    "DOUBLE_SOLID_YELLOW": PolylineType.ROAD_LINE_SOLID_DOUBLE_YELLOW,
    "DOUBLE_DASH_WHITE": PolylineType.ROAD_LINE_BROKEN_SINGLE_WHITE,
    "DOUBLE_DASH_YELLOW": PolylineType.ROAD_LINE_BROKEN_DOUBLE_YELLOW,
    "DASH_SOLID_WHITE": PolylineType.ROAD_LINE_SOLID_DOUBLE_WHITE,
    "SOLID_DASH_WHITE": PolylineType.ROAD_LINE_SOLID_DOUBLE_WHITE,
    "DASH_SOLID_YELLOW": PolylineType.ROAD_LINE_PASSING_DOUBLE_YELLOW,
    "SOLID_DASH_YELLOW": PolylineType.ROAD_LINE_PASSING_DOUBLE_YELLOW,
    "SOLID_BLUE": PolylineType.ROAD_LINE_UNKNOWN,
    "NONE": PolylineType.ROAD_LINE_VIRTUAL,
    "UNKNOWN": PolylineType.ROAD_LINE_UNKNOWN,
}


PARQUET_MAGIC = b"PAR1"


def discover(path: Path) -> list[Path]:
    """Scenario folders (each holding a scenario_*.parquet) at or under `path`; another file named alone is
    its own unit (read_unit refuses it unless it is a parquet)."""
    path = Path(path)
    if path.is_file():
        return [path.parent] if path.name.startswith("scenario_") and path.suffix == ".parquet" else [path]
    return sorted({p.parent for p in path.rglob("scenario_*.parquet")})


def read_unit(unit: Path, **options: Any) -> Iterator[Scenario | RecordError]:
    """Every scenario parquet of a scenario folder, with the folder's log map."""
    unit = Path(unit)
    folder = unit.parent if unit.is_file() else unit
    parquets = [unit] if unit.is_file() else sorted(folder.glob("scenario_*.parquet"))
    if not parquets:
        raise RecordError(folder, None, "no scenario_*.parquet in this folder")
    for parquet in parquets:
        check_parquet(parquet)
    maps = sorted(folder.glob("log_map_archive_*.json"))
    if not maps:
        raise RecordError(folder, None, "no log_map_archive_*.json map in this folder")
    map_arrays = read_map(maps[0])
    for parquet in parquets:
        try:
            yield read_scenario(parquet, map_arrays)
        except RecordError as e:
            yield e


def check_parquet(path: Path) -> None:
    """Refuse a file that is not a parquet file (RecordError saying what was expected)."""
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError as e:
        raise RecordError(path, None, f"cannot read file ({e.strerror or e})") from e
    if magic != PARQUET_MAGIC:
        raise RecordError(path, None, "not a parquet file (expected an Argoverse 2 scenario_<id>.parquet with its "
                          "log_map_archive_<id>.json beside it)")


# ---- tracks --------------------------------------------------------------------------------
def read_tracks_table(path: Path) -> pa.Table:
    """The parquet's needed columns; a missing column or unreadable file is a RecordError."""
    try:
        names = set(pq.read_schema(path).names)
    except (OSError, pa.ArrowException) as e:
        raise RecordError(path, None, f"unreadable parquet file ({e})") from e
    missing = [c for c in COLUMNS if c not in names]
    if missing:
        raise RecordError(path, None, f"missing parquet column {missing[0]!r} (needs {', '.join(COLUMNS)}; "
                          "expected an Argoverse 2 scenario parquet)")
    try:
        return pq.read_table(path, columns=list(COLUMNS))
    except (OSError, pa.ArrowException) as e:
        raise RecordError(path, None, f"unreadable parquet file ({e})") from e


def _column(table: pa.Table, name: str, path: Path, dtype: Any) -> np.ndarray:
    col = table.column(name)
    if col.null_count:
        row = int(np.flatnonzero(col.is_null().to_numpy(zero_copy_only=False))[0])
        raise RecordError(path, row, f"column {name!r} is null")
    try:
        return col.to_numpy().astype(dtype, copy=False)
    except (ValueError, TypeError, pa.ArrowException) as e:
        raise RecordError(path, None, f"column {name!r} is not {np.dtype(dtype).name} ({e})") from e


def numeric_track_ids(names: np.ndarray) -> np.ndarray:
    """AV2 track ids are digit strings; 'AV' becomes -1, any other text a stable negative hash."""
    out = np.empty(len(names), np.int64)
    for i, name in enumerate(names):
        text = str(name)
        if text.isdigit():
            out[i] = int(text)
        elif text == AV_TRACK_ID:
            out[i] = -1
        else:
            out[i] = -2 - zlib.crc32(text.encode())
    return out


def scene_origin(xy: np.ndarray, valid: np.ndarray, sdc_index: int) -> np.ndarray:
    """Whole-metre origin: the AV at the current step, else the first track valid there (or anywhere)."""
    present = valid[:, CURRENT_INDEX]
    if sdc_index >= 0 and present[sdc_index]:
        return np.round(xy[sdc_index, CURRENT_INDEX])
    if present.any():
        return np.round(xy[int(np.argmax(present)), CURRENT_INDEX])
    return np.round(xy[valid][0])


def read_scenario(path: Path, map_arrays: dict[str, np.ndarray]) -> Scenario:
    """One AV2 scenario parquet (+ its map arrays) -> canonical Scenario."""
    table = read_tracks_table(path)
    track_names = _column(table, "track_id", path, object)
    steps = _column(table, "timestep", path, np.int64)
    if len(steps) == 0:
        raise RecordError(path, None, "no rows")
    xy = np.stack([_column(table, "position_x", path, np.float64), _column(table, "position_y", path, np.float64)], 1)
    vel = np.stack([_column(table, "velocity_x", path, np.float64), _column(table, "velocity_y", path, np.float64)], 1)
    heading = _column(table, "heading", path, np.float64)
    categories = _column(table, "object_category", path, np.int64)
    type_names = _column(table, "object_type", path, object)
    for name, values in (("position", xy), ("velocity", vel), ("heading", heading)):
        if not np.isfinite(values).all():
            row = int(np.flatnonzero(~np.isfinite(values.reshape(len(values), -1)).all(1))[0])
            raise RecordError(path, row, f"non-finite {name}")
    if steps.min() < 0:
        raise RecordError(path, int(np.argmin(steps)), f"negative timestep {steps.min()}")

    # Tracks in order of first appearance; rows scatter into the dense grid by (track, step).
    _, first, inverse = np.unique(track_names, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    row_track = rank[inverse]
    num_tracks, num_steps = len(order), max(int(steps.max()) + 1, CURRENT_INDEX + 1)
    flat = row_track * num_steps + steps
    if len(np.unique(flat)) != len(flat):
        dup = int(np.flatnonzero(np.bincount(flat) > 1)[0])
        raise RecordError(path, None, f"duplicate rows for track {track_names[first[order[dup // num_steps]]]!r}"
                          f" at timestep {dup % num_steps}")

    names = track_names[first[order]]
    track_types = type_names[first[order]]
    track_category = np.zeros(num_tracks, np.int64)
    np.maximum.at(track_category, row_track, categories)

    valid = np.zeros((num_tracks, num_steps), bool)
    valid[row_track, steps] = True
    grid_xy = np.zeros((num_tracks, num_steps, 2))
    grid_xy[row_track, steps] = xy
    grid_vel = np.zeros((num_tracks, num_steps, 2), np.float32)
    grid_vel[row_track, steps] = vel
    grid_heading = np.zeros((num_tracks, num_steps), np.float32)
    grid_heading[row_track, steps] = heading

    object_type = np.array([OBJECT_TYPES.get(str(t), ObjectType.OTHER) for t in track_types], np.int8)
    box = np.array([DEFAULT_SIZES.get(str(t), OTHER_SIZE) for t in track_types], np.float32)
    size = np.where(valid[..., None], box[:, None, :], 0.0).astype(np.float32)

    sdc = np.flatnonzero(names == AV_TRACK_ID)
    sdc_index = int(sdc[0]) if len(sdc) else -1
    focal = np.flatnonzero(track_category == FOCAL)
    scored = np.flatnonzero(track_category == SCORED)
    tracks_to_predict = np.concatenate([focal, scored]).astype(np.int32)

    origin = scene_origin(grid_xy, valid, sdc_index)
    local_xy = np.where(valid[..., None], grid_xy - origin, 0.0).astype(np.float32)
    points = map_arrays["points"].copy()
    points[:, :2] -= origin  # map points are global float64 until the origin is known
    return Scenario(
        scenario_id=str(table.column("scenario_id")[0]),
        source=NAME,
        dt=DT,
        current_index=CURRENT_INDEX,
        sdc_index=sdc_index,
        xy=local_xy,
        z=np.zeros((num_tracks, num_steps), np.float32),
        heading=grid_heading,
        velocity=grid_vel,
        size=size,
        valid=valid,
        object_type=object_type,
        track_id=numeric_track_ids(names),
        tracks_to_predict=tracks_to_predict,
        origin=origin,
        points=points.astype(np.float32),
        **{k: v for k, v in map_arrays.items() if k != "points"},
        metadata={
            "city": str(table.column("city")[0]),
            "focal_track_id": str(table.column("focal_track_id")[0]),
            "default_sizes": True,
        },
    )


# ---- map -----------------------------------------------------------------------------------
def _xyz(path: Path, record: str, field: str, value: Any) -> np.ndarray:
    try:
        pts = np.array([[p["x"], p["y"], p.get("z", 0.0)] for p in value], np.float64)
    except (KeyError, TypeError) as e:
        raise RecordError(path, record, f"field {field!r} is not a list of {{x, y, z}} points ({e})") from e
    if pts.ndim != 2 or len(pts) == 0 or not np.isfinite(pts).all():
        raise RecordError(path, record, f"field {field!r} has no finite points")
    return pts


def _field(path: Path, record: str, item: dict, key: str) -> Any:
    try:
        return item[key]
    except (KeyError, TypeError):
        raise RecordError(path, record, f"missing field {key!r}") from None


def read_map(path: Path) -> dict[str, np.ndarray]:
    """The log map JSON -> flat polylines (global coordinates, float64) and lane edges.

    Lanes: centreline from the two boundaries; each boundary a road line with its mark type
    (a boundary shared by two lanes is kept once); crosswalks and drivable areas closed polygons.
    """
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RecordError(path, None, f"malformed map JSON ({e})") from e
    if not isinstance(data, dict):
        raise RecordError(path, None, "map JSON is not an object")
    lanes = list(_field(path, "map", data, "lane_segments").values())
    lines: list[np.ndarray] = []
    types: list[int] = []
    ids: list[int] = []

    lefts, rights, lane_ids, lane_types = [], [], [], []
    for lane in lanes:
        rec = f"lane_segments[{lane.get('id') if isinstance(lane, dict) else '?'}]"
        lane_ids.append(int(_field(path, rec, lane, "id")))
        lefts.append(_xyz(path, rec, "left_lane_boundary", _field(path, rec, lane, "left_lane_boundary")))
        rights.append(_xyz(path, rec, "right_lane_boundary", _field(path, rec, lane, "right_lane_boundary")))
        lane_types.append(LANE_TYPES.get(str(_field(path, rec, lane, "lane_type")), PolylineType.LANE_UNDEFINED))
    centres = centerlines_from_boundaries(lefts, rights)
    lines += centres
    types += [int(t) for t in lane_types]
    ids += lane_ids

    # Boundaries: the same line often bounds two neighbouring lanes; keep it once.
    seen: set[bytes] = set()
    for lane, lane_id, left, right in zip(lanes, lane_ids, lefts, rights):
        for side, line, key in ((0, left, "left_lane_mark_type"), (1, right, "right_lane_mark_type")):
            fingerprint = np.round(line[:, :2], 2)
            forward, backward = fingerprint.tobytes(), fingerprint[::-1].copy().tobytes()
            if forward in seen or backward in seen:
                continue
            seen.add(forward)
            lines.append(line)
            types.append(int(MARK_TYPES.get(str(lane.get(key, "UNKNOWN")), PolylineType.ROAD_LINE_UNKNOWN)))
            ids.append(-(2 * lane_id + side + 1))

    for key, item in data.get("pedestrian_crossings", {}).items():
        rec = f"pedestrian_crossings[{key}]"
        edge1 = _xyz(path, rec, "edge1", _field(path, rec, item, "edge1"))
        edge2 = _xyz(path, rec, "edge2", _field(path, rec, item, "edge2"))
        lines.append(np.concatenate([edge1, edge2[::-1]]))
        types.append(int(PolylineType.CROSSWALK))
        ids.append(int(item.get("id", key)))
    for key, item in data.get("drivable_areas", {}).items():
        rec = f"drivable_areas[{key}]"
        lines.append(_xyz(path, rec, "area_boundary", _field(path, rec, item, "area_boundary")))
        types.append(int(PolylineType.DRIVABLE_AREA))
        ids.append(int(item.get("id", key)))

    flat = polylines_from_list(lines, types, ids)
    flat["points"] = np.concatenate(lines).astype(np.float64)  # keep float64 until the origin is known
    flat["speed_limit"] = np.zeros(len(lines), np.float32)
    flat["lane_edges"] = lane_edges(lanes, lane_ids)
    return flat


def lane_edges(lanes: list[dict], lane_ids: list[int]) -> np.ndarray:
    """(lane, other lane, LaneRelation) rows by polyline index; ids outside the map are dropped."""
    index = {lane_id: i for i, lane_id in enumerate(lane_ids)}
    rows: list[tuple[int, int, int]] = []
    for i, lane in enumerate(lanes):
        for key, relation in (("successors", LaneRelation.SUCCESSOR), ("predecessors", LaneRelation.PREDECESSOR)):
            rows += [(i, index[int(j)], int(relation)) for j in lane.get(key) or () if int(j) in index]
        for key, relation in (("left_neighbor_id", LaneRelation.LEFT_NEIGHBOR),
                              ("right_neighbor_id", LaneRelation.RIGHT_NEIGHBOR)):
            j = lane.get(key)
            if j is not None and int(j) in index:
                rows.append((i, index[int(j)], int(relation)))
    return np.array(rows, np.int32).reshape(-1, 3)
