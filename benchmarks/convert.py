"""Conversion throughput of `mpp data convert`: scenarios per second per worker, by format.

Replicates the real sample files (../shared/data/real) into a temporary folder with unique scenario
ids (WOMD: TFRecords of the sample record re-serialized with new ids; GPUDrive: JSON copies with new
ids; ScenarioNet, when its reader exists: file copies), then converts them into a fresh store with
0 workers (everything in one process: the per-core figure), 1 and 2 worker processes (the main
process validates and writes). Times include worker start-up. Run:
    python benchmarks/convert.py [--womd 200] [--gpudrive 100] [--scenarionet 60] [--workers 0,1,2]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from mpp_env.data.convert import convert  # noqa: E402
from mpp_env.data.formats.tfrecord import iter_records, write_records  # noqa: E402
from mpp_env.data.formats.womd_schema import scenario_class  # noqa: E402

REAL = REPO.parent / "shared" / "data" / "real"


def replicate_womd(folder: Path, copies: int, files: int = 4) -> None:
    """`copies` scenarios in `files` TFRecords: the sample record with ids sample-0, sample-1, ..."""
    folder.mkdir(parents=True)
    ((_, data),) = iter_records(REAL / "womd" / "motion_data_one_scenario.tfrecord")
    msg = scenario_class("full")()
    msg.ParseFromString(data)
    records = []
    for i in range(copies):
        msg.scenario_id = f"{msg.scenario_id.split('-')[0]}-{i:06d}"
        records.append(msg.SerializeToString())
    for k in range(files):
        write_records(folder / f"bench.tfrecord-{k:05d}-of-{files:05d}", records[k::files])


def replicate_gpudrive(folder: Path, copies: int) -> None:
    folder.mkdir(parents=True)
    scenes = [json.loads(p.read_text()) for p in sorted((REAL / "gpudrive").glob("*.json"))]
    for i in range(copies):
        scene = dict(scenes[i % len(scenes)])
        scene["scenario_id"] = f"{scene['scenario_id']}-{i:06d}"
        (folder / f"scene_{i:06d}.json").write_text(json.dumps(scene))


def replicate_files(folder: Path, source: Path, pattern: str, copies: int) -> None:
    folder.mkdir(parents=True)
    files = sorted(source.glob(pattern))
    for i in range(copies):
        src = files[i % len(files)]
        shutil.copy(src, folder / f"{src.stem}_{i:06d}{src.suffix}")


def _cpu_seconds() -> float:
    """CPU time of this process plus its finished children (the worker processes)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def measure(fmt: str, folder: Path, out: Path, workers: int) -> tuple[int, float, float]:
    """(scenarios processed, wall seconds, CPU seconds of all processes) of one conversion."""
    shutil.rmtree(out, ignore_errors=True)
    cpu = _cpu_seconds()
    result = convert(fmt, [folder], out, workers=workers, progress=False)
    cpu = _cpu_seconds() - cpu
    if result.errors:
        print(f"  {fmt}: {len(result.errors)} errors, first: {result.errors[0]}", file=sys.stderr)
    return result.converted + result.skipped, result.seconds, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--womd", type=int, default=200, help="WOMD scenarios")
    parser.add_argument("--gpudrive", type=int, default=100, help="GPUDrive scenes")
    parser.add_argument("--scenarionet", type=int, default=60, help="ScenarioNet scenes (if the reader exists)")
    parser.add_argument("--workers", default="0,1,2", help="worker counts to measure")
    args = parser.parse_args()
    worker_counts = [int(w) for w in args.workers.split(",")]
    rows = []
    with tempfile.TemporaryDirectory(prefix="mpp-bench-convert-") as tmp:
        root = Path(tmp)
        inputs = {}
        if args.womd:
            replicate_womd(root / "womd", args.womd)
            inputs["womd"] = root / "womd"
        if args.gpudrive:
            replicate_gpudrive(root / "gpudrive", args.gpudrive)
            inputs["gpudrive"] = root / "gpudrive"
        if args.scenarionet and (REPO / "mpp_env" / "data" / "formats" / "scenarionet.py").exists():
            replicate_files(root / "scenarionet", REAL / "scenarionet", "*.pkl", args.scenarionet)
            inputs["scenarionet"] = root / "scenarionet"
        for fmt, folder in inputs.items():
            for workers in worker_counts:
                n, seconds, cpu = measure(fmt, folder, root / f"store-{fmt}-{workers}", workers)
                rows.append((fmt, workers, n, seconds, n / seconds, n / seconds / max(workers, 1), n / cpu))
    print(f"load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(
        f"{'format':<12} {'workers':>10} {'scenarios':>9} {'wall s':>7} {'scen/s':>7} "
        f"{'scen/s/worker':>13} {'scen/CPU-s':>10}"
    )
    for fmt, workers, n, seconds, rate, per, per_cpu in rows:
        label = "0 (inline)" if workers == 0 else str(workers)
        print(f"{fmt:<12} {label:>10} {n:>9} {seconds:>7.2f} {rate:>7.1f} {per:>13.1f} {per_cpu:>10.1f}")
    print(
        "workers 0: one process reads, validates and writes; workers N: N reader processes plus the writing\n"
        "main process; wall times include start-up. scen/CPU-s: scenarios per CPU-second of all processes\n"
        "(parse + arrays + validate + write, start-up included): the per-core figure, robust to a shared machine."
    )
    if "scenarionet" in inputs:
        print("scenarionet copies share their scenario ids: copies after the first are read, validated, not written")


if __name__ == "__main__":
    main()
