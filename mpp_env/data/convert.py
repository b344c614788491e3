"""Parallel, resumable conversion of real logs into a ScenarioStore (`mpp data convert`).

Worker processes (spawn-safe) read units with a format module (see `mpp_env.data.formats`) and send
Scenarios or RecordErrors back; the main process validates each scenario and writes it. Resuming:
`DIR/conversion_state.json` records, for every unit whose scenarios are durable in the store, its
size/mtime signature and scenario ids, and is replaced atomically after each shard, so a re-run reads
only units that are missing or changed (and still skips any scenario id the store already holds).
Every failure is printed on stderr (file, record, reason) and listed in `DIR/conversion_report.json`.
Inputs holding no unit of the format raise NothingToConvertError (nothing is written); FIFOs and other
special files are never opened and empty files never read (both reported failures); the workers end
with the main process however it dies (`mpp_env.data.worker_exit`).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import queue
import stat
import sys
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from mpp_env.data.formats import ReadWarning, RecordError, expand_inputs, format_module, read_items
from mpp_env.data.scenario import Scenario, ScenarioError
from mpp_env.data.store import ScenarioStoreWriter
from mpp_env.data.worker_exit import exit_with_parent

STATE_FILE = "conversion_state.json"
REPORT_FILE = "conversion_report.json"
STATE_VERSION = 1
STATE_INTERVAL_S = 5.0


@dataclass
class ConversionResult:
    """What a conversion did: counts of this run, every known failure, and the exit status it implies."""

    out: Path
    format: str
    units: int = 0
    units_read: int = 0
    units_skipped: int = 0
    converted: int = 0
    skipped: int = 0
    errors: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[dict[str, Any]] = field(default_factory=list)  # values the readers repaired (formats.sizes)
    strict: bool = False
    stopped_early: bool = False
    seconds: float = 0.0

    @property
    def exit_code(self) -> int:
        """0 when everything converted, 1 when some inputs failed, 2 for a failure under --strict."""
        if not self.errors:
            return 0
        return 2 if self.strict else 1

    def to_dict(self) -> dict[str, Any]:
        return {
            "out": str(self.out),
            "format": self.format,
            "units": self.units,
            "units_read": self.units_read,
            "units_skipped": self.units_skipped,
            "converted": self.converted,
            "skipped": self.skipped,
            "errors": self.errors,
            "warnings": self.warnings,
            "strict": self.strict,
            "stopped_early": self.stopped_early,
            "seconds": round(self.seconds, 3),
            "exit_code": self.exit_code,
        }


def _atomic_write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w") as f:
            json.dump(obj, f, separators=(",", ":"))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a full disk must not leave a half-written file behind
        raise


def error_text(err: dict[str, Any]) -> str:
    """`path: reason` or `path record N: reason` for a failure of the report."""
    where = err["path"] if err.get("record") is None else f"{err['path']} record {err['record']}"
    return f"{where}: {err['reason']}"


def unit_signature(unit: Path) -> list[Any]:
    """Size and mtime of a unit (a file, or every file of a folder): a changed input is converted again."""
    if unit.is_dir():
        files = sorted(p for p in unit.rglob("*") if p.is_file())
        return [[str(p.relative_to(unit)), p.stat().st_size, p.stat().st_mtime_ns] for p in files]
    st = unit.stat()
    return [st.st_size, st.st_mtime_ns]


def _resolve_module(fmt: str | ModuleType) -> ModuleType:
    return fmt if isinstance(fmt, ModuleType) else format_module(fmt)


class NothingToConvertError(ValueError):
    """The inputs hold no unit of the format: a wrong --format or a wrong path, never a success."""


# What each format's reader takes, for the message when the inputs hold none of it.
EXPECTED_INPUTS = {
    "womd": "TFRecord files of Scenario protos (names containing 'tfrecord')",
    "av2": "scenario folders holding scenario_*.parquet and log_map_archive_*.json",
    "scenarionet": "ScenarioNet .pkl files, or folders with dataset_mapping.pkl / dataset_summary.pkl",
    "gpudrive": "GPUDrive scene .json files",
    "nocturne": "Nocturne scene .json files",
    "interaction": "INTERACTION track CSVs (*_tracks_*.csv), or folders holding them",
}


def _special_kind(mode: int) -> str:
    """What a non-regular, non-folder file is, for an error message."""
    for test, kind in ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device")):
        if test(mode):
            return kind
    return "not a regular file"


def _not_regular(path: Path) -> str | None:
    """None for a regular file or a folder; else what the path is (a FIFO, a broken link, ...)."""
    try:
        mode = path.stat().st_mode
    except OSError:
        return "a broken symbolic link" if path.is_symlink() else "unreadable"
    return None if stat.S_ISREG(mode) or stat.S_ISDIR(mode) else _special_kind(mode)


def _special_files(folder: Path) -> dict[Path, str]:
    """Every FIFO, socket, device or broken link under a folder (not following folder links): reading one
    could block forever, and skipping it silently would hide it."""
    found: dict[Path, str] = {}
    stack = [folder]
    while stack:
        try:
            entries = list(os.scandir(stack.pop()))
        except OSError:
            continue
        for entry in entries:
            if entry.is_dir(follow_symlinks=False):
                stack.append(Path(entry.path))
            elif not entry.is_file() and not entry.is_dir():
                found[Path(entry.path)] = _not_regular(Path(entry.path)) or "not a regular file"
    return found


def _unit_problem(unit: Path, searched: Path, specials: dict[Path, str], reported: set[Path]) -> str | None:
    """Why a unit must not be read (a FIFO, an empty file, a folder holding a FIFO), or None.
    `specials` are those found under the input `searched`; a folder unit outside it is scanned itself."""
    kind = _not_regular(unit)
    if kind is not None:
        reported.add(unit)
        return f"{kind}, not a regular file: not read"
    if unit.is_file():
        return "empty file (0 bytes): nothing to read" if unit.stat().st_size == 0 else None
    scanned = searched.is_dir() and (unit == searched or searched in unit.parents)
    inside = specials if scanned else _special_files(unit)
    held = sorted(p for p in inside if unit in p.parents)
    if held:
        reported.update(held)
        return f"holds {held[0]}, {inside[held[0]]}: not read"
    return None


def _discover(module: ModuleType, inputs: list[str | Path], errors: list[dict[str, Any]]) -> list[Path]:
    """Units under the inputs, deduplicated in order. An input that does not exist, a FIFO or other special
    file (never opened: a reader would block on it), an empty file and an input holding no unit of the
    format (when others do) are errors."""
    units: dict[str, Path] = {}
    fruitless: list[Path] = []
    for item in inputs:
        try:
            paths = expand_inputs([item])
        except FileNotFoundError as e:
            errors.append(RecordError(item, None, f"input not found ({e})").to_dict())
            continue
        for path in paths:
            kind = _not_regular(path)
            if kind is not None:
                errors.append(RecordError(path, None, f"{kind}, not a regular file or folder: not read").to_dict())
                continue
            specials = _special_files(path) if path.is_dir() else {}
            reported: set[Path] = set()
            try:
                found = [Path(u) for u in module.discover(path)]
            except RecordError as e:
                errors.append(e.to_dict())
                continue
            for unit in found:
                problem = _unit_problem(unit, path, specials, reported)
                if problem is not None:
                    errors.append(RecordError(unit, None, problem).to_dict())
                else:
                    units.setdefault(str(unit.resolve()), unit)
            for special in sorted(set(specials) - reported):
                reason = f"{specials[special]}, not a regular file: not read"
                errors.append(RecordError(special, None, reason).to_dict())
            if not found and not specials:
                fruitless.append(path)
    if units:  # with no unit at all the conversion stops (NothingToConvertError), naming every input
        for path in fruitless:
            reason = f"no {module.NAME} input found here (expected {_expected(module)})"
            errors.append(RecordError(path, None, reason).to_dict())
    return list(units.values())


def _expected(module: ModuleType) -> str:
    return EXPECTED_INPUTS.get(module.NAME, f"{module.NAME} inputs")


def _nothing_to_convert(module: ModuleType, inputs: list[str | Path]) -> NothingToConvertError:
    shown = ", ".join(str(i) for i in inputs[:3]) + (f" and {len(inputs) - 3} more" if len(inputs) > 3 else "")
    return NothingToConvertError(
        f"{shown}: nothing to convert: no {module.NAME} input found (--format {module.NAME} reads {_expected(module)})"
    )


def _read_items(module: ModuleType, unit: Path, options: dict[str, Any]) -> Iterator[tuple[str, int, Any]]:
    """(kind, ordinal, payload) for every item of a unit; reader failures become error items."""
    ordinal = 0
    try:
        for item in read_items(module, unit, **options):
            if isinstance(item, ReadWarning):  # names its scenario's record; not a record itself
                yield "warning", ordinal - 1, item.to_dict()
                continue
            if isinstance(item, RecordError):
                yield "error", ordinal, item.to_dict()
            else:
                yield "scenario", ordinal, item
            ordinal += 1
    except RecordError as e:
        yield "error", ordinal, e.to_dict()
    except Exception as e:  # a reader bug must not take the whole conversion down
        yield "error", ordinal, RecordError(unit, ordinal, f"reader failed: {type(e).__name__}: {e}").to_dict()


def _worker(module_name: str, options: dict[str, Any], tasks: Any, results: Any, parent_pid: int) -> None:
    """Worker process: read the units named on `tasks`, put their items on `results`; it ends when the
    converter's process dies, however it dies (SIGKILL included)."""
    import importlib

    exit_with_parent(parent_pid)
    module = importlib.import_module(module_name)
    while True:
        task = tasks.get()
        if task is None:
            results.put(("exit", -1, -1, os.getpid()))
            return
        index, unit = task
        results.put(("start", index, -1, os.getpid()))
        for kind, ordinal, payload in _read_items(module, Path(unit), options):
            results.put((kind, index, ordinal, payload))
        results.put(("done", index, -1, None))


class _Converter:
    """The main process's side: validate, write, keep the resume state and the report."""

    def __init__(
        self,
        module: ModuleType,
        units: list[Path],
        out: Path,
        result: ConversionResult,
        shard_size: int,
        codec: str,
        progress: bool,
    ):
        from tqdm import tqdm

        self.module = module
        self.units = units
        self.out = out
        self.result = result
        self.shard_size = shard_size
        self.writer = ScenarioStoreWriter(
            out, shard_size=1 << 62, codec=codec, validate=False, info={"converted_from": module.NAME}
        )
        self.state_path = out / STATE_FILE
        self.state = self._load_state()
        self.unit_ids: dict[int, list[str]] = {}
        self.unit_errors: dict[int, list[dict[str, Any]]] = {}
        self.unit_warnings: dict[int, list[dict[str, Any]]] = {}
        self.finished: list[int] = []  # units fully read whose scenarios may still be pending
        self.pending = 0
        self.state_written = time.monotonic()
        self.bar = tqdm(
            total=len(units),
            unit="unit",
            desc=f"convert {module.NAME}",
            disable=not progress,
            file=sys.stderr,
            dynamic_ncols=True,
        )

    def _load_state(self) -> dict[str, Any]:
        try:
            state = json.loads(self.state_path.read_text())
            if state.get("version") == STATE_VERSION and isinstance(state.get("units"), dict):
                return state
        except (OSError, json.JSONDecodeError):
            pass
        return {"version": STATE_VERSION, "format": self.module.NAME, "units": {}}

    def already_done(self) -> list[int]:
        """Indices of units recorded as converted, unchanged, and whose ids are all in the store."""
        done = []
        for i, unit in enumerate(self.units):
            entry = self.state["units"].get(str(unit.resolve()))
            if entry is None or entry.get("signature") != unit_signature(unit):
                continue
            if all(sid in self.writer for sid in entry.get("ids", [])):
                done.append(i)
                self.result.errors.extend(entry.get("errors", []))
                self.result.warnings.extend(entry.get("warnings", []))
        self.bar.update(len(done))
        return done

    def error(self, index: int, err: dict[str, Any]) -> bool:
        """Report a failure on stderr and in the report; always False (nothing was converted)."""
        self.unit_errors.setdefault(index, []).append(err)
        self.result.errors.append(err)
        self.bar.write(f"mpp data convert: {error_text(err)}", file=sys.stderr)
        return False

    def warning(self, index: int, warning: dict[str, Any]) -> bool:
        """Record a repair in the report (not on stderr: one scene may hold many); always True."""
        self.unit_warnings.setdefault(index, []).append(warning)
        self.result.warnings.append(warning)
        return True

    def scenario(self, index: int, ordinal: int, sc: Scenario) -> bool:
        """Validate and queue one scenario; False when it failed validation."""
        try:
            sc.validate()
        except ScenarioError as e:
            self.error(index, RecordError(self.units[index], ordinal, f"invalid scenario: {e}").to_dict())
            return False
        self.unit_ids.setdefault(index, []).append(sc.scenario_id)
        if self.writer.add(sc):
            self.result.converted += 1
            self.pending += 1
            if self.pending >= self.shard_size:
                self.flush()
        else:
            self.result.skipped += 1
        self.bar.set_postfix(converted=self.result.converted, errors=len(self.result.errors), refresh=False)
        return True

    def unit_done(self, index: int) -> None:
        self.finished.append(index)
        self.result.units_read += 1
        self.bar.update(1)

    def flush(self, force: bool = False) -> None:
        """Write the pending shard, then record the units whose scenarios are now all durable.

        The state file is rewritten at most every STATE_INTERVAL_S (and at the end): a unit finished
        but not yet recorded is only read again on resume, its stored ids skipped.
        """
        self.writer.flush()
        self.pending = 0
        if not self.finished or (not force and time.monotonic() - self.state_written < STATE_INTERVAL_S):
            return
        for index in self.finished:
            unit = self.units[index]
            self.state["units"][str(unit.resolve())] = {
                "signature": unit_signature(unit),
                "ids": self.unit_ids.get(index, []),
                "errors": self.unit_errors.get(index, []),
                "warnings": self.unit_warnings.get(index, []),
            }
        self.finished = []
        _atomic_write_json(self.state_path, self.state)
        self.state_written = time.monotonic()

    def close(self, start: float) -> None:
        """Write the last shard, the resume state and the report, then release the store (its writer lock)."""
        try:
            self.flush(force=True)
        finally:
            try:
                self.result.seconds = time.perf_counter() - start
                _atomic_write_json(self.out / REPORT_FILE, self.result.to_dict())
            finally:
                self.bar.close()
                self.writer.close()


def convert(
    fmt: str | ModuleType,
    inputs: Iterable[str | Path],
    out: str | Path,
    workers: int | None = None,
    strict: bool = False,
    progress: bool = True,
    shard_size: int = 64,
    codec: str = "raw",
    **options: Any,
) -> ConversionResult:
    """Convert every unit of `inputs` in format `fmt` (a name or a reader module) into the store `out`.

    `workers` processes read units (None: one per core; 0: read in this process). `strict` stops at the
    first failure. `options` go to the reader's `read_unit`. The result carries `exit_code`. Raises
    NothingToConvertError when the inputs hold no unit of the format, and an OSError naming `out` when the
    store cannot be written (read-only, full disk: a re-run resumes).
    """
    start = time.perf_counter()
    module = _resolve_module(fmt)
    out = Path(out)
    inputs = list(inputs)
    result = ConversionResult(out=out, format=module.NAME, strict=strict)
    discovery_errors: list[dict[str, Any]] = []
    units = _discover(module, inputs, discovery_errors)
    if not units:  # nothing is created: a wrong --format or path is not a successful empty conversion
        for err in discovery_errors:
            print(f"mpp data convert: {error_text(err)}", file=sys.stderr)
        raise _nothing_to_convert(module, inputs)
    result.units = len(units)
    with _name_the_store(out):
        conv = _Converter(module, units, out, result, shard_size, codec, progress)
        for err in discovery_errors:
            conv.error(-1, err)
        done = set(conv.already_done())
        result.units_skipped = len(done)
        todo = [i for i in range(len(units)) if i not in done]
        try:
            if not (strict and result.errors):
                if workers is None:
                    workers = os.cpu_count() or 1
                if workers <= 0 or not todo:
                    _run_inline(conv, module, todo, options, strict)
                else:
                    _run_parallel(conv, module, todo, options, strict, min(workers, len(todo)))
        finally:
            conv.close(start)
    return result


@contextmanager
def _name_the_store(out: Path) -> Iterator[None]:
    """An OSError of the writing side that names no file (a full disk: ENOSPC) is given the store's path."""
    try:
        yield
    except OSError as e:
        if e.filename is None and e.strerror:
            raise OSError(e.errno, e.strerror, str(out)) from e
        raise


def _dispatch(conv: _Converter, kind: str, index: int, ordinal: int, payload: Any) -> bool:
    """Hand one item of a unit to the converter; False when it failed."""
    if kind == "scenario":
        return conv.scenario(index, ordinal, payload)
    if kind == "warning":
        return conv.warning(index, payload)
    return conv.error(index, payload)


def _run_inline(conv: _Converter, module: ModuleType, todo: list[int], options: dict[str, Any], strict: bool) -> None:
    for index in todo:
        for kind, ordinal, payload in _read_items(module, conv.units[index], options):
            ok = _dispatch(conv, kind, index, ordinal, payload)
            if strict and not ok:
                conv.result.stopped_early = True
                return
        conv.unit_done(index)


def _run_parallel(
    conv: _Converter, module: ModuleType, todo: list[int], options: dict[str, Any], strict: bool, workers: int
) -> None:
    ctx = mp.get_context("spawn")
    tasks = ctx.Queue()
    results = ctx.Queue(maxsize=4 * workers)  # back-pressure: workers wait while the writer catches up
    for index in todo:
        tasks.put((index, str(conv.units[index])))
    for _ in range(workers):
        tasks.put(None)
    procs = [
        ctx.Process(target=_worker, args=(module.__name__, options, tasks, results, os.getpid()), daemon=True)
        for _ in range(workers)
    ]
    for p in procs:
        p.start()
    current: dict[int, int] = {}  # worker pid -> unit index it is reading
    alive = workers
    try:
        while alive:
            try:
                kind, index, ordinal, payload = results.get(timeout=1.0)
            except queue.Empty:
                alive -= _reap_dead(conv, procs, current)
                continue
            if kind == "exit":
                alive -= 1
            elif kind == "start":
                current[payload] = index
            elif kind == "done":
                current = {pid: i for pid, i in current.items() if i != index}
                conv.unit_done(index)
            else:
                ok = _dispatch(conv, kind, index, ordinal, payload)
                if strict and not ok:
                    conv.result.stopped_early = True
                    return
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=5)
        tasks.cancel_join_thread()
        results.cancel_join_thread()


def _reap_dead(conv: _Converter, procs: list[Any], current: dict[int, int]) -> int:
    """Workers that died without saying goodbye: report their unit as failed; return how many."""
    dead = 0
    for p in procs:
        if p.exitcode is not None and p.exitcode != 0 and not getattr(p, "_reaped", False):
            p._reaped = True  # type: ignore[attr-defined]
            dead += 1
            index = current.pop(p.pid, None)
            if index is not None:
                reason = f"worker process died (exit code {p.exitcode}) while reading this unit"
                conv.error(index, RecordError(conv.units[index], None, reason).to_dict())
    return dead
