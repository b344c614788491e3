"""Forecasting metrics against hand-computed cases and the expected values of waymo-open-dataset's
motion_metrics_test.cc (their joint two-object cases are reproduced by combining our per-object hits)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mpp_env.metrics import forecasting as fm

# ---- hand-computed cases ----------------------------------------------------------------


def _line(vx: float, vy: float = 0.0, h: int = 4, dt: float = 1.0) -> np.ndarray:
    t = np.arange(1, h + 1)[:, None] * dt
    return (t * np.array([vx, vy])).astype(np.float64)


def test_ade_fde_and_min_over_modes_by_hand():
    target = _line(1.0)[None]  # (1,0),(2,0),(3,0),(4,0)
    pred = np.stack([target[0] + [0, 1.0], target[0] + [0, 3.0]])[None]  # offsets 1 and 3 m
    valid = np.ones((1, 4), bool)
    ade, fde = fm.displacement_errors(pred, target, valid)
    np.testing.assert_allclose(ade, [[1.0, 3.0]])
    np.testing.assert_allclose(fde, [[1.0, 3.0]])
    m = fm.displacement_metrics(pred, np.array([[0.25, 0.75]]), target, valid, k=6)
    assert m.min_ade[0] == pytest.approx(1.0) and m.min_fde[0] == pytest.approx(1.0)
    assert not m.miss[0]
    assert m.brier_min_fde[0] == pytest.approx(1.0 + 0.75**2)  # best mode has p = 0.25
    top = fm.displacement_metrics(pred, np.array([[0.25, 0.75]]), target, valid, k=1)
    assert top.min_fde[0] == pytest.approx(3.0) and top.miss[0]  # top mode is the 3 m one


def test_invalid_steps_are_skipped_and_fde_uses_last_valid_step():
    target = _line(1.0)[None]
    pred = (target + np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 2.0], [0.0, 10.0]]))[:, None]
    valid = np.array([[True, True, True, False]])
    ade, fde = fm.displacement_errors(pred, target, valid)
    assert ade[0, 0] == pytest.approx(2.0 / 3.0) and fde[0, 0] == pytest.approx(2.0)
    ade, fde = fm.displacement_errors(pred, target, np.zeros((1, 4), bool))
    assert np.isnan(ade).all() and np.isnan(fde).all()


def test_top_k_keeps_the_most_probable_modes():
    pred = np.arange(8, dtype=float)[None, :, None, None] * np.ones((1, 8, 3, 2))
    probs = np.array([[0.01, 0.3, 0.02, 0.2, 0.03, 0.1, 0.04, 0.3]])
    top, p, idx = fm.top_k_modes(pred, probs, 3)
    assert idx.tolist() == [[1, 7, 3]] and top.shape == (1, 3, 3, 2) and p[0, 0] == 0.3


def test_probabilities_from_log_probs_and_torch_inputs():
    lp = torch.log(torch.tensor([[0.2, 0.8]]))
    np.testing.assert_allclose(fm.probabilities(lp), [[0.2, 0.8]], rtol=1e-6)


def test_forecasting_metrics_keys_and_perfect_prediction():
    rng = np.random.default_rng(0)
    b, h = 5, 30
    target = np.cumsum(rng.normal(1.0, 0.1, (b, h, 2)), axis=1)
    pred = np.repeat(target[:, None], 6, 1) + np.arange(6)[None, :, None, None]
    valid = np.ones((b, h), bool)
    heading = np.zeros((b, h))
    out = fm.forecasting_metrics(pred, np.log(np.full((b, 6), 1 / 6)), target, valid, dt=0.1,
                                 target_heading=heading, target_speed=np.full((b, h), 10.0),
                                 initial_speed=np.full(b, 10.0), agent_length=np.full(b, 4.5),
                                 agent_width=np.full(b, 2.0),
                                 others={"xy": np.full((b, 1, h, 2), 100.0), "heading": np.zeros((b, 1, h)),
                                         "length": np.ones((b, 1, h)), "width": np.ones((b, 1, h)),
                                         "valid": np.ones((b, 1, h), bool)})
    for key in ("num_samples", "minADE6", "minFDE6", "miss_rate6", "brier_minFDE6", "minADE1", "minFDE1",
                "womd_minADE", "womd_minFDE", "womd_miss_rate", "womd_mAP", "overlap_rate", "tri_c"):
        assert key in out
    assert out["num_samples"] == 5 and out["minFDE6"] == pytest.approx(0.0)
    # Equal confidences put the one true positive after its five false positives (Waymo's tie rule).
    assert out["womd_miss_rate"] == 0.0 and out["womd_mAP"] == pytest.approx(1.0 / 6.0)
    assert out["overlap_rate"] == 0.0


# ---- Waymo: the scenario of motion_metrics_test.cc (10 Hz, current index 0, 4 future steps) ----

GT = {
    1: {"xy": np.array([[4, 4], [6, 6], [8, 8], [10, 10]], float), "heading": np.full(4, 0.78539816),
        "speed": np.hypot(20.0, 20.0)},
    2: {"xy": np.array([[-2, 0], [-3, 0], [-4, 0], [-5, 0]], float), "heading": np.full(4, 3.14159),
        "speed": 10.0},
}
NO_SCALE = fm.WaymoSpeedScale(1.4, 11.0, 1.0, 1.0)


def _joint_hits(preds: dict[int, list], speed2: float | None = None, scale=NO_SCALE) -> np.ndarray:
    """Hits [K] of joint predictions: every object within thresholds at measurement step 3."""
    hits = []
    for obj in (1, 2):
        p = np.asarray(preds[obj], float)[None]  # [1,K,4,2]
        speed = GT[obj]["speed"] if (obj == 1 or speed2 is None) else speed2
        h, _ = fm.waymo_hits(p, GT[obj]["xy"][None], GT[obj]["heading"][None], np.ones((1, 4), bool),
                             np.array([speed]), 3, 1.0, 2.0, speed_scale=scale)
        hits.append(h[0])
    return np.logical_and(*hits)


def _pts(xs, ys):
    return np.stack([xs, ys], -1)


EXACT1 = _pts([4, 6, 8, 10], [4, 6, 8, 10])
EXACT2 = _pts([-2, -3, -4, -5], [0, 0, 0, 0])


@pytest.mark.parametrize(
    ("obj1", "obj2", "miss"),
    [
        (EXACT1, EXACT2, False),  # ComputeMissRateNoMisses
        (EXACT1, _pts([-2, -3, -4, -5], [1.01] * 4), True),  # Lateral_2
        (_pts([4, 6, 8, 9.292], [4, 6, 8, 10.708]), EXACT2, True),  # Lateral_1
        (EXACT1, _pts([-2, -3, -4, -7.01], [0] * 4), True),  # Longitudinal_2
        (_pts([4, 6, 8, 11.415], [4, 6, 8, 11.415]), EXACT2, True),  # Longitudinal_1
        (_pts([4, 6, 8, 11.414], [4, 6, 8, 11.414]), EXACT2, False),  # NoMissLongitudinal_1
        (_pts([4, 6, 8, 9.294], [4, 6, 8, 10.706]), EXACT2, False),  # NoMissLateral_2
    ],
)
def test_waymo_miss_rate_and_map_single_prediction(obj1, obj2, miss):
    hits = _joint_hits({1: [obj1], 2: [obj2]})
    assert (not hits.any()) == miss
    ap = fm.mean_average_precision(np.array([[0.5]]), hits[None], np.array([True]),
                                   np.array([fm.TrajectoryType.STRAIGHT]))
    assert ap == (0.0 if miss else 1.0)


SCALED = fm.WaymoSpeedScale(lower_bound=1.0, upper_bound=3.0, scale_lower=0.5, scale_upper=1.0)


@pytest.mark.parametrize(
    ("obj2", "speed", "miss"),
    [
        (_pts([-2, -3, -4, -5], [0, 0, 0, 0.75]), 10.0, False),  # ComputeVelocityScalingLatitudinal
        (_pts([-2, -3, -4, -5], [0, 0, 0, 0.75]), 0.0, True),
        (_pts([-2, -3, -4, -5], [0, 0, 0, 0.75]), 1.9999, True),
        (_pts([-2, -3, -4, -5], [0, 0, 0, 0.75]), 2.001, False),
        (_pts([-2, -3, -4, -6.5], [0] * 4), 10.0, False),  # ComputeVelocityScalingLongitudinal
        (_pts([-2, -3, -4, -6.5], [0] * 4), 0.0, True),
        (_pts([-2, -3, -4, -6.5], [0] * 4), 1.9999, True),
        (_pts([-2, -3, -4, -6.5], [0] * 4), 2.001, False),
    ],
)
def test_waymo_velocity_scaling(obj2, speed, miss):
    hits = _joint_hits({1: [EXACT1], 2: [obj2]}, speed2=speed, scale=SCALED)
    assert (not hits.any()) == miss


def test_waymo_two_joint_predictions():
    # TwoJointPredictionsNoMiss: the 0.8 prediction misses object 2, the 0.5 one hits: miss 0, mAP 0.5.
    hits = _joint_hits({1: [EXACT1, EXACT1], 2: [_pts([-2, -3, -4, -7.01], [0] * 4), EXACT2]})
    assert hits.any()
    ap = fm.mean_average_precision(np.array([[0.8, 0.5]]), hits[None], np.array([True]), np.array([1]))
    assert ap == pytest.approx(0.5)
    # TwoJointPredictionsMiss: both joint predictions miss one object: miss 1, mAP 0.
    hits = _joint_hits({1: [EXACT1, _pts([4, 6, 8, 14], [4, 6, 8, 14])],
                        2: [_pts([-2, -3, -4, -7.01], [0] * 4), EXACT2]})
    assert not hits.any()
    ap = fm.mean_average_precision(np.array([[0.8, 0.5]]), hits[None], np.array([True]), np.array([1]))
    assert ap == 0.0


def test_waymo_min_ade_fde():
    # ComputeMinADE: expected 5.97487 and 8.53553 (mean over the two objects of the best joint prediction).
    pred1 = np.stack([_pts([4, 6, 8, 10], [0] * 4), _pts([14, 16, 18, 20], [0] * 4)])[None]
    pred2 = np.stack([_pts([0] * 4, [2, 3, 4, 5]), _pts([0] * 4, [22, 23, 24, 25])])[None]
    valid = np.ones((1, 4), bool)
    ade1, fde1 = fm.displacement_errors(pred1, GT[1]["xy"][None], valid)
    ade2, fde2 = fm.displacement_errors(pred2, GT[2]["xy"][None], valid)
    joint_ade, joint_fde = (ade1 + ade2) / 2, (fde1 + fde2) / 2
    assert joint_ade.min() == pytest.approx(5.97487, abs=1e-4)
    assert joint_fde.min() == pytest.approx(8.53553, abs=1e-4)


def test_waymo_trajectory_types_of_the_test_scenario():
    # TwoJointPredictionsObjectAndTrajectoryTypes: a still track is STATIONARY, object 2 is STRAIGHT.
    types = fm.trajectory_types(
        start_xy=np.array([[0.0, 0.0], [-1.0, 0.0]]),
        start_heading=np.array([0.78539816, 3.14159]),
        start_speed=np.array([0.0, 10.0]),
        future_xy=np.stack([np.zeros((4, 2)), GT[2]["xy"]]),
        future_heading=np.stack([GT[1]["heading"], GT[2]["heading"]]),
        future_speed=np.array([[0.0] * 4, [10.0] * 4]),
        future_valid=np.ones((2, 4), bool),
    )
    assert types.tolist() == [fm.TrajectoryType.STATIONARY, fm.TrajectoryType.STRAIGHT]


def test_trajectory_types_turns_by_hand():
    t = np.linspace(0, np.pi / 2, 30)
    left = np.stack([20 * np.sin(t), 20 * (1 - np.cos(t))], -1)
    right = left * [1, -1]
    types = fm.trajectory_types(np.zeros((2, 2)), np.zeros(2), np.full(2, 8.0), np.stack([left, right]),
                                np.stack([t, -t]), np.full((2, 30), 8.0), np.ones((2, 30), bool))
    assert types.tolist() == [fm.TrajectoryType.LEFT_TURN, fm.TrajectoryType.RIGHT_TURN]


def test_waymo_pr_curve():
    # ComputePrCurve and ComputePrCurveEqualConfidences.
    conf = [0.3, 0.7, 0.4, 0.8, 0.5, 0.2]
    tp = [True, False, True, True, False, True]
    p, r = fm.precision_recall_curve(conf, tp, 6)
    np.testing.assert_allclose(p, [1.0, 0.5, 1 / 3, 0.5, 3 / 5, 2 / 3], atol=1e-5)
    np.testing.assert_allclose(r, [1 / 6, 1 / 6, 1 / 6, 1 / 3, 0.5, 2 / 3], atol=1e-5)
    p, r = fm.precision_recall_curve([0.8, 0.5, 0.5, 0.5, 0.5, 0.5], [True, False, True, True, False, False], 6)
    np.testing.assert_allclose(p, [1.0, 0.5, 1 / 3, 1 / 4, 2 / 5, 0.5], atol=1e-5)
    np.testing.assert_allclose(r, [1 / 6] * 4 + [1 / 3, 0.5], atol=1e-5)


def test_waymo_average_precision():
    # ComputeMeanAveragePrecision (0.65) and ...EqualConfidences (1/3).
    ap = fm.average_precision([0.3, 0.7, 0.4, 0.8, 0.5, 0.2], [True, True, False, True, False, False], 4)
    assert ap == pytest.approx(0.65, abs=1e-4)
    ap = fm.average_precision([0.8, 0.5, 0.5, 0.5, 0.5, 0.5], [True, False, True, True, False, False], 6)
    assert ap == pytest.approx(1 / 3, abs=1e-4)


def test_map_counts_only_the_first_hit_and_averages_buckets():
    probs = np.array([[0.6, 0.4], [0.9, 0.1]])
    hits = np.array([[True, True], [False, True]])
    # Bucket STRAIGHT: sample 0 (0.6 TP, 0.4 FP); bucket LEFT_TURN: sample 1 (0.9 FP, 0.1 TP).
    m = fm.mean_average_precision(probs, hits, np.array([True, True]), np.array([1, 5]))
    assert m == pytest.approx((1.0 + 0.5) / 2)


def test_speed_scale_factor():
    np.testing.assert_allclose(fm.speed_scale_factor([0.0, 1.4, 6.2, 11.0, 30.0]), [0.5, 0.5, 0.75, 1.0, 1.0])


def test_measurement_steps_fit_the_horizon():
    assert [s for s, _ in fm.waymo_measurement_steps(80, 0.1)] == [29, 49, 79]
    assert [s for s, _ in fm.waymo_measurement_steps(30, 0.1)] == [29]
    (step, cfg), = fm.waymo_measurement_steps(15, 0.1)
    assert step == 14 and cfg.lateral_threshold == pytest.approx(0.5)


# ---- overlap and realism -----------------------------------------------------------------


def test_boxes_overlap_by_hand():
    c = np.zeros(2)
    assert fm.boxes_overlap(c, 0.0, 4.0, 2.0, np.array([3.9, 0.0]), 0.0, 4.0, 2.0)
    assert not fm.boxes_overlap(c, 0.0, 4.0, 2.0, np.array([4.1, 0.0]), 0.0, 4.0, 2.0)
    assert not fm.boxes_overlap(c, 0.0, 4.0, 2.0, np.array([4.0, 0.0]), 0.0, 4.0, 2.0)  # touching: zero area
    # A box rotated 45 degrees whose corner reaches 2 + 0.5*sqrt(2)*... : diagonal half-length sqrt(2).
    assert fm.boxes_overlap(c, 0.0, 2.0, 2.0, np.array([2.3, 0.0]), np.pi / 4, 2.0, 2.0)
    assert not fm.boxes_overlap(c, 0.0, 2.0, 2.0, np.array([2.5, 0.0]), np.pi / 4, 2.0, 2.0)


def test_overlap_flags():
    pred = _line(1.0, h=5)[None]  # moves along +x to x=5
    others_xy = np.zeros((1, 2, 5, 2))
    others_xy[0, 0] = [[20.0, 0.0]] * 5  # far away
    others_xy[0, 1] = [[5.0, 0.0]] * 5  # where the agent ends up
    valid = np.ones((1, 2, 5), bool)
    kw = dict(others_heading=np.zeros((1, 2, 5)), others_length=np.full((1, 2, 5), 4.0),
              others_width=np.full((1, 2, 5), 2.0))
    assert fm.overlap_flags(pred, [4.0], [2.0], others_xy, others_valid=valid, **kw)[0]
    valid[0, 1] = False
    assert not fm.overlap_flags(pred, [4.0], [2.0], others_xy, others_valid=valid, **kw)[0]
    valid[0, 1, 4] = True
    assert not fm.overlap_flags(pred, [4.0], [2.0], others_xy, others_valid=valid, last_step=1, **kw)[0]


def test_trajectory_headings():
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(fm.trajectory_headings(xy), [0.0, np.pi / 4, np.pi / 2])


def _circle(radius: float, speed: float, h: int = 30, dt: float = 0.1) -> np.ndarray:
    ang = speed * dt * np.arange(1, h + 1) / radius
    return np.stack([radius * np.sin(ang), radius * (1 - np.cos(ang))], -1)


def test_trajectory_realism_flags():
    """Checked every 0.5 s: smooth paths pass, over-tight turns and swerves are flagged."""
    straight = _line(10.0, h=30, dt=0.1)
    wide = _circle(30.0, 8.0)  # curvature 0.033, yaw rate 0.27 rad/s: realistic
    tight = _circle(2.0, 5.0)  # curvature 0.5 > tan(0.6)/2.7, yaw rate 2.5 rad/s
    zigzag = _line(5.0, h=30, dt=0.1)
    zigzag[1::2, 1] += 1.5  # +-1.5 m every 0.5 s at 5 m/s: 60 degree swerves
    stopped = np.zeros((30, 2))
    pred = np.stack([straight, wide, tight, zigzag, stopped])[:, None]
    tri = fm.trajectory_realism(pred, 0.1, np.full(5, 4.5))
    assert tri["tri_c"][:, 0].tolist() == [False, False, True, True, False]
    assert tri["tri_h"][:, 0].tolist() == [False, False, True, True, False]
    # Predicted headings that point sideways while moving straight: a heading (slip) violation only.
    tri = fm.trajectory_realism(pred[:1], 0.1, [4.5], headings=np.full((1, 1, 30), np.pi / 2))
    assert tri["tri_h"][0, 0] and not tri["tri_c"][0, 0] and tri["tri_hc"][0, 0]
