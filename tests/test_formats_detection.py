"""A wrong --format is told from the content: every reader, given every other format's files (the real
samples and the synthetic builders' output), yields no scenario and a RecordError naming the file and
saying what it expected. GPUDrive and Nocturne share a layout: their files are told apart too."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import synthetic_tracks, write_format

from mpp_env.data.formats import FORMATS, RecordError, format_module, read_items

# format -> its sample files under $MPP_REAL_DATA (each file on its own: what a user would name)
REAL_FILES = {
    "womd": ["womd/motion_data_one_scenario.tfrecord"],
    "av2": ["av2/0a1e6f0a-1817-4a98-b02e-db8c9327d151/scenario_0a1e6f0a-1817-4a98-b02e-db8c9327d151.parquet",
            "av2/0a1e6f0a-1817-4a98-b02e-db8c9327d151/log_map_archive_0a1e6f0a-1817-4a98-b02e-db8c9327d151.json"],
    "scenarionet": ["scenarionet/sd_nuscenes_v1.0-mini_scene-0103.pkl"],
    "gpudrive": ["gpudrive/tfrecord-00000-of-01000_4.json"],
    "interaction": ["interaction/vehicle_tracks_frames_0001_2000.csv",
                    "interaction/pedestrian_tracks_frames_0001_2000.csv", "interaction/I_5_INTERACTION_USA.osm"],
}


def _items(fmt: str, path: Path) -> list:
    """Everything the reader makes of `path` (a raised RecordError counts as an item)."""
    module = format_module(fmt)
    items = []
    for unit in module.discover(path):
        try:
            items.extend(read_items(module, unit))
        except RecordError as e:
            items.append(e)
    return items


def assert_refused(fmt: str, path: Path) -> None:
    items = _items(fmt, path)
    assert items, f"--format {fmt} on {path}: nothing at all (neither a scenario nor an error)"
    assert all(isinstance(i, RecordError) for i in items), f"--format {fmt} read {path} as its own"
    err = items[0]
    assert str(path) in err.path or str(path.parent) == err.path, err
    assert "expected" in err.reason, f"--format {fmt} on {path}: {err.reason!r} does not say what was expected"


@pytest.mark.parametrize("fmt", FORMATS)
def test_other_formats_real_files_are_refused(fmt: str, real_data: Path) -> None:
    own = {"nocturne": "gpudrive"}.get(fmt, fmt)
    for other, files in REAL_FILES.items():
        if other == own:
            continue
        for name in files:
            assert_refused(fmt, real_data / name)


@pytest.mark.parametrize("fmt", FORMATS)
def test_other_formats_synthetic_files_are_refused(fmt: str, tmp_path: Path) -> None:
    tracks = synthetic_tracks()
    for other in FORMATS:
        if other == fmt:
            continue
        written = write_format(other, tmp_path / other, tracks)
        files = sorted(p for p in written.iterdir()) if written.is_dir() else [written]
        for path in files:
            assert_refused(fmt, path)


def test_gpudrive_json_as_nocturne_is_refused(real_data: Path, tmp_path: Path) -> None:
    """The issue's case: headings in radians were read as degrees."""
    for path in (real_data / "gpudrive" / "tfrecord-00000-of-01000_4.json",
                 write_format("gpudrive", tmp_path, synthetic_tracks())):
        (err,) = _items("nocturne", path)
        assert isinstance(err, RecordError) and err.path == str(path)
        assert "--format gpudrive" in err.reason and "scenario_id" in err.reason


def test_nocturne_json_as_gpudrive_is_refused(tmp_path: Path) -> None:
    path = write_format("nocturne", tmp_path, synthetic_tracks())
    (err,) = _items("gpudrive", path)
    assert isinstance(err, RecordError) and err.path == str(path)
    assert "degrees" in err.reason and "--format nocturne" in err.reason


def test_each_format_reads_its_own_synthetic_file(tmp_path: Path) -> None:
    """The refusals above are not a reader refusing everything."""
    tracks = synthetic_tracks()
    for fmt in FORMATS:
        items = _items(fmt, write_format(fmt, tmp_path / fmt, tracks))
        assert items and not any(isinstance(i, RecordError) for i in items), (fmt, items[:1])
        sc = next(i for i in items if hasattr(i, "xy"))
        assert np.isfinite(sc.xy).all() and sc.valid.any()
