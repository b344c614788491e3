"""Closed-loop evaluation of benchmark agents on the same held-out scenarios and seeds, in the batched env.

Every agent drives the same scenario list (by default the first N of the store's held-out split: the
last 20% of its ids, the split `train/` holds out, see `heldout_ids`) under the same seeds, from each
scenario's current_index to the end of its log (or its first collision / offroad exit). Seed 0
controls the sdc (what the policies were trained on); seed k > 0 controls a `tracks_to_predict`
vehicle drawn with that seed, the same one for every agent. Per scenario and seed it records the
episode metrics of mpp_env.metrics.closed_loop and the return; per scenario they are averaged over seeds.

A forecast-reading agent is also driven under each forecast arm of `BenchConfig.forecasts` (its
`prediction` observation replaced, see mpp_env.bench.forecast_arms), reported as `NAME[ARM]`; during its
intact episodes every arm's action on the same states is computed too (open-loop `action_delta`). An
agent that is a group of training-seed checkpoints is evaluated once per checkpoint: values
[training_seeds, scenarios, seeds]. Every scene is tagged with its kind and `interactive`
(mpp_env.metrics.interaction) for the per-stratum report. `data="bench"` is the benchmark set of
mpp_env.data.bench_set (generated on first use), all of it held out.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpp_env.bench.agents import AgentSpec, CheckpointMissingError, LoadedAgent, build_agent, check_available
from mpp_env.bench.forecast_arms import ActionDeltaProbe, ForecastArmController, arm_name, parse_arms
from mpp_env.data.bench_set import BENCH_NAME
from mpp_env.data.scenario import Scenario
from mpp_env.data.splits import split_ids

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


class ScenarioCountError(ValueError):
    """More scenarios were asked for than the data holds out (never silently capped)."""


@dataclass
class BenchConfig:
    """What every agent is evaluated on: data, held-out scenarios, seeds, sim agents, forecast arms, env options."""

    data: Any = "default"  # a store path / dataset name (`bench`: the benchmark set), a ScenarioStore, or Scenarios
    scenarios: int = 20  # the first N held-out scenarios (0: all of them; more than there are: an error)
    seeds: int = 1
    sim_agents: str = "log"
    holdout_fraction: float | None = None  # None: 0 for `bench` (all held out), else HOLDOUT_FRACTION
    scenario_ids: Sequence[str] | None = None  # overrides the held-out selection
    predictor: Any = "default"  # forecasts for agents that read them (and predictor sim agents)
    num_envs: int = 32  # scenes stepped together
    terminate_on: tuple[str, ...] = ("collision", "offroad")
    device: str = "cpu"
    env_options: dict[str, Any] = field(default_factory=dict)
    forecasts: tuple[str, ...] = ("intact",)  # forecast arms of forecast-reading agents (intact always runs)
    arm_seed: int = 0  # seeds the `shuffled` arm's permutations

    def holdout(self) -> float:
        """The held-out fraction in effect."""
        if self.holdout_fraction is not None:
            return float(self.holdout_fraction)
        return 0.0 if _is_bench(self.data) else HOLDOUT_FRACTION


@dataclass
class AgentResult:
    """One agent's values per metric, [scenarios, seeds] ([training_seeds, scenarios, seeds] for a group of
    checkpoints), how long its evaluation took, and its forecast arm."""

    name: str
    values: dict[str, np.ndarray]
    wall_s: float
    arm: str = "intact"
    base: str = ""  # the agent's name without the arm

    @property
    def training_seeds(self) -> int:
        """Checkpoints the values come from (1 for a single one)."""
        v = next(iter(self.values.values()))
        return int(v.shape[0]) if v.ndim == 3 else 1

    @property
    def grouped(self) -> bool:
        """Whether the values carry a training-seed axis."""
        return next(iter(self.values.values())).ndim == 3

    def per_scenario(self) -> dict[str, np.ndarray]:
        """Each metric averaged over seeds (and training seeds): [scenarios]."""
        return {k: v.mean(-1).reshape(-1, v.shape[-2]).mean(0) for k, v in self.values.items()}

    def per_training_seed(self) -> dict[str, np.ndarray]:
        """Each metric averaged over seeds, per training seed: [training_seeds, scenarios] (1 row if single)."""
        return {k: v.mean(-1).reshape(-1, v.shape[-2]) for k, v in self.values.items()}


@dataclass
class BenchResult:
    """Every agent's result on the same scenarios, the agents that could not run (name -> why), each scene's
    tags and strata (name -> scenario indices), and each forecast agent's open-loop forecast use."""

    config: BenchConfig
    scenario_ids: list[str]
    agents: dict[str, AgentResult]
    missing: dict[str, str]
    wall_s: float = 0.0
    tags: list[dict[str, Any]] = field(default_factory=list)
    strata: dict[str, list[int]] = field(default_factory=dict)
    forecast_use: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)


def _is_bench(data: Any) -> bool:
    return isinstance(data, str) and data == BENCH_NAME


def resolve_data(data: Any, generate: bool = False, log: Callable[[str], None] | None = None) -> Any:
    """`data` itself, or for `bench` the benchmark set's store (made first with `generate` when missing)."""
    if not _is_bench(data):
        return data
    from mpp_env.data.bench_set import bench_store

    return bench_store(generate=generate, log=log)


def heldout_ids(ids: Sequence[str], holdout_fraction: float = HOLDOUT_FRACTION) -> list[str]:
    """The last `holdout_fraction` of `ids` in store order: the held-out part of the trainers' split
    (`mpp_env.data.splits.split_ids`); every id when the fraction is 0 or there is a single id."""
    ids = list(ids)
    if holdout_fraction <= 0 or len(ids) < 2:
        return ids
    return split_ids(ids, holdout_fraction)[1]


def benchmark_scenarios(cfg: BenchConfig, log: Callable[[str], None] | None = None) -> list[Scenario]:
    """The scenarios every agent drives, in order (ScenarioCountError when more are asked for than held out)."""
    from mpp_env.data.bench_set import bench_ids
    from mpp_env.envs.config import ScenarioSource

    source = ScenarioSource(resolve_data(cfg.data, generate=True, log=log))
    if cfg.scenario_ids is not None:
        ids = list(cfg.scenario_ids)
    else:
        pool = bench_ids() if _is_bench(cfg.data) else source.ids
        ids = heldout_ids(pool, cfg.holdout())
        if len(pool) == 1 and cfg.holdout() > 0 and log is not None:
            log(f"data {source.name} holds a single scenario: nothing can be held out, so it is benchmarked "
                "itself (a policy trained on it is scored on its training scene; --holdout-fraction 0 says so)")
        if cfg.scenarios > len(ids):
            name = cfg.data if isinstance(cfg.data, str) else source.name
            raise ScenarioCountError(f"{cfg.scenarios} scenarios asked for, but data {name} holds out only {len(ids)}; "
                                     f"ask for at most {len(ids)} (0: all of them)")
        if cfg.scenarios:
            ids = ids[: cfg.scenarios]
    if not ids:
        raise ValueError(f"data {source.name}: no scenarios to benchmark")
    return [source.get(i) for i in ids]


def scene_strata(scenarios: Sequence[Scenario]) -> tuple[list[dict[str, Any]], dict[str, list[int]]]:
    """Per scene its kind (metadata `kind`, else its source) and interaction tag; strata `kind=K` and
    `interactive=yes|no` -> scenario indices (kinds in order of first appearance)."""
    from mpp_env.metrics.interaction import interaction_tag

    tags: list[dict[str, Any]] = []
    for sc in scenarios:
        tag = interaction_tag(sc)
        kind = str(sc.metadata.get("kind") or sc.source) if isinstance(sc.metadata, dict) else str(sc.source)
        tags.append({"kind": kind, "interactive": tag.interactive, "max_cv_deviation": tag.max_cv_deviation,
                     "min_ttc": tag.min_ttc if np.isfinite(tag.min_ttc) else None, "neighbours": tag.neighbours})
    strata: dict[str, list[int]] = {}
    for i, t in enumerate(tags):
        strata.setdefault(f"kind={t['kind']}", []).append(i)
    for flag in ("yes", "no"):
        rows = [i for i, t in enumerate(tags) if t["interactive"] == (flag == "yes")]
        if rows:
            strata[f"interactive={flag}"] = rows
    return tags, strata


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


def evaluate_agent(cfg: BenchConfig, agent: LoadedAgent, scenarios: list[Scenario],
                   probe: ActionDeltaProbe | None = None) -> AgentResult:
    """Drive every scenario under every seed with `agent`; values [scenarios, seeds] per metric (`probe`
    sees every alive state and action of these episodes)."""
    start = time.perf_counter()
    s_count, n = len(scenarios), min(cfg.num_envs, len(scenarios))
    values = {k: np.zeros((s_count, cfg.seeds)) for k in METRICS}
    ids = [sc.scenario_id for sc in scenarios]
    for seed in range(cfg.seeds):
        env = make_env(cfg, agent, scenarios, n, "sdc" if seed == 0 else "random")
        for chunk_index, lo in enumerate(range(0, s_count, n)):
            chunk = ids[lo: lo + n]
            rows = _drive(env, agent, chunk + [chunk[-1]] * (n - len(chunk)), _chunk_seed(seed, chunk_index), None,
                          probe, len(chunk))
            for k in METRICS:
                values[k][lo: lo + len(chunk), seed] = rows[k][: len(chunk)]
        env.close()
    return AgentResult(agent.spec.name, values, time.perf_counter() - start, base=agent.spec.name)


def _drive(env: Any, agent: LoadedAgent, ids: list[str], seed: int, on_frame: Callable[[Any], None] | None,
           probe: ActionDeltaProbe | None = None, real: int | None = None) -> dict[str, np.ndarray]:
    """One episode per scene of the env; the episode metrics at each scene's first end, and its return.
    `probe(env, obs, info, action, alive)` is called before each step; scenes from `real` on are padding."""
    n = env.num_envs
    obs, info = _reset(env, ids, seed)
    ended = np.zeros(n, bool)
    padding = np.arange(n) >= (n if real is None else real)
    returns = np.zeros(n)
    final = {k: np.zeros(n) for k in METRICS}
    if on_frame is not None:
        on_frame(env)
    while not ended.all():
        action = agent.controller(env, obs, info)
        if probe is not None:
            probe(env, obs, info, action, ~ended & ~padding)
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
    """Evaluate each agent of `specs` (each checkpoint of a group; each forecast arm of a forecast-reading
    agent) on the same scenarios and seeds; missing checkpoints are recorded, not run."""
    from mpp_env.envs.prediction import PredictorUnavailableError

    say = log or (lambda text: print(text, file=sys.stderr, flush=True))
    start = time.perf_counter()
    arms = parse_arms(cfg.forecasts)
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise ValueError(f"agent names must be unique, got {names}")
    scenarios = benchmark_scenarios(cfg, say)
    tags, strata = scene_strata(scenarios)
    interactive = sum(t["interactive"] for t in tags)
    say(f"bench: {len(specs)} agents x {len(scenarios)} scenarios ({interactive} interactive) x {cfg.seeds} seeds, "
        f"sim agents {cfg.sim_agents}, forecast arms {','.join(arms)}")
    results: dict[str, AgentResult] = {}
    missing: dict[str, str] = {}
    forecast_use: dict[str, dict[str, dict[str, Any]]] = {}
    for spec in specs:
        try:
            check_available(spec)
            runs, use = _evaluate_spec(cfg, spec, scenarios, arms)
        except (CheckpointMissingError, PredictorUnavailableError) as e:
            missing[spec.name] = str(e)
            say(f"bench: {spec.name}: MISSING: {e}")
            continue
        for result in runs:
            results[result.name] = result
            means = "  ".join(f"{k} {v.mean():.3f}" for k, v in result.values.items())
            group = f", {result.training_seeds} training seeds" if result.grouped else ""
            say(f"bench: {result.name} ({result.wall_s:.1f} s{group}): {means}")
        if use:
            forecast_use[spec.name] = use
            say(f"bench: {spec.name} forecast use (open-loop mean |action change| vs intact): "
                + "  ".join(f"{arm} {u['action_delta']:.4f}" for arm, u in use.items()))
    return BenchResult(cfg, [sc.scenario_id for sc in scenarios], results, missing, time.perf_counter() - start,
                       tags, strata, forecast_use)


def _evaluate_spec(cfg: BenchConfig, spec: AgentSpec, scenarios: list[Scenario], arms: Sequence[str]
                   ) -> tuple[list[AgentResult], dict[str, dict[str, Any]]]:
    """Results of one agent (per arm, values stacked over a group's checkpoints) and its forecast use per arm."""
    members = spec.members()
    per_arm: dict[str, list[AgentResult]] = {}
    probe: ActionDeltaProbe | None = None
    agent_arms: tuple[str, ...] = ("intact",)
    for i, member in enumerate(members):
        agent = build_agent(member, cfg.device)
        own_arms = tuple(arms) if agent.uses_prediction else ("intact",)  # others ignore --forecasts
        if i == 0:
            agent_arms = own_arms
            probe = ActionDeltaProbe(agent.controller, agent_arms, cfg.arm_seed) if len(agent_arms) > 1 else None
        elif own_arms != agent_arms:
            raise ValueError(f"agent {spec.name!r}: its checkpoints differ in whether they read forecasts")
        if probe is not None:
            probe.base = agent.controller
        per_arm.setdefault("intact", []).append(evaluate_agent(cfg, agent, scenarios, probe))
        for arm in agent_arms[1:]:
            wrapped = dataclasses.replace(agent, controller=ForecastArmController(agent.controller, arm, cfg.arm_seed))
            per_arm.setdefault(arm, []).append(evaluate_agent(cfg, wrapped, scenarios))
    runs = []
    for arm, parts in per_arm.items():
        values = parts[0].values if not spec.group else {k: np.stack([p.values[k] for p in parts]) for k in METRICS}
        runs.append(AgentResult(arm_name(spec.name, arm), values, sum(p.wall_s for p in parts), arm, spec.name))
    return runs, (probe.result() if probe is not None else {})


def render_episode(cfg: BenchConfig, spec: AgentSpec, scenario: Scenario, seed: int = 0) -> list[np.ndarray]:
    """RGB frames of one agent driving one scenario (the benchmark's episode for that seed)."""
    agent = build_agent(spec, cfg.device)
    frames: list[np.ndarray] = []
    env = make_env(cfg, agent, [scenario], 1, "sdc" if seed == 0 else "random", render_mode="rgb_array")
    _drive(env, agent, [scenario.scenario_id], _chunk_seed(seed, 0), lambda e: frames.append(e.render()[0]))
    env.close()
    return frames
