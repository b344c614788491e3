"""Closed-loop benchmark of driving agents (expert, constant velocity, IDM, prediction-aware and -blind
policies) on held-out scenarios, with bootstrap intervals and a report; `mpp bench` runs it."""

from mpp_env.bench.agents import AgentSpec, CheckpointMissingError, parse_agent
from mpp_env.bench.runner import BenchConfig, BenchResult, heldout_ids, run_benchmark
from mpp_env.bench.stats import bootstrap_ci, paired_difference, summarize

__all__ = [
    "AgentSpec",
    "BenchConfig",
    "BenchResult",
    "CheckpointMissingError",
    "bootstrap_ci",
    "heldout_ids",
    "paired_difference",
    "parse_agent",
    "run_benchmark",
    "summarize",
]
