"""ScenarioStore: exact round trips, lazy open, atomic shards, resume after a killed writer, clear errors."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from pathlib import Path

import numpy as np
import pytest

from mpp_env.data import ScenarioStore, ScenarioStoreWriter, StoreError, write_store
from mpp_env.data.random_scenario import random_scenario


def small(seed: int):
    return random_scenario(seed, num_tracks=6, num_steps=15, num_map_points=200, num_polylines=12, num_signals=2)


@pytest.mark.parametrize("codec", ["raw", "zlib"])
def test_round_trip_is_exact(tmp_path: Path, codec: str) -> None:
    scenarios = [small(i) for i in range(7)]
    store = write_store(tmp_path / "s", scenarios, shard_size=3, codec=codec)
    assert len(store) == 7
    assert store.ids == [s.scenario_id for s in scenarios]
    for original, loaded in zip(scenarios, store):
        assert loaded.equals(original)
        for name, arr in original.arrays().items():
            assert getattr(loaded, name).dtype == arr.dtype, name
    assert store[-1].equals(scenarios[-1])
    assert store.get("random-4").equals(scenarios[4])
    assert len(list((tmp_path / "s").glob("shard-*.mpps"))) == 3


def test_equals_detects_a_changed_value(tmp_path: Path) -> None:
    sc = small(0)
    loaded = write_store(tmp_path / "s", [sc])[0]
    xy = np.array(sc.xy, copy=True)
    xy[0, 0, 0] += 1e-3
    assert not loaded.equals(sc.replace(xy=xy))
    assert not loaded.equals(sc.replace(metadata={"kind": "other"}))


def test_loaded_arrays_are_read_only_views(tmp_path: Path) -> None:
    store = write_store(tmp_path / "s", [small(0)])
    with pytest.raises(ValueError):
        store[0].xy[0, 0, 0] = 1.0


def test_open_reads_only_the_manifest(tmp_path: Path) -> None:
    write_store(tmp_path / "s", [small(i) for i in range(4)], shard_size=2)
    # Break a shard: opening must still work (nothing is read), access must name the shard.
    shard = tmp_path / "s" / "shard-00001.mpps"
    shard.write_bytes(shard.read_bytes()[:100])
    store = ScenarioStore(tmp_path / "s")
    assert len(store) == 4
    assert store[0].scenario_id == "random-0"
    with pytest.raises(StoreError, match=r"shard-00001\.mpps.*(truncated|manifest says)"):
        store[2]


def test_index_errors(tmp_path: Path) -> None:
    store = write_store(tmp_path / "s", [small(0)])
    with pytest.raises(IndexError, match="out of range"):
        store[1]
    with pytest.raises(KeyError, match="no scenario 'nope'"):
        store.get("nope")


def test_missing_foreign_and_wrong_version_stores_are_named(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match=f"{tmp_path / 'missing'}: no such store folder"):
        ScenarioStore(tmp_path / "missing")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("hello")
    with pytest.raises(StoreError, match="not a ScenarioStore"):
        ScenarioStore(foreign)
    with pytest.raises(StoreError, match="exists and is not a ScenarioStore"):
        ScenarioStoreWriter(foreign)
    write_store(tmp_path / "old", [small(0)])
    meta = json.loads((tmp_path / "old" / "store.json").read_text())
    (tmp_path / "old" / "store.json").write_text(json.dumps({**meta, "version": 99}))
    with pytest.raises(StoreError, match="store version 99"):
        ScenarioStore(tmp_path / "old")


def test_writer_validates_before_writing(tmp_path: Path) -> None:
    sc = small(0)
    xy = np.array(sc.xy, copy=True)
    xy[1, 2, 0] = np.nan
    with ScenarioStoreWriter(tmp_path / "s") as writer:
        with pytest.raises(ValueError, match="non-finite"):
            writer.add(sc.replace(xy=xy))
        assert writer.add(small(1))
    assert ScenarioStore(tmp_path / "s").ids == ["random-1"]


def test_rerun_skips_existing_ids(tmp_path: Path) -> None:
    write_store(tmp_path / "s", [small(i) for i in range(3)])
    with ScenarioStoreWriter(tmp_path / "s") as writer:
        added = [writer.add(small(i)) for i in range(5)]
    assert added == [False, False, False, True, True]
    assert ScenarioStore(tmp_path / "s").ids == [f"random-{i}" for i in range(5)]


def _slow_writer(path: str, count: int) -> None:
    with ScenarioStoreWriter(path, shard_size=2) as writer:
        for i in range(count):
            writer.add(small(i))
            time.sleep(0.05)


def test_killed_writer_leaves_readable_store_and_rerun_completes(tmp_path: Path) -> None:
    path = tmp_path / "s"
    proc = mp.get_context("spawn").Process(target=_slow_writer, args=(str(path), 1000))
    proc.start()
    deadline = time.time() + 60
    while time.time() < deadline and len(list(path.glob("shard-*.mpps"))) < 3:
        time.sleep(0.02)
    os.kill(proc.pid, 9)
    proc.join()
    partial = ScenarioStore(path)  # the kill may land between a shard's rename and the manifest update
    assert 4 <= len(partial) < 1000
    for sc in partial:
        assert sc.equals(small(int(sc.scenario_id.split("-")[1])))
    # A leftover temporary shard (the kill may land mid-write) must not break the re-run.
    (path / "shard-00099.mpps.tmp").write_bytes(b"partial")
    with ScenarioStoreWriter(path, shard_size=2) as writer:
        writer.extend(small(i) for i in range(12))
    done = ScenarioStore(path)
    assert sorted(done.ids, key=lambda s: int(s.split("-")[1])) == [f"random-{i}" for i in range(12)]
    assert not list(path.glob("*.tmp"))


def test_finished_shard_missing_from_manifest_is_adopted(tmp_path: Path) -> None:
    path = tmp_path / "s"
    write_store(path, [small(i) for i in range(4)], shard_size=2)
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["shards"] = manifest["shards"][:1]  # as if killed between rename and manifest update
    (path / "manifest.json").write_text(json.dumps(manifest))
    assert len(ScenarioStore(path)) == 2
    with ScenarioStoreWriter(path) as writer:
        assert writer.num_scenarios == 4
    assert len(ScenarioStore(path)) == 4
