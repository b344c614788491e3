"""benchmarks/pool_bench_runs.py: one training seed's agents merged from separate runs, refused where ambiguous."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import load_benchmark


def _module():
    return load_benchmark("pool_bench_runs")


def _run(path: Path, agents: dict[str, float], ids: tuple[str, ...] = ("a", "b")) -> str:
    path.mkdir()
    per_agent = {name: {"collision_rate": [[v, v]] * len(ids)} for name, v in agents.items()}
    (path / "per_scenario.json").write_text(json.dumps({"scenario_ids": list(ids), "agents": per_agent}))
    return str(path)


def test_a_group_of_runs_is_one_seed_with_every_agent(tmp_path):
    pool = _module()
    new, old = _run(tmp_path / "new", {"policy_e2": 0.1}), _run(tmp_path / "old", {"policy": 0.2, "policy_blind": 0.3})
    seed = pool.load_seed(f"{new},{old}")
    assert sorted(seed["agents"]) == ["policy", "policy_blind", "policy_e2"]
    assert pool.pooled([seed], "policy_e2", "collision_rate").tolist() == [[0.1, 0.1]]
    assert pool.pooled([seed], "policy_blind", "collision_rate").tolist() == [[0.3, 0.3]]


def test_an_agent_in_two_runs_of_a_seed_is_refused(tmp_path):
    pool = _module()
    one, two = _run(tmp_path / "one", {"policy": 0.1}), _run(tmp_path / "two", {"policy": 0.2})
    with pytest.raises(SystemExit, match="also in another run"):
        pool.load_seed(f"{one},{two}")


def test_runs_of_a_seed_on_other_scenes_are_refused(tmp_path):
    pool = _module()
    one, two = _run(tmp_path / "one", {"policy": 0.1}), _run(tmp_path / "two", {"policy_blind": 0.2}, ("a", "c"))
    with pytest.raises(SystemExit, match="scenes differ"):
        pool.load_seed(f"{one},{two}")


def test_a_run_folder_without_its_results_is_named(tmp_path):
    pool = _module()
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="per_scenario.json: no such file"):
        pool.load_seed(str(tmp_path / "empty"))
