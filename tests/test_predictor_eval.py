"""`mpp predictor eval` and the evaluation harness: exact constant-velocity cases, the JSON contract (one
horizon for checkpoints and baselines, official WOMD and AV2 keys), and the constant-velocity figures on the
real INTERACTION sample (recomputed, not trusted)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import constant_motion_scenario

from mpp_env.cli import main as mpp_main
from mpp_env.data.store import write_store
from mpp_env.metrics import waymo
from mpp_env.predictor.baselines import ConstantVelocity
from mpp_env.predictor.config import FeatureConfig
from mpp_env.predictor.evaluate import evaluate, ground_truth, prediction_windows, womd_config, womd_metrics

JSON_KEYS = ("num_samples", "minADE6", "minFDE6", "miss_rate6", "brier_minFDE6", "minADE1", "minFDE1", "womd_minADE",
             "womd_minFDE", "womd_miss_rate", "womd_overlap_rate", "womd_mAP", "womd_breakdowns", "av2_minADE6",
             "av2_minFDE6", "av2_MR6", "av2_brier_minFDE6", "av2_minADE1", "av2_minFDE1", "av2_MR1",
             "av2_brier_minFDE1", "tri_c", "horizon_steps", "horizon_s")


def test_ground_truth_is_in_the_agent_frame():
    sc = constant_motion_scenario()
    windows = prediction_windows([sc], horizon=20)
    gt = ground_truth([sc], windows, 20)
    speeds = np.linalg.norm(sc.velocity[:, 0], axis=-1)
    np.testing.assert_allclose(gt["target"][:, -1, 0], speeds * 2.0, atol=1e-4)  # 2 s straight ahead
    np.testing.assert_allclose(gt["target"][:, :, 1], 0.0, atol=1e-4)
    assert gt["valid"].shape == (3, 20) and gt["length"].tolist() == [4.5] * 3


def test_constant_velocity_evaluation_is_exact_on_constant_motion():
    sc = constant_motion_scenario()
    m = evaluate(ConstantVelocity(30).eval(), [sc], FeatureConfig(num_road_segments=8), 30)
    assert m["num_samples"] == 3
    assert m["minFDE6"] == pytest.approx(0.0, abs=1e-3) and m["miss_rate6"] == 0.0
    assert m["womd_miss_rate"] == 0.0 and m["tri_hc"] == 0.0
    assert m["womd_minFDE"] == pytest.approx(0.0, abs=1e-3) and m["av2_minFDE6"] == pytest.approx(0.0, abs=1e-3)
    assert list(m["womd_breakdowns"]) == ["TYPE_VEHICLE_5"]  # 3 s: the 3 s step, vehicles only


def test_womd_config_follows_the_challenge():
    assert womd_config(0.1, 80) == waymo.MotionMetricsConfig(track_history_samples=0)  # the challenge's steps
    assert [s.measurement_step for s in womd_config(0.1, 60).step_configurations] == [5, 9]
    (short,) = womd_config(0.1, 20).step_configurations  # 2 s: one step, the 3 s thresholds x 2/3
    assert short.measurement_step == 3 and short.lateral_miss_threshold == pytest.approx(2 / 3)
    assert womd_config(0.09999, 80) == womd_config(0.1, 80)  # dt of WOMD's timestamps
    assert womd_config(0.1, 4) is None and womd_config(1 / 15, 30) is None


def test_womd_metrics_read_forecasts_in_each_agents_frame_at_2hz():
    """Forecasts equal to the logged future (in each agent's rotated frame) score 0 at 2 Hz; a 10 Hz-only
    error (odd steps) is invisible, an error at a 2 Hz point is not."""
    sc = constant_motion_scenario(num_steps=91)
    windows = prediction_windows([sc], horizon=80)
    gt = ground_truth([sc], windows, 80)
    means = np.repeat(gt["target"][:, None], 6, 1)
    means[:, 1:] += 5.0
    log_probs = np.log(np.array([[0.5] + [0.1] * 5] * 3))
    wobble = means.copy()
    wobble[:, :, 0::5] += 3.0  # steps 1, 6, 11, ... : not 2 Hz points (those are 5, 10, ...)
    m = womd_metrics([sc], windows, wobble, log_probs, 0.1, 80)
    assert m["womd_minADE"] == pytest.approx(0.0, abs=1e-4) and m["womd_miss_rate"] == 0.0
    assert list(m["womd_breakdowns"]) == ["TYPE_VEHICLE_5", "TYPE_VEHICLE_9", "TYPE_VEHICLE_15"]
    shifted = means.copy()
    shifted[:, 0, 4::5, 1] += 3.0  # 3 m sideways at every 2 Hz point
    assert womd_metrics([sc], windows, shifted, log_probs, 0.1, 80)["womd_miss_rate"] == 1.0


def test_checkpoint_and_baseline_score_the_same_horizon_by_default(tmp_path, capsys):
    store = tmp_path / "long"
    write_store(store, [constant_motion_scenario(num_steps=91)])  # 80 future steps in the log
    results = []
    for which in (["--checkpoint", "default"], ["--baseline", "constant_velocity"]):
        assert mpp_main(["predictor", "eval", "--data", str(store), *which, "--json"]) == 0
        results.append(json.loads(capsys.readouterr().out))
    assert results[0]["horizon_steps"] == results[1]["horizon_steps"] == 30  # the default checkpoint's
    assert results[0]["horizon_s"] == results[1]["horizon_s"] == pytest.approx(3.0)
    assert results[1]["minFDE6"] == pytest.approx(0.0, abs=1e-3)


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
    assert result["horizon_s"] == pytest.approx(2.0) and "TYPE_VEHICLE_3" in result["womd_breakdowns"]
    rc = mpp_main(["predictor", "eval", "--data", str(store), "--baseline", "constant_velocity"])
    text = capsys.readouterr().out
    assert rc == 0 and "minFDE (K=6)" in text and "WOMD TYPE_VEHICLE_5" in text and "AV2 minADE" in text


def test_fit_ranges_cli_adds_ranges_and_keeps_the_weights(tmp_path, capsys):
    import torch
    from helpers import tiny_predictor

    from mpp_env.predictor import MultiPathPP

    store = tmp_path / "cv"
    write_store(store, [constant_motion_scenario()])
    model = tiny_predictor()
    ckpt = model.save(tmp_path / "in.pt", normalization=model.normalization)
    rc = mpp_main(["predictor", "fit-ranges", "--checkpoint", str(ckpt), "--data", str(store), "--out",
                   str(tmp_path / "out.pt")])
    assert rc == 0 and "input ranges from 1 scenes" in capsys.readouterr().out
    out = MultiPathPP.from_pretrained(tmp_path / "out.pt")
    assert torch.isfinite(out.norm_history_low[:2]).all() and (out.norm_history_low <= out.norm_history_high).all()
    assert out.norm_history_high[6] == pytest.approx(4.5)  # the scene's vehicle length
    for name, value in model.state_dict().items():
        if not name.endswith(("_low", "_high")):
            assert torch.equal(out.state_dict()[name], value), name
    assert out.metadata["input_ranges_from"] == [str(store)]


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


def test_womd_metrics_on_the_real_womd_sample(real_data):
    """WOMD's timestamps give dt = 0.09999 s: still 10 Hz for the official metrics (they were NaN)."""
    from mpp_env.data.formats import read

    scenes = list(read(real_data / "womd", format="womd"))
    m = evaluate(ConstantVelocity(80, dt=scenes[0].dt).eval(), scenes, FeatureConfig(num_road_segments=8), 80)
    assert np.isfinite(m["womd_minFDE"]) and np.isfinite(m["womd_mAP"])
    assert {"TYPE_VEHICLE_5", "TYPE_VEHICLE_9", "TYPE_VEHICLE_15"} <= set(m["womd_breakdowns"])


@pytest.mark.parametrize("fmt", ["womd", "gpudrive", "av2", "scenarionet", "interaction"])
def test_shipped_checkpoint_stays_within_metres_of_constant_velocity_on_real_logs(real_data, fmt):
    """The synthetic-trained checkpoint on every real format: its inputs leave the synthetic range (sizes,
    segment lengths), which it must clip rather than extrapolate; before the clipping it scored 1-950 km."""
    from mpp_env.data.formats import read
    from mpp_env.predictor import MultiPathPP

    model = MultiPathPP.from_pretrained("default")
    scenes = list(read(real_data / fmt, format=fmt))
    horizon = min(model.cfg.horizon, min(sc.num_steps - 1 - sc.current_index for sc in scenes))
    got = evaluate(model, scenes, model.cfg.features, horizon)
    cv = evaluate(ConstantVelocity(horizon, dt=scenes[0].dt).eval(), scenes, model.cfg.features, horizon)
    assert got["num_samples"] == cv["num_samples"] > 0
    assert np.isfinite(got["minFDE6"]) and got["minFDE6"] <= 2.0 * cv["minFDE6"] + 1.0, (got["minFDE6"], cv["minFDE6"])
