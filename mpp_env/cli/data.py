"""`mpp data ...`: generate the synthetic dataset, convert real logs, describe a store."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    data = sub.add_parser("data", help="generate, convert and inspect scenario stores")
    data_sub = data.add_subparsers(dest="data_command", metavar="DATA_COMMAND", required=True)

    info = data_sub.add_parser(
        "info",
        help="describe a store (a path, or `default` for the embedded dataset)",
        description="Reads every scenario (checking each array's checksum) and summarises the store. Exit status: "
        "0 intact, 1 --verify found damage (one line per problem on stderr), 2 the store cannot be read.",
    )
    info.add_argument("store", metavar="PATH_OR_NAME")
    info.add_argument("--json", action="store_true", help="print exactly one JSON object")
    info.add_argument(
        "--verify",
        action="store_true",
        help="check everything: checksums, ids against the manifest, decoding, validation, padding, unlisted shards",
    )
    info.set_defaults(func=run_info)

    repair = data_sub.add_parser(
        "repair",
        help="rebuild a store's manifest from its intact shards",
        description="Reads and checks every shard-*.mpps in the folder, lists the intact ones in a new manifest.json "
        "and renames damaged ones to NAME.damaged. Exit status: 0 all shards intact, 1 some were set aside "
        "(their scenarios are gone from the store), 2 the folder is not a store or another writer holds it.",
    )
    repair.add_argument("store", metavar="PATH")
    repair.set_defaults(func=run_repair)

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

    conv = data_sub.add_parser(
        "convert",
        help="convert real logs (womd, av2, scenarionet, gpudrive, nocturne, interaction) into a store",
        description="Reads INPUT files, folders or globs in N worker processes, validates every scenario and "
        "writes a ScenarioStore. Resumes: a re-run converts only what is missing. Failures are printed on stderr "
        "and listed in DIR/conversion_report.json. Exit status: 0 all converted, 1 some inputs failed, "
        "2 with --strict (which stops at the first failure) or for bad input: no input of the format found, "
        "an output that is not a store or is locked or not writable, a full disk (one line names the path).",
    )
    from mpp_env.data.formats import FORMATS

    conv.add_argument("--format", required=True, choices=FORMATS, dest="format", help="input format")
    conv.add_argument("inputs", nargs="+", metavar="INPUT", help="files, folders or glob patterns")
    conv.add_argument("--out", required=True, metavar="DIR", help="output store folder (created or resumed)")
    conv.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores; 0: inline)")
    conv.add_argument("--strict", action="store_true", help="stop at the first failure, exit status 2")
    conv.add_argument("--no-progress", action="store_true", help="no progress bar")
    conv.add_argument("--codec", choices=["raw", "zlib"], default="raw", help="shard blob encoding")
    reader = conv.add_argument_group("reader options (passed to the reader only when given)")
    reader.add_argument("--map", dest="map_path", metavar="FILE.osm", help="interaction: the scene's Lanelet2 map")
    reader.add_argument("--history-steps", type=int, help="interaction: observed steps before the current one")
    reader.add_argument("--future-steps", type=int, help="interaction: steps after the current one")
    reader.add_argument("--stride", type=int, help="interaction: steps between window starts")
    conv.set_defaults(func=run_convert)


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
    from mpp_env.data.store import ScenarioStore, StoreError, verify_store

    try:
        store = ScenarioStore(args.store)
        problems = verify_store(store.path) if args.verify else []
        summaries = [] if problems else [scenario_summary(sc) for sc in store]
    except StoreError as e:
        print(f"mpp data info: {e}", file=sys.stderr)
        return 2
    if problems:
        for problem in problems:
            print(f"mpp data info: {problem}", file=sys.stderr)
        print(f"mpp data info: {store.path}: {len(problems)} problems found", file=sys.stderr)
        return 1
    checksums = (
        "crc32 per array, checked on every read"
        if store.checksummed
        else f"none (format version {store.version} store, written before checksums; read unchecked)"
    )
    if args.json:
        print(json.dumps({"path": str(store.path), "num_scenarios": len(store), "format_version": store.version,
                          "checksums": store.checksummed, "verified": bool(args.verify), "scenarios": summaries}))
        return 0
    print(f"{store.path}: {len(store)} scenarios")
    verified = "intact" if store.checksummed else "decodes and validates (no checksums to compare)"
    suffix = f"; verified: {verified}" if args.verify else ""
    print(f"format version {store.version}; checksums: {checksums}{suffix}")
    sources: dict[str, int] = {}
    for s in summaries:
        sources[s["source"]] = sources.get(s["source"], 0) + 1
    print("sources: " + ", ".join(f"{k} {v}" for k, v in sorted(sources.items())))
    if summaries:
        tracks = [s["num_tracks"] for s in summaries]
        print(f"tracks per scenario: min {min(tracks)}, mean {sum(tracks) / len(tracks):.1f}, max {max(tracks)}")
        print(f"steps: {sorted({s['num_steps'] for s in summaries})}, dt: {sorted({s['dt'] for s in summaries})}")
    return 0


def run_repair(args: argparse.Namespace) -> int:
    from mpp_env.data.store import StoreError, rebuild_manifest

    try:
        report = rebuild_manifest(args.store)
    except StoreError as e:
        print(f"mpp data repair: {e}", file=sys.stderr)
        return 2
    for name, problem in report.set_aside:
        print(f"mpp data repair: set aside {report.path / name}: {problem}", file=sys.stderr)
    if report.duplicate_ids:
        print(f"mpp data repair: {len(report.duplicate_ids)} scenario ids are in more than one shard, e.g. "
              f"{report.duplicate_ids[0]!r}", file=sys.stderr)
    print(f"mpp data repair: {report.path}: manifest rebuilt: {len(report.kept)} shards, {report.num_scenarios} "
          f"scenarios; {len(report.set_aside)} damaged shards set aside")
    return 1 if report.set_aside else 0


def run_generate(args: argparse.Namespace) -> int:
    from mpp_env.data.store import StoreError
    from mpp_env.data.synthetic import generate_dataset

    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    try:
        store = generate_dataset(
            num_scenes=args.scenes, out=args.out, seed=args.seed, kinds=kinds, workers=args.workers, codec=args.codec
        )
    except (StoreError, ValueError) as e:
        print(f"mpp data generate: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a full disk names no file: name the store (the `mpp` handler prints one line)
        if e.filename is None and e.strerror:
            raise OSError(e.errno, e.strerror, args.out) from e
        raise
    print(f"mpp data generate: {len(store)} scenarios in {store.path}")
    return 0


def run_convert(args: argparse.Namespace) -> int:
    from mpp_env.data.convert import convert

    given = {
        "map": args.map_path,
        "history_steps": args.history_steps,
        "future_steps": args.future_steps,
        "stride": args.stride,
    }
    options = {k: v for k, v in given.items() if v is not None}
    # Bad input (no unit of the format, an output that is not a store, a full disk) raises: `mpp` prints one
    # line naming the path and exits 2.
    result = convert(
        args.format,
        args.inputs,
        args.out,
        workers=args.workers,
        strict=args.strict,
        progress=not args.no_progress,
        codec=args.codec,
        **options,
    )
    status = "stopped at the first failure" if result.stopped_early else "done"
    print(
        f"mpp data convert: {status}: {result.converted} scenarios written, {result.skipped} already stored, "
        f"{result.units_read} of {result.units} units read ({result.units_skipped} already converted), "
        f"{len(result.errors)} failures in {result.seconds:.1f} s -> {result.out}"
    )
    return result.exit_code
