"""The benchmark set (`--data bench`, mpp_env.data.bench_set) and the `interactive` scene tag
(mpp_env.metrics.interaction) on hand-made scenes, and the per-stratum report."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest

from mpp_env.data import bench_set
from mpp_env.data.enums import ObjectType
from mpp_env.data.scenario import Scenario
from mpp_env.metrics.interaction import interaction_tag, time_to_collision

T, START, DT = 61, 10, 0.1


def scene(tracks: list[np.ndarray], sdc: int = 0, scenario_id: str = "hand") -> Scenario:
    """Vehicles (4.5 m x 2 m) along the given xy [T,2] logs; velocity and heading from the motion."""
    xy = np.stack(tracks).astype(np.float64)
    n = len(tracks)
    vel = np.gradient(xy, DT, axis=1)
    speed = np.linalg.norm(vel, axis=-1)
    heading = np.where(speed > 1e-6, np.arctan2(vel[..., 1], vel[..., 0]), 0.0)
    return Scenario(
        scenario_id=scenario_id, source="test", dt=DT, current_index=START, sdc_index=sdc, xy=xy,
        z=np.zeros((n, T)), heading=heading, velocity=vel, size=np.full((n, T, 3), [4.5, 2.0, 1.5]),
        valid=np.ones((n, T), bool), object_type=np.full(n, int(ObjectType.VEHICLE)), track_id=np.arange(n),
        tracks_to_predict=np.arange(n),
    ).validate()


def line(x0: float, v: float, y: float = 0.0, accel: float = 0.0) -> np.ndarray:
    """Along +x from x0 at speed v, accelerating by `accel` from START on (never reversing)."""
    t = (np.arange(T) - START) * DT
    tt = np.maximum(t, 0.0)
    stop = np.inf if accel >= 0 else v / -accel
    tt = np.minimum(tt, stop)
    x = x0 + v * np.minimum(t, 0.0) + v * tt + 0.5 * accel * tt**2
    return np.stack([x, np.full(T, y)], -1)


def test_time_to_collision_roots():
    p, w = np.array([[10.0, 0.0]]), np.array([[-5.0, 0.0]])
    assert time_to_collision(p, w, np.array([2.0]))[0] == pytest.approx(1.6)  # (10 - 2) / 5
    assert time_to_collision(p, -w, np.array([2.0]))[0] == np.inf  # moving apart
    assert time_to_collision(p, np.array([[0.0, 1.0]]), np.array([2.0]))[0] == np.inf  # passes wide
    assert time_to_collision(np.array([[1.0, 0.0]]), w, np.array([2.0]))[0] == 0.0  # already overlapping


def test_interactive_tag_on_hand_made_scenes():
    # Side by side in adjacent lanes at the same speed: neither departs from constant velocity nor closes.
    calm = interaction_tag(scene([line(0, 10), line(-3, 10, 3.7), line(15, 10)]))
    assert not calm.interactive and calm.neighbours == 2 and calm.max_cv_deviation < 0.1 and calm.min_ttc == np.inf
    # The car ahead brakes at 3 m/s^2: 3 s later it is 13.5 m behind its constant-velocity extrapolation.
    brake = interaction_tag(scene([line(0, 10, accel=-3.0), line(20, 10, accel=-3.0)]))
    assert brake.interactive and brake.max_cv_deviation == pytest.approx(13.5, abs=0.3)
    # A parked car 25 m ahead in the sdc's lane: time-to-collision (25 - 4.5) / 10 = 2.05 s now (two discs per
    # box); the sdc brakes to a stop 8 m short of it, but its constant-speed TTC falls a little first.
    parked = interaction_tag(scene([line(0, 10, accel=-4.0), line(25, 0)]))
    assert parked.interactive and parked.max_cv_deviation == 0 and 1.9 < parked.min_ttc < 2.05 + 1e-6
    # The same, and weird motion, beyond 30 m: not a neighbour.
    far = interaction_tag(scene([line(0, 10, accel=-4.0), line(45, 0), line(-40, 10, accel=-5.0)]))
    assert not far.interactive and far.neighbours == 0
    # Relative to another vehicle (the ego argument): the braking car is what the follower sees.
    follower = scene([line(20, 10, accel=-3.0), line(0, 10)])
    assert interaction_tag(follower, ego=1).interactive


def test_scene_strata_kinds_and_tags():
    import dataclasses

    from mpp_env.bench.runner import scene_strata

    calm = scene([line(0, 10), line(-3, 10, 3.7)], scenario_id="calm")
    brake = dataclasses.replace(scene([line(0, 10), line(20, 10, accel=-3.0)], scenario_id="brake"),
                                metadata={"kind": "highway"})
    tags, strata = scene_strata([calm, brake, calm])
    assert [t["kind"] for t in tags] == ["test", "highway", "test"]
    assert strata == {"kind=test": [0, 2], "kind=highway": [1], "interactive=yes": [1], "interactive=no": [0, 2]}


# ---- the benchmark set -----------------------------------------------------------------------------
def test_bench_ids_and_constants():
    ids = bench_set.bench_ids(8)
    assert ids[:4] == [f"highway-env-{k}-{100000 + i}" for i, k in
                       enumerate(("highway", "merge", "roundabout", "intersection"))]
    assert len(set(bench_set.bench_ids())) == bench_set.BENCH_SCENES == 512 and bench_set.BENCH_SEED == 100000


def test_bench_store_path_and_missing(tmp_path, monkeypatch):
    monkeypatch.setenv("MPP_CACHE_DIR", str(tmp_path / "cache"))
    assert bench_set.bench_path() == tmp_path / "cache" / "bench_v1"
    monkeypatch.delenv("MPP_CACHE_DIR")
    assert str(bench_set.bench_path()).endswith(".cache/mpp_env/bench_v1")
    with pytest.raises(bench_set.BenchSetMissingError, match="4 of 4 scenes missing"):
        bench_set.bench_store(path=tmp_path / "none", num_scenes=4)


def test_bench_store_waits_for_another_writer_then_generates_the_same_call(tmp_path, monkeypatch):
    from mpp_env.data import synthetic
    from mpp_env.data.random_scenario import random_scenario
    from mpp_env.data.store import write_store

    root = tmp_path / "bench_v1"
    write_store(root, [random_scenario(0, num_tracks=3, num_steps=20, num_map_points=20, num_polylines=2,
                                       num_signals=1)])  # incomplete, just written: "another process"
    calls = []
    monkeypatch.setattr(synthetic, "generate_dataset", lambda *a, **kw: calls.append((a, kw)))
    said: list[str] = []
    with pytest.raises(bench_set.BenchSetMissingError):  # the fake generator writes nothing
        bench_set.bench_store(generate=True, path=root, num_scenes=4, log=said.append, stale_after_s=0.3,
                              poll_s=0.1)
    assert any("being written by another process" in s for s in said)
    assert calls == [((4, root), {"seed": 100000, "workers": None})]  # as `mpp data generate --seed 100000`


@pytest.fixture(scope="module")
def small_bench(tmp_path_factory):
    """A 4-scene benchmark set (one scene per kind) generated by bench_store into a temporary cache."""
    cache = tmp_path_factory.mktemp("cache")
    with contextlib.redirect_stderr(io.StringIO()):
        store = bench_set.bench_store(generate=True, path=cache / "bench_v1", num_scenes=4, workers=1)
    return cache, store


def test_generated_bench_set_is_complete_and_found(small_bench):
    cache, store = small_bench
    assert store.ids == bench_set.bench_ids(4)
    assert [store[i].metadata["kind"] for i in range(4)] == ["highway", "merge", "roundabout", "intersection"]
    again = bench_set.bench_store(path=cache / "bench_v1", num_scenes=4)  # complete: opened, not generated
    assert again.ids == store.ids


def test_cli_data_bench_all_held_out_with_strata(small_bench, monkeypatch):
    from mpp_env.cli import main

    cache, _ = small_bench
    monkeypatch.setenv("MPP_CACHE_DIR", str(cache))
    monkeypatch.setattr(bench_set, "BENCH_SCENES", 4)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["bench", "agents", "--data", "bench", "--scenarios", "0", "--json", "--agents", "expert",
                   "--forecasts", "intact,cv"])
    assert rc == 0, err.getvalue()
    obj = json.loads(out.getvalue())
    assert obj["scenarios"] == 4 and set(obj["agents"]) == {"expert"}  # all held out; expert ignores forecasts
    assert {f"kind={k}" for k in ("highway", "merge", "roundabout", "intersection")} <= set(obj["strata"])
    assert obj["strata"]["kind=merge"]["scenes"] == 1
    assert set(obj["strata"]["kind=merge"]["expert"]["collision_rate"]) == {"mean", "ci"}
    yes = obj["strata"].get("interactive=yes", {"scenes": 0})["scenes"]
    no = obj["strata"].get("interactive=no", {"scenes": 0})["scenes"]
    assert yes + no == 4 and obj["interactive_scenes"] == yes
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err := io.StringIO()):
        rc = main(["bench", "agents", "--data", "bench", "--scenarios", "5", "--json", "--agents", "expert"])
    assert rc == 2 and "5 scenarios" in err.getvalue() and "only 4" in err.getvalue()
