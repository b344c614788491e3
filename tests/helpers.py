"""Helpers shared by several test modules (pytest puts tests/ on sys.path: `from helpers import ...`)."""

from __future__ import annotations

import numpy as np

from mpp_env.data import ObjectType, Scenario, wrap_angle


def assert_physically_consistent(sc: Scenario) -> None:
    """Vehicles above 3 m/s: heading agrees with velocity and displacement; tracks on the map; no sentinels."""
    moving = sc.valid & (sc.object_type == ObjectType.VEHICLE)[:, None] & (np.linalg.norm(sc.velocity, axis=-1) > 3)
    assert moving.sum() > 100
    velocity_dir = np.arctan2(sc.velocity[..., 1], sc.velocity[..., 0])
    assert np.abs(wrap_angle(sc.heading - velocity_dir))[moving].mean() < 0.1
    step = sc.xy[:, 1:] - sc.xy[:, :-1]
    both = moving[:, 1:] & moving[:, :-1]
    mid_heading = sc.heading[:, :-1] + wrap_angle(sc.heading[:, 1:] - sc.heading[:, :-1]) / 2
    displacement_dir = np.arctan2(step[..., 1], step[..., 0])
    assert np.abs(wrap_angle(mid_heading - displacement_dir))[both].mean() < 0.1
    lo, hi = sc.points[:, :2].min(0), sc.points[:, :2].max(0)
    xy = sc.xy[sc.valid]
    assert (xy >= lo).all() and (xy <= hi).all(), "valid positions outside the map's extent"
    for name in ("xy", "z", "heading", "velocity", "size"):
        arr = getattr(sc, name)
        assert not (arr[~sc.valid] != 0).any(), f"{name} of invalid steps is not zero"
        assert np.isfinite(arr).all() and (np.abs(arr) < 5000).all(), f"{name} holds a sentinel"
    assert (np.abs(sc.points[:, :2]) < 5000).all()


def constant_motion_scenario(num_steps: int = 41) -> Scenario:
    """Three vehicles each at its own constant velocity and heading (exact for constant velocity)."""
    velocities = np.array([[10.0, 0.0], [3.0, 4.0], [-2.0, 1.0]])
    t = np.arange(num_steps) * 0.1
    start = np.array([[0.0, 0.0], [20.0, -5.0], [-10.0, 30.0]])
    xy = start[:, None] + velocities[:, None] * t[None, :, None]
    heading = np.repeat(np.arctan2(velocities[:, 1], velocities[:, 0])[:, None], num_steps, 1)
    n = len(velocities)
    return Scenario(
        scenario_id="constant", source="test", dt=0.1, current_index=10, sdc_index=0,
        xy=xy, z=np.zeros((n, num_steps)), heading=heading,
        velocity=np.repeat(velocities[:, None], num_steps, 1), size=np.full((n, num_steps, 3), [4.5, 2.0, 1.5]),
        valid=np.ones((n, num_steps), bool), object_type=np.ones(n), track_id=np.arange(n),
        tracks_to_predict=np.arange(n), origin=np.array([1000.0, -2000.0]),
    ).validate()


def random_gmm(seed: int, b: int = 4, n: int = 24, h: int = 30, step: float = 0.5, offset: float = 0.0,
               sigma_min: float = 0.3, rho_max: float = 0.4):
    """A seeded random input mixture for the aggregation: means [b,n,h,2] (random walks of `step`-scaled
    steps, shifted by `offset`), sigma_x/sigma_y in [sigma_min, sigma_min + 1), rho in [-rho_max, rho_max),
    log-weights [b,n] and headings [b,n,h] (float32 torch tensors)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    means = torch.randn(b, n, h, 2, generator=g).mul(step).cumsum(2) + offset
    sx = torch.rand(b, n, h, generator=g) + sigma_min
    sy = torch.rand(b, n, h, generator=g) + sigma_min
    rho = torch.rand(b, n, h, generator=g) * (2 * rho_max) - rho_max
    logw = torch.randn(b, n, generator=g)
    heads = torch.randn(b, n, h, generator=g)
    return means, sx, sy, rho, logw, heads
