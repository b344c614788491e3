"""EnvConfig: every option of the MPPReplay environments in one dataclass, and data sources."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from mpp_env.data.scenario import Scenario
from mpp_env.data.store import ScenarioStore

OBSERVATION_PARTS = ("ego", "agents", "road", "route", "traffic_lights", "prediction", "log_position")
# Parts a user must ask for: `log_position` appends where the log puts the controlled vehicle NOW to `ego`, the
# expert's timed plan (for imitation studies only: a policy that follows it never needs a forecast).
OFF_BY_DEFAULT = ("log_position",)
REWARD_TERMS = ("progress", "collision", "offroad", "log_divergence", "comfort", "goal")
# Reward = sum of weight x term. Terms: progress (metres along the logged route this step),
# collision / offroad (1 when it happens), log_divergence (metres from the logged position),
# comfort (|jerk| in m/s^3, clipped at 50), goal (1 on the step the goal is first reached).
DEFAULT_REWARD = {
    "progress": 0.1,
    "collision": -5.0,
    "offroad": -2.0,
    "log_divergence": -0.02,
    "comfort": -0.002,
    "goal": 5.0,
}
TERMINATIONS = ("collision", "offroad", "goal")


@dataclass
class EnvConfig:
    """Options of MPPReplay (single, vector and multi-agent): see the MPPReplay docstring for each."""

    data: Any = "default"
    predictor: Any = "default"
    agent: str | int = "sdc"
    sim_agents: str = "log"
    dynamics: Any = "bicycle"
    reward: dict[str, float] = field(default_factory=dict)
    observation: dict[str, bool] = field(default_factory=dict)
    forecast_horizon: int = 30
    forecast_every: int = 1
    max_agents: int = 8
    max_road_segments: int = 64
    max_traffic_lights: int = 8
    route_points: int = 10
    route_spacing: float = 5.0
    terminate_on: Sequence[str] = ("collision", "offroad")
    goal_radius: float = 2.0
    max_lane_distance: float = 3.0
    road_candidates: int = 256
    max_controlled: int = 32
    render_mode: str | None = None

    def __post_init__(self) -> None:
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
        if self.forecast_every < 1 or self.forecast_horizon < 1:
            raise ValueError("forecast_every and forecast_horizon must be at least 1")
        if self.max_agents < 1 or self.max_road_segments < 1:
            raise ValueError("max_agents and max_road_segments must be at least 1")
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
