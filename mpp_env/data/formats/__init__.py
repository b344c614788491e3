"""Readers: one module per source format, each turning its files into canonical Scenarios.

Contract of a format module `mpp_env.data.formats.<name>`:
  NAME: str                      the format name (also `Scenario.source`)
  discover(path: Path) -> list[Path]
      the units of work under an input path (a file, or a folder to search); each unit is
      what `read_unit` takes (a file for most formats, a folder for interaction/av2 scenes)
  read_unit(unit: Path, **options) -> Iterator[Scenario | RecordError]
      yields every scenario of the unit; a bad record that the reader can step over is yielded
      as a RecordError (not raised) so the rest still converts; a unit that cannot be read at
      all raises RecordError.
"""

from __future__ import annotations

import glob
import importlib
from collections.abc import Iterable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

from mpp_env.data.formats.sizes import plausible_sizes
from mpp_env.data.scenario import Scenario, ScenarioError

FORMATS = ("womd", "av2", "scenarionet", "gpudrive", "nocturne", "interaction")


class ReadWarning:
    """A value a reader repaired instead of refusing: which file, record and field, and what was done."""

    def __init__(self, path: str | Path, record: int | str | None, field: str, reason: str, **details: Any):
        self.path = str(path)
        self.record = record
        self.field = field
        self.reason = reason
        self.details = details

    def __repr__(self) -> str:
        return f"ReadWarning({self.path!r}, {self.record!r}, {self.field!r}, {self.reason!r})"

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "record": self.record, "field": self.field, "reason": self.reason,
                **self.details}


class RecordError(ValueError):
    """A corrupt or unreadable input record: which file, which record, what is wrong."""

    def __init__(self, path: str | Path, record: int | str | None, reason: str):
        self.path = str(path)
        self.record = record
        self.reason = reason
        where = self.path if record is None else f"{self.path} record {record}"
        super().__init__(f"{where}: {reason}")

    def __reduce__(self) -> tuple[Any, ...]:
        # Pickles across worker processes with its three fields intact.
        return (RecordError, (self.path, self.record, self.reason))

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "record": self.record, "reason": self.reason}


def format_module(name: str) -> ModuleType:
    """The reader module of a format name (`womd`, `av2`, ...)."""
    key = name.replace("-", "_")
    if key not in FORMATS:
        raise ValueError(f"unknown format {name!r}; known: {', '.join(FORMATS)}")
    return importlib.import_module(f"mpp_env.data.formats.{key}")


def expand_inputs(inputs: Iterable[str | Path]) -> list[Path]:
    """Files, folders and glob patterns -> existing paths (a pattern matching nothing is an error)."""
    paths: list[Path] = []
    for item in inputs:
        text = str(item)
        if any(ch in text for ch in "*?["):
            matches = sorted(glob.glob(text, recursive=True))
            if not matches:
                raise FileNotFoundError(f"{text}: no input matches this pattern")
            paths.extend(Path(m) for m in matches)
        else:
            p = Path(text)
            if not p.exists():
                raise FileNotFoundError(f"{p}: no such file or folder")
            paths.append(p)
    return paths


def discover_units(fmt: str, inputs: Iterable[str | Path]) -> list[Path]:
    """Every unit of work of a format under the inputs, in a stable order, without duplicates."""
    module = format_module(fmt)
    seen: dict[str, Path] = {}
    for p in expand_inputs(inputs):
        for unit in module.discover(p):
            seen.setdefault(str(unit.resolve()), unit)
    return list(seen.values())


def read_items(module: ModuleType, unit: Path, **options: Any) -> Iterator[Scenario | RecordError | ReadWarning]:
    """A unit's items from its reader, each scenario with the shared repairs applied, then their warnings.

    Records are numbered by the reader's items (scenarios and errors); a warning names its scenario's number.
    """
    for record, item in enumerate(module.read_unit(unit, **options)):
        if not isinstance(item, Scenario):
            yield item
            continue
        fixed, fixes = plausible_sizes(item)
        yield fixed
        for fix in fixes:
            yield ReadWarning(unit, record, fix.field, fix.describe(), track=fix.track, track_id=fix.track_id,
                              steps=fix.steps)


def read(path: str | Path, format: str, strict: bool = True, warnings: list[ReadWarning] | None = None,
         **options: Any) -> Iterator[Scenario]:
    """Yield the validated Scenarios of a file, folder or glob in `format`.

    With `strict` (default) a corrupt record raises its RecordError; otherwise it is skipped. Repairs
    (see `read_items`) are appended to `warnings` when a list is given.
    """
    module = format_module(format)
    for unit in discover_units(format, [path]):
        record = 0
        for item in read_items(module, unit, **options):
            if isinstance(item, ReadWarning):
                if warnings is not None:
                    warnings.append(item)
                continue
            if isinstance(item, Scenario):
                try:
                    item.validate()
                except ScenarioError as e:
                    item = RecordError(unit, record, f"invalid scenario: {e}")
            record += 1
            if isinstance(item, RecordError):
                if strict:
                    raise item
                continue
            yield item
