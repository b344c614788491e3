"""Open-loop evaluation of a predictor (model or baseline) over scenario windows, shared by
`mpp predictor eval`, the trainer's validation and benchmarks/predictor.py.

A window is (scene, prediction step, agents): by default every tracks_to_predict agent valid at
the scene's current_index; with a stride, also later steps of long logs (sliding windows).

Metrics (`evaluate`), all over the same horizon:
- track-rate metrics of metrics/forecasting.py (minADE{k} = smallest ADE over the modes, every step);
- `womd_*`: the official Waymo Open Motion metrics (metrics/waymo.py, the op's rules) on the forecasts
  subsampled to 2 Hz (the points at 0.5 s, 1 s, ...), measured at 3/5/8 s where the horizon reaches,
  as the mean over the object type x step breakdowns that have samples; `womd_breakdowns` lists them;
- `av2_*`: the Argoverse 2 leaderboard definitions (metrics/argoverse.py) at every step, K = 6 and 1.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mpp_env.data.scenario import Scenario
from mpp_env.metrics import waymo
from mpp_env.metrics.argoverse import av2_metrics
from mpp_env.metrics.forecasting import forecasting_metrics, probabilities, top_k_modes
from mpp_env.predictor.config import FeatureConfig
from mpp_env.predictor.features import RoadCache, build_features, future_targets
from mpp_env.predictor.fused import FastPredictor
from mpp_env.predictor.model import MultiPathPP
from mpp_env.predictor.output import PredictorOutput

__all__ = ["Window", "evaluate", "feature_batches", "ground_truth", "prediction_windows", "predict_windows",
           "womd_config", "womd_inputs", "womd_metrics"]

# The challenge's measurement times (s) and miss thresholds (lateral, longitudinal m).
WOMD_STEPS = ((3.0, 1.0, 2.0), (5.0, 1.8, 3.6), (8.0, 3.0, 6.0))
WOMD_PREDICTION_HZ = 2

# A forward pass over a build_features batch (a model in eval mode or a baseline module).
Forward = Callable[[dict[str, torch.Tensor]], PredictorOutput]


@dataclass(frozen=True)
class Window:
    """The agents of scene `scene` forecast from step `step`."""

    scene: int
    step: int
    agents: np.ndarray


def prediction_windows(
    scenarios: Sequence[Scenario],
    horizon: int,
    stride: int | None = None,
    history: int = 0,
    min_future: int = 1,
) -> list[Window]:
    """Windows over the scenes: the current step, plus every `stride` steps after it while a full
    `horizon` of future fits in the log. Agents: tracks_to_predict valid at the step with at least
    `min_future` valid future steps within the horizon. Windows without agents are dropped.
    """
    windows = []
    for i, sc in enumerate(scenarios):
        steps = [sc.current_index]
        if stride:
            last = sc.num_steps - 1 - horizon
            steps += list(range(sc.current_index + stride, last + 1, stride))
        ttp = np.asarray(sc.tracks_to_predict, np.int64)
        for st in steps:
            if st < history and st != sc.current_index:
                continue
            fut = sc.valid[ttp, st + 1 : st + 1 + horizon].sum(1) if ttp.size else np.zeros(0)
            agents = ttp[sc.valid[ttp, st] & (fut >= min_future)] if ttp.size else ttp
            if agents.size:
                windows.append(Window(i, int(st), agents))
    return windows


def feature_batches(
    scenarios: Sequence[Scenario], features: FeatureConfig, horizon: int, stride: int | None = None,
    batch_windows: int = 64,
) -> Iterator[dict[str, torch.Tensor]]:
    """`build_features` batches of the `prediction_windows` (at least one future step), `batch_windows` at a time."""
    from tqdm import tqdm

    windows = prediction_windows(scenarios, horizon, stride=stride)
    cache = RoadCache()
    for start in tqdm(range(0, len(windows), batch_windows), desc="feature batches", unit="batch", leave=False,
                      disable=len(windows) <= 4 * batch_windows):
        chunk = windows[start : start + batch_windows]
        yield build_features([scenarios[w.scene] for w in chunk], [w.agents for w in chunk], [w.step for w in chunk],
                             features, cache=cache)


def ground_truth(scenarios: Sequence[Scenario], windows: Sequence[Window], horizon: int) -> dict[str, np.ndarray]:
    """The track-rate metrics' ground truth per sample, in each agent's frame at its step (`future_targets`, the
    training targets): target [B,H,2] (0 where invalid), valid [B,H], length [B]. (The Waymo metrics read whole
    scenes: `womd_inputs`.)"""
    scenes = [scenarios[w.scene] for w in windows]
    target, valid = future_targets(scenes, [w.agents for w in windows], [w.step for w in windows], horizon)
    length = np.concatenate([sc.size[w.agents, w.step, 0] for sc, w in zip(scenes, windows)])
    return {"target": target.numpy(), "valid": valid.numpy(), "length": length}


@torch.no_grad()
def predict_windows(
    forward: Forward,
    scenarios: Sequence[Scenario],
    windows: Sequence[Window],
    features: FeatureConfig,
    horizon: int,
    batch_windows: int = 32,
    device: str | torch.device = "cpu",
) -> dict[str, np.ndarray]:
    """Forecasts of every window's agents: means [B,M,H,2], log_probs [B,M], headings [B,M,H] or absent.

    Predictions longer than `horizon` are cut; shorter ones raise (the metrics need the full horizon).
    """
    if isinstance(forward, MultiPathPP):  # its fused inference path
        forward = FastPredictor(forward)
    cache = RoadCache()
    means, log_probs, headings = [], [], []
    for start in range(0, len(windows), batch_windows):
        chunk = windows[start : start + batch_windows]
        batch = build_features([scenarios[w.scene] for w in chunk], [w.agents for w in chunk],
                               [w.step for w in chunk], features, cache=cache)
        batch = {k: v.to(device) for k, v in batch.items()}
        out = forward(batch)
        if out.means.shape[2] < horizon:
            raise ValueError(f"the predictor forecasts {out.means.shape[2]} steps; the evaluation needs {horizon} "
                             "(pass a shorter --horizon-steps)")
        means.append(out.means[:, :, :horizon].float().cpu().numpy())
        log_probs.append(out.log_probs.float().cpu().numpy())
        if out.headings is not None:
            headings.append(out.headings[:, :, :horizon].float().cpu().numpy())
    result = {"means": np.concatenate(means), "log_probs": np.concatenate(log_probs)}
    if headings and len(headings) == len(means):
        result["headings"] = np.concatenate(headings)
    return result


def womd_config(dt: float, horizon: int) -> waymo.MotionMetricsConfig | None:
    """The Waymo config for logs at 1/dt Hz forecast `horizon` steps: 2 Hz predictions, the challenge's
    3/5/8 s measurement steps that fit (the challenge config itself for 10 Hz and 80 steps, but without
    history, which the op does not read); dt within 1% of a whole rate counts as that rate. Below 3 s,
    one step at the horizon with the 3 s thresholds scaled by horizon / 3 s (this project's extension).
    None when the log rate is not a whole multiple of 2 Hz or the horizon is shorter than 0.5 s."""
    rate = round(1.0 / dt)
    if abs(rate * dt - 1.0) > 0.01 or rate % WOMD_PREDICTION_HZ:  # WOMD's timestamps give dt = 0.09999
        return None
    ratio = rate // WOMD_PREDICTION_HZ
    points = horizon // ratio
    if points == 0:
        return None
    steps = [waymo.MeasurementStep(round(sec * WOMD_PREDICTION_HZ) - 1, lat, lon) for sec, lat, lon in WOMD_STEPS
             if round(sec * WOMD_PREDICTION_HZ) <= points]
    if not steps:
        f = points / (WOMD_STEPS[0][0] * WOMD_PREDICTION_HZ)
        steps = [waymo.MeasurementStep(points - 1, WOMD_STEPS[0][1] * f, WOMD_STEPS[0][2] * f)]
    return waymo.MotionMetricsConfig(track_steps_per_second=rate, prediction_steps_per_second=WOMD_PREDICTION_HZ,
                                     track_history_samples=0, track_future_samples=points * ratio,
                                     step_configurations=tuple(steps))


def womd_inputs(
    scenarios: Sequence[Scenario], windows: Sequence[Window], means: np.ndarray, log_probs: np.ndarray,
    config: waymo.MotionMetricsConfig,
) -> tuple[np.ndarray, ...]:
    """The op's arrays for the windows' forecasts (`predict_windows` order): one batch entry per window with
    every track of its scene from the window's step on (scene frame), M = its agents, N = 1, K = the
    `max_predictions` most probable modes subsampled to the prediction rate."""
    ratio = config.track_steps_per_second // config.prediction_steps_per_second
    future, k = config.track_future_samples, config.max_predictions
    b, a = len(windows), max(scenarios[w.scene].num_tracks for w in windows)
    m = max(len(w.agents) for w in windows)
    probs = probabilities(log_probs)
    top_pred, top_probs, _ = top_k_modes(means[:, :, ratio - 1 : future : ratio], probs, k)  # [S,K,T,2]
    k = top_pred.shape[1]
    gt = np.zeros((b, a, future + 1, 7), np.float32)
    valid = np.zeros((b, a, future + 1), bool)
    otype = np.zeros((b, a), np.int64)
    pred = np.zeros((b, m, k, 1, top_pred.shape[2], 2), np.float32)
    score = np.zeros((b, m, k), np.float32)
    index = np.zeros((b, m, 1), np.int64)
    mask = np.zeros((b, m, 1), bool)
    start = 0
    for i, w in enumerate(windows):  # one window = one scene step; the arrays inside are whole-scene
        sc, st, ag = scenarios[w.scene], w.step, w.agents
        n, steps = sc.num_tracks, st + np.arange(future + 1)
        inside = steps < sc.num_steps
        steps = np.minimum(steps, sc.num_steps - 1)
        gt[i, :n, :, :2] = sc.xy[:, steps]
        gt[i, :n, :, 2:4] = sc.size[:, steps, :2]
        gt[i, :n, :, 4] = sc.heading[:, steps]
        gt[i, :n, :, 5:7] = sc.velocity[:, steps]
        valid[i, :n] = sc.valid[:, steps] & inside
        otype[i, :n] = sc.object_type
        # Forecasts from each agent's frame back to the scene frame.
        rows = slice(start, start + len(ag))
        h0 = sc.heading[ag, st].astype(np.float64)[:, None, None]
        local = top_pred[rows]
        c, s = np.cos(h0), np.sin(h0)
        world = np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]], -1)
        pred[i, : len(ag), :, 0] = world + sc.xy[ag, st].astype(np.float64)[:, None, None]
        score[i, : len(ag)] = top_probs[rows]
        index[i, : len(ag), 0] = ag
        mask[i, : len(ag), 0] = True
        start += len(ag)
    return pred, score, gt, valid, index, mask, otype


def womd_metrics(
    scenarios: Sequence[Scenario], windows: Sequence[Window], means: np.ndarray, log_probs: np.ndarray,
    dt: float, horizon: int,
) -> dict[str, object]:
    """`womd_minADE`, `womd_minFDE`, `womd_miss_rate`, `womd_overlap_rate`, `womd_mAP` (means over the
    breakdowns with samples) and `womd_breakdowns` (name -> the five metrics); NaN when the log rate or
    horizon admits no 2 Hz point."""
    keys = {"min_ade": "womd_minADE", "min_fde": "womd_minFDE", "miss_rate": "womd_miss_rate",
            "overlap_rate": "womd_overlap_rate", "mAP": "womd_mAP"}
    config = womd_config(dt, horizon)
    if config is None:
        return {**{v: float("nan") for v in keys.values()}, "womd_breakdowns": {}}
    result = waymo.motion_metrics(config, *womd_inputs(scenarios, windows, means, log_probs, config))
    out: dict[str, object] = {keys[k]: v for k, v in waymo.mean_over_breakdowns(result).items()}
    out["womd_breakdowns"] = {name: {k: float(result[k][i]) for k in keys}
                              for i, name in enumerate(waymo.breakdown_names(config)) if result["min_ade"][i] != -1}
    return out


def evaluate(
    forward: Forward,
    scenarios: Sequence[Scenario],
    features: FeatureConfig,
    horizon: int,
    windows: Sequence[Window] | None = None,
    stride: int | None = None,
    batch_windows: int = 32,
    device: str | torch.device = "cpu",
    k: int = 6,
) -> dict[str, object]:
    """The metrics of `forward` over the windows' agents, all over `horizon` steps: `forecasting_metrics`'
    track-rate keys, `womd_*` (`womd_metrics`) and `av2_*` (`argoverse.av2_metrics`)."""
    scenarios = list(scenarios)
    if windows is None:
        windows = prediction_windows(scenarios, horizon, stride=stride)
    if not windows:
        raise ValueError("evaluate: no agent to forecast (no tracks_to_predict valid with a future)")
    dts = {round(scenarios[w.scene].dt, 6) for w in windows}
    if len(dts) != 1:
        raise ValueError(f"evaluate: scenes with different dt {sorted(dts)}; evaluate them separately")
    dt = dts.pop()
    pred = predict_windows(forward, scenarios, windows, features, horizon, batch_windows, device)
    gt = ground_truth(scenarios, windows, horizon)
    out: dict[str, object] = forecasting_metrics(
        pred["means"], pred["log_probs"], gt["target"], gt["valid"], dt=dt, agent_length=gt["length"],
        pred_headings=pred.get("headings"), k=k,
    )
    out.update(womd_metrics(scenarios, windows, pred["means"], pred["log_probs"], dt, horizon))
    out.update(av2_metrics(pred["means"], probabilities(pred["log_probs"]), gt["target"], gt["valid"]))
    return out
