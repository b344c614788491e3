"""Random-access speed and size of the ScenarioStore against other layouts, on WOMD-sized scenarios.

Prints, for each layout, the median and p95 time of `store[i]` at random i (cold first touch of
each scenario, then warm) and the bytes per scenario; then the cost of checksum verification (the
raw store read with and without crc32 checks, in alternating rounds in this one process); then the
time to open a 100,000-scenario store. The store's raw memory-mapped layout is the one the package
uses; zlib is what the embedded dataset uses to stay small.

    python benchmarks/store.py [--scenarios 200] [--reads 2000] [--rounds 10]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np
import pyarrow as pa

from mpp_env.data import ScenarioStore, write_store
from mpp_env.data.random_scenario import random_scenario
from mpp_env.data.scenario import ARRAY_FIELDS, Scenario
from mpp_env.data.store import FORMAT_VERSION


def folder_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def time_reads(get, n: int, reads: int, seed: int = 0) -> np.ndarray:
    order = np.random.default_rng(seed).integers(0, n, reads)
    times = np.empty(reads)
    for k, i in enumerate(order):
        t0 = time.perf_counter()
        sc = get(int(i))
        _ = sc.xy[0, 0, 0] + sc.points[-1, 0]  # touch the data, as a consumer would
        times[k] = time.perf_counter() - t0
    return times


# ---- alternative layouts, for the comparison only --------------------------------------------
def write_npz(path: Path, scenarios: list[Scenario]) -> None:
    path.mkdir()
    for i, sc in enumerate(scenarios):
        np.savez(path / f"{i:06d}.npz", **sc.arrays())


def read_npz(path: Path, i: int, template: Scenario) -> Scenario:
    with np.load(path / f"{i:06d}.npz") as z:
        return template.replace(**{k: z[k] for k in ARRAY_FIELDS})


def write_arrow(path: Path, scenarios: list[Scenario]) -> None:
    """One Arrow IPC file, one record batch a scenario, each array a flat binary column."""
    schema = pa.schema([(k, pa.binary()) for k in ARRAY_FIELDS])
    with pa.OSFile(str(path), "wb") as sink, pa.ipc.new_file(sink, schema) as writer:
        for sc in scenarios:
            cols = [pa.array([np.ascontiguousarray(a).tobytes()], pa.binary()) for a in sc.arrays().values()]
            writer.write_batch(pa.record_batch(cols, schema=schema))


def read_arrow(reader: pa.ipc.RecordBatchFileReader, i: int, template: Scenario) -> Scenario:
    batch = reader.get_batch(i)
    fields = {}
    for k, (dtype, _) in ARRAY_FIELDS.items():
        buf = batch.column(k).buffers()[2]
        shape = getattr(template, k).shape
        fields[k] = np.frombuffer(buf, dtype=dtype, count=int(np.prod(shape))).reshape(shape)
    return template.replace(**fields)


def open_time_100k(tmp: Path) -> tuple[float, float]:
    """Open a 100,000-scenario store (1,000 shards of 100, hard-linked copies of one shard)."""
    tiny = [random_scenario(i, 4, 91, 100, 4, 1, scenario_id=f"t{i}") for i in range(100)]
    root = tmp / "big"
    write_store(root, tiny, shard_size=100)
    first = json.loads((root / "manifest.json").read_text())["shards"][0]
    shards = []
    for k in range(1000):
        name = f"shard-{k:05d}.mpps"
        if k:
            os.link(root / first["file"], root / name)
        shards.append({"file": name, "bytes": first["bytes"], "ids": first["ids"]})  # a shard's ids are checked
    (root / "manifest.json").write_text(json.dumps({"version": FORMAT_VERSION, "shards": shards}))
    t0 = time.perf_counter()
    store = ScenarioStore(root)
    opened = time.perf_counter() - t0
    t0 = time.perf_counter()
    store[73_456]
    first_read = time.perf_counter() - t0
    assert len(store) == 100_000
    return opened, first_read


def verification_cost(path: Path, reads: int, rounds: int) -> dict[bool, np.ndarray]:
    """Read times of `store[i]` with and without crc32 checks, alternating rounds (and which goes first)."""
    stores = {True: ScenarioStore(path, verify=True), False: ScenarioStore(path, verify=False)}
    times: dict[bool, list[np.ndarray]] = {True: [], False: []}
    for r in range(rounds):
        for verify in ((True, False) if r % 2 == 0 else (False, True)):
            store = stores[verify]
            times[verify].append(time_reads(store.__getitem__, len(store), reads // rounds, seed=1000 + r))
    return {verify: np.concatenate(t) for verify, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", type=int, default=200)
    parser.add_argument("--reads", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=10, help="alternating rounds of the verification comparison")
    args = parser.parse_args()
    scenarios = [random_scenario(i) for i in range(args.scenarios)]
    sc0 = scenarios[0]
    print(
        f"scenario size: {sc0.num_tracks} tracks x {sc0.num_steps} steps, {sc0.num_map_points} map points, "
        f"{sc0.num_polylines} polylines; {args.scenarios} scenarios, {args.reads} random reads"
    )
    tmp = Path(tempfile.mkdtemp(prefix="mpp-store-bench-"))
    rows = []
    try:
        for codec in ("raw", "zlib"):
            path = tmp / f"store-{codec}"
            t0 = time.perf_counter()
            write_store(path, scenarios, shard_size=64, codec=codec)
            write_s = time.perf_counter() - t0
            store = ScenarioStore(path)
            times = time_reads(store.__getitem__, len(store), args.reads)
            rows.append((f"ScenarioStore ({codec}, crc32-checked)", times, folder_bytes(path), write_s))
        npz_path = tmp / "npz"
        t0 = time.perf_counter()
        write_npz(npz_path, scenarios)
        write_s = time.perf_counter() - t0
        rows.append(("npz file per scenario", time_reads(lambda i: read_npz(npz_path, i, sc0), len(scenarios),
                                                         args.reads), folder_bytes(npz_path), write_s))
        arrow_path = tmp / "scenarios.arrow"
        t0 = time.perf_counter()
        write_arrow(arrow_path, scenarios)
        write_s = time.perf_counter() - t0
        reader = pa.ipc.open_file(pa.memory_map(str(arrow_path)))
        rows.append(("Arrow IPC (memory-mapped)", time_reads(lambda i: read_arrow(reader, i, sc0), len(scenarios),
                                                             args.reads), arrow_path.stat().st_size, write_s))
        print("\n| layout | median store[i] (ms) | p95 (ms) | bytes per scenario | write (scenarios/s) |")
        print("|---|---|---|---|---|")
        for name, times, nbytes, write_s in rows:
            print(
                f"| {name} | {np.median(times) * 1e3:.3f} | {np.percentile(times, 95) * 1e3:.3f} | "
                f"{nbytes / len(scenarios):,.0f} | {len(scenarios) / write_s:,.0f} |"
            )
        cost = verification_cost(tmp / "store-raw", args.reads, args.rounds)
        print(f"\nchecksum verification, raw codec, {args.rounds} alternating rounds, {args.reads} reads in all:")
        print("| reads | median store[i] (ms) | p95 (ms) |")
        print("|---|---|---|")
        for verify, label in ((True, "crc32 of every array checked (default)"), (False, "unchecked (verify=False)")):
            print(f"| {label} | {np.median(cost[verify]) * 1e3:.3f} | {np.percentile(cost[verify], 95) * 1e3:.3f} |")
        blobs = [np.ascontiguousarray(a).tobytes() for a in sc0.arrays().values()]
        t0 = time.perf_counter()
        for _ in range(100):
            for blob in blobs:
                zlib.crc32(blob)
        crc_ms = (time.perf_counter() - t0) * 10
        print(f"median cost of verification: {(np.median(cost[True]) - np.median(cost[False])) * 1e3:.3f} ms; "
              f"crc32 of one scenario's {sum(map(len, blobs)):,} bytes: {crc_ms:.3f} ms")
        opened, first_read = open_time_100k(tmp)
        print(f"\nopen a 100,000-scenario store: {opened * 1e3:.1f} ms; "
              f"first read of a shard: {first_read * 1e3:.2f} ms")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
