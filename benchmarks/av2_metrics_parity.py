"""Parity of mpp_env.metrics.argoverse with av2 0.3.6's motion-forecasting metric functions.

  --generate  (run with the separate reference venv, never a project dependency:
               python3.11 -m venv /work/venvs/av2 && /work/venvs/av2/bin/pip install av2==0.3.6
               /work/venvs/av2/bin/python benchmarks/av2_metrics_parity.py --generate)
      builds synthetic forecasts from a fixed seed (60 future steps at 10 Hz, 6 modes, probabilities with
      ties and near-equal FDEs), evaluates them with av2.datasets.motion_forecasting.eval.metrics
      (compute_ade, compute_fde, compute_is_missed_prediction, compute_brier_fde(normalize=True)) per mode,
      applies the leaderboard's selection (the minimum-FDE mode of the K most probable, K = 6 and 1) and
      writes tests/fixtures/av2_metrics/forecasts.npz.
  (no flag, project venv) recomputes them with mpp_env.metrics.argoverse and prints the largest difference.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

FIXTURE = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "av2_metrics" / "forecasts.npz"
SEED = 20261218
SAMPLES, MODES, STEPS, DT = 250, 6, 60, 0.1
KEYS = ("min_ade", "min_fde", "miss", "brier_min_fde")


def build(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Synthetic truths (curving paths) and modes around them."""
    t = (np.arange(STEPS) + 1) * DT
    speed = rng.uniform(0, 15, SAMPLES)[:, None]
    yaw = rng.normal(0, 0.15, SAMPLES)[:, None]
    heading = yaw * t
    target = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], -1) * (speed * DT)[..., None], axis=1)
    noise = rng.uniform(0.05, 2.5, (SAMPLES, MODES, 1, 1))
    walk = np.cumsum(rng.normal(0, 1, (SAMPLES, MODES, STEPS, 2)) * DT, axis=2) * noise * 3
    pred = target[:, None] + walk + rng.normal(0, 0.3, (SAMPLES, MODES, 1, 2))
    probs = rng.dirichlet(np.ones(MODES), SAMPLES)
    probs[:40] = 1.0 / MODES  # ties between modes
    probs[40:60, :3] = probs[40:60, :1]  # ties at the top
    probs /= probs.sum(1, keepdims=True)
    # float32 keeps the fixture small; both sides compute in float64 from these values.
    return {"pred": pred.astype(np.float32), "probs": probs, "target": target.astype(np.float32)}


def reference(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """av2's per-mode values and the leaderboard's selection (reference venv only)."""
    from av2.datasets.motion_forecasting.eval import metrics as av2

    out = {}
    for k in (6, 1):
        rows = {key: [] for key in KEYS}
        for pred, probs, target in zip(data["pred"].astype(np.float64), data["probs"],
                                       data["target"].astype(np.float64), strict=True):
            top = np.argsort(-probs, kind="stable")[:k]  # the k most probable modes
            pred_k, probs_k = pred[top], probs[top]
            ade = av2.compute_ade(pred_k, target)
            fde = av2.compute_fde(pred_k, target)
            missed = av2.compute_is_missed_prediction(pred_k, target)
            brier = av2.compute_brier_fde(pred_k, target, probs_k, normalize=True)
            best = int(np.argmin(fde))
            rows["min_ade"].append(ade[best])
            rows["min_fde"].append(fde[best])
            rows["miss"].append(missed[best])
            rows["brier_min_fde"].append(brier[best])
        out.update({f"av2_{key}_k{k}": np.asarray(v) for key, v in rows.items()})
    return out


def compare() -> float:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from mpp_env.metrics.argoverse import leaderboard_metrics
    from mpp_env.metrics.forecasting import displacement_metrics

    data = np.load(FIXTURE)
    worst = 0.0
    for k in (6, 1):
        ours = leaderboard_metrics(data["pred"], data["probs"], data["target"], k=k)
        for key in KEYS:
            diff = float(np.abs(ours[key].astype(np.float64) - data[f"av2_{key}_k{k}"].astype(np.float64)).max())
            worst = max(worst, diff)
            print(f"K={k} {key:<14} largest |project - av2| over {len(data['pred'])} samples: {diff:.2e}")
    valid = np.ones(data["target"].shape[:2], bool)
    smallest_ade = displacement_metrics(data["pred"], data["probs"], data["target"], valid, k=6).min_ade
    differ = int((np.abs(smallest_ade - data["av2_min_ade_k6"]) > 1e-9).sum())
    print(f"samples whose smallest ADE is not the minimum-FDE mode's (K=6): {differ} of {len(smallest_ade)}")
    print(f"largest difference: {worst:.2e}")
    return worst


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--generate", action="store_true", help="evaluate with av2 and write the fixture")
    args = ap.parse_args()
    if args.generate:
        data = build(np.random.default_rng(SEED))
        FIXTURE.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(FIXTURE, **data, **reference(data))
        print(f"wrote {FIXTURE}")
        return 0
    return 0 if compare() < 1e-5 else 1


if __name__ == "__main__":
    sys.exit(main())
