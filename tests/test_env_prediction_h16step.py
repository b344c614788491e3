"""The Forecaster's batched path (features gathered from the engine's arrays in one pass, road encodings held as
[B, N, W] tables, one slot list for the road segments) gives the prediction observation of the straightforward
computation: per-scene simulated Scenario views, `build_features`, a dict of road encodings (the code before
issue 16's step work, kept here as the reference), to 1e-5, reset caches and autoresets included."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import mpp_env
from mpp_env.data.random_scenario import random_scenario
from mpp_env.envs import prediction
from mpp_env.envs.observation import nearest_agents
from mpp_env.predictor import MultiPathPP
from mpp_env.predictor.features import RoadCache, build_features, build_simulated_features, simulated_windows

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see tests/conftest.py


class ReferenceForecaster(prediction.Forecaster):
    """Forecasts as before the batched path: simulated_scenario views per scene, build_features, a road-encoding
    dict keyed (slot, episode, agent); no first-step cache (so every episode start is computed)."""

    def __init__(self, model, cfg):
        super().__init__(model, cfg)
        self._road_store: dict = {}
        self.reset_cache_size = 0

    def reset_slots(self, engine, slots, cacheable=True, new_episode=True):
        super().reset_slots(engine, slots, cacheable, new_episode)
        if new_episode:
            for key in [k for k in self._road_store if k[0] in {int(b) for b in slots}]:
                del self._road_store[key]

    def _predict(self, engine, rows, observed=None):
        st = engine.state
        rows = [(b, np.unique(a)) for b, a in rows if len(a)]
        if not rows:
            return
        views, agents, steps, keys, step_per_row = [], [], [], [], []
        history = self.model.cfg.features.history_steps
        for b, ags in rows:
            ags = ags[ags < engine.scenarios[b].num_tracks]
            step = int(st.step[b])
            start = max(step - history, 0)
            views.append(prediction.simulated_scenario(engine, b, upto=step, start=start))
            agents.append(ags)
            steps.append(step - start)
            keys += [(b, int(self.episode[b]), int(a)) for a in ags]
            step_per_row += [step] * len(ags)
        fcfg = self.model.cfg.features
        with torch.inference_mode():
            batch = build_features(views, agents, steps, fcfg, road=False, cache=self.road_cache)
            state = self.model.state_embedding(batch)
            hits = [self._road_store.get(k) for k in keys]
            stale = [h is None or not 0 <= t - h[0] < self.road_refresh for h, t in zip(hits, step_per_row)]
            if any(stale):
                ends = np.cumsum([len(a) for a in agents])
                sub_agents = [a[np.array(stale)[ends[i] - len(a): ends[i]]] for i, a in enumerate(agents)]
                sub = build_features(views, sub_agents, steps, fcfg, cache=RoadCache())
                enc = self.model.road_encodings(sub, state.index_select(0, torch.from_numpy(np.flatnonzero(stale))))
                for j, i in enumerate(np.flatnonzero(stale)):
                    hits[i] = self._road_store[keys[i]] = (step_per_row[i], enc[j])
            embedding, _ = self.model.encode(batch, torch.stack([h[1] for h in hits]), state=state)
            out = self.model.decode(embedding, batch["current_speed"], batch["agent_size"])
        slot = np.array([rows[i][0] for i in batch["scene_index"].numpy()])
        agent = batch["agent_index"].numpy()
        self.embedding[slot, agent] = embedding.double().numpy()
        self.has[slot, agent] = True
        self._store_forecasts(st, slot, agent, out)
        for b, _ in rows:
            self.refresh_step[b] = st.step[b]


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return MultiPathPP("small").eval()


@pytest.fixture(scope="module")
def scenes():
    # Few scenes for 3 slots: autoresets revisit them, so the first-step caches (observation, forecast and road
    # encodings) are hit, and the slots' scene lists change.
    return [random_scenario(i, num_tracks=8 + 5 * i, num_steps=30 + 4 * i, num_map_points=300 + 300 * i,
                            num_polylines=15 + 5 * i) for i in range(4)]


def _rollout(scenes, model, reference: bool, steps: int = 90, **options) -> tuple[list, int]:
    # No terminations: episodes run to the end of their log (20-32 steps), then autoreset.
    env = mpp_env.make_vec(3, data=scenes, predictor=model, max_agents=5, terminate_on=(), **options)
    if reference:
        env.forecaster = env.engine.predictor = ReferenceForecaster(model, env.cfg)
    obs, info = env.reset(seed=4)
    rng = np.random.default_rng(2)
    out, resets = [obs["prediction"]], 0
    steps_seen = []
    for t in range(steps):
        act = info["expert_action"] if t % 3 else rng.uniform(-1, 1, env.action_space.shape)
        obs, _, term, trunc, info = env.step(act)
        out.append(obs["prediction"])
        resets += int((term | trunc).sum())
        steps_seen.append(info["step"] - env.engine.state.start_step)
        if "final_obs" in info:
            out += [info["final_obs"][b]["prediction"] for b in np.flatnonzero(info["_final_obs"])]
    assert resets >= 6 and np.max(steps_seen) > 2 * env.forecaster.road_refresh  # refreshes and reloads both ran
    return out, env.forecaster.reset_hits


@pytest.mark.parametrize("every", [1, 3])
def test_batched_forecaster_equals_the_per_scene_reference(scenes, model, every):
    fast, hits = _rollout(scenes, model, False, forecast_every=every)
    slow, _ = _rollout(scenes, model, True, forecast_every=every)
    assert hits > 0  # the first-step forecast cache (with its road encodings) was used
    assert len(fast) == len(slow)
    for a, b in zip(fast, slow):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_allclose(a[key], b[key], atol=1e-5, rtol=0, err_msg=key)
    assert sum(int(a["mask"].sum()) for a in fast) > 100


def test_predictor_sim_agents_equal_the_reference(scenes, model):
    fast, _ = _rollout(scenes, model, False, steps=70, sim_agents="predictor")
    slow, _ = _rollout(scenes, model, True, steps=70, sim_agents="predictor")
    for a, b in zip(fast, slow):
        for key in a:
            np.testing.assert_allclose(a[key], b[key], atol=1e-5, rtol=0, err_msg=key)


@pytest.mark.parametrize("history", [10, 15])
def test_simulated_windows_give_build_features_of_the_views(scenes, model, history):
    """Every feature tensor equal, bit for bit, to build_features of the simulated views (step: the view's); with
    15 history steps the first steps' windows reach before step 0 (the scenes start at step 10)."""
    env = mpp_env.make_vec(3, data=scenes, predictor=model, max_agents=5, terminate_on=())
    env.reset(seed=1)
    engine, st, h = env.engine, env.engine.state, history
    fcfg = dataclasses.replace(model.cfg.features, history_steps=history)
    rng = np.random.default_rng(0)
    for t in range(16):
        if t:
            env.step(rng.uniform(-1, 1, env.action_space.shape))
        if t % 5:
            continue
        idx, mask = nearest_agents(engine, 5)
        slots = np.arange(engine.B)
        agents = [np.unique(np.concatenate([idx[b][mask[b]], engine.ctrl[b][engine.active[b]]])) for b in slots]
        steps = st.step.astype(np.int64)
        views = [prediction.simulated_scenario(engine, b, upto=int(s), start=max(int(s) - h, 0))
                 for b, s in zip(slots, steps)]
        ref = build_features(views, agents, np.minimum(steps, h), fcfg, cache=RoadCache())
        scen = [engine.scenarios[b] for b in slots]
        tracks = simulated_windows(st.xy, st.heading, st.speed, st.valid, st.object_type, slots, steps,
                                   [sc.size for sc in scen], h)
        got = build_simulated_features(tracks, scen, agents, steps, fcfg, view_steps=np.minimum(steps, h),
                                       cache=RoadCache())
        assert got.keys() == ref.keys()
        for key in ref:
            assert torch.equal(got[key], ref[key]), key
