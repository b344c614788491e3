"""Open-loop evaluation of a predictor (model or baseline) over scenario windows, shared by
`mpp predictor eval`, the trainer's validation and benchmarks/predictor.py.

A window is (scene, prediction step, agents): by default every tracks_to_predict agent valid at
the scene's current_index; with a stride, also later steps of long logs (sliding windows).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mpp_env.data.scenario import Scenario
from mpp_env.metrics.forecasting import forecasting_metrics
from mpp_env.predictor.config import FeatureConfig
from mpp_env.predictor.features import RoadCache, build_features
from mpp_env.predictor.output import PredictorOutput

__all__ = ["Window", "evaluate", "ground_truth", "prediction_windows", "predict_windows"]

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


def ground_truth(scenarios: Sequence[Scenario], windows: Sequence[Window], horizon: int) -> dict[str, np.ndarray]:
    """Everything the metrics need per sample, in each agent's frame at its step.

    target/valid/heading/speed [B,H], initial_speed/length/width [B], and `others`: every other
    agent's true boxes (xy, heading, length, width, valid [B,N,H]) for the overlap rate.
    """
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("target", "valid", "heading", "speed", "initial_speed",
                                                         "length", "width")}
    others: dict[str, list[np.ndarray]] = {k: [] for k in ("xy", "heading", "length", "width", "valid")}
    n_max = max((scenarios[w.scene].num_tracks for w in windows), default=1)
    for w in windows:
        sc, st, ag = scenarios[w.scene], w.step, w.agents
        fut = st + 1 + np.arange(horizon)
        inside = fut < sc.num_steps
        fut = np.minimum(fut, sc.num_steps - 1)
        origin = sc.xy[ag, st].astype(np.float64)  # [A,2]
        h0 = sc.heading[ag, st].astype(np.float64)
        c, s = np.cos(h0), np.sin(h0)

        def to_frame(xy: np.ndarray, c=c, s=s, origin=origin) -> np.ndarray:
            """xy [A, ..., 2] global-local -> each agent's frame (broadcast over the middle axes)."""
            shape = (len(origin),) + (1,) * (xy.ndim - 2)
            d = xy - origin.reshape(shape + (2,))
            cc, ss = c.reshape(shape), s.reshape(shape)
            return np.stack([cc * d[..., 0] + ss * d[..., 1], -ss * d[..., 0] + cc * d[..., 1]], -1)

        valid = sc.valid[ag][:, fut] & inside
        rows["target"].append(np.where(valid[..., None], to_frame(sc.xy[ag][:, fut].astype(np.float64)), 0.0))
        rows["valid"].append(valid)
        rows["heading"].append((sc.heading[ag][:, fut] - h0[:, None] + np.pi) % (2 * np.pi) - np.pi)
        rows["speed"].append(np.linalg.norm(sc.velocity[ag][:, fut], axis=-1))
        rows["initial_speed"].append(np.linalg.norm(sc.velocity[ag, st], axis=-1))
        rows["length"].append(sc.size[ag, st, 0])
        rows["width"].append(sc.size[ag, st, 1])
        # Other agents valid at the step (Waymo tests only those), padded to n_max columns.
        n = sc.num_tracks
        ov = np.broadcast_to(sc.valid[:, fut] & inside & sc.valid[:, st : st + 1], (len(ag), n, horizon)).copy()
        ov[np.arange(len(ag)), ag] = False
        oxy = to_frame(np.broadcast_to(sc.xy[:, fut].astype(np.float64), (len(ag), n, horizon, 2)))
        pad = ((0, 0), (0, n_max - n), (0, 0))
        others["xy"].append(np.pad(oxy, pad + ((0, 0),)))
        others["heading"].append(np.pad(sc.heading[None, :, fut] - h0[:, None, None], pad))
        others["length"].append(np.pad(np.broadcast_to(sc.size[None, :, fut, 0], (len(ag), n, horizon)), pad))
        others["width"].append(np.pad(np.broadcast_to(sc.size[None, :, fut, 1], (len(ag), n, horizon)), pad))
        others["valid"].append(np.pad(ov, pad))
    out = {k: np.concatenate(v) for k, v in rows.items()}
    out["others"] = {k: np.concatenate(v) for k, v in others.items()}
    return out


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
) -> dict[str, float]:
    """All forecasting metrics (see `forecasting_metrics`) of `forward` over the windows' agents."""
    scenarios = list(scenarios)
    if windows is None:
        windows = prediction_windows(scenarios, horizon, stride=stride)
    if not windows:
        raise ValueError("evaluate: no agent to forecast (no tracks_to_predict valid with a future)")
    dts = {round(scenarios[w.scene].dt, 6) for w in windows}
    if len(dts) != 1:
        raise ValueError(f"evaluate: scenes with different dt {sorted(dts)}; evaluate them separately")
    pred = predict_windows(forward, scenarios, windows, features, horizon, batch_windows, device)
    gt = ground_truth(scenarios, windows, horizon)
    return forecasting_metrics(
        pred["means"], pred["log_probs"], gt["target"], gt["valid"], dt=dts.pop(),
        target_heading=gt["heading"], target_speed=gt["speed"], initial_speed=gt["initial_speed"],
        agent_length=gt["length"], agent_width=gt["width"], others=gt["others"],
        pred_headings=pred.get("headings"), k=k,
    )
