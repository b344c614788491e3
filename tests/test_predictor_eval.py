"""`mpp predictor eval` and the evaluation harness: exact constant-velocity cases, the JSON contract,
and the constant-velocity figures on the real INTERACTION sample (recomputed, not trusted)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import constant_motion_scenario

from mpp_env.cli import main as mpp_main
from mpp_env.data.store import write_store
from mpp_env.predictor.baselines import ConstantVelocity
from mpp_env.predictor.config import FeatureConfig
from mpp_env.predictor.evaluate import evaluate, ground_truth, prediction_windows

JSON_KEYS = ("num_samples", "minADE6", "minFDE6", "miss_rate6", "brier_minFDE6", "minADE1", "minFDE1", "womd_minADE",
             "womd_minFDE", "womd_miss_rate", "womd_mAP", "overlap_rate", "tri_c")


def test_ground_truth_is_in_the_agent_frame():
    sc = constant_motion_scenario()
    windows = prediction_windows([sc], horizon=20)
    gt = ground_truth([sc], windows, 20)
    speeds = np.linalg.norm(sc.velocity[:, 0], axis=-1)
    np.testing.assert_allclose(gt["target"][:, -1, 0], speeds * 2.0, atol=1e-4)  # 2 s straight ahead
    np.testing.assert_allclose(gt["target"][:, :, 1], 0.0, atol=1e-4)
    assert gt["others"]["valid"].shape == (3, 3, 20) and not gt["others"]["valid"][[0, 1, 2], [0, 1, 2]].any()


def test_constant_velocity_evaluation_is_exact_on_constant_motion():
    sc = constant_motion_scenario()
    m = evaluate(ConstantVelocity(30).eval(), [sc], FeatureConfig(num_road_segments=8), 30)
    assert m["num_samples"] == 3
    assert m["minFDE6"] == pytest.approx(0.0, abs=1e-3) and m["miss_rate6"] == 0.0
    assert m["womd_miss_rate"] == 0.0 and m["tri_hc"] == 0.0


def test_eval_cli_prints_one_json_object(tmp_path, capsys):
    store = tmp_path / "cv"
    write_store(store, [constant_motion_scenario()])
    rc = mpp_main(["predictor", "eval", "--data", str(store), "--baseline", "constant_velocity", "--horizon-steps",
                   "20", "--json"])
    assert rc == 0
    out = capsys.readouterr().out
    result = json.loads(out)
    assert out.strip().count("\n") == 0
    for key in JSON_KEYS:
        assert key in result
    assert result["horizon_steps"] == 20 and result["num_samples"] == 3
    rc = mpp_main(["predictor", "eval", "--data", str(store), "--baseline", "constant_velocity"])
    assert rc == 0 and "minFDE (K=6)" in capsys.readouterr().out


def test_eval_cli_reports_a_missing_store(tmp_path, capsys):
    rc = mpp_main(["predictor", "eval", "--data", str(tmp_path / "nope"), "--baseline", "constant_velocity"])
    assert rc == 2 and "nope" in capsys.readouterr().err


def test_constant_velocity_on_real_interaction(real_data):
    from mpp_env.data.formats import read

    scenes = list(read(real_data / "interaction", format="interaction"))
    m = evaluate(ConstantVelocity(30).eval(), scenes, FeatureConfig(num_road_segments=8), 30)
    # The reference figures of ../shared/data/real/README.md (11 observed + 30 future steps, stride 10).
    assert m["num_samples"] == 718
    assert m["minADE6"] == pytest.approx(1.389, abs=1e-3)
    assert m["minFDE6"] == pytest.approx(3.722, abs=1e-3)
    assert m["miss_rate6"] == pytest.approx(0.709, abs=1e-3)
