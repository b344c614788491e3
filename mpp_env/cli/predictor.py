"""`mpp predictor ...`: train the MultiPath++ predictor, evaluate a checkpoint or a baseline."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

BASELINES = ("constant_velocity",)
# Rows of the human-readable table: (key, label).
TABLE_ROWS = (
    ("num_samples", "samples"),
    ("minADE6", "minADE (K=6)"),
    ("minFDE6", "minFDE (K=6)"),
    ("miss_rate6", "miss rate, FDE > 2 m (K=6)"),
    ("brier_minFDE6", "brier-minFDE (K=6)"),
    ("minADE1", "minADE (K=1)"),
    ("minFDE1", "minFDE (K=1)"),
    ("miss_rate1", "miss rate (K=1)"),
    ("womd_minADE", "WOMD minADE (2 Hz, mean of breakdowns)"),
    ("womd_minFDE", "WOMD minFDE"),
    ("womd_miss_rate", "WOMD miss rate"),
    ("womd_overlap_rate", "WOMD overlap rate"),
    ("womd_mAP", "WOMD mAP"),
    ("av2_minADE6", "AV2 minADE (K=6, minFDE mode)"),
    ("av2_minFDE6", "AV2 minFDE (K=6)"),
    ("av2_MR6", "AV2 miss rate (K=6)"),
    ("av2_brier_minFDE6", "AV2 brier-minFDE (K=6)"),
    ("av2_minADE1", "AV2 minADE (K=1)"),
    ("av2_minFDE1", "AV2 minFDE (K=1)"),
    ("tri_h", "TRI-h (heading violations)"),
    ("tri_c", "TRI-c (curvature violations)"),
    ("tri_hc", "TRI-hc (either)"),
)


def register(sub: argparse._SubParsersAction) -> None:
    pred = sub.add_parser("predictor", help="train and evaluate the MultiPath++ predictor")
    pred_sub = pred.add_subparsers(dest="predictor_command", metavar="PREDICTOR_COMMAND", required=True)

    from train.predictor import Args, add_arguments

    tr = pred_sub.add_parser("train", help="train a predictor on scenario stores (torchrun-able)",
                             description=" ".join((Args.__doc__ or "").split()))
    add_arguments(tr)
    tr.set_defaults(func=run_train)

    ev = pred_sub.add_parser(
        "eval", help="forecasting metrics of a checkpoint or a baseline on a store",
        description="Scores every tracks_to_predict agent over one horizon (JSON: horizon_steps, horizon_s). "
        "minADE{k}/minFDE{k}/miss_rate{k}/brier: every step, minADE = smallest ADE over the modes; womd_*: the "
        "official Waymo motion metrics (forecasts subsampled to 2 Hz, 3/5/8 s steps that fit, mean over the "
        "object type x step breakdowns in womd_breakdowns); av2_*: the Argoverse 2 leaderboard's (minADE = ADE "
        "of the minimum-FDE mode).")
    ev.add_argument("--data", required=True, metavar="STORE", help="scenario store folder (or `default`)")
    which = ev.add_mutually_exclusive_group()
    which.add_argument("--checkpoint", default=None, metavar="CKPT", help="checkpoint path or name (default)")
    which.add_argument("--baseline", choices=BASELINES, default=None, help="evaluate a baseline instead")
    ev.add_argument("--horizon-steps", type=int, default=None,
                    help="score this many future steps (default: the checkpoint's horizon, for a baseline the "
                    "default checkpoint's, so both score the same steps; at most the log's future)")
    ev.add_argument("--stride", type=int, default=None, help="also evaluate later steps every N steps")
    ev.add_argument("--config", default=None,
                    help="feature config for a baseline (a preset name; default: the shipped checkpoint's)")
    ev.add_argument("--device", default="cpu")
    ev.add_argument("--json", action="store_true", help="print exactly one JSON object")
    ev.set_defaults(func=run_eval)

    fr = pred_sub.add_parser(
        "fit-ranges", help="record a checkpoint's input ranges from (a sample of) its training data",
        description="Inputs are clipped to the range each feature column took in training (a network cannot "
        "extrapolate along a feature it never saw vary). `mpp predictor train` records the ranges; this adds them to "
        "a checkpoint trained before, keeping its weights, means and stds.")
    fr.add_argument("--checkpoint", required=True, metavar="CKPT", help="checkpoint path or name")
    fr.add_argument("--data", required=True, nargs="+", metavar="STORE", help="store folder(s) (or `default`)")
    fr.add_argument("--out", required=True, metavar="OUT", help="where to write the checkpoint")
    fr.add_argument("--stride", type=int, default=1, help="prediction steps every N steps of each log (default 1)")
    fr.set_defaults(func=run_fit_ranges)


def run_train(args: argparse.Namespace) -> int:
    from train.predictor import args_from_namespace, train

    train(args_from_namespace(args))
    return 0


def evaluate_predictor(
    data: str, checkpoint: str | None = None, baseline: str | None = None, horizon_steps: int | None = None,
    stride: int | None = None, config: str | None = None, device: str = "cpu",
) -> dict[str, Any]:
    """The metrics dict of `mpp predictor eval` (also used by benchmarks)."""
    import torch

    from mpp_env.data.store import ScenarioStore
    from mpp_env.predictor import MultiPathPP, PredictorConfig
    from mpp_env.predictor.baselines import ConstantVelocity
    from mpp_env.predictor.evaluate import evaluate

    scenes = list(ScenarioStore(data))
    if not scenes:
        raise ValueError(f"{data}: empty store")
    available = max(min(sc.num_steps - 1 - sc.current_index for sc in scenes), 1)
    if horizon_steps is not None and horizon_steps < 1:
        raise ValueError(f"--horizon-steps must be >= 1, got {horizon_steps}")
    if baseline is not None:
        # The default checkpoint's features and horizon: a baseline and `--checkpoint default` score the same agents
        # and steps.
        shipped = MultiPathPP.from_pretrained("default").cfg
        cfg = PredictorConfig.preset(config) if config else shipped
        horizon = horizon_steps or min(shipped.horizon, available)
        forward: Any = ConstantVelocity(horizon, dt=scenes[0].dt).eval()
        name = baseline
    else:
        model = MultiPathPP.from_pretrained(checkpoint or "default").to(device).eval()
        cfg = model.cfg
        horizon = horizon_steps or min(cfg.horizon, available)
        forward = model
        name = str(checkpoint or "default")
    with torch.no_grad():
        metrics = evaluate(forward, scenes, cfg.features, horizon, stride=stride, device=device)
    return {"predictor": name, "data": str(data), "horizon_steps": horizon,
            "horizon_s": round(horizon * scenes[0].dt, 6), **metrics}


def run_fit_ranges(args: argparse.Namespace) -> int:
    """`mpp predictor fit-ranges`: the checkpoint with low/high fitted on the stores' windows."""
    from mpp_env.data.store import ScenarioStore
    from mpp_env.predictor import MultiPathPP
    from mpp_env.predictor.evaluate import feature_batches

    model = MultiPathPP.from_pretrained(args.checkpoint).eval()
    scenes = [sc for path in args.data for sc in ScenarioStore(path)]
    if not scenes:
        raise ValueError(f"{', '.join(args.data)}: no scenes")
    model.fit_input_ranges(feature_batches(scenes, model.cfg.features, model.cfg.horizon, stride=args.stride))
    model.save(args.out, normalization=model.normalization,
               **{**model.metadata, "input_ranges_from": [str(p) for p in args.data]})
    print(f"wrote {args.out}: input ranges from {len(scenes)} scenes of {', '.join(args.data)}")
    return 0


def run_eval(args: argparse.Namespace) -> int:
    from mpp_env.data.store import StoreError

    try:
        result = evaluate_predictor(args.data, args.checkpoint, args.baseline, args.horizon_steps, args.stride,
                                    args.config, args.device)
    except (StoreError, FileNotFoundError, ValueError) as e:
        print(f"mpp predictor eval: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{result['predictor']} on {result['data']}, horizon {result['horizon_steps']} steps "
          f"({result['horizon_s']:g} s)")
    for key, label in TABLE_ROWS:
        v = result.get(key)
        text = f"{v:d}" if isinstance(v, int) else (f"{v:.4f}" if isinstance(v, float) else str(v))
        print(f"  {label:<38} {text}")
    for name, values in result.get("womd_breakdowns", {}).items():
        print(f"  WOMD {name:<33} " + "  ".join(f"{k} {v:.4f}" for k, v in values.items()))
    return 0
