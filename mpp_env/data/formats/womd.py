"""Waymo Open Motion Dataset reader: TFRecords of `Scenario` protos -> canonical Scenarios.

No TensorFlow or Waymo package: TFRecord framing with CRC checks (`tfrecord`), the project's own
schema (`womd_schema`, bulk variant) parsed by protobuf's C backend, and the thousands of
ObjectState / MapPoint / signal messages decoded together with numpy (`wire`). Positions become
float32 offsets from a float64 origin (the SDC at the current step). Units are TFRecord files.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from itertools import chain
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf.message import DecodeError

from mpp_env.data.enums import (
    WOMD_LANE,
    WOMD_ROAD_EDGE,
    WOMD_ROAD_LINE,
    LaneRelation,
    ObjectType,
    PolylineType,
    SignalState,
)
from mpp_env.data.formats import RecordError
from mpp_env.data.formats.tfrecord import FramingError, iter_records
from mpp_env.data.formats.wire import WireError, concat, decode_messages, decode_run, leading_varint
from mpp_env.data.formats.womd_schema import scenario_class
from mpp_env.data.scenario import Scenario, wrap_angle

NAME = "womd"
MPH_TO_MPS = 0.44704
DEFAULT_DT = 0.1

_STATE_FIELDS = {
    2: "double",  # center_x
    3: "double",  # center_y
    4: "double",  # center_z
    5: "float",  # length
    6: "float",  # width
    7: "float",  # height
    8: "float",  # heading
    9: "float",  # velocity_x
    10: "float",  # velocity_y
    11: "bool",  # valid
}
_POINT_FIELDS = {1: "double", 2: "double", 3: "double"}
_LANE_STATE_FIELDS = {1: "varint", 2: "varint", 3: "len"}
# Field number of each feature kind's repeated MapPoint field; a point entry's bytes and inner tags.
_POINT_FIELD = {"lane": 8, "road_line": 2, "road_edge": 2, "crosswalk": 1, "speed_bump": 1, "driveway": 1}
_POINT_ENTRY = 29
_POINT_TAGS = np.array([0x09, 0x11, 0x19], np.uint8)
_POLYGON_TYPE = {
    "crosswalk": PolylineType.CROSSWALK,
    "speed_bump": PolylineType.SPEED_BUMP,
    "driveway": PolylineType.DRIVEWAY,
}


EXPECTED = "a WOMD TFRecord of Scenario protos, plain or GZIP"


class WomdError(ValueError):
    """A decodable record whose content is inconsistent (the message names the field)."""


def discover(path: Path) -> list[Path]:
    """A TFRecord file, or the files under a folder whose names contain `tfrecord`."""
    path = Path(path)
    if path.is_file():
        return [path]
    return sorted(p for p in path.rglob("*") if p.is_file() and "tfrecord" in p.name)


def read_unit(unit: Path, **options: Any) -> Iterator[Scenario | RecordError]:
    """Every Scenario of one TFRecord file; bad records are yielded as RecordErrors."""
    if options:
        raise RecordError(unit, None, f"the womd reader takes no options, got {sorted(options)}")
    if not os.access(unit, os.R_OK):
        raise RecordError(unit, None, "cannot open the file")
    if os.path.getsize(unit) == 0:
        raise RecordError(unit, None, f"empty file (expected {EXPECTED})")
    for index, item in iter_records(unit):
        if isinstance(item, FramingError):
            first = index == 0 and not item.resumable
            yield RecordError(unit, index, f"{item.reason}; not a TFRecord file? (expected {EXPECTED})" if first
                              else item.reason)
            continue
        try:
            yield scenario_from_bytes(item, fallback_id=f"{Path(unit).name}-{index}")
        except DecodeError as e:
            yield RecordError(unit, index, f"undecodable Scenario protobuf ({e or 'parse error'})")
        except WireError as e:
            yield RecordError(unit, index, f"undecodable Scenario protobuf ({e})")
        except WomdError as e:
            yield RecordError(unit, index, str(e))
        except (ValueError, IndexError, TypeError, OverflowError) as e:  # content no check above foresaw
            yield RecordError(unit, index, f"cannot convert the Scenario ({type(e).__name__}: {e})")


def scenario_from_bytes(data: bytes, fallback_id: str = "") -> Scenario:
    """One serialized WOMD `Scenario` message -> canonical Scenario."""
    msg = scenario_class("bulk")()
    msg.ParseFromString(data)
    if not msg.tracks:
        raise WomdError(f"field 'tracks' is empty (expected {EXPECTED})")
    scenario_id = msg.scenario_id or fallback_id

    tracks = _tracks(msg)
    origin = _origin(tracks, int(msg.sdc_track_index), int(msg.current_time_index))
    valid = tracks["valid"]
    xy = np.where(valid[..., None], tracks["center"][..., :2] - origin, 0.0).astype(np.float32)

    polylines = _map_features(msg, origin)
    signals = _signals(msg, xy.shape[1], origin, polylines.pop("feature_ids"))

    stamps = np.asarray(msg.timestamps_seconds, np.float64)
    dt = round(float(np.median(np.diff(stamps))), 6) if stamps.size >= 2 else DEFAULT_DT
    track_id = tracks["id"]
    interest = np.asarray(msg.objects_of_interest, np.int64)
    to_predict = [(int(r.track_index), int(r.difficulty)) for r in msg.tracks_to_predict]
    return Scenario(
        scenario_id=scenario_id,
        source=NAME,
        dt=dt if dt > 0 else DEFAULT_DT,
        current_index=int(msg.current_time_index),
        sdc_index=int(msg.sdc_track_index) if msg.HasField("sdc_track_index") else -1,
        xy=xy,
        z=np.where(valid, tracks["center"][..., 2], 0.0),
        heading=np.where(valid, wrap_angle(tracks["heading"]), 0.0),
        velocity=np.where(valid[..., None], tracks["velocity"], 0.0),
        size=np.where(valid[..., None], tracks["size"], 0.0),
        valid=valid,
        object_type=tracks["object_type"],
        track_id=track_id,
        tracks_to_predict=np.array([i for i, _ in to_predict], np.int32),
        objects_of_interest=np.nonzero(np.isin(track_id, interest))[0],
        origin=origin,
        metadata={"tracks_to_predict_difficulty": [d for _, d in to_predict]},
        **polylines,
        **signals,
    )


def _tracks(msg: Any) -> dict[str, np.ndarray]:
    """Dense [N, T] state arrays from every track's ObjectState messages, decoded in one pass."""
    counts = np.array([len(t.states) for t in msg.tracks], np.int64)
    steps = len(msg.timestamps_seconds) or int(counts[0])
    if (counts != steps).any():
        bad = int(np.argmax(counts != steps))
        raise WomdError(f"field 'tracks[{bad}].states' has {counts[bad]} states, expected {steps} (one per timestamp)")
    buf, starts, ends = concat([s for t in msg.tracks for s in t.states])
    f = decode_messages(buf, starts, ends, _STATE_FIELDS)
    n = len(counts)

    def grid(*numbers: int) -> np.ndarray:
        return np.stack([f[k][0] for k in numbers], -1).reshape(n, steps, len(numbers))

    object_type = np.array([t.object_type for t in msg.tracks], np.int64)
    object_type = np.where((object_type >= 0) & (object_type < len(ObjectType)), object_type, ObjectType.OTHER)
    return {
        "center": grid(2, 3, 4),
        "size": grid(5, 6, 7),
        "heading": f[8][0].reshape(n, steps),
        "velocity": grid(9, 10),
        "valid": f[11][0].reshape(n, steps),
        "id": np.array([t.id for t in msg.tracks], np.int64),
        "object_type": object_type,
    }


def _origin(tracks: dict[str, np.ndarray], sdc: int, current: int) -> np.ndarray:
    """The SDC position at the current step; else the mean valid position there; else of all steps."""
    valid, center = tracks["valid"], tracks["center"][..., :2]
    steps = valid.shape[1]
    if 0 <= sdc < valid.shape[0] and 0 <= current < steps and valid[sdc, current]:
        return center[sdc, current].astype(np.float64).copy()
    if 0 <= current < steps and valid[:, current].any():
        return center[valid[:, current], current].mean(0)
    if valid.any():
        return center[valid].mean(0)
    return np.zeros(2, np.float64)


def _map_features(msg: Any, origin: np.ndarray) -> dict[str, np.ndarray]:
    """Flat typed polylines, speed limits and lane edges from the map features."""
    ids, types, speeds, runs, lengths = [], [], [], [], []
    sources: list[tuple[Any, int]] = []  # (submessage or stop-sign point bytes, field number of its points)
    # lane connectivity, per lane: its polyline index and its four repeated fields
    lane_rows: list[int] = []
    entries: list[Any] = []
    exits: list[Any] = []
    lefts: list[Any] = []
    rights: list[Any] = []
    for feature in msg.map_features:
        kind = feature.WhichOneof("feature_data")
        if kind is None:
            continue
        data = getattr(feature, kind)
        speed = 0.0
        if kind == "lane":
            points = data.polyline
            if not points:
                continue
            lane_type = data.type
            ptype = WOMD_LANE[lane_type] if 0 <= lane_type < len(WOMD_LANE) else PolylineType.LANE_UNDEFINED
            speed = data.speed_limit_mph * MPH_TO_MPS
            lane_rows.append(len(ids))
            entries.append(data.entry_lanes)
            exits.append(data.exit_lanes)
            lefts.append(data.left_neighbors)
            rights.append(data.right_neighbors)
        elif kind == "road_line":
            points = data.polyline
            ptype = WOMD_ROAD_LINE[data.type] if 0 <= data.type < len(WOMD_ROAD_LINE) else WOMD_ROAD_LINE[0]
        elif kind == "road_edge":
            points = data.polyline
            ptype = WOMD_ROAD_EDGE[data.type] if 0 <= data.type < len(WOMD_ROAD_EDGE) else WOMD_ROAD_EDGE[0]
        elif kind == "stop_sign":
            points = [data.position] if data.HasField("position") else []
            ptype = PolylineType.STOP_SIGN
            data = data.position
        else:
            points = data.polygon
            ptype = _POLYGON_TYPE[kind]
        if not points:
            continue  # a feature without geometry has no polyline
        ids.append(feature.id)
        types.append(ptype)
        speeds.append(speed)
        lengths.append(len(points))
        runs.append(points)
        sources.append((data, _POINT_FIELD.get(kind, 0)))
    length_arr = np.array(lengths, np.int32)
    points_arr = _points(runs, sources, length_arr, origin)
    edges = _lane_links(lane_rows, entries, exits, lefts, rights)
    feature_ids = np.array(ids, np.int64)
    return {
        "points": points_arr,
        "polyline_start": (np.cumsum(length_arr) - length_arr).astype(np.int32),
        "polyline_length": length_arr,
        "polyline_type": np.array(types, np.int8),
        "polyline_id": feature_ids,
        "speed_limit": np.array(speeds, np.float32),
        "lane_edges": _lane_edges(edges, feature_ids),
        "feature_ids": feature_ids,
    }


def _lane_links(lane_rows: list[int], entries: list, exits: list, lefts: list, rights: list) -> np.ndarray:
    """Rows (lane polyline index, other feature id, relation) from the lanes' connectivity fields."""
    rows = np.array(lane_rows, np.int64)
    groups = (
        (LaneRelation.PREDECESSOR, entries),
        (LaneRelation.SUCCESSOR, exits),
        (LaneRelation.LEFT_NEIGHBOR, lefts),
        (LaneRelation.RIGHT_NEIGHBOR, rights),
    )
    counts = [np.array([len(f) for f in fields], np.int64) for _, fields in groups]
    source = np.concatenate([np.repeat(rows, c) for c in counts])
    relation = np.concatenate([np.full(c.sum(), int(r)) for (r, _), c in zip(groups, counts)])
    ids = np.array(list(chain.from_iterable(entries + exits)), np.int64)
    neighbours = list(chain.from_iterable(lefts + rights))  # LaneNeighbor messages, feature_id = field 1
    if neighbours:
        buf, starts, ends = concat(neighbours)
        feature_id = leading_varint(buf, starts, ends, 1)
        if feature_id is None:
            feature_id = decode_messages(buf, starts, ends, {1: "varint"})[1][0]
        ids = np.concatenate([ids, feature_id])
    return np.stack([source, ids, relation], -1)


def _points(runs: list[Any], sources: list[tuple[Any, int]], lengths: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """[Q, 3] float32 map points (x, y relative to origin; z) from the features' MapPoint messages."""
    count = int(lengths.sum())
    if count == 0:
        return np.zeros((0, 3), np.float32)
    xyz = _points_by_offset(sources, lengths)
    if xyz is None:
        buf = np.frombuffer(b"".join([b"".join(run) for run in runs]), np.uint8)
        f = decode_run(buf, count, _POINT_FIELDS)
        if f is None:  # points of differing layouts: decode them one by one, in bulk
            f = decode_messages(*concat([m for run in runs for m in run]), _POINT_FIELDS)
        xyz = np.stack([f[1][0], f[2][0], f[3][0]], -1)
    return np.stack([xyz[:, 0] - origin[0], xyz[:, 1] - origin[1], xyz[:, 2]], -1).astype(np.float32)


def _points_by_offset(sources: list[tuple[Any, int]], lengths: np.ndarray) -> np.ndarray | None:
    """Fast path: MapPoints that are all (x, y, z) doubles, read by fixed offsets without a bytes object each.

    A serializer writes a message's fields in field-number order, so a feature's n points are one run
    of n entries `tag, 27, 0x09 x, 0x11 y, 0x19 z` (29 bytes each) after the fields numbered below
    theirs. The run is located by walking those few fields and checked byte by byte; None when any
    feature differs (the caller then decodes the points one by one).
    """
    parts, tags = [], []
    for (data, field), n in zip(sources, lengths.tolist()):
        if field == 0:  # a stop sign: `data` is its MapPoint bytes
            if len(data) != _POINT_ENTRY - 2:
                return None
            parts.append(b"\x12\x1b" + data)
            tags.append(0x12)
            continue
        raw = data.SerializeToString()
        start = _field_offset(raw, field)
        if start < 0:
            return None
        parts.append(raw[start : start + _POINT_ENTRY * n])
        tags.append((field << 3) | 2)
    blob = b"".join(parts)
    count = int(lengths.sum())
    if len(blob) != _POINT_ENTRY * count:
        return None
    rows = np.frombuffer(blob, np.uint8).reshape(count, _POINT_ENTRY)
    fields = rows[:, 2:].reshape(count, 3, 9)  # per coordinate: its tag byte, then 8 value bytes
    if not (
        (rows[:, 0] == np.repeat(np.array(tags, np.uint8), lengths)).all()
        and (rows[:, 1] == _POINT_ENTRY - 2).all()
        and (fields[:, :, 0] == _POINT_TAGS).all()
    ):
        return None
    return np.ascontiguousarray(fields[:, :, 1:]).view("<f8")[..., 0]


def _field_offset(raw: bytes, field: int) -> int:
    """Offset of the first occurrence of `field` in a serialized message, walking the fields before it."""
    pos, end = 0, len(raw)
    while pos < end:
        tag, after = (raw[pos], pos + 1) if raw[pos] < 0x80 else _varint(raw, pos)
        if tag >> 3 == field:
            return pos
        wire, pos = tag & 7, after
        if wire == 0:
            _, pos = _varint(raw, pos)
        elif wire == 1:
            pos += 8
        elif wire == 5:
            pos += 4
        elif wire == 2:
            length, pos = _varint(raw, pos)
            pos += length
        else:
            return -1
    return -1


def _varint(raw: bytes, pos: int) -> tuple[int, int]:
    value, shift = 0, 0
    while pos < len(raw):
        byte = raw[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7
    return -1, len(raw)


def _index_of(feature_ids: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Polyline index of each wanted feature id, -1 where the map lacks it."""
    if feature_ids.size == 0:
        return np.full(wanted.shape, -1, np.int64)
    order = np.argsort(feature_ids, kind="stable")
    pos = np.clip(np.searchsorted(feature_ids, wanted, sorter=order), 0, feature_ids.size - 1)
    found = order[pos]
    return np.where(feature_ids[found] == wanted, found, -1)


def _lane_edges(raw: np.ndarray, feature_ids: np.ndarray) -> np.ndarray:
    """Rows (lane index, other feature id, relation) -> (lane index, other lane index, relation)."""
    other = _index_of(feature_ids, raw[:, 1])
    keep = other >= 0  # connections to features outside this scenario's map are dropped
    return np.stack([raw[keep, 0], other[keep], raw[keep, 2]], -1).astype(np.int32)


def _signals(msg: Any, steps: int, origin: np.ndarray, feature_ids: np.ndarray) -> dict[str, np.ndarray]:
    """Dense [T, S] signal states over the union of signalled lanes, with valid masks."""
    dynamic = msg.dynamic_map_states
    counts = np.array([len(d.lane_states) for d in dynamic], np.int64)
    if counts.sum() == 0:
        return {}
    buf, starts, ends = concat([s for d in dynamic for s in d.lane_states])
    f = decode_messages(buf, starts, ends, _LANE_STATE_FIELDS)
    step = np.repeat(np.arange(len(counts)), counts)
    keep = step < steps
    lane_id, state = f[1][0][keep], f[2][0][keep]
    stop_span, has_stop = f[3][0][keep], f[3][1][keep]
    step = step[keep]
    lanes, column = np.unique(lane_id, return_inverse=True)
    signal_state = np.zeros((steps, lanes.size), np.int8)
    signal_valid = np.zeros((steps, lanes.size), bool)
    signal_state[step, column] = np.where((state >= 0) & (state < len(SignalState)), state, SignalState.UNKNOWN)
    signal_valid[step, column] = True
    stop = np.zeros((lanes.size, 3), np.float32)
    if has_stop.any():
        p = decode_messages(buf, stop_span[has_stop, 0], stop_span[has_stop, 1], _POINT_FIELDS)
        rows = np.nonzero(has_stop)[0]
        first = np.full(lanes.size, rows.size, np.int64)
        np.minimum.at(first, column[rows], np.arange(rows.size))  # the first observed: nothing from later steps
        got = first < rows.size
        pick = first[got]
        stop[got] = np.stack([p[1][0][pick] - origin[0], p[2][0][pick] - origin[1], p[3][0][pick]], -1)
    return {
        "signal_lane": _index_of(feature_ids, lanes).astype(np.int32),
        "signal_state": signal_state,
        "signal_valid": signal_valid,
        "signal_stop_point": stop,
    }
