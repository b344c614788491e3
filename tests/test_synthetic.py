"""The synthetic highway-env dataset: recorded scenes, their map, reproducibility, resume, the shipped default."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mpp_env.cli import main
from mpp_env.data import ScenarioStore, StoreError, synthetic
from mpp_env.data.enums import IS_LANE, IS_ROAD_EDGE, IS_ROAD_LINE, LaneRelation, PolylineType
from mpp_env.data.formats import highway_env as hwc
from mpp_env.data.scenario import wrap_angle

KINDS = ("highway", "intersection")


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two scenes of two kinds, simulated in spawned worker processes."""
    out = tmp_path_factory.mktemp("synthetic") / "store"
    synthetic.generate_dataset(2, out, seed=7, kinds=KINDS, workers=2)
    return out


def test_generated_scenes_have_the_recording_layout(generated: Path) -> None:
    store = ScenarioStore(generated)
    assert store.ids == ["highway-env-highway-7", "highway-env-intersection-8"]
    for sc, kind, seed in zip(store, KINDS, (7, 8)):
        sc.validate()
        assert (sc.source, sc.metadata) == ("highway-env", {"kind": kind, "seed": seed})
        assert (sc.num_steps, sc.dt, sc.current_index) == (91, 0.1, 10)
        assert sc.valid[sc.sdc_index].all()
        assert (sc.size[sc.valid] > 0).all()
        assert sc.num_tracks >= 10
        assert len(sc.tracks_to_predict) > 0
        assert sc.valid[sc.tracks_to_predict].all()
        np.testing.assert_allclose(sc.xy[sc.sdc_index, sc.current_index], 0.0, atol=1e-4)  # origin at the sdc


def test_headings_and_positions_agree_with_velocities(generated: Path) -> None:
    for sc in ScenarioStore(generated):
        speed = np.linalg.norm(sc.velocity, axis=-1)
        moving = sc.valid & (speed > 1.0)
        direction = np.arctan2(sc.velocity[..., 1], sc.velocity[..., 0])
        assert np.abs(wrap_angle(direction - sc.heading))[moving].mean() < 0.1
        assert (np.abs(sc.heading[sc.valid]) <= np.pi).all()
        both = sc.valid[:, 1:] & sc.valid[:, :-1]
        rate = (sc.xy[:, 1:] - sc.xy[:, :-1]) / sc.dt
        error = np.linalg.norm(rate - sc.velocity[:, :-1], axis=-1)[both]
        assert np.median(error) < 0.05 and error.mean() < 0.2


def test_map_has_lanes_lines_and_edges_around_every_vehicle(generated: Path) -> None:
    for sc in ScenarioStore(generated):
        types = sc.polyline_type
        assert IS_LANE[types].any() and IS_ROAD_LINE[types].any() and IS_ROAD_EDGE[types].any()
        lo, hi = sc.points[:, :2].min(0), sc.points[:, :2].max(0)
        xy = sc.xy[sc.valid]
        assert (xy >= lo).all() and (xy <= hi).all()
        assert len(sc.lane_edges) > 0 and IS_LANE[types[sc.lane_edges[:, :2]]].all()
        assert (sc.polyline_length >= 2).all()
    highway, intersection = ScenarioStore(generated)
    assert set(highway.polyline_type[IS_LANE[highway.polyline_type]]) == {PolylineType.LANE_FREEWAY}
    lane_types = intersection.polyline_type[IS_LANE[intersection.polyline_type]]
    assert set(lane_types) == {PolylineType.LANE_SURFACE_STREET}


def test_same_seed_gives_the_same_scene_in_any_process(generated: Path) -> None:
    # The stored scene came from a spawned worker after another scene; this one is simulated here.
    again = synthetic.simulate_scene("highway", 7)
    assert again.equals(ScenarioStore(generated)[0])


def test_resume_simulates_only_missing_scenes(generated: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "store"
    shutil.copytree(generated, out)
    before = ScenarioStore(out)
    first = [before[i] for i in range(2)]
    simulated: list[tuple[str, int]] = []
    real = synthetic._simulate_all

    def recording(tasks, workers):
        simulated.extend(tasks)
        return real(tasks, workers)

    monkeypatch.setattr(synthetic, "_simulate_all", recording)
    store = synthetic.generate_dataset(4, out, seed=7, kinds=KINDS, workers=1)
    assert simulated == [("highway", 9), ("intersection", 10)]
    assert store.ids == [*before.ids, "highway-env-highway-9", "highway-env-intersection-10"]
    assert all(store[i].equals(first[i]) for i in range(2))
    simulated.clear()
    synthetic.generate_dataset(4, out, seed=7, kinds=KINDS, workers=1)
    assert simulated == []


def test_refuses_a_foreign_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "todo.txt").write_text("keep me")
    with pytest.raises(StoreError, match="not a ScenarioStore"):
        synthetic.generate_dataset(1, foreign, workers=1)
    assert main(["data", "generate", "--scenes", "1", "--out", str(foreign), "--workers", "1"]) == 2
    assert "refusing to write into it" in capsys.readouterr().err
    assert sorted(p.name for p in foreign.iterdir()) == ["todo.txt"]


def test_unknown_kind_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown scene kind 'parking'"):
        synthetic.generate_dataset(1, tmp_path / "s", kinds=("parking",), workers=1)


def test_road_polylines_of_a_straight_road() -> None:
    from highway_env.road.road import RoadNetwork

    class Road:  # the part of highway_env.road.road.Road that road_polylines reads
        network = RoadNetwork.straight_road_network(2, length=100.0, speed_limit=30.0)

    road_map = hwc.road_polylines(Road(), spacing=2.0)
    types = [PolylineType(t) for t in road_map["polyline_type"]]
    # lane 0: centre, left edge; lane 1: centre, broken line to lane 0, right edge
    assert types == [
        PolylineType.LANE_FREEWAY,
        PolylineType.ROAD_EDGE_BOUNDARY,
        PolylineType.LANE_FREEWAY,
        PolylineType.ROAD_LINE_BROKEN_SINGLE_WHITE,
        PolylineType.ROAD_EDGE_BOUNDARY,
    ]
    points, starts, lengths = road_map["points"], road_map["polyline_start"], road_map["polyline_length"]
    ys = [float(points[s : s + n, 1].mean()) for s, n in zip(starts, lengths)]
    assert ys == pytest.approx([0.0, 2.0, -4.0, -2.0, -6.0])  # mirrored: lane 1 is to the right (-y)
    assert lengths[0] == 51 and np.allclose(np.diff(points[: lengths[0], 0]), 2.0)
    edges = {tuple(e) for e in road_map["lane_edges"]}
    assert edges == {(0, 2, LaneRelation.RIGHT_NEIGHBOR), (2, 0, LaneRelation.LEFT_NEIGHBOR)}
    assert road_map["speed_limit"].tolist() == [30.0, 0.0, 30.0, 0.0, 0.0]

    cropped = hwc.road_polylines(Road(), crop_bounds=(10.0, -5.0, 30.0, 5.0), spacing=2.0)
    assert cropped["polyline_type"].tolist() == [2, 16, 2, 6]  # the right edge at y=-6 lies outside
    assert cropped["points"][:, 0].min() >= 10.0 and cropped["points"][:, 0].max() <= 30.0


def test_vehicle_states_are_mirrored_into_the_canonical_frame() -> None:
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.behavior import IDMVehicle

    road = Road(RoadNetwork.straight_road_network(2, length=500.0))
    vehicles = [IDMVehicle(road, [10.0, 4.0], heading=0.3, speed=10.0), IDMVehicle(road, [50.0, 0.0], speed=20.0)]
    states = hwc.vehicle_states(vehicles)
    np.testing.assert_allclose(states["xy"], [[10.0, -4.0], [50.0, 0.0]])
    np.testing.assert_allclose(states["heading"], [-0.3, 0.0])
    np.testing.assert_allclose(states["velocity"], [[10 * np.cos(0.3), -10 * np.sin(0.3)], [20.0, 0.0]], atol=1e-9)
    np.testing.assert_allclose(states["size"], [[5.0, 2.0, hwc.VEHICLE_HEIGHT]] * 2)
    assert hwc.to_canonical_heading(3 * np.pi / 2) == pytest.approx(np.pi / 2)


def test_the_shipped_default_dataset() -> None:
    store = ScenarioStore("default")
    assert len(store) >= 200
    counts: dict[str, list[int]] = {}
    for sc in store:
        assert sc.source == "highway-env"
        assert (sc.num_steps, sc.dt, sc.current_index) == (91, 0.1, 10)
        assert len(sc.tracks_to_predict) > 0
        assert sc.valid[sc.sdc_index].all()
        counts.setdefault(sc.metadata["kind"], []).append(sc.num_tracks)
    assert set(counts) == set(synthetic.KINDS)
    for kind, tracks in counts.items():
        assert np.mean(tracks) >= 15, kind
    size = sum(p.stat().st_size for p in store.path.iterdir())
    assert size < 20e6
    assert {p.name for p in store.path.iterdir()} <= {"store.json", "manifest.json"} | {
        p.name for p in store.path.glob("shard-*.mpps")
    }


def test_the_default_dataset_is_what_the_generator_records() -> None:
    """Regenerating a shipped scene from its seed gives it back exactly (the data matches the code)."""
    stored = ScenarioStore("default").get("highway-env-highway-0")
    assert synthetic.simulate_scene("highway", 0).equals(stored)


def test_a_continuous_line_beside_another_road_is_crossable_not_an_edge() -> None:
    from highway_env.road.lane import LineType, StraightLane
    from highway_env.road.road import RoadNetwork

    c = LineType.CONTINUOUS
    net = RoadNetwork()
    net.add_lane("a", "b", StraightLane([0.0, 0.0], [100.0, 0.0], line_types=(c, c)))
    # Another road runs beside the second half of the first (a merge lane): no edge between them there.
    net.add_lane("x", "y", StraightLane([50.0, 4.0], [100.0, 4.0], line_types=(c, c)))

    class Road:
        network = net

    road_map = hwc.road_polylines(Road(), spacing=2.0)
    pts, starts, lengths = road_map["points"], road_map["polyline_start"], road_map["polyline_length"]
    runs = [(PolylineType(t), pts[s : s + n, 0].min(), pts[s : s + n, 0].max(), float(pts[s, 1]))
            for t, s, n in zip(road_map["polyline_type"], starts, lengths)]
    edge, crossable = PolylineType.ROAD_EDGE_BOUNDARY, PolylineType.ROAD_LINE_BROKEN_SINGLE_WHITE
    between = sorted((r for r in runs if r[3] == pytest.approx(-2.0)), key=lambda r: r[1])  # mirrored y
    # The first lane's right line: an edge up to where the other road starts, crossable from there on.
    assert [r[0] for r in between if r[1] < 45.0] == [edge] and between[0][2] == pytest.approx(50.0, abs=2.0)
    assert all(r[0] == crossable for r in between if r[1] >= 45.0)
    assert {r[0] for r in runs if r[3] in (pytest.approx(2.0), pytest.approx(-6.0))} == {edge}  # the kerbs
    assert len(set(road_map["polyline_id"].tolist())) == len(runs)


@pytest.mark.parametrize("kind", ["roundabout", "merge"])
def test_no_road_edge_runs_across_an_entry_exit_or_merge(kind: str) -> None:
    """Every lane centreline, entries and exits of the roundabout included, keeps 1.5 m from every road edge."""
    from mpp_env.metrics.closed_loop import point_segment_distance

    env, spec = synthetic._reset(kind, 0)
    road_map = hwc.road_polylines(env.road, lane_type=spec.lane_type, spacing=synthetic.MAP_SPACING)
    pts = road_map["points"][:, :2].astype(np.float64)
    edges = [(pts[s : s + n - 1], pts[s + 1 : s + n]) for t, s, n in
             zip(road_map["polyline_type"], road_map["polyline_start"], road_map["polyline_length"]) if IS_ROAD_EDGE[t]]
    assert edges  # the outer kerbs stay edges
    a = np.concatenate([e[0] for e in edges])
    b = np.concatenate([e[1] for e in edges])
    for index, lane in env.road.network.lanes_dict().items():
        centre = hwc.to_canonical_xy(hwc.lane_points(lane, np.linspace(0.0, lane.length, int(lane.length) + 2)))
        d, _ = point_segment_distance(centre[:, None], a[None], b[None])
        assert d.min() > 1.5, (index, float(d.min()))


def test_shipped_roundabout_and_merge_maps_have_no_edge_across_a_lane() -> None:
    """The embedded dataset was recorded with the current edge typing: no road edge within 1.5 m of a lane centre."""
    from mpp_env.metrics.closed_loop import point_segment_distance

    store = ScenarioStore("default")
    for scenario_id in ("highway-env-roundabout-2", "highway-env-roundabout-6", "highway-env-merge-1"):
        sc = store.get(scenario_id)
        pts = sc.points[:, :2].astype(np.float64)
        lanes, edges = [], []
        for t, s, n in zip(sc.polyline_type, sc.polyline_start, sc.polyline_length):
            if IS_LANE[t]:
                lanes.append(pts[s : s + n])
            elif IS_ROAD_EDGE[t]:
                edges.append((pts[s : s + n - 1], pts[s + 1 : s + n]))
        a = np.concatenate([e[0] for e in edges])
        b = np.concatenate([e[1] for e in edges])
        d, _ = point_segment_distance(np.concatenate(lanes)[:, None], a[None], b[None])
        assert d.min() > 1.5, scenario_id
