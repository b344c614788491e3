"""Forecaster: the MultiPath++ predictor run on the SIMULATED history of every scene of a SceneBatch.

One predictor call per refresh covers every agent of every scene that needs a forecast (the K
nearest of each controlled agent, and the controlled agents themselves for their embedding).
Forecasts are kept in each scene's frame and, between refreshes (`forecast_every` > 1), shifted
in time by the steps elapsed and moved into the current ego frame, so they stay correct in time
and space. Agents that became one of the K nearest since the last refresh are masked until the next.
In a batch, refreshes follow the engine's step counter (every `forecast_every` steps for all scenes
at once) so that scenes reset at different times still share one predictor call. The forecast at an
episode's first step depends only on the scenario, the controlled agents and the model's weights, so
it is kept in an LRU per scenario (`RESET_CACHE_SIZE`) and autoresets rarely call the predictor.
torch and the predictor are imported here only, when an env with a predictor is built.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from mpp_env.envs import kernels
from mpp_env.envs.batch import SceneBatch, take
from mpp_env.envs.config import DEFAULT_FORECAST_HORIZON, EnvConfig
from mpp_env.sim.arrays import gather


def rotated_covariance_entries(vxx: Any, vxy: Any, vyy: Any, c: Any, s: Any) -> tuple[Any, Any, Any]:
    """(xx, xy, yy) of R Sigma R^T for 2x2 covariances given by their unique entries, R the rotation (c, s).
    Plain arithmetic: works on numpy arrays and (differentiably) on torch tensors alike."""
    cc, ss, cs = c * c, s * s, c * s
    return (cc * vxx - 2 * cs * vxy + ss * vyy, cs * (vxx - vyy) + (cc - ss) * vxy, ss * vxx + 2 * cs * vxy + cc * vyy)


def rotate_covariance(vxx: np.ndarray, vxy: np.ndarray, vyy: np.ndarray, c: np.ndarray, s: np.ndarray
                      ) -> np.ndarray:
    """R Sigma R^T of 2x2 covariances given by their unique entries, R the rotation (c, s) -> [..., 3]."""
    return np.stack(rotated_covariance_entries(vxx, vxy, vyy, c, s), -1)


def simulated_scenario(engine: SceneBatch, b: int, upto: int | None = None, start: int = 0) -> Any:
    """Scene slot b's scenario with the SIMULATED tracks in place of the logged ones: what the predictor is fed
    (velocity from the simulated speed and heading). `start`, `upto`: keep only steps [start, upto] (a forecast
    at step `upto` reads its history window only; less to copy), step `start` becoming step 0."""
    st, sc = engine.state, engine.scenarios[b]
    n, t = sc.num_tracks, sc.num_steps
    if upto is not None:
        t = min(t, int(upto) + 1)
    window = slice(start, t)
    hd = st.heading[b, :n, window]
    vel = np.stack([np.cos(hd), np.sin(hd)], -1) * st.speed[b, :n, window, None]
    timed = {} if (start, t) == (0, sc.num_steps) else dict(
        z=sc.z[:, window], size=sc.size[:, window], signal_state=sc.signal_state[window],
        signal_valid=sc.signal_valid[window])
    return sc.replace(xy=st.xy[b, :n, window].astype(np.float32), heading=hd.astype(np.float32),
                      velocity=vel.astype(np.float32), valid=st.valid[b, :n, window].copy(), **timed)


RESET_CACHE_SIZE = 512  # first-step forecasts kept (about 0.1 MB each)
# Maps whose road segments are kept: the default store's 240 fit (0.2 MB each, ~50 MB); a WOMD-sized map (30,000
# points) is 1.5 MB, so at most ~375 MB for stores of such maps.
ROAD_CACHE_SCENES = 256
# torch intra-op threads for the env's predictor calls (None: whatever torch is set to). The calls are many small
# batches (tens to hundreds of agents). One thread holds up when other jobs share the cores (two ran ~20x slower
# there: idle OpenMP threads spin on cores the other jobs need); on an otherwise idle 2-core machine two
# threads were 1.2x faster (docs/BENCHMARKS.md, "Predictor threads", "Session 10"), their forecasts differing by up
# to ~3e-4 from one thread's. Only this call is affected: the caller's torch setting is restored when it returns.
PREDICTOR_THREADS: int | None = 1


@contextmanager
def torch_threads(torch: Any, threads: int | None) -> Iterator[None]:
    """Run the block with torch's intra-op thread count at `threads` (None: unchanged), restoring it after."""
    before = torch.get_num_threads()
    if threads is None or threads == before:
        yield
        return
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class PredictorUnavailableError(RuntimeError):
    """The requested predictor checkpoint cannot be loaded."""


def load_predictor(predictor: Any) -> Any:
    """A MultiPathPP model from `default`, a checkpoint path, or a model instance (returned as is)."""
    from mpp_env.predictor import MultiPathPP
    from mpp_env.predictor.fused import FastPredictor

    if isinstance(predictor, FastPredictor):
        predictor = predictor.model
    if isinstance(predictor, MultiPathPP):
        return predictor.eval()
    name = str(predictor)
    try:
        return MultiPathPP.from_pretrained(name)
    except FileNotFoundError as e:
        hint = (" The shipped checkpoint is not there yet (train it with `mpp predictor train`), or pass"
                " predictor=None for an env without the `prediction` observation.") if name == "default" else ""
        raise PredictorUnavailableError(f"predictor {name!r}: {e}.{hint}") from e


def make_forecaster(cfg: EnvConfig, predictor: Any) -> Forecaster | None:
    """A Forecaster when a predictor is given and needed (prediction observed or predictor sim agents)."""
    if predictor is None:
        if cfg.observation.get("prediction", False):
            raise ValueError("observation={'prediction': True} needs a predictor; got predictor=None")
        if cfg.sim_agents == "predictor":
            raise ValueError("sim_agents='predictor' needs a predictor; got predictor=None")
        return None
    if not cfg.part("prediction") and cfg.sim_agents != "predictor":
        return None
    if isinstance(predictor, str | Path) or hasattr(predictor, "cfg"):
        return Forecaster(load_predictor(predictor), cfg)
    raise TypeError(f"predictor must be 'default', a checkpoint path, a MultiPathPP or None, got {predictor!r}")


class Forecaster:
    """Runs the predictor for a SceneBatch and serves forecasts in the controlled agents' frames."""

    def __init__(self, model: Any, cfg: EnvConfig, road_refresh: int = 10):
        import torch

        from mpp_env.data.random_scenario import random_scenario
        from mpp_env.predictor.features import (
            RoadCache,
            build_features,
            build_simulated_features,
            road_features_at,
            simulated_windows,
        )
        from mpp_env.predictor.fused import FastPredictor
        from mpp_env.predictor.model import MultiPathPP

        self.torch = torch
        self.build_features = build_simulated_features
        self.road_features_at = road_features_at
        self.simulated_windows = simulated_windows
        # A MultiPathPP runs through its fused inference path (rebuilt when its weights change, e.g. in joint
        # training); any other predictor module as it is.
        self.model = FastPredictor(model.eval()) if isinstance(model, MultiPathPP) else model.eval()
        self.cfg = cfg
        self.model_horizon = int(model.cfg.horizon)
        if cfg.forecast_horizon is None:
            self.horizon = min(DEFAULT_FORECAST_HORIZON, self.model_horizon)
        elif cfg.forecast_horizon > self.model_horizon:
            raise ValueError(f"forecast_horizon={cfg.forecast_horizon} is longer than the predictor's horizon "
                             f"({self.model_horizon} steps): use at most {self.model_horizon}, or leave it unset")
        else:
            self.horizon = cfg.forecast_horizon
        self.stored = min(self.model_horizon, self.horizon + cfg.forecast_every - 1)
        self.road_cache = RoadCache(max_scenes=ROAD_CACHE_SCENES)
        self.road_refresh = road_refresh  # steps a cached road encoding is reused (it depends on the agent's pose)
        # Each agent's last road encoding in its slot's live episode, as tables: encoding [B,N,W] (torch, allocated
        # at the first encoding), the step it was computed at and whether there is one [B,N].
        self._road_enc: Any = None
        self._road_at = np.zeros((0, 0), np.int64)
        self._road_has = np.zeros((0, 0), bool)
        probe = random_scenario(0, num_tracks=3, num_steps=12, num_map_points=20, num_polylines=4)
        with torch.no_grad():
            out = self.model(build_features([probe], [np.array([0])], [probe.current_index], model.cfg.features,
                                            cache=RoadCache()))
        self.dims = (int(out.embedding.shape[1]), int(out.means.shape[1]), self.horizon)
        self.num_modes = self.dims[1]
        self._tables_for: tuple[int, int] | None = None
        self._reset_cache: OrderedDict[tuple, tuple[np.ndarray, ...]] = OrderedDict()
        self.reset_cache_size = RESET_CACHE_SIZE
        self._version_token: tuple | None = None
        self._version: tuple = ()
        self.calls = 0
        self.rows = 0
        self.reset_hits = 0

    # ---- tables -------------------------------------------------------------------------
    def _ensure_tables(self, engine: SceneBatch) -> None:
        b, n = engine.B, engine.state.num_agents
        if self._tables_for == (b, n):
            return
        d, m, _ = self.dims
        self.means = np.zeros((b, n, m, self.stored, 2))
        self.covs = np.zeros((b, n, m, self.stored, 3))  # (var_x, cov_xy, var_y) in the scene frame
        self.probs = np.zeros((b, n, m))
        self.embedding = np.zeros((b, n, d))
        self.has = np.zeros((b, n), bool)  # embedding (and maybe forecast) of the agent's last refresh
        self.has_forecast = np.zeros((b, n), bool)  # forecast too (rows only the embedding is read from skip it)
        self.refresh_step = np.full(b, -1, np.int64)
        self.episode = np.zeros(b, np.int64) if self._tables_for is None else self.episode
        self.fresh = np.zeros(b, bool)  # loaded and not forecast yet: the first-step forecast can be cached
        self.reset_keys: list[tuple | None] = [None] * b
        # The road-encoding tables keep what they hold across a re-padding (the agents' track indices stay).
        at, has = np.zeros((b, n), np.int64), np.zeros((b, n), bool)
        keep_b, keep_n = min(b, self._road_has.shape[0]), min(n, self._road_has.shape[1])
        at[:keep_b, :keep_n] = self._road_at[:keep_b, :keep_n]
        has[:keep_b, :keep_n] = self._road_has[:keep_b, :keep_n]
        if self._road_enc is not None:
            with self.torch.inference_mode():
                enc = self.torch.zeros((b, n, self._road_enc.shape[-1]), dtype=self._road_enc.dtype)
                enc[:keep_b, :keep_n] = self._road_enc[:keep_b, :keep_n]
            self._road_enc = enc
        self._road_at, self._road_has = at, has
        self._tables_for = (b, n)

    def reset_slots(self, engine: SceneBatch, slots: list[int], cacheable: bool = True,
                    new_episode: bool = True) -> None:
        """Forget the forecasts of reloaded slots (`cacheable`: their first-step forecast may be cached)."""
        self._ensure_tables(engine)
        self.has[slots] = False
        self.has_forecast[slots] = False
        self.refresh_step[slots] = -1
        if new_episode:
            self.episode[slots] += 1
            self._road_has[slots] = False  # the ended episodes' road encodings are never read again
        self.fresh[slots] = cacheable
        for b in slots:
            sc = engine.scenarios[b]
            ctrl = engine.ctrl[b][engine.active[b]]
            self.reset_keys[b] = (sc.scenario_id, sc.num_tracks, sc.num_steps, int(engine.state.step[b]),
                                  tuple(int(c) for c in ctrl))

    def _model_version(self, engine: SceneBatch | None = None) -> tuple:
        """Changes whenever the model's weights or buffers are modified (in place or replaced). Read once per
        engine step and load (weights change between env steps, in a training loop, never within one)."""
        token = None if engine is None else (id(engine), engine.tick, engine.loads)
        if token is not None and self._version_token == token:
            return self._version
        if hasattr(self.model, "weights_version"):  # MultiPathPP: a cheap key over its cached tensor list
            version = self.model.weights_version()
        else:
            version = (id(self.model),) + tuple((id(t), t._version)
                                                for t in self.model.state_dict(keep_vars=True).values())
        self._version_token, self._version = token, version
        return version

    def _from_reset_cache(self, engine: SceneBatch, due: np.ndarray) -> np.ndarray:
        """Fill due fresh slots from the first-step cache; returns `due` without the slots served."""
        st = engine.state
        cand = np.nonzero(due & self.fresh & (st.step == st.start_step))[0]
        if cand.size == 0:
            return due
        version = self._model_version(engine)
        due = due.copy()
        for b in cand:
            hit = self._reset_cache.get((version, self.reset_keys[b]))
            if hit is None:
                continue
            self._reset_cache.move_to_end((version, self.reset_keys[b]))
            agents, means, covs, probs, emb, roads, forecast = hit
            road_agents, road_at, road_enc = roads  # that first step's road encodings: later refreshes stay in step
            if road_agents.size:
                self._put_roads(np.full(road_agents.size, b), road_agents, road_at, road_enc)
            self.has[b] = False
            self.has_forecast[b] = False
            self.means[b, agents], self.covs[b, agents], self.probs[b, agents] = means, covs, probs
            self.embedding[b, agents] = emb
            self.has[b, agents] = True
            self.has_forecast[b, agents[forecast]] = True
            self.refresh_step[b] = engine.state.step[b]
            self.fresh[b] = False
            due[b] = False
            self.reset_hits += 1
        return due

    def serve_reset(self, engine: SceneBatch, slots: np.ndarray) -> bool:
        """Fill freshly loaded `slots` from the first-step cache; True when every one of them was served."""
        self._ensure_tables(engine)
        due = np.zeros(engine.B, bool)
        due[slots] = True
        return not self._from_reset_cache(engine, due).any()

    def _to_reset_cache(self, engine: SceneBatch, rows: list[tuple[int, np.ndarray]]) -> None:
        """Keep the first-step forecasts of fresh slots just predicted."""
        version = None
        st = engine.state
        for b, agents in rows:
            if not self.fresh[b] or st.step[b] != st.start_step[b] or self.reset_cache_size <= 0:
                continue
            self.fresh[b] = False
            version = version or self._model_version(engine)
            agents = np.unique(agents)
            with_road = agents[self._road_has[b, agents]]
            roads = (with_road, self._road_at[b, with_road].copy(),
                     None if self._road_enc is None else self._road_enc[b, with_road].clone())
            self._reset_cache[(version, self.reset_keys[b])] = (
                agents, self.means[b, agents].copy(), self.covs[b, agents].copy(), self.probs[b, agents].copy(),
                self.embedding[b, agents].copy(), roads, self.has_forecast[b, agents].copy())
            if len(self._reset_cache) > self.reset_cache_size:
                self._reset_cache.popitem(last=False)

    def after_step(self, engine: SceneBatch) -> None:
        """Nothing: forecasts are computed lazily when observed."""

    def _predict(self, engine: SceneBatch, rows: list[tuple[int, np.ndarray]],
                 observed: dict[int, np.ndarray] | None = None) -> None:
        """Forecast agents `rows` = [(scene slot, track indices)] from the simulated state; fill the tables.
        With `observed` (slot -> tracks whose forecast is read), the other rows get only their embedding (the
        decoder, trajectories and aggregation skip them). The features of every scene come from the engine's
        arrays in one gather (`simulated_windows`): the values of `build_features` on `simulated_scenario` views."""
        torch = self.torch
        st = engine.state
        rows = [(b, np.unique(a)) for b, a in rows if len(a)]
        if not rows:
            return
        history = self.model.cfg.features.history_steps
        slots = np.array([b for b, _ in rows], np.int64)
        scenarios = [engine.scenarios[b] for b in slots]
        num_tracks = np.array([sc.num_tracks for sc in scenarios], np.int64)
        agents = [ags[ags < n] for (_, ags), n in zip(rows, num_tracks)]
        steps = st.step[slots].astype(np.int64)
        counts = np.array([a.size for a in agents])
        row_slot = np.repeat(slots, counts)
        row_agent = np.concatenate(agents)
        tracks = self.simulated_windows(st.xy, st.heading, st.speed, st.valid, st.object_type, slots, steps,
                                        [sc.size for sc in scenarios], history)
        fcfg = self.model.cfg.features
        # inference_mode: cheaper than no_grad; outputs leave as numpy, encodings stay inside
        with torch.inference_mode(), torch_threads(torch, PREDICTOR_THREADS):
            batch = self.build_features(tracks, scenarios, agents, steps, fcfg, view_steps=np.minimum(steps, history),
                                        road=False, cache=self.road_cache)
            road = None
            state = self.model.state_embedding(batch)  # once: the road encoder's context and part of the embedding
            if self.model.road_encoder is not None:
                road = self._road_encodings(engine, slots, agents, steps, row_slot, row_agent, tracks, state)
            embedding, road = self.model.encode(batch, road, state=state)
            need = None
            if observed is not None:
                seen = np.zeros(self.has.shape, bool)
                for b, tracks_seen in observed.items():
                    seen[b, tracks_seen] = True
                need = seen[row_slot, row_agent]
            fc = None if need is None or need.all() else torch.from_numpy(np.flatnonzero(need))
            out = None
            if fc is None:
                out = self.model.decode(embedding, batch["current_speed"], batch["agent_size"])
            elif len(fc):
                out = self.model.decode(embedding[fc], batch["current_speed"][fc], batch["agent_size"][fc])
            # Still inside the one-thread block: the tables' torch conversions, outside it at the caller's thread
            # count (2 by default), woke torch's thread pool every call, and its spin-waits cost up to ~5 ms of this
            # thread's CPU per call when the other core was busy.
            self.embedding[row_slot, row_agent] = embedding.numpy()
            if out is not None:
                slot, agent = row_slot, row_agent
                if fc is not None:
                    slot, agent = slot[fc.numpy()], agent[fc.numpy()]
                self._store_forecasts(st, slot, agent, out)
        self.calls += 1
        self.rows += row_agent.size
        self.has[row_slot, row_agent] = True
        self.refresh_step[slots] = st.step[slots]

    def _store_forecasts(self, st: Any, slot: np.ndarray, agent: np.ndarray, out: Any) -> None:
        """Forecasts `out` (rows = (slot, agent)) moved to the scene frame, into the tables."""
        # Agent frame at the step -> scene frame: rotate by the agent's heading, shift by its position.
        pos = np.ascontiguousarray(st.at("xy")[slot, agent])
        hd = np.ascontiguousarray(st.at("heading")[slot, agent])

        def table(x: Any) -> np.ndarray:
            return np.ascontiguousarray(x[:, :, : self.stored].double().numpy())

        # Agent frame -> scene frame (means rotated and shifted; Sigma' = R Sigma R^T, R the rotation by the agent's
        # heading), a shorter model horizon holding its last step: one kernel writing the tables' rows.
        kernels.store_forecasts((np.asarray(slot, np.int64), np.asarray(agent, np.int64)), pos, hd, table(out.means),
                                (table(out.sigma_x), table(out.sigma_y), table(out.rho)), self.means, self.covs)
        self.probs[slot, agent] = out.log_probs.double().exp().numpy()
        self.has_forecast[slot, agent] = True

    def _put_roads(self, slot: np.ndarray, agent: np.ndarray, at: np.ndarray, enc: Any) -> None:
        """Store road encodings `enc` [n,W] of agents (slot, agent), computed at steps `at`."""
        torch = self.torch
        with torch.inference_mode():  # the table is an inference tensor: written inside inference mode only
            if self._road_enc is None:
                self._road_enc = torch.zeros(self._road_at.shape + (enc.shape[-1],), dtype=enc.dtype)
            self._road_enc[torch.from_numpy(slot), torch.from_numpy(agent)] = enc
        self._road_at[slot, agent] = at
        self._road_has[slot, agent] = True

    def _road_encodings(self, engine: SceneBatch, slots: np.ndarray, agents: list[np.ndarray], steps: np.ndarray,
                        row_slot: np.ndarray, row_agent: np.ndarray, tracks: dict[str, np.ndarray], state: Any
                        ) -> Any:
        """Road encodings [rows, W]: stored ones (at most `road_refresh` steps old) and, for the rest only, road
        features and the road encoder run on just those rows (their state embeddings taken from `state`, that of
        every row of `batch`, the no-road features)."""
        torch = self.torch
        row_step = np.repeat(steps, [a.size for a in agents])
        age = row_step - self._road_at[row_slot, row_agent]
        miss = ~(self._road_has[row_slot, row_agent] & (age >= 0) & (age < self.road_refresh))
        if miss.any():
            ends = np.cumsum([len(a) for a in agents])
            # Every scene slot of the engine is in the call (with no agents where nothing is stale): the scene list,
            # and so the road cache's concatenated segment grids, changes only when a slot loads a new scene (not
            # with the slots a call covers). Stale rows are ordered by call scene, the slots ascending within it.
            sub_agents = [np.zeros(0, np.int64)] * engine.B
            for i, b in enumerate(slots):
                sub_agents[b] = agents[i][miss[ends[i] - len(agents[i]): ends[i]]]
            # The agents' poses at their step, as build_features takes them (float64 of the float32 pose).
            scene = np.repeat(np.arange(len(agents)), [a.size for a in agents])[miss]
            n_max = tracks["xy"].shape[1]
            flat = scene * n_max + row_agent[miss]
            poses = np.concatenate([tracks["xy"].reshape(-1, tracks["xy"].shape[2], 2)[flat, -1],
                                    tracks["heading"].reshape(-1, tracks["heading"].shape[2])[flat, -1:]], -1)
            by_slot = np.argsort(row_slot[miss], kind="stable")  # the rows in slot order, as the slot list has them
            loaded = engine.scenarios[int(slots[0])]
            scene_list = [loaded if sc is None else sc for sc in engine.scenarios]  # (an unloaded slot has no rows)
            sub = self.road_features_at(scene_list, sub_agents, engine.state.step, poses[by_slot],
                                        self.model.cfg.features, cache=self.road_cache)
            back = np.empty_like(by_slot)
            back[by_slot] = np.arange(by_slot.size)
            sub = {k: v[torch.from_numpy(back)] for k, v in sub.items()}
            rows = torch.from_numpy(np.flatnonzero(miss))
            enc = self.model.road_encodings(sub, state.index_select(0, rows))
            self._put_roads(row_slot[miss], row_agent[miss], row_step[miss], enc)
        return self._road_enc[torch.from_numpy(row_slot), torch.from_numpy(row_agent)]

    # ---- serving ------------------------------------------------------------------------
    def observe(self, engine: SceneBatch, idx: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
        """The `prediction` observation [B,A,...] for the K agents `idx [B,A,K]` (mask [B,A,K])."""
        from mpp_env.envs.observation import finite_observation

        self._ensure_tables(engine)
        st = engine.state
        every = self.cfg.forecast_every
        age_now = st.step - self.refresh_step
        # Scenes refresh together on the engine's clock; an old forecast or a new episode also triggers one.
        due = (self.refresh_step < 0) | (age_now >= every) | ((engine.tick % every == 0) & (age_now > 0))
        due = self._from_reset_cache(engine, due)
        if due.any():
            rows, observed = [], {}
            for b in np.nonzero(due)[0]:
                seen = idx[b][mask[b]]
                want = np.concatenate([seen, engine.ctrl[b][engine.active[b]]])
                rows.append((int(b), want.astype(np.int64)))
                observed[int(b)] = seen
            self.has[due] = False
            self.has_forecast[due] = False
            self._predict(engine, rows, observed)
            self._to_reset_cache(engine, rows)
        age = np.clip(st.step - self.refresh_step, 0, None)
        bidx = np.arange(engine.B)[:, None, None]
        pmask = mask & self.has_forecast[bidx, idx]
        xy, heading, speed = engine.ctrl_pose()
        m, h = self.means.shape[2], self.horizon
        means = np.empty(idx.shape + (m, h, 2), np.float32)
        covs = np.empty(idx.shape + (m, h, 3), np.float32)
        # One kernel: the stored steps still ahead (the last held), into each controlled frame, as (sigma_x, sigma_y,
        # rho); zero where no forecast is shown.
        kernels.served_forecasts(self.means, self.covs, idx, pmask, age, (xy, heading, speed), means, covs)
        emb = take(self.embedding, engine.ctrl)
        emb_ok = take(self.has[..., None], engine.ctrl)[..., 0] & engine.active
        return {
            "embedding": finite_observation(emb, emb_ok),
            "means": means,
            "covariances": covs,
            "probs": finite_observation(self.probs[bidx, idx], pmask),
            "mask": pmask.astype(np.int8),
        }

    def scene_forecasts(self, engine: SceneBatch, b: int, agents: np.ndarray) -> dict[str, np.ndarray]:
        """Forecasts of `agents` in scene b's frame (for rendering): means [K,M,H,2], covariances, probs, mask."""
        self._ensure_tables(engine)
        age = max(int(engine.state.step[b] - self.refresh_step[b]), 0)
        t_idx = np.minimum(age + np.arange(self.horizon), self.stored - 1)
        var = self.covs[b, agents][:, :, t_idx]
        sx, sy = np.sqrt(np.maximum(var[..., 0], 1e-12)), np.sqrt(np.maximum(var[..., 2], 1e-12))
        cov = np.stack([sx, sy, np.clip(var[..., 1] / (sx * sy), -0.999, 0.999)], -1)
        return {"means": self.means[b, agents][:, :, t_idx], "covariances": cov,
                "probs": self.probs[b, agents], "mask": self.has_forecast[b, agents]}

    def sim_agent_targets(self, engine: SceneBatch) -> tuple[np.ndarray, np.ndarray]:
        """Next positions [B,N,2] of the simulated agents: the most likely mode one step ahead (refreshed now)."""
        self._ensure_tables(engine)
        st = engine.state
        want = st.simulated & st.at("valid")
        self._predict(engine, [(int(b), np.nonzero(want[b])[0]) for b in range(engine.B)])
        best = self.probs.argmax(-1)  # [B,N]
        nxt = gather(self.means[:, :, :, 0], best[..., None, None], 2)[:, :, 0]
        # The refresh for the observation must still run after the step.
        self.refresh_step[:] = -1
        return nxt, want & self.has_forecast
