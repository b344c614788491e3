"""EnvConfig: every option of the MPPReplay environments in one dataclass, and data sources."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpp_env.data.scenario import Scenario
from mpp_env.data.store import ScenarioStore
from mpp_env.envs.reward import DEFAULT_REWARD, REWARD_TERMS
from mpp_env.metrics import closed_loop as cl

OBSERVATION_PARTS = ("ego", "agents", "road", "route", "traffic_lights", "prediction", "log_position")
# Parts a user must ask for: `log_position` appends where the log puts the controlled vehicle NOW to `ego`, the
# expert's timed plan (for imitation studies only: a policy that follows it never needs a forecast).
OFF_BY_DEFAULT = ("log_position",)
# The reward's terms and default weights live in reward.py (imported here for the option checks).
TERMINATIONS = ("collision", "offroad", "goal")
# What becomes of the tracks not valid at the episode's first step (they enter the log later): `replay` (they appear
# where and when the log has them and replay it, as in Waymax) or `remove` (they never exist, as in GPUDrive and
# PufferDrive, which create only the entities valid at the first step).
LATE_ENTRANTS = ("replay", "remove")


# Integer options and their smallest allowed value; positive real options.
DEFAULT_FORECAST_HORIZON = 30  # steps of forecast observed when forecast_horizon is not given
_INT_OPTIONS = {"forecast_horizon": 1, "forecast_every": 1, "max_agents": 1, "max_road_segments": 1,
                "max_traffic_lights": 0, "route_points": 1, "road_candidates": 1, "max_controlled": 1}
_POSITIVE_OPTIONS = ("route_spacing", "goal_radius", "max_lane_distance")


def _is_finite_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def check_int_option(name: str, value: Any, low: int) -> None:
    """An integer option: a whole number (numpy integers too, not bool or 2.5) of at least `low`."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise ValueError(f"{name} must be a whole number of at least {low}, got {value!r}")


@dataclass
class EnvConfig:
    """Options of MPPReplay (single, vector and multi-agent): see the MPPReplay docstring for each."""

    data: Any = "default"
    predictor: Any = "default"
    agent: str | int = "sdc"
    sim_agents: str = "log"
    late_entrants: str = "replay"
    dynamics: Any = "bicycle"
    reward: dict[str, float] = field(default_factory=dict)
    observation: dict[str, bool] = field(default_factory=dict)
    forecast_horizon: int | None = None  # None: the predictor's horizon, at most DEFAULT_FORECAST_HORIZON
    forecast_every: int = 1
    max_agents: int = 8
    max_road_segments: int = 64
    max_traffic_lights: int = 8
    route_points: int = 10
    route_spacing: float = 5.0
    terminate_on: Sequence[str] = ("collision", "offroad")
    goal_radius: float = 2.0
    max_lane_distance: float = cl.MAX_LANE_DISTANCE
    road_candidates: int = 256
    max_controlled: int = 32
    render_mode: str | None = None

    def __post_init__(self) -> None:
        for name in ("reward", "observation"):
            value = getattr(self, name)
            if not isinstance(value, dict):
                raise ValueError(f"{name} must be a dict of name -> value, e.g. "
                                 f"{name}={{'{'prediction' if name == 'observation' else 'collision'}': "
                                 f"{'False' if name == 'observation' else '-5.0'}}}, got {value!r}")
        self.reward, self.observation = dict(self.reward), dict(self.observation)  # the caller's dicts stay theirs
        bad_flags = {k: v for k, v in self.observation.items() if not isinstance(v, bool | np.bool_)}
        if bad_flags:
            raise ValueError(f"observation values must be True or False, got {bad_flags}")
        bad_weights = {k: v for k, v in self.reward.items() if not _is_finite_number(v)}
        if bad_weights:
            raise ValueError(f"reward weights must be finite numbers, got {bad_weights}")
        for name, low in _INT_OPTIONS.items():
            if not (name == "forecast_horizon" and self.forecast_horizon is None):
                check_int_option(name, getattr(self, name), low)
        for name in _POSITIVE_OPTIONS:
            value = getattr(self, name)
            if not _is_finite_number(value) or value <= 0:
                raise ValueError(f"{name} must be a finite number above 0, got {value!r}")
        if isinstance(self.terminate_on, str):
            raise ValueError(f"terminate_on must be a list of {', '.join(TERMINATIONS)}, got the string "
                             f"{self.terminate_on!r} (write terminate_on=({self.terminate_on!r},))")
        unknown = set(self.reward) - set(REWARD_TERMS)
        if unknown:
            raise ValueError(f"unknown reward terms {sorted(unknown)}; known: {', '.join(REWARD_TERMS)}")
        unknown = set(self.observation) - set(OBSERVATION_PARTS)
        if unknown:
            raise ValueError(f"unknown observation parts {sorted(unknown)}; known: {', '.join(OBSERVATION_PARTS)}")
        bad = set(self.terminate_on) - set(TERMINATIONS)
        if bad:
            raise ValueError(f"unknown terminate_on {sorted(bad)}; known: {', '.join(TERMINATIONS)}")
        if self.sim_agents not in ("log", "idm", "constant_velocity", "predictor"):
            raise ValueError(f"unknown sim_agents {self.sim_agents!r}; use log, idm, constant_velocity or predictor")
        if self.late_entrants not in LATE_ENTRANTS:
            raise ValueError(f"unknown late_entrants {self.late_entrants!r}; use {' or '.join(LATE_ENTRANTS)}")
        self.road_candidates = max(self.road_candidates, 2 * self.max_road_segments)

    @property
    def reward_weights(self) -> dict[str, float]:
        return {**DEFAULT_REWARD, **self.reward}

    def part(self, name: str) -> bool:
        return bool(self.observation.get(name, name not in OFF_BY_DEFAULT))


class ScenarioSource:
    """Uniform random access to a ScenarioStore, a store path / dataset name, or a list of Scenarios."""

    def __init__(self, data: Any):
        if isinstance(data, ScenarioSource):
            self._items: Any = data._items
            self.ids = data.ids
            self.name = data.name
            self._index = data._index
            return
        if isinstance(data, Scenario):
            data = [data]
        if isinstance(data, ScenarioStore):
            self._items, self.ids, self.name = data, list(data.ids), str(data.path)
        elif isinstance(data, str | os.PathLike):
            store = ScenarioStore(data)
            self._items, self.ids, self.name = store, list(store.ids), str(data)
        elif isinstance(data, Sequence) and all(isinstance(s, Scenario) for s in data):
            self._items, self.ids, self.name = list(data), [s.scenario_id for s in data], "<scenarios>"
        else:
            raise TypeError(f"data must be a store path, dataset name, ScenarioStore or Scenario list, got {data!r}")
        if not self.ids:
            raise ValueError(f"data {self.name}: no scenarios")
        self._index = {sid: i for i, sid in enumerate(self.ids)}

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, i: int) -> Scenario:
        return self._items[i]

    def index_of(self, scenario_id: str) -> int:
        if scenario_id not in self._index:
            raise KeyError(f"data {self.name}: no scenario {scenario_id!r}")
        return self._index[scenario_id]

    def get(self, scenario_id: str) -> Scenario:
        if scenario_id not in self._index:
            raise KeyError(f"data {self.name}: no scenario {scenario_id!r}")
        return self._items[self._index[scenario_id]]
