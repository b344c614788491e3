"""`mpp demo`: the main job on the embedded default data, no arguments needed (the job: cli/demo_job.py)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="run the demo on the embedded default data: an episode (or a log replay), a picture and a video",
        description="Runs one episode of MPPReplay-v0 on a default scenario when the environment is available, "
        "driven by the shipped prediction-aware policy (forecasts drawn), printing its metrics; the logged expert "
        "action when the policy cannot be loaded (the reason is printed); otherwise replays the logged scenario. "
        "Writes a top-down picture (.png) and a video (.gif, plus .mp4 when an ffmpeg backend is installed).",
    )
    p.add_argument("--out", default="mpp_demo", help="output folder (default: ./mpp_demo)")
    p.add_argument("--scenario", default=None, help="scenario id (or index) (default: the first of the store)")
    p.add_argument("--data", default="default", help="store folder or dataset name (default: `default`)")
    p.add_argument("--controller", default="policy",
                   choices=["policy", "policy_blind", "expert"],
                   help="who drives: the shipped prediction-aware policy (BC + PPO, default), its prediction-blind "
                   "twin, the BC-only pair, or the logged expert action (inverse dynamics)")
    p.add_argument("--replay-only", action="store_true", help="replay the log even when the environment exists")
    p.set_defaults(func=run_demo_command)


def run_demo_command(args: argparse.Namespace) -> int:
    import sys

    from mpp_env.cli.demo_job import run_demo
    from mpp_env.data.store import StoreError

    try:
        run_demo(args.out, scenario=args.scenario, data=args.data, use_env=not args.replay_only,
                 controller=args.controller)
    except (StoreError, KeyError) as e:
        print(f"mpp demo: {e.args[0] if isinstance(e, KeyError) else e}", file=sys.stderr)
        return 2
    return 0
