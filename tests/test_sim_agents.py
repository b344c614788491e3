"""IDM sim agents: they follow their logged path, stop behind what is on it, yield at crossings and merges,
never drive through the controlled vehicle, and leave where their logged track leaves."""

from __future__ import annotations

import numpy as np
import pytest

from mpp_env.data import ObjectType, Scenario
from mpp_env.data.enums import PolylineType
from mpp_env.data.scenario import polylines_from_list
from mpp_env.metrics.closed_loop import boxes_overlap
from mpp_env.sim import agents
from mpp_env.sim.state import SimState, advance, single_scene, stack_scenes

T = 91
DT = 0.1
LENGTH, WIDTH = 4.5, 2.0


def track(x0: float, y0: float, heading: float, speed: float, stop_at: float | None = None,
          steps: int = T) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A straight logged track at constant `speed`, or braking to rest `stop_at` m from its start."""
    direction = np.array([np.cos(heading), np.sin(heading)])
    t = np.arange(steps) * DT
    if stop_at is None:
        s, v = speed * t, np.full(steps, speed)
    else:
        decel = speed**2 / (2 * stop_at) if stop_at > 0 else np.inf
        t_stop = speed / decel if speed > 0 else 0.0
        s = np.where(t < t_stop, speed * t - 0.5 * decel * t**2, stop_at)
        v = np.maximum(speed - decel * t, 0.0)
    xy = np.array([x0, y0]) + s[:, None] * direction
    return xy, np.full(steps, heading), v[:, None] * direction


def scenario(tracks: list[tuple], valid: np.ndarray | None = None) -> Scenario:
    n = len(tracks)
    xs = np.linspace(-150, 150, 101)
    polys = [np.stack([xs, np.zeros_like(xs)], -1), np.stack([np.zeros_like(xs), xs], -1)]
    valid = np.ones((n, T), bool) if valid is None else valid
    xy = np.where(valid[..., None], np.stack([t[0] for t in tracks]), 0.0)
    return Scenario(
        scenario_id="idm", source="test", dt=DT, current_index=5, sdc_index=0, xy=xy, z=np.zeros((n, T)),
        heading=np.where(valid, np.stack([t[1] for t in tracks]), 0.0),
        velocity=np.where(valid[..., None], np.stack([t[2] for t in tracks]), 0.0),
        size=np.where(valid[..., None], np.array([LENGTH, WIDTH, 1.5]), 0.0), valid=valid,
        object_type=np.full(n, int(ObjectType.VEHICLE)), track_id=np.arange(n), tracks_to_predict=np.arange(n),
        speed_limit=np.zeros(2), **polylines_from_list(polys, [int(PolylineType.LANE_SURFACE_STREET)] * 2),
    ).validate()


def rollout(sc: Scenario, simulated: list[int], controlled: int = 0) -> SimState:
    """Step the scene to its end: the `simulated` tracks by IDM, every other track replays its log."""
    is_sim = np.zeros(sc.num_tracks, bool)
    is_sim[simulated] = True
    is_ctrl = np.zeros(sc.num_tracks, bool)
    is_ctrl[controlled] = True
    st = stack_scenes([single_scene(sc, is_ctrl, is_sim)])
    paths = agents.logged_paths(st)
    s, speed = agents.idm_start(st, paths)
    while not st.done.all():
        (xy, heading, v, valid), s, speed = agents.idm_step(st, paths, s, speed)
        log = agents.log_replay(st)
        use = st.simulated
        xy = np.where(use[..., None], xy, log[0])
        heading, v, valid = (np.where(use, a, b) for a, b in zip((heading, v, valid), log[1:]))
        advance(st, xy, heading, v, valid)
    return st


def overlaps(st: SimState, i: int, j: int) -> np.ndarray:
    """[T] whether the boxes of agents i and j overlap at each step (both valid)."""
    both = st.valid[0, i] & st.valid[0, j]
    size = st.size[0]
    hit = boxes_overlap(st.xy[0, i], st.heading[0, i], np.broadcast_to(size[i], (T, 2)),
                        st.xy[0, j], st.heading[0, j], np.broadcast_to(size[j], (T, 2)))
    return hit & both


def test_stops_behind_a_stopped_leader() -> None:
    # Track 0 (controlled) is parked 40 m ahead; the IDM follower's log drives straight through it.
    sc = scenario([track(40.0, 0.0, 0.0, 0.0), track(0.0, 0.0, 0.0, 12.0)])
    st = rollout(sc, simulated=[1])
    assert not overlaps(st, 0, 1).any()
    assert st.speed[0, 1, -1] < 0.1
    gap = st.xy[0, 0, -1, 0] - st.xy[0, 1, -1, 0] - LENGTH
    assert 0.5 < gap < 8.0  # stops close behind, not far back
    # The log itself would have collided: the test scene really needs the IDM.
    assert (np.abs(sc.xy[1, :, 0] - 40.0) < LENGTH).any()


def test_stops_behind_a_braking_idm_leader() -> None:
    # Both IDM: the leader's log brakes to rest, the follower's log keeps going at 15 m/s.
    sc = scenario([track(-100.0, 50.0, 0.0, 5.0), track(30.0, 0.0, 0.0, 10.0, stop_at=20.0),
                   track(0.0, 0.0, 0.0, 15.0)])
    st = rollout(sc, simulated=[1, 2])
    assert not overlaps(st, 1, 2).any()
    assert st.speed[0, 2, -1] < 0.5


def test_yields_to_a_crossing_agent_that_arrives_first() -> None:
    # The crosser (controlled, replayed) reaches the crossing at 2.5 s, the IDM agent would at 3 s.
    sc = scenario([track(0.0, -25.0, np.pi / 2, 10.0), track(-30.0, 0.0, 0.0, 10.0)])
    st = rollout(sc, simulated=[1])
    assert not overlaps(st, 0, 1).any()
    assert (sc.xy[0, :, 1] > 0).any() and overlap_in_log(sc, 0, 1)
    # It passes the crossing only after the crosser has cleared it.
    passes = np.argmax(st.xy[0, 1, :, 0] > -LENGTH / 2)
    assert passes > 0 and st.xy[0, 0, passes, 1] > WIDTH


def test_does_not_yield_to_crossing_traffic_far_away() -> None:
    sc = scenario([track(0.0, -120.0, np.pi / 2, 10.0), track(-30.0, 0.0, 0.0, 10.0)])
    st = rollout(sc, simulated=[1])
    assert st.speed[0, 1, sc.current_index:].min() > 9.0


def test_two_idm_agents_at_a_crossing_take_turns() -> None:
    # Both simulated, arriving together: one goes first, neither collides, both get through.
    sc = scenario([track(-100.0, 80.0, 0.0, 5.0), track(0.0, -30.0, np.pi / 2, 10.0), track(-30.0, 0.0, 0.0, 10.0)])
    st = rollout(sc, simulated=[1, 2])
    assert overlap_in_log(sc, 1, 2)
    assert not overlaps(st, 1, 2).any()
    assert st.xy[0, 1, -1, 1] > 10.0 and st.xy[0, 2, -1, 0] > 10.0


def test_never_drives_through_the_controlled_vehicle() -> None:
    # The controlled vehicle cuts in from the next lane 15 m ahead and brakes to rest in the IDM agent's lane.
    xy = np.zeros((T, 2))
    xy[:, 0] = 15.0 + np.minimum(np.arange(T) * DT, 2.0) * 6.0
    xy[:, 1] = np.clip(3.5 - np.arange(T) * DT * 2.0, 0.0, 3.5)
    vel = np.gradient(xy, DT, axis=0)
    heading = np.arctan2(vel[:, 1], vel[:, 0] + 1e-9)
    cut_in = (xy, np.where(np.linalg.norm(vel, axis=1) > 0.1, heading, 0.0), vel)
    sc = scenario([cut_in, track(0.0, 0.0, 0.0, 12.0)])
    st = rollout(sc, simulated=[1])
    assert overlap_in_log(sc, 0, 1)
    assert not overlaps(st, 0, 1).any()
    assert (st.xy[0, 1, :, 0] < st.xy[0, 0, :, 0]).all()  # never got past it


def test_yields_to_the_controlled_vehicle_arriving_just_after_it() -> None:
    # The controlled vehicle arrives 0.5 s after the IDM agent would: the IDM agent still gives way.
    sc = scenario([track(0.0, -35.0, np.pi / 2, 10.0), track(-30.0, 0.0, 0.0, 10.0)])
    st = rollout(sc, simulated=[1])
    assert overlap_in_log(sc, 0, 1)
    assert not overlaps(st, 0, 1).any()


def test_a_track_that_ends_in_the_log_leaves_at_its_end() -> None:
    valid = np.ones((2, T), bool)
    valid[1, 40:] = False  # the logged vehicle leaves the scene after 4 s (e.g. off the end of the road)
    sc = scenario([track(-100.0, 50.0, 0.0, 5.0), track(0.0, 0.0, 0.0, 10.0)], valid)
    st = rollout(sc, simulated=[1])
    gone = ~st.valid[0, 1, sc.current_index:]
    assert gone.any() and gone[-1]
    # A track logged to the scene's end is kept (past its path's end it drives straight on).
    st = rollout(scenario([track(-100.0, 50.0, 0.0, 5.0), track(0.0, 0.0, 0.0, 10.0)]), simulated=[1])
    assert st.valid[0, 1].all()


@pytest.mark.parametrize("batch", [1, 3])
def test_batched_scenes_step_independently(batch: int) -> None:
    scenes = [scenario([track(40.0, 0.0, 0.0, 0.0), track(0.0, 0.0, 0.0, 12.0)]),
              scenario([track(0.0, -25.0, np.pi / 2, 10.0), track(-30.0, 0.0, 0.0, 10.0)]),
              scenario([track(-100.0, 50.0, 0.0, 5.0), track(0.0, 0.0, 0.0, 10.0)])][:batch]
    masks = [(np.array([True, False]), np.array([False, True]))] * batch
    st = stack_scenes([single_scene(sc, c, s) for sc, (c, s) in zip(scenes, masks)])
    paths = agents.logged_paths(st)
    s, speed = agents.idm_start(st, paths)
    (xy, _, _, _), _, _ = agents.idm_step(st, paths, s, speed)
    for b, sc in enumerate(scenes):
        one = stack_scenes([single_scene(sc, *masks[b])])
        p1 = agents.logged_paths(one)
        (xy1, _, _, _), _, _ = agents.idm_step(one, p1, *agents.idm_start(one, p1))
        np.testing.assert_allclose(xy[b, 1], xy1[0, 1], atol=1e-9)


def overlap_in_log(sc: Scenario, i: int, j: int) -> bool:
    """Whether the logged boxes of tracks i and j overlap at some step (the scene needs a reaction)."""
    size = np.array([LENGTH, WIDTH])
    return bool(boxes_overlap(sc.xy[i], sc.heading[i], np.broadcast_to(size, (T, 2)), sc.xy[j], sc.heading[j],
                              np.broadcast_to(size, (T, 2))).any())


def test_the_leader_search_kernels_give_the_numpy_passes_bit_for_bit():
    """idm_leaders (projection and conflict kernels) and path_position (bisection on ordered arc lengths) against the
    whole-array numpy passes they replaced (tests/idm_reference.py): the default data under idm agents, random
    controls, and random paths with NaN, unordered and exactly-hit arc lengths."""
    import idm_reference

    import mpp_env

    env = mpp_env.make_vec(6, predictor=None, observation={"prediction": False}, sim_agents="idm")
    env.reset(seed=3)
    rng = np.random.default_rng(3)
    followers = 0
    for _ in range(25):
        e = env.engine
        args = (e.state, e.paths, e.idm.path_position)
        want, got = idm_reference.idm_leaders(*args), agents.idm_leaders(*args)
        assert all(np.array_equal(w, g) for w, g in zip(want, got))
        ahead = e.idm.path_position[..., None] + np.linspace(0.0, 40.0, 13)  # the paths ahead _path_ahead looks up
        for w, g in zip(idm_reference.path_position(e.paths, ahead), agents.path_position(e.paths, ahead)):
            assert np.array_equal(w, g)
        followers += int(np.isfinite(got[0]).any(-1).sum())
        env.step(rng.uniform(-0.3, 0.3, env.action_space.shape).astype(np.float32))
    assert followers > 50  # constrained IDM agents were compared, not only free roads
    for trial in range(60):
        b, n, t = 2, 4, int(rng.integers(1, 25))
        seg = np.abs(rng.normal(size=(b, n, t))) * (rng.random((b, n, t)) < 0.8)
        s = np.cumsum(seg, -1) - seg[..., :1]
        if trial % 3 == 1:
            s[0, 1, t // 2] = np.nan
        if trial % 3 == 2:
            s[1, 2] = rng.normal(size=t)
        paths = agents.LoggedPaths(rng.normal(size=(b, n, t, 2)) * 10, s, np.full((b, n), t), np.ones((b, n)))
        query = rng.normal(size=(b, n, 6)) * max(float(np.nanmax(s)), 1.0)
        query[0, 0, 0] = s[0, 0, min(3, t - 1)]  # on a path point exactly
        for w, g in zip(idm_reference.path_position(paths, query), agents.path_position(paths, query)):
            assert np.array_equal(w, g, equal_nan=True)
