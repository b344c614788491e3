"""No reader output depends on a state after its timestamp: every format's reader is given a synthetic
scene, then the same scene with everything after step t changed (states, sizes, signals, a track
dropped, a track added); every array up to t must be unchanged, and every static array too."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import PEDESTRIAN_STARTS, perturb_after, synthetic_tracks, write_format

from mpp_env.data import Scenario, read
from mpp_env.data.formats import FORMATS

CUTS = (25, 47)  # before the pedestrian first moves (INTERACTION's old back-fill), and late


def _global_xy(sc: Scenario) -> np.ndarray:
    """Positions in the source's frame, so a moved origin does not count as a change."""
    assert sc.frame_heading == 0.0
    return np.where(sc.valid[..., None], sc.xy.astype(np.float64) + sc.origin, 0.0)


def _first_step(sc: Scenario) -> int:
    """The global step of the scenario's step 0 (INTERACTION windows start later; frames count from 1)."""
    return int(sc.metadata.get("first_frame", 1)) - 1 if sc.source == "interaction" else 0


def _by_id(scenarios: list[Scenario]) -> dict[str, Scenario]:
    return {s.scenario_id: s for s in scenarios}


def assert_same_up_to(before: Scenario, after: Scenario, t: int, where: str) -> None:
    """Every per-step array of the tracks `before` saw by local step t, and every static array, equal."""
    end = t + 1
    seen = before.valid[:, :end].any(1)
    for i in np.flatnonzero(seen):
        (j,) = np.flatnonzero(after.track_id == before.track_id[i])
        what = f"{where}: track {before.track_id[i]}"
        assert np.array_equal(before.valid[i, :end], after.valid[j, :end]), f"{what}: valid"
        assert np.allclose(_global_xy(before)[i, :end], _global_xy(after)[j, :end], atol=1e-3), f"{what}: xy"
        for name in ("heading", "velocity", "size", "z"):
            a, b = getattr(before, name)[i, :end], getattr(after, name)[j, :end]
            assert np.allclose(a, b, atol=1e-5), f"{what}: {name} up to step {t} depends on later steps"
        assert before.object_type[i] == after.object_type[j]
    if before.sdc_index >= 0:
        assert before.track_id[before.sdc_index] == after.track_id[after.sdc_index]
    points_before = before.points[:, :2].astype(np.float64) + before.origin
    points_after = after.points[:, :2].astype(np.float64) + after.origin
    assert np.allclose(points_before, points_after, atol=1e-3), f"{where}: map"
    assert np.array_equal(before.polyline_type, after.polyline_type)
    assert np.array_equal(before.signal_lane, after.signal_lane), f"{where}: signal lanes"
    assert np.array_equal(before.signal_valid[:end], after.signal_valid[:end]), f"{where}: signal_valid"
    assert np.array_equal(before.signal_state[:end], after.signal_state[:end]), f"{where}: signal_state"
    stop_before = before.signal_stop_point[:, :2].astype(np.float64) + before.origin
    stop_after = after.signal_stop_point[:, :2].astype(np.float64) + after.origin
    assert np.allclose(stop_before, stop_after, atol=1e-3), f"{where}: signal stop points depend on later steps"


@pytest.mark.parametrize("t", CUTS)
@pytest.mark.parametrize("fmt", FORMATS)
def test_nothing_after_t_reaches_the_arrays_up_to_t(fmt: str, t: int, tmp_path: Path) -> None:
    tracks = synthetic_tracks()
    changed = perturb_after(tracks, t)
    before = _by_id(list(read(write_format(fmt, tmp_path / "before", tracks), format=fmt)))
    after = _by_id(list(read(write_format(fmt, tmp_path / "after", changed), format=fmt)))
    assert before and before.keys() == after.keys()
    compared = 0
    for sid, sc in before.items():
        local = t - _first_step(sc)
        if local < 0:
            continue  # a window starting after t may differ entirely
        assert_same_up_to(sc, after[sid], min(local, sc.num_steps - 1), f"{fmt} {sid}")
        compared += 1
    assert compared >= 1


def test_the_perturbation_reaches_the_readers(tmp_path: Path) -> None:
    """The test above can fail: the perturbed scene differs after t, in every format."""
    tracks = synthetic_tracks()
    t = CUTS[0]
    changed = perturb_after(tracks, t)
    assert PEDESTRIAN_STARTS > t
    for fmt in FORMATS:
        before = list(read(write_format(fmt, tmp_path / fmt / "before", tracks), format=fmt))[0]
        after = list(read(write_format(fmt, tmp_path / fmt / "after", changed), format=fmt))[0]
        i = int(np.flatnonzero(before.track_id == after.track_id[0])[0])
        later = slice(t - _first_step(before) + 1, None)
        assert not np.allclose(before.heading[i, later], after.heading[0, later]), fmt
        assert after.num_tracks == before.num_tracks + 1 or fmt == "interaction", fmt
