"""Store integrity: one writer at a time (real processes), ids that cannot point at another scenario's
bytes, checksums catching a flipped byte anywhere in a shard, a missing manifest as an error with a
repair, manifest entries confined to the store, and version-1 stores still readable."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from mpp_env.cli import main
from mpp_env.data.random_scenario import random_scenario
from mpp_env.data.scenario import Scenario
from mpp_env.data.store import (
    LOCK_FILE,
    ScenarioStore,
    ScenarioStoreWriter,
    StoreCorruptError,
    StoreError,
    StoreLockedError,
    encode_shard,
    rebuild_manifest,
    verify_store,
    write_store,
)


def small(seed: int, scenario_id: str | None = None) -> Scenario:
    return random_scenario(seed, num_tracks=6, num_steps=15, num_map_points=200, num_polylines=12, num_signals=2,
                           scenario_id=scenario_id)


def flipped(path: Path, position: int) -> bytes:
    """Replace the shard at `path` with one byte inverted at `position`; return the original bytes."""
    original = path.read_bytes()
    data = bytearray(original)
    data[position] ^= 0xFF
    path.write_bytes(bytes(data))
    return original


# ---- one writer at a time, across real processes ---------------------------------------------------
WRITER = """
import sys, time
from pathlib import Path
from mpp_env.data.random_scenario import random_scenario
from mpp_env.data.store import ScenarioStoreWriter, StoreLockedError
path, prefix, count, hold = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
try:
    with ScenarioStoreWriter(path, shard_size=4) as writer:
        Path(path, f"ready-{prefix}").write_text("")
        for i in range(count):
            writer.add(random_scenario(i, num_tracks=6, num_steps=15, num_map_points=200, num_polylines=12,
                                       num_signals=2, scenario_id=f"{prefix}{i:04d}"))
            time.sleep(0.02)
        time.sleep(hold)
except StoreLockedError as e:
    print(e, file=sys.stderr)
    sys.exit(2)
"""


def start_writer(path: Path, prefix: str, count: int, hold: float = 0.0) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-c", WRITER, str(path), prefix, str(count), str(hold)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(path: Path, timeout: float = 60.0) -> None:
    deadline = time.time() + timeout
    while not path.exists():
        assert time.time() < deadline, f"{path} never appeared"
        time.sleep(0.02)


def test_two_processes_writing_one_store_never_mix_scenarios(tmp_path: Path) -> None:
    path = tmp_path / "s"
    ScenarioStoreWriter(path).close()  # the folder exists as a store, as when both runs resume it
    a, b = start_writer(path, "copyA", 40), start_writer(path, "copyB", 40)
    results = [(p.wait(timeout=120), p.communicate()[1]) for p in (a, b)]
    codes = sorted(rc for rc, _ in results)
    assert codes in ([0, 0], [0, 2]), results  # both in turn, or the second refused while the first wrote
    for rc, err in results:
        if rc == 2:
            assert f"{path}: another writer (pid " in err and "holds this store" in err
    store = ScenarioStore(path)
    assert len(store) == 40 * codes.count(0) == len(set(store.ids))
    for sid in store.ids:
        sc = store.get(sid)
        assert sc.scenario_id == sid
        assert sc.equals(small(int(sid[5:]), sid))
    assert verify_store(path) == []
    assert not (path / LOCK_FILE).exists()


def test_second_writer_is_refused_naming_folder_and_pid_and_a_killed_holder_does_not_block(tmp_path: Path) -> None:
    path = tmp_path / "s"
    holder = start_writer(path, "first", 2, hold=120)
    wait_for(path / "ready-first")
    second = start_writer(path, "second", 2)
    assert second.wait(timeout=60) == 2
    err = second.communicate()[1]
    assert f"{path}: another writer (pid {holder.pid}) holds this store" in err
    assert len(err.strip().splitlines()) == 1
    with pytest.raises(StoreLockedError, match=f"pid {holder.pid}") as caught:
        ScenarioStoreWriter(path)
    assert isinstance(caught.value, StoreError) and caught.value.pid == holder.pid
    holder.send_signal(signal.SIGKILL)
    holder.wait(timeout=30)
    assert (path / LOCK_FILE).exists()  # stale: the file stays, the kernel dropped the lock
    third = start_writer(path, "third", 2)
    assert third.wait(timeout=60) == 0, third.communicate()[1]
    assert {"third0000", "third0001"} <= set(ScenarioStore(path).ids)


FORKING_WRITER = """
import os, sys, time
from pathlib import Path
from mpp_env.data.store import ScenarioStoreWriter
writer = ScenarioStoreWriter(sys.argv[1])
child = os.fork()
if child == 0:
    time.sleep(60)
    os._exit(0)
Path(sys.argv[1], "child").write_text(str(child))
time.sleep(60)
"""


def test_a_forked_child_does_not_keep_the_lock_after_its_parent_is_killed(tmp_path: Path) -> None:
    path = tmp_path / "s"
    parent = subprocess.Popen([sys.executable, "-c", FORKING_WRITER, str(path)])
    wait_for(path / "child")
    child = int((path / "child").read_text())
    try:
        with pytest.raises(StoreLockedError):
            ScenarioStoreWriter(path)
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)
        os.kill(child, 0)  # still alive
        ScenarioStoreWriter(path).close()
    finally:
        os.kill(child, signal.SIGKILL)


def test_writer_lock_in_one_process_and_released_on_close(tmp_path: Path) -> None:
    path = tmp_path / "s"
    writer = ScenarioStoreWriter(path)
    assert (path / LOCK_FILE).read_text().strip() == str(os.getpid())
    with pytest.raises(StoreLockedError, match=f"{path}: another writer \\(pid {os.getpid()}\\)"):
        ScenarioStoreWriter(path)
    writer.add(small(0))
    writer.close()
    assert not (path / LOCK_FILE).exists()
    assert ScenarioStore(path).ids == ["random-0"]
    with ScenarioStoreWriter(path) as again:
        assert "random-0" in again


def test_a_manifest_describing_another_writers_shard_is_an_error(tmp_path: Path) -> None:
    """The issue's mix-up: two writers each wrote shard-00000; the manifest is one's, the bytes the other's."""
    base = small(0)
    write_store(tmp_path / "a", [base.replace(scenario_id=f"copy{i:04d}") for i in range(100, 104)])
    write_store(tmp_path / "b", [base.replace(scenario_id=f"copy{i:04d}") for i in range(4)])
    shard = tmp_path / "a" / "shard-00000.mpps"
    shard.write_bytes((tmp_path / "b" / "shard-00000.mpps").read_bytes())  # same size, other ids
    store = ScenarioStore(tmp_path / "a")
    with pytest.raises(StoreCorruptError, match=r"shard-00000\.mpps: .*'copy0000' where the manifest lists 'copy0100'"):
        store.get("copy0100")
    report = rebuild_manifest(tmp_path / "a")
    assert report.kept == ["shard-00000.mpps"] and not report.set_aside
    repaired = ScenarioStore(tmp_path / "a")
    assert repaired.ids == [f"copy{i:04d}" for i in range(4)]
    assert repaired.get("copy0002").scenario_id == "copy0002"


# ---- checksums -------------------------------------------------------------------------------------
def shard_layout(path: Path) -> tuple[list[tuple[str, str, int, int]], int, int]:
    """(scenario id, array, offset, length) of every non-empty blob, the footer's offset and the trailer's."""
    data = path.read_bytes()
    offset, length = np.frombuffer(data[-32:-16], "<u8")
    footer = json.loads(data[offset : offset + length])
    blobs = [
        (e["scalars"]["scenario_id"], name, spec[0], spec[1])
        for e in footer["scenarios"]
        for name, spec in e["arrays"].items()
        if spec[1]
    ]
    return blobs, int(offset), len(data) - 32


@pytest.mark.parametrize("codec", ["raw", "zlib"])
def test_a_flipped_byte_in_any_blob_is_caught_naming_shard_scenario_and_array(tmp_path: Path, codec: str) -> None:
    path = tmp_path / "s"
    scenarios = [small(0), small(1)]
    write_store(path, scenarios, codec=codec)
    shard = path / "shard-00000.mpps"
    blobs, _, _ = shard_layout(shard)
    kinds = {name for _, name, _, _ in blobs}
    assert len(kinds) >= 20  # every array kind the scenario has (objects_of_interest may be empty)
    for sid, name, offset, length in blobs:
        for position in {offset, offset + length // 2, offset + length - 1}:
            original = flipped(shard, position)
            try:
                k = [s.scenario_id for s in scenarios].index(sid)
                with pytest.raises(StoreCorruptError, match=rf"shard-00000\.mpps: scenario '{sid}' array '{name}'"):
                    ScenarioStore(path)[k]
                ScenarioStore(path)[1 - k]  # the other scenario of the shard still reads
            finally:
                shard.write_bytes(original)
    assert all(a.equals(b) for a, b in zip(ScenarioStore(path), scenarios))


def test_a_flipped_byte_in_header_footer_or_trailer_is_caught_naming_the_shard(tmp_path: Path) -> None:
    path = tmp_path / "s"
    write_store(path, [small(0), small(1)])
    shard = path / "shard-00000.mpps"
    _, footer_start, trailer_start = shard_layout(shard)
    size = shard.stat().st_size
    footer_positions = np.linspace(footer_start, trailer_start - 1, 40).astype(int)
    for position in [*range(8), *footer_positions, *range(trailer_start, size)]:
        original = flipped(shard, int(position))
        try:
            with pytest.raises(StoreCorruptError, match=r"shard-00000\.mpps: .*(header|footer|trailer)"):
                ScenarioStore(path)[0]
        finally:
            shard.write_bytes(original)


def test_info_fails_on_a_corrupt_shard_and_verify_names_shard_scenario_array(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "s"
    write_store(path, [small(0), small(1), small(2)], shard_size=2)
    assert main(["data", "info", str(path), "--verify"]) == 0
    assert "checksums: crc32 per array" in capsys.readouterr().out
    shard = path / "shard-00001.mpps"
    (_, _, offset, length), = [b for b in shard_layout(shard)[0] if b[:2] == ("random-2", "points")]
    flipped(shard, offset + length // 3)
    assert main(["data", "info", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "shard-00001.mpps: scenario 'random-2' array 'points': fails its checksum" in err[0]
    assert main(["data", "info", str(path), "--verify"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2
    assert f"{shard}: scenario 'random-2' array 'points': fails its checksum" in err[0]
    assert "1 problems found" in err[1]


def test_verify_catches_non_zero_padding_and_unlisted_shards(tmp_path: Path) -> None:
    path = tmp_path / "s"
    write_store(path, [small(0)])
    shard = path / "shard-00000.mpps"
    blobs, _, _ = shard_layout(shard)
    gap = next(blobs[k][2] + blobs[k][3] for k in range(len(blobs) - 1) if blobs[k][2] + blobs[k][3] < blobs[k + 1][2])
    flipped(shard, gap)
    assert ScenarioStore(path)[0].equals(small(0))  # reads are unaffected: no data changed
    problems = verify_store(path)
    assert len(problems) == 1 and f"{shard}: non-zero padding" in problems[0]
    flipped(shard, gap)
    (path / "shard-00007.mpps").write_bytes(shard.read_bytes())
    assert [p for p in verify_store(path) if "shard-00007.mpps: a shard the manifest does not list" in p]


def test_unverified_reads_skip_checksums(tmp_path: Path) -> None:
    path = tmp_path / "s"
    write_store(path, [small(0)])
    shard = path / "shard-00000.mpps"
    (_, _, offset, _), = [b for b in shard_layout(shard)[0] if b[1] == "xy"]
    flipped(shard, offset)
    assert not ScenarioStore(path, verify=False)[0].equals(small(0))
    with pytest.raises(StoreCorruptError):
        ScenarioStore(path)[0]


# ---- missing manifest, repair, confinement ---------------------------------------------------------
def test_missing_manifest_is_an_error_and_repair_rebuilds_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "s"
    scenarios = [small(i) for i in range(5)]
    write_store(path, scenarios, shard_size=2)
    (path / "manifest.json").unlink()
    with pytest.raises(StoreError, match=r"manifest\.json: missing .*mpp data repair"):
        ScenarioStore(path)
    assert main(["data", "info", str(path)]) == 2
    assert "manifest.json: missing" in capsys.readouterr().err
    assert main(["data", "repair", str(path)]) == 0
    assert "3 shards, 5 scenarios; 0 damaged" in capsys.readouterr().out
    assert [sc.scenario_id for sc in ScenarioStore(path)] == [s.scenario_id for s in scenarios]
    assert all(a.equals(b) for a, b in zip(ScenarioStore(path), scenarios))

    # A damaged shard is set aside (renamed, never adopted), the intact ones listed.
    shard = path / "shard-00001.mpps"
    (_, _, offset, _), = [b for b in shard_layout(shard)[0] if b[1] == "heading"][:1]
    flipped(shard, offset)
    (path / "manifest.json").unlink()
    assert main(["data", "repair", str(path)]) == 1
    captured = capsys.readouterr()
    assert "set aside" in captured.err and "shard-00001.mpps.damaged" in captured.err
    assert "2 shards, 3 scenarios; 1 damaged" in captured.out
    assert (path / "shard-00001.mpps.damaged").exists() and not shard.exists()
    assert ScenarioStore(path).ids == ["random-0", "random-1", "random-4"]
    assert verify_store(path) == []
    with ScenarioStoreWriter(path, shard_size=2) as writer:  # a re-run rewrites what was set aside
        assert writer.extend(scenarios) == 2
    assert sorted(ScenarioStore(path).ids) == sorted(s.scenario_id for s in scenarios)


@pytest.mark.parametrize("entry", ["../../x/shard-00000.mpps", "/etc/passwd", "../x/shard-00000.mpps", "sub/shard"])
def test_manifest_entries_must_stay_inside_the_store(tmp_path: Path, entry: str) -> None:
    path = tmp_path / "a" / "b" / "s"
    write_store(path, [small(0)])
    outside = tmp_path / "a" / "x"
    outside.mkdir()
    (outside / "shard-00000.mpps").write_bytes((path / "shard-00000.mpps").read_bytes())
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["shards"][0]["file"] = entry
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(StoreError, match=rf"manifest\.json: shard entry 0 names '{entry}', not a shard file inside"):
        ScenarioStore(path)


def test_a_malformed_manifest_is_a_store_error(tmp_path: Path) -> None:
    path = tmp_path / "s"
    write_store(path, [small(0)])
    for bad in ("{", '{"shards": 3}', '{"shards": [{"file": "shard-00000.mpps", "ids": [1]}]}'):
        (path / "manifest.json").write_text(bad)
        with pytest.raises(StoreError, match=r"manifest\.json"):
            ScenarioStore(path)
        with pytest.raises(StoreError, match=r"manifest\.json"):
            ScenarioStoreWriter(path)


# ---- version 1 ------------------------------------------------------------------------------------
V1_RAW_SHA256 = "339da50c41aa775133ad76247a83d6d45df73465a55331f4bf7093819597004c"  # the f0a0505 writer's bytes


def make_v1_store(path: Path, scenarios: list[Scenario]) -> None:
    path.mkdir()
    data = encode_shard(scenarios, "raw", version=1)
    (path / "shard-00000.mpps").write_bytes(data)
    ids = [s.scenario_id for s in scenarios]
    (path / "manifest.json").write_text(json.dumps({"version": 1, "shards": [
        {"file": "shard-00000.mpps", "bytes": len(data), "ids": ids}]}))
    (path / "store.json").write_text(json.dumps({"format": "mpp-scenario-store", "version": 1}))


def test_version_1_stores_open_unchecked_and_say_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scenarios = [small(i) for i in range(3)]
    assert hashlib.sha256(encode_shard(scenarios, "raw", version=1)).hexdigest() == V1_RAW_SHA256
    path = tmp_path / "old"
    make_v1_store(path, scenarios)
    store = ScenarioStore(path)
    assert store.version == 1 and not store.checksummed
    assert all(a.equals(b) for a, b in zip(store, scenarios))
    assert main(["data", "info", str(path)]) == 0
    assert "checksums: none (format version 1 store" in capsys.readouterr().out
    assert main(["data", "info", str(path), "--verify"]) == 0
    assert "verified: decodes and validates (no checksums to compare)" in capsys.readouterr().out
    assert verify_store(path) == []
    with ScenarioStoreWriter(path) as writer:  # grows in its own format: one store, one version
        writer.add(small(7))
    assert json.loads((path / "store.json").read_text())["version"] == 1
    assert ScenarioStore(path).get("random-7").equals(small(7))
    assert verify_store(path) == []


def test_a_version_1_shard_in_a_version_2_store_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "s"
    write_store(path, [small(0)])
    data = encode_shard([small(0)], "raw", version=1)
    (path / "shard-00000.mpps").write_bytes(data)
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["shards"][0]["bytes"] = len(data)
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(StoreCorruptError, match="shard format version 1 in a version-2 store"):
        ScenarioStore(path)[0]


def test_the_shipped_default_store_is_checksummed_and_intact() -> None:
    store = ScenarioStore("default")
    assert store.checksummed and len(store) == 240
    assert verify_store("default") == []


# ---- a footer that checks out but lies (crafted, with its checksums recomputed) ----------------------
def rewrite_footer(store: Path, edit) -> None:
    """Apply `edit` to the footer of shard-00000 and rewrite the shard with valid crc32s and manifest size."""
    shard = store / "shard-00000.mpps"
    data = shard.read_bytes()
    offset, length = (int(v) for v in np.frombuffer(data[-32:-16], "<u8"))
    footer = json.loads(data[offset : offset + length])
    edit(footer)
    body = json.dumps(footer).encode()
    head = np.array([offset, len(body)], "<u8").tobytes() + np.uint32(zlib.crc32(body)).astype("<u4").tobytes()
    shard.write_bytes(data[:offset] + body + head + np.uint32(zlib.crc32(head)).astype("<u4").tobytes() + b"MPPEND02")
    manifest = json.loads((store / "manifest.json").read_text())
    manifest["shards"][0]["bytes"] = shard.stat().st_size
    (store / "manifest.json").write_text(json.dumps(manifest))


def _set_array(name: str, index: int, value) -> object:
    def edit(footer: dict) -> None:
        footer["scenarios"][0]["arrays"][name][index] = value
    return edit


@pytest.mark.parametrize(
    ("codec", "edit", "message"),
    [
        ("raw", _set_array("xy", 0, 10**9), "array 'xy': blob .* outside the shard's data"),
        ("raw", _set_array("xy", 2, "|O"), "array 'xy': stored as object"),
        ("raw", _set_array("xy", 3, [600, 15, 2]), "array 'xy': .* bytes for shape"),
        ("zlib", _set_array("points", 3, [4000, 3]), "array 'points': inflates to a size other than shape"),
        ("raw", _set_array("xy", 4, "lz4"), "array 'xy': unknown codec"),
        ("raw", lambda f: f["scenarios"][0].pop("scalars"), "shard footer has a scenario entry without an id"),
    ],
)
def test_a_consistent_but_lying_footer_is_a_store_error(tmp_path: Path, codec: str, edit, message: str) -> None:
    path = tmp_path / "s"
    write_store(path, [small(0)], codec=codec)
    rewrite_footer(path, edit)
    with pytest.raises(StoreCorruptError, match=message):
        ScenarioStore(path)[0]
