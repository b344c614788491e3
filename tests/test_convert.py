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


def test_cli_refuses_an_output_that_is_not_a_store(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "busy"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert _convert_cli("--format", "gpudrive", str(tmp_path), "--out", str(out)) == 2
    assert "not a ScenarioStore" in capsys.readouterr().err and (out / "notes.txt").read_text() == "mine"
