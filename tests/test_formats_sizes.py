"""Implausible box sizes are repaired by one rule (formats.sizes) for every reader and reported as warnings
in conversion_report.json: vehicles wider than long swapped, non-finite / non-positive / absurd
dimensions set to the type's default; pedestrians' width > length kept; invalid steps untouched."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import synthetic_tracks, write_format

from mpp_env.data import ObjectType, Scenario, ScenarioStore, read
from mpp_env.data.convert import REPORT_FILE, convert
from mpp_env.data.formats import FORMATS, ReadWarning
from mpp_env.data.formats.sizes import DEFAULT_SIZES, plausible_sizes


def _scenario(sizes: list[tuple[float, float, float]], types: list[ObjectType], steps: int = 5) -> Scenario:
    n = len(sizes)
    return Scenario(
        scenario_id="sizes", source="test", dt=0.1, current_index=1, sdc_index=0,
        xy=np.zeros((n, steps, 2)), z=np.zeros((n, steps)), heading=np.zeros((n, steps)),
        velocity=np.zeros((n, steps, 2)), size=np.array(sizes, np.float32)[:, None].repeat(steps, 1),
        valid=np.ones((n, steps), bool), object_type=np.array(types), track_id=np.arange(10, 10 + n),
        tracks_to_predict=np.zeros(0),
    )


def test_the_rule() -> None:
    V, P, C, O = ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST, ObjectType.OTHER
    nan = float("nan")
    sizes = [(1.73, 4.08, 1.6), (0.8, 1.9, 1.7), (0.6, 0.9, 1.7), (4.5, 2.0, 0.0), (nan, 2.0, 1.5),
             (-4.0, 2.0, 1.5), (300.0, 2.0, 1.5), (4.5, 2.0, 1.5), (0.02, 0.02, 0.02), (nan, nan, nan)]
    types = [V, C, P, V, V, V, V, V, O, P]
    fixed, fixes = plausible_sizes(_scenario(sizes, types))
    got = fixed.size[:, 0]
    assert np.allclose(got[0], [4.08, 1.73, 1.6])  # the nuScenes ego: swapped
    assert np.allclose(got[1], [1.9, 0.8, 1.7])  # a cyclist too
    assert np.allclose(got[2], [0.6, 0.9, 1.7])  # a pedestrian may be wider than long
    assert np.allclose(got[3], [4.5, 2.0, DEFAULT_SIZES[V][2]])  # no height: the vehicle default
    assert np.allclose(got[4], [DEFAULT_SIZES[V][0], 2.0, 1.5])  # NaN length
    assert np.allclose(got[5], [DEFAULT_SIZES[V][0], 2.0, 1.5])  # negative length (not swapped)
    assert np.allclose(got[6], [DEFAULT_SIZES[V][0], 2.0, 1.5])  # 300 m long
    assert np.allclose(got[7], [4.5, 2.0, 1.5])  # plausible: unchanged
    assert np.allclose(got[8], DEFAULT_SIZES[O])  # 2 cm: below any object's minimum
    assert np.allclose(got[9], DEFAULT_SIZES[P])
    assert (fixed.size == fixed.size[:, :1]).all()  # every step the same
    by_track = {}
    for f in fixes:
        by_track.setdefault(f.track, []).append(f)
    assert sorted(by_track) == [0, 1, 3, 4, 5, 6, 8, 9]
    assert by_track[0][0].field == "size.length/width" and "swapped" in by_track[0][0].reason
    assert by_track[0][0].steps == 5 and by_track[0][0].track_id == 10
    assert [f.field for f in by_track[3]] == ["size.height"] and "not positive" in by_track[3][0].reason
    assert "not finite" in by_track[4][0].reason and "above" in by_track[6][0].reason
    assert len(by_track[9]) == 3
    fixed.validate()


def test_plausible_scenario_is_returned_unchanged() -> None:
    sc = _scenario([(4.5, 2.0, 1.5), (0.7, 0.8, 1.7)], [ObjectType.VEHICLE, ObjectType.PEDESTRIAN])
    fixed, fixes = plausible_sizes(sc)
    assert fixed is sc and fixes == []


def test_each_step_on_its_own_and_invalid_steps_untouched() -> None:
    sc = _scenario([(4.5, 2.0, 1.5)], [ObjectType.VEHICLE], steps=6)
    size = sc.size.copy()
    size[0, 2] = [1.8, 4.4, 1.5]  # one bad step
    size[0, 4] = [np.nan, 0.0, -1.0]  # bad, but the step is invalid: left alone (zeros by the readers)
    valid = sc.valid.copy()
    valid[0, 4] = False
    fixed, fixes = plausible_sizes(sc.replace(size=size, valid=valid))
    assert np.allclose(fixed.size[0, 2], [4.4, 1.8, 1.5])
    assert np.allclose(np.delete(fixed.size[0], [2, 4], axis=0), 4 * [[4.5, 2.0, 1.5]])
    assert np.isnan(fixed.size[0, 4, 0]) and fixed.size[0, 4, 1] == 0.0
    assert len(fixes) == 1 and fixes[0].steps == 1


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_reader_gets_the_rule(fmt: str, tmp_path: Path) -> None:
    """A vehicle stored wider than long comes out swapped, with a warning, whatever the format."""
    tracks = synthetic_tracks()
    tracks["size"][1] = [1.8, 4.6, 1.5]
    warnings: list[ReadWarning] = []
    scenarios = list(read(write_format(fmt, tmp_path, tracks), format=fmt, warnings=warnings))
    if fmt == "av2":  # AV2 has no sizes: type defaults, nothing to repair
        assert not warnings
        return
    for sc in scenarios:
        (i,) = np.flatnonzero(sc.track_id == 102)
        assert np.allclose(sc.size[i][sc.valid[i]], [4.6, 1.8, 1.5], atol=1e-5)
    assert warnings and {w.field for w in warnings} == {"size.length/width"}
    assert all("swapped" in w.reason and w.details["track_id"] == 102 for w in warnings)


def _nuscenes_like(tmp_path: Path) -> Path:
    tracks = synthetic_tracks()
    tracks["size"][0] = [1.73, 4.08, 1.56]  # the nuScenes ego
    tracks["size"][1, 10:] = [np.nan, 1.9, 1.5]  # a size that was never measured
    return write_format("scenarionet", tmp_path / "in", tracks)


def test_conversion_report_lists_the_repairs(tmp_path: Path) -> None:
    src = _nuscenes_like(tmp_path)
    out = tmp_path / "store"
    result = convert("scenarionet", [src], out, workers=0, progress=False)
    assert result.exit_code == 0 and result.converted == 1
    report = json.loads((out / REPORT_FILE).read_text())
    assert report["exit_code"] == 0 and not report["errors"]
    warnings = report["warnings"]
    assert {(w["path"], w["record"], w["field"]) for w in warnings} == {
        (str(src), 0, "size.length/width"), (str(src), 0, "size.length")}
    swap = next(w for w in warnings if w["field"] == "size.length/width")
    assert "4.08" in swap["reason"] and "swapped" in swap["reason"] and swap["track"] == 0
    nan = next(w for w in warnings if w["field"] == "size.length")
    assert "not finite" in nan["reason"] and nan["steps"] == 50
    sc = ScenarioStore(out).get("synthetic")
    assert np.allclose(sc.size[0][sc.valid[0]], [4.08, 1.73, 1.56], atol=1e-5)
    assert np.allclose(sc.size[1, 10:, 0], DEFAULT_SIZES[ObjectType.VEHICLE][0])
    # a re-run that skips the converted unit still reports its repairs
    again = convert("scenarionet", [src], out, workers=0, progress=False)
    assert again.units_skipped == 1 and json.loads((out / REPORT_FILE).read_text())["warnings"] == warnings


def test_parallel_workers_report_the_same(tmp_path: Path) -> None:
    src = _nuscenes_like(tmp_path)
    inline = convert("scenarionet", [src], tmp_path / "a", workers=0, progress=False)
    parallel = convert("scenarionet", [src], tmp_path / "b", workers=1, progress=False)
    assert inline.warnings == parallel.warnings and len(parallel.warnings) == 2


def test_real_nuscenes_ego_is_swapped(real_data: Path) -> None:
    """scene-0061's ego (1.73 m long, 4.08 m wide in the file) is 4.08 m long; one warning per scene."""
    warnings: list[ReadWarning] = []
    scenes = {s.scenario_id: s for s in read(real_data / "scenarionet", format="scenarionet", warnings=warnings)}
    sc = scenes["scene-0061"]
    ego = sc.size[sc.sdc_index][sc.valid[sc.sdc_index]]
    assert np.allclose(ego[:, :2], [4.08, 1.73], atol=1e-5)
    assert len(warnings) == 3 and all(w.field == "size.length/width" for w in warnings)
    vehicles = sc.valid & np.isin(sc.object_type, [ObjectType.VEHICLE, ObjectType.CYCLIST])[:, None]
    assert (sc.size[..., 0] >= sc.size[..., 1])[vehicles].all()
