"""Every `mpp` command ends bad input with ONE line on stderr naming the path and the reason, and exit
status 2 (documented in `mpp --help`); --debug or MPP_DEBUG=1 shows the traceback; a bug keeps it."""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mpp_env.cli import main
from mpp_env.data import ScenarioStore
from mpp_env.data.random_scenario import random_scenario
from mpp_env.data.store import write_store

GPUDRIVE = ("tfrecord-00000-of-01000_4.json", "tfrecord-00000-of-01000_325.json")


def _gpudrive_inputs(real_data: Path, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name in GPUDRIVE:
        shutil.copy(real_data / "gpudrive" / name, folder / name)
    return folder


def _mpp(capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, list[str]]:
    """Exit status and stderr lines of `mpp ARGV` run in this process."""
    code = main(list(argv))
    return code, capsys.readouterr().err.splitlines()


def _assert_one_line(err: list[str], *parts: str) -> None:
    assert len(err) == 1, err
    for part in parts:
        assert part in err[0], (part, err[0])


def _small_store(path: Path, count: int = 3) -> Path:
    scenes = [
        random_scenario(seed=k, num_tracks=4, num_map_points=40, num_polylines=4, num_signals=1).replace(
            scenario_id=f"s{k}"
        )
        for k in range(count)
    ]
    write_store(path, scenes, shard_size=1)
    return path


def test_help_documents_the_exit_statuses(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["--help"])
    assert stop.value.code == 0
    text = capsys.readouterr().out
    for line in ("0    done", "1    done, but some input records failed", "2    bad input or usage", "MPP_DEBUG=1"):
        assert line in text


def test_read_only_out_is_one_line(
    real_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    inputs = _gpudrive_inputs(real_data, tmp_path / "in")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    if os.geteuid() == 0:  # root writes anywhere: refuse as the kernel would for anyone else
        real_mkdir = Path.mkdir

        def mkdir(self: Path, *args, **kwargs) -> None:
            if locked in self.parents:
                raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(self))
            real_mkdir(self, *args, **kwargs)

        monkeypatch.setattr(Path, "mkdir", mkdir)
    out = locked / "store"
    try:
        code, err = _mpp(capsys, "data", "convert", "--format", "gpudrive", str(inputs), "--out", str(out),
                         "--workers", "0", "--no-progress")
    finally:
        locked.chmod(0o755)
    assert code == 2
    _assert_one_line(err, f"mpp data convert: {out}: Permission denied")


def test_full_disk_is_one_line_and_the_rerun_recovers(
    real_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    """ENOSPC while a shard is written (it names no file): one line naming the store; a re-run completes."""
    inputs = _gpudrive_inputs(real_data, tmp_path / "in")
    out = tmp_path / "store"
    real_fsync = os.fsync

    def full_disk_fsync(fd: int) -> None:
        if os.readlink(f"/proc/self/fd/{fd}").endswith(".mpps.tmp"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    args = ("data", "convert", "--format", "gpudrive", str(inputs), "--out", str(out), "--workers", "0",
            "--no-progress")
    monkeypatch.setattr(os, "fsync", full_disk_fsync)
    code, err = _mpp(capsys, *args)
    assert code == 2
    _assert_one_line(err, f"mpp data convert: {out}: No space left on device")
    assert not list(out.glob("*.tmp"))  # the failed run itself leaves no half-written shard
    monkeypatch.setattr(os, "fsync", real_fsync)
    assert main(list(args)) == 0
    assert len(ScenarioStore(out)) == 2 and not list(out.glob("*.tmp"))


def test_data_info_store_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "store.json").write_text("{not json")
    code, err = _mpp(capsys, "data", "info", str(broken))
    assert code == 2
    _assert_one_line(err, "mpp data info: ", str(broken))
    store = _small_store(tmp_path / "store")
    shard = sorted(store.glob("shard-*.mpps"))[1]
    shard.unlink()
    code, err = _mpp(capsys, "data", "info", str(store))
    assert code == 2
    _assert_one_line(err, "mpp data info: ", shard.name)


def test_load_policy_on_a_predictor_checkpoint_names_the_file_and_what_it_is(tmp_path: Path) -> None:
    from policies.checkpoint import PolicyCheckpointError, load_policy

    predictor = Path(__file__).resolve().parent.parent / "mpp_env" / "predictor" / "checkpoints" / "default.pt"
    with pytest.raises(PolicyCheckpointError, match=f"{predictor}: not a policy checkpoint: .*predictor checkpoint"):
        load_policy(predictor)
    odd = tmp_path / "odd.pt"  # the right version, a config that builds no policy (was a TypeError)
    torch.save({"version": 2, "config": {"hidden": "x"}, "actor": {}, "critic": None, "extra": {}}, odd)
    with pytest.raises(PolicyCheckpointError, match=f"{odd}: a policy checkpoint whose config or weights"):
        load_policy(odd)
    torch.save([1, 2, 3], odd)
    with pytest.raises(PolicyCheckpointError, match=f"{odd}: not a policy checkpoint: it holds a list"):
        load_policy(odd)


def test_predictor_eval_bad_checkpoint_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x80\x02 not a checkpoint")
    store = _small_store(tmp_path / "store")
    code, err = _mpp(capsys, "predictor", "eval", "--data", str(store), "--checkpoint", str(bad))
    assert code == 2
    _assert_one_line(err, f"mpp predictor eval: {bad}: not a readable predictor checkpoint")


def test_debug_and_mpp_debug_show_the_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mpp_env.data.convert import NothingToConvertError

    args = ["data", "convert", "--format", "womd", str(tmp_path), "--out", str(tmp_path / "o"), "--no-progress"]
    code, err = _mpp(capsys, *args)
    assert code == 2
    _assert_one_line(err, f"mpp data convert: {tmp_path}: nothing to convert")
    with pytest.raises(NothingToConvertError):
        main(["--debug", *args])
    monkeypatch.setenv("MPP_DEBUG", "1")
    with pytest.raises(NothingToConvertError):
        main(args)


def test_a_bug_keeps_its_traceback_and_ctrl_c_is_130(
    tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    import mpp_env.cli.data as data_cli

    def buggy(args) -> int:
        raise RuntimeError("a bug")

    monkeypatch.setattr(data_cli, "run_info", buggy)
    with pytest.raises(RuntimeError, match="a bug"):
        main(["data", "info", "default"])

    def interrupted(args) -> int:
        raise KeyboardInterrupt

    monkeypatch.setattr(data_cli, "run_info", interrupted)
    try:
        code, err = _mpp(capsys, "data", "info", "default")
    except KeyboardInterrupt:
        pytest.fail("Ctrl-C escaped `mpp` as a traceback")
    assert code == 130 and err == ["mpp data info: interrupted"]


def test_python_m_mpp_env_prints_one_line_without_traceback(tmp_path: Path) -> None:
    empty = tmp_path / "x.tfrecord"
    empty.mkdir()
    env = {**os.environ, "MPP_DEBUG": ""}
    proc = subprocess.run(
        [sys.executable, "-m", "mpp_env", "data", "convert", "--format", "womd", str(empty), "--out",
         str(tmp_path / "o")],
        capture_output=True, text=True, env=env, timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    _assert_one_line(proc.stderr.splitlines(), f"mpp data convert: {empty}: nothing to convert", "--format womd")


def test_convert_into_a_store_another_writer_holds_is_one_line(
    real_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from mpp_env.data.store import ScenarioStoreWriter

    inputs = _gpudrive_inputs(real_data, tmp_path / "in")
    out = tmp_path / "store"
    holder = ScenarioStoreWriter(out)
    try:
        code, err = _mpp(capsys, "data", "convert", "--format", "gpudrive", str(inputs), "--out", str(out),
                         "--workers", "0", "--no-progress")
    finally:
        holder.close()
    assert code == 2
    _assert_one_line(err, f"mpp data convert: {out}", f"pid {os.getpid()}")
