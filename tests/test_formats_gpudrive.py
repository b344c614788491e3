"""GPUDrive and Nocturne JSON readers: the real scenes' counts and physics, sentinels, type mapping,
Nocturne's degrees, traffic lights, and corrupted copies (deleted key, malformed JSON)."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_physically_consistent

from mpp_env.data import PolylineType, Scenario, SignalState, read
from mpp_env.data.formats import RecordError, gpudrive, nocturne
from mpp_env.data.scenario import wrap_angle

SCENES = {  # file -> (objects, road elements, tracks_to_predict)
    "tfrecord-00000-of-01000_325.json": (62, 157, 3),
    "tfrecord-00000-of-01000_4.json": (81, 102, 7),
}




@pytest.fixture(scope="module")
def scenes(real_data: Path) -> dict[str, Scenario]:
    out = {}
    for name in SCENES:
        (sc,) = list(read(real_data / "gpudrive" / name, format="gpudrive"))
        out[name] = sc.validate()
    return out


def test_every_real_file_is_read(real_data: Path) -> None:
    assert sorted(p.name for p in gpudrive.discover(real_data / "gpudrive")) == sorted(SCENES)


@pytest.mark.parametrize("name", sorted(SCENES))
def test_real_counts(scenes: dict[str, Scenario], real_data: Path, name: str) -> None:
    sc = scenes[name]
    objects, roads, to_predict = SCENES[name]
    raw = json.loads((real_data / "gpudrive" / name).read_text())
    assert sc.num_tracks == objects and sc.num_steps == 91 and sc.num_polylines == roads
    assert sc.scenario_id == raw["scenario_id"] and sc.source == "gpudrive" and sc.current_index == 10
    assert len(sc.tracks_to_predict) == to_predict
    assert sc.sdc_index == raw["metadata"]["sdc_track_index"] and sc.valid[sc.sdc_index, 10]
    want_types = Counter({"vehicle": 1, "pedestrian": 2, "cyclist": 3}[o["type"]] for o in raw["objects"])
    assert Counter(sc.object_type.tolist()) == want_types
    assert sc.valid.sum() == sum(sum(o["valid"]) for o in raw["objects"])
    ids = [o["id"] for o in raw["objects"]]
    interest = [i for i in raw["metadata"]["objects_of_interest"] if i in ids]
    assert sc.track_id[sc.objects_of_interest].tolist() == interest
    stop = sc.polyline_type == PolylineType.STOP_SIGN
    assert stop.sum() == sum(r["type"] == "stop_sign" for r in raw["roads"]) and (sc.polyline_length[stop] == 1).all()


@pytest.mark.parametrize("name", sorted(SCENES))
def test_real_physics(scenes: dict[str, Scenario], name: str) -> None:
    assert_physically_consistent(scenes[name])


def test_sentinels_become_invalid_zeros(scenes: dict[str, Scenario], real_data: Path) -> None:
    name = "tfrecord-00000-of-01000_4.json"
    raw = json.loads((real_data / "gpudrive" / name).read_text())
    i = next(k for k, o in enumerate(raw["objects"]) if not all(o["valid"]))
    t = raw["objects"][i]["valid"].index(False)
    assert raw["objects"][i]["position"][t]["x"] == -10000  # the file does carry the sentinel
    sc = scenes[name]
    assert not sc.valid[i, t] and (sc.xy[i, t] == 0).all() and sc.heading[i, t] == 0
    assert ((sc.xy + sc.origin)[sc.valid] > -9000).all()


def test_road_types_from_map_element_id(scenes: dict[str, Scenario], real_data: Path) -> None:
    name = "tfrecord-00000-of-01000_325.json"
    raw = json.loads((real_data / "gpudrive" / name).read_text())
    types = scenes[name].polyline_type
    expected = [gpudrive.MAP_ELEMENT_IDS[int(r["map_element_id"])] for r in raw["roads"]]
    assert types.tolist() == [int(t) for t in expected]
    assert PolylineType.LANE_UNDEFINED in types and PolylineType.ROAD_LINE_SOLID_DOUBLE_YELLOW in types


def _write(path: Path, scene: dict) -> Path:
    path.write_text(json.dumps(scene))
    return path


def test_nocturne_degrees_and_missing_metadata(scenes: dict[str, Scenario], real_data: Path, tmp_path: Path) -> None:
    name = "tfrecord-00000-of-01000_4.json"
    scene = json.loads((real_data / "gpudrive" / name).read_text())
    for k, obj in enumerate(scene["objects"]):
        # degrees, unwrapped past 180 for every other object
        obj["heading"] = [
            h if h == -10000 else float(np.degrees(h)) + (360.0 * (k % 3) if k % 2 else 0.0) for h in obj["heading"]
        ]
        del obj["height"]
    for road in scene["roads"]:
        del road["map_element_id"]
    del scene["scenario_id"], scene["metadata"]
    path = _write(tmp_path / "nocturne_scene.json", scene)
    (sc,) = list(read(path, format="nocturne"))
    sc.validate()
    ref = scenes[name]
    assert sc.source == "nocturne" and sc.scenario_id == "nocturne_scene" and sc.sdc_index == -1
    assert len(sc.tracks_to_predict) == 0
    assert (sc.heading >= -np.pi).all() and (sc.heading < np.pi).all()
    assert np.abs(wrap_angle(sc.heading - ref.heading))[ref.valid].max() < 1e-5
    assert (sc.valid == ref.valid).all()
    # without map_element_id the type string gives the generic type
    assert set(sc.polyline_type.tolist()) <= {
        int(t)
        for t in (
            PolylineType.LANE_UNDEFINED,
            PolylineType.ROAD_LINE_UNKNOWN,
            PolylineType.ROAD_EDGE_UNKNOWN,
            PolylineType.STOP_SIGN,
            PolylineType.CROSSWALK,
            PolylineType.DRIVEWAY,
        )
    }
    assert np.allclose(sc.xy[sc.valid] + sc.origin, ref.xy[ref.valid] + ref.origin, atol=1e-3)


def test_traffic_light_states(real_data: Path, tmp_path: Path) -> None:
    scene = json.loads((real_data / "gpudrive" / "tfrecord-00000-of-01000_4.json").read_text())
    lane = next(r for r in scene["roads"] if r["type"] == "lane")
    scene["tl_states"] = {
        str(lane["id"]): {
            "state": ["stop", "go"],
            "x": [1790.0, 1790.0],
            "y": [-2260.0] * 2,
            "z": [11.0] * 2,
            "time_index": [0, 5],
        },
        "999999": {"state": ["arrow_caution"], "x": [1780.0], "y": [-2250.0], "z": [11.0], "time_index": [3]},
    }
    (sc,) = list(gpudrive.read_unit(_write(tmp_path / "tl.json", scene)))
    sc.validate()
    assert sc.signal_state.shape == (91, 2)
    assert sc.signal_lane[0] == int(np.nonzero(sc.polyline_id == lane["id"])[0][0]) and sc.signal_lane[1] == -1
    assert sc.signal_state[0, 0] == SignalState.STOP and sc.signal_state[5, 0] == SignalState.GO
    assert sc.signal_valid[:, 0].sum() == 2 and sc.signal_state[3, 1] == SignalState.ARROW_CAUTION
    assert np.allclose(sc.signal_stop_point[0, :2] + sc.origin, (1790.0, -2260.0), atol=1e-3)


def test_deleted_key_names_file_record_and_field(real_data: Path, tmp_path: Path) -> None:
    scene = json.loads((real_data / "gpudrive" / "tfrecord-00000-of-01000_325.json").read_text())
    del scene["objects"][3]["position"]
    path = _write(tmp_path / "no_position.json", scene)
    (item,) = list(gpudrive.read_unit(path))
    assert isinstance(item, RecordError) and item.record == 0 and item.path == str(path)
    assert "objects[3].position" in item.reason and str(path) in str(item)
    del scene["roads"]
    (item,) = list(nocturne.read_unit(_write(tmp_path / "no_roads.json", scene)))
    assert isinstance(item, RecordError) and "roads" in item.reason


def test_malformed_json(real_data: Path, tmp_path: Path) -> None:
    text = (real_data / "gpudrive" / "tfrecord-00000-of-01000_4.json").read_text()
    path = tmp_path / "cut.json"
    path.write_text(text[: len(text) // 3])
    (item,) = list(gpudrive.read_unit(path))
    assert isinstance(item, RecordError) and item.record == 0 and "malformed JSON" in item.reason
    assert str(path) in str(item)


def test_unknown_option_is_refused(real_data: Path) -> None:
    with pytest.raises(RecordError, match="takes no options"):
        list(gpudrive.read_unit(real_data / "gpudrive" / "tfrecord-00000-of-01000_4.json", stride=3))
