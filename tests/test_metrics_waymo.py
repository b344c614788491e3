"""mpp_env.metrics.waymo against waymo-open-dataset's motion_metrics op: the committed fixtures of
benchmarks/waymo_metrics_parity.py (synthetic scenes, official outputs of 1.6.7), the joint cases of its
motion_metrics_test.cc run through `motion_metrics`, and the rules one by one."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from helpers import load_benchmark

from mpp_env.metrics import waymo as wm

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = sorted((ROOT / "tests" / "fixtures" / "waymo_metrics").glob("*.npz"))


PARITY = load_benchmark("waymo_metrics_parity")


# ---- the official op's outputs on synthetic scenes -----------------------------------------


@pytest.mark.parametrize("path", FIXTURES, ids=[p.stem for p in FIXTURES])
def test_equals_the_official_op_on_every_breakdown(path):
    config, inputs, official, names = PARITY.load_case(path)
    assert names == wm.breakdown_names(config)
    ours = wm.motion_metrics(config, *(inputs[k] for k in PARITY.INPUTS))
    for key in wm.METRIC_KEYS:
        assert ours[key].shape == (len(names),)
        np.testing.assert_allclose(ours[key], official[key], rtol=0, atol=1e-5, err_msg=f"{path.stem} {key}")


def test_fixtures_cover_types_manoeuvres_and_the_challenge_config():
    config, inputs, official, names = PARITY.load_case(ROOT / "tests" / "fixtures" / "waymo_metrics" / "challenge.npz")
    assert config == wm.challenge_config()
    assert int(inputs["prediction_ground_truth_indices_mask"].any(-1).sum()) >= 200
    for key in wm.METRIC_KEYS:
        assert (official[key] != -1).all()  # every object type x step has samples
    assert (official["overlap_rate"] > 0).all() and (official["miss_rate"] > 0).any()
    types = wm.classify_tracks(inputs["ground_truth_trajectory"], inputs["ground_truth_is_valid"], 10)
    assert set(np.unique(types[types >= 0])) == set(range(wm.TrajectoryType.NUM_TYPES))


def test_the_pre2024_classifier_changes_map_only():
    config, inputs, official, _ = PARITY.load_case(ROOT / "tests" / "fixtures" / "waymo_metrics" / "challenge.npz")
    old = wm.motion_metrics(dataclasses.replace(config, trajectory_classifier="pre2024"),
                            *(inputs[k] for k in PARITY.INPUTS))
    assert np.abs(old["mAP"] - official["mAP"]).max() > 0.01
    for key in ("min_ade", "min_fde", "miss_rate", "overlap_rate"):
        np.testing.assert_allclose(old[key], official[key], atol=1e-5)


def test_breakdown_names_of_the_challenge():
    assert wm.breakdown_names() == [f"TYPE_{t}_{s}" for t in ("VEHICLE", "PEDESTRIAN", "CYCLIST") for s in (5, 9, 15)]
    config = wm.challenge_config()
    # Step 5 is 3 s after the current step (track index 10 + 30), step 15 is 8 s.
    assert config.num_prediction_steps == 16 and config.track_steps()[[5, 15]].tolist() == [40, 90]


def test_missing_types_read_minus_one_and_are_left_out_of_the_mean():
    result = {"min_ade": np.array([1.0, 3.0, -1.0]), "mAP": np.array([-1.0, -1.0, -1.0])}
    means = wm.mean_over_breakdowns(result)
    assert means["min_ade"] == pytest.approx(2.0) and np.isnan(means["mAP"])


def test_bad_inputs_name_the_field():
    config, inputs, _, _ = PARITY.load_case(FIXTURES[0])
    args = [inputs[k] for k in PARITY.INPUTS]
    with pytest.raises(ValueError, match="prediction_trajectory has 15 steps"):
        wm.motion_metrics(config, args[0][..., :15, :], *args[1:])
    bad = args[4].copy()
    bad[tuple(np.argwhere(args[5])[0])] = args[2].shape[1]
    with pytest.raises(ValueError, match="prediction_ground_truth_indices outside"):
        wm.motion_metrics(config, *args[:4], bad, *args[5:])
    with pytest.raises(ValueError, match="measurement_step 20"):
        wm.MotionMetricsConfig(step_configurations=(wm.MeasurementStep(20, 1.0, 2.0),))


# ---- motion_metrics_test.cc: two vehicles, 10 Hz predictions, 4 future steps, joint predictions ----

TEST_CONFIG = wm.MotionMetricsConfig(
    prediction_steps_per_second=10, track_history_samples=0, track_future_samples=4, speed_scale_lower=1.0,
    speed_scale_upper=1.0, step_configurations=(wm.MeasurementStep(3, 1.0, 2.0),))


def _scenario(speed2: float = 10.0) -> np.ndarray:
    gt = np.zeros((1, 2, 5, 7), np.float32)
    gt[0, 0, :, 0] = gt[0, 0, :, 1] = [2, 4, 6, 8, 10]
    gt[0, 0, :, 4] = 0.78539816
    gt[0, 0, 0, 5:7] = [20.0, 20.0]
    gt[0, 1, :, 0] = [-1, -2, -3, -4, -5]
    gt[0, 1, :, 4] = 3.14159
    gt[0, 1, 0, 5] = -speed2
    return gt


def _joint(preds: list[tuple[np.ndarray, np.ndarray]], conf: list[float], gt: np.ndarray | None = None,
           config: wm.MotionMetricsConfig = TEST_CONFIG) -> dict[str, np.ndarray]:
    traj = np.stack([np.stack([p1, p2]) for p1, p2 in preds])[None, None]  # [1,1,K,2,4,2]
    return wm.motion_metrics(config, traj, np.array([[conf]]), _scenario() if gt is None else gt,
                             np.ones((1, 2, 5), bool), np.array([[[0, 1]]]), np.ones((1, 1, 2), bool),
                             np.array([[wm.TYPE_VEHICLE, wm.TYPE_VEHICLE]]))


def _pts(xs, ys):
    return np.stack([xs, ys], -1).astype(float)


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
def test_official_joint_miss_rate_and_map(obj1, obj2, miss):
    out = _joint([(obj1, obj2)], [0.5])
    assert out["miss_rate"][0] == float(miss) and out["mAP"][0] == (0.0 if miss else 1.0)
    assert (out["miss_rate"][1:] == -1).all()  # no pedestrian or cyclist groups


SCALED = dataclasses.replace(TEST_CONFIG, speed_lower_bound=1.0, speed_upper_bound=3.0, speed_scale_lower=0.5)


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
def test_official_velocity_scaling(obj2, speed, miss):
    assert _joint([(EXACT1, obj2)], [0.5], gt=_scenario(speed), config=SCALED)["miss_rate"][0] == float(miss)


def test_official_two_joint_predictions():
    # TwoJointPredictionsNoMiss: the 0.8 prediction misses object 2, the 0.5 one hits: miss 0, mAP 0.5.
    out = _joint([(EXACT1, _pts([-2, -3, -4, -7.01], [0] * 4)), (EXACT1, EXACT2)], [0.8, 0.5])
    assert out["miss_rate"][0] == 0.0 and out["mAP"][0] == pytest.approx(0.5)
    # TwoJointPredictionsMiss: both miss one object: miss 1, mAP 0.
    out = _joint([(EXACT1, _pts([-2, -3, -4, -7.01], [0] * 4)), (_pts([4, 6, 8, 14], [4, 6, 8, 14]), EXACT2)],
                 [0.8, 0.5])
    assert out["miss_rate"][0] == 1.0 and out["mAP"][0] == 0.0


def test_official_min_ade_and_fde():
    # ComputeMinADE: 5.97487 and 8.53553 (the mean over the two objects of the best joint prediction).
    out = _joint([(_pts([4, 6, 8, 10], [0] * 4), _pts([0] * 4, [2, 3, 4, 5])),
                  (_pts([14, 16, 18, 20], [0] * 4), _pts([0] * 4, [22, 23, 24, 25]))], [0.5, 0.5])
    assert out["min_ade"][0] == pytest.approx(5.97487, abs=1e-4)
    assert out["min_fde"][0] == pytest.approx(8.53553, abs=1e-4)


# ---- the rules ------------------------------------------------------------------------------


def _state(x=0.0, y=0.0, heading=0.0, speed=10.0) -> np.ndarray:
    return np.array([x, y, 4.5, 2.0, heading, speed * np.cos(heading), speed * np.sin(heading)])


T = wm.TrajectoryType


@pytest.mark.parametrize(
    ("end", "new", "old"),
    [
        (_state(40.0), T.STRAIGHT, T.STRAIGHT),
        (_state(4.0, speed=1.0), T.STRAIGHT, T.STATIONARY),  # 4 m: beyond 3 m, within 5 m
        (_state(40.0, 3.0), T.STRAIGHT_LEFT, T.STRAIGHT),  # 3 m lateral: beyond 2.5 m, within 5 m
        (_state(40.0, -6.0), T.STRAIGHT_RIGHT, T.STRAIGHT_RIGHT),
        (_state(20.0, 20.0, np.pi / 2), T.LEFT_TURN, T.LEFT_TURN),
        (_state(20.0, -20.0, -np.pi / 2), T.RIGHT_TURN, T.RIGHT_TURN),
        (_state(-2.0, 10.0, np.pi), T.LEFT_U_TURN, T.LEFT_TURN),  # 2 m behind: behind 0 m, not behind -5 m
        (_state(-8.0, -10.0, -np.pi + 0.1), T.RIGHT_U_TURN, T.RIGHT_U_TURN),
    ],
)
def test_trajectory_classifiers_2024_and_pre2024(end, new, old):
    start = _state(speed=float(np.hypot(end[5], end[6])))
    assert wm.classify_trajectory(start, end, "2024") == new
    assert wm.classify_trajectory(start, end, "pre2024") == old


def test_2024_classifier_wraps_the_heading_difference():
    start, end = _state(heading=3.1), _state(-40.0, 0.5, heading=-3.1)  # straight ahead, west, across +-pi
    assert wm.classify_trajectory(start, end, "2024") == T.STRAIGHT
    assert wm.classify_trajectory(start, end, "pre2024") != T.STRAIGHT


def test_classify_tracks_uses_the_last_valid_state_after_the_current_one():
    track = np.stack([_state(x=float(i)) for i in range(6)])
    track[4] = _state(40.0, 3.0)
    valid = np.array([True, True, True, True, True, False])
    assert wm.classify_tracks(track, valid, 1) == T.STRAIGHT_LEFT
    assert wm.classify_tracks(track, np.array([True] * 2 + [False] * 4), 1) == -1


def test_average_precision_of_motion_metrics_test():
    # ComputeMeanAveragePrecision (0.65) and ...EqualConfidences (1/3): false positives first among ties.
    ap = wm.average_precision([0.3, 0.7, 0.4, 0.8, 0.5, 0.2], [True, True, False, True, False, False], 4)
    assert ap == pytest.approx(0.65, abs=1e-6)
    ap = wm.average_precision([0.8, 0.5, 0.5, 0.5, 0.5, 0.5], [True, False, True, True, False, False], 6)
    assert ap == pytest.approx(1 / 3, abs=1e-6)


def test_speed_scale():
    np.testing.assert_allclose(wm.speed_scale([0.0, 1.4, 6.2, 11.0, 30.0]), [0.5, 0.5, 0.75, 1.0, 1.0], atol=1e-6)


def test_boxes_overlap_by_hand():
    c = np.zeros(2)
    assert wm.boxes_overlap(c, 0.0, 4.0, 2.0, np.array([3.9, 0.0]), 0.0, 4.0, 2.0)
    assert not wm.boxes_overlap(c, 0.0, 4.0, 2.0, np.array([4.1, 0.0]), 0.0, 4.0, 2.0)
    assert not wm.boxes_overlap(c, 0.0, 4.0, 2.0, np.array([4.0, 0.0]), 0.0, 4.0, 2.0)  # touching: zero area
    assert wm.boxes_overlap(c, 0.0, 2.0, 2.0, np.array([2.3, 0.0]), np.pi / 4, 2.0, 2.0)  # corner at 1 + sqrt 2
    assert not wm.boxes_overlap(c, 0.0, 2.0, 2.0, np.array([2.5, 0.0]), np.pi / 4, 2.0, 2.0)


def test_box_headings_from_positions():
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0, 1.0]])
    # Ends: the end segments' directions (a still segment points at angle 0); between: the mean angle.
    np.testing.assert_allclose(wm.box_headings(xy), [0.0, np.pi / 4, np.pi / 4, 0.0])
