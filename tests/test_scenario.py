"""Scenario: validation catches each class of bad value; frame helpers are exact inverses."""

from __future__ import annotations

import numpy as np
import pytest

from mpp_env.data import PolylineType, Scenario, ScenarioError, polylines_from_list
from mpp_env.data.random_scenario import random_scenario


@pytest.fixture
def scenario() -> Scenario:
    return random_scenario(0, num_tracks=12, num_steps=20, num_map_points=400, num_polylines=20, num_signals=3)


def test_random_scenario_is_valid(scenario: Scenario) -> None:
    assert scenario.validate() is scenario
    assert scenario.num_tracks == 12 and scenario.num_steps == 20
    assert scenario.num_polylines == 20 and scenario.num_map_points == 400


def test_arrays_are_coerced_to_canonical_dtypes() -> None:
    sc = random_scenario(1, num_tracks=3, num_steps=5, num_map_points=10, num_polylines=2, num_signals=0)
    assert sc.xy.dtype == np.float32 and sc.origin.dtype == np.float64
    assert sc.valid.dtype == bool and sc.object_type.dtype == np.int8
    assert sc.signal_state.shape == (5, 0)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda s: {"xy": _poke(s.xy, (2, 3, 1), np.nan)}, r"field 'xy' has a non-finite value .* index \(2, 3, 1\)"),
        (lambda s: {"velocity": _poke(s.velocity, (0, 0, 0), np.inf)}, r"field 'velocity' has a non-finite"),
        (lambda s: {"points": _poke(s.points, (7, 2), -np.inf)}, r"field 'points' has a non-finite .* \(7, 2\)"),
        (lambda s: {"heading": s.heading[:, :-1]}, r"field 'heading' axis 1 has size 19, but T=20"),
        (lambda s: {"valid": s.valid[:-1]}, r"field 'valid' axis 0 has size 11, but N=12"),
        (lambda s: {"size": s.size[..., :2]}, r"field 'size' axis 2 has size 2, expected 3"),
        (lambda s: {"object_type": s.object_type[:, None]}, r"field 'object_type' has 2 dims"),
        (lambda s: {"current_index": 20}, r"'current_index' = 20 outside \[0, 20\)"),
        (lambda s: {"sdc_index": 12}, r"'sdc_index' = 12 outside \[-1, 12\)"),
        (lambda s: {"tracks_to_predict": np.array([0, 15])}, r"'tracks_to_predict' = 15 at index \(1,\)"),
        (lambda s: {"polyline_type": _poke(s.polyline_type, (4,), 99)}, r"'polyline_type' = 99 at index \(4,\)"),
        (lambda s: {"polyline_length": _poke(s.polyline_length, (19,), 400)}, r"polyline_start \+ polyline_len"),
        (lambda s: {"polyline_length": _poke(s.polyline_length, (3,), 0)}, r"'polyline_length' = 0 at index \(3,\)"),
        (lambda s: {"lane_edges": np.array([[0, 20, 0]])}, r"'lane_edges\[:, :2\]' = 20"),
        (lambda s: {"signal_lane": np.array([0, 1, 25])}, r"'signal_lane' = 25 at index \(2,\)"),
        (lambda s: {"signal_state": _poke(s.signal_state, (4, 1), 9)}, r"'signal_state' = 9 at index \(4, 1\)"),
        (lambda s: {"dt": 0.0}, r"'dt' must be positive"),
        (lambda s: {"object_type": _poke(s.object_type, (5,), 7)}, r"'object_type' = 7 at index \(5,\)"),
    ],
)
def test_validate_names_field_and_index(scenario: Scenario, change, message: str) -> None:
    bad = scenario.replace(**change(scenario))
    with pytest.raises(ScenarioError, match=message) as info:
        bad.validate()
    assert "random-0" in str(info.value)


def _poke(arr: np.ndarray, index: tuple[int, ...], value: float) -> np.ndarray:
    out = np.array(arr, copy=True)
    out[index] = value
    return out


def test_in_agent_frame_puts_agent_at_origin_heading_x(scenario: Scenario) -> None:
    agent = int(np.flatnonzero(scenario.valid[:, scenario.current_index])[0])
    local = scenario.in_agent_frame(agent)
    np.testing.assert_allclose(local.xy[agent, scenario.current_index], 0.0, atol=1e-3)
    assert abs(local.heading[agent, scenario.current_index]) < 1e-5
    # Back to the global frame recovers the original positions and headings.
    back = local.in_frame(scenario.origin, 0.0)
    v = scenario.valid
    np.testing.assert_allclose(back.xy[v], scenario.xy[v], atol=2e-3)
    np.testing.assert_allclose(np.cos(back.heading[v] - scenario.heading[v]), 1.0, atol=1e-5)
    np.testing.assert_allclose(back.points, scenario.points, atol=2e-3)
    # Velocities keep their magnitude under the rotation.
    np.testing.assert_allclose(
        np.linalg.norm(local.velocity[v], axis=-1), np.linalg.norm(scenario.velocity[v], axis=-1), rtol=1e-5, atol=1e-5
    )


def test_agent_pose_rejects_invalid_step(scenario: Scenario) -> None:
    valid = scenario.valid.copy()
    valid[2, 4] = False
    with pytest.raises(ScenarioError, match="agent 2 is not valid at step 4"):
        scenario.replace(valid=valid).agent_pose(2, 4)


def test_polylines_from_list_flattens_and_drops_empty() -> None:
    flat = polylines_from_list(
        [np.zeros((3, 2)), np.zeros((0, 2)), np.ones((2, 3))],
        [PolylineType.LANE_FREEWAY, PolylineType.CROSSWALK, PolylineType.ROAD_EDGE_BOUNDARY],
        ids=[10, 11, 12],
    )
    assert flat["points"].shape == (5, 3)
    np.testing.assert_array_equal(flat["polyline_start"], [0, 3])
    np.testing.assert_array_equal(flat["polyline_length"], [3, 2])
    np.testing.assert_array_equal(flat["polyline_id"], [10, 12])
    np.testing.assert_array_equal(flat["polyline_type"], [PolylineType.LANE_FREEWAY, PolylineType.ROAD_EDGE_BOUNDARY])
