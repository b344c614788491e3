"""INTERACTION reader on the real DR_USA_Intersection_EP0 sample: README counts, the README's
constant-velocity reference recomputed from our windows, Lanelet2 map geometry, corrupt copies."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mpp_env.data.enums import IS_LANE, LaneRelation, ObjectType, PolylineType
from mpp_env.data.formats import RecordError, read
from mpp_env.data.formats import interaction as it
from mpp_env.data.scenario import wrap_angle

VEHICLE_CSV = "vehicle_tracks_frames_0001_2000.csv"
PEDESTRIAN_CSV = "pedestrian_tracks_frames_0001_2000.csv"
MAP = "I_5_INTERACTION_USA.osm"


@pytest.fixture(scope="module")
def folder(real_data: Path) -> Path:
    return real_data / "interaction"


@pytest.fixture(scope="module")
def scenarios(folder: Path) -> list:
    return list(read(folder, format="interaction"))


@pytest.fixture(scope="module")
def grid(folder: Path) -> it.TrackGrid:
    return it.read_tracks(it.recordings(folder)["frames_0001_2000"])


def test_discover(folder: Path) -> None:
    assert it.discover(folder) == [folder]
    assert it.discover(folder / VEHICLE_CSV) == [folder / VEHICLE_CSV]


def test_rows_on_the_grid(grid: it.TrackGrid, folder: Path) -> None:
    vehicles = grid.object_type == ObjectType.VEHICLE
    assert int(grid.valid[vehicles].sum()) == 9121
    assert int(grid.valid[~vehicles].sum()) == 1825  # pedestrian/bicycle rows
    assert grid.first_frame == 1 and grid.valid.shape[1] == 2000 and grid.dt == pytest.approx(0.1)
    rows = np.genfromtxt(folder / VEHICLE_CSV, delimiter=",", skip_header=1, usecols=(0, 1, 4, 5, 8))
    track = {int(t): i for i, t in enumerate(grid.track_id)}
    idx = np.array([track[int(t)] for t in rows[:, 0]])
    frame = rows[:, 1].astype(int) - 1
    assert np.allclose(grid.xy[idx, frame], rows[:, 2:4])
    assert np.allclose(grid.heading[idx, frame], rows[:, 4])


def test_windows_with_defaults(scenarios: list, grid: it.TrackGrid) -> None:
    # 197 windows of 41 frames start at frames 1, 11, ..., 1951; two have no fully observed vehicle
    assert len(scenarios) == 195
    starts = [s.metadata["first_frame"] for s in scenarios]
    assert all((f - 1) % 10 == 0 for f in starts) and max(starts) <= 2000 - 40
    for sc in scenarios:
        assert sc.num_steps == 41 and sc.current_index == 10 and sc.sdc_index == -1 and sc.dt == pytest.approx(0.1)
        assert sc.scenario_id == f"interaction-interaction-frames_0001_2000-{sc.metadata['first_frame']}"
        ttp = sc.tracks_to_predict
        assert len(ttp) >= 1 and (sc.object_type[ttp] == ObjectType.VEHICLE).all() and sc.valid[ttp].all()
        # every fully observed vehicle of the window is a target
        full = sc.valid.all(1) & (sc.object_type == ObjectType.VEHICLE)
        assert np.array_equal(np.flatnonzero(full), ttp)
    assert len({s.scenario_id for s in scenarios}) == len(scenarios)


def test_constant_velocity_reference(scenarios: list) -> None:
    """README: 718 windows, minADE 1.389 m, minFDE 3.722 m, miss rate (FDE > 2 m) 0.709."""
    ade, fde = [], []
    for sc in scenarios:
        ttp, cur = sc.tracks_to_predict, sc.current_index
        horizon = np.arange(1, sc.num_steps - cur)[None, :, None] * sc.dt
        pred = sc.xy[ttp, cur][:, None] + sc.velocity[ttp, cur][:, None] * horizon
        err = np.linalg.norm(pred - sc.xy[ttp, cur + 1 :], axis=-1)
        ade += err.mean(1).tolist()
        fde += err[:, -1].tolist()
    fde_a = np.array(fde)
    assert len(ade) == 718
    assert np.mean(ade) == pytest.approx(1.389, rel=1e-2)
    assert fde_a.mean() == pytest.approx(3.722, rel=1e-2)
    assert (fde_a > 2.0).mean() == pytest.approx(0.709, rel=1e-2)


def test_physical_consistency(scenarios: list, grid: it.TrackGrid) -> None:
    sc0 = scenarios[0]
    lo, hi = sc0.points[:, :2].min(0), sc0.points[:, :2].max(0)
    errs, disp = [], []
    for sc in scenarios:
        moving = sc.valid & (sc.object_type == ObjectType.VEHICLE)[:, None]
        moving &= np.linalg.norm(sc.velocity, axis=-1) > 3.0
        vel_dir = np.arctan2(sc.velocity[..., 1], sc.velocity[..., 0])
        errs.append(np.abs(wrap_angle(vel_dir - sc.heading))[moving])
        step = np.diff(sc.xy, axis=1)
        both = moving[:, 1:] & sc.valid[:, :-1]
        disp.append(np.abs(wrap_angle(np.arctan2(step[..., 1], step[..., 0]) - sc.heading[:, 1:]))[both])
        xy = sc.xy[sc.valid]
        assert ((xy > lo - 20) & (xy < hi + 20)).all()
        assert np.isfinite(sc.xy).all() and np.isfinite(sc.heading).all()
    assert np.concatenate(errs).mean() < 0.1 and np.concatenate(disp).mean() < 0.1


def test_pedestrians_get_heading_from_velocity_and_default_size(grid: it.TrackGrid) -> None:
    ped = np.flatnonzero(grid.object_type == ObjectType.PEDESTRIAN)
    assert len(ped) > 0 and (grid.track_id[ped] > it.PEDESTRIAN_ID_OFFSET).all()
    v = grid.velocity[ped]
    fast = grid.valid[ped] & (np.linalg.norm(v, axis=-1) > 0.5)
    assert np.abs(wrap_angle(np.arctan2(v[..., 1], v[..., 0]) - grid.heading[ped]))[fast].max() < 1e-6
    valid = grid.valid[ped]
    assert np.allclose(grid.size[ped][valid], it.PEDESTRIAN_SIZE)
    assert not grid.size[ped][~valid].any()


def test_lanelet_map(scenarios: list) -> None:
    sc = scenarios[0]
    types = sc.polyline_type
    lanes = np.flatnonzero(IS_LANE[types])
    assert len(lanes) == 59 and (types[lanes] == PolylineType.LANE_SURFACE_STREET).all()
    counts = np.bincount(types, minlength=len(PolylineType))
    assert counts[PolylineType.ROAD_EDGE_BOUNDARY] == 26  # curbstones
    assert counts[PolylineType.STOP_LINE] == 5 and counts[PolylineType.STOP_SIGN] == 6
    assert counts[PolylineType.ROAD_LINE_SOLID_DOUBLE_YELLOW] == 10
    assert counts[PolylineType.CROSSWALK] == 10  # pedestrian_marking lines
    assert sc.speed_limit[lanes].max() == pytest.approx(15 * 0.44704)  # the 15 mph speed_limit element
    kinds = np.bincount(sc.lane_edges[:, 2], minlength=4)
    assert kinds[LaneRelation.SUCCESSOR] > 30 and kinds[LaneRelation.SUCCESSOR] == kinds[LaneRelation.PREDECESSOR]
    assert kinds[LaneRelation.LEFT_NEIGHBOR] == kinds[LaneRelation.RIGHT_NEIGHBOR] > 0
    for a, b, rel in sc.lane_edges:
        pa, pb = sc.polyline(a)[:, :2], sc.polyline(b)[:, :2]
        if rel == LaneRelation.SUCCESSOR:
            assert np.linalg.norm(pa[-1] - pb[0]) < 0.5
        if rel == LaneRelation.LEFT_NEIGHBOR:  # b lies to the left of a's direction
            d = pa[-1] - pa[0]
            r = pb.mean(0) - pa.mean(0)
            assert d[0] * r[1] - d[1] * r[0] > 0


def test_lane_directions_follow_traffic(scenarios: list) -> None:
    """Centrelines point the way vehicles drive them (left/right orientation handled)."""
    sc = scenarios[0]
    lanes = np.flatnonzero(IS_LANE[sc.polyline_type])
    pts = np.concatenate([sc.polyline(i)[:, :2] for i in lanes])
    tangents = np.concatenate([np.gradient(sc.polyline(i)[:, :2], axis=0) for i in lanes])
    agree = []
    for s in scenarios[::5]:
        moving = s.valid & (s.object_type == ObjectType.VEHICLE)[:, None] & (np.linalg.norm(s.velocity, axis=-1) > 3)
        xy, heading = s.xy[moving], s.heading[moving]
        nearest = np.argmin(np.linalg.norm(xy[:, None] - pts[None], axis=-1), axis=1)
        lane_dir = np.arctan2(tangents[nearest, 1], tangents[nearest, 0])
        agree.append(np.abs(wrap_angle(lane_dir - heading)) < np.pi / 4)
    assert np.concatenate(agree).mean() > 0.9


def test_options(folder: Path, tmp_path: Path) -> None:
    scenarios = list(read(folder, format="interaction", history_steps=5, future_steps=10, stride=20))
    assert scenarios and all(s.num_steps == 16 and s.current_index == 5 for s in scenarios)
    starts = [s.metadata["first_frame"] for s in scenarios]
    assert all((f - 1) % 20 == 0 for f in starts)
    # CSVs given alone need the map option
    csv = tmp_path / VEHICLE_CSV
    shutil.copy(folder / VEHICLE_CSV, csv)
    with pytest.raises(RecordError, match="no Lanelet2 .osm map"):
        list(read(csv, format="interaction"))
    alone = list(read(csv, format="interaction", map=folder / MAP))
    assert sum(len(s.tracks_to_predict) for s in alone) == 718
    assert all((s.object_type == ObjectType.VEHICLE).all() for s in alone)


# ---- corrupt copies ------------------------------------------------------------------------
@pytest.fixture
def copy(folder: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "scene"
    shutil.copytree(folder, dst)
    return dst


def test_non_numeric_csv_value(copy: Path) -> None:
    path = copy / VEHICLE_CSV
    lines = path.read_text().splitlines()
    fields = lines[7].split(",")
    fields[4] = "abc"
    lines[7] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordError, match="malformed CSV") as err:
        list(read(copy, format="interaction"))
    assert err.value.path == str(path) and "abc" in str(err.value) and err.value.record == "row 8"


def test_missing_csv_column(copy: Path) -> None:
    path = copy / VEHICLE_CSV
    lines = [line.rsplit(",", 3)[0] + "," + line.rsplit(",", 2)[1] + "," + line.rsplit(",", 1)[1]
             for line in path.read_text().splitlines()]  # drop psi_rad
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordError, match="missing CSV column 'psi_rad'") as err:
        list(read(copy, format="interaction"))
    assert err.value.path == str(path)


def test_duplicate_csv_rows(copy: Path) -> None:
    path = copy / VEHICLE_CSV
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines + [lines[5]]) + "\n")
    with pytest.raises(RecordError, match="duplicate rows for frame 5") as err:
        list(read(copy, format="interaction"))
    assert err.value.record == "track 1"


def test_truncated_osm(copy: Path) -> None:
    path = copy / MAP
    path.write_text(path.read_text()[:20000])
    with pytest.raises(RecordError, match="malformed OSM XML") as err:
        list(read(copy, format="interaction"))
    assert err.value.path == str(path) and str(err.value.record).startswith("line ")


def test_way_with_missing_node(copy: Path) -> None:
    path = copy / MAP
    text = path.read_text()
    path.write_text(text.replace("<nd ref='1146' />", "<nd ref='99999999' />", 1))
    with pytest.raises(RecordError, match="references missing node 99999999") as err:
        list(read(copy, format="interaction"))
    assert err.value.record == "way 10001"


def test_lanelet_with_missing_way(copy: Path) -> None:
    path = copy / MAP
    text = path.read_text()
    path.write_text(text.replace("<member type='way' ref='10003' role='left' />",
                                 "<member type='way' ref='77777' role='left' />", 1))
    with pytest.raises(RecordError, match="left way 77777 is not in the map") as err:
        list(read(copy, format="interaction"))
    assert err.value.record == "relation 30000"


def test_lat_lon_projection() -> None:
    xy = it.lat_lon_to_metres(np.array([0.0, 0.00884570148]), np.array([0.0, 0.00927236958]))
    assert np.allclose(xy[0], 0.0)
    assert xy[1, 0] == pytest.approx(6378137 * np.radians(0.00927236958))
    assert xy[1, 1] == pytest.approx(6378137 * np.log(np.tan(np.pi / 4 + np.radians(0.00884570148) / 2)))


def test_utm_reference_values() -> None:
    """Known UTM zone 31N coordinates (false easting 500 km removed)."""
    xy = it.transverse_mercator(np.array([0.0, 45.0]), np.array([0.0, 3.0]), 3.0)
    assert xy[0] == pytest.approx([166021.443 - 500000.0, 0.0], abs=1e-2)
    assert xy[1] == pytest.approx([0.0, 4982950.400], abs=1e-2)
    assert np.allclose(it.utm_metres(np.array([0.0]), np.array([0.0])), 0.0)


def test_utm_puts_the_map_under_the_tracks(folder: Path) -> None:
    """The README's spherical Mercator leaves the map ~5.6 m north of the tracks; UTM (the dataset
    tools' projection, the default) does not: moving vehicles sit on lane centrelines."""

    def median_offset(projection: str) -> float:
        scenarios = list(read(folder, format="interaction", projection=projection, stride=200))
        sc = scenarios[0]
        pts = np.concatenate([sc.polyline(i)[:, :2] for i in np.flatnonzero(IS_LANE[sc.polyline_type])])
        xy = np.concatenate([s.xy[s.valid & (np.linalg.norm(s.velocity, axis=-1) > 3)] for s in scenarios])
        return float(np.median(np.linalg.norm(xy[:, None] - pts[None], axis=-1).min(1)))

    assert median_offset("utm") < 0.8
    assert median_offset("mercator") > 1.2
    with pytest.raises(ValueError, match="projection"):
        list(read(folder, format="interaction", projection="lambert"))
