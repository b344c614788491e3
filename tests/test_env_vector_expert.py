"""Expert actions through the batched env reproduce the log in every slot, whatever the sdc's track index.

Guards against a controlled-agent pose cached while several slots are (re)loaded at once: the
intersection scenes' sdc is not track 0, so a stale pose shows up as metres of divergence at step 1.
"""

from __future__ import annotations

import numpy as np

import mpp_env
from mpp_env.data import ScenarioStore


def test_expert_replay_in_every_slot_of_a_vector_env() -> None:
    store = ScenarioStore("default")
    scenes = [store.get(i) for i in store.ids if "intersection" in i or "roundabout" in i][:6]
    assert any(sc.sdc_index != 0 for sc in scenes)
    vec = mpp_env.make_vec(4, data=scenes, predictor=None, observation={"prediction": False})
    _, info = vec.reset(seed=3)
    worst_mean, worst_first = 0.0, 0.0
    fresh = np.ones(4, bool)  # slots whose episode just started
    for _ in range(100):  # crosses the 80-step episode end: autoreset reloads every slot
        _, _, terminated, truncated, info = vec.step(info["expert_action"])
        divergence = np.asarray(info["metric_log_divergence"])
        worst_mean = max(worst_mean, float(divergence.max()))
        if fresh.any():
            worst_first = max(worst_first, float(divergence[fresh].max()))
        fresh = np.asarray(terminated) | np.asarray(truncated)
    vec.close()
    assert worst_first < 0.1  # metres, on the first step of every episode in every slot
    assert worst_mean < 0.5
