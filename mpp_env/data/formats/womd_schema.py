"""The project's own WOMD `Scenario` protobuf schema, built in Python from the published field numbers.

No `.proto` compile step and no Waymo package: descriptors are assembled with `descriptor_pb2` from the
table below (see ../shared/formats/womd_scenario.md). Enums are declared as int32 (same wire format)
so that values newer than this table survive and are mapped by the reader. Two variants:
  - `full`:  every message as in the dataset (for inspection and tests);
  - `bulk`:  the hot repeated submessages (ObjectState, MapPoint, TrafficSignalLaneState, lane neighbours
             and boundaries) declared as
             `bytes` (the same length-delimited wire format), so the C parser hands them over unparsed
             and `mpp_env.data.formats.wire` decodes thousands of them at once with numpy.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

_F = descriptor_pb2.FieldDescriptorProto
_OPT, _REP = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED
_SCALARS = {
    "double": _F.TYPE_DOUBLE,
    "float": _F.TYPE_FLOAT,
    "int32": _F.TYPE_INT32,
    "int64": _F.TYPE_INT64,
    "bool": _F.TYPE_BOOL,
    "string": _F.TYPE_STRING,
    "bytes": _F.TYPE_BYTES,
}

# message -> [(number, name, label, type)]; a type that is not a scalar names a message.
MESSAGES: dict[str, list[tuple[int, str, int, str]]] = {
    "MapPoint": [(1, "x", _OPT, "double"), (2, "y", _OPT, "double"), (3, "z", _OPT, "double")],
    "ObjectState": [
        (2, "center_x", _OPT, "double"),
        (3, "center_y", _OPT, "double"),
        (4, "center_z", _OPT, "double"),
        (5, "length", _OPT, "float"),
        (6, "width", _OPT, "float"),
        (7, "height", _OPT, "float"),
        (8, "heading", _OPT, "float"),
        (9, "velocity_x", _OPT, "float"),
        (10, "velocity_y", _OPT, "float"),
        (11, "valid", _OPT, "bool"),
    ],
    "Track": [(1, "id", _OPT, "int32"), (2, "object_type", _OPT, "int32"), (3, "states", _REP, "ObjectState")],
    "RequiredPrediction": [(1, "track_index", _OPT, "int32"), (2, "difficulty", _OPT, "int32")],
    "TrafficSignalLaneState": [
        (1, "lane", _OPT, "int64"),
        (2, "state", _OPT, "int32"),
        (3, "stop_point", _OPT, "MapPoint"),
    ],
    "DynamicMapState": [(1, "lane_states", _REP, "TrafficSignalLaneState")],
    "BoundarySegment": [
        (1, "lane_start_index", _OPT, "int32"),
        (2, "lane_end_index", _OPT, "int32"),
        (3, "boundary_feature_id", _OPT, "int64"),
        (4, "boundary_type", _OPT, "int32"),
    ],
    "LaneNeighbor": [
        (1, "feature_id", _OPT, "int64"),
        (2, "self_start_index", _OPT, "int32"),
        (3, "self_end_index", _OPT, "int32"),
        (4, "neighbor_start_index", _OPT, "int32"),
        (5, "neighbor_end_index", _OPT, "int32"),
        (6, "boundaries", _REP, "BoundarySegment"),
    ],
    "LaneCenter": [
        (1, "speed_limit_mph", _OPT, "double"),
        (2, "type", _OPT, "int32"),
        (3, "interpolating", _OPT, "bool"),
        (8, "polyline", _REP, "MapPoint"),
        (9, "entry_lanes", _REP, "int64"),
        (10, "exit_lanes", _REP, "int64"),
        (11, "left_neighbors", _REP, "LaneNeighbor"),
        (12, "right_neighbors", _REP, "LaneNeighbor"),
        (13, "left_boundaries", _REP, "BoundarySegment"),
        (14, "right_boundaries", _REP, "BoundarySegment"),
    ],
    "RoadLine": [(1, "type", _OPT, "int32"), (2, "polyline", _REP, "MapPoint")],
    "RoadEdge": [(1, "type", _OPT, "int32"), (2, "polyline", _REP, "MapPoint")],
    "StopSign": [(1, "lane", _REP, "int64"), (2, "position", _OPT, "MapPoint")],
    "Crosswalk": [(1, "polygon", _REP, "MapPoint")],
    "SpeedBump": [(1, "polygon", _REP, "MapPoint")],
    "Driveway": [(1, "polygon", _REP, "MapPoint")],
    "MapFeature": [
        (1, "id", _OPT, "int64"),
        (3, "lane", _OPT, "LaneCenter"),
        (4, "road_line", _OPT, "RoadLine"),
        (5, "road_edge", _OPT, "RoadEdge"),
        (7, "stop_sign", _OPT, "StopSign"),
        (8, "crosswalk", _OPT, "Crosswalk"),
        (9, "speed_bump", _OPT, "SpeedBump"),
        (10, "driveway", _OPT, "Driveway"),
    ],
    "Scenario": [
        (5, "scenario_id", _OPT, "string"),
        (1, "timestamps_seconds", _REP, "double"),
        (10, "current_time_index", _OPT, "int32"),
        (2, "tracks", _REP, "Track"),
        (7, "dynamic_map_states", _REP, "DynamicMapState"),
        (8, "map_features", _REP, "MapFeature"),
        (6, "sdc_track_index", _OPT, "int32"),
        (4, "objects_of_interest", _REP, "int32"),
        (11, "tracks_to_predict", _REP, "RequiredPrediction"),
    ],
}
# MapFeature's oneof `feature_data` (field numbers 3..10).
MAP_FEATURE_ONEOF = ("lane", "road_line", "road_edge", "stop_sign", "crosswalk", "speed_bump", "driveway")
# Submessages the bulk variant leaves as bytes: the repeated ones decoded thousands at a time.
BULK_AS_BYTES = {"ObjectState", "MapPoint", "TrafficSignalLaneState", "LaneNeighbor", "BoundarySegment"}


def _file_proto(package: str, as_bytes: set[str]) -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name=f"{package.replace('.', '/')}.proto", package=package)
    fdp.syntax = "proto2"
    for name, fields in MESSAGES.items():
        msg = fdp.message_type.add(name=name)
        for number, fname, label, ftype in fields:
            field = msg.field.add(name=fname, number=number, label=label)
            if ftype in _SCALARS:
                field.type = _SCALARS[ftype]
            elif ftype in as_bytes:
                field.type = _F.TYPE_BYTES
            else:
                field.type = _F.TYPE_MESSAGE
                field.type_name = f".{package}.{ftype}"
            if name == "MapFeature" and fname in MAP_FEATURE_ONEOF:
                field.oneof_index = 0
        if name == "MapFeature":
            msg.oneof_decl.add(name="feature_data")
    return fdp


@lru_cache(maxsize=2)
def message_classes(variant: str = "bulk") -> dict[str, Any]:
    """Message classes of a schema variant (`full` or `bulk`), by message name."""
    if variant not in ("full", "bulk"):
        raise ValueError(f"unknown WOMD schema variant {variant!r}; use 'full' or 'bulk'")
    package = f"mpp_env.womd_{variant}"
    pool = descriptor_pool.DescriptorPool()
    pool.Add(_file_proto(package, BULK_AS_BYTES if variant == "bulk" else set()))
    return {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{package}.{name}")) for name in MESSAGES}


def scenario_class(variant: str = "bulk") -> Any:
    """The `Scenario` message class of a schema variant."""
    return message_classes(variant)["Scenario"]
