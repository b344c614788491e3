"""`mpp train bc|ppo|... ARGS`: run a trainer of the `train` package with its own command-line flags.

Each trainer is a module `train.<name>` with `main(argv)`; those present are listed (others' trainers
appear as they land). `mpp train bc --help` shows the trainer's flags (its Config dataclass).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util

# name -> (module, one-line help). Only the modules that exist become subcommands.
TRAINERS = {
    "bc": ("train.bc", "behaviour cloning from the logs (inverse-dynamics expert actions), closed-loop eval"),
    "ppo": ("train.ppo", "PPO (TorchRL Collector, GAE, ClipPPOLoss) on the batched env, optionally from BC"),
    "sac": ("train.sac", "SAC with a replay buffer"),
    "mappo": ("train.mappo", "multi-agent PPO self-play on the batched multi-agent env (many scenes per batch)"),
    "joint": ("train.joint", "policy and predictor trained jointly"),
}


def _available() -> dict[str, tuple[str, str]]:
    out = {}
    for name, (module, text) in TRAINERS.items():
        try:
            found = importlib.util.find_spec(module) is not None
        except ModuleNotFoundError:
            found = False
        if found:
            out[name] = (module, text)
    return out


def register(sub: argparse._SubParsersAction) -> None:
    train = sub.add_parser("train", help="train driving policies (bc, ppo, ...)",
                           description="Runs `python -m train.<trainer> ARGS`; see `mpp train <trainer> --help`.")
    train_sub = train.add_subparsers(dest="trainer", metavar="TRAINER", required=True)
    for name, (module, text) in _available().items():
        # Every token after the trainer's name is its own (an unused prefix char keeps `--x` positional).
        p = train_sub.add_parser(name, help=text, add_help=False, prefix_chars="\x00")
        p.add_argument("args", nargs="*", help="the trainer's own flags")
        p.set_defaults(func=_runner(module))


def _runner(module: str):
    def run(args: argparse.Namespace) -> int:
        return int(importlib.import_module(module).main(list(args.args)) or 0)

    return run
