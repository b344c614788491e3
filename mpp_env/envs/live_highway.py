"""PredictionObservation: a live highway-env simulation observed the way MPPReplay observes a log.

highway-env's own reactive traffic (IDM / MOBIL vehicles) keeps driving; each step this wrapper turns
its live vehicles and lanes into a canonical Scenario with the converter the synthetic logs use
(`mpp_env.data.formats.highway_env`: right-handed frame, y mirrored), loads it into a one-scene
SceneBatch and builds MPPReplay's observation Dict from it, `prediction` included (the same
predictor, fed a rolling 10 Hz history of the live vehicles). Rewards, terminations and actions are
highway-env's own. highway-env and torch are imported only when a wrapper is built.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np

from mpp_env.data.enums import ObjectType
from mpp_env.data.formats import highway_env as hwc
from mpp_env.data.scenario import Scenario

HISTORY_HZ = 10  # the predictor's (and MPPReplay's) step rate
MAP_SPACING = 1.5  # m between map polyline points, as in the synthetic logs


class LiveHistory:
    """Rolling history of a highway-env road's vehicles, one frame per 1/HISTORY_HZ s, stable track indices."""

    def __init__(self, length: int):
        self.frames: deque[tuple[np.ndarray, dict[str, np.ndarray]]] = deque(maxlen=length)
        self.track_of: dict[int, int] = {}
        self._alive: dict[int, Any] = {}  # holds recorded vehicles so that their id() stays theirs

    def clear(self) -> None:
        self.frames.clear()
        self.track_of.clear()
        self._alive.clear()

    def record(self, vehicles: list[Any]) -> None:
        """Append one frame of `vehicles` (canonical states via the shared converter)."""
        for v in vehicles:
            if id(v) not in self.track_of:
                self.track_of[id(v)] = len(self.track_of)
                self._alive[id(v)] = v
        index = np.array([self.track_of[id(v)] for v in vehicles], np.int64)
        self.frames.append((index, hwc.vehicle_states(vehicles)))

    @property
    def num_tracks(self) -> int:
        return len(self.track_of)


class PredictionObservation(gym.Wrapper):
    """Observe a highway-env env (highway, merge, roundabout, intersection, ...) as MPPReplay does.

    Args: `env` a highway-env environment; `predictor` as for MPPReplay (`default`, a checkpoint path,
    a MultiPathPP model, or None for no `prediction`); `observation` parts to switch off; `max_agents`
    (K), `max_road_segments` (P), `forecast_horizon` and the other EnvConfig fields. The env's
    simulation frequency is raised to a multiple of 10 Hz when needed, so that the history is sampled
    at 10 Hz. The ego's "route" is its current lane ahead (at its current speed, at least 5 m/s), its
    "goal" the end of that route. The forecasts are refreshed every step.
    """

    def __init__(self, env: gym.Env, predictor: Any = "default", observation: dict[str, bool] | None = None,
                 max_agents: int = 8, max_road_segments: int = 64, forecast_horizon: int | None = None,
                 route_steps: int = 80, **options: Any):
        super().__init__(env)
        from mpp_env.envs.batch import SceneBatch
        from mpp_env.envs.config import EnvConfig
        from mpp_env.envs.observation import observation_space
        from mpp_env.envs.prediction import make_forecaster

        self.cfg = EnvConfig(predictor=predictor, observation=observation or {}, max_agents=max_agents,
                             max_road_segments=max_road_segments, forecast_horizon=forecast_horizon,
                             forecast_every=1, **options)
        self.forecaster = make_forecaster(self.cfg, predictor)
        self.with_prediction = self.forecaster is not None and self.cfg.part("prediction")
        self.engine = SceneBatch(self.cfg, 1, 1, self.forecaster)
        self.engine.kinematics_from_history = True
        history = int(self.forecaster.model.cfg.features.history_steps) if self.forecaster is not None else 10
        self.history_steps = max(history, 3)  # ego acceleration / yaw rate need two past steps
        self.route_steps = route_steps
        self.observation_space = observation_space(self.cfg, self.forecaster.dims if self.with_prediction else None)
        self.history = LiveHistory(self.history_steps + 1)
        self._episode = 0
        self._road_map: dict[str, np.ndarray] | None = None
        self._road_id: int | None = None
        self._set_frequency()

    # ---- the live simulation ----------------------------------------------------------------
    def _set_frequency(self) -> None:
        """Make the simulation step a whole number of 1/HISTORY_HZ s frames."""
        config = self.env.unwrapped.config
        sim, policy = int(config["simulation_frequency"]), int(config["policy_frequency"])
        if sim % HISTORY_HZ:
            sim = HISTORY_HZ * math.ceil(sim / HISTORY_HZ)
            config["simulation_frequency"] = sim
        if sim % policy:
            raise ValueError(f"{self.env.spec.id if self.env.spec else self.env}: policy_frequency {policy} does not "
                             f"divide simulation_frequency {sim}")
        self._frames_per_record = sim // HISTORY_HZ

    def _hook_road(self) -> None:
        """Record the vehicles after every 1/HISTORY_HZ s of the (new) road's simulation."""
        road = self.env.unwrapped.road
        if getattr(road, "_mpp_recorded", False):
            return
        step, frames = road.step, [0]

        def recorded_step(dt: float, *args: Any, **kwargs: Any) -> Any:
            out = step(dt, *args, **kwargs)
            frames[0] += 1
            if frames[0] % self._frames_per_record == 0:
                self.history.record(list(road.vehicles))
            return out

        road.step = recorded_step
        road._mpp_recorded = True

    def _map(self) -> dict[str, np.ndarray]:
        """The road's canonical polylines, converted once per road (highway-env roads are static)."""
        road = self.env.unwrapped.road
        if self._road_map is None or self._road_id != id(road.network):
            self._road_map = hwc.road_polylines(road, spacing=MAP_SPACING)
            self._road_id = id(road.network)
        return self._road_map

    def _route_ahead(self, ego: Any) -> tuple[np.ndarray, np.ndarray]:
        """The ego's lane centre ahead at its current speed: canonical xy [route_steps, 2] and heading."""
        lane = ego.lane
        s0 = float(lane.local_coordinates(ego.position)[0])
        speed = max(float(ego.speed), 5.0)
        s = s0 + speed / HISTORY_HZ * np.arange(1, self.route_steps + 1)
        pts = hwc.lane_points(lane, s)
        step = np.diff(np.concatenate([np.asarray(ego.position, np.float64)[None], pts]), axis=0)
        xy = hwc.to_canonical_xy(pts)
        return xy, hwc.to_canonical_heading(np.arctan2(step[:, 1], step[:, 0]))

    def _scenario(self) -> tuple[Scenario, int]:
        """The live scene as a Scenario: the 10 Hz history (current step last), the ego's route ahead after it."""
        ego = self.env.unwrapped.vehicle
        if id(ego) not in self.history.track_of or not self.history.frames:
            self.history.record(list(self.env.unwrapped.road.vehicles))
        frames = list(self.history.frames)
        h = self.history_steps + 1
        n, t = self.history.num_tracks, h + self.route_steps
        xy = np.zeros((n, t, 2))
        heading = np.zeros((n, t))
        velocity = np.zeros((n, t, 2))
        size = np.zeros((n, t, 3))
        valid = np.zeros((n, t), bool)
        first = h - len(frames)  # missing early frames stay invalid
        for k, (index, st) in enumerate(frames):
            xy[index, first + k] = st["xy"]
            heading[index, first + k] = st["heading"]
            velocity[index, first + k] = st["velocity"]
            size[index, first + k] = st["size"]
            valid[index, first + k] = True
        sdc = self.history.track_of[id(ego)]
        route_xy, route_heading = self._route_ahead(ego)
        xy[sdc, h:] = route_xy
        heading[sdc, h:] = route_heading
        velocity[sdc, h:] = np.stack([np.cos(route_heading), np.sin(route_heading)], -1) * max(ego.speed, 5.0)
        size[sdc, h:] = size[sdc, h - 1]
        valid[sdc, h:] = True
        sc = Scenario(
            scenario_id=f"highway-env-live-{self._episode}", source=hwc.NAME, dt=1.0 / HISTORY_HZ,
            current_index=h - 1, sdc_index=sdc, xy=xy.astype(np.float32), z=np.zeros((n, t), np.float32),
            heading=heading.astype(np.float32), velocity=velocity.astype(np.float32), size=size.astype(np.float32),
            valid=valid, object_type=np.full(n, int(ObjectType.VEHICLE), np.int8), track_id=np.arange(n),
            tracks_to_predict=np.zeros(0, np.int64), **self._map(),
        )
        return sc, sdc

    def _observation(self, first: bool) -> dict[str, Any]:
        from mpp_env.envs.observation import build_observation
        from mpp_env.envs.replay import unbatch

        sc, sdc = self._scenario()
        self.engine.load([0], [sc], [np.array([sdc])], cacheable=False, new_episode=first)
        return unbatch(build_observation(self.engine, self.with_prediction), 0, 0)

    # ---- gymnasium ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        _, info = self.env.reset(seed=seed, options=options)
        self._episode += 1
        self.history.clear()
        self._hook_road()
        return self._observation(first=True), info

    def step(self, action: Any):
        _, reward, terminated, truncated, info = self.env.step(action)
        self._hook_road()  # a road replaced mid-episode is recorded from now on
        return self._observation(first=False), reward, terminated, truncated, info


def make_highway(env_id: str = "highway-fast-v0", config: dict[str, Any] | None = None,
                 render_mode: str | None = None, **kwargs: Any) -> PredictionObservation:
    """`gymnasium.make(env_id)` of a highway-env env (with `config`) wrapped in PredictionObservation."""
    import highway_env  # noqa: F401  (registers highway-env's ids)

    env = gym.make(env_id, config=config, render_mode=render_mode) if config else gym.make(env_id,
                                                                                          render_mode=render_mode)
    return PredictionObservation(env, **kwargs)
