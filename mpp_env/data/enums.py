"""The project's enums: object types, polyline (map feature) types, signal states, lane relations.

Every reader maps its source's types into these; `docs/type_mapping.md` holds the table.
Object types and signal states use the WOMD numbering so WOMD data maps one to one.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class ObjectType(IntEnum):
    """Agent type, WOMD numbering."""

    UNSET = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    OTHER = 4


class PolylineType(IntEnum):
    """Map feature type: lane centres by kind, road lines by marking, road edges, polygons, points."""

    UNSET = 0
    LANE_UNDEFINED = 1
    LANE_FREEWAY = 2
    LANE_SURFACE_STREET = 3
    LANE_BIKE = 4
    ROAD_LINE_UNKNOWN = 5
    ROAD_LINE_BROKEN_SINGLE_WHITE = 6
    ROAD_LINE_SOLID_SINGLE_WHITE = 7
    ROAD_LINE_SOLID_DOUBLE_WHITE = 8
    ROAD_LINE_BROKEN_SINGLE_YELLOW = 9
    ROAD_LINE_BROKEN_DOUBLE_YELLOW = 10
    ROAD_LINE_SOLID_SINGLE_YELLOW = 11
    ROAD_LINE_SOLID_DOUBLE_YELLOW = 12
    ROAD_LINE_PASSING_DOUBLE_YELLOW = 13
    ROAD_LINE_VIRTUAL = 14
    ROAD_EDGE_UNKNOWN = 15
    ROAD_EDGE_BOUNDARY = 16
    ROAD_EDGE_MEDIAN = 17
    STOP_SIGN = 18
    STOP_LINE = 19
    CROSSWALK = 20
    SPEED_BUMP = 21
    DRIVEWAY = 22
    DRIVABLE_AREA = 23


NUM_POLYLINE_TYPES = len(PolylineType)

LANE_TYPES = (
    PolylineType.LANE_UNDEFINED,
    PolylineType.LANE_FREEWAY,
    PolylineType.LANE_SURFACE_STREET,
    PolylineType.LANE_BIKE,
)
ROAD_LINE_TYPES = tuple(
    t for t in PolylineType if t.name.startswith("ROAD_LINE_")
)
ROAD_EDGE_TYPES = (
    PolylineType.ROAD_EDGE_UNKNOWN,
    PolylineType.ROAD_EDGE_BOUNDARY,
    PolylineType.ROAD_EDGE_MEDIAN,
)
# Closed polygons: the last point connects back to the first.
POLYGON_TYPES = (
    PolylineType.CROSSWALK,
    PolylineType.SPEED_BUMP,
    PolylineType.DRIVEWAY,
    PolylineType.DRIVABLE_AREA,
)
# WOMD road line enum (0..8) -> project enum.
WOMD_ROAD_LINE = (
    PolylineType.ROAD_LINE_UNKNOWN,
    PolylineType.ROAD_LINE_BROKEN_SINGLE_WHITE,
    PolylineType.ROAD_LINE_SOLID_SINGLE_WHITE,
    PolylineType.ROAD_LINE_SOLID_DOUBLE_WHITE,
    PolylineType.ROAD_LINE_BROKEN_SINGLE_YELLOW,
    PolylineType.ROAD_LINE_BROKEN_DOUBLE_YELLOW,
    PolylineType.ROAD_LINE_SOLID_SINGLE_YELLOW,
    PolylineType.ROAD_LINE_SOLID_DOUBLE_YELLOW,
    PolylineType.ROAD_LINE_PASSING_DOUBLE_YELLOW,
)
# WOMD lane type enum (0..3) -> project enum.
WOMD_LANE = LANE_TYPES
# WOMD road edge enum (0..2) -> project enum.
WOMD_ROAD_EDGE = ROAD_EDGE_TYPES


class SignalState(IntEnum):
    """Traffic signal state of a lane, WOMD numbering."""

    UNKNOWN = 0
    ARROW_STOP = 1
    ARROW_CAUTION = 2
    ARROW_GO = 3
    STOP = 4
    CAUTION = 5
    GO = 6
    FLASHING_STOP = 7
    FLASHING_CAUTION = 8


class LaneRelation(IntEnum):
    """Relation of edge (a, b, relation) in `Scenario.lane_edges`: b is a's ..."""

    SUCCESSOR = 0
    PREDECESSOR = 1
    LEFT_NEIGHBOR = 2
    RIGHT_NEIGHBOR = 3


def _mask(types: tuple[PolylineType, ...]) -> np.ndarray:
    mask = np.zeros(NUM_POLYLINE_TYPES, dtype=bool)
    mask[list(types)] = True
    return mask


IS_LANE = _mask(LANE_TYPES)
IS_ROAD_LINE = _mask(ROAD_LINE_TYPES)
IS_ROAD_EDGE = _mask(ROAD_EDGE_TYPES)
IS_POLYGON = _mask(POLYGON_TYPES)
