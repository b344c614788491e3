"""The synthetic dataset: dense IDM/MOBIL traffic recorded from highway-env into a ScenarioStore.

Every vehicle, the recorded ego (the sdc) included, is an `IDMVehicle`; each scene is recorded at
10 Hz for 9.1 s (91 steps, current_index 10) after a 1 s warm-up, with the lanes, road lines and
road edges cropped to the area its vehicles use. Scene i uses seed + i, so the output does not
depend on the number of workers, and a re-run only simulates the scenes missing from the store.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpp_env.data.enums import ObjectType, PolylineType
from mpp_env.data.formats import highway_env as hwc
from mpp_env.data.scenario import Scenario
from mpp_env.data.store import ScenarioStore, ScenarioStoreWriter

SOURCE = hwc.NAME
KINDS = ("highway", "merge", "roundabout", "intersection")
DT = 0.1  # s, one recorded step
NUM_STEPS = 91
CURRENT_INDEX = 10
WARMUP_STEPS = 10  # simulated before the first recorded step, so no track starts from a spawn transient
SIM_SUBSTEPS = 1  # highway-env simulation steps per recorded step (simulation_frequency = SIM_SUBSTEPS / DT)
MAP_MARGIN = 25.0  # m around the vehicles' extent kept in the map
MAP_SPACING = 1.5  # m between polyline points
MIN_TRAVEL = 1.0  # m of path a track must cover to be predicted
SPAWN_CLEARANCE = 20.0  # m from any vehicle for an inflow vehicle to appear

# The IDM constants that IntersectionEnv overwrites on the class for everyone; restored per scene.
_IDM_CLASS_CONSTANTS = ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "TIME_WANTED", "DELTA")


@dataclass(frozen=True)
class SceneKind:
    """How one kind of scene is built: env class, its config, lane type, and the inflow of new vehicles."""

    env_class: str
    config: dict[str, Any]
    lane_type: PolylineType
    # (lane index, spawn speed, destination node or None): inflow points at lane starts.
    inflow: tuple[tuple[tuple[str, str, int], float, str | None], ...] = ()
    inflow_probability: float = 0.0  # per inflow point and recorded step
    extra_vehicles: Callable[[Any, np.random.Generator], None] | None = field(default=None, compare=False)


_BASE_CONFIG = {
    "simulation_frequency": round(SIM_SUBSTEPS / DT),
    "policy_frequency": round(1 / DT),
    "other_vehicles_type": "highway_env.vehicle.behavior.IDMVehicle",
    "neighbour_vehicles_connected_lanes": True,
    "show_trajectories": False,
}
_ROUNDABOUT_EXITS = ("exr", "sxr", "nxr", "wxr")
_RING = ("se", "ex", "ee", "nx", "ne", "wx", "we", "sx")


def _ramp_vehicles(env: Any, rng: np.random.Generator) -> None:
    """Merge: a few more vehicles on the access ramp (the env places only one)."""
    lane = env.road.network.get_lane(("j", "k", 0))
    for s in rng.choice(np.arange(10.0, lane.length - 10.0, 18.0), size=3, replace=False):
        _spawn(env, ("j", "k", 0), float(s), 20.0 + rng.uniform(-2, 2), None, target_speed=30.0)


def _roundabout_vehicles(env: Any, rng: np.random.Generator) -> None:
    """Roundabout: vehicles on the ring and the access roads, each with a random exit."""
    graph = env.road.network.graph
    ring = [(a, b, i) for a in _RING for b in graph[a] if b in _RING for i in range(len(graph[a][b]))]
    access = [(f"{d}er", f"{d}es", 0) for d in "senw"]
    candidates = ring + access * 3  # access roads are long: weight them up
    for _ in range(90):
        lane_index = candidates[int(rng.integers(len(candidates)))]
        lane = env.road.network.get_lane(lane_index)
        speed = (11.0 if lane_index in ring else 14.0) + rng.normal()
        _spawn(env, lane_index, float(rng.uniform(0, lane.length)), speed, "*", clearance=15.0)


def scene_kinds(kind: str, rng: np.random.Generator) -> SceneKind:
    """The SceneKind of `kind`, with per-scene variation (lane count, density) drawn from `rng`."""
    if kind == "highway":
        return SceneKind(
            "highway_env.envs.highway_env:HighwayEnv",
            {
                "lanes_count": int(rng.integers(3, 5)),
                "vehicles_count": int(rng.integers(24, 33)),
                "vehicles_density": float(rng.uniform(1.3, 1.8)),
                "ego_spacing": 1.5,
            },
            PolylineType.LANE_FREEWAY,
        )
    if kind == "merge":
        lanes = int(rng.integers(2, 4))
        return SceneKind(
            "highway_env.envs.merge_env:MergeGenericEnv",
            {"lanes_count": lanes, "vehicles_count": 9 * lanes, "after_merge_length": 300},
            PolylineType.LANE_FREEWAY,
            inflow=tuple((("a", "b", i), 28.0, None) for i in range(lanes)) + ((("j", "k", 0), 20.0, None),),
            inflow_probability=0.06,
            extra_vehicles=_ramp_vehicles,
        )
    if kind == "roundabout":
        return SceneKind(
            "highway_env.envs.roundabout_env:RoundaboutGenericEnv",
            # The env's own spawner packs vehicles 7 m apart, which crash at once; ours keeps clearance.
            {"vehicles_count": 0, "incoming_vehicle_destination": None},
            PolylineType.LANE_SURFACE_STREET,
            inflow=tuple(((f"{d}er", f"{d}es", 0), 14.0, "*") for d in "senw"),
            inflow_probability=0.05,
            extra_vehicles=_roundabout_vehicles,
        )
    if kind == "intersection":
        return SceneKind(
            "highway_env.envs.intersection_env:IntersectionEnv",
            {"initial_vehicle_count": 24, "spawn_probability": 0.6, "destination": None},  # ego exit at random
            PolylineType.LANE_SURFACE_STREET,
            inflow_probability=0.4,  # through the env's own `_spawn_vehicle` (random routes)
        )
    raise ValueError(f"unknown scene kind {kind!r}; known: {', '.join(KINDS)}")


def _spawn(
    env: Any,
    lane_index: tuple[str, str, int],
    longitudinal: float,
    speed: float,
    destination: str | None,
    target_speed: float | None = None,
    clearance: float = SPAWN_CLEARANCE,
) -> Any:
    """Put an IDM vehicle on a lane if no vehicle is within `clearance` m; returns it, or None."""
    from highway_env.vehicle.behavior import IDMVehicle

    road = env.road
    lane = road.network.get_lane(lane_index)
    spot = lane.position(longitudinal, 0.0)
    if any(np.linalg.norm(v.position - spot) < clearance for v in road.vehicles):
        return None
    vehicle = IDMVehicle.make_on_lane(road, lane_index, longitudinal=longitudinal, speed=speed)
    if destination == "*":
        destination = str(env.np_random.choice(_ROUNDABOUT_EXITS))
    if destination is not None:
        vehicle.plan_route_to(destination)
    if target_speed is not None:
        vehicle.target_speed = target_speed
    vehicle.randomize_behavior()
    road.vehicles.append(vehicle)
    return vehicle


# ---- one scene -----------------------------------------------------------------------------
_ENVS: dict[str, Any] = {}
_IDM_DEFAULTS: dict[str, Any] = {}


def _env(env_class: str) -> Any:
    """One env per class and process, reused across scenes (construction costs a reset)."""
    env = _ENVS.get(env_class)
    if env is None:
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import importlib

        from highway_env.vehicle.behavior import IDMVehicle

        if not _IDM_DEFAULTS:
            _IDM_DEFAULTS.update({k: getattr(IDMVehicle, k) for k in _IDM_CLASS_CONSTANTS})
        module, name = env_class.split(":")
        env = _ENVS[env_class] = getattr(importlib.import_module(module), name)(config=dict(_BASE_CONFIG))
    return env


def _reset(kind: str, seed: int) -> tuple[Any, SceneKind]:
    """A freshly reset env for (kind, seed) with its ego replaced by an IDM/MOBIL vehicle."""
    from highway_env.vehicle.behavior import IDMVehicle

    spec = scene_kinds(kind, np.random.default_rng([seed, KINDS.index(kind)]))
    env = _env(spec.env_class)
    for name, value in _IDM_DEFAULTS.items():
        setattr(IDMVehicle, name, value)
    env.configure({**_BASE_CONFIG, **spec.config})
    env.reset(seed=seed)
    road = env.road
    if spec.extra_vehicles is not None:
        spec.extra_vehicles(env, np.random.default_rng([seed, 99]))
    if kind == "roundabout":  # the env always routes its ego to the north exit
        env.vehicle.plan_route_to(_ROUNDABOUT_EXITS[int(np.random.default_rng([seed, 98]).integers(4))])
    ego = IDMVehicle.create_from(env.vehicle)
    # The env's ego targets its action space's speeds; drive at the traffic's pace instead.
    speeds = [v.target_speed for v in road.vehicles if v is not env.vehicle and getattr(v, "target_speed", None)]
    if speeds:
        ego.target_speed = float(np.median(speeds))
    ego.randomize_behavior()
    road.vehicles[road.vehicles.index(env.vehicle)] = ego
    env.controlled_vehicles = [ego]
    return env, spec


def _inflow(env: Any, spec: SceneKind, kind: str) -> None:
    """New vehicles entering at the lane starts, each point with `inflow_probability` a step."""
    if kind == "intersection":
        env._spawn_vehicle(longitudinal=0.0, spawn_probability=spec.inflow_probability)
        return
    for lane_index, speed, destination in spec.inflow:
        if env.np_random.uniform() < spec.inflow_probability:
            _spawn(env, lane_index, 0.0, speed + env.np_random.normal(), destination)


def _remove_departed(env: Any) -> None:
    """Vehicles that drove off the end of the network or crashed leave the scene (the ego never does).

    Crashed vehicles would otherwise sit jolted in the lane and draw others into a pile-up; their
    tracks end (valid False) at the last step before the crash.
    """
    ego = env.vehicle
    env.road.vehicles = [v for v in env.road.vehicles if v is ego or (v.on_road and not v.crashed)]


def _no_reversing(env: Any) -> None:
    """IDM brakes a stopped vehicle into negative speed (highway-env allows reversing); clamp it at 0."""
    for v in env.road.vehicles:
        if v.speed < 0.0:
            v.speed = 0.0


def simulate_scene(kind: str, seed: int) -> Scenario:
    """Simulate and record one scene of `kind` from `seed`; the returned Scenario is validated."""
    env, spec = _reset(kind, seed)
    road = env.road
    track_of: dict[int, int] = {}
    steps: list[tuple[np.ndarray, dict[str, np.ndarray]]] = []
    ego_id = id(env.vehicle)
    keep_alive: list[Any] = []  # holds recorded vehicles so their id() stays unique
    for step in range(WARMUP_STEPS + NUM_STEPS):
        if step > 0:
            _inflow(env, spec, kind)
            _remove_departed(env)
        road.act()
        if step >= WARMUP_STEPS:
            vehicles = list(road.vehicles)
            for v in vehicles:
                if id(v) not in track_of:
                    track_of[id(v)] = len(track_of)
                    keep_alive.append(v)
            index = np.array([track_of[id(v)] for v in vehicles], np.int64)
            steps.append((index, hwc.vehicle_states(vehicles)))
        for sub in range(SIM_SUBSTEPS):
            if sub:
                road.act()
            road.step(DT / SIM_SUBSTEPS)
            _no_reversing(env)
    return _scenario(kind, seed, env, spec, steps, len(track_of), track_of[ego_id])


def _scenario(
    kind: str,
    seed: int,
    env: Any,
    spec: SceneKind,
    steps: list[tuple[np.ndarray, dict[str, np.ndarray]]],
    num_tracks: int,
    sdc: int,
) -> Scenario:
    """Assemble recorded steps into a canonical Scenario with the map cropped around the tracks."""
    n, t = num_tracks, len(steps)
    xy = np.zeros((n, t, 2))
    heading = np.zeros((n, t))
    velocity = np.zeros((n, t, 2))
    size = np.zeros((n, t, 3))
    valid = np.zeros((n, t), bool)
    for k, (index, states) in enumerate(steps):
        xy[index, k] = states["xy"]
        heading[index, k] = states["heading"]
        velocity[index, k] = states["velocity"]
        size[index, k] = states["size"]
        valid[index, k] = True
    origin = xy[sdc, CURRENT_INDEX].copy()
    points = xy[valid]
    bounds = (*(points.min(0) - MAP_MARGIN), *(points.max(0) + MAP_MARGIN))
    road_map = hwc.road_polylines(env.road, bounds, lane_type=spec.lane_type, spacing=MAP_SPACING)
    road_map["points"][:, :2] -= origin.astype(np.float32)
    local = np.where(valid[..., None], xy - origin, 0.0)
    path = np.linalg.norm(np.diff(xy, axis=1), axis=-1).sum(1)
    predict = np.flatnonzero(valid.all(1) & (path > MIN_TRAVEL)).astype(np.int32)
    scenario = Scenario(
        scenario_id=scenario_id(kind, seed),
        source=SOURCE,
        dt=DT,
        current_index=CURRENT_INDEX,
        sdc_index=sdc,
        xy=local,
        z=np.zeros((n, t)),
        heading=heading,
        velocity=velocity,
        size=size,
        valid=valid,
        object_type=np.full(n, int(ObjectType.VEHICLE)),
        track_id=np.arange(n),
        tracks_to_predict=predict,
        origin=origin,
        metadata={"kind": kind, "seed": int(seed)},
        **road_map,
    )
    return scenario.validate()


def scenario_id(kind: str, seed: int) -> str:
    return f"{SOURCE}-{kind}-{seed}"


def scene_plan(num_scenes: int, seed: int, kinds: Sequence[str]) -> list[tuple[str, int]]:
    """(kind, seed) of scene i = (kinds[i % len(kinds)], seed + i)."""
    return [(kinds[i % len(kinds)], seed + i) for i in range(num_scenes)]


# ---- the dataset ---------------------------------------------------------------------------
def _simulate_task(task: tuple[str, int]) -> Scenario:
    return simulate_scene(*task)


def _simulate_all(tasks: list[tuple[str, int]], workers: int) -> Iterator[Scenario]:
    """Scenes in task order, from `workers` spawned processes (in this process when workers <= 1)."""
    if workers <= 1 or len(tasks) <= 1:
        for task in tasks:
            yield simulate_scene(*task)
        return
    with mp.get_context("spawn").Pool(min(workers, len(tasks))) as pool:
        yield from pool.imap(_simulate_task, tasks, chunksize=1)


def generate_dataset(
    num_scenes: int,
    out: str | os.PathLike[str],
    seed: int = 0,
    kinds: Iterable[str] = KINDS,
    workers: int | None = None,
    codec: str = "raw",
) -> ScenarioStore:
    """Record `num_scenes` highway-env scenes into the store at `out` (resuming it) and open it.

    Raises StoreError when `out` is a non-empty folder that is not a ScenarioStore.
    """
    from tqdm import tqdm

    kinds = tuple(kinds)
    if not kinds:
        raise ValueError("no scene kinds given")
    for kind in kinds:
        if kind not in KINDS:
            raise ValueError(f"unknown scene kind {kind!r}; known: {', '.join(KINDS)}")
    if num_scenes < 0:
        raise ValueError(f"num_scenes must be >= 0, got {num_scenes}")
    plan = scene_plan(num_scenes, seed, kinds)
    with ScenarioStoreWriter(Path(out), shard_size=64, codec=codec, info={"source": SOURCE}) as writer:
        missing = [task for task in plan if scenario_id(*task) not in writer]
        workers = (os.cpu_count() or 1) if workers is None else workers
        with tqdm(total=len(plan), initial=len(plan) - len(missing), desc="highway-env scenes", unit="scene") as bar:
            for scenario in _simulate_all(missing, workers):
                writer.add(scenario)
                bar.update(1)
    return ScenarioStore(out)
