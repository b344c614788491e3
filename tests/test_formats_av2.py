"""Argoverse 2 reader on the real sample: README counts, map and physical consistency, corrupt copies."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mpp_env.data.enums import IS_LANE, LaneRelation, ObjectType, PolylineType
from mpp_env.data.formats import RecordError, read
from mpp_env.data.formats import av2 as av2_format
from mpp_env.data.formats.lane_geometry import resample_polylines
from mpp_env.data.scenario import wrap_angle

SCENE = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


@pytest.fixture(scope="module")
def av2_dir(real_data: Path) -> Path:
    return real_data / "av2"


@pytest.fixture(scope="module")
def scenario(av2_dir: Path):
    scenarios = list(read(av2_dir, format="av2"))
    assert len(scenarios) == 1
    return scenarios[0]


def test_discover_finds_the_scenario_folder(av2_dir: Path) -> None:
    assert av2_format.discover(av2_dir) == [av2_dir / SCENE]
    assert av2_format.discover(av2_dir / SCENE / f"scenario_{SCENE}.parquet") == [av2_dir / SCENE]


def test_readme_counts(scenario) -> None:
    assert scenario.scenario_id == SCENE
    assert scenario.source == "av2"
    assert int(scenario.valid.sum()) == 2434  # one valid cell per parquet row
    assert scenario.num_tracks == 58
    assert scenario.num_steps == 110
    assert scenario.current_index == 49 and scenario.dt == pytest.approx(0.1)
    types = scenario.polyline_type
    assert int(IS_LANE[types].sum()) == 71
    assert int((types == PolylineType.DRIVABLE_AREA).sum()) == 2
    assert int((types == PolylineType.CROSSWALK).sum()) == 6
    assert scenario.metadata["city"] == "austin"


def test_focal_scored_and_av(scenario, av2_dir: Path) -> None:
    table = pq.read_table(av2_dir / SCENE / f"scenario_{SCENE}.parquet")
    focal = table.column("focal_track_id")[0].as_py()
    ttp = scenario.tracks_to_predict
    assert scenario.track_id[ttp[0]] == int(focal)
    cats = dict(zip(table.column("track_id").to_pylist(), table.column("object_category").to_pylist()))
    scored = {int(k) for k, c in cats.items() if c == 2}
    assert {int(scenario.track_id[i]) for i in ttp[1:]} == scored
    assert scenario.track_id[scenario.sdc_index] == -1  # the 'AV' track
    assert scenario.valid[scenario.sdc_index].all()
    assert np.allclose(scenario.xy[scenario.sdc_index, 49], 0.0, atol=0.5)  # origin at the AV, whole metres


def test_grid_matches_rows(scenario, av2_dir: Path) -> None:
    table = pq.read_table(av2_dir / SCENE / f"scenario_{SCENE}.parquet")
    ids = np.array([int(t) if t != "AV" else -1 for t in table.column("track_id").to_pylist()])
    steps = table.column("timestep").to_numpy()
    rows = {int(t): i for i, t in enumerate(scenario.track_id)}
    track = np.array([rows[t] for t in ids])
    global_xy = scenario.xy[track, steps] + scenario.origin
    assert np.allclose(global_xy[:, 0], table.column("position_x").to_numpy(), atol=1e-3)
    assert np.allclose(global_xy[:, 1], table.column("position_y").to_numpy(), atol=1e-3)
    assert np.allclose(scenario.velocity[track, steps, 0], table.column("velocity_x").to_numpy(), atol=1e-5)
    assert np.allclose(scenario.heading[track, steps], table.column("heading").to_numpy(), atol=1e-5)
    # invalid cells hold zeros, never stale values
    assert not scenario.xy[~scenario.valid].any() and not scenario.size[~scenario.valid].any()


def test_types_and_default_sizes(scenario) -> None:
    counts = np.bincount(scenario.object_type, minlength=5)
    assert counts[ObjectType.VEHICLE] == 25 + 5 + 1 + 1  # fragment + unscored + focal + scored vehicles (AV incl.)
    assert counts[ObjectType.PEDESTRIAN] == 12
    assert counts[ObjectType.OTHER] == 8 + 4 + 2  # static, riderless_bicycle, background
    veh = np.flatnonzero(scenario.object_type == ObjectType.VEHICLE)[0]
    t = np.flatnonzero(scenario.valid[veh])[0]
    assert tuple(scenario.size[veh, t]) == pytest.approx(av2_format.DEFAULT_SIZES["vehicle"])


def test_centrelines_match_the_archive(scenario, av2_dir: Path) -> None:
    """Our centreline (mean of the resampled boundaries) lies within 0.25 m of the archive's own."""
    data = json.loads((av2_dir / SCENE / f"log_map_archive_{SCENE}.json").read_text())
    lanes = list(data["lane_segments"].values())
    for i, lane in enumerate(lanes):
        ref = np.array([[p["x"], p["y"]] for p in lane["centerline"]]) - scenario.origin
        ours = scenario.polyline(i)[:, :2]
        a, b = resample_polylines([ref, ours], np.array([30, 30]))
        assert np.linalg.norm(a - b, axis=1).max() < 0.25, lane["id"]
        assert scenario.polyline_id[i] == lane["id"]


def test_boundary_mark_types_and_connectivity(scenario, av2_dir: Path) -> None:
    types = scenario.polyline_type.tolist()
    for t in ("ROAD_LINE_BROKEN_SINGLE_YELLOW", "ROAD_LINE_SOLID_SINGLE_WHITE", "ROAD_LINE_BROKEN_SINGLE_WHITE",
              "ROAD_LINE_SOLID_DOUBLE_YELLOW", "ROAD_LINE_VIRTUAL"):
        assert PolylineType[t] in types
    data = json.loads((av2_dir / SCENE / f"log_map_archive_{SCENE}.json").read_text())
    lanes = list(data["lane_segments"].values())
    index = {lane["id"]: i for i, lane in enumerate(lanes)}
    expected = {(index[lane["id"]], index[s], int(LaneRelation.SUCCESSOR))
                for lane in lanes for s in lane["successors"] if s in index}
    edges = {tuple(e) for e in scenario.lane_edges.tolist()}
    assert expected and expected <= edges
    lefts = {(index[lane["id"]], index[lane["left_neighbor_id"]]) for lane in lanes
             if lane["left_neighbor_id"] in index}
    assert {(a, b) for a, b, r in edges if r == LaneRelation.LEFT_NEIGHBOR} == lefts
    # a successor starts where its predecessor ends
    for a, b, r in scenario.lane_edges:
        if r == LaneRelation.SUCCESSOR:
            assert np.linalg.norm(scenario.polyline(a)[-1, :2] - scenario.polyline(b)[0, :2]) < 1.0


def test_physical_consistency(scenario) -> None:
    moving = scenario.valid & (scenario.object_type == ObjectType.VEHICLE)[:, None]
    moving &= np.linalg.norm(scenario.velocity, axis=-1) > 3.0
    vel_dir = np.arctan2(scenario.velocity[..., 1], scenario.velocity[..., 0])
    assert moving.sum() > 100
    assert np.abs(wrap_angle(vel_dir - scenario.heading))[moving].mean() < 0.1
    step = np.diff(scenario.xy, axis=1)
    both = moving[:, 1:] & scenario.valid[:, :-1]
    disp_dir = np.arctan2(step[..., 1], step[..., 0])
    assert np.abs(wrap_angle(disp_dir - scenario.heading[:, 1:]))[both].mean() < 0.1
    # the archive map is cropped around the AV's route: other tracks may run ~45 m beyond it
    lo, hi = scenario.points[:, :2].min(0), scenario.points[:, :2].max(0)
    xy = scenario.xy[scenario.valid]
    assert ((xy > lo - 50) & (xy < hi + 50)).all()
    for name in ("xy", "heading", "velocity", "points"):
        assert np.isfinite(getattr(scenario, name)).all()


# ---- corrupt copies ------------------------------------------------------------------------
@pytest.fixture
def copy(av2_dir: Path, tmp_path: Path) -> Path:
    dst = tmp_path / SCENE
    shutil.copytree(av2_dir / SCENE, dst)
    return dst


def test_dropped_column_names_file_and_column(copy: Path) -> None:
    parquet = copy / f"scenario_{SCENE}.parquet"
    pq.write_table(pq.read_table(parquet).drop_columns(["heading"]), parquet)
    items = list(av2_format.read_unit(copy))
    assert len(items) == 1 and isinstance(items[0], RecordError)
    assert str(parquet) in str(items[0]) and "'heading'" in str(items[0])
    with pytest.raises(RecordError, match="missing parquet column 'heading'"):
        list(read(copy, format="av2"))
    assert list(read(copy, format="av2", strict=False)) == []


def test_truncated_parquet(copy: Path) -> None:
    parquet = copy / f"scenario_{SCENE}.parquet"
    parquet.write_bytes(parquet.read_bytes()[:5000])
    with pytest.raises(RecordError, match="unreadable parquet") as err:
        list(read(copy, format="av2"))
    assert err.value.path == str(parquet)


def test_malformed_map_json(copy: Path) -> None:
    archive = copy / f"log_map_archive_{SCENE}.json"
    archive.write_text(archive.read_text()[:-100])
    with pytest.raises(RecordError, match="malformed map JSON") as err:
        list(read(copy, format="av2"))
    assert err.value.path == str(archive)


def test_map_lane_without_boundary(copy: Path) -> None:
    archive = copy / f"log_map_archive_{SCENE}.json"
    data = json.loads(archive.read_text())
    lane_id = next(iter(data["lane_segments"]))
    del data["lane_segments"][lane_id]["right_lane_boundary"]
    archive.write_text(json.dumps(data))
    with pytest.raises(RecordError, match="right_lane_boundary") as err:
        list(read(copy, format="av2"))
    assert err.value.record == f"lane_segments[{lane_id}]"


def test_missing_map(copy: Path) -> None:
    (copy / f"log_map_archive_{SCENE}.json").unlink()
    with pytest.raises(RecordError, match="no log_map_archive"):
        list(read(copy, format="av2"))


def test_resample_polylines_keeps_ends_and_spacing() -> None:
    line = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 0.0, 1.0], [4.0, 0.0, 2.0]])  # repeated point
    point = np.array([[5.0, 5.0, 0.0]])
    a, b = resample_polylines([line, point], np.array([5, 3]))
    assert np.allclose(a[:, 0], [0, 1, 2, 3, 4]) and np.allclose(a[[0, -1], 2], [1, 2])
    assert np.allclose(b, point)  # a single point stays itself, never bleeding into its neighbour
