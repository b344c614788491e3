"""`mpp data convert`: corrupt inputs reported with file, record and reason while the rest converts;
exit statuses 0/1/2; resuming after an interruption converts only what is missing; worker processes."""

from __future__ import annotations

import json
import os
import shutil
import sys
import types
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from mpp_env.cli import main
from mpp_env.data import ScenarioStore
from mpp_env.data.convert import REPORT_FILE, STATE_FILE, convert
from mpp_env.data.formats import RecordError
from mpp_env.data.formats.tfrecord import iter_records, write_records
from mpp_env.data.formats.womd_schema import scenario_class
from mpp_env.data.random_scenario import random_scenario

GPUDRIVE = ("tfrecord-00000-of-01000_4.json", "tfrecord-00000-of-01000_325.json")


def _copy_gpudrive(real_data: Path, folder: Path) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    return [Path(shutil.copy(real_data / "gpudrive" / name, folder / name)) for name in GPUDRIVE]


def _convert_cli(*args: str) -> int:
    return main(["data", "convert", *args, "--no-progress"])


def _report(out: Path) -> dict:
    return json.loads((out / REPORT_FILE).read_text())


def test_cli_all_good_exit_0_and_info(real_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    files = _copy_gpudrive(real_data, tmp_path / "in")
    out = tmp_path / "store"
    assert _convert_cli("--format", "gpudrive", str(tmp_path / "in"), "--out", str(out), "--workers", "0") == 0
    assert len(ScenarioStore(out)) == len(files)
    report = _report(out)
    assert report["errors"] == [] and report["converted"] == 2 and report["exit_code"] == 0
    capsys.readouterr()
    assert main(["data", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["num_scenarios"] == 2 and {s["source"] for s in info["scenarios"]} == {"gpudrive"}


def test_cli_corrupt_json_exit_1_others_convert(real_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    good, other = _copy_gpudrive(real_data, tmp_path / "in")
    scene = json.loads(other.read_text())
    del scene["objects"][0]["valid"]
    other.write_text(json.dumps(scene))
    cut = tmp_path / "in" / "cut.json"
    cut.write_text(good.read_text()[:5000])
    out = tmp_path / "store"
    assert _convert_cli("--format", "gpudrive", str(tmp_path / "in"), "--out", str(out), "--workers", "0") == 1
    err = capsys.readouterr().err
    assert f"{other} record 0: missing key 'objects[0].valid'" in err
    assert f"{cut} record 0: malformed JSON" in err
    assert ScenarioStore(out).ids == [json.loads(good.read_text())["scenario_id"]]
    errors = {e["path"]: e for e in _report(out)["errors"]}
    assert set(errors) == {str(other), str(cut)} and errors[str(other)]["record"] == 0
    assert "objects[0].valid" in errors[str(other)]["reason"]


def _womd_with_garbage(real_data: Path, path: Path) -> Path:
    ((_, record),) = list(iter_records(real_data / "womd" / "motion_data_one_scenario.tfrecord"))
    msg = scenario_class("full")()
    msg.ParseFromString(record)
    records = []
    for sid in ("first", "third"):
        msg.scenario_id = sid
        records.append(msg.SerializeToString())
    return write_records(path, [records[0], b"\x0a\xff\xff\xff\xff\x0f not a scenario", records[1]])


def test_cli_womd_bad_record_exit_1(real_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = _womd_with_garbage(real_data, tmp_path / "mixed.tfrecord")
    truncated = tmp_path / "truncated.tfrecord"
    truncated.write_bytes((real_data / "womd" / "motion_data_one_scenario.tfrecord").read_bytes()[:-100])
    out = tmp_path / "store"
    assert _convert_cli("--format", "womd", str(path), str(truncated), "--out", str(out), "--workers", "0") == 1
    err = capsys.readouterr().err
    assert f"{path} record 1: undecodable Scenario protobuf" in err
    assert f"{truncated} record 0: truncated record" in err
    assert sorted(ScenarioStore(out).ids) == ["first", "third"]
    assert {(e["path"], e["record"]) for e in _report(out)["errors"]} == {(str(path), 1), (str(truncated), 0)}


def test_cli_strict_exit_2_stops_at_first_failure(real_data: Path, tmp_path: Path) -> None:
    good, _ = _copy_gpudrive(real_data, tmp_path / "in")
    bad = tmp_path / "in" / "a_bad.json"  # sorted first: the conversion stops before the good files
    bad.write_text("{")
    out = tmp_path / "store"
    assert (
        _convert_cli("--format", "gpudrive", str(bad), str(good), "--out", str(out), "--strict", "--workers", "0") == 2
    )
    report = _report(out)
    assert report["stopped_early"] and report["exit_code"] == 2 and len(report["errors"]) == 1
    assert len(ScenarioStore(out)) == 0


def test_cli_missing_input_is_a_failure(real_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    good, _ = _copy_gpudrive(real_data, tmp_path / "in")
    out = tmp_path / "store"
    missing = tmp_path / "nope" / "*.json"
    assert _convert_cli("--format", "gpudrive", str(good), str(missing), "--out", str(out), "--workers", "0") == 1
    assert "no input matches" in capsys.readouterr().err and len(ScenarioStore(out)) == 1


def test_cli_passes_reader_options_only_when_given(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    seen: list[dict] = []

    def fake_convert(fmt, inputs, out, **kwargs):
        seen.append(kwargs)
        from mpp_env.data.convert import ConversionResult

        return ConversionResult(out=Path(out), format=fmt)

    monkeypatch.setattr("mpp_env.data.convert.convert", fake_convert)
    args = ["--format", "interaction", str(tmp_path), "--out", str(tmp_path / "o")]
    assert _convert_cli(*args) == 0
    assert _convert_cli(*args, "--map", "x.osm", "--history-steps", "5", "--future-steps", "8", "--stride", "3") == 0
    reader_keys = {"map", "history_steps", "future_steps", "stride"}
    assert not reader_keys & set(seen[0])
    assert {k: seen[1][k] for k in reader_keys} == {"map": "x.osm", "history_steps": 5, "future_steps": 8, "stride": 3}


def test_parallel_workers_match_inline(real_data: Path, tmp_path: Path) -> None:
    _copy_gpudrive(real_data, tmp_path / "in")
    womd_file = _womd_with_garbage(real_data, tmp_path / "in" / "w.tfrecord")
    inline = convert("gpudrive", [tmp_path / "in"], tmp_path / "inline", workers=0, progress=False)
    parallel = convert("gpudrive", [tmp_path / "in"], tmp_path / "parallel", workers=2, progress=False)
    assert inline.exit_code == parallel.exit_code == 0 and parallel.converted == 2
    a, b = ScenarioStore(tmp_path / "inline"), ScenarioStore(tmp_path / "parallel")
    for sid in a.ids:
        assert a.get(sid).equals(b.get(sid))
    result = convert("womd", [womd_file], tmp_path / "womd", workers=2, progress=False)
    assert result.converted == 2 and [(e["record"]) for e in result.errors] == [1] and result.exit_code == 1


# ---- resume, with a reader module made here (the converter takes any module of the reader contract)


def _fake_format(fail_at: str | None = None) -> types.ModuleType:
    """Units are `*.unit` files holding a number n: n small random scenarios `<stem>-<k>`."""
    mod = types.ModuleType("mpp_test_fake_format")
    mod.NAME = "fake"
    mod.reads = []
    mod.options = []

    def discover(path: Path) -> list[Path]:
        return sorted(path.glob("*.unit")) if path.is_dir() else [path]

    def read_unit(unit: Path, **options) -> Iterator:
        mod.reads.append(unit.name)
        mod.options.append(options)
        text = unit.read_text()
        if unit.name == fail_at:
            raise KeyboardInterrupt  # the user pressed Ctrl-C while this unit was read
        if text == "boom":
            raise RuntimeError("reader bug")
        for k in range(int(text)):
            sc = random_scenario(seed=k, num_tracks=4, num_map_points=40, num_polylines=4, num_signals=1)
            if text == "3" and k == 1:
                sc = sc.replace(xy=np.full_like(sc.xy, np.nan))
            elif text == "2" and k == 1:
                yield RecordError(unit, k, "corrupt record")
                continue
            yield sc.replace(scenario_id=f"{unit.stem}-{k}")

    mod.discover = discover
    mod.read_unit = read_unit
    return mod


def _units(folder: Path, counts: dict[str, str]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, text in counts.items():
        (folder / f"{name}.unit").write_text(text)
    return folder


def test_resume_after_interruption_converts_only_what_is_missing(tmp_path: Path) -> None:
    folder = _units(tmp_path / "in", {"a": "4", "b": "5", "c": "6", "d": "4"})
    out = tmp_path / "store"
    with pytest.raises(KeyboardInterrupt):
        convert(_fake_format(fail_at="c.unit"), [folder], out, workers=0, progress=False)
    assert sorted(ScenarioStore(out).ids) == [f"{u}-{k}" for u, n in (("a", 4), ("b", 5)) for k in range(n)]
    assert set(json.loads((out / STATE_FILE).read_text())["units"]) == {
        str((folder / n).resolve()) for n in ("a.unit", "b.unit")
    }
    fmt = _fake_format()
    result = convert(fmt, [folder], out, workers=0, progress=False)
    assert fmt.reads == ["c.unit", "d.unit"] and result.units_skipped == 2
    assert result.converted == 10 and result.skipped == 0 and result.exit_code == 0
    assert len(ScenarioStore(out)) == 19
    again = _fake_format()
    result = convert(again, [folder], out, workers=0, progress=False)
    assert again.reads == [] and result.converted == 0 and result.units_skipped == 4


def test_resume_without_state_skips_stored_ids(tmp_path: Path) -> None:
    """A hard kill may lose the state file's last update: the store's ids still prevent rewriting."""
    folder = _units(tmp_path / "in", {"a": "4"})
    out = tmp_path / "store"
    convert(_fake_format(), [folder], out, workers=0, progress=False)
    (out / STATE_FILE).unlink()
    _units(folder, {"b": "2"})
    fmt = _fake_format()
    result = convert(fmt, [folder], out, workers=0, progress=False)
    assert fmt.reads == ["a.unit", "b.unit"] and result.skipped == 4 and result.converted == 1
    assert len(result.errors) == 1  # b-1 is a corrupt record


def test_changed_unit_is_read_again(tmp_path: Path) -> None:
    folder = _units(tmp_path / "in", {"a": "4", "b": "1"})
    out = tmp_path / "store"
    convert(_fake_format(), [folder], out, workers=0, progress=False)
    (folder / "a.unit").write_text("6")
    os.utime(folder / "a.unit", ns=(1, 10**18))
    fmt = _fake_format()
    result = convert(fmt, [folder], out, workers=0, progress=False)
    assert fmt.reads == ["a.unit"] and result.converted == 2 and result.skipped == 4


def test_invalid_scenario_and_reader_failure_are_reported(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    folder = _units(tmp_path / "in", {"a": "3", "b": "boom", "c": "2"})
    out = tmp_path / "store"
    result = convert(_fake_format(), [folder], out, workers=0, progress=False, stride=7)
    assert result.exit_code == 1
    reasons = {(Path(e["path"]).name, e["record"]): e["reason"] for e in result.errors}
    assert "invalid scenario" in reasons[("a.unit", 1)] and "'xy'" in reasons[("a.unit", 1)]
    assert "reader failed: RuntimeError: reader bug" in reasons[("b.unit", 0)]
    assert reasons[("c.unit", 1)] == "corrupt record"
    assert sorted(ScenarioStore(out).ids) == ["a-0", "a-2", "c-0"]
    err = capsys.readouterr().err
    assert f"{folder / 'b.unit'} record 0: reader failed" in err
    # a re-run keeps reporting the failures of units it does not need to read again
    fmt = _fake_format()
    again = convert(fmt, [folder], out, workers=0, progress=False)
    assert fmt.reads == [] and again.exit_code == 1 and len(again.errors) == 3


def test_options_reach_the_reader(tmp_path: Path) -> None:
    folder = _units(tmp_path / "in", {"a": "1"})
    fmt = _fake_format()
    convert(fmt, [folder], tmp_path / "store", workers=0, progress=False, stride=7, history_steps=3)
    assert fmt.options == [{"stride": 7, "history_steps": 3}]


def test_read_api_yields_scenarios(real_data: Path) -> None:
    import mpp_env.data

    scenarios = list(mpp_env.data.read(real_data / "gpudrive", format="gpudrive"))
    assert len(scenarios) == 2 and all(sc.source == "gpudrive" for sc in scenarios)
    assert sys.modules.get("mpp_env.data.formats.gpudrive") is not None


def test_cli_refuses_an_output_that_is_not_a_store(
    real_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    _copy_gpudrive(real_data, tmp_path / "in")
    out = tmp_path / "busy"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert _convert_cli("--format", "gpudrive", str(tmp_path / "in"), "--out", str(out)) == 2
    assert "not a ScenarioStore" in capsys.readouterr().err and (out / "notes.txt").read_text() == "mine"


# ---- bad inputs: nothing to convert, FIFOs, empty files


def test_nothing_to_convert_is_exit_2_naming_what_was_searched(
    real_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A wrong --format or a folder named like a file converts nothing: exit 2, one line, no store made."""
    folder = tmp_path / "x.tfrecord"
    folder.mkdir()
    cases = [("womd", folder, "TFRecord"), ("av2", real_data / "gpudrive", "scenario_*.parquet")]
    for fmt, given, expected in cases:
        out = tmp_path / f"store_{fmt}"
        assert _convert_cli("--format", fmt, str(given), "--out", str(out), "--workers", "0") == 2
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1 and err[0].startswith(f"mpp data convert: {given}: nothing to convert"), err
        assert f"--format {fmt} reads" in err[0] and expected in err[0]
        assert not out.exists()


def test_input_without_units_beside_good_ones_is_a_failure(real_data: Path, tmp_path: Path) -> None:
    good, _ = _copy_gpudrive(real_data, tmp_path / "in")
    (tmp_path / "empty_folder").mkdir()
    result = convert("gpudrive", [good, tmp_path / "empty_folder"], tmp_path / "store", workers=0, progress=False)
    assert result.converted == 1 and result.exit_code == 1
    assert [(e["path"], e["reason"][:28]) for e in result.errors] == [
        (str(tmp_path / "empty_folder"), "no gpudrive input found here")
    ]


def test_fifo_and_empty_file_are_reported_never_opened(
    real_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A FIFO would block its reader forever and an empty file holds nothing: both are reported failures,
    given by name or found in a folder, while the rest converts (workers too)."""
    folder = tmp_path / "in"
    _copy_gpudrive(real_data, folder)
    os.mkfifo(folder / "pipe.json")
    (folder / "empty.json").write_bytes(b"")
    named_fifo = tmp_path / "named_pipe.json"
    os.mkfifo(named_fifo)
    for workers in (0, 2):
        out = tmp_path / f"store{workers}"
        args = ["--format", "gpudrive", str(folder), str(named_fifo), "--out", str(out), "--workers", str(workers)]
        assert _convert_cli(*args) == 1
        err = capsys.readouterr().err
        assert f"{folder / 'pipe.json'}: a FIFO, not a regular file: not read" in err
        assert f"{named_fifo}: a FIFO, not a regular file or folder: not read" in err
        assert f"{folder / 'empty.json'}: empty file (0 bytes)" in err
        assert len(ScenarioStore(out)) == 2 and len(_report(out)["errors"]) == 3
    only_fifo = tmp_path / "store_fifo"
    assert _convert_cli("--format", "gpudrive", str(named_fifo), "--out", str(only_fifo)) == 2
    err = capsys.readouterr().err.splitlines()
    assert "a FIFO" in err[0] and "nothing to convert" in err[1] and len(err) == 2


def test_folder_unit_holding_a_fifo_is_not_read(tmp_path: Path) -> None:
    """Formats whose unit is a folder (av2, interaction): a FIFO inside fails that unit, the others convert."""
    mod = _fake_format()
    mod.discover = lambda path: sorted(p for p in path.iterdir() if p.is_dir())
    mod.read_unit = lambda unit, **o: iter([random_scenario(seed=0, num_tracks=3).replace(scenario_id=unit.name)])
    for name in ("a", "b"):
        (tmp_path / "in" / name).mkdir(parents=True)
    os.mkfifo(tmp_path / "in" / "b" / "tracks.csv")
    result = convert(mod, [tmp_path / "in"], tmp_path / "store", workers=0, progress=False)
    assert ScenarioStore(tmp_path / "store").ids == ["a"]
    assert [(Path(e["path"]).name, e["reason"]) for e in result.errors] == [
        ("b", f"holds {tmp_path / 'in' / 'b' / 'tracks.csv'}, a FIFO: not read")
    ]


# ---- workers end with the converter, however it dies

_SLOW_FORMAT = '''
"""A reader that announces its worker's pid and then reads for a long time."""
import os
import time
from pathlib import Path

NAME = "slow"


def discover(path):
    return sorted(Path(path).glob("*.unit"))


def read_unit(unit, **options):
    (Path(unit).parent / f"reading-{os.getpid()}").write_text(str(os.getppid()))
    time.sleep(120)
    yield from ()
'''


def _alive(pid: int) -> bool:
    """A process that exists and is not a zombie (an orphan's zombie waits for init, which may not reap)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")


def _children(pid: int) -> list[int]:
    found = []
    for stat_file in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat_file.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat_file.parent.name))
    return found


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc to find the worker processes")
def test_workers_and_resource_tracker_die_with_a_killed_converter(tmp_path: Path) -> None:
    import signal
    import subprocess
    import time

    (tmp_path / "slow_format.py").write_text(_SLOW_FORMAT)
    units = tmp_path / "in"
    units.mkdir()
    for k in range(4):
        (units / f"u{k}.unit").write_text("slow")
    code = (
        f"import sys; sys.path.insert(0, {str(tmp_path)!r}); import slow_format; "
        "from mpp_env.data.convert import convert; "
        f"convert(slow_format, [{str(units)!r}], {str(tmp_path / 'store')!r}, workers=2, progress=False)"
    )
    parent = subprocess.Popen([sys.executable, "-c", code])
    spawned: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while len(list(units.glob("reading-*"))) < 2 and time.monotonic() < deadline and parent.poll() is None:
            time.sleep(0.1)
        workers = [int(p.name.split("-")[1]) for p in units.glob("reading-*")]
        spawned = _children(parent.pid)  # the two workers and multiprocessing's resource tracker
        assert len(workers) == 2 and set(workers) < set(spawned) and len(spawned) == 3, (workers, spawned)
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 5
        while any(_alive(pid) for pid in spawned) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [pid for pid in spawned if _alive(pid)], "workers or resource tracker outlived the converter"
    finally:
        if parent.poll() is None:
            parent.kill()
        for pid in spawned:  # only the processes this test started
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_parent_watch_alone_ends_an_orphaned_worker(tmp_path: Path) -> None:
    """Where the kernel's parent-death signal is unavailable, the polling thread ends the worker."""
    import signal
    import subprocess
    import time

    marker = tmp_path / "child_pid"
    child = (
        "import os, time; from mpp_env.data import worker_exit as w; w._arm_parent_death_signal = lambda: False; "
        f"w.exit_with_parent(os.getppid()); open({str(marker)!r}, 'w').write(str(os.getpid())); time.sleep(60)"
    )
    parent = subprocess.Popen(
        [sys.executable, "-c", f"import subprocess, sys, time; subprocess.Popen([sys.executable, '-c', {child!r}]); "
         "time.sleep(60)"]
    )
    pid = None
    try:
        deadline = time.monotonic() + 30
        while not (marker.exists() and marker.read_text()) and time.monotonic() < deadline:
            time.sleep(0.05)
        pid = int(marker.read_text())
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 5
        while _alive(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(pid), "the orphaned child is still running"
    finally:
        if parent.poll() is None:
            parent.kill()
        if pid is not None and _alive(pid):
            os.kill(pid, signal.SIGKILL)
