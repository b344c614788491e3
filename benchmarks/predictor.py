"""Predictor benchmark: the shipped checkpoint and an INTERACTION-trained model against constant
velocity, the paper's ablation table at small scale, and inference throughput.

    python benchmarks/predictor.py                       # main table (trains the INTERACTION model, ~12 min)
    python benchmarks/predictor.py --interaction-checkpoint CKPT   # reuse a trained INTERACTION model
    python benchmarks/predictor.py --ablations --ablation-data STORE --budget-steps 400
    python benchmarks/predictor.py --throughput          # runs benchmarks/predictor_throughput.py

Main table rows, each on the same windows as its constant-velocity row:
- synthetic: `MultiPathPP.from_pretrained("default")` on the embedded default dataset (held out:
  its seeds differ from the training scenes'), 3 s horizon (the small config's).
- INTERACTION: a model trained with `mpp predictor train --split time` on the earlier 80% of the
  INTERACTION windows (../shared/data/real/interaction), evaluated on the later 20%.
Targets: minFDE6 <= 0.3 x CV on synthetic, <= 0.4 x CV on INTERACTION.
Ablations: every preset trained with the same step budget on the same synthetic store, evaluated
on the default dataset. Nothing here writes into the repository.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from mpp_env.data.scenario import Scenario  # noqa: E402
from mpp_env.data.store import ScenarioStore, write_store  # noqa: E402
from mpp_env.predictor import MultiPathPP  # noqa: E402
from mpp_env.predictor.baselines import ConstantVelocity  # noqa: E402
from mpp_env.predictor.evaluate import evaluate  # noqa: E402
from train.predictor import split_scenes  # noqa: E402

ABLATIONS = (
    ("MCG blocks", "small-mcg1"), ("MCG blocks", "small-mcg5"),
    ("set function", "small-maxpool"), ("set function", "small-deepset"), ("set function", "small-deepset-mean"),
    ("set function", "small-transformer"),
    ("anchors", "small"), ("anchors", "small-kmeans-anchors"), ("anchors", "small-kmeans-anchors-raw"),
    ("ensemble", "small-e1-l6"), ("ensemble", "small-e5-l6"), ("ensemble", "small-e1-l64"),
    ("ensemble", "small-e5-l64"),
    ("trajectory", "small-traj-raw"), ("trajectory", "small-traj-heading"), ("trajectory", "small-traj-control"),
    ("trajectory", "small-traj-poly"),
)
REAL_INTERACTION = REPO.parent / "shared" / "data" / "real" / "interaction"


def compare(model: MultiPathPP, scenes: list[Scenario], horizon: int) -> tuple[dict, dict]:
    """(model metrics, constant-velocity metrics) on the same windows and horizon."""
    m = evaluate(model.eval(), scenes, model.cfg.features, horizon)
    cv = evaluate(ConstantVelocity(horizon, dt=scenes[0].dt).eval(), scenes, model.cfg.features, horizon)
    return m, cv


def row(name: str, predictor: str, m: dict, cv: dict | None = None) -> str:
    ratio = f"{m['minFDE6'] / cv['minFDE6']:.2f}" if cv else ""
    return (f"| {name:<34} | {predictor:<22} | {m['num_samples']:>6} | {m['minADE6']:7.3f} | {m['minFDE6']:7.3f} | "
            f"{m['miss_rate6']:6.3f} | {ratio:>6} |")


HEADER = ("| data                               | predictor              | agents | minADE6 | minFDE6 |   MR6  | "
          "FDE/CV |\n|" + "-" * 36 + "|" + "-" * 24 + "|--------|---------|---------|--------|--------|")


def train_cli(data: list[str], out: Path, config: str, extra: list[str]) -> float:
    """`mpp predictor train ...` in a subprocess; returns its wall time in minutes."""
    cmd = [sys.executable, "-m", "mpp_env", "predictor", "train", "--data", *data, "--out", str(out),
           "--config", config, "--no-resume", "--quiet", *extra]
    t0 = time.time()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
    return (time.time() - t0) / 60


def interaction_store(args: argparse.Namespace, tmp: Path) -> Path:
    if args.interaction_store:
        return Path(args.interaction_store)
    from mpp_env.data.formats import read

    path = tmp / "interaction"
    write_store(path, read(REAL_INTERACTION, format="interaction"))
    return path


def main_table(args: argparse.Namespace, tmp: Path) -> None:
    print(HEADER)
    model = MultiPathPP.from_pretrained(args.checkpoint)
    synth = list(ScenarioStore(args.synthetic_eval))
    horizon = model.cfg.horizon
    m, cv = compare(model, synth, horizon)
    name = f"synthetic {args.synthetic_eval} ({horizon} steps)"
    print(row(name, f"MultiPath++ {args.checkpoint}", m, cv))
    print(row(name, "constant velocity", cv))

    store = interaction_store(args, tmp)
    scenes = list(ScenarioStore(store))
    _, val_idx = split_scenes(scenes, 0.2, "time", seed=0)
    ckpt = args.interaction_checkpoint
    minutes = None
    if ckpt is None:
        ckpt = str(tmp / "interaction.pt")
        # The training defaults (schedule over the budget): only the split and the budget are given.
        extra = ["--split", "time", "--val-fraction", "0.2", "--max-minutes", str(args.interaction_minutes),
                 "--eval-every", "0", "--checkpoint-every", "0"]
        if args.interaction_init:
            extra += ["--init", args.interaction_init]
        minutes = train_cli([str(store)], Path(ckpt), "small", extra)
    imodel = MultiPathPP.from_pretrained(ckpt)
    val = [scenes[i] for i in val_idx]
    m, cv = compare(imodel, val, 30)
    name = f"INTERACTION later 20% ({len(val)} windows)"
    label = "MultiPath++ (trained)" + (f" {minutes:.0f} min" if minutes else "")
    print(row(name, label, m, cv))
    print(row(name, "constant velocity", cv))
    print("\nmodel rows: minFDE6 / constant velocity's (targets: <= 0.3 synthetic, <= 0.4 INTERACTION)")


def ablation_table(args: argparse.Namespace, tmp: Path) -> None:
    if not args.ablation_data:
        raise SystemExit("--ablations needs --ablation-data STORE (synthetic training scenes)")
    store = ScenarioStore(args.synthetic_eval)
    evals = [store[i] for i in range(min(len(store), args.ablation_eval_scenes))]
    print(f"\nAblations: each row trained {args.budget_steps} steps (batch {args.batch_size}, lr {args.ablation_lr}, "
          f"seed {args.ablation_seed}) "
          f"on {' '.join(args.ablation_data)}, evaluated on the first {len(evals)} scenes of {args.synthetic_eval}")
    print("| group        | config               | minADE6 | minFDE6 |  MR6  | brier | TRI-h | TRI-c | TRI-hc | min |")
    print("|--------------|----------------------|---------|---------|-------|-------|-------|-------|--------|-----|")
    only = set(args.only.split(",")) if args.only else None
    for group, config in ABLATIONS:
        if only and config not in only:
            continue
        out = tmp / f"{config}.pt"
        minutes = train_cli(args.ablation_data, out, config,
                            ["--max-steps", str(args.budget_steps), "--batch-size", str(args.batch_size),
                             "--eval-every", "0", "--checkpoint-every", "0", "--val-fraction", "0.05",
                             "--max-val-windows", "50", "--threads", "1",
                             "--lr", str(args.ablation_lr), "--max-cache-samples", str(args.ablation_cache),
                             "--seed", str(args.ablation_seed), *args.ablation_extra.split()])
        model = MultiPathPP.from_pretrained(out)
        m = evaluate(model, evals, model.cfg.features, model.cfg.horizon)
        print(f"| {group:<12} | {config:<20} | {m['minADE6']:7.3f} | {m['minFDE6']:7.3f} | {m['miss_rate6']:5.3f} | "
              f"{m['brier_minFDE6']:5.2f} | {m['tri_h']:5.3f} | {m['tri_c']:5.3f} | {m['tri_hc']:6.3f} | "
              f"{minutes:3.0f} |", flush=True)
        if args.ablation_json:
            with open(args.ablation_json, "a") as f:
                f.write(json.dumps({"config": config, "steps": args.budget_steps, "seed": args.ablation_seed,
                                    "minutes": minutes, **m}) + "\n")


def throughput() -> None:
    script = REPO / "benchmarks" / "predictor_throughput.py"
    if not script.exists():
        print("\n(benchmarks/predictor_throughput.py not present: no throughput rows)")
        return
    print("\nThroughput (benchmarks/predictor_throughput.py):", flush=True)
    subprocess.run([sys.executable, str(script)], cwd=REPO, check=False)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default="default", help="the synthetic row's checkpoint")
    p.add_argument("--synthetic-eval", default="default", help="held-out synthetic store")
    p.add_argument("--interaction-store", default=None, help="converted INTERACTION store (default: convert now)")
    p.add_argument("--interaction-checkpoint", default=None, help="skip training: use this INTERACTION model")
    p.add_argument("--interaction-init", default=None, help="fine-tune from this checkpoint instead of scratch")
    p.add_argument("--interaction-minutes", type=float, default=12.0, help="training budget of the INTERACTION row")
    p.add_argument("--no-main", action="store_true", help="skip the main table")
    p.add_argument("--ablations", action="store_true", help="train and evaluate the ablation rows")
    p.add_argument("--ablation-data", nargs="+", default=None, help="synthetic training store(s) for ablations")
    p.add_argument("--budget-steps", type=int, default=400, help="training steps per ablation row")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--ablation-lr", type=float, default=1e-3)
    p.add_argument("--ablation-cache", type=int, default=20000, help="cached training samples per ablation row")
    p.add_argument("--ablation-eval-scenes", type=int, default=60, help="held-out scenes evaluated per row")
    p.add_argument("--only", default=None, help="comma-separated ablation configs to run")
    p.add_argument("--ablation-seed", type=int, default=0, help="training seed of every ablation row")
    p.add_argument("--ablation-extra", default="", help="more `mpp predictor train` flags for every row, one string "
                   "(e.g. '--lr-halve-epochs 2' for the paper's schedule)")
    p.add_argument("--ablation-json", default=None, help="append each ablation row as JSON to this file")
    p.add_argument("--throughput", action="store_true", help="also run the throughput benchmark")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="mpp-bench-predictor-") as tmp_name:
        tmp = Path(tmp_name)
        if not args.no_main:
            main_table(args, tmp)
        if args.ablations:
            ablation_table(args, tmp)
        if args.throughput:
            throughput()
    return 0


if __name__ == "__main__":
    sys.exit(main())
