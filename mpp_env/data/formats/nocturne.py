"""Nocturne JSON reader: GPUDrive's layout (see `gpudrive.py`) with headings in degrees.

Nocturne files have no `scenario_id` or `metadata`: the id is the file name, no SDC, no tracks to
predict. Degrees (possibly unwrapped past 180) become radians in [-pi, pi).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mpp_env.data.formats import RecordError
from mpp_env.data.formats.gpudrive import discover, read_json_unit
from mpp_env.data.scenario import Scenario

NAME = "nocturne"
HEADING_IN_DEGREES = True

__all__ = ["NAME", "discover", "read_unit"]


def read_unit(unit: Path, **options: Any) -> Iterator[Scenario | RecordError]:
    """The one scene of a Nocturne JSON file (or its RecordError, record 0)."""
    yield from read_json_unit(unit, NAME, HEADING_IN_DEGREES, **options)
