"""Parity of mpp_env.metrics.waymo.motion_metrics with waymo-open-dataset's official motion_metrics op.

  --generate  (run with the separate reference venv, never a project dependency:
               python3.11 -m venv /work/venvs/wod && /work/venvs/wod/bin/pip install waymo-open-dataset-tf-2-12-0==1.6.7
               /work/venvs/wod/bin/python benchmarks/waymo_metrics_parity.py --generate)
      builds synthetic scenes from a fixed seed (vehicles, pedestrians, cyclists; straight, turns, U-turns,
      lane changes, stationary, creeping, braking; dropouts, tracks that end early or start late, boxes that
      overlap), runs the official op and writes tests/fixtures/waymo_metrics/<case>.npz (inputs + outputs).
  (no flag, project venv) recomputes every case with the project's motion_metrics and prints the largest
      absolute difference per metric and breakdown.
Only numpy is needed for the scenes, so both interpreters build them from the same code.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

FIXTURES = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "waymo_metrics"
SEED = 20261217
METRICS = ("min_ade", "min_fde", "miss_rate", "overlap_rate", "mAP")
CHALLENGE = {"track_steps_per_second": 10, "prediction_steps_per_second": 2, "track_history_samples": 10,
             "track_future_samples": 80, "speed_lower_bound": 1.4, "speed_upper_bound": 11.0,
             "speed_scale_lower": 0.5, "speed_scale_upper": 1.0,
             "step_configurations": [[5, 1.0, 2.0], [9, 1.8, 3.6], [15, 3.0, 6.0]], "max_predictions": 6}
# name: (config, scenes, agents per scene, predicted groups per scene, agents per group, modes)
CASES = {
    "challenge": (CHALLENGE, 26, 12, 10, 1, 6),
    "short_horizon": ({**CHALLENGE, "track_history_samples": 0, "track_future_samples": 30,
                       "step_configurations": [[5, 1.0, 2.0]]}, 16, 10, 8, 1, 6),
    "full_rate_top3": ({**CHALLENGE, "prediction_steps_per_second": 10, "track_history_samples": 5,
                        "track_future_samples": 40, "step_configurations": [[9, 1.0, 2.0], [19, 1.8, 3.6],
                                                                            [39, 3.0, 6.0]],
                        "max_predictions": 3}, 12, 10, 8, 1, 6),
    "joint_pairs": (CHALLENGE, 12, 10, 4, 2, 6),
}
MANOEUVRES = ("straight", "left", "right", "u_left", "u_right", "stationary", "lane_left", "lane_right", "creep",
              "brake", "accelerate")


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _track(rng: np.random.Generator, kind: int, manoeuvre: str, steps: int, dt: float) -> np.ndarray:
    """One agent's states [steps, 7] from the current step on: a unicycle driven by a speed and yaw-rate plan."""
    v0 = {1: rng.uniform(3, 15), 2: rng.uniform(0.6, 2.0), 3: rng.uniform(2, 7)}.get(kind, rng.uniform(0.5, 8))
    t = np.arange(steps) * dt
    horizon = t[-1] if steps > 1 else 1.0
    speed = np.full(steps, v0)
    yaw_rate = np.zeros(steps)
    start, end = sorted(rng.uniform(0.05, 0.9, 2) * horizon)
    end = max(end, start + 0.2 * horizon)
    window = (t >= start) & (t < end)
    turn = {"left": np.pi / 2, "right": -np.pi / 2, "u_left": np.pi, "u_right": -np.pi}.get(manoeuvre, 0.0)
    if turn:
        speed = np.full(steps, min(v0, rng.uniform(3, 9)))
        yaw_rate[window] = turn * rng.uniform(0.8, 1.15) / (end - start)
    elif manoeuvre.startswith("lane"):
        sign = 1.0 if manoeuvre == "lane_left" else -1.0
        phase = np.clip((t - start) / (end - start), 0, 1)
        yaw_rate[window] = sign * rng.uniform(0.15, 0.35) * np.pi * np.cos(np.pi * phase[window]) / (end - start)
    elif manoeuvre == "stationary":
        speed = np.abs(rng.normal(0.0, 0.15, steps))
    elif manoeuvre == "creep":
        speed = np.full(steps, rng.uniform(0.05, 2.4))
    elif manoeuvre == "brake":
        speed = np.maximum(v0 - rng.uniform(0.5, 3.0) * np.maximum(t - start, 0), 0.0)
    elif manoeuvre == "accelerate":
        speed = v0 * 0.3 + rng.uniform(0.5, 2.5) * t
    yaw_rate += rng.normal(0, 0.01, steps)
    heading = rng.uniform(-np.pi, np.pi) + np.concatenate([[0.0], np.cumsum(yaw_rate[:-1] * dt)])
    vel = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    xy = rng.uniform(-25, 25, 2) + np.concatenate([np.zeros((1, 2)), np.cumsum(vel[:-1] * dt, 0)])
    sizes = {1: (rng.uniform(3.8, 5.5), rng.uniform(1.7, 2.2)), 2: (rng.uniform(0.4, 1.0), rng.uniform(0.4, 1.0)),
             3: (rng.uniform(1.5, 2.0), rng.uniform(0.5, 0.9))}
    length, width = sizes.get(kind, (rng.uniform(0.5, 3), rng.uniform(0.5, 2)))
    size = np.array([length, width]) * (1 + rng.normal(0, 0.02, (steps, 2)))
    vel_noisy = vel + rng.normal(0, 0.05, vel.shape)
    return np.concatenate([xy, size, _wrap(heading)[:, None], vel_noisy], -1)


def _predictions(rng: np.random.Generator, future: np.ndarray, ratio: int, modes: int, dt: float) -> np.ndarray:
    """Modes [K, T, 2] at the prediction rate around one agent's true future [F, 7] (F = T * ratio)."""
    truth = future[ratio - 1 :: ratio, :2]
    steps = truth.shape[0]
    t = (np.arange(steps) + 1) * ratio * dt
    start = future[0, :2] - future[0, 5:7] * dt
    out = []
    for _ in range(modes):
        choice = rng.integers(0, 5)
        if choice == 0:  # close to the truth, error growing with time
            mode = truth + rng.normal(0, rng.uniform(0.05, 1.5), (steps, 2)) * np.sqrt(t)[:, None]
        elif choice == 1:  # constant velocity from the current state
            mode = start + future[0, 5:7] * t[:, None]
        elif choice == 2:  # sideways offset in the current heading's frame
            normal = np.array([-np.sin(future[0, 4]), np.cos(future[0, 4])])
            mode = truth + rng.uniform(-3.5, 3.5) * normal * np.minimum(t / 3.0, 1.0)[:, None]
        elif choice == 3:  # too fast or too slow along the true path
            mode = start + (truth - start) * rng.uniform(0.7, 1.3)
        else:  # a different manoeuvre
            mode = start + np.cumsum(rng.normal(0, 1.5, (steps, 2)) + future[0, 5:7] * ratio * dt, 0)
        out.append(mode)
    return np.stack(out)


def build_case(config: dict, scenes: int, agents: int, groups: int, per_group: int, modes: int,
               rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The op's inputs for `scenes` synthetic scenes."""
    history, future = config["track_history_samples"], config["track_future_samples"]
    ratio = config["track_steps_per_second"] // config["prediction_steps_per_second"]
    dt = 1.0 / config["track_steps_per_second"]
    steps = history + 1 + future
    pred_steps = future // ratio
    gt = np.zeros((scenes, agents, steps, 7), np.float32)
    valid = np.zeros((scenes, agents, steps), bool)
    kind = rng.choice([1, 2, 3, 4, 0], size=(scenes, agents), p=[0.45, 0.25, 0.22, 0.05, 0.03])
    pred = np.zeros((scenes, groups, modes, per_group, pred_steps, 2), np.float32)
    for b in range(scenes):
        for a in range(agents):
            man = MANOEUVRES[rng.integers(len(MANOEUVRES))]
            states = _track(rng, int(kind[b, a]), man, future + 1, dt)
            gt[b, a, history:] = states
            ok = np.ones(future + 1, bool)
            roll = rng.random()
            if roll < 0.2:  # ends early
                ok[rng.integers(1, future + 1):] = False
            elif roll < 0.28:  # appears after the current step (not tested for overlaps)
                ok[: rng.integers(1, future)] = False
            elif roll < 0.31:  # no future at all
                ok[1:] = False
            ok &= rng.random(future + 1) > 0.05  # dropouts
            valid[b, a, history:] = ok
            if history:  # history states are not used by the op; a few valid ones make the tracks realistic
                valid[b, a, history - 1] = ok[0]
                gt[b, a, history - 1] = states[0] - np.r_[states[0, 5:7] * dt, 0, 0, 0, 0, 0]
        invalid = ~valid[b]
        gt[b][invalid] = np.where(rng.random() < 0.5, -1.0, 0.0)  # WOMD writes -1, other sources 0
    # Predicted groups: agents with some valid step; a few groups masked out.
    idx = np.zeros((scenes, groups, per_group), np.int64)
    mask = np.zeros((scenes, groups, per_group), bool)
    score = np.zeros((scenes, groups, modes), np.float32)
    for b in range(scenes):
        candidates = np.flatnonzero(valid[b].any(-1))
        chosen = rng.choice(candidates, size=min(groups * per_group, len(candidates)), replace=False)
        for m in range(groups):
            members = chosen[m * per_group : (m + 1) * per_group]
            idx[b, m, : len(members)] = members
            mask[b, m, : len(members)] = rng.random() > 0.05
            for j, a in enumerate(members):
                pred[b, m, :, j] = _predictions(rng, gt[b, a, history + 1 :], ratio, modes, dt)
            roll = rng.random()
            if roll < 0.1:
                score[b, m] = 1.0 / modes  # ties everywhere
            elif roll < 0.15:
                score[b, m] = 0.0  # sums to zero: uniform for the overlap's choice
            elif roll < 0.25:
                score[b, m] = np.round(rng.random(modes), 1)  # some ties
            else:
                score[b, m] = rng.dirichlet(np.ones(modes))
    return {"prediction_trajectory": pred, "prediction_score": score, "ground_truth_trajectory": gt,
            "ground_truth_is_valid": valid, "prediction_ground_truth_indices": idx,
            "prediction_ground_truth_indices_mask": mask, "object_type": kind.astype(np.int64)}


INPUTS = ("prediction_trajectory", "prediction_score", "ground_truth_trajectory", "ground_truth_is_valid",
          "prediction_ground_truth_indices", "prediction_ground_truth_indices_mask", "object_type")


def text_proto(config: dict) -> str:
    lines = [f"{k}: {v}" for k, v in config.items() if k != "step_configurations"]
    for step, lat, lon in config["step_configurations"]:
        lines.append(f"step_configurations {{ measurement_step: {step} lateral_miss_threshold: {lat} "
                     f"longitudinal_miss_threshold: {lon} }}")
    return "\n".join(lines)


def generate() -> None:
    """Run the official op on every case and write the fixtures (reference venv only)."""
    import tensorflow as tf
    from google.protobuf import text_format
    from waymo_open_dataset.metrics.ops import py_metrics_ops
    from waymo_open_dataset.metrics.python import config_util_py
    from waymo_open_dataset.protos import motion_metrics_pb2

    FIXTURES.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(SEED)
    for name, (config, *shape) in CASES.items():
        inputs = build_case(config, *shape, rng=rng)
        proto = text_format.Parse(text_proto(config), motion_metrics_pb2.MotionMetricsConfig())
        out = py_metrics_ops.motion_metrics(
            **{k: tf.convert_to_tensor(v) for k, v in inputs.items()}, config=proto.SerializeToString())
        names = config_util_py.get_breakdown_names_from_motion_config(proto)
        outputs = {f"official_{key}": np.asarray(value) for key, value in zip(METRICS, out, strict=True)}
        np.savez_compressed(FIXTURES / f"{name}.npz", **inputs, **outputs, breakdown_names=np.array(names),
                            config=np.array(json.dumps(config)))
        groups = int(inputs["prediction_ground_truth_indices_mask"].any(-1).sum())
        print(f"{name}: {groups} predicted groups; official mAP {np.round(outputs['official_mAP'], 4).tolist()}")


def project_config(config: dict):
    from mpp_env.metrics.waymo import MeasurementStep, MotionMetricsConfig

    fields = {k: v for k, v in config.items() if k != "step_configurations"}
    steps = tuple(MeasurementStep(int(s), float(a), float(b)) for s, a, b in config["step_configurations"])
    return MotionMetricsConfig(**fields, step_configurations=steps)


def load_case(path: Path) -> tuple[dict, dict, dict, list[str]]:
    """(project config, op inputs, official outputs, breakdown names) of one fixture."""
    data = np.load(path)
    config = project_config(json.loads(str(data["config"])))
    inputs = {k: data[k] for k in INPUTS}
    official = {k: data[f"official_{k}"] for k in METRICS}
    return config, inputs, official, [str(n) for n in data["breakdown_names"]]


def compare() -> float:
    """Print the largest |project - official| per metric and breakdown of every fixture; return the overall max."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from mpp_env.metrics.waymo import breakdown_names, motion_metrics

    worst = 0.0
    for path in sorted(FIXTURES.glob("*.npz")):
        config, inputs, official, names = load_case(path)
        assert names == breakdown_names(config), (names, breakdown_names(config))
        ours = motion_metrics(config, *(inputs[k] for k in INPUTS))
        groups = int(inputs["prediction_ground_truth_indices_mask"].any(-1).sum())
        print(f"{path.stem}: {groups} groups, {inputs['ground_truth_trajectory'].shape[:2]} scenes x agents")
        print(f"  {'breakdown':<20}" + "".join(f"{k:>14}" for k in METRICS))
        for i, name in enumerate(names):
            diffs = [abs(float(ours[k][i]) - float(official[k][i])) for k in METRICS]
            worst = max(worst, *diffs)
            print(f"  {name:<20}" + "".join(f"{d:>14.2e}" for d in diffs))
    print(f"largest difference over all cases, metrics and breakdowns: {worst:.2e}")
    return worst


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--generate", action="store_true", help="run the official op and write the fixtures")
    args = ap.parse_args()
    if args.generate:
        generate()
        return 0
    return 0 if compare() < 1e-5 else 1


if __name__ == "__main__":
    sys.exit(main())
