"""build_features against a slow per-agent reference; road segments, caching, targets, errors."""

import os

# Sleeping (not spinning) idle OpenMP threads: on a loaded shared CPU spinning made tiny LSTMs ~200x slower.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest
import torch

from mpp_env.data.enums import IS_POLYGON, NUM_POLYLINE_TYPES, PolylineType, SignalState
from mpp_env.data.random_scenario import random_scenario
from mpp_env.data.scenario import polylines_from_list
from mpp_env.predictor.config import FeatureConfig
from mpp_env.predictor.features import (
    ROAD_DIM,
    STATE_DIM,
    RoadCache,
    build_features,
    future_targets,
)
from mpp_env.predictor.road_index import closest_segments, road_segments, segment_distance2

CFG = FeatureConfig(history_steps=5, num_neighbors=4, num_road_segments=12, neighbor_radius=60.0, road_radius=1e4)


def _scene(seed=0):
    sc = random_scenario(seed, num_tracks=9, num_steps=30, num_map_points=200, num_polylines=15, num_signals=3)
    valid = sc.valid.copy()
    valid[:3, sc.current_index] = True  # make the modelled agents valid at the step
    return sc.replace(valid=valid)


def _ref_state(sc, track, step, x0, h0, h):
    """Slow reference: one track's state rows in the frame (x0, h0) over steps step-h..step."""
    rows = []
    c, s = np.cos(h0), np.sin(h0)
    for t in range(step - h, step + 1):
        if t < 0 or not sc.valid[track, t]:
            rows.append(np.zeros(STATE_DIM))
            continue
        d = sc.xy[track, t].astype(np.float64) - x0
        v = sc.velocity[track, t].astype(np.float64)
        rel = sc.heading[track, t] - h0
        onehot = np.zeros(5)
        onehot[sc.object_type[track]] = 1
        rows.append(np.concatenate([[c * d[0] + s * d[1], -s * d[0] + c * d[1], c * v[0] + s * v[1],
                                     -s * v[0] + c * v[1], np.cos(rel), np.sin(rel)], sc.size[track, t, :2],
                                    onehot, [1.0]]))
    return np.array(rows)


def _ref_road(sc, x0, h0, p):
    """Slow reference: closest-p segment features, looping over polylines and segments."""
    c, s = np.cos(h0), np.sin(h0)
    rot = np.array([[c, s], [-s, c]])
    rows = []
    for i in range(sc.num_polylines):
        pts = sc.polyline(i)[:, :2].astype(np.float64)
        n = len(pts)
        closed = IS_POLYGON[sc.polyline_type[i]] and n > 2
        pairs = [(j, j + 1) for j in range(n - 1)] + ([(n - 1, 0)] if closed else []) + ([(0, 0)] if n == 1 else [])
        for ja, jb in pairs:
            a, b = pts[ja], pts[jb]
            prev = pts[ja - 1] if ja > 0 else (pts[n - 1] if closed else a)
            ab = b - a
            t = np.clip(np.dot(x0 - a, ab) / np.dot(ab, ab), 0, 1) if np.dot(ab, ab) > 1e-12 else 0.0
            r_global = a + t * ab
            r = rot @ (r_global - x0)
            tan = b - prev
            tan = tan / np.linalg.norm(tan) if np.linalg.norm(tan) > 1e-6 else (
                ab / np.linalg.norm(ab) if np.linalg.norm(ab) > 1e-6 else np.array([1.0, 0]))
            tan = rot @ tan
            abl = rot @ ab
            rn = np.linalg.norm(r)
            unit_ab = abl / np.linalg.norm(abl) if np.linalg.norm(abl) > 1e-6 else tan
            sig = SignalState.UNKNOWN
            cols = np.nonzero(sc.signal_lane == i)[0]
            step = sc.current_index
            if cols.size and sc.signal_valid[step, cols[0]]:
                sig = sc.signal_state[step, cols[0]]
            row = np.zeros(ROAD_DIM)
            row[:9] = [rn, *(r / rn if rn > 1e-6 else (0, 0)), *unit_ab, np.linalg.norm(ab),
                       np.linalg.norm(b - r_global), *tan]
            row[9 + sc.polyline_type[i]] = 1
            row[9 + NUM_POLYLINE_TYPES + sig] = 1
            rows.append((rn, row))
    rows.sort(key=lambda x: x[0])
    return np.array([r for _, r in rows[:p]])


def test_features_match_slow_per_agent_reference():
    scenes = [_scene(0), _scene(1)]
    agents = [np.array([0, 2]), np.array([1])]
    batch = build_features(scenes, agents, None, CFG, cache=RoadCache())
    assert batch["history"].shape == (3, 6, STATE_DIM)
    assert batch["road"].shape == (3, 12, ROAD_DIM)
    rows = [(0, 0), (0, 2), (1, 1)]
    for b, (si, track) in enumerate(rows):
        sc = scenes[si]
        step = sc.current_index
        x0 = sc.xy[track, step].astype(np.float64)
        h0 = float(sc.heading[track, step])
        np.testing.assert_allclose(batch["history"][b].numpy(), _ref_state(sc, track, step, x0, h0, 5), atol=1e-4)
        # neighbours: the K nearest others valid at the step, by distance
        d = np.linalg.norm(sc.xy[:, step] - x0, axis=-1)
        others = [j for j in np.argsort(d, kind="stable") if j != track and sc.valid[j, step] and d[j] <= 60.0][:4]
        for k, j in enumerate(others):
            np.testing.assert_allclose(batch["neighbors"][b, k].numpy(), _ref_state(sc, j, step, x0, h0, 5),
                                       atol=1e-4)
        assert batch["neighbors_mask"][b].sum() == len(others)
        np.testing.assert_allclose(batch["av"][b].numpy(), _ref_state(sc, sc.sdc_index, step, x0, h0, 5), atol=1e-4)
        ref = _ref_road(sc, x0, h0, 14)  # two spare rows: a tie may straddle the cut at 12
        got = batch["road"][b].numpy()
        np.testing.assert_allclose(got[:, 0], ref[:12, 0], atol=1e-3)  # the same distances in the same order
        for row in got:  # each row equals a reference row (segments at equal distance may swap places)
            assert np.abs(ref - row).max(1).min() < 2e-3
        # pose: global frame of the agent
        gx, gh = sc.agent_pose(track, step)
        np.testing.assert_allclose(batch["pose"][b, :2].numpy(), gx, atol=1e-6)
        assert abs(float(batch["pose"][b, 2]) - ((gh + np.pi) % (2 * np.pi) - np.pi)) < 1e-6
    assert batch["scene_index"].tolist() == [0, 0, 1]
    assert batch["agent_index"].tolist() == [0, 2, 1]


def test_history_differences_and_validity():
    sc = _scene(2)
    batch = build_features([sc], [np.array([0])], None, CFG)
    h, v, d = batch["history"][0], batch["history_valid"][0], batch["history_diff"][0]
    for t in range(1, 6):
        if v[t] and v[t - 1]:
            torch.testing.assert_close(d[t, :6], h[t, :6] - h[t - 1, :6])
            assert d[t, 6] == 1
        else:
            assert (d[t] == 0).all()
    assert (h[~v] == 0).all()


def test_early_step_pads_history_and_late_step_masks_targets():
    sc = _scene(3)
    valid = sc.valid.copy()
    valid[0, :] = True
    sc = sc.replace(valid=valid)
    batch = build_features([sc], [np.array([0])], 2, CFG)
    assert batch["history_valid"][0].tolist() == [False, False, False, True, True, True]
    targets, tvalid, heads = future_targets([sc], [np.array([0])], sc.num_steps - 3, 5, return_headings=True)
    assert targets.shape == (1, 5, 2) and heads.shape == (1, 5)
    assert tvalid[0].tolist() == [True, True, False, False, False]


def test_future_targets_in_agent_frame():
    sc = _scene(4)
    t, v = future_targets([sc], [np.array([1])], sc.current_index, 4)
    step = sc.current_index
    h0 = sc.heading[1, step]
    rot = np.array([[np.cos(h0), np.sin(h0)], [-np.sin(h0), np.cos(h0)]])
    for k in range(4):
        if v[0, k]:
            exp = rot @ (sc.xy[1, step + 1 + k].astype(np.float64) - sc.xy[1, step])
            np.testing.assert_allclose(t[0, k].numpy(), exp, atol=1e-4)


def test_road_segments_close_polygons_and_keep_single_points():
    lines = [np.array([[0, 0], [1, 0], [2, 0]]), np.array([[0, 0], [1, 0], [1, 1]]), np.array([[5, 5]])]
    types = [PolylineType.LANE_SURFACE_STREET, PolylineType.CROSSWALK, PolylineType.STOP_SIGN]
    sc = _scene(5).replace(**polylines_from_list(lines, types), signal_lane=np.array([0, -1, 0]))
    seg = road_segments(sc)
    assert seg.num_segments == 2 + 3 + 1
    np.testing.assert_allclose(seg.a[4], [1, 1])  # closing edge of the polygon
    np.testing.assert_allclose(seg.b[4], [0, 0])
    np.testing.assert_allclose(seg.a[5], seg.b[5])  # zero-length segment of the stop sign
    assert seg.signal_column.tolist() == [0, 0, -1, -1, -1, -1]


def test_zero_length_segments_and_empty_map_are_finite():
    sc = _scene(6)
    pts = np.zeros((20, 3), np.float32)
    sc_zero = sc.replace(points=pts, polyline_start=np.arange(0, 20, 2), polyline_length=np.full(10, 2),
                         polyline_type=np.full(10, 3), polyline_id=np.arange(10), speed_limit=np.zeros(10),
                         lane_edges=np.zeros((0, 3)), signal_lane=np.zeros(0), signal_state=np.zeros((30, 0)),
                         signal_valid=np.zeros((30, 0), bool), signal_stop_point=np.zeros((0, 3)), scenario_id="zero")
    batch = build_features([sc_zero], [np.array([0, 1])], None, CFG, cache=RoadCache())
    assert torch.isfinite(batch["road"]).all() and batch["road_mask"][:, :10].all()
    sc_empty = sc_zero.replace(points=np.zeros((0, 3)), polyline_start=np.zeros(0), polyline_length=np.zeros(0),
                               polyline_type=np.zeros(0), polyline_id=np.zeros(0), speed_limit=np.zeros(0),
                               scenario_id="empty")
    batch = build_features([sc_empty], [np.array([0])], None, CFG, cache=RoadCache())
    assert not batch["road_mask"].any() and (batch["road"] == 0).all()


def test_road_cache_reuses_segments_and_road_false_skips_them():
    cache = RoadCache()
    sc = _scene(7)
    a = build_features([sc, sc], [np.array([0]), np.array([1])], None, CFG, cache=cache)
    assert len(cache) == 1
    b = build_features([sc], [np.array([0])], None, CFG, cache=cache)
    torch.testing.assert_close(a["road"][:1], b["road"])
    c = build_features([sc], [np.array([0])], None, CFG, road=False, cache=cache)
    assert "road" not in c and "history" in c


def test_invalid_agent_and_bad_step_raise_naming_the_scenario():
    sc = _scene(8)
    bad = int(np.flatnonzero(~sc.valid[:, sc.current_index])[0]) if (~sc.valid[:, sc.current_index]).any() else None
    if bad is not None:
        with pytest.raises(ValueError, match="random-8"):
            build_features([sc], [np.array([bad])], None, CFG)
    with pytest.raises(ValueError, match="step 99"):
        build_features([sc], [np.array([0])], 99, CFG)
    with pytest.raises(ValueError, match="agent lists"):
        build_features([sc], [np.array([0]), np.array([1])], None, CFG)
    # Each builder names itself, not build_features.
    from mpp_env.predictor.features import build_road_features

    with pytest.raises(ValueError, match=r"^build_road_features: scenario 'random-8': step 99"):
        build_road_features([sc], [np.array([0])], 99, CFG)
    with pytest.raises(ValueError, match=r"^future_targets: 1 scenarios but 2 agent lists"):
        future_targets([sc], [np.array([0]), np.array([1])], None, 10)


def _brute_closest(pos, seg, k):
    """Reference: distances to every segment, sorted by (distance, index)."""
    d2, _ = segment_distance2(pos[:, :1], pos[:, 1:], seg)
    order = np.lexsort((np.broadcast_to(np.arange(seg.num_segments), d2.shape), d2), axis=1)[:, :k]
    return order, np.take_along_axis(d2, order, 1)


@pytest.mark.parametrize("points,polylines,spread", [(2000, 60, 30.0), (3000, 20, 300.0), (40, 4, 30.0),
                                                     (600, 300, 80.0), (1, 1, 5.0)])
def test_grid_closest_segments_equal_brute_force(points, polylines, spread):
    """The grid candidates give exactly the P closest segments (ties to the lower index) of every agent of
    every scene, on dense maps, sparse ones with long segments, maps with fewer than P segments, single points,
    and agents far off the map (which fall back to all segments)."""
    rng = np.random.default_rng(points)
    scenes = [random_scenario(s, num_tracks=4, num_steps=12, num_map_points=points, num_polylines=polylines)
              for s in range(3)]
    scenes[1] = scenes[1].replace(points=scenes[1].points * np.array([40.0, 1.0, 1.0]))  # long segments
    cache = RoadCache()
    batch = cache.batch(scenes)
    p_count = 64
    pos, scene = [], []
    for i, sc in enumerate(scenes):
        centre = sc.points[:, :2].mean(0)
        pos.append(centre + rng.normal(0, spread, (12, 2)))
        pos.append(centre + np.array([[5000.0, 0.0]]))  # far off the map
        scene += [i] * 13
    pos = np.concatenate(pos).astype(np.float32)
    scene = np.array(scene)
    pick, dist = closest_segments(pos, scene, batch, p_count, 200.0)
    for i, sc in enumerate(scenes):
        seg = cache.get(sc)
        rows = scene == i
        k = min(p_count, seg.num_segments)
        want, want_d = _brute_closest(pos[rows], seg, k)
        np.testing.assert_array_equal(pick[rows, :k] - batch.seg_offset[i], want)
        np.testing.assert_array_equal(dist[rows, :k], want_d)
        assert (pick[rows, k:] == -1).all() and np.isinf(dist[rows, k:]).all()


def test_road_cache_keeps_batches_of_recent_scene_lists():
    scenes = [_scene(s) for s in range(3)]
    cache = RoadCache()
    first = cache.batch(scenes)
    assert cache.batch(scenes) is first
    assert cache.batch(scenes[:2]) is not first
    assert first.table.shape == (9, sum(cache.get(sc).num_segments for sc in scenes))
    cache.clear()
    assert len(cache) == 0 and cache.batch(scenes) is not first


def test_batch_road_tables_are_the_scenes_components_in_order():
    """BatchRoad.build concatenates each scene's cached [9, S] table (a, ab, inv_len2, b, tangent) instead of
    transposing the concatenation of [S, 9] tables: the same values, in the rows the features and the distance
    read; the distance table is a contiguous view of the first five rows, the CSR offsets each grid's runs."""
    from mpp_env.predictor.road_index import DISTANCE_ROWS, BatchRoad

    scenes = [_scene(s) for s in range(3)]
    cache = RoadCache()
    segs = [cache.get(sc) for sc in scenes]
    batch = BatchRoad.build(segs)
    want = np.concatenate([np.concatenate([sg.a, sg.ab, sg.inv_len2[:, None], sg.b, sg.tangent], 1) for sg in segs])
    np.testing.assert_array_equal(batch.table, want.T.astype(np.float32))
    dist = batch.distance_table
    assert dist.flags["C_CONTIGUOUS"] and np.shares_memory(dist, batch.table)
    np.testing.assert_array_equal(dist, batch.table[DISTANCE_ROWS])
    runs = [np.concatenate([np.diff(sg.grid.starts), [sg.grid.long.size]]) for sg in segs]
    np.testing.assert_array_equal(batch.starts, np.cumsum(np.concatenate([[0]] + runs)))


def test_numba_candidate_search_equals_the_numpy_passes():
    """road_kernels.grid_closest (the default) gives bit for bit what the numpy candidate lists, distances and
    keyed partition give, on dense and sparse maps, with off-map points (fallback rows) and ties."""
    from road_index_reference import reference_closest

    rng = np.random.default_rng(5)
    scenes = [random_scenario(s, num_tracks=4, num_steps=12, num_map_points=n, num_polylines=p)
              for s, (n, p) in enumerate(((2000, 60), (300, 80), (40, 4)))]
    scenes.append(scenes[0].replace(scenario_id="copy"))  # identical segments: exact distance ties across scenes
    batch = RoadCache().batch(scenes)
    pos, scene = [], []
    for i, sc in enumerate(scenes):
        centre = sc.points[:, :2].mean(0)
        pos += [centre + rng.normal(0, 40.0, (20, 2)), sc.points[:3, :2], centre + np.array([[3000.0, 0.0]])]
        scene += [i] * 24
    pos, scene = np.concatenate(pos).astype(np.float32), np.array(scene)
    for p_count in (64, 7):
        fast = closest_segments(pos, scene, batch, p_count, 200.0)
        slow = reference_closest(pos, scene, batch, p_count, 200.0)
        np.testing.assert_array_equal(fast[0], slow[0])
        np.testing.assert_array_equal(fast[1].view(np.uint32), slow[1].view(np.uint32))


def test_state_rows_kernel_equals_the_numpy_state_features(monkeypatch):
    """features._state_features' kernel pass (fused_kernels.state_rows) against its numpy reference: the same
    float32 rows bit for bit, signed zeros included, for history-, neighbour- and AV-shaped rows with and without
    masked rows; and build_features with the kernel equals build_features with the numpy path."""
    from mpp_env.predictor import features as feat

    scenes = [random_scenario(seed, num_tracks=n, num_steps=40, num_map_points=300, num_polylines=6) for seed, n in
              ((0, 30), (1, 6), (2, 12))]
    steps = np.array([sc.current_index for sc in scenes]) - np.array([0, 7, 3])
    tracks = feat._stack_tracks(scenes, steps, 10)
    rng = np.random.default_rng(0)
    n_rows = tracks["packed"].shape[0]
    b = 9
    x0, y0 = rng.normal(size=b) * 20, rng.normal(size=b) * 20
    h0 = rng.uniform(-np.pi, np.pi, b)
    c0, s0 = np.cos(h0), np.sin(h0)
    for rows, keep in ((rng.integers(0, n_rows, b), None), (rng.integers(0, n_rows, (b, 5)), None),
                       (rng.integers(0, n_rows, (b, 5)), rng.random((b, 5)) > 0.3), (rng.integers(0, n_rows, b),
                                                                                      rng.random(b) > 0.5)):
        frame = tuple(v.reshape((b,) + (1,) * rows.ndim) for v in (x0, y0, c0, s0))
        got = feat._state_features(tracks, rows, keep, frame)
        want = feat._state_features_numpy(tracks, rows, keep, frame)
        assert got.dtype == want.dtype and got.shape == want.shape
        assert np.array_equal(got.view(np.uint32), want.view(np.uint32))  # bit for bit, signs of zeros too
    agents = [np.flatnonzero(sc.valid[:, st])[:6] for sc, st in zip(scenes, steps)]
    cfg = FeatureConfig(history_steps=10, num_neighbors=16, num_road_segments=16)
    fast = build_features(scenes, agents, steps, cfg, cache=RoadCache())
    monkeypatch.setattr(feat, "_state_features", feat._state_features_numpy)
    slow = build_features(scenes, agents, steps, cfg, cache=RoadCache())
    for key in slow:
        assert torch.equal(fast[key], slow[key]), key


def test_window_rows_kernel_equals_the_numpy_simulated_windows():
    """features.simulated_windows' kernel pass (fused_kernels.window_rows) against its numpy reference on
    engine-like arrays: every stacked array bit for bit, with steps before the full history (clamped windows),
    scenes with fewer tracks than the widest, invalid steps holding NaN, and int8 track types."""
    from mpp_env.predictor import features as feat

    rng = np.random.default_rng(3)
    b, n, t, history = 5, 9, 30, 10
    xy = rng.normal(size=(b, n, t, 2)) * 30
    heading = rng.uniform(-4, 4, (b, n, t))
    speed = rng.normal(size=(b, n, t)) * 8
    valid = rng.random((b, n, t)) > 0.2
    xy[~valid] = np.nan
    heading[~valid] = np.nan
    object_type = rng.integers(0, 3, (b, n)).astype(np.int8)
    rows = np.array([4, 0, 2, 1])
    steps = np.array([12, 3, 0, 29])
    sizes = [rng.random((k, t, 3)).astype(np.float32) for k in (9, 4, 6, 1)]
    got = feat.simulated_windows(xy, heading, speed, valid, object_type, rows, steps, sizes, history)
    want = feat._simulated_windows_numpy(xy, heading, speed, valid, object_type, rows, steps, sizes, history)
    assert set(got) == set(want)
    for key in want:
        assert got[key].dtype == want[key].dtype and got[key].shape == want[key].shape, key
        assert np.array_equal(got[key].view(np.uint8), want[key].view(np.uint8)), key
