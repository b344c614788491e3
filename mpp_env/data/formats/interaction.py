"""INTERACTION dataset reader: track CSVs + the scene's Lanelet2 `.osm` map.

A recording of minutes becomes many fixed-length scenarios: windows of
history_steps + 1 + future_steps frames (default 10 + 1 + 30 at 10 Hz, the benchmark's 1 s / 3 s
split) every `stride` frames from the recording's first frame. Vehicles observed over a whole
window are its tracks_to_predict. The data is drone-recorded, so there is no AV: sdc_index = -1.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from mpp_env.data.enums import LaneRelation, ObjectType, PolylineType
from mpp_env.data.formats import RecordError
from mpp_env.data.formats.lane_geometry import align_to, centerlines_from_boundaries
from mpp_env.data.scenario import Scenario, polylines_from_list

NAME = "interaction"
EARTH_RADIUS = 6378137.0  # spherical Mercator, as the dataset's own tools project lat/lon
VEHICLE_COLUMNS = ("track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy", "psi_rad",
                   "length", "width")
PEDESTRIAN_COLUMNS = ("track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy")
COLUMN_TYPES = {"track_id": pa.string(), "agent_type": pa.string(), "frame_id": pa.int64(),
                "timestamp_ms": pa.int64(), **{c: pa.float64() for c in ("x", "y", "vx", "vy", "psi_rad", "length",
                                                                          "width")}}
VEHICLE_HEIGHT = 1.5  # the CSVs give length and width only
PEDESTRIAN_SIZE = (0.8, 0.8, 1.7)  # pedestrian/bicycle tracks have no size
HEADING_MIN_SPEED = 0.2  # m/s: below this a pedestrian keeps its last heading from velocity
PEDESTRIAN_ID_OFFSET = 1_000_000  # track 'P12' -> 1000012; vehicle ids are small integers
SUCCESSOR_TOLERANCE = 0.5  # m between one lanelet's end and the next one's start

AGENT_TYPES: dict[str, ObjectType] = {
    "car": ObjectType.VEHICLE,
    "truck": ObjectType.VEHICLE,
    "bus": ObjectType.VEHICLE,
    "van": ObjectType.VEHICLE,
    "motorcycle": ObjectType.CYCLIST,
    "bicycle": ObjectType.CYCLIST,
    "pedestrian": ObjectType.PEDESTRIAN,
    "pedestrian/bicycle": ObjectType.PEDESTRIAN,
}
LANELET_SUBTYPES: dict[str, PolylineType] = {
    "road": PolylineType.LANE_SURFACE_STREET,
    "play_street": PolylineType.LANE_SURFACE_STREET,
    "emergency_lane": PolylineType.LANE_SURFACE_STREET,
    "bus_lane": PolylineType.LANE_SURFACE_STREET,
    "highway": PolylineType.LANE_FREEWAY,
    "bicycle_lane": PolylineType.LANE_BIKE,
    "crosswalk": PolylineType.CROSSWALK,
}
SKIPPED_LANELET_SUBTYPES = {"walkway", "stairs", "parking"}  # not driven on
EDGE_WAYS = {"curbstone", "road_border", "guard_rail", "wall", "fence", "keepout"}
STOP_SIGN_SUBTYPES = {"usr1-1", "de206", "stop"}


# ---- discovery -----------------------------------------------------------------------------
def discover(path: Path) -> list[Path]:
    """A file given alone (read_unit checks it is a track CSV), or every folder under `path` holding track CSVs."""
    path = Path(path)
    if path.is_file():
        return [path]
    return sorted({p.parent for p in path.rglob("*_tracks_*.csv")})


def read_unit(
    unit: Path,
    map: str | Path | None = None,
    history_steps: int = 10,
    future_steps: int = 30,
    stride: int = 10,
    min_tracks_to_predict: int = 1,
    projection: str = "utm",
    **_: Any,
) -> Iterator[Scenario | RecordError]:
    """Every window scenario of every recording (vehicle_tracks_X.csv + pedestrian_tracks_X.csv) in a unit.

    Options: `map` (.osm for CSVs given alone), window `history_steps`/`future_steps`/`stride`,
    `min_tracks_to_predict` (windows with fewer fully observed vehicles are skipped), `projection`
    of the map's lat/lon: "utm" (default, the INTERACTION tools' frame) or "mercator".
    """
    unit = Path(unit)
    if min(history_steps, future_steps) < 0 or stride < 1:
        raise ValueError("history_steps and future_steps must be >= 0 and stride >= 1")
    if projection not in PROJECTIONS:
        raise ValueError(f"projection must be one of {', '.join(PROJECTIONS)}, got {projection!r}")
    found = recordings(unit)
    for files in found.values():  # a file of another format is refused before any map is looked for
        for kind, path in files.items():
            check_header(path, VEHICLE_COLUMNS if kind == "vehicle" else PEDESTRIAN_COLUMNS)
    map_path = find_map(unit, map)
    lanelet_map = read_lanelet_map(map_path, projection)
    scene = unit.parent.name if unit.is_file() else unit.name
    for recording, files in found.items():
        tracks = read_tracks(files)
        yield from windows(tracks, lanelet_map, f"{scene}-{recording}", history_steps, future_steps, stride,
                           min_tracks_to_predict)


def find_map(unit: Path, map_option: str | Path | None) -> Path:
    """The `map` option, else the one .osm beside the CSVs, else the dataset layout's maps/<scene>.osm."""
    if map_option is not None:
        path = Path(map_option)
        if not path.is_file():
            raise RecordError(path, None, "map file (the `map` option) does not exist")
        return path
    folder = unit.parent if unit.is_file() else unit
    found = sorted(folder.glob("*.osm"))
    if len(found) == 1:
        return found[0]
    if len(found) > 1:
        raise RecordError(folder, None, f"{len(found)} .osm maps here; name one with the `map` option")
    layout = folder.parent.parent / "maps" / f"{folder.name}.osm"  # recorded_trackfiles/<scene>/ + maps/
    if layout.is_file():
        return layout
    raise RecordError(folder, None, "no Lanelet2 .osm map beside the track CSVs; pass one with the `map` option")


def recordings(unit: Path) -> dict[str, dict[str, Path]]:
    """Recording name -> {'vehicle': csv, 'pedestrian': csv} (either may be absent)."""
    files = [unit] if unit.is_file() else sorted(unit.glob("*_tracks_*.csv"))
    out: dict[str, dict[str, Path]] = {}
    for f in files:
        kind, _, rest = f.stem.partition("_tracks_")
        kind = "pedestrian" if kind.startswith("pedestrian") else "vehicle"
        out.setdefault(rest or f.stem, {})[kind] = f
    return out


# ---- tracks --------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrackGrid:
    """One recording's tracks on a dense [N, F] frame grid (global metric coordinates)."""

    first_frame: int
    dt: float
    xy: np.ndarray  # [N, F, 2] float64
    velocity: np.ndarray  # [N, F, 2]
    heading: np.ndarray  # [N, F]
    size: np.ndarray  # [N, F, 3]
    valid: np.ndarray  # [N, F]
    object_type: np.ndarray  # [N]
    track_id: np.ndarray  # [N]


def check_header(path: Path, columns: tuple[str, ...]) -> None:
    """Refuse a file whose first line is not a CSV header holding `columns` (RecordError naming what was expected)."""
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError as e:
        raise RecordError(path, None, f"cannot read file ({e.strerror or e})") from e
    try:
        header = [c.strip().strip('"') for c in head.decode("utf-8").splitlines()[0].split(",")] if head else []
    except UnicodeDecodeError:
        header = []
    if len(header) < 2:
        raise RecordError(path, None, "not an INTERACTION track CSV (expected a header line with columns "
                          f"{', '.join(columns)})")
    missing = [c for c in columns if c not in header]
    if missing:
        raise RecordError(path, None, f"missing CSV column {missing[0]!r} (needs {', '.join(columns)}; "
                          "expected an INTERACTION track CSV)")


def read_csv(path: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The named columns of a track CSV; a missing column or bad value is a RecordError with its row."""
    options = pacsv.ConvertOptions(column_types=COLUMN_TYPES)
    try:
        table = pacsv.read_csv(path, read_options=pacsv.ReadOptions(use_threads=False), convert_options=options)
    except (OSError, pa.ArrowException) as e:
        row = re.search(r"Row #(\d+)", str(e))
        raise RecordError(path, f"row {row.group(1)}" if row else None, f"malformed CSV ({e})") from e
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise RecordError(path, None, f"missing CSV column {missing[0]!r} (needs {', '.join(columns)})")
    out = {}
    for c in columns:
        col = table.column(c)
        if col.null_count:
            row = int(np.flatnonzero(col.is_null().to_numpy(zero_copy_only=False))[0])
            raise RecordError(path, f"row {row + 2}", f"column {c!r} is empty")
        if c not in ("track_id", "agent_type") and not pa.types.is_integer(col.type) and not pa.types.is_floating(
            col.type
        ):
            raise RecordError(path, None, f"column {c!r} is not numeric ({col.type})")
        out[c] = col.to_numpy(zero_copy_only=False)
    return out


def _track_numbers(names: np.ndarray) -> np.ndarray:
    out = np.empty(len(names), np.int64)
    for i, name in enumerate(names):
        text = str(name)
        if text.isdigit():
            out[i] = int(text)
        elif text[:1] == "P" and text[1:].isdigit():
            out[i] = PEDESTRIAN_ID_OFFSET + int(text[1:])
        else:
            out[i] = -1 - zlib.crc32(text.encode())
    return out


def read_tracks(files: dict[str, Path]) -> TrackGrid:
    """A recording's vehicle and pedestrian CSVs -> one dense TrackGrid (vectorised scatter)."""
    parts = []
    for kind, columns in (("vehicle", VEHICLE_COLUMNS), ("pedestrian", PEDESTRIAN_COLUMNS)):
        if kind in files:
            rows = read_csv(files[kind], columns)
            for c in ("x", "y", "vx", "vy", "psi_rad"):  # sizes: formats.sizes repairs them
                if c in rows and not np.isfinite(rows[c].astype(np.float64)).all():
                    bad = int(np.flatnonzero(~np.isfinite(rows[c].astype(np.float64)))[0])
                    raise RecordError(files[kind], f"row {bad + 2}", f"column {c!r} is not finite")
            parts.append((kind, files[kind], rows))
    if not parts:
        raise RecordError(next(iter(files.values())), None, "no track rows")
    names = np.concatenate([r["track_id"].astype(str) for _, _, r in parts])
    frames = np.concatenate([r["frame_id"].astype(np.int64) for _, _, r in parts])
    stamps = np.concatenate([r["timestamp_ms"].astype(np.float64) for _, _, r in parts])
    n_rows = len(names)
    is_ped = np.concatenate([np.full(len(r["track_id"]), k == "pedestrian") for k, _, r in parts])
    xy = np.concatenate([np.stack([r["x"], r["y"]], 1).astype(np.float64) for _, _, r in parts])
    vel = np.concatenate([np.stack([r["vx"], r["vy"]], 1).astype(np.float64) for _, _, r in parts])
    psi = np.concatenate([r.get("psi_rad", np.zeros(len(r["x"]))).astype(np.float64) for _, _, r in parts])
    length = np.concatenate([r.get("length", np.zeros(len(r["x"]))).astype(np.float64) for _, _, r in parts])
    width = np.concatenate([r.get("width", np.zeros(len(r["x"]))).astype(np.float64) for _, _, r in parts])
    types = np.concatenate([r["agent_type"].astype(str) for _, _, r in parts])
    if n_rows == 0:
        raise RecordError(parts[0][1], None, "no track rows")

    first_frame = int(frames.min())
    num_frames = int(frames.max()) - first_frame + 1
    span = frames.max() - frames.min()
    dt = round(float((stamps.max() - stamps.min()) / span) / 1000.0, 6) if span > 0 else 0.1
    if not dt > 0:
        raise RecordError(parts[0][1], None, "timestamp_ms does not increase with frame_id")

    uniq, first_row, row_track = np.unique(names, return_index=True, return_inverse=True)
    col = frames - first_frame
    flat = row_track * num_frames + col
    counts = np.bincount(flat, minlength=len(uniq) * num_frames)
    if (counts > 1).any():
        dup = int(np.flatnonzero(counts > 1)[0])
        path = parts[0][1] if len(parts) == 1 else f"{parts[0][1]} + {parts[1][1]}"
        raise RecordError(path, f"track {uniq[dup // num_frames]}",
                          f"duplicate rows for frame {dup % num_frames + first_frame}")

    n = len(uniq)
    valid = np.zeros((n, num_frames), bool)
    valid[row_track, col] = True
    grid_xy = np.zeros((n, num_frames, 2))
    grid_xy[row_track, col] = xy
    grid_vel = np.zeros((n, num_frames, 2))
    grid_vel[row_track, col] = vel
    ped = is_ped[first_row]
    grid_psi = np.zeros((n, num_frames))
    grid_psi[row_track, col] = psi
    grid_psi[ped] = heading_from_velocity(grid_vel[ped], valid[ped])
    size = np.zeros((n, num_frames, 3))
    size[row_track, col] = np.stack([length, width, np.full(n_rows, VEHICLE_HEIGHT)], 1)
    size[ped] = np.where(valid[ped][..., None], np.array(PEDESTRIAN_SIZE), 0.0)
    track_types = types[first_row]
    fallback = np.where(ped, int(ObjectType.PEDESTRIAN), int(ObjectType.VEHICLE))
    object_type = np.array([AGENT_TYPES.get(t, f) for t, f in zip(track_types, fallback)], np.int8)
    return TrackGrid(first_frame, dt, grid_xy, grid_vel, grid_psi, size, valid, object_type, _track_numbers(uniq))


def heading_from_velocity(velocity: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Heading [N, F] from the velocity direction, held forward through slow steps (causal).

    A slow step keeps the heading of the last step faster than HEADING_MIN_SPEED; before a track's
    first such step it takes its own velocity's direction (0 when standing still). Nothing is taken
    from a later step: a state never carries information from after its timestamp.
    """
    n, f = valid.shape
    raw = np.arctan2(velocity[..., 1], velocity[..., 0])
    reliable = valid & (np.linalg.norm(velocity, axis=-1) > HEADING_MIN_SPEED)
    steps = np.broadcast_to(np.arange(f), (n, f))
    last = np.maximum.accumulate(np.where(reliable, steps, -1), axis=1)
    held = np.take_along_axis(raw, np.maximum(last, 0), axis=1)
    heading = np.where(last >= 0, held, raw)
    return np.where(valid, heading, 0.0)


# ---- windows -------------------------------------------------------------------------------
def windows(tracks: TrackGrid, lanelet_map: dict[str, Any], scene: str, history_steps: int, future_steps: int,
            stride: int, min_tracks_to_predict: int) -> Iterator[Scenario]:
    """Fixed-length scenarios cut from a recording every `stride` frames from its first frame."""
    length = history_steps + 1 + future_steps
    origin = lanelet_map["origin"]
    map_arrays = lanelet_map["arrays"]
    num_frames = tracks.valid.shape[1]
    for start in range(0, num_frames - length + 1, stride):
        window = slice(start, start + length)
        valid = tracks.valid[:, window]
        present = np.flatnonzero(valid.any(1))
        full = valid[present].all(1) & (tracks.object_type[present] == ObjectType.VEHICLE)
        if full.sum() < min_tracks_to_predict or len(present) == 0:
            continue
        v = valid[present]
        first_frame = tracks.first_frame + start
        yield Scenario(
            scenario_id=f"interaction-{scene}-{first_frame}",
            source=NAME,
            dt=tracks.dt,
            current_index=history_steps,
            sdc_index=-1,
            xy=np.where(v[..., None], tracks.xy[present, window] - origin, 0.0),
            z=np.zeros(v.shape, np.float32),
            heading=tracks.heading[present, window],
            velocity=tracks.velocity[present, window],
            size=tracks.size[present, window],
            valid=v,
            object_type=tracks.object_type[present],
            track_id=tracks.track_id[present],
            tracks_to_predict=np.flatnonzero(full).astype(np.int32),
            origin=origin,
            **map_arrays,
            metadata={"scene": scene, "first_frame": first_frame, "map": lanelet_map["name"]},
        )


# ---- Lanelet2 map --------------------------------------------------------------------------
def lat_lon_to_metres(lat_deg: np.ndarray, lon_deg: np.ndarray) -> np.ndarray:
    """Spherical Mercator: x = R lon, y = R ln(tan(pi/4 + lat/2)) (radians), R = 6378137 m.

    The formula of ../shared/data/real/README.md; at the sample's latitude it puts the map about
    5.6 m north of the tracks, so it is the `projection="mercator"` option, not the default.
    """
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    return np.stack([EARTH_RADIUS * lon, EARTH_RADIUS * np.log(np.tan(np.pi / 4 + lat / 2))], -1)


def transverse_mercator(lat_deg: np.ndarray, lon_deg: np.ndarray, central_lon_deg: float) -> np.ndarray:
    """WGS84 transverse Mercator (UTM scale 0.9996, no false easting), Snyder's series: mm-accurate within a zone."""
    a, f, k0 = EARTH_RADIUS, 1 / 298.257223563, 0.9996
    e2 = f * (2 - f)
    ep2 = e2 / (1 - e2)
    e4, e6 = e2 * e2, e2 * e2 * e2
    phi = np.radians(np.asarray(lat_deg, np.float64))
    lam = np.radians(np.asarray(lon_deg, np.float64) - central_lon_deg)
    n = a / np.sqrt(1 - e2 * np.sin(phi) ** 2)
    t = np.tan(phi) ** 2
    c = ep2 * np.cos(phi) ** 2
    big_a = lam * np.cos(phi)
    m = a * (
        (1 - e2 / 4 - 3 * e4 / 64 - 5 * e6 / 256) * phi
        - (3 * e2 / 8 + 3 * e4 / 32 + 45 * e6 / 1024) * np.sin(2 * phi)
        + (15 * e4 / 256 + 45 * e6 / 1024) * np.sin(4 * phi)
        - (35 * e6 / 3072) * np.sin(6 * phi)
    )  # meridian arc length
    x = k0 * n * (big_a + (1 - t + c) * big_a**3 / 6 + (5 - 18 * t + t * t + 72 * c - 58 * ep2) * big_a**5 / 120)
    y = k0 * (m + n * np.tan(phi) * (big_a**2 / 2 + (5 - t + 9 * c + 4 * c * c) * big_a**4 / 24
                                     + (61 - 58 * t + t * t + 600 * c - 330 * ep2) * big_a**6 / 720))
    return np.stack([x, y], -1)


def utm_metres(lat_deg: np.ndarray, lon_deg: np.ndarray, origin: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Lat/lon -> metres as the INTERACTION tools project maps: UTM (WGS84) in the origin's zone, minus the origin.

    INTERACTION maps place their nodes around lat/lon (0, 0), zone 31; this matches the tracks' frame.
    """
    central = (int((origin[1] + 180) // 6) + 1) * 6 - 183
    lat0, lon0 = np.array([origin[0]]), np.array([origin[1]])
    return transverse_mercator(lat_deg, lon_deg, central) - transverse_mercator(lat0, lon0, central)[0]


PROJECTIONS = {"utm": utm_metres, "mercator": lat_lon_to_metres}


def way_type(tags: dict[str, str]) -> PolylineType | None:
    """PolylineType of a Lanelet2 line string from its type/subtype/color tags (None: not a map line)."""
    kind, sub, yellow = tags.get("type", ""), tags.get("subtype", ""), tags.get("color") == "yellow"
    if kind in ("line_thin", "line_thick"):
        table = {
            "dashed": (PolylineType.ROAD_LINE_BROKEN_SINGLE_YELLOW, PolylineType.ROAD_LINE_BROKEN_SINGLE_WHITE),
            "solid": (PolylineType.ROAD_LINE_SOLID_SINGLE_YELLOW, PolylineType.ROAD_LINE_SOLID_SINGLE_WHITE),
            "solid_solid": (PolylineType.ROAD_LINE_SOLID_DOUBLE_YELLOW, PolylineType.ROAD_LINE_SOLID_DOUBLE_WHITE),
            "dashed_solid": (PolylineType.ROAD_LINE_PASSING_DOUBLE_YELLOW, PolylineType.ROAD_LINE_SOLID_DOUBLE_WHITE),
            "solid_dashed": (PolylineType.ROAD_LINE_PASSING_DOUBLE_YELLOW, PolylineType.ROAD_LINE_SOLID_DOUBLE_WHITE),
            "dashed_dashed": (PolylineType.ROAD_LINE_BROKEN_DOUBLE_YELLOW, PolylineType.ROAD_LINE_BROKEN_SINGLE_WHITE),
        }
        pair = table.get(sub)
        return PolylineType.ROAD_LINE_UNKNOWN if pair is None else pair[0 if yellow else 1]
    if kind in EDGE_WAYS:
        return PolylineType.ROAD_EDGE_BOUNDARY
    if kind == "virtual":
        return PolylineType.ROAD_LINE_VIRTUAL
    if kind == "stop_line":
        return PolylineType.STOP_LINE
    if kind in ("pedestrian_marking", "zebra_marking"):
        return PolylineType.CROSSWALK
    if kind == "traffic_sign" and sub.lower() in STOP_SIGN_SUBTYPES:
        return PolylineType.STOP_SIGN
    if kind == "bike_marking":
        return PolylineType.ROAD_LINE_UNKNOWN
    return None


def parse_speed(text: str | None) -> float:
    """'15mph', '50', '30 km/h', 'de274-60' -> m/s (0 when absent); km/h unless mph is written."""
    if not text:
        return 0.0
    match = re.search(r"(\d+(?:\.\d+)?)\s*(mph|km/?h|kph)?\s*$", text.strip().lower())
    if not match:
        return 0.0
    value = float(match.group(1))
    return value * 0.44704 if match.group(2) == "mph" else value / 3.6


def read_lanelet_map(path: Path, projection: str = "utm") -> dict[str, Any]:
    """A Lanelet2 .osm -> {'arrays': flat polylines relative to 'origin', 'origin', 'name', 'extent'}.

    Lanelets give centrelines (boundaries resampled and averaged) and lane connectivity; every
    line string bounding a lanelet, and every stand-alone line of a known type, becomes a typed
    polyline; stop signs become points.
    """
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise RecordError(path, f"line {e.position[0]}", f"malformed OSM XML ({e})") from e
    except OSError as e:
        raise RecordError(path, None, f"cannot read map ({e})") from e

    node_ids, lat, lon = [], [], []
    for node in root.iter("node"):
        try:
            node_ids.append(int(node.attrib["id"]))
            lat.append(float(node.attrib["lat"]))
            lon.append(float(node.attrib["lon"]))
        except (KeyError, ValueError) as e:
            raise RecordError(path, f"node {node.attrib.get('id', '?')}", f"bad or missing id/lat/lon ({e})") from e
    if not node_ids:
        raise RecordError(path, None, "map has no nodes")
    node_xy = PROJECTIONS[projection](np.array(lat), np.array(lon))
    node_index = {nid: i for i, nid in enumerate(node_ids)}

    ways: dict[int, tuple[np.ndarray, dict[str, str]]] = {}
    for way in root.iter("way"):
        wid = int(way.attrib.get("id", -1))
        refs = [int(nd.attrib["ref"]) for nd in way.iter("nd")]
        missing = [r for r in refs if r not in node_index]
        if missing or not refs:
            raise RecordError(path, f"way {wid}", f"references missing node {missing[0]}" if missing else "no nodes")
        tags = {t.attrib.get("k", ""): t.attrib.get("v", "") for t in way.iter("tag")}
        ways[wid] = (node_xy[[node_index[r] for r in refs]], tags)

    relations = {}
    for rel in root.iter("relation"):
        rid = int(rel.attrib.get("id", -1))
        members = [(m.attrib.get("type"), int(m.attrib.get("ref", -1)), m.attrib.get("role"))
                   for m in rel.iter("member")]
        tags = {t.attrib.get("k", ""): t.attrib.get("v", "") for t in rel.iter("tag")}
        relations[rid] = (members, tags)

    lanes, crosswalks = [], []
    for rid, (members, tags) in relations.items():
        if tags.get("type") != "lanelet" or tags.get("subtype") in SKIPPED_LANELET_SUBTYPES:
            continue
        bounds = {}
        for kind, ref, role in members:
            if kind == "way" and role in ("left", "right"):
                if ref not in ways:
                    raise RecordError(path, f"relation {rid}", f"lanelet's {role} way {ref} is not in the map")
                bounds[role] = ref
        if set(bounds) != {"left", "right"}:
            raise RecordError(path, f"relation {rid}", "lanelet lacks a left or right way")
        speed = parse_speed(tags.get("speed_limit"))
        for kind, ref, _ in members:
            if kind == "relation" and ref in relations and relations[ref][1].get("subtype") == "speed_limit":
                reg = relations[ref][1]
                speed = speed or parse_speed(reg.get("sign_type") or reg.get("speed_limit"))
        entry = (rid, bounds["left"], bounds["right"], LANELET_SUBTYPES.get(tags.get("subtype", ""),
                                                                             PolylineType.LANE_UNDEFINED), speed)
        (crosswalks if entry[3] == PolylineType.CROSSWALK else lanes).append(entry)

    lines: list[np.ndarray] = []
    types: list[int] = []
    ids: list[int] = []
    limits: list[float] = []
    lefts, rights = [], []
    for _, left, right, _, _ in lanes:
        left_pts, right_pts = oriented_bounds(ways[left][0], ways[right][0])
        lefts.append(left_pts)
        rights.append(right_pts)
    lines += centerlines_from_boundaries(lefts, rights)
    types += [int(t) for *_, t, _ in lanes]
    ids += [rid for rid, *_ in lanes]
    limits += [s for *_, s in lanes]
    for rid, left, right, _, _ in crosswalks:
        lines.append(np.concatenate([ways[left][0], align_to(ways[left][0], ways[right][0])[::-1]]))
        types.append(int(PolylineType.CROSSWALK))
        ids.append(rid)
        limits.append(0.0)

    bound_ways = {w for _, left, right, _, _ in lanes + crosswalks for w in (left, right)}
    for wid, (pts, tags) in ways.items():
        ptype = way_type(tags)
        if wid in bound_ways:
            ptype = ptype or PolylineType.ROAD_LINE_UNKNOWN
        elif ptype is None or ptype == PolylineType.ROAD_LINE_VIRTUAL:
            continue  # a stand-alone virtual line (e.g. a free-space outline) marks nothing on the road
        if ptype == PolylineType.STOP_SIGN:
            pts = pts.mean(0, keepdims=True)
        lines.append(pts)
        types.append(int(ptype))
        ids.append(wid)
        limits.append(0.0)

    everything = np.concatenate(lines) if lines else node_xy
    origin = np.round(everything.mean(0))
    local = [p - origin for p in lines]
    arrays = polylines_from_list(local, types, ids)
    arrays["speed_limit"] = np.array(limits, np.float32)
    arrays["lane_edges"] = lanelet_edges(lefts, rights, [left for _, left, _, _, _ in lanes],
                                         [right for _, _, right, _, _ in lanes])
    extent = np.stack([everything.min(0) - origin, everything.max(0) - origin])
    return {"arrays": arrays, "origin": origin, "name": Path(path).name, "extent": extent}


def oriented_bounds(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both bounds in the lanelet's driving direction: the one in which `left` lies on the left.

    OSM ways may be stored either way round; Lanelet2 defines the direction by the sides.
    """
    right = align_to(left, right)
    direction = (left[-1] + right[-1] - left[0] - right[0])[:2]
    across = (left.mean(0) - right.mean(0))[:2]
    if direction[0] * across[1] - direction[1] * across[0] < 0:
        return left[::-1], right[::-1]
    return left, right


def lanelet_edges(lefts: list[np.ndarray], rights: list[np.ndarray], left_ways: list[int],
                  right_ways: list[int]) -> np.ndarray:
    """Lane edges between lanelets (indices 0..K-1 = their centreline polylines).

    Successor: a lanelet's end (left and right end points) meets another's start. Neighbour: the
    two share a boundary line string (my left is its right) and run the same way.
    """
    k = len(lefts)
    if k == 0:
        return np.zeros((0, 3), np.int32)
    start_l = np.array([p[0] for p in lefts])
    start_r = np.array([p[0] for p in rights])
    end_l = np.array([p[-1] for p in lefts])
    end_r = np.array([p[-1] for p in rights])
    meets = (np.linalg.norm(end_l[:, None] - start_l[None], axis=-1) < SUCCESSOR_TOLERANCE) & (
        np.linalg.norm(end_r[:, None] - start_r[None], axis=-1) < SUCCESSOR_TOLERANCE
    )
    np.fill_diagonal(meets, False)
    direction = (end_l + end_r - start_l - start_r) / 2.0
    same_way = direction @ direction.T > 0
    left_ways_a, right_ways_a = np.array(left_ways), np.array(right_ways)
    left_of = (left_ways_a[:, None] == right_ways_a[None]) & same_way  # [i, j]: j is i's left neighbour
    right_of = (right_ways_a[:, None] == left_ways_a[None]) & same_way
    rows = [
        np.c_[np.argwhere(meets), np.full(meets.sum(), LaneRelation.SUCCESSOR)],
        np.c_[np.argwhere(meets.T), np.full(meets.sum(), LaneRelation.PREDECESSOR)],
        np.c_[np.argwhere(left_of), np.full(left_of.sum(), LaneRelation.LEFT_NEIGHBOR)],
        np.c_[np.argwhere(right_of), np.full(right_of.sum(), LaneRelation.RIGHT_NEIGHBOR)],
    ]
    return np.concatenate(rows).astype(np.int32)
