"""Random but valid Scenarios of a chosen size, for tests and storage/throughput benchmarks."""

from __future__ import annotations

import numpy as np

from mpp_env.data.enums import NUM_POLYLINE_TYPES, ObjectType, SignalState
from mpp_env.data.scenario import Scenario, wrap_angle


def random_scenario(
    seed: int = 0,
    num_tracks: int = 100,
    num_steps: int = 91,
    num_map_points: int = 30_000,
    num_polylines: int = 600,
    num_signals: int = 12,
    scenario_id: str | None = None,
) -> Scenario:
    """A WOMD-sized scenario (by default) of random smooth tracks and random polylines."""
    rng = np.random.default_rng(seed)
    n, t = num_tracks, num_steps
    start = rng.uniform(-100, 100, (n, 1, 2))
    heading0 = rng.uniform(-np.pi, np.pi, (n, 1))
    speed = rng.uniform(0, 15, (n, 1))
    yaw_rate = rng.normal(0, 0.05, (n, 1))
    steps = np.arange(t)[None, :] * 0.1
    heading = heading0 + yaw_rate * steps
    velocity = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[..., None]
    xy = start + np.cumsum(velocity * 0.1, axis=1)
    valid = rng.random((n, t)) > 0.05
    size = np.broadcast_to(np.array([4.5, 2.0, 1.6]), (n, t, 3))
    cuts = np.sort(rng.choice(np.arange(1, num_map_points), num_polylines - 1, replace=False))
    starts = np.concatenate([[0], cuts]).astype(np.int32)
    lengths = np.diff(np.concatenate([starts, [num_map_points]])).astype(np.int32)
    points = np.cumsum(rng.normal(0, 0.5, (num_map_points, 3)), axis=0)
    return Scenario(
        scenario_id=scenario_id or f"random-{seed}",
        source="random",
        dt=0.1,
        current_index=min(10, t - 1),
        sdc_index=0,
        xy=np.where(valid[..., None], xy, 0),
        z=np.zeros((n, t)),
        heading=np.where(valid, wrap_angle(heading), 0),
        velocity=np.where(valid[..., None], velocity, 0),
        size=np.where(valid[..., None], size, 0),
        valid=valid,
        object_type=rng.integers(1, len(ObjectType), n),
        track_id=np.arange(n) + 1000,
        tracks_to_predict=np.arange(min(8, n)),
        origin=rng.uniform(-5000, 5000, 2),
        points=points,
        polyline_start=starts,
        polyline_length=lengths,
        polyline_type=rng.integers(1, NUM_POLYLINE_TYPES, num_polylines),
        polyline_id=np.arange(num_polylines),
        speed_limit=rng.uniform(0, 30, num_polylines),
        lane_edges=np.stack([rng.integers(0, num_polylines, 50), rng.integers(0, num_polylines, 50),
                             rng.integers(0, 4, 50)], -1),
        signal_lane=rng.integers(0, num_polylines, num_signals),
        signal_state=rng.integers(0, len(SignalState), (t, num_signals)),
        signal_stop_point=rng.normal(0, 50, (num_signals, 3)),
        signal_valid=rng.random((t, num_signals)) > 0.2,
        metadata={"kind": "random"},
    )
