"""`mpp data ...`: generate the synthetic dataset, convert real logs, describe a store."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    data = sub.add_parser("data", help="generate, convert and inspect scenario stores")
    data_sub = data.add_subparsers(dest="data_command", metavar="DATA_COMMAND", required=True)

    info = data_sub.add_parser("info", help="describe a store (a path, or `default` for the embedded dataset)")
    info.add_argument("store", metavar="PATH_OR_NAME")
    info.add_argument("--json", action="store_true", help="print exactly one JSON object")
    info.set_defaults(func=run_info)

    gen = data_sub.add_parser(
        "generate",
        help="record synthetic scenes from highway-env (IDM/MOBIL traffic) into a store",
        description="Runs highway-env scenes with every vehicle driven by IDM/MOBIL and records each vehicle "
        "at 10 Hz for 9.1 s (91 steps, current_index 10) with its lane polylines. Resumes a partial output.",
    )
    gen.add_argument("--scenes", type=int, required=True, help="number of scenes to record")
    gen.add_argument("--out", required=True, help="output store folder")
    gen.add_argument("--seed", type=int, default=0, help="base seed; scene i uses seed + i")
    gen.add_argument(
        "--kinds", default="highway,merge,roundabout,intersection", help="comma-separated scene kinds, cycled"
    )
    gen.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    gen.add_argument("--codec", choices=["raw", "zlib"], default="raw", help="shard blob encoding")
    gen.set_defaults(func=run_generate)


def scenario_summary(sc: Any) -> dict[str, Any]:
    """The per-scenario entry of `mpp data info --json`."""
    return {
        "scenario_id": sc.scenario_id,
        "source": sc.source,
        "num_tracks": sc.num_tracks,
        "num_steps": sc.num_steps,
        "dt": sc.dt,
        "current_index": sc.current_index,
        "sdc_index": sc.sdc_index,
        "tracks_to_predict": [int(i) for i in sc.tracks_to_predict],
        "num_polylines": sc.num_polylines,
        "num_map_points": sc.num_map_points,
        "num_signal_steps": sc.num_signal_steps,
    }


def run_info(args: argparse.Namespace) -> int:
    from mpp_env.data.store import ScenarioStore, StoreError

    try:
        store = ScenarioStore(args.store)
    except StoreError as e:
        print(f"mpp data info: {e}", file=sys.stderr)
        return 2
    summaries = [scenario_summary(sc) for sc in store]
    if args.json:
        print(json.dumps({"path": str(store.path), "num_scenarios": len(store), "scenarios": summaries}))
        return 0
    print(f"{store.path}: {len(store)} scenarios")
    sources: dict[str, int] = {}
    for s in summaries:
        sources[s["source"]] = sources.get(s["source"], 0) + 1
    print("sources: " + ", ".join(f"{k} {v}" for k, v in sorted(sources.items())))
    if summaries:
        tracks = [s["num_tracks"] for s in summaries]
        print(f"tracks per scenario: min {min(tracks)}, mean {sum(tracks) / len(tracks):.1f}, max {max(tracks)}")
        print(f"steps: {sorted({s['num_steps'] for s in summaries})}, dt: {sorted({s['dt'] for s in summaries})}")
    return 0


def run_generate(args: argparse.Namespace) -> int:
    from mpp_env.data.synthetic import generate_dataset

    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    generate_dataset(
        num_scenes=args.scenes, out=args.out, seed=args.seed, kinds=kinds, workers=args.workers, codec=args.codec
    )
    return 0
