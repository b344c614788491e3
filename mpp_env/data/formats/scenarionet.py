"""ScenarioNet scenario-description pickles (Waymo, nuScenes, nuPlan, Argoverse 2, PG converters).

A pickle can run any callable it names, so scenario, `dataset_summary.pkl` and `dataset_mapping.pkl`
files are loaded only through `RestrictedUnpickler`. It resolves exactly the globals that
ScenarioNet's converters (scenarionet/converter/*, metadrive.scenario) write as data, from a fixed
table, and refuses every other global (RecordError; nothing named is imported or called):

  numpy arrays     numpy{,.core,._core}.multiarray._reconstruct, numpy.ndarray, numpy.dtype,
                   numpy.dtypes.*DType, numpy{.core,._core}.multiarray.scalar (numpy scalars such as
                   `map_height_diff`), numpy{.core,._core}.numeric._frombuffer (pickle protocol 5)
  containers       collections.defaultdict (metadata `num_moving_objects_each_type` is a
                   defaultdict(int)), collections.OrderedDict
  builtins         int, float, bool, complex, str, bytes, list, tuple, dict, set, frozenset, slice,
                   range: values and the default factories of those defaultdicts (Python 2 names
                   such as __builtin__.set / long resolve as the standard unpickler maps them)
  protocol 0-2     _codecs.encode, only with the latin-1 codec that those protocols use for bytes
  metadrive        metadrive.scenario.scenario_description.ScenarioDescription, a dict subclass
                   pickled by name before `to_dict()` was called: loaded as a plain dict

Never eval/exec/getattr/os/subprocess/copyreg or any module object: nothing in the table runs code
from the file beyond building these values. The mapping's entries must be bare file names in
folders inside the dataset folder (see `discover`).
"""

from __future__ import annotations

import _compat_pickle
import builtins
import codecs
import collections
import hashlib
import io
import os
import pickle
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from mpp_env.data.enums import LaneRelation, ObjectType, PolylineType, SignalState
from mpp_env.data.formats import RecordError
from mpp_env.data.scenario import Scenario, polylines_from_list

NAME = "scenarionet"
SUMMARY_FILE = "dataset_summary.pkl"
MAPPING_FILE = "dataset_mapping.pkl"
DEFAULT_CURRENT_INDEX = 10  # when metadata has no current_time_index: 1 s of history at 10 Hz
PICKLE_MAGIC = 0x80  # PROTO opcode: every pickle of protocol 2 or later starts with it


def _numpy_module(name: str) -> Any:
    """numpy._core.<name> (numpy >= 2), else numpy.core.<name>."""
    import importlib

    try:
        return importlib.import_module(f"numpy._core.{name}")
    except ImportError:  # pragma: no cover - numpy 1.x
        return importlib.import_module(f"numpy.core.{name}")


def _latin1_encode(text: str, encoding: str = "utf-8") -> bytes:
    """`_codecs.encode` as protocols 0-2 use it for bytes (latin-1 only; any other codec is refused)."""
    if not isinstance(text, str) or codecs.lookup(encoding).name != "iso8859-1":
        raise pickle.UnpicklingError(f"refused _codecs.encode with codec {encoding!r}: only latin-1 bytes load")
    return text.encode("latin-1")


_MULTIARRAY = _numpy_module("multiarray")
_NUMERIC = _numpy_module("numeric")
_NUMPY_PACKAGES = ("numpy.core", "numpy._core")
# (module, name) -> object: everything a ScenarioNet pickle legitimately names. Resolved from this
# table, never by importing the module text.
ALLOWED_GLOBALS: dict[tuple[str, str], Any] = {
    **{(f"{m}.multiarray", "_reconstruct"): _MULTIARRAY._reconstruct for m in _NUMPY_PACKAGES},
    **{(f"{m}.multiarray", "scalar"): _MULTIARRAY.scalar for m in _NUMPY_PACKAGES},
    **{(f"{m}.numeric", "_frombuffer"): _NUMERIC._frombuffer for m in _NUMPY_PACKAGES},
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("collections", "defaultdict"): collections.defaultdict,
    ("collections", "OrderedDict"): collections.OrderedDict,
    **{("builtins", n): getattr(builtins, n) for n in (
        "int", "float", "bool", "complex", "str", "bytes", "list", "tuple", "dict", "set", "frozenset", "slice",
        "range")},
    ("_codecs", "encode"): _latin1_encode,
    ("metadrive.scenario.scenario_description", "ScenarioDescription"): dict,
}
# numpy >= 1.25 pickles dtypes of the new DType classes as numpy.dtypes.<Name>DType.
for _name in dir(getattr(np, "dtypes", object())):
    if _name.endswith("DType"):
        ALLOWED_GLOBALS[("numpy.dtypes", _name)] = getattr(np.dtypes, _name)


class RefusedGlobal(pickle.UnpicklingError):
    """A pickle named a global outside ALLOWED_GLOBALS."""

    def __init__(self, module: str, name: str):
        self.qualname = f"{module}.{name}"
        super().__init__(f"refused global {self.qualname!r}: only numpy arrays and builtin containers may be loaded")


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only ALLOWED_GLOBALS; any other global raises RefusedGlobal."""

    def find_class(self, module: str, name: str) -> Any:
        key = (module, name)
        if key not in ALLOWED_GLOBALS:  # Python 2 names, mapped as pickle's own find_class maps them
            if key in _compat_pickle.NAME_MAPPING:
                key = _compat_pickle.NAME_MAPPING[key]
            elif module in _compat_pickle.IMPORT_MAPPING:
                key = (_compat_pickle.IMPORT_MAPPING[module], name)
        try:
            return ALLOWED_GLOBALS[key]
        except KeyError:
            raise RefusedGlobal(module, name) from None


def load_pickle(path: Path, what: str = "a ScenarioNet scenario description") -> Any:
    """The object in a pickle file, via RestrictedUnpickler; any failure is a RecordError for the file.

    `what` names the file kind the message says was expected.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise RecordError(path, None, f"cannot read file ({e.strerror or e})") from e
    if not data or data[0] != PICKLE_MAGIC:
        raise RecordError(path, None, f"not a pickle (expected {what} .pkl written by ScenarioNet)")
    try:
        return RestrictedUnpickler(io.BytesIO(data)).load()
    except RefusedGlobal as e:
        raise RecordError(path, 0, str(e)) from e
    except Exception as e:  # noqa: BLE001 - corrupt bytes raise anything from EOFError to MemoryError
        raise RecordError(path, 0, f"truncated or corrupt pickle ({type(e).__name__}: {e})") from e


# ---- discovery -----------------------------------------------------------------------------
def discover(path: Path) -> list[Path]:
    """Scenario pickles: those a dataset_mapping.pkl (else dataset_summary.pkl) lists, else every .pkl under `path`.

    A file named on its own is a unit whatever its name (read_unit checks it is a pickle). Entries of a
    mapping or summary must be bare file names in folders inside the dataset folder: any other entry
    (`../../etc/passwd`, an absolute path) refuses the whole listing with a RecordError.
    """
    path = Path(path)
    if path.is_file():
        if path.name in (SUMMARY_FILE, MAPPING_FILE):
            return discover(path.parent)
        return [path]
    if (path / MAPPING_FILE).is_file():
        listing = path / MAPPING_FILE
        mapping = load_pickle(listing, "a ScenarioNet dataset mapping (file name -> folder)")
        if not isinstance(mapping, dict):
            raise RecordError(listing, None, "dataset mapping is not a dict of file name -> folder")
        return [path / _inside(listing, name, folder) for name, folder in sorted(mapping.items(), key=_by_name)]
    if (path / SUMMARY_FILE).is_file():
        listing = path / SUMMARY_FILE
        summary = load_pickle(listing, "a ScenarioNet dataset summary (file name -> metadata)")
        if not isinstance(summary, dict):
            raise RecordError(listing, None, "dataset summary is not a dict keyed by file name")
        return [path / _inside(listing, name, "") for name in sorted(summary, key=str)]
    return sorted(p for p in path.rglob("*.pkl") if p.name not in (SUMMARY_FILE, MAPPING_FILE))


def _by_name(entry: tuple[Any, Any]) -> str:
    return str(entry[0])


def _inside(listing: Path, name: Any, folder: Any) -> str:
    """`folder/name` relative to the listing's folder, refused unless it stays inside that folder."""
    if not isinstance(name, str) or not isinstance(folder, str):
        raise RecordError(listing, f"entry {name!r}", f"entry {name!r} -> {folder!r} is not a pair of strings")
    bare = name not in ("", ".", "..") and "/" not in name and os.sep not in name and "\\" not in name
    relative = os.path.normpath(os.path.join(folder, name))
    if not bare or os.path.isabs(relative) or relative == ".." or relative.startswith(".." + os.sep):
        raise RecordError(listing, f"entry {name!r}",
                          f"entry {name!r} in folder {folder!r} points outside the dataset folder {listing.parent}; "
                          "entries must be file names in folders inside it (convert the folders it names directly)")
    return relative


def read_unit(unit: Path, **options: Any) -> Iterator[Scenario | RecordError]:
    """The one scenario of a pickle. Options: `current_index` when the metadata has none."""
    if not Path(unit).is_file():
        raise RecordError(unit, None, "listed in the dataset mapping but missing")
    yield read_scenario(unit, current_index=options.get("current_index"))


# ---- type tables ---------------------------------------------------------------------------
OBJECT_TYPES: dict[str, ObjectType] = {
    "UNSET": ObjectType.UNSET,
    "VEHICLE": ObjectType.VEHICLE,
    "PEDESTRIAN": ObjectType.PEDESTRIAN,
    "CYCLIST": ObjectType.CYCLIST,
    "OTHER": ObjectType.OTHER,
    "TRAFFIC_CONE": ObjectType.OTHER,
    "TRAFFIC_BARRIER": ObjectType.OTHER,
    "TRAFFIC_OBJECT": ObjectType.OTHER,
}
MAP_TYPES: dict[str, PolylineType] = {
    "LANE_SURFACE_STREET": PolylineType.LANE_SURFACE_STREET,
    "LANE_SURFACE_UNSTRUCTURE": PolylineType.LANE_SURFACE_STREET,
    "LANE_UNKNOWN": PolylineType.LANE_UNDEFINED,
    "LANE_FREEWAY": PolylineType.LANE_FREEWAY,
    "LANE_BIKE_LANE": PolylineType.LANE_BIKE,
    "UNKNOWN_LINE": PolylineType.ROAD_LINE_UNKNOWN,
    "ROAD_LINE_UNKNOWN": PolylineType.ROAD_LINE_UNKNOWN,
    **{t.name: t for t in PolylineType if t.name.startswith("ROAD_LINE_")},
    "UNKNOWN": PolylineType.ROAD_EDGE_UNKNOWN,
    "ROAD_EDGE_UNKNOWN": PolylineType.ROAD_EDGE_UNKNOWN,
    "ROAD_EDGE_BOUNDARY": PolylineType.ROAD_EDGE_BOUNDARY,
    "ROAD_EDGE_MEDIAN": PolylineType.ROAD_EDGE_MEDIAN,
    "ROAD_EDGE_SIDEWALK": PolylineType.ROAD_EDGE_BOUNDARY,
    "STOP_SIGN": PolylineType.STOP_SIGN,
    "CROSSWALK": PolylineType.CROSSWALK,
    "SPEED_BUMP": PolylineType.SPEED_BUMP,
    "DRIVEWAY": PolylineType.DRIVEWAY,
}
LANE_MAP_TYPES = {"LANE_SURFACE_STREET", "LANE_SURFACE_UNSTRUCTURE", "LANE_UNKNOWN", "LANE_FREEWAY", "LANE_BIKE_LANE"}
SIGNAL_STATES: dict[str, SignalState] = {
    **{f"LANE_STATE_{s.name}": s for s in SignalState},
    "TRAFFIC_LIGHT_RED": SignalState.STOP,
    "TRAFFIC_LIGHT_YELLOW": SignalState.CAUTION,
    "TRAFFIC_LIGHT_GREEN": SignalState.GO,
    "TRAFFIC_LIGHT_UNKNOWN": SignalState.UNKNOWN,
}
KMH = 1.0 / 3.6
MPH = 0.44704


# ---- helpers -------------------------------------------------------------------------------
def _get(path: Path, where: str, obj: Any, key: str) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise RecordError(path, 0, f"missing field {where}{key!r}")
    return obj[key]


def _array(path: Path, where: str, value: Any, length: int, width: int | None) -> np.ndarray:
    """A per-step array [T] or [T, width] (scalars and [T, 1] columns broadcast)."""
    try:
        arr = np.asarray(value, np.float64)
    except (TypeError, ValueError) as e:
        raise RecordError(path, 0, f"field {where} is not numeric ({e})") from e
    if width is None:
        if arr.ndim == 2 and arr.shape[1] == 1:
            arr = arr[:, 0]
        if arr.ndim == 0:
            arr = np.full(length, float(arr))
        if arr.shape != (length,):
            raise RecordError(path, 0, f"field {where} has shape {arr.shape}, expected ({length},)")
    elif arr.ndim != 2 or arr.shape[0] != length or arr.shape[1] < width:
        raise RecordError(path, 0, f"field {where} has shape {arr.shape}, expected ({length}, {width})")
    else:
        arr = arr[:, :width]
    return arr


def numeric_id(name: Any) -> int:
    """Track/feature id as int64: digit strings as themselves, anything else a stable 63-bit hash."""
    text = str(name)
    if text.lstrip("-").isdigit() and abs(int(text)) < 2**63:
        return int(text)
    return int.from_bytes(hashlib.blake2b(text.encode(), digest_size=8).digest(), "little") >> 1


# ---- scenario ------------------------------------------------------------------------------
def read_scenario(path: Path, current_index: int | None = None) -> Scenario:
    """One ScenarioNet pickle -> canonical Scenario."""
    path = Path(path)
    data = load_pickle(path)
    if not isinstance(data, dict):
        raise RecordError(path, 0, f"top level is {type(data).__name__}, expected a scenario dict")
    missing = [k for k in ("metadata", "tracks", "length", "map_features") if k not in data]
    if missing:
        raise RecordError(path, 0, f"not a ScenarioNet scenario description: no {', '.join(map(repr, missing))} "
                          "(expected a dict with id, version, length, metadata, tracks, map_features)")
    meta = _get(path, "", data, "metadata")
    tracks = _get(path, "", data, "tracks")
    if not isinstance(tracks, dict) or not tracks:
        raise RecordError(path, 0, "field 'tracks' is empty or not a dict")
    length = int(_get(path, "", data, "length"))

    names = list(tracks)
    n = len(names)
    xyz = np.zeros((n, length, 3))
    heading = np.zeros((n, length))
    velocity = np.zeros((n, length, 2))
    size = np.zeros((n, length, 3))
    valid = np.zeros((n, length), bool)
    object_type = np.zeros(n, np.int8)
    for i, name in enumerate(names):
        where = f"tracks[{name!r}]"
        track = tracks[name]
        state = _get(path, f"{where}.", track, "state")
        object_type[i] = OBJECT_TYPES.get(str(_get(path, f"{where}.", track, "type")), ObjectType.OTHER)
        pos = _array(path, f"{where}.state.position", _get(path, f"{where}.state.", state, "position"), length, 2)
        xyz[i, :, :2] = pos
        raw_pos = np.asarray(state["position"])
        if raw_pos.ndim == 2 and raw_pos.shape[1] >= 3:
            xyz[i, :, 2] = raw_pos[:, 2]
        heading[i] = _array(path, f"{where}.state.heading", _get(path, f"{where}.state.", state, "heading"),
                            length, None)
        if "velocity" in state:
            velocity[i] = _array(path, f"{where}.state.velocity", state["velocity"], length, 2)
        valid[i] = _array(path, f"{where}.state.valid", _get(path, f"{where}.state.", state, "valid"), length,
                          None) > 0.5
        for k, key in enumerate(("length", "width", "height")):
            if key in state:
                size[i, :, k] = _array(path, f"{where}.state.{key}", state[key], length, None)
    finite = np.isfinite(xyz).all(-1) & np.isfinite(heading) & np.isfinite(velocity).all(-1)  # sizes: formats.sizes
    if (valid & ~finite).any():
        i, t = np.argwhere(valid & ~finite)[0]
        raise RecordError(path, 0, f"track {names[i]!r} has a non-finite state at valid step {t}")

    sdc_name = meta.get("sdc_id")
    sdc_index = names.index(str(sdc_name)) if sdc_name is not None and str(sdc_name) in tracks else -1
    fallback = DEFAULT_CURRENT_INDEX if current_index is None else current_index
    current = int(meta.get("current_time_index", fallback))
    if not 0 <= current < length:
        raise RecordError(path, 0, f"current_time_index {current} outside [0, {length})")
    dt = _timestep(path, meta, length)

    index = {name: i for i, name in enumerate(names)}
    tracks_to_predict = _tracks_to_predict(meta, index, valid, object_type, current, sdc_index)
    objects_of_interest = np.array([index[str(o)] for o in meta.get("objects_of_interest") or ()
                                    if str(o) in index], np.int32)

    present = valid[:, current]
    anchor = sdc_index if sdc_index >= 0 and present[sdc_index] else (int(np.argmax(present)) if present.any() else -1)
    origin = np.round(xyz[anchor, current, :2]) if anchor >= 0 else np.round(xyz[valid][0, :2])
    local = np.where(valid[..., None], xyz[..., :2] - origin, 0.0)
    map_arrays, feature_index = _map(path, _get(path, "", data, "map_features"), origin)
    signals = _signals(path, data.get("dynamic_map_states") or {}, feature_index, length, origin)

    return Scenario(
        scenario_id=str(data.get("id", meta.get("scenario_id", path.stem))),
        source=NAME,
        dt=dt,
        current_index=current,
        sdc_index=sdc_index,
        xy=local.astype(np.float32),
        z=np.where(valid, xyz[..., 2], 0.0),
        heading=np.where(valid, heading, 0.0),
        velocity=np.where(valid[..., None], velocity, 0.0),
        size=np.where(valid[..., None], size, 0.0),
        valid=valid,
        object_type=object_type,
        track_id=np.array([numeric_id(name) for name in names], np.int64),
        tracks_to_predict=tracks_to_predict,
        objects_of_interest=objects_of_interest,
        origin=origin,
        **map_arrays,
        **signals,
        metadata={
            "dataset": str(meta.get("dataset", "")),
            "map": str(meta.get("map", "")),
            "sdc_id": str(sdc_name) if sdc_name is not None else "",
            "source_file": path.name,
        },
    )


def _timestep(path: Path, meta: dict, length: int) -> float:
    """dt from metadata `ts` (median step), else `timestep`/`sample_rate`, else 0.1 s."""
    ts = meta.get("ts")
    if ts is not None and np.size(ts) >= 2:
        steps = np.diff(np.asarray(ts, np.float64).reshape(-1))
        dt = round(float(np.median(steps)), 6)  # float32 timestamps: 0.0999999 -> 0.1
        if not (np.isfinite(dt) and dt > 0):
            raise RecordError(path, 0, "metadata 'ts' is not increasing")
        return dt
    for key in ("timestep", "sample_rate"):
        if key in meta:
            return float(meta[key])
    return 0.1


def _tracks_to_predict(meta: dict, index: dict[str, int], valid: np.ndarray, object_type: np.ndarray,
                       current: int, sdc_index: int) -> np.ndarray:
    """metadata tracks_to_predict (dict keyed by id, or a list of ids) when present.

    Otherwise: every vehicle, pedestrian and cyclist other than the SDC that is valid at the
    current step and at every later step.
    """
    listed = meta.get("tracks_to_predict")
    if listed:
        return np.array([index[str(k)] for k in listed if str(k) in index], np.int32)
    movers = np.isin(object_type, [ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST])
    keep = movers & valid[:, current:].all(1)
    if sdc_index >= 0:
        keep[sdc_index] = False
    return np.flatnonzero(keep).astype(np.int32)


def _points(path: Path, where: str, value: Any) -> np.ndarray:
    try:
        pts = np.asarray(value, np.float64)
    except (TypeError, ValueError) as e:
        raise RecordError(path, 0, f"field {where} is not numeric ({e})") from e
    if pts.ndim == 1 and pts.size in (2, 3):
        pts = pts[None]
    if pts.ndim != 2 or pts.shape[1] < 2 or not np.isfinite(pts).all():
        raise RecordError(path, 0, f"field {where} is not a finite [n, 2|3] point array (shape {pts.shape})")
    return pts


def _map(path: Path, features: Any, origin: np.ndarray) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """map_features -> flat polylines relative to origin, speed limits, lane edges."""
    if not isinstance(features, dict):
        raise RecordError(path, 0, "field 'map_features' is not a dict")
    lines, types, ids, limits, keys = [], [], [], [], []
    for key, feature in features.items():
        where = f"map_features[{key!r}]"
        kind = str(_get(path, f"{where}.", feature, "type"))
        ptype = MAP_TYPES.get(kind)
        if ptype is None:
            continue  # unknown feature kinds (e.g. future additions) are left out, not guessed
        if ptype == PolylineType.STOP_SIGN and "position" in feature:
            pts = _points(path, f"{where}.position", feature["position"])
        elif kind in LANE_MAP_TYPES or "polyline" in feature:
            pts = _points(path, f"{where}.polyline", _get(path, f"{where}.", feature, "polyline"))
        else:
            pts = _points(path, f"{where}.polygon", _get(path, f"{where}.", feature, "polygon"))
        pts = pts[:, :3] if pts.shape[1] >= 3 else np.pad(pts, ((0, 0), (0, 1)))
        pts[:, :2] -= origin
        lines.append(pts)
        types.append(int(ptype))
        ids.append(numeric_id(key))
        keys.append(str(key))
        if "speed_limit_kmh" in feature and feature["speed_limit_kmh"] is not None:
            limits.append(float(feature["speed_limit_kmh"]) * KMH)
        elif "speed_limit_mph" in feature and feature["speed_limit_mph"] is not None:
            limits.append(float(feature["speed_limit_mph"]) * MPH)
        else:
            limits.append(0.0)
    flat = polylines_from_list(lines, types, ids)
    feature_index = {k: i for i, k in enumerate(keys)}
    flat["speed_limit"] = np.nan_to_num(np.array(limits, np.float32), nan=0.0)
    flat["lane_edges"] = _lane_edges(features, keys, feature_index)
    return flat, feature_index


def _neighbour_ids(value: Any) -> list[str]:
    """Lane ids from a list of ids or of neighbour dicts ({'feature_id': ...})."""
    out = []
    for item in value or ():
        out.append(str(item.get("feature_id")) if isinstance(item, dict) else str(item))
    return out


def _lane_edges(features: dict, keys: list[str], feature_index: dict[str, int]) -> np.ndarray:
    rows: list[tuple[int, int, int]] = []
    for i, key in enumerate(keys):
        feature = features[key]
        for field, relation in (("exit_lanes", LaneRelation.SUCCESSOR), ("entry_lanes", LaneRelation.PREDECESSOR),
                                ("left_neighbor", LaneRelation.LEFT_NEIGHBOR),
                                ("right_neighbor", LaneRelation.RIGHT_NEIGHBOR)):
            rows += [(i, feature_index[j], int(relation)) for j in _neighbour_ids(feature.get(field))
                     if j in feature_index]
    return np.array(rows, np.int32).reshape(-1, 3)


def _signals(path: Path, states: Any, feature_index: dict[str, int], length: int,
             origin: np.ndarray) -> dict[str, np.ndarray]:
    """dynamic_map_states (traffic lights) -> per-step signal arrays."""
    if not isinstance(states, dict):
        raise RecordError(path, 0, "field 'dynamic_map_states' is not a dict")
    lights = [(k, v) for k, v in states.items() if isinstance(v, dict) and v.get("type", "TRAFFIC_LIGHT") ==
              "TRAFFIC_LIGHT"]
    s = len(lights)
    lane = np.full(s, -1, np.int32)
    state = np.zeros((length, s), np.int8)
    valid = np.zeros((length, s), bool)
    stop = np.zeros((s, 3), np.float32)
    for j, (key, light) in enumerate(lights):
        where = f"dynamic_map_states[{key!r}]"
        lane_id = light.get("lane")
        lane[j] = feature_index.get(str(lane_id), -1) if lane_id is not None else -1
        values = list(_get(path, f"{where}.state.", _get(path, f"{where}.", light, "state"), "object_state"))
        if len(values) != length:
            raise RecordError(path, 0, f"field {where}.state.object_state has {len(values)} steps, expected {length}")
        for t, v in enumerate(values):  # strings per step: no vectorised path for Python objects
            if v is None:
                continue
            if isinstance(v, (int, np.integer)) and 0 <= int(v) < len(SignalState):
                code = SignalState(int(v))
            else:
                code = SIGNAL_STATES.get(str(v))
                if code is None:
                    raise RecordError(path, 0, f"field {where}.state.object_state[{t}] = {v!r} is not a light state")
            state[t, j] = int(code)
            valid[t, j] = True
        if light.get("stop_point") is not None and np.any(light["stop_point"]):
            point = _points(path, f"{where}.stop_point", light["stop_point"])[0]
            stop[j, : min(3, len(point))] = point[:3]
            stop[j, :2] -= origin
    return {"signal_lane": lane, "signal_state": state, "signal_valid": valid, "signal_stop_point": stop}
