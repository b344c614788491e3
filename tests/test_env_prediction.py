"""The env's Forecaster: its shortcuts (truncated simulated views, rows decoded only when observed, road-only
refreshes of road encodings) leave the prediction observation as the straightforward computation gives it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import mpp_env
from mpp_env.data.random_scenario import random_scenario
from mpp_env.envs import prediction
from mpp_env.predictor import MultiPathPP
from mpp_env.predictor.features import RoadCache, build_features

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see tests/conftest.py


@pytest.fixture(scope="module")
def scenes():
    return [random_scenario(i, num_tracks=10 + 3 * i, num_steps=40, num_map_points=400 + 200 * i,
                            num_polylines=20) for i in range(3)]


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return MultiPathPP("small").eval()


def _rollout(scenes, model, steps: int = 12, **options) -> list[dict[str, np.ndarray]]:
    env = mpp_env.make_vec(3, data=scenes, predictor=model, max_agents=4, **options)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    out = []
    for _ in range(steps):
        obs, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        out.append(obs["prediction"])
    return out


@pytest.mark.parametrize("every", [1, 3])
def test_decoding_only_observed_rows_leaves_the_observation_unchanged(scenes, model, monkeypatch, every):
    fast = _rollout(scenes, model, forecast_every=every)
    original = prediction.Forecaster._predict
    monkeypatch.setattr(prediction.Forecaster, "_predict",
                        lambda self, engine, rows, observed=None: original(self, engine, rows, None))
    full = _rollout(scenes, model, forecast_every=every)
    for a, b in zip(fast, full):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_allclose(a[key], b[key], atol=1e-6, rtol=1e-6, err_msg=key)
        assert a["mask"].any()


def test_windowed_simulated_view_gives_the_same_features(scenes, model):
    """The Forecaster builds features from views holding only the history window [step - H, step]: the same
    features as from the whole simulated scenario (except the step index itself, relative to the view)."""
    env = mpp_env.make_vec(3, data=scenes, predictor=model, max_agents=4)
    env.reset(seed=2)
    rng = np.random.default_rng(1)
    engine, history = env.engine, model.cfg.features.history_steps
    for _ in range(14):
        env.step(rng.uniform(-1, 1, env.action_space.shape))
        for b in range(engine.B):
            step = int(engine.state.step[b])
            start = max(step - history, 0)
            full = prediction.simulated_scenario(engine, b)
            view = prediction.simulated_scenario(engine, b, upto=step, start=start)
            assert view.num_steps == min(step + 1, full.num_steps) - start
            agents = [np.flatnonzero(full.valid[:, step])]
            a = build_features([full], agents, [step], model.cfg.features, cache=RoadCache())
            c = build_features([view], agents, [step - start], model.cfg.features, cache=RoadCache())
            for key in a:
                if key != "step":
                    assert torch.equal(a[key], c[key]), key


def test_road_encodings_of_ended_episodes_are_dropped(scenes, model):
    vec = mpp_env.make_vec(2, data=scenes, predictor=model)
    _, info = vec.reset(seed=0)
    rng = np.random.default_rng(0)
    episodes = 0
    for _ in range(150):
        _, _, terminated, truncated, info = vec.step(rng.uniform(-1, 1, (2, vec.engine.action_dim)))
        episodes += int(np.sum(terminated | truncated))
    f = vec.forecaster
    assert episodes >= 4
    # Only the running episodes' agents hold a road encoding, each computed within the episode.
    assert f._road_has.any()
    slot, agent = np.nonzero(f._road_has)
    assert (f._road_at[slot, agent] >= vec.engine.state.start_step[slot]).all()
    assert (f._road_at[slot, agent] <= vec.engine.state.step[slot]).all()
    f.reset_slots(vec.engine, [0])  # a new episode in slot 0: its encodings go, slot 1's stay
    assert not f._road_has[0].any() and f._road_has[1].any()


@pytest.mark.parametrize("setting", [1, 2, None])
def test_predictor_calls_run_at_the_thread_setting_and_restore_the_callers(scenes, model, monkeypatch, setting):
    """PREDICTOR_THREADS holds during the predictor call only; the caller's torch setting (3 here) is untouched."""
    seen = []
    monkeypatch.setattr(prediction, "PREDICTOR_THREADS", setting)
    before = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        vec = mpp_env.make_vec(2, data=scenes[:2], predictor=model)
        build = vec.forecaster.build_features
        vec.forecaster.build_features = lambda *a, **k: seen.append(torch.get_num_threads()) or build(*a, **k)
        vec.reset(seed=0)
        vec.step(vec.action_space.sample())
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)
    assert seen and set(seen) == {3 if setting is None else setting}


def test_forecast_tables_are_written_inside_the_thread_setting(scenes, model):
    """The torch conversions of the forecast tables run at PREDICTOR_THREADS too: at the caller's 2 threads, right
    after the switch back, torch's thread pool cost ~5 ms of CPU (and ~10 ms wall) per call when the other core was
    busy (BENCHMARKS.md, session 10)."""
    seen = []
    before = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        vec = mpp_env.make_vec(2, data=scenes[:2], predictor=model)
        f = vec.forecaster
        store = f._store_forecasts
        f._store_forecasts = lambda *a, **k: seen.append(torch.get_num_threads()) or store(*a, **k)
        vec.reset(seed=0)
        vec.step(vec.action_space.sample())
    finally:
        torch.set_num_threads(before)
    assert seen and set(seen) == {prediction.PREDICTOR_THREADS}


def test_default_predictor_threads_is_one():
    """One thread: the setting that holds up when other jobs share the cores (two were ~20x slower there; on an idle
    machine two are ~1.2x faster but their forecasts differ: BENCHMARKS.md, session 10)."""
    assert prediction.PREDICTOR_THREADS == 1
