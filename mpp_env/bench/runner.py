"""Closed-loop evaluation of benchmark agents on the same held-out scenarios and seeds, in the batched env.

Every agent drives the same scenario list (by default the first N of the store's held-out split: the
last 20% of its ids, the split `train/` holds out, see `heldout_ids`) under the same seeds, from each
scenario's current_index to the end of its log (or its first collision / offroad exit). Seed 0
controls the sdc (what the policies were trained on); seed k > 0 controls a `tracks_to_predict`
vehicle drawn with that seed, the same one for every agent. Per scenario and seed it records the
episode metrics of mpp_env.metrics.closed_loop and the return; per scenario they are averaged over seeds.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpp_env.bench.agents import AgentSpec, CheckpointMissingError, LoadedAgent, build_agent
from mpp_env.data.scenario import Scenario

# Report name -> episode metric of the env (info["metric_<name>"]); `return` is the summed reward.
METRICS = {
    "collision_rate": "collision",
    "offroad_rate": "offroad",
    "progress_ratio": "progress_ratio",
    "goal_rate": "goal_reached",
    "log_divergence": "log_divergence",
    "infeasible_rate": "infeasible_rate",
    "return": None,
}
HOLDOUT_FRACTION = 0.2  # the share of the store's ids, taken from the end, that training never sees


@dataclass
class BenchConfig:
    """What every agent is evaluated on: data, held-out scenarios, seeds, sim agents, env options."""

    data: Any = "default"  # a store path / dataset name, a ScenarioStore, or a list of Scenarios
    scenarios: int = 20  # the first N held-out scenarios (0: all of them)
    seeds: int = 1
    sim_agents: str = "log"
    holdout_fraction: float = HOLDOUT_FRACTION  # 0: every scenario of `data` is evaluated
    scenario_ids: Sequence[str] | None = None  # overrides the held-out selection
    predictor: Any = "default"  # forecasts for agents that read them (and predictor sim agents)
    num_envs: int = 32  # scenes stepped together
    terminate_on: tuple[str, ...] = ("collision", "offroad")
    device: str = "cpu"
    env_options: dict[str, Any] = field(default_factory=dict)


@dataclass
class AgentResult:
    """One agent's values per metric, [scenarios, seeds], and how long its evaluation took."""

    name: str
    values: dict[str, np.ndarray]
    wall_s: float

    def per_scenario(self) -> dict[str, np.ndarray]:
        """Each metric averaged over seeds: [scenarios]."""
        return {k: v.mean(1) for k, v in self.values.items()}


@dataclass
class BenchResult:
    """Every agent's result on the same scenarios, and the agents that could not run (name -> why)."""

    config: BenchConfig
    scenario_ids: list[str]
    agents: dict[str, AgentResult]
    missing: dict[str, str]
    wall_s: float = 0.0


def heldout_ids(ids: Sequence[str], holdout_fraction: float = HOLDOUT_FRACTION) -> list[str]:
    """The last `holdout_fraction` of `ids` in store order (at least one): train.common.split_ids' held-out part."""
    ids = list(ids)
    if holdout_fraction <= 0:
        return ids
    n_hold = max(int(round(len(ids) * holdout_fraction)), 1 if len(ids) > 1 else 0)
    if n_hold >= len(ids):
        raise ValueError(f"holdout_fraction {holdout_fraction} leaves no training scenario out of {len(ids)}")
    return ids[len(ids) - n_hold:]


def benchmark_scenarios(cfg: BenchConfig) -> list[Scenario]:
    """The scenarios every agent drives, in order."""
    from mpp_env.envs.config import ScenarioSource

    source = ScenarioSource(cfg.data)
    ids = list(cfg.scenario_ids) if cfg.scenario_ids is not None else heldout_ids(source.ids, cfg.holdout_fraction)
    if cfg.scenario_ids is None and cfg.scenarios:
        ids = ids[: cfg.scenarios]
    if not ids:
        raise ValueError(f"data {source.name}: no scenarios to benchmark")
    return [source.get(i) for i in ids]


def make_env(cfg: BenchConfig, agent: LoadedAgent, scenarios: list[Scenario], num_envs: int, controlled: str = "sdc",
             render_mode: str | None = None) -> Any:
    """The batched MPPReplay (autoreset off) this agent is evaluated in: forecasts only where it reads them."""
    from gymnasium.vector import AutoresetMode

    from mpp_env.envs.vector import make_vec

    needs_predictor = agent.uses_prediction or cfg.sim_agents == "predictor"
    options = {**cfg.env_options, **(agent.env_options or {})}
    return make_vec(num_envs, data=scenarios, predictor=cfg.predictor if needs_predictor else None,
                    observation={"prediction": bool(agent.uses_prediction)}, sim_agents=cfg.sim_agents,
                    agent=controlled, terminate_on=tuple(cfg.terminate_on), autoreset_mode=AutoresetMode.DISABLED,
                    render_mode=render_mode, **options)


def _reset(env: Any, ids: list[str], seed: int) -> tuple[dict[str, Any], dict[str, Any]]:
    # Reset twice with the same seed (as train.policy_eval.reset_to): the first load of a fresh engine can
    # start a slot from a stale controlled pose; the second load of the same scenarios is exact.
    env.reset(seed=seed, options={"scenarios": ids})
    return env.reset(seed=seed, options={"scenarios": ids})


def _chunk_seed(seed: int, chunk: int) -> int:
    return 1_000_003 * seed + chunk


def evaluate_agent(cfg: BenchConfig, agent: LoadedAgent, scenarios: list[Scenario]) -> AgentResult:
    """Drive every scenario under every seed with `agent`; values [scenarios, seeds] per metric."""
    start = time.perf_counter()
    s_count, n = len(scenarios), min(cfg.num_envs, len(scenarios))
    values = {k: np.zeros((s_count, cfg.seeds)) for k in METRICS}
    ids = [sc.scenario_id for sc in scenarios]
    for seed in range(cfg.seeds):
        env = make_env(cfg, agent, scenarios, n, "sdc" if seed == 0 else "random")
        for chunk_index, lo in enumerate(range(0, s_count, n)):
            chunk = ids[lo: lo + n]
            rows = _drive(env, agent, chunk + [chunk[-1]] * (n - len(chunk)), _chunk_seed(seed, chunk_index), None)
            for k in METRICS:
                values[k][lo: lo + len(chunk), seed] = rows[k][: len(chunk)]
        env.close()
    return AgentResult(agent.spec.name, values, time.perf_counter() - start)


def _drive(env: Any, agent: LoadedAgent, ids: list[str], seed: int,
           on_frame: Callable[[Any], None] | None) -> dict[str, np.ndarray]:
    """One episode per scene of the env; the episode metrics at each scene's first end, and its return."""
    n = env.num_envs
    obs, info = _reset(env, ids, seed)
    ended = np.zeros(n, bool)
    returns = np.zeros(n)
    final = {k: np.zeros(n) for k in METRICS}
    if on_frame is not None:
        on_frame(env)
    while not ended.all():
        action = agent.controller(env, obs, info)
        obs, reward, terminated, truncated, info = env.step(action)
        returns += np.where(ended, 0.0, reward)
        now = (terminated | truncated) & ~ended
        if on_frame is not None:
            on_frame(env)
        for k, metric in METRICS.items():
            value = returns if metric is None else np.asarray(info[f"metric_{metric}"], np.float64)
            final[k] = np.where(now, value, final[k])
        ended |= now
        if bool(env.engine.state.done.all()) and not ended.all():  # every log ended: nothing left to step
            raise RuntimeError(f"scenes {np.nonzero(~ended)[0].tolist()} reached the log's end without truncation")
    return final


def run_benchmark(cfg: BenchConfig, specs: Sequence[AgentSpec], log: Callable[[str], None] | None = None
                  ) -> BenchResult:
    """Evaluate each agent of `specs` on the same scenarios and seeds; missing checkpoints are recorded, not run."""
    from mpp_env.envs.prediction import PredictorUnavailableError

    say = log or (lambda text: print(text, file=sys.stderr, flush=True))
    start = time.perf_counter()
    scenarios = benchmark_scenarios(cfg)
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ValueError(f"agent names must be unique, got {names}")
    say(f"bench: {len(specs)} agents x {len(scenarios)} scenarios x {cfg.seeds} seeds, sim agents {cfg.sim_agents}")
    results: dict[str, AgentResult] = {}
    missing: dict[str, str] = {}
    for spec in specs:
        try:
            agent = build_agent(spec, cfg.device)
            result = evaluate_agent(cfg, agent, scenarios)
        except (CheckpointMissingError, PredictorUnavailableError) as e:
            missing[spec.name] = str(e)
            say(f"bench: {spec.name}: MISSING: {e}")
            continue
        results[spec.name] = result
        means = "  ".join(f"{k} {v.mean():.3f}" for k, v in result.values.items())
        say(f"bench: {spec.name} ({result.wall_s:.1f} s): {means}")
    return BenchResult(cfg, [sc.scenario_id for sc in scenarios], results, missing, time.perf_counter() - start)


def render_episode(cfg: BenchConfig, spec: AgentSpec, scenario: Scenario, seed: int = 0) -> list[np.ndarray]:
    """RGB frames of one agent driving one scenario (the benchmark's episode for that seed)."""
    agent = build_agent(spec, cfg.device)
    frames: list[np.ndarray] = []
    env = make_env(cfg, agent, [scenario], 1, "sdc" if seed == 0 else "random", render_mode="rgb_array")
    _drive(env, agent, [scenario.scenario_id], _chunk_seed(seed, 0), lambda e: frames.append(e.render()[0]))
    env.close()
    return frames
