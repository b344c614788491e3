"""Forecaster: the MultiPath++ predictor run on the SIMULATED history of every scene of a SceneBatch.

One predictor call per refresh covers every agent of every scene that needs a forecast (the K
nearest of each controlled agent, and the controlled agents themselves for their embedding).
Forecasts are kept in each scene's frame and, between refreshes (`forecast_every` > 1), shifted
in time by the steps elapsed and moved into the current ego frame, so they stay correct in time
and space. Agents that became one of the K nearest since the last refresh are masked until the next.
torch and the predictor are imported here only, when an env with a predictor is built.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mpp_env.envs.batch import SceneBatch, take, to_frame
from mpp_env.envs.config import EnvConfig


def rotate_covariance(vxx: np.ndarray, vxy: np.ndarray, vyy: np.ndarray, c: np.ndarray, s: np.ndarray
                      ) -> np.ndarray:
    """R Sigma R^T of 2x2 covariances given by their unique entries, R the rotation (c, s) -> [..., 3]."""
    cc, ss, cs = c * c, s * s, c * s
    out_xx = cc * vxx - 2 * cs * vxy + ss * vyy
    out_yy = ss * vxx + 2 * cs * vxy + cc * vyy
    out_xy = cs * (vxx - vyy) + (cc - ss) * vxy
    return np.stack([out_xx, out_xy, out_yy], -1)


class PredictorUnavailableError(RuntimeError):
    """The requested predictor checkpoint cannot be loaded."""


def load_predictor(predictor: Any) -> Any:
    """A MultiPathPP model from `default`, a checkpoint path, or a model instance (returned as is)."""
    from mpp_env.predictor import MultiPathPP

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
        from mpp_env.predictor import RoadEncodingCache
        from mpp_env.predictor.features import RoadCache, build_features

        self.torch = torch
        self.build_features = build_features
        self.model = model.eval()
        self.cfg = cfg
        self.model_horizon = int(model.cfg.horizon)
        self.horizon = min(cfg.forecast_horizon, self.model_horizon)
        self.stored = min(self.model_horizon, self.horizon + cfg.forecast_every - 1)
        self.road_cache = RoadCache(max_scenes=64)  # bounded: a WOMD-sized map is megabytes
        self.road_encodings = RoadEncodingCache(refresh_interval=road_refresh)
        probe = random_scenario(0, num_tracks=3, num_steps=12, num_map_points=20, num_polylines=4)
        with torch.no_grad():
            out = self.model(build_features([probe], [np.array([0])], [probe.current_index], model.cfg.features,
                                            cache=RoadCache()))
        self.dims = (int(out.embedding.shape[1]), int(out.means.shape[1]), self.horizon)
        self.num_modes = self.dims[1]
        self._tables_for: tuple[int, int] | None = None
        self.calls = 0
        self.rows = 0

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
        self.has = np.zeros((b, n), bool)
        self.refresh_step = np.full(b, -1, np.int64)
        self.episode = np.zeros(b, np.int64) if self._tables_for is None else self.episode
        self._tables_for = (b, n)

    def reset_slots(self, engine: SceneBatch, slots: list[int]) -> None:
        self._ensure_tables(engine)
        self.has[slots] = False
        self.refresh_step[slots] = -1
        self.episode[slots] += 1

    def after_step(self, engine: SceneBatch) -> None:
        """Nothing: forecasts are computed lazily when observed."""

    def _predict(self, engine: SceneBatch, rows: list[tuple[int, np.ndarray]]) -> None:
        """Forecast agents `rows` = [(scene slot, track indices)] from the simulated state; fill the tables."""
        torch = self.torch
        st = engine.state
        rows = [(b, np.unique(a)) for b, a in rows if len(a)]
        if not rows:
            return
        views, agents, steps, keys = [], [], [], []
        for b, ags in rows:
            sc = engine.scenarios[b]
            n, t = sc.num_tracks, sc.num_steps
            ags = ags[ags < n]
            hd = st.heading[b, :n, :t]
            vel = np.stack([np.cos(hd), np.sin(hd)], -1) * st.speed[b, :n, :t, None]
            views.append(sc.replace(xy=st.xy[b, :n, :t].astype(np.float32),
                                    heading=st.heading[b, :n, :t].astype(np.float32),
                                    velocity=vel.astype(np.float32), valid=st.valid[b, :n, :t].copy()))
            agents.append(ags)
            steps.append(int(st.step[b]))
            keys += [(b, int(self.episode[b]), int(a)) for a in ags]
        step_per_row = [s for s, a in zip(steps, agents) for _ in a]
        fcfg = self.model.cfg.features
        with torch.no_grad():
            enc = self.road_encodings.get(keys, step_per_row)
            if enc is None:
                batch = self.build_features(views, agents, steps, fcfg, cache=self.road_cache)
                out = self.model(batch)
                if out.road_encoding is not None:
                    self.road_encodings.put(keys, step_per_row, out.road_encoding)
            else:
                batch = self.build_features(views, agents, steps, fcfg, road=False, cache=self.road_cache)
                out = self.model(batch, road_encoding=enc)
        self.calls += 1
        self.rows += len(keys)
        scene = batch["scene_index"].numpy()
        slot = np.array([rows[i][0] for i in scene])
        agent = batch["agent_index"].numpy()
        # Agent frame at the step -> scene frame: rotate by the agent's heading, shift by its position.
        pos = st.at("xy")[slot, agent]
        hd = st.at("heading")[slot, agent]
        c, s = np.cos(hd)[:, None, None], np.sin(hd)[:, None, None]
        mu = out.means[:, :, : self.stored].double().numpy()
        means = np.stack([c * mu[..., 0] - s * mu[..., 1], s * mu[..., 0] + c * mu[..., 1]], -1) + pos[:, None, None]
        sx, sy = out.sigma_x[:, :, : self.stored].double().numpy(), out.sigma_y[:, :, : self.stored].double().numpy()
        rho = out.rho[:, :, : self.stored].double().numpy()
        # Agent frame -> scene frame: Sigma' = R Sigma R^T with R the rotation by the agent's heading.
        cov = rotate_covariance(sx**2, rho * sx * sy, sy**2, np.cos(hd)[:, None, None], np.sin(hd)[:, None, None])
        h_have = means.shape[2]
        if h_have < self.stored:  # a shorter model horizon: hold the last step
            pad = ((0, 0), (0, 0), (0, self.stored - h_have))
            means = np.pad(means, pad + ((0, 0),), mode="edge")
            cov = np.pad(cov, pad + ((0, 0),), mode="edge")
        self.means[slot, agent] = means
        self.covs[slot, agent] = cov
        self.probs[slot, agent] = out.log_probs.double().exp().numpy()
        self.embedding[slot, agent] = out.embedding.double().numpy()
        self.has[slot, agent] = True
        for b, _ in rows:
            self.refresh_step[b] = st.step[b]

    # ---- serving ------------------------------------------------------------------------
    def observe(self, engine: SceneBatch, idx: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
        """The `prediction` observation [B,A,...] for the K agents `idx [B,A,K]` (mask [B,A,K])."""
        from mpp_env.envs.observation import _finite

        self._ensure_tables(engine)
        st = engine.state
        due = (self.refresh_step < 0) | (st.step - self.refresh_step >= self.cfg.forecast_every)
        if due.any():
            rows = []
            for b in np.nonzero(due)[0]:
                want = np.concatenate([idx[b][mask[b]], engine.ctrl[b][engine.active[b]]])
                rows.append((int(b), want.astype(np.int64)))
            self.has[due] = False
            self._predict(engine, rows)
        age = np.clip(st.step - self.refresh_step, 0, None)
        h = self.horizon
        bidx = np.arange(engine.B)[:, None, None]
        means = self.means[bidx, idx]  # [B,A,K,M,S,2]
        covs = self.covs[bidx, idx]  # [B,A,K,M,S,3]
        if (age == 0).all():
            means, covs = means[..., :h, :], covs[..., :h, :]
        else:  # forecasts made `age` steps ago: drop the steps already past, hold the last one
            t_idx = np.minimum(age[:, None] + np.arange(h)[None], self.stored - 1)  # [B,H]
            tsel = t_idx[:, None, None, None, :, None]
            means = np.take_along_axis(means, tsel, 4)
            covs = np.take_along_axis(covs, tsel, 4)
        xy, heading, _ = engine.ctrl_pose()
        means = to_frame(means, xy, heading)
        c = np.cos(-heading)[:, :, None, None, None]
        s = np.sin(-heading)[:, :, None, None, None]
        var = rotate_covariance(covs[..., 0], covs[..., 1], covs[..., 2], c, s)
        vxx, vxy, vyy = var[..., 0], var[..., 1], var[..., 2]
        sx = np.sqrt(np.maximum(vxx, 1e-12))
        sy = np.sqrt(np.maximum(vyy, 1e-12))
        rho = np.clip(vxy / (sx * sy), -0.999, 0.999)
        pmask = mask & self.has[bidx, idx]
        emb = take(self.embedding, engine.ctrl)
        emb_ok = take(self.has[..., None], engine.ctrl)[..., 0] & engine.active
        return {
            "embedding": _finite(emb, emb_ok),
            "means": _finite(means, pmask),
            "covariances": _finite(np.stack([sx, sy, rho], -1), pmask),
            "probs": _finite(self.probs[bidx, idx], pmask),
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
                "probs": self.probs[b, agents], "mask": self.has[b, agents]}

    def sim_agent_targets(self, engine: SceneBatch) -> tuple[np.ndarray, np.ndarray]:
        """Next positions [B,N,2] of the simulated agents: the most likely mode one step ahead (refreshed now)."""
        self._ensure_tables(engine)
        st = engine.state
        want = st.simulated & st.at("valid")
        self._predict(engine, [(int(b), np.nonzero(want[b])[0]) for b in range(engine.B)])
        best = self.probs.argmax(-1)  # [B,N]
        nxt = np.take_along_axis(self.means[:, :, :, 0], best[..., None, None], 2)[:, :, 0]
        # The refresh for the observation must still run after the step.
        self.refresh_step[:] = -1
        return nxt, want & self.has
