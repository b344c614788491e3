"""Frames of a SceneBatch slot: H8's fast renderer (mpp_env.visualization) with the simulated state,
the controlled agent's route and the forecasts of its K nearest agents."""

from __future__ import annotations

import numpy as np

from mpp_env.envs.batch import SceneBatch


def render_scene(engine: SceneBatch, b: int, width: int = 512, height: int = 512) -> np.ndarray:
    """RGB frame [height, width, 3] uint8 of scene slot b at its current step."""
    from mpp_env.envs.observation import nearest_agents
    from mpp_env.visualization import render_frame

    st = engine.state
    sc = engine.scenarios[b]
    n, t = sc.num_tracks, int(st.step[b])
    ctrl = engine.ctrl[b][engine.ctrl_mask[b]]
    forecasts = None
    if engine.predictor is not None and engine.cfg.part("prediction"):
        idx, mask = nearest_agents(engine, engine.cfg.max_agents)
        agents = idx[b, 0][mask[b, 0]]
        if agents.size:
            f = engine.predictor.scene_forecasts(engine, b, agents)
            forecasts = {k: v[f["mask"]] for k, v in f.items() if k != "mask"}
            if not len(forecasts["means"]):
                forecasts = None
    route = None
    if ctrl.size:  # the first controlled slot's logged path
        a, paths = int(np.argmax(engine.ctrl_mask[b])), engine.controlled_paths
        route = paths.xy[b, a, : max(int(paths.count[b, a]), 1)]
    return render_frame(sc, min(t, sc.num_steps - 1), xy=st.xy[b, :n, t].astype(np.float32),
                        heading=st.heading[b, :n, t].astype(np.float32), valid=st.valid[b, :n, t],
                        controlled=ctrl, simulated=st.simulated[b, :n], forecasts=forecasts,
                        route=None if route is None else route.astype(np.float32), width=width, height=height)
