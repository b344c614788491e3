"""Helpers shared by several test modules (pytest puts tests/ on sys.path: `from helpers import ...`)."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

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


# ---- synthetic inputs of every reader's format (causality and format-detection tests) --------------
SYNTHETIC_STEPS = 60  # AV2 needs 50 observed steps; INTERACTION cuts two 41-frame windows from 60 frames
SYNTHETIC_TYPES = ("vehicle", "vehicle", "pedestrian", "cyclist", "vehicle")
SYNTHETIC_SIZES = {"vehicle": (4.6, 1.9, 1.5), "pedestrian": (0.7, 0.7, 1.8), "cyclist": (1.9, 0.7, 1.7)}
PEDESTRIAN_STARTS = 30  # the pedestrian stands still until this step, then walks


def synthetic_tracks(seed: int = 0, steps: int = SYNTHETIC_STEPS) -> dict:
    """Global track arrays (x/y around (1000, 2000), 10 Hz) and one signal, from which every format's file is written.

    Track 0 is the SDC; track 4 is seen from step 5 to step 55 only; the pedestrian (track 2) stands
    still until PEDESTRIAN_STARTS. Keys: xy [N,T,2], velocity [N,T,2], heading [N,T], size [N,T,3],
    valid [N,T], types (names), ids, and signal_state [T], signal_stop [T,3] of lane 100.
    """
    rng = np.random.default_rng(seed)
    n, dt = len(SYNTHETIC_TYPES), 0.1
    speed = np.array([8.0, 6.0, 1.2, 4.0, 7.0]) * rng.uniform(0.9, 1.1, n)
    direction = rng.uniform(-np.pi, np.pi, n)
    turn = rng.uniform(-0.02, 0.02, n)
    heading = direction[:, None] + turn[:, None] * np.arange(steps)
    velocity = speed[:, None, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    velocity[2, :PEDESTRIAN_STARTS] = 0.0
    start = np.array([1000.0, 2000.0]) + rng.uniform(-30, 30, (n, 2))
    xy = start[:, None] + np.cumsum(velocity * dt, axis=1)
    valid = np.ones((n, steps), bool)
    valid[4, :5] = valid[4, 56:] = False
    size = np.array([SYNTHETIC_SIZES[t] for t in SYNTHETIC_TYPES])[:, None, :].repeat(steps, 1)
    signal_state = np.where(np.arange(steps) < 20, 4, 6)  # WOMD codes: LANE_STATE_STOP, then GO
    signal_stop = np.tile([1010.0, 2000.0, 0.0], (steps, 1))
    return {"xy": xy, "velocity": velocity, "heading": heading, "size": size, "valid": valid,
            "types": list(SYNTHETIC_TYPES), "ids": list(range(101, 101 + n)), "signal_state": signal_state,
            "signal_stop": signal_stop}


def perturb_after(tracks: dict, t: int, seed: int = 1) -> dict:
    """A copy of `tracks` in which everything after step t differs: states, sizes, signal, validity.

    Track 4 loses its steps after t, a new track appears after t, the pedestrian walks another way.
    """
    rng = np.random.default_rng(seed)
    out = {k: (v.copy() if isinstance(v, np.ndarray) else list(v)) for k, v in tracks.items()}
    later = slice(t + 1, None)
    out["xy"][:, later] += rng.uniform(-5, 5, out["xy"][:, later].shape)
    out["velocity"][:, later] = -out["velocity"][:, later] + rng.uniform(-1, 1, out["velocity"][:, later].shape)
    out["heading"][:, later] += 1.0
    out["size"][:, later] *= 1.2
    out["signal_state"][later] = 5  # CAUTION
    out["signal_stop"][later] += [3.0, -2.0, 0.5]
    out["valid"][4, later] = False
    steps = out["valid"].shape[1]
    newcomer = {"xy": out["xy"][1:2] + 7.0, "velocity": out["velocity"][1:2], "heading": out["heading"][1:2],
                "size": out["size"][1:2], "valid": np.arange(steps)[None] > t}
    for key, value in newcomer.items():
        out[key] = np.concatenate([out[key], value])
    out["types"].append("vehicle")
    out["ids"].append(999)
    return out


def _lane_points() -> np.ndarray:
    return np.array([[950.0, 2000.0, 0.0], [1010.0, 2000.0, 0.0], [1050.0, 2000.0, 0.0]])


def write_womd(path, tracks: dict, current: int = 10):
    """A one-scenario WOMD TFRecord (full schema): tracks, one lane, its signal state at every step."""
    from mpp_env.data.formats.tfrecord import write_records
    from mpp_env.data.formats.womd_schema import scenario_class

    msg = scenario_class("full")()
    msg.scenario_id, msg.current_time_index, msg.sdc_track_index = "synthetic", current, 0
    steps = tracks["valid"].shape[1]
    msg.timestamps_seconds.extend((np.arange(steps) * 0.1).tolist())
    codes = {"vehicle": 1, "pedestrian": 2, "cyclist": 3}
    for i, kind in enumerate(tracks["types"]):
        track = msg.tracks.add(id=tracks["ids"][i], object_type=codes[kind])
        for s in range(steps):
            ok = bool(tracks["valid"][i, s])
            (x, y), (vx, vy) = (tracks["xy"][i, s], tracks["velocity"][i, s]) if ok else ((0, 0), (0, 0))
            length, width, height = tracks["size"][i, s] if ok else (0, 0, 0)
            track.states.add(center_x=x, center_y=y, center_z=0.0, length=length, width=width, height=height,
                             heading=tracks["heading"][i, s] if ok else 0.0, velocity_x=vx, velocity_y=vy, valid=ok)
    msg.tracks_to_predict.add(track_index=1, difficulty=1)
    lane = msg.map_features.add(id=100).lane
    lane.type = 2
    for x, y, z in _lane_points():
        lane.polyline.add(x=x, y=y, z=z)
    for s in range(steps):
        x, y, z = tracks["signal_stop"][s]
        state = msg.dynamic_map_states.add().lane_states.add(lane=100, state=int(tracks["signal_state"][s]))
        state.stop_point.x, state.stop_point.y, state.stop_point.z = x, y, z
    return write_records(path, [msg.SerializeToString()])


def write_scenarionet(path, tracks: dict, current: int = 10, protocol: int = 4):
    """A ScenarioNet description pickle as the Waymo converter writes it, defaultdict metadata included."""
    import pickle
    from collections import defaultdict

    steps = tracks["valid"].shape[1]
    names = ["ego" if i == 0 else str(tid) for i, tid in enumerate(tracks["ids"])]
    description = {
        "id": "synthetic", "version": "v1", "length": steps,
        "metadata": {"ts": np.arange(steps, dtype=np.float32) * np.float32(0.1), "sdc_id": "ego", "dataset": "waymo",
                     "current_time_index": current, "objects_of_interest": [],
                     "number_summary": {"num_moving_objects_each_type": defaultdict(int, {"VEHICLE": 3}),
                                        "object_types": set(tracks["types"]), "map_height_diff": np.float32(0.0)}},
        "tracks": {name: {"type": kind.upper(), "metadata": {"object_id": name}, "state": {
            "position": np.concatenate([tracks["xy"][i], np.zeros((steps, 1))], 1).astype(np.float32),
            "heading": tracks["heading"][i].astype(np.float32), "velocity": tracks["velocity"][i].astype(np.float32),
            "valid": tracks["valid"][i], "length": tracks["size"][i, :, 0:1], "width": tracks["size"][i, :, 1:2],
            "height": tracks["size"][i, :, 2:3]}} for i, (name, kind) in enumerate(zip(names, tracks["types"]))},
        "map_features": {"100": {"type": "LANE_SURFACE_STREET", "polyline": _lane_points()}},
        "dynamic_map_states": {"100": {"type": "TRAFFIC_LIGHT", "lane": "100", "stop_point": tracks["signal_stop"][0],
                                       "state": {"object_state": [
                                           {4: "LANE_STATE_STOP", 5: "LANE_STATE_CAUTION", 6: "LANE_STATE_GO"}[int(c)]
                                           for c in tracks["signal_state"]]}}},
    }
    with open(path, "wb") as f:
        pickle.dump(description, f, protocol=protocol)
    return path


def write_gpudrive(path, tracks: dict, nocturne: bool = False):
    """A GPUDrive scene JSON (or, with `nocturne`, a Nocturne one: degrees, no scenario_id or metadata)."""
    import json

    sentinel = -10000.0
    objects = []
    for i, kind in enumerate(tracks["types"]):
        ok = tracks["valid"][i]
        heading = np.degrees(tracks["heading"][i]) if nocturne else tracks["heading"][i]
        objects.append({
            "id": tracks["ids"][i], "type": kind, "length": float(tracks["size"][i, 0, 0]),
            "width": float(tracks["size"][i, 0, 1]), "height": float(tracks["size"][i, 0, 2]),
            "position": [{"x": float(x), "y": float(y), "z": 0.0} if v else {"x": sentinel, "y": sentinel, "z": 0.0}
                         for (x, y), v in zip(tracks["xy"][i], ok)],
            "velocity": [{"x": float(x), "y": float(y)} if v else {"x": sentinel, "y": sentinel}
                         for (x, y), v in zip(tracks["velocity"][i], ok)],
            "heading": [float(h) if v else sentinel for h, v in zip(heading, ok)], "valid": ok.tolist(),
            "goalPosition": {"x": 0.0, "y": 0.0}})
    names = {4: "stop", 5: "caution", 6: "go"}
    steps = tracks["valid"].shape[1]
    scene = {"name": "synthetic", "objects": objects,
             "roads": [{"id": 100, "type": "lane", "map_element_id": 2,
                        "geometry": [{"x": x, "y": y, "z": z} for x, y, z in _lane_points()]}],
             "tl_states": {"100": {"state": [names[int(c)] for c in tracks["signal_state"]],
                                   "x": tracks["signal_stop"][:, 0].tolist(), "y": tracks["signal_stop"][:, 1].tolist(),
                                   "z": tracks["signal_stop"][:, 2].tolist(), "time_index": list(range(steps))}}}
    if not nocturne:
        scene["scenario_id"] = "synthetic"
        scene["metadata"] = {"sdc_track_index": 0, "tracks_to_predict": [{"track_index": 1}], "objects_of_interest": []}
    path.write_text(json.dumps(scene))
    return path


def write_av2(folder, tracks: dict):
    """An AV2 scenario folder: scenario_<id>.parquet (observed rows only) and log_map_archive_<id>.json."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    folder.mkdir(parents=True, exist_ok=True)
    sid = "synthetic"
    track, step = np.nonzero(tracks["valid"])
    names = ["AV" if i == 0 else str(tid) for i, tid in enumerate(tracks["ids"])]
    category = np.where(track == 1, 3, 2)
    table = pa.table({
        "track_id": [names[i] for i in track], "object_type": [tracks["types"][i] for i in track],
        "object_category": category, "timestep": step, "position_x": tracks["xy"][track, step, 0],
        "position_y": tracks["xy"][track, step, 1], "heading": tracks["heading"][track, step],
        "velocity_x": tracks["velocity"][track, step, 0], "velocity_y": tracks["velocity"][track, step, 1],
        "scenario_id": [sid] * len(track), "focal_track_id": [names[1]] * len(track), "city": ["austin"] * len(track)})
    pq.write_table(table, folder / f"scenario_{sid}.parquet")
    lane = _lane_points()

    def boundary(dy: float) -> list:
        return [{"x": x, "y": y + dy, "z": z} for x, y, z in lane]

    archive = {"lane_segments": {"100": {"id": 100, "lane_type": "VEHICLE", "left_lane_boundary": boundary(1.8),
                                         "right_lane_boundary": boundary(-1.8), "left_lane_mark_type": "SOLID_WHITE",
                                         "right_lane_mark_type": "SOLID_WHITE", "successors": [], "predecessors": []}},
               "pedestrian_crossings": {}, "drivable_areas": {}}
    (folder / f"log_map_archive_{sid}.json").write_text(json.dumps(archive))
    return folder


def write_interaction(folder, tracks: dict):
    """An INTERACTION scene folder: vehicle/pedestrian track CSVs (frames from 1) and a one-lanelet .osm map.

    Vehicles and cyclists go in the vehicle CSV ('car', 'bicycle'), pedestrians in the pedestrian CSV;
    positions are shifted into the map's frame (metres from the map's lat/lon (0, 0)).
    """
    folder.mkdir(parents=True, exist_ok=True)
    shift = np.array([-1000.0, -2000.0])
    vehicle = ["track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width"]
    pedestrian = ["track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy"]
    for i, kind in enumerate(tracks["types"]):
        for s in np.flatnonzero(tracks["valid"][i]):
            (x, y), (vx, vy) = tracks["xy"][i, s] + shift, tracks["velocity"][i, s]
            row = f"{tracks['ids'][i]},{s + 1},{(s + 1) * 100},"
            if kind == "pedestrian":
                pedestrian.append(f"P{row}pedestrian/bicycle,{x:.3f},{y:.3f},{vx:.3f},{vy:.3f}")
            else:
                length, width = tracks["size"][i, s, :2]
                agent = "car" if kind == "vehicle" else "bicycle"
                vehicle.append(f"{row}{agent},{x:.3f},{y:.3f},{vx:.3f},{vy:.3f},{tracks['heading'][i, s]:.3f},"
                               f"{length:.2f},{width:.2f}")
    (folder / "vehicle_tracks_000.csv").write_text("\n".join(vehicle) + "\n")
    (folder / "pedestrian_tracks_000.csv").write_text("\n".join(pedestrian) + "\n")
    degrees = 1.0 / 111319.49  # ~1 m of latitude/longitude near (0, 0)
    nodes = {1: (-1.8, -50.0), 2: (-1.8, 50.0), 3: (1.8, -50.0), 4: (1.8, 50.0)}  # (y, x) in metres
    xml = ["<?xml version='1.0' encoding='UTF-8'?>", "<osm version='0.6'>"]
    xml += [f"  <node id='{k}' lat='{y * degrees:.10f}' lon='{x * degrees:.10f}' />" for k, (y, x) in nodes.items()]
    for way, refs in ((10, (3, 4)), (11, (1, 2))):
        xml += [f"  <way id='{way}'>"] + [f"    <nd ref='{r}' />" for r in refs]
        xml += ["    <tag k='type' v='line_thin' />", "    <tag k='subtype' v='solid' />", "  </way>"]
    xml += ["  <relation id='20'>", "    <member type='way' ref='10' role='left' />",
            "    <member type='way' ref='11' role='right' />", "    <tag k='type' v='lanelet' />",
            "    <tag k='subtype' v='road' />", "  </relation>", "</osm>"]
    (folder / "map.osm").write_text("\n".join(xml) + "\n")
    return folder


# format name -> (writer into a folder, what `read` takes): each writes the tracks' scene in that format
def write_format(fmt: str, folder, tracks: dict):
    """Write `tracks` in format `fmt` under `folder`; the path to read (a file, or the scene folder)."""
    from pathlib import Path

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if fmt == "womd":
        return write_womd(folder / "synthetic.tfrecord", tracks)
    if fmt == "scenarionet":
        return write_scenarionet(folder / "sd_synthetic.pkl", tracks)
    if fmt in ("gpudrive", "nocturne"):
        return write_gpudrive(folder / "synthetic.json", tracks, nocturne=fmt == "nocturne")
    if fmt == "av2":
        return write_av2(folder / "synthetic", tracks)
    if fmt == "interaction":
        return write_interaction(folder / "scene", tracks)
    raise ValueError(f"no synthetic writer for {fmt!r}")


def tiny_predictor(horizon: int = 20, seed: int = 0):
    """The `small` predictor cut down (one head, 6 anchors, top-k modes), untrained, in eval mode: env tests
    step quickly with it."""
    import dataclasses

    import torch

    from mpp_env.predictor import MultiPathPP, PredictorConfig

    torch.manual_seed(seed)
    cfg = dataclasses.replace(PredictorConfig.preset("small"), num_heads=1, num_anchors=6, aggregation="topk",
                              horizon=horizon)
    return MultiPathPP(cfg).eval()


def modules_loaded_after(code: str, modules: tuple[str, ...]) -> list[bool]:
    """Whether each of `modules` is imported after running `code` in a fresh interpreter (import-cost tests)."""
    import subprocess
    import sys

    probe = f"{code}\nimport sys\nprint(*[m in sys.modules for m in {list(modules)!r}])"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout.split()
    return [word == "True" for word in out]


def load_benchmark(name: str) -> ModuleType:
    """benchmarks/<name>.py as a module of that name (the scripts are not a package), for tests of their parts."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
