"""Closed-loop metrics on hand-built scenes: box overlap, a collision, an offroad exit, a perfect replay."""

from __future__ import annotations

import numpy as np
import pytest

from mpp_env.data.enums import ObjectType, PolylineType
from mpp_env.data.scenario import Scenario, polylines_from_list
from mpp_env.envs.replay import MPPReplay
from mpp_env.metrics import closed_loop as cl

T = 41


def straight_track(x0: float, y0: float, heading: float, speed: float, steps: int = T) -> tuple:
    t = np.arange(steps) * 0.1
    d = np.stack([np.cos(heading), np.sin(heading)]) * speed
    xy = np.array([x0, y0]) + t[:, None] * d
    return xy, np.full(steps, heading), np.broadcast_to(d, (steps, 2))


def make_scene(tracks: list[tuple], lane_y: tuple[float, ...] = (0.0,), edges_y: tuple[float, ...] = (-4.0, 4.0),
               scenario_id: str = "hand") -> Scenario:
    n = len(tracks)
    xy = np.stack([t[0] for t in tracks])
    heading = np.stack([t[1] for t in tracks])
    vel = np.stack([t[2] for t in tracks])
    xs = np.linspace(-100, 300, 201)
    polys = [np.stack([xs, np.full_like(xs, y)], -1) for y in lane_y]
    types = [int(PolylineType.LANE_SURFACE_STREET)] * len(lane_y)
    polys += [np.stack([xs, np.full_like(xs, y)], -1) for y in edges_y]
    types += [int(PolylineType.ROAD_EDGE_BOUNDARY)] * len(edges_y)
    return Scenario(
        scenario_id=scenario_id, source="test", dt=0.1, current_index=5, sdc_index=0,
        xy=xy, z=np.zeros((n, T)), heading=heading, velocity=vel,
        size=np.broadcast_to(np.array([4.5, 2.0, 1.5]), (n, T, 3)), valid=np.ones((n, T), bool),
        object_type=np.full(n, int(ObjectType.VEHICLE)), track_id=np.arange(n), tracks_to_predict=np.arange(n),
        speed_limit=np.zeros(len(polys)), **polylines_from_list(polys, types),
    ).validate()


def run_episode(env: MPPReplay, policy) -> tuple[list[dict], dict]:
    obs, info = env.reset(seed=0)
    infos = []
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(info))
        assert np.isfinite(reward)
        infos.append(info)
        if terminated or truncated:
            return infos, info


def test_boxes_overlap_separating_axis():
    size = np.array([4.0, 2.0])
    o = np.zeros(2)
    assert cl.boxes_overlap(o, 0.0, size, np.array([3.9, 0.0]), 0.0, size)
    assert not cl.boxes_overlap(o, 0.0, size, np.array([4.1, 0.0]), 0.0, size)
    assert not cl.boxes_overlap(o, 0.0, size, np.array([0.0, 2.1]), 0.0, size)
    # Rotated 45 degrees: the corner reaches 0.5*(4+2)/sqrt(2) = 2.12 m along x from its centre.
    assert cl.boxes_overlap(o, 0.0, size, np.array([4.0, 0.0]), np.pi / 4, size)
    assert not cl.boxes_overlap(o, 0.0, size, np.array([4.2, 0.0]), np.pi / 4, size)
    # Broadcast over a batch of pairs.
    xs = np.stack([np.linspace(0, 10, 11), np.zeros(11)], -1)
    hits = cl.boxes_overlap(o[None], np.zeros(1), size[None], xs, np.zeros(11), np.broadcast_to(size, (11, 2)))
    assert hits.tolist() == [True] * 5 + [False] * 6  # touching (x = 4) counts as contact


def test_segment_geometry():
    d, t = cl.point_segment_distance(np.array([1.0, 1.0]), np.array([0.0, 0.0]), np.array([2.0, 0.0]))
    assert d == pytest.approx(1.0) and t == pytest.approx(0.5)
    assert cl.segments_intersect(np.array([0.0, -1.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]),
                                 np.array([1.0, 0.0]))
    assert not cl.segments_intersect(np.array([0.0, 0.5]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]),
                                     np.array([1.0, 0.0]))


def test_kinematics_and_goal():
    xy = np.stack([np.arange(4) * 1.0, np.zeros(4)], -1)[None, None]
    speed = np.array([10.0, 10.0, 11.0, 13.0])[None, None]
    accel, curvature, jerk = cl.kinematics(xy, np.zeros((1, 1, 4)), speed, np.array([0.1]))
    assert accel[0, 0] == pytest.approx(20.0) and jerk[0, 0] == pytest.approx(100.0) and curvature[0, 0] == 0
    assert cl.infeasible(accel, curvature, np.ones((1, 1)))[0, 0]
    assert cl.goal_reached(np.zeros((1, 1, 2)), np.array([[[1.0, 1.0]]]))[0, 0]
    assert not cl.goal_reached(np.zeros((1, 1, 2)), np.array([[[3.0, 0.0]]]))[0, 0]


def test_route_progress_projects_onto_the_path():
    route = np.stack([np.arange(5) * 10.0, np.zeros(5)], -1)[None, None]
    s = np.arange(5) * 10.0
    prog = cl.route_progress(np.array([[[25.0, 3.0]]]), route, s[None, None], np.array([[5]]))
    assert prog[0, 0] == pytest.approx(25.0)


def test_perfect_replay_has_clean_metrics():
    ego = straight_track(0.0, 0.0, 0.0, 10.0)
    other = straight_track(0.0, 3.5, 0.0, 10.0)  # the next lane over: never touches the ego
    sc = make_scene([ego, other], lane_y=(0.0, 3.5), edges_y=(-2.0, 5.5))
    env = MPPReplay(data=[sc], predictor=None)
    infos, last = run_episode(env, lambda info: info["expert_action"])
    m = last["metrics"]
    assert not m["collision"] and not m["offroad"] and m["goal_reached"]
    assert m["log_divergence"] < 0.05 and m["infeasible_rate"] == 0.0
    assert m["progress_ratio"] == pytest.approx(1.0, abs=0.02)
    assert m["steps"] == T - 1 - sc.current_index
    assert last["terms"]["goal"] == 1.0 or any(i["terms"]["goal"] == 1.0 for i in infos)


def test_collision_with_a_logged_agent_terminates():
    ego = straight_track(0.0, 0.0, 0.0, 10.0)
    oncoming = straight_track(60.0, 0.0, np.pi, 10.0)  # head-on in the same lane: meets after ~3 s
    env = MPPReplay(data=[make_scene([ego, oncoming])], predictor=None)
    infos, last = run_episode(env, lambda info: info["expert_action"])
    assert last["metrics"]["collision"] and last["terms"]["collision"] == 1.0
    assert len(infos) < T - 6  # terminated before the log ends
    assert not any(i["metrics"]["offroad"] for i in infos)


def test_offroad_exit_across_a_road_edge():
    ego = straight_track(0.0, 0.0, 0.0, 10.0)
    env = MPPReplay(data=[make_scene([ego], edges_y=(-4.0, 4.0))], predictor=None)
    infos, last = run_episode(env, lambda info: np.array([0.0, 1.0], np.float32))  # full left turn
    assert last["metrics"]["offroad"] and last["terms"]["offroad"] == 1.0
    assert not last["metrics"]["collision"]


def test_offroad_far_from_lanes_without_edges():
    ego = straight_track(0.0, 0.0, 0.0, 10.0)
    env = MPPReplay(data=[make_scene([ego], edges_y=())], predictor=None, terminate_on=())
    infos, _ = run_episode(env, lambda info: np.array([0.0, 0.5], np.float32))
    flags = [i["metrics"]["offroad"] for i in infos]
    assert not flags[0] and flags[-1]


def test_episode_metrics_accumulate_and_reset():
    em = cl.EpisodeMetrics((2, 1))
    step = {k: np.zeros((2, 1), bool) for k in ("collision", "offroad", "goal_reached", "infeasible")}
    step.update(progress=np.ones((2, 1)), log_divergence=np.array([[1.0], [3.0]]), jerk=np.ones((2, 1)))
    step["collision"] = np.array([[True], [False]])
    em.update(step, np.ones((2, 1), bool))
    em.update({**step, "collision": np.zeros((2, 1), bool)}, np.array([[True], [False]]))
    r = em.result()
    assert r["collision"].tolist() == [[True], [False]]
    assert r["steps"].tolist() == [[2], [1]]
    assert r["log_divergence"].tolist() == [[1.0], [3.0]]
    em.reset(np.array([True, False]))
    assert em.result()["steps"].tolist() == [[0], [1]]


def test_episode_metrics_result_is_the_numpy_formula_bit_for_bit():
    """EpisodeMetrics.result's kernel against the numpy formulas it replaced, on random accumulated episodes (routes
    under half a metre, agents never active) and with its arrays fresh on every call."""
    rng = np.random.default_rng(5)
    shape = (6, 3)
    em = cl.EpisodeMetrics(shape)
    em.reset(route_length=rng.choice([0.2, 0.7, 30.0], shape))
    for _ in range(9):
        step = {k: rng.random(shape) < 0.3 for k in ("collision", "offroad", "goal_reached", "infeasible")}
        step.update(progress=rng.normal(5, 3, shape), log_divergence=rng.exponential(2, shape),
                    jerk=rng.normal(0, 4, shape))
        em.update(step, rng.random(shape) < 0.8)
    f, flags = em._f, em._any
    steps = np.maximum(f[3], 1)
    means = f[:3] / steps
    want = {"collision": flags[0], "offroad": flags[1], "goal_reached": flags[2], "progress": f[5],
            "progress_ratio": np.where(em._route_length > 0.5, f[5] / em._route_length, 1.0),
            "log_divergence": means[0], "max_log_divergence": f[4], "infeasible_rate": means[1],
            "mean_abs_jerk": means[2], "steps": f[3].astype(np.int64)}
    got = em.result()
    assert list(got) == list(want)
    for k, v in want.items():
        assert got[k].dtype == v.dtype and np.array_equal(got[k], v), k
    got["steps"][:] = -1
    assert em.result()["steps"].min() >= 0  # a caller's writes do not reach the accumulators


def test_collisions_prefilter_matches_brute_force():
    rng = np.random.default_rng(0)
    b, a, n = 8, 3, 40
    all_xy, all_h = rng.uniform(-20, 20, (b, n, 2)), rng.uniform(-3, 3, (b, n))
    all_size, all_valid = rng.uniform(0.5, 5, (b, n, 2)), rng.random((b, n)) > 0.2
    idx = rng.integers(0, n, (b, a))

    def take(x):
        return x[np.arange(b)[:, None], idx]

    collided, overlap = cl.collisions(take(all_xy), take(all_h), take(all_size), idx, all_xy, all_h, all_size,
                                      all_valid)
    brute = cl.boxes_overlap(take(all_xy)[:, :, None], take(all_h)[:, :, None], take(all_size)[:, :, None],
                             all_xy[:, None], all_h[:, None], all_size[:, None])
    brute &= all_valid[:, None] & (np.arange(n)[None, None] != idx[..., None])
    assert overlap.sum() > 0 and (overlap == brute).all() and (collided == brute.any(-1)).all()


def test_prepared_segments_and_routes_match_the_direct_functions():
    """The prepared forms the env caches per episode (Segments, Route, offroad_from) give bit-identical results."""
    rng = np.random.default_rng(1)
    b, a, c, t = 4, 2, 30, 12
    p = rng.uniform(-10, 10, (b, a, 2))
    prev = p + rng.normal(0, 2, (b, a, 2))
    seg_a, seg_b = rng.uniform(-10, 10, (b, a, c, 2)), rng.uniform(-10, 10, (b, a, c, 2))
    seg_b[:, :, 0] = seg_a[:, :, 0]  # a zero-length segment
    d, frac = cl.point_segment_distance(p[:, :, None], seg_a, seg_b)
    d2, frac2 = cl.distance_to_segments(p[:, :, None], cl.segments(seg_a, seg_b))
    assert (d == d2).all() and (frac == frac2).all()
    lane, edge = rng.random((b, a, c)) > 0.5, rng.random((b, a, c)) > 0.7
    lane[0, 0] = False  # no lane nearby: judged by the edges alone
    crossed = (cl.segments_intersect(prev[:, :, None], p[:, :, None], seg_a, seg_b) & edge).any(-1)
    want = cl.offroad(p, prev, seg_a, seg_b, lane, seg_a, seg_b, edge, 3.0)
    got = cl.offroad_from(d, lane, crossed, 3.0)
    assert all((w == g).all() for w, g in zip(want, got))
    route_xy = np.cumsum(rng.normal(0, 1, (b, a, t, 2)), 2)
    route_s = np.concatenate([np.zeros((b, a, 1)), np.cumsum(np.linalg.norm(np.diff(route_xy, axis=2), axis=-1), -1)],
                             -1)
    count = rng.integers(1, t + 1, (b, a))
    want = cl.route_progress(p, route_xy, route_s, count)
    assert (cl.progress_on_route(p, cl.Route.of(route_xy, route_s, count)) == want).all()


def test_touching_boxes_overlap_unless_positive_area_is_asked_for():
    from mpp_env.metrics.closed_loop import boxes_overlap

    a, b = np.array([0.0, 0.0]), np.array([4.0, 0.0])  # 4 m boxes sharing an edge at x = 2
    size, heading = np.array([4.0, 2.0]), np.array(0.0)
    assert boxes_overlap(a, heading, size, b, heading, size)
    assert not boxes_overlap(a, heading, size, b, heading, size, positive_area=True)
    assert boxes_overlap(a, heading, size, b - [0.5, 0.0], heading, size, positive_area=True)
