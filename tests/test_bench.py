"""mpp_env.bench: closed-loop metrics through the runner on hand-built scenes, bootstrap intervals,
`mpp bench agents --json`, and the report's files."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json

import numpy as np
import pytest

from mpp_env.bench import BenchConfig, bootstrap_ci, heldout_ids, paired_difference, parse_agent, run_benchmark
from mpp_env.bench.agents import CheckpointMissingError, build_agent
from mpp_env.bench.runner import METRICS
from mpp_env.data.enums import ObjectType, PolylineType
from mpp_env.data.scenario import Scenario, polylines_from_list

T, START, DT = 41, 10, 0.1


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see tests/conftest.py


def scene(scenario_id: str, tracks: list[tuple[np.ndarray, np.ndarray]], lanes: list[np.ndarray]) -> Scenario:
    """A scene from per-track (xy [T,2], speed [T]) logs (track 0 the sdc) and lane-centre polylines;
    headings follow the motion (or +x when still)."""
    n = len(tracks)
    xy = np.stack([t[0] for t in tracks]).astype(np.float32)
    speed = np.stack([t[1] for t in tracks])
    d = np.diff(xy, axis=1, append=xy[:, -1:] + (xy[:, -1:] - xy[:, -2:-1]))
    moving = np.linalg.norm(d, axis=-1) > 1e-6
    heading = np.where(moving, np.arctan2(d[..., 1], d[..., 0]), 0.0)
    velocity = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[..., None]
    roads = polylines_from_list(lanes, [int(PolylineType.LANE_SURFACE_STREET)] * len(lanes))
    return Scenario(
        scenario_id=scenario_id, source="test", dt=DT, current_index=START, sdc_index=0, xy=xy,
        z=np.zeros((n, T), np.float32), heading=heading.astype(np.float32), velocity=velocity.astype(np.float32),
        size=np.tile(np.array([4.5, 2.0, 1.5], np.float32), (n, T, 1)), valid=np.ones((n, T), bool),
        object_type=np.full(n, int(ObjectType.VEHICLE), np.int8), track_id=np.arange(n),
        tracks_to_predict=np.arange(n), **roads,
    )


def straight(x0: float, v: float, y: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Constant speed `v` along +x from x0."""
    x = x0 + v * DT * np.arange(T)
    return np.stack([x, np.full(T, y)], -1), np.full(T, v)


def stopping(x0: float, v: float, stop_at: int) -> tuple[np.ndarray, np.ndarray]:
    """Along +x at speed v, braking uniformly to a stop at step `stop_at`, then still."""
    t = np.arange(T)
    decel_from = START
    speed = np.where(t < decel_from, v, np.maximum(v * (1 - (t - decel_from) / (stop_at - decel_from)), 0.0))
    x = x0 + np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * DT)])
    return np.stack([x, np.zeros(T)], -1), speed


LANE_X = np.stack([np.linspace(-20, 120, 57), np.zeros(57)], -1)


@pytest.fixture(scope="module")
def rear_end():
    """The logged sdc brakes to a stop behind a parked car; constant velocity drives into it."""
    ego = stopping(0.0, 10.0, 30)
    parked = (np.tile([[ego[0][-1, 0] + 7.0, 0.0]], (T, 1)), np.zeros(T))
    return scene("rear-end", [ego, parked], [LANE_X])


@pytest.fixture(scope="module")
def bend():
    """The lane turns left by 90 degrees; the logged sdc follows it, constant velocity leaves the road."""
    arc = np.linspace(0, np.pi / 2, 20)
    lane = np.concatenate([np.stack([np.linspace(-20, 20, 17), np.zeros(17)], -1),
                           np.stack([20 + 10 * np.sin(arc), 10 - 10 * np.cos(arc)], -1)[1:],
                           np.stack([np.full(16, 30.0), np.linspace(10, 80, 17)[1:]], -1)])
    seg = np.linalg.norm(np.diff(lane, axis=0), axis=-1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    along = 20.0 + 8.0 * DT * np.arange(T)  # start at x = 0, 8 m/s along the lane
    xy = np.stack([np.interp(along, s, lane[:, 0]), np.interp(along, s, lane[:, 1])], -1)
    return scene("bend", [(xy, np.full(T, 8.0))], [lane])


@pytest.fixture(scope="module")
def cruise():
    """Two vehicles cruising in their own lanes at constant speed: a perfect replay collides with nothing."""
    lane2 = LANE_X + np.array([0.0, 4.0])
    return scene("cruise", [straight(0.0, 10.0), straight(5.0, 9.0, 4.0)], [LANE_X, lane2])


def run(scenes, agents, **kw):
    cfg = BenchConfig(data=scenes, holdout_fraction=0.0, scenarios=0, num_envs=4, **kw)
    return run_benchmark(cfg, [parse_agent(a) for a in agents], log=lambda text: None)


def test_expert_replays_perfectly_without_collision(cruise, rear_end):
    r = run([cruise, rear_end], ["expert"]).agents["expert"].per_scenario()
    assert r["log_divergence"][0] < 1e-3  # constant-speed straight log: reproduced exactly
    assert r["log_divergence"][1] < 0.05
    assert (r["collision_rate"] == 0).all() and (r["offroad_rate"] == 0).all()
    assert (r["goal_rate"] == 1).all()
    assert np.allclose(r["progress_ratio"], 1.0, atol=0.02)
    assert (r["infeasible_rate"] == 0).all()


def test_constant_velocity_rear_ends_the_parked_car(rear_end):
    r = run([rear_end], ["constant_velocity", "expert"])
    cv, ex = (r.agents[n].per_scenario() for n in ("constant_velocity", "expert"))
    assert cv["collision_rate"][0] == 1 and ex["collision_rate"][0] == 0
    assert cv["return"][0] < ex["return"][0]  # the collision penalty


def test_constant_velocity_leaves_the_road_in_a_bend(bend):
    r = run([bend], ["constant_velocity", "expert", "idm"])
    assert r.agents["constant_velocity"].per_scenario()["offroad_rate"][0] == 1
    assert r.agents["expert"].per_scenario()["offroad_rate"][0] == 0
    # IDM follows the logged path with pure pursuit: it stays on the road through the bend.
    assert r.agents["idm"].per_scenario()["offroad_rate"][0] == 0
    assert r.agents["idm"].per_scenario()["log_divergence"][0] < 1.5


def test_idm_agent_brakes_for_the_parked_car(rear_end):
    r = run([rear_end], ["idm"]).agents["idm"].per_scenario()
    assert r["collision_rate"][0] == 0


def test_idm_agent_keeps_a_parked_vehicle_parked():
    # A parked sdc whose logged speed is a tiny negative number (sensor noise): it must not creep or reverse.
    parked = (np.zeros((T, 2)), np.full(T, -0.02))
    passing = straight(-30.0, 8.0, 4.0)
    sc = scene("parked", [parked, passing], [LANE_X, LANE_X + np.array([0.0, 4.0])])
    r = run([sc], ["idm"]).agents["idm"].per_scenario()
    assert r["log_divergence"][0] < 0.05 and r["collision_rate"][0] == 0


def test_seeds_and_values_layout(cruise, rear_end, bend):
    r = run([cruise, rear_end, bend], ["expert", "cv=constant_velocity"], seeds=2)
    assert set(r.agents) == {"expert", "cv"}
    for res in r.agents.values():
        assert set(res.values) == set(METRICS)
        assert all(v.shape == (3, 2) for v in res.values.values())
    assert r.scenario_ids == ["cruise", "rear-end", "bend"]


def test_missing_policy_is_reported_not_faked(cruise, tmp_path):
    r = run([cruise], ["expert", f"mine={tmp_path / 'nope.pt'}"])
    assert "mine" not in r.agents and "nope.pt" in r.missing["mine"]
    with pytest.raises(CheckpointMissingError):
        build_agent(parse_agent(f"x={tmp_path / 'nope.pt'}"))
    with pytest.raises(ValueError):
        parse_agent("no_such_agent")


def test_heldout_matches_training_split():
    from train.common import split_ids

    ids = [f"s{i}" for i in range(240)]
    assert heldout_ids(ids) == split_ids(ids, 0.2)[1] == ids[192:]
    assert heldout_ids(ids[:7]) == split_ids(ids[:7], 0.2)[1]


# ---- statistics ------------------------------------------------------------------------------
def test_bootstrap_ci_contains_mean_narrows_and_is_seeded():
    rng = np.random.default_rng(1)
    small, large = rng.normal(2.0, 1.0, 20), rng.normal(2.0, 1.0, 2000)
    m, lo, hi = bootstrap_ci(small, seed=3)
    assert lo <= m <= hi and m == pytest.approx(small.mean())
    _, lo2, hi2 = bootstrap_ci(large, seed=3)
    assert hi2 - lo2 < 0.5 * (hi - lo)
    assert bootstrap_ci(small, seed=3) == bootstrap_ci(small, seed=3)
    assert bootstrap_ci(small, seed=3) != bootstrap_ci(small, seed=4)
    assert bootstrap_ci(np.ones(5)) == (1.0, 1.0, 1.0)
    binary = np.r_[np.zeros(15), np.ones(5)]
    m, lo, hi = bootstrap_ci(binary)
    assert 0.0 <= lo < 0.25 < hi <= 1.0


def test_paired_difference_sees_a_consistent_shift():
    rng = np.random.default_rng(0)
    base = rng.normal(0, 5.0, 30)  # large between-scenario spread
    d = paired_difference(base + 0.5 + rng.normal(0, 0.1, 30), base)
    assert d["ci"][0] > 0 and d["p_greater"] > 0.99 and d["wins"] == 30
    with pytest.raises(ValueError):
        paired_difference(np.zeros(3), np.zeros(4))


# ---- command line and report -------------------------------------------------------------------
def test_cli_json_shape_on_two_scenarios():
    from mpp_env.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["bench", "agents", "--data", "default", "--scenarios", "2", "--json",
                   "--agents", "expert", "constant_velocity", "idm", "policy_blind"])
    assert rc == 0
    obj = json.loads(out.getvalue())  # stdout holds exactly one JSON object
    assert obj["scenarios"] == 2 and obj["seeds"] == 1
    assert set(obj["agents"]) == {"expert", "constant_velocity", "idm", "policy_blind"}
    for metrics in obj["agents"].values():
        assert set(metrics) == set(METRICS) | {"n"}
        assert metrics["n"] == {"scenes": 2, "seeds": 1, "training_seeds": 1}
        for k in METRICS:
            m = metrics[k]
            assert set(m) == {"mean", "ci"} and m["ci"][0] <= m["mean"] <= m["ci"][1]
    assert "policy_blind" in obj["agents"] and not obj.get("missing")  # the shipped blind policy ran
    assert "bench:" in err.getvalue()


def _tiny_policy(path, scenes, use_prediction: bool, predictor=None):
    import torch

    from mpp_env.envs.vector import make_vec
    from policies import make_actor_critic, save_policy

    torch.manual_seed(0)
    env = make_vec(1, data=scenes, predictor=predictor, observation={"prediction": use_prediction})
    actor, critic = make_actor_critic(env.single_observation_space, env.single_action_space, kind="set",
                                      use_prediction=use_prediction, width=16, num_blocks=1)
    return save_policy(path, actor, critic)


def test_report_files_with_aware_and_blind_policies(cruise, rear_end, bend, tmp_path):
    import torch

    from mpp_env.bench.report import write_report
    from mpp_env.predictor import MultiPathPP, PredictorConfig

    torch.manual_seed(0)
    cfg = dataclasses.replace(PredictorConfig.preset("small"), num_heads=1, num_anchors=6, aggregation="topk",
                              horizon=20)
    model = MultiPathPP(cfg).eval()
    scenes = [cruise, rear_end, bend]
    aware = _tiny_policy(tmp_path / "aware.pt", scenes, True, model)
    blind = _tiny_policy(tmp_path / "blind.pt", scenes, False)
    specs = [parse_agent(s) for s in ("expert", f"policy={aware}", f"policy_blind={blind}")]
    bcfg = BenchConfig(data=scenes, holdout_fraction=0.0, scenarios=0, num_envs=4, predictor=model,
                       env_options={"forecast_horizon": 20})
    result = run_benchmark(bcfg, specs, log=lambda text: None)
    assert set(result.agents) == {"expert", "policy", "policy_blind"}
    stats = write_report(result, tmp_path / "out", {s.name: s for s in specs}, videos=1, command="mpp bench agents")
    out = tmp_path / "out"
    for name in ("report.md", "summary.json", "per_scenario.json", "bars.png", "scatter_aware_vs_blind.png"):
        assert (out / name).stat().st_size > 0, name
    assert len(list(out.glob("diff_*.gif"))) == 1
    assert "policy-policy_blind" in stats["paired"]
    text = (out / "report.md").read_text()
    assert "| expert |" in text and "Aware vs blind" in text
    assert json.loads((out / "summary.json").read_text())["scenarios"] == 3


def test_bench_all_writes_benchmarks_md(tmp_path, monkeypatch):
    import sys

    from mpp_env.cli import bench as bench_cli
    from mpp_env.cli import main

    fake = [("agents_log", [sys.executable, "-c", "print('agents figure 42')"]),
            ("store", [sys.executable, "-c", "import sys; print('store figure 7'); sys.exit(3)"])]
    monkeypatch.setattr(bench_cli, "script_commands", lambda out, data, scenarios: fake)
    with contextlib.redirect_stderr(io.StringIO()):
        assert main(["bench", "all", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "BENCHMARKS.md").read_text()
    assert "## Machine" in text and "torch" in text and "cores" in text
    assert "agents figure 42" in text and "store figure 7" in text and "rc 3" in text
    assert "Reproduce: `python -c" in text
    assert (tmp_path / "store.log").is_file()


def test_bench_agents_reports_bad_data_without_traceback(tmp_path, capsys) -> None:
    from mpp_env.cli import main

    assert main(["bench", "agents", "--data", str(tmp_path / "missing"), "--scenarios", "1", "--json"]) == 2
    err = capsys.readouterr().err
    assert "mpp bench agents:" in err and "missing" in err and "Traceback" not in err


def test_too_many_scenarios_is_an_error_not_a_cap(cruise, rear_end, capsys) -> None:
    from mpp_env.bench.runner import ScenarioCountError
    from mpp_env.cli import main

    with pytest.raises(ScenarioCountError, match="3 scenarios asked for.*only 2"):
        run_benchmark(BenchConfig(data=[cruise, rear_end], holdout_fraction=0.0, scenarios=3), [parse_agent("expert")],
                      log=lambda text: None)
    assert main(["bench", "agents", "--data", "default", "--scenarios", "49", "--json", "--agents", "expert"]) == 2
    err = capsys.readouterr().err
    assert "49 scenarios" in err and "only 48" in err and "Traceback" not in err


def test_a_one_scenario_store_is_benchmarked_and_says_why(tmp_path, capsys) -> None:
    from mpp_env.cli import main
    from mpp_env.data.store import ScenarioStore, write_store

    write_store(tmp_path / "one", [ScenarioStore("default")[0]])
    assert main(["bench", "agents", "--data", str(tmp_path / "one"), "--agents", "expert", "constant_velocity",
                 "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["scenarios"] == 1
    assert "single scenario" in captured.err and "--holdout-fraction 0" in captured.err


def test_policy_agents_drive_the_torchrl_actors_deterministic_action():
    """The bench drives a policy through its InferenceActor: on the env's observation, the actions of the TorchRL
    actor under `deterministic()` (what it drove before), exactly, for the shipped aware and blind twins."""
    import torch
    from tensordict import TensorDict

    from mpp_env.envs.vector import make_vec
    from policies import deterministic, load_policy

    for name in ("policy", "policy_blind"):
        agent = build_agent(parse_agent(name))
        env = make_vec(3, predictor="default" if agent.uses_prediction else None,
                       observation={"prediction": agent.uses_prediction}, **agent.env_options)
        obs, info = env.reset(seed=1)
        actor = load_policy(agent.spec.path)[0].eval()
        def convert(value):  # what the bench's controller converted before: float64 to float32, the rest kept
            if isinstance(value, dict):
                return {k: convert(v) for k, v in value.items()}
            t = torch.as_tensor(np.asarray(value))
            return t.to(torch.float32) if t.dtype == torch.float64 else t

        for _ in range(3):
            td = TensorDict(convert(obs), batch_size=[3])
            with deterministic():
                want = actor(td)["action"].numpy()
            got = agent.controller(env, obs, info)
            assert got.dtype == np.float32 and np.array_equal(got, want), name
            obs, _, _, _, info = env.step(got)
