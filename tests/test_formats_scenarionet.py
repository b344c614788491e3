"""ScenarioNet reader: real nuScenes-mini pickles (README counts, physics), dataset folders, a
synthetic Waymo-style description (signals, connectivity), and hostile or corrupt pickles."""

from __future__ import annotations

import json
import os
import pickle
import shutil
from collections import OrderedDict, defaultdict
from pathlib import Path

import numpy as np
import pytest

from mpp_env.data.enums import LaneRelation, ObjectType, PolylineType, SignalState
from mpp_env.data.formats import RecordError, read
from mpp_env.data.formats import scenarionet as sn
from mpp_env.data.scenario import wrap_angle

# scene -> (steps, tracks, map features), counted from the files
EXPECTED = {"scene-0061": (191, 226, 586), "scene-0103": (196, 122, 513), "scene-0553": (201, 57, 577)}


@pytest.fixture(scope="module")
def sn_dir(real_data: Path) -> Path:
    return real_data / "scenarionet"


@pytest.fixture(scope="module")
def scenarios(sn_dir: Path) -> dict:
    return {s.scenario_id: s for s in read(sn_dir, format="scenarionet")}


def test_readme_counts(scenarios: dict) -> None:
    assert len(scenarios) == 3
    for sid, (steps, tracks, features) in EXPECTED.items():
        sc = scenarios[sid]
        assert (sc.num_steps, sc.num_tracks, sc.num_polylines) == (steps, tracks, features)
        assert sc.dt == pytest.approx(0.1)
        assert sc.source == "scenarionet" and sc.metadata["dataset"] == "nuscenes"
        assert sc.num_signal_steps == 0 and sc.signal_lane.shape == (0,)
    assert min(s.num_steps for s in scenarios.values()) == 191 and max(s.num_steps for s in scenarios.values()) == 201


def test_tracks_match_the_pickle(scenarios: dict, sn_dir: Path) -> None:
    data = sn.load_pickle(sn_dir / "sd_nuscenes_v1.0-mini_scene-0103.pkl")
    sc = scenarios["scene-0103"]
    names = list(data["tracks"])
    assert names[sc.sdc_index] == data["metadata"]["sdc_id"] == "ego"
    for i in (0, sc.sdc_index, len(names) - 1):
        state = data["tracks"][names[i]]["state"]
        valid = state["valid"] > 0
        assert np.array_equal(sc.valid[i], valid)
        assert np.allclose(sc.xy[i][valid] + sc.origin, state["position"][valid, :2], atol=1e-3)
        assert np.allclose(sc.heading[i][valid], state["heading"][valid], atol=1e-5)
        # the nuScenes ego is stored 1.73 m long, 4.08 m wide: formats.sizes swaps the two
        length = state["width"] if i == sc.sdc_index else state["length"]
        assert np.allclose(sc.size[i][valid, 0], length[valid, 0], atol=1e-5)
        assert not sc.xy[i][~valid].any()
    types = {t["type"] for t in data["tracks"].values()}
    assert {"TRAFFIC_CONE", "PEDESTRIAN", "VEHICLE", "CYCLIST"} <= types
    cone = names.index(next(k for k, t in data["tracks"].items() if t["type"] == "TRAFFIC_CONE"))
    assert sc.object_type[cone] == ObjectType.OTHER
    # no tracks_to_predict in nuScenes metadata: movers valid from the current step to the end
    assert len(sc.tracks_to_predict) > 0 and sc.sdc_index not in sc.tracks_to_predict
    assert sc.valid[sc.tracks_to_predict, sc.current_index:].all()
    assert sc.current_index == sn.DEFAULT_CURRENT_INDEX


def test_map_types_and_speed(scenarios: dict, sn_dir: Path) -> None:
    data = sn.load_pickle(sn_dir / "sd_nuscenes_v1.0-mini_scene-0061.pkl")
    sc = scenarios["scene-0061"]
    kinds = [f["type"] for f in data["map_features"].values()]
    assert [PolylineType[k].value for k in kinds] == sc.polyline_type.tolist()
    lane = next(i for i, f in enumerate(data["map_features"].values()) if "speed_limit_kmh" in f)
    feature = list(data["map_features"].values())[lane]
    assert sc.speed_limit[lane] == pytest.approx(feature["speed_limit_kmh"] / 3.6)
    polyline = np.asarray(feature["polyline"], np.float64)  # lists of points in these files
    assert np.allclose(sc.polyline(lane)[:, :2] + sc.origin, polyline[:, :2], atol=1e-3)


def test_physical_consistency(scenarios: dict) -> None:
    for sc in scenarios.values():
        moving = sc.valid & (sc.object_type == ObjectType.VEHICLE)[:, None]
        moving &= np.linalg.norm(sc.velocity, axis=-1) > 3.0
        vel_dir = np.arctan2(sc.velocity[..., 1], sc.velocity[..., 0])
        assert moving.sum() > 100
        assert np.abs(wrap_angle(vel_dir - sc.heading))[moving].mean() < 0.1
        step = np.diff(sc.xy, axis=1)
        both = moving[:, 1:] & sc.valid[:, :-1]
        disp_dir = np.arctan2(step[..., 1], step[..., 0])
        assert np.abs(wrap_angle(disp_dir - sc.heading[:, 1:]))[both].mean() < 0.1
        lo, hi = sc.points[:, :2].min(0), sc.points[:, :2].max(0)
        xy = sc.xy[sc.valid]
        assert ((xy > lo - 20) & (xy < hi + 20)).all()
        assert all(np.isfinite(getattr(sc, f)).all() for f in ("xy", "heading", "velocity", "size", "points"))


def test_dataset_folder_with_mapping(sn_dir: Path, tmp_path: Path) -> None:
    """A ScenarioNet dataset: dataset_mapping.pkl lists files in (sub)folders relative to it."""
    root = tmp_path / "dataset"
    (root / "part_0").mkdir(parents=True)
    files = sorted(p.name for p in sn_dir.glob("*.pkl"))
    for name in files:
        shutil.copy(sn_dir / name, root / "part_0" / name)
    with open(root / sn.MAPPING_FILE, "wb") as f:
        pickle.dump({name: "part_0" for name in files}, f)
    with open(root / sn.SUMMARY_FILE, "wb") as f:
        pickle.dump({name: {"id": name} for name in files}, f)
    assert sn.discover(root) == [root / "part_0" / name for name in files]
    assert sn.discover(root / sn.SUMMARY_FILE) == sn.discover(root)
    assert sorted(s.scenario_id for s in read(root, format="scenarionet")) == sorted(EXPECTED)
    with open(root / sn.MAPPING_FILE, "wb") as f:
        pickle.dump({"gone.pkl": "part_0"}, f)
    with pytest.raises(RecordError, match="missing"):
        list(read(root, format="scenarionet"))


def _waymo_style(t: int = 12) -> dict:
    """A small description as the Waymo converter writes it: connectivity, lights, prediction targets."""
    steps = np.arange(t, dtype=np.float64)

    def track(kind: str, y: float, length: float | np.ndarray = 4.5) -> dict:
        position = np.stack([steps * 1.0, np.full(t, y), np.zeros(t)], 1)
        return {"type": kind, "state": {"position": position, "heading": np.zeros(t), "velocity": np.tile([10.0, 0.0],
                (t, 1)), "valid": np.ones(t, bool), "length": length, "width": np.full(t, 2.0),
                "height": np.full(t, 1.5)}, "metadata": {"type": kind, "object_id": "x"}}

    return {
        "id": "synthetic", "version": "test", "length": t,
        "metadata": {"ts": steps * 0.1, "sdc_id": "7", "current_time_index": 3, "dataset": "waymo",
                     "tracks_to_predict": {"9": {"track_index": 1, "track_id": "9"}}, "objects_of_interest": ["9"]},
        "tracks": {"7": track("VEHICLE", 0.0), "9": track("CYCLIST", 3.0, 2.0), "11": track("TRAFFIC_BARRIER", 6.0)},
        "map_features": {
            "100": {"type": "LANE_SURFACE_STREET", "polyline": np.array([[0.0, 0, 0], [10, 0, 0]]),
                    "speed_limit_mph": 25.0, "exit_lanes": [101], "entry_lanes": [], "left_neighbor":
                    [{"feature_id": "102"}], "right_neighbor": []},
            "101": {"type": "LANE_SURFACE_STREET", "polyline": np.array([[10.0, 0, 0], [20, 0, 0]]),
                    "entry_lanes": [100]},
            "102": {"type": "LANE_FREEWAY", "polyline": np.array([[0.0, 3, 0], [10, 3, 0]])},
            "200": {"type": "STOP_SIGN", "position": np.array([9.0, -2, 0]), "lane": [100]},
            "300": {"type": "CROSSWALK", "polygon": np.array([[12.0, -2], [14, -2], [14, 2], [12, 2]])},
            "400": {"type": "SOMETHING_NEW", "polyline": np.zeros((2, 2))},
        },
        "dynamic_map_states": {"100": {"type": "TRAFFIC_LIGHT", "lane": 100, "stop_point": np.array([10.0, 0, 0]),
                                       "state": {"object_state": [None] * 2 + ["LANE_STATE_STOP"] * 5
                                                 + ["TRAFFIC_LIGHT_GREEN"] * (t - 7)}}},
    }


def test_synthetic_waymo_style_description(tmp_path: Path) -> None:
    path = tmp_path / "sd_synthetic.pkl"
    with open(path, "wb") as f:
        pickle.dump(_waymo_style(), f)
    sc = next(read(path, format="scenarionet"))
    assert sc.current_index == 3 and sc.sdc_index == 0 and sc.track_id.tolist() == [7, 9, 11]
    assert sc.tracks_to_predict.tolist() == [1] and sc.objects_of_interest.tolist() == [1]
    assert sc.object_type.tolist() == [ObjectType.VEHICLE, ObjectType.CYCLIST, ObjectType.OTHER]
    assert np.allclose(sc.size[1, :, 0], 2.0)  # scalar length broadcast over steps
    assert sc.polyline_type.tolist() == [PolylineType.LANE_SURFACE_STREET, PolylineType.LANE_SURFACE_STREET,
                                         PolylineType.LANE_FREEWAY, PolylineType.STOP_SIGN, PolylineType.CROSSWALK]
    assert sc.polyline_length.tolist() == [2, 2, 2, 1, 4]
    assert sc.speed_limit[0] == pytest.approx(25 * 0.44704)
    edges = {tuple(e) for e in sc.lane_edges.tolist()}
    assert edges == {(0, 1, LaneRelation.SUCCESSOR), (1, 0, LaneRelation.PREDECESSOR),
                     (0, 2, LaneRelation.LEFT_NEIGHBOR)}
    assert sc.signal_lane.tolist() == [0]
    assert sc.signal_valid[:, 0].tolist() == [False] * 2 + [True] * 10
    assert sc.signal_state[2:7, 0].tolist() == [SignalState.STOP] * 5
    assert (sc.signal_state[7:, 0] == SignalState.GO).all()
    assert np.allclose(sc.signal_stop_point[0, :2] + sc.origin, [10.0, 0.0])


def test_bad_light_state_and_missing_field(tmp_path: Path) -> None:
    data = _waymo_style()
    data["dynamic_map_states"]["100"]["state"]["object_state"][5] = "PURPLE"
    path = tmp_path / "bad_light.pkl"
    path.write_bytes(pickle.dumps(data))
    with pytest.raises(RecordError, match=r"object_state\[5\] = 'PURPLE'"):
        list(read(path, format="scenarionet"))
    data = _waymo_style()
    del data["tracks"]["9"]["state"]["position"]
    path.write_bytes(pickle.dumps(data))
    with pytest.raises(RecordError, match=r"tracks\['9'\]\.state\.'position'") as err:
        list(read(path, format="scenarionet"))
    assert err.value.path == str(path)


# ---- hostile and corrupt pickles -----------------------------------------------------------
class _RunsCommand:
    """Unpickling this would call os.system(command)."""

    def __init__(self, command: str):
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


def test_pickle_that_runs_a_command_is_refused(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    path = tmp_path / "sd_evil.pkl"
    path.write_bytes(pickle.dumps({"id": "evil", "tracks": _RunsCommand(f"touch {marker}")}))
    items = []
    with pytest.raises(RecordError) as err:
        items = list(read(path, format="scenarionet"))
    assert not items
    assert not marker.exists()
    message = str(err.value)
    assert str(path) in message and "refused global" in message
    assert f"{os.system.__module__}.system" in message  # 'posix.system' on Linux
    # the same payload as a dataset mapping is refused while discovering
    folder = tmp_path / "evil_dataset"
    folder.mkdir()
    (folder / sn.MAPPING_FILE).write_bytes(pickle.dumps(_RunsCommand(f"touch {marker}")))
    with pytest.raises(RecordError, match="refused global"):
        sn.discover(folder)
    assert not marker.exists()


@pytest.mark.parametrize("qualname", ["builtins.eval", "builtins.getattr", "numpy.load", "subprocess.Popen",
                                      "copyreg._reconstructor", "numpy.testing.assert_equal"])
def test_only_the_allowlist_resolves(qualname: str) -> None:
    module, name = qualname.rsplit(".", 1)
    with pytest.raises(sn.RefusedGlobal, match=qualname):
        sn.RestrictedUnpickler.find_class(sn.RestrictedUnpickler.__new__(sn.RestrictedUnpickler), module, name)


def test_truncated_pickle(sn_dir: Path, tmp_path: Path) -> None:
    path = tmp_path / "sd_truncated.pkl"
    data = (sn_dir / "sd_nuscenes_v1.0-mini_scene-0103.pkl").read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordError, match="truncated or corrupt pickle") as err:
        list(read(path, format="scenarionet"))
    assert err.value.path == str(path)


def test_flipped_bytes(sn_dir: Path, tmp_path: Path) -> None:
    path = tmp_path / "sd_flipped.pkl"
    data = bytearray((sn_dir / "sd_nuscenes_v1.0-mini_scene-0103.pkl").read_bytes())
    data[12:20] = bytes(b ^ 0xFF for b in data[12:20])  # the opcodes right after the frame header
    path.write_bytes(bytes(data))
    with pytest.raises(RecordError, match="truncated or corrupt pickle") as err:
        list(read(path, format="scenarionet"))
    assert err.value.path == str(path)


def test_non_dict_top_level(tmp_path: Path) -> None:
    path = tmp_path / "sd_list.pkl"
    path.write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(RecordError, match="expected a scenario dict"):
        list(read(path, format="scenarionet"))


def test_current_index_option_when_metadata_has_none(sn_dir: Path) -> None:
    sc = next(read(sn_dir / "sd_nuscenes_v1.0-mini_scene-0553.pkl", format="scenarionet", current_index=20))
    assert sc.current_index == 20
    assert sc.valid[sc.tracks_to_predict, 20:].all()


# ---- what ScenarioNet's converters write: containers, summaries, mappings ------------------------
def _converter_metadata() -> dict:
    """Metadata as SD.update_summaries and the Waymo/nuPlan/PG converters leave it."""
    return {
        "number_summary": {
            "num_objects": 3, "object_types": {"VEHICLE", "CYCLIST"}, "num_objects_each_type": {"VEHICLE": 2},
            "num_moving_objects_each_type": defaultdict(int, {"VEHICLE": 2}),
            "num_traffic_light_types": frozenset({"LANE_STATE_STOP"}), "map_height_diff": np.float32(0.25),
        },
        "object_summary": OrderedDict(a={"moving_distance": np.float64(3.5), "valid_length": np.int64(12)}),
        "seed": np.int64(7), "flag": np.bool_(True), "window": (0, 12), "extent": [np.float16(1.5)],
        "coordinate": "right-handed", "sdc_track_index": 0, "objects_of_interest": ["9"],
        "lists": defaultdict(list, {"x": [1, 2]}), "floats": defaultdict(float), "names": np.array(["a", "b"]),
        "objects": np.array([None, "x"], dtype=object), "blob": b"\x00\x01", "range": range(3), "cut": slice(1, 4),
    }


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_containers_scenarionet_writes_load(protocol: int, tmp_path: Path) -> None:
    """A Waymo-converted scenario (defaultdict(int) metadata, sets, numpy scalars) under every pickle protocol."""
    data = _waymo_style()
    data["metadata"].update(_converter_metadata())
    path = tmp_path / "sd_waymo_v1.2_synthetic.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    loaded = sn.load_pickle(path)
    summary = loaded["metadata"]["number_summary"]
    assert isinstance(summary["num_moving_objects_each_type"], defaultdict)
    assert summary["num_moving_objects_each_type"]["PEDESTRIAN"] == 0  # its int factory came back
    assert summary["object_types"] == {"VEHICLE", "CYCLIST"} and summary["map_height_diff"] == np.float32(0.25)
    assert isinstance(loaded["metadata"]["object_summary"], OrderedDict)
    assert loaded["metadata"]["blob"] == b"\x00\x01" and loaded["metadata"]["cut"] == slice(1, 4)
    (sc,) = list(read(path, format="scenarionet"))
    assert sc.scenario_id == "synthetic" and sc.num_tracks == 3


def test_dataset_summary_and_mapping_as_scenarionet_writes_them(tmp_path: Path) -> None:
    """save_summary_and_mapping: a summary of per-file metadata (arrays as lists, sets as tuples, the
    defaultdicts kept) and a mapping of file -> folder relative to it ('' or a worker's subfolder)."""
    root = tmp_path / "waymo"
    (root / "waymo_0").mkdir(parents=True)
    names = ["sd_waymo_v1.2_a.pkl", "sd_waymo_v1.2_b.pkl"]
    for k, name in enumerate(names):
        data = _waymo_style()
        data["id"] = data["metadata"]["id"] = f"scene-{k}"
        data["metadata"].update(_converter_metadata())
        (root / "waymo_0" / name).write_bytes(pickle.dumps(data))
    summary = {name: {"id": f"scene-{k}", "number_summary": {"object_types": ("VEHICLE",),
               "num_moving_objects_each_type": defaultdict(int, {"VEHICLE": 2})}} for k, name in enumerate(names)}
    (root / sn.SUMMARY_FILE).write_bytes(pickle.dumps(summary))
    (root / sn.MAPPING_FILE).write_bytes(pickle.dumps({name: "waymo_0" for name in names}))
    assert sn.discover(root) == [root / "waymo_0" / name for name in names]
    assert sorted(s.scenario_id for s in read(root, format="scenarionet")) == ["scene-0", "scene-1"]
    assert isinstance(sn.load_pickle(root / sn.SUMMARY_FILE)[names[0]]["number_summary"]
                      ["num_moving_objects_each_type"], defaultdict)


@pytest.mark.parametrize("qualname", ["builtins.eval", "builtins.exec", "builtins.getattr", "builtins.__import__",
                                      "builtins.open", "os.system", "posix.system", "subprocess.Popen",
                                      "collections.namedtuple", "numpy.load", "numpy.fromfile", "pickle.loads",
                                      "copyreg._reconstructor", "functools.partial", "operator.attrgetter"])
def test_code_running_globals_stay_refused(qualname: str) -> None:
    module, name = qualname.rsplit(".", 1)
    with pytest.raises(sn.RefusedGlobal, match=qualname):
        sn.RestrictedUnpickler.find_class(sn.RestrictedUnpickler.__new__(sn.RestrictedUnpickler), module, name)


class _DefaultdictPayload:
    """A defaultdict whose factory would run a command: the factory global is refused while loading."""

    def __init__(self, command: str):
        self.command = command

    def __reduce__(self):
        return (defaultdict, (os.system,))


class _CodecPayload:
    """_codecs.encode with a codec other than latin-1 (protocols 0-2 use only latin-1)."""

    def __reduce__(self):
        import _codecs

        return (_codecs.encode, (b"x" * 100, "zlib_codec"))


@pytest.mark.parametrize("payload", ["command", "factory", "codec"])
def test_payload_inside_a_converter_shaped_pickle_never_runs(payload: str, tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    data = _waymo_style()
    data["metadata"].update(_converter_metadata())
    data["metadata"]["extra"] = {"command": _RunsCommand(f"touch {marker}"), "factory": _DefaultdictPayload(
        f"touch {marker}"), "codec": _CodecPayload()}[payload]
    path = tmp_path / "sd_evil.pkl"
    path.write_bytes(pickle.dumps(data))
    with pytest.raises(RecordError, match="refused") as err:
        list(read(path, format="scenarionet"))
    assert not marker.exists() and err.value.path == str(path) and "\n" not in str(err.value)


def _convert_report(inputs: list[Path], out: Path) -> dict:
    from mpp_env.data.convert import REPORT_FILE, convert

    convert("scenarionet", inputs, out, workers=0, progress=False)
    return json.loads((out / REPORT_FILE).read_text())


@pytest.mark.parametrize("listing", [sn.MAPPING_FILE, sn.SUMMARY_FILE])
def test_listing_with_a_payload_is_a_reported_one_line_error(listing: str, sn_dir: Path, tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil"
    evil.mkdir()
    (evil / listing).write_bytes(pickle.dumps({"sd_a.pkl": _RunsCommand(f"touch {marker}")}))
    with pytest.raises(RecordError, match="refused global") as err:
        sn.discover(evil)
    assert err.value.path == str(evil / listing) and "\n" not in str(err.value)
    good = tmp_path / "good"
    good.mkdir()
    shutil.copy(sn_dir / "sd_nuscenes_v1.0-mini_scene-0103.pkl", good)
    report = _convert_report([evil, good], tmp_path / "store")
    assert not marker.exists()
    assert report["converted"] == 1 and report["exit_code"] == 1
    (error,) = report["errors"]
    assert error["path"] == str(evil / listing) and "refused global" in error["reason"]


@pytest.mark.parametrize("name, folder", [("../../../../etc/passwd", ""), ("passwd", "../../../../etc"),
                                          ("shadow", "/etc"), ("sd_a.pkl", "part_0/../../outside"), ("..", "")])
def test_mapping_entries_must_stay_inside_the_dataset(name: str, folder: str, sn_dir: Path, tmp_path: Path) -> None:
    root = tmp_path / "dataset"
    root.mkdir()
    (root / sn.MAPPING_FILE).write_bytes(pickle.dumps({"sd_fine.pkl": "", name: folder}))
    with pytest.raises(RecordError, match="outside the dataset folder") as err:
        sn.discover(root)
    assert err.value.path == str(root / sn.MAPPING_FILE) and name in str(err.value.record)
    good = tmp_path / "good"
    good.mkdir()
    shutil.copy(sn_dir / "sd_nuscenes_v1.0-mini_scene-0103.pkl", good)
    report = _convert_report([root, good], tmp_path / "store")
    assert report["converted"] == 1 and report["exit_code"] == 1
    (error,) = report["errors"]
    assert error["path"] == str(root / sn.MAPPING_FILE) and "outside the dataset folder" in error["reason"]


def test_mapping_folders_inside_the_dataset_are_kept(tmp_path: Path) -> None:
    root = tmp_path / "dataset"
    root.mkdir()
    (root / sn.MAPPING_FILE).write_bytes(pickle.dumps({"a.pkl": "", "b.pkl": "./", "c.pkl": "part_0",
                                                       "d.pkl": "part_0/../part_1"}))
    assert sn.discover(root) == [root / "a.pkl", root / "b.pkl", root / "part_0" / "c.pkl", root / "part_1" / "d.pkl"]


def test_missing_mapping_entry_is_a_reported_error(sn_dir: Path, tmp_path: Path) -> None:
    root = tmp_path / "dataset"
    root.mkdir()
    shutil.copy(sn_dir / "sd_nuscenes_v1.0-mini_scene-0103.pkl", root)
    (root / sn.MAPPING_FILE).write_bytes(pickle.dumps({"sd_nuscenes_v1.0-mini_scene-0103.pkl": "", "gone.pkl": ""}))
    report = _convert_report([root], tmp_path / "store")
    assert report["converted"] == 1 and report["exit_code"] == 1
    (error,) = report["errors"]
    assert error["path"] == str(root / "gone.pkl")


def test_file_of_another_format_is_not_a_pickle(real_data: Path) -> None:
    for path in (real_data / "gpudrive" / "tfrecord-00000-of-01000_4.json",
                 real_data / "womd" / "motion_data_one_scenario.tfrecord"):
        with pytest.raises(RecordError, match="not a pickle .expected a ScenarioNet") as err:
            list(read(path, format="scenarionet"))
        assert err.value.path == str(path)
