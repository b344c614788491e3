"""The numba kernels of the engine against the numpy formulas they replaced (closed_loop's metrics, the old
path_position / bicycle step / selection code), bit for bit, and image loads against full loads."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import modules_loaded_after

import mpp_env
from mpp_env.data.random_scenario import random_scenario
from mpp_env.data.scenario import wrap_angle
from mpp_env.envs import kernels
from mpp_env.envs.batch import SceneBatch
from mpp_env.envs.config import EnvConfig
from mpp_env.envs.rendering import render_scene
from mpp_env.metrics import closed_loop as cl
from mpp_env.sim.agents import LoggedPaths, path_position
from mpp_env.sim.arrays import float_mod, wrap_angle_value
from mpp_env.sim.dynamics import (
    AgentPose,
    BicycleModel,
    PoseArrays,
    bicycle_expert_rows,
    bicycle_step_rows,
    expert_action,
    valid_index,
)

RNG = np.random.default_rng(0)


def test_selection_matches_a_stable_argsort():
    scratch, out = np.empty(300), np.empty(64, np.int64)
    for _ in range(50):
        n = int(RNG.integers(1, 300))
        keys = RNG.uniform(0, 50, n).round(1)  # many exact ties
        keys[RNG.random(n) < 0.2] = np.inf
        keys[RNG.random(n) < 0.05] = np.nan
        count = int(RNG.integers(1, 64))
        got = kernels._smallest(keys, count, scratch, out)
        finite = np.flatnonzero(np.isfinite(keys))
        want = finite[np.argsort(keys[finite], kind="stable")][:count]
        assert got == len(want)
        # Ties at the threshold may pick any of the tied indices; the keys picked and their order may not differ.
        np.testing.assert_array_equal(keys[out[:got]], keys[want])


def test_selection_from_a_hint_is_the_selection():
    """kernels._smallest_from (road_rows' warm start) picks exactly _smallest's indices, in its order, from any
    hint: the last step's picks (keys moved a little), random indices, or ones with non-finite keys."""
    scratch, want, got = np.empty(300), np.empty(64, np.int64), np.empty(64, np.int64)
    order, flags = np.empty(300, np.int64), np.zeros(300, bool)
    used = 0
    for trial in range(400):
        n = int(RNG.integers(70, 300))
        count = int(RNG.integers(1, 64))
        keys = RNG.uniform(0, 50, n)
        if trial % 3 == 0:
            keys = keys.round(1)  # many exact ties
        keys[RNG.random(n) < 0.1] = np.inf
        keys[RNG.random(n) < 0.02] = np.nan
        k = kernels._smallest(keys, count, scratch, want)
        if trial % 2 == 0:
            moved = keys + RNG.normal(0, 0.3, n)  # the next step's keys
            if kernels._smallest(moved, count, scratch, got) < count:
                continue
            hint, keys, k = got[:count].copy(), moved, kernels._smallest(moved, count, scratch, want)
        else:
            hint = RNG.choice(n, count, replace=False)
        picked = kernels._smallest_from(keys, count, hint, order, flags, got)
        assert not flags.any()
        if picked >= 0:
            used += 1
            assert picked == k == count
            np.testing.assert_array_equal(got[:count], want[:count])
    assert used > 100


def test_collisions_and_offroad_match_closed_loop():
    b, a, n, c = 5, 3, 30, 40
    xy = RNG.uniform(-20, 20, (b, a, 2))
    heading = RNG.uniform(-4, 4, (b, a))
    size = RNG.uniform(1, 5, (b, a, 2))
    index = RNG.integers(-1, n, (b, a))
    all_xy, all_heading = RNG.uniform(-20, 20, (b, n, 2)), RNG.uniform(-4, 4, (b, n))
    all_size, all_valid = RNG.uniform(1, 5, (b, n, 2)), RNG.random((b, n)) < 0.8
    want, _ = cl.collisions(xy, heading, size, index, all_xy, all_heading, all_size, all_valid)
    got = kernels.collisions(xy, heading, size, index, all_xy, all_heading, all_size, all_valid)
    assert want.any() and not want.all()
    np.testing.assert_array_equal(got, want)

    prev = xy + RNG.normal(0, 2, xy.shape)
    seg_a, seg_b = RNG.uniform(-20, 20, (b, a, c, 2)), RNG.uniform(-20, 20, (b, a, c, 2))
    seg = cl.segments(seg_a, seg_b)
    fields = tuple(np.ascontiguousarray(f) for f in (seg.ax, seg.ay, seg.abx, seg.aby, seg.ab2))
    mask, ctrl_mask = RNG.random((b, a, c)) < 0.7, RNG.random((b, a)) < 0.8
    lane, edge = RNG.random((b, a, c)) < 0.5, RNG.random((b, a, c)) < 0.3
    dist, frac = np.empty((b, a, c)), np.empty((b, a, c))
    kernels.candidate_distance(xy, fields, dist, frac)
    want_d, want_t = cl.distance_to_segments(xy[:, :, None], seg)
    np.testing.assert_array_equal(dist, want_d)
    np.testing.assert_array_equal(frac, want_t)
    none = np.zeros((b, a, c), np.int64)
    cands = kernels.CandidateArrays(none, mask, np.zeros((b, a, 2)), np.zeros((b, a)), seg_a, seg_b, none, lane,
                                    edge, fields)
    m = mask & ctrl_mask[..., None]
    crossed = (cl.segments_intersect(prev[:, :, None], xy[:, :, None], seg_a, seg_b) & m & edge).any(-1)
    for max_lane in (1.0, 3.0, 8.0):
        want_off, want_lane = cl.offroad_from(want_d, m & lane, crossed, max_lane, 1.5)
        off, lane_d = kernels.offroad(xy, prev, dist, cands, ctrl_mask, max_lane, 1.5)
        np.testing.assert_array_equal(off, want_off)
        np.testing.assert_array_equal(lane_d, want_lane)


def test_route_progress_and_path_position_match_numpy():
    b, n, t, k = 4, 6, 20, 7
    steps = RNG.normal(0, 1, (b, n, t, 2)).cumsum(2)
    count = RNG.integers(1, t + 1, (b, n))
    steps = np.where(np.arange(t)[None, None, :, None] < count[..., None, None], steps,
                     np.take_along_axis(steps, np.maximum(count - 1, 0)[..., None, None].repeat(2, -1), 2))
    s = np.concatenate([np.zeros((b, n, 1)), np.cumsum(np.linalg.norm(np.diff(steps, axis=2), axis=-1), -1)], -1)
    xy = RNG.normal(0, 5, (b, n, 2))
    np.testing.assert_array_equal(kernels.route_progress(xy, steps, s, count), cl.route_progress(xy, steps, s, count))

    query = RNG.uniform(-2, 25, (b, n, k))
    got_xy, got_h = path_position(LoggedPaths(steps, s, count, np.zeros((b, n))), query)
    # The numpy formula path_position had before its kernel.
    i = np.clip((s[:, :, None, :] <= query[..., None]).sum(-1) - 1, 0, max(t - 2, 0))
    j = np.minimum(i + 1, t - 1)
    s0, s1 = np.take_along_axis(s, i, -1), np.take_along_axis(s, j, -1)
    pa = np.take_along_axis(steps, i[..., None].repeat(2, -1), 2)
    pb = np.take_along_axis(steps, j[..., None].repeat(2, -1), 2)
    direction = pb - pa
    norm = np.linalg.norm(direction, axis=-1)
    unit = np.where(norm[..., None] > 1e-6, direction / np.maximum(norm, 1e-6)[..., None], 0.0)
    frac = np.clip(np.where(s1 - s0 > 1e-6, (query - s0) / np.maximum(s1 - s0, 1e-6), 0.0), 0.0, 1.0)
    want_xy = pa + frac[..., None] * direction + np.maximum(query - s1, 0.0)[..., None] * unit
    np.testing.assert_array_equal(got_xy, want_xy)
    np.testing.assert_array_equal(got_h, np.arctan2(unit[..., 1], unit[..., 0]))


def test_bicycle_step_and_float_mod_match_numpy():
    model = BicycleModel()
    m = 2000
    pose = AgentPose(RNG.normal(0, 50, m), RNG.normal(0, 50, m), RNG.uniform(-7, 7, m), RNG.uniform(-60, 60, m))
    action = RNG.uniform(-1.5, 1.5, (m, 2))
    action[:5] = np.nan
    got = model.step(pose, action)
    # The numpy formula BicycleModel.step had before its kernel.
    act = np.clip(action, -1.0, 1.0)
    new_speed = np.clip(pose.speed + act[:, 0] * model.max_accel * model.dt, -model.max_speed, model.max_speed)
    accel = (new_speed - pose.speed) / model.dt
    dist = pose.speed * model.dt + 0.5 * accel * model.dt**2
    dyaw = act[:, 1] * model.max_curvature * dist
    mid = pose.heading + 0.5 * dyaw
    want = (pose.x + dist * np.cos(mid), pose.y + dist * np.sin(mid),
            (pose.heading + dyaw + np.pi) % (2 * np.pi) - np.pi, new_speed)
    for g, w in zip((got.x, got.y, got.heading, got.speed), want):
        np.testing.assert_array_equal(g, w)
    one = model.step(AgentPose(1.0, 2.0, 0.5, 3.0), np.array([0.2, -0.4]))
    assert np.shape(one.x) == () and np.isfinite(one.heading)
    for a in np.concatenate([RNG.uniform(-30, 30, 200), [0.0, -0.0, np.pi, -np.pi, 2 * np.pi]]):
        want = np.float64(a) % (2 * np.pi)
        assert float_mod(a, 2 * np.pi) == want and np.signbit(float_mod(a, 2 * np.pi)) == np.signbit(want)


def test_engine_bicycle_rows_equal_step_and_expert_action():
    """The engine's [B,A] kernels (bicycle_step_rows, bicycle_expert_rows) against BicycleModel.step and
    expert_action (then zero where inactive, float32) bit for bit, NaN actions and gappy logs included."""
    model = BicycleModel()
    b, a, t = 7, 3, 40
    xy, heading, speed = RNG.normal(0, 30, (b, a, 2)), RNG.uniform(-7, 7, (b, a)), RNG.uniform(-20, 40, (b, a))
    actions = RNG.uniform(-1.5, 1.5, (b, a, 2))
    actions[0, 0] = np.nan
    out = PoseArrays(np.empty_like(xy), np.empty_like(heading), np.empty_like(speed))
    bicycle_step_rows(PoseArrays(xy, heading, speed), actions, model.limits, out)
    want = model.step(AgentPose(xy[..., 0], xy[..., 1], heading, speed), actions)
    np.testing.assert_array_equal(out.xy, np.stack([want.x, want.y], -1))
    np.testing.assert_array_equal(out.heading, want.heading)
    np.testing.assert_array_equal(out.speed, want.speed)

    log_xy = np.cumsum(RNG.normal(0, 1.5, (b, a, t, 2)), 2)
    log_valid = RNG.random((b, a, t)) < 0.8
    log_valid[1, 1] = False
    log_valid[2, 0, 10:] = False
    index = valid_index(log_valid)
    step = RNG.integers(0, t, b)
    step[3] = t - 1
    active = RNG.random((b, a)) < 0.8
    got = np.full((b, a, 2), 7.0, np.float32)
    bicycle_expert_rows(PoseArrays(xy, heading, speed), log_xy, index, step, active, model.limits, (3.0, 10), got)
    act = expert_action(model, AgentPose(xy[..., 0], xy[..., 1], heading, speed), log_xy, np.zeros((b, a, t)),
                        log_valid, step[:, None], index=index)
    np.testing.assert_array_equal(got, np.where(active[..., None], act, 0.0).astype(np.float32))


def _traffic_lights_numpy(engine: SceneBatch) -> np.ndarray:
    """observation._traffic_lights, the numpy formula of the `traffic_lights` rows before their kernel."""
    from mpp_env.envs.observation import TRAFFIC_LIGHT_DIM, finite_observation
    from mpp_env.sim.arrays import gather

    xy, heading, _ = engine.ctrl_pose()
    ox, oy = xy[..., 0], xy[..., 1]
    st, z = engine.state, engine.cfg.max_traffic_lights
    t = np.minimum(st.step, engine.signals.valid.shape[1] - 1)
    bidx = engine.scene_index
    valid = engine.signals.valid[bidx, t]  # [B,S]
    if not valid.any():
        return np.zeros((engine.B, engine.A, z, TRAFFIC_LIGHT_DIM), np.float32)
    group = engine.signals.group[bidx, t]
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    sx, sy = engine.signals.xy[:, None, :, 0], engine.signals.xy[:, None, :, 1]  # [B,1,S]
    dx, dy = sx - ox[..., None], sy - oy[..., None]
    lx, ly = c * dx + s * dy, c * dy - s * dx  # [B,A,S]
    dist = np.sqrt(lx * lx + ly * ly)
    d = np.where(valid[:, None], dist, np.inf)
    zz = min(z, d.shape[-1])
    pick = np.argsort(d, axis=-1, kind="stable")[..., :zz]
    ok = np.isfinite(gather(d, pick, -1)) & engine.active[..., None]
    pg = gather(np.broadcast_to(group[:, None], d.shape), pick, -1)
    feats = np.concatenate([np.stack([gather(lx, pick, -1), gather(ly, pick, -1), gather(dist, pick, -1)], -1),
                            np.eye(4)[pg], np.ones(pick.shape + (1,))], -1)
    feats = finite_observation(feats, ok)
    if zz < z:
        feats = np.pad(feats, ((0, 0), (0, 0), (0, z - zz), (0, 0)))
    return feats


@pytest.mark.parametrize("z", [0, 1, 3, 8])
def test_traffic_light_rows_match_numpy(z):
    scenes = [random_scenario(i, num_tracks=6, num_signals=int(RNG.integers(0, 6))) for i in range(4)]
    e = SceneBatch(EnvConfig(data=scenes, predictor=None, max_traffic_lights=z), 4, 2)
    e.load(list(range(4)), scenes, [np.array([0, 1])] * 4)
    e.deactivate(np.array([[False, True], [False, False], [False, False], [True, False]]))
    rows = 0
    for _ in range(12):
        e.step(RNG.uniform(-1, 1, (4, 2, 2)))
        xy, heading, speed = e.ctrl_pose()
        want = _traffic_lights_numpy(e)
        got = np.full_like(want, 7.0)
        sg = e.signals
        kernels.traffic_light_rows(kernels.ControlledPose(xy, heading, speed), sg.xy, sg.group, sg.valid,
                                   e.state.step, e.active, got)
        np.testing.assert_array_equal(got, want)
        rows += int(want[..., 7].sum())
    assert rows > 0 or z == 0


def test_the_kernels_angle_wrap_is_wrap_angle_bit_for_bit():
    angles = np.concatenate([RNG.uniform(-40, 40, 500), [0.0, -0.0, np.pi, -np.pi, 3 * np.pi, 1e-300, -1e-300]])
    got = np.array([wrap_angle_value(a) for a in angles])
    np.testing.assert_array_equal(got, wrap_angle(angles))
    assert (got >= -np.pi).all() and (got < np.pi).all()


@pytest.mark.parametrize("sim_agents", ["log", "idm"])
def test_image_load_equals_a_full_load(sim_agents):
    scenes = [random_scenario(i, num_tracks=5 + 3 * i, num_steps=30 + 5 * i, num_map_points=150 + 100 * i,
                              num_polylines=8 + 4 * i, num_signals=2)
              for i in range(3)]
    cfg = EnvConfig(data=scenes, predictor=None, sim_agents=sim_agents)
    ctrl = [np.array([0]), np.array([1]), np.array([0])]
    warm = SceneBatch(cfg, 3)
    warm.load([0, 1, 2], scenes, ctrl)
    for _ in range(6):
        warm.step(RNG.uniform(-1, 1, (3, 1, 2)))
    full_load = warm._load_slot
    warm._load_slot = None  # the image path must not take the full load's steps
    warm.load([1], [scenes[0]], [ctrl[0]])  # scene 0 again, into slot 1: served from its image
    warm._load_slot = full_load
    cold = SceneBatch(cfg, 3)
    cold.load([0, 1, 2], [scenes[2], scenes[0], scenes[1]], [ctrl[2], ctrl[0], ctrl[1]])
    cold.load([0, 2], [scenes[0], scenes[2]], [ctrl[0], ctrl[2]])  # same padding as `warm`
    for got, want in zip(warm._slot_arrays(), cold._slot_arrays()):
        np.testing.assert_array_equal(got[1], want[1])
    # What reads the controlled agent's path (the frame's route, the bench's IDM ego) reads the loaded scene's,
    # also under log replay, where an image leaves the other agents' paths out.
    for name in ("xy", "s", "count", "desired_speed"):
        np.testing.assert_array_equal(getattr(warm.controlled_paths, name)[1], getattr(cold.controlled_paths, name)[1])
    np.testing.assert_array_equal(render_scene(warm, 1, 96, 96), render_scene(cold, 1, 96, 96))


def test_an_image_keeps_only_the_tracks_history_unless_their_future_is_not_zero():
    scenes = [random_scenario(i, num_tracks=6, num_steps=30, num_map_points=150, num_polylines=8) for i in range(2)]
    engine = SceneBatch(EnvConfig(data=scenes, predictor=None), 2)
    engine.load([0, 1], scenes, [np.array([0]), np.array([1])])
    layout = engine._slot_bytes()
    t_count = engine.state.num_steps
    per_step = np.array([tr.shape[2] // t_count for tr in layout[3]])
    _, widths = engine._packed_image(layout, 1)
    np.testing.assert_array_equal(widths, (engine.state.start_step[1] + 1) * per_step)
    engine.state.speed[1, 2, -1] = 3.0  # a track column past the start that is not zero: the image keeps them all
    _, widths = engine._packed_image(layout, 1)
    np.testing.assert_array_equal(widths, t_count * per_step)


def test_vector_env_runs_with_kernels_on_every_dynamics():
    for dynamics in ("bicycle", "delta"):
        data = [random_scenario(i, num_tracks=12, num_map_points=400, num_polylines=20) for i in range(2)]
        vec = mpp_env.make_vec(2, data=data, predictor=None, dynamics=dynamics)
        obs, info = vec.reset(seed=1)
        for _ in range(30):
            obs, reward, terminated, truncated, info = vec.step(info["expert_action"])
            assert all(np.isfinite(v).all() for v in obs.values()) and np.isfinite(reward).all()


def _refresh_all(engine: SceneBatch, counts: np.ndarray) -> tuple[np.ndarray, ...]:
    """Forced candidate refresh of every agent of `engine` with the given block counts; its outputs (copies)."""
    from mpp_env.data.enums import IS_LANE, IS_ROAD_EDGE

    e = engine
    xy, _, _ = e.ctrl_pose()
    c = e.candidates
    outs = [np.zeros_like(x) for x in (c.index, c.mask, c.center, c.a, c.b, c.type, c.lane, c.edge)]
    reach = np.full_like(e.candidates.reach, -1.0)
    fields = tuple(np.zeros_like(f) for f in e.candidates.segment_fields)
    p = min(e.cfg.max_road_segments, e.map.size)
    road = tuple(kernels.MapArrays(*e.map.kernel_arrays())._replace(block_count=counts))
    out = tuple(kernels.CandidateArrays(outs[0], outs[1], outs[2], reach, *outs[3:], fields))
    kernels.refresh_candidates(xy, e.ctrl_mask, np.ones_like(e.ctrl_mask), road, IS_LANE, IS_ROAD_EDGE, p, out)
    return (*outs, reach, *fields)


def test_pruned_candidate_search_equals_the_full_search():
    cfg = EnvConfig(data=None, predictor=None)
    scenes = [random_scenario(s, num_tracks=12, num_map_points=3000 + 500 * s) for s in range(4)]
    engine = SceneBatch(cfg, 4, 2)
    engine.load(list(range(4)), scenes, [np.array([0, 1])] * 4)
    atlas = engine.map
    for o, n in zip(atlas.offset, atlas.length):  # each map's blocks: from its offset, counting its segments
        assert o % kernels.SEGMENT_BLOCK == 0
        blocks = slice(o // kernels.SEGMENT_BLOCK, -(-(o + n) // kernels.SEGMENT_BLOCK))
        assert atlas.block_count[blocks].sum() == n
    for _ in range(5):  # the loaded positions, then random ones across and beyond each map
        pruned = _refresh_all(engine, engine.map.block_count)
        full = _refresh_all(engine, np.zeros_like(engine.map.block_count))  # no block counts: nothing pruned
        for got, want in zip(pruned, full):
            np.testing.assert_array_equal(got, want)
        engine._now["ctrl_pose"] = (RNG.uniform(-150, 150, (4, 2, 2)),) + engine._now["ctrl_pose"][1:]


def test_kernel_cache_is_keyed_on_helper_sources(tmp_path, monkeypatch):
    import importlib

    from mpp_env.sim.arrays import key_cache_on_sources

    (tmp_path / "jit_helper.py").write_text("from numba import njit\n\n@njit(cache=True)\ndef one():\n    return 1\n")
    (tmp_path / "jit_user.py").write_text("from numba import njit\nfrom jit_helper import one\n\n"
                                          "@njit(cache=True)\ndef two():\n    return one() + 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    user = importlib.import_module("jit_user")
    assert user.two() == 2
    assert key_cache_on_sources(vars(user), "jit_helper")  # no digest yet: keyed now
    assert not key_cache_on_sources(vars(user), "jit_helper")  # unchanged sources: the cache stays
    assert (tmp_path / "__pycache__" / "jit_user.sources").exists()
    (tmp_path / "jit_helper.py").write_text("from numba import njit\n\n@njit(cache=True)\ndef one():\n    return 5\n")
    assert key_cache_on_sources(vars(user), "jit_helper")  # an edited helper: the user's cache is flushed


def _search_radius_by_argsort(x, y, boxes, counts, need):
    """The pre-selection formula of kernels._search_radius: blocks by np.argsort of their farthest corner."""
    fx = np.maximum(np.abs(x - boxes[:, 0]), np.abs(x - boxes[:, 2]))
    fy = np.maximum(np.abs(y - boxes[:, 1]), np.abs(y - boxes[:, 3]))
    upper = np.where(counts == 0, np.inf, np.sqrt(fx * fx + fy * fy))
    held = 0
    for k in np.argsort(upper):
        if not np.isfinite(upper[k]):
            break
        held += counts[k]
        if held >= need:
            return upper[k]
    return np.inf


def test_search_radius_equals_the_argsort_walk():
    """Random blocks, empty blocks, tied corners (copied boxes) and needs beyond what the blocks hold."""
    for trial in range(200):
        nb = int(RNG.integers(1, 40))
        lo = RNG.uniform(-100, 100, (nb, 2)).round(int(RNG.integers(0, 3)))
        boxes = np.concatenate([lo, lo + RNG.uniform(0, 30, (nb, 2)).round(1)], 1)
        if trial % 3 == 0:
            boxes[nb // 2:] = boxes[0]  # ties
        counts = RNG.integers(0, 33, nb) * (RNG.random(nb) > 0.2)
        x, y = RNG.uniform(-120, 120, 2).round(1)
        need = int(RNG.integers(1, max(2, counts.sum() + 5)))
        lower, upper = np.empty(nb), np.empty(nb)
        got = kernels._search_radius(x, y, boxes, counts.astype(np.int64), need, lower, upper)
        assert got == _search_radius_by_argsort(x, y, boxes, counts, need)


def test_env_kernels_import_without_torch():
    # The demo's kernel-compiling helper imports these; mpp_env.predictor's names load lazily, so torch stays out.
    assert modules_loaded_after("import mpp_env.envs.kernels, mpp_env.predictor.road_kernels, mpp_env.predictor",
                                ("torch",)) == [False]
    assert modules_loaded_after("from mpp_env.predictor import PredictorConfig", ("torch",)) == [False]
    assert modules_loaded_after("from mpp_env.predictor import MultiPathPP", ("torch",)) == [True]


def test_map_atlas_rebuilt_when_full_changes_nothing(monkeypatch):
    """A small atlas budget (rebuilt with the loaded and a few cached maps at most every few loads) gives the same
    rollout as the default one; the slots always point at their own maps."""
    from mpp_env.envs import batch

    data = [random_scenario(i, num_tracks=6 + i % 5, num_map_points=200 + 300 * (i % 4), num_polylines=6 + i % 5)
            for i in range(12)]

    def rollout() -> tuple[list, batch.SceneBatch]:
        vec = mpp_env.make_vec(3, data=data, predictor=None)
        obs, _ = vec.reset(seed=2)
        vec.action_space.seed(2)
        out = [obs]
        for _ in range(120):
            obs, reward, terminated, truncated, _ = vec.step(vec.action_space.sample())
            out.append((obs, reward, terminated, truncated))
        return out, vec.engine

    want, _ = rollout()
    monkeypatch.setattr(batch, "_ATLAS_BYTES", batch._ATLAS_SEGMENT_BYTES * 2500)
    got, engine = rollout()
    assert engine.loads >= 15 and len(engine.map.where) < len(data)  # rebuilt: not every map is still there
    for w, g in zip(want, got):
        for x, y in zip(w if isinstance(w, tuple) else (w,), g if isinstance(g, tuple) else (g,)):
            if isinstance(x, dict):
                for k in x:
                    np.testing.assert_array_equal(x[k], y[k])
            else:
                np.testing.assert_array_equal(x, y)
    atlas = engine.map
    assert atlas.used <= 2500 + 3 * 2000
    for b, (key, m) in enumerate(engine._slot_maps):
        o, n = atlas.offset[b], atlas.length[b]
        assert atlas.where[key] == (o, n) and n == len(m.seg_type)
        np.testing.assert_array_equal(atlas.a[o: o + n], m.seg_a)
