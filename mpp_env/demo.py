"""`mpp demo`: one episode of MPPReplay-v0 on a default scenario when the environment can be made,
else a replay of the logged scenario; writes a top-down picture and a video, prints timings.

Grows with the project: the environment part runs as soon as `mpp_env.envs` registers
MPPReplay-v0 (expert actions today; a trained policy once the training issue ships one).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from mpp_env.data.enums import ObjectType
from mpp_env.data.scenario import Scenario
from mpp_env.data.store import ScenarioStore

ENV_ID = "MPPReplay-v0"
MAX_EPISODE_STEPS = 300
_METRIC_KEYS = ("episode_metrics", "metrics", "episode")


def scene_summary(scenario: Scenario) -> str:
    """One line describing a scene: id, source and kind, agents by type, steps, map size."""
    valid_any = scenario.valid.any(1)
    counts = np.bincount(scenario.object_type[valid_any].astype(np.int64), minlength=len(ObjectType))
    agents = ", ".join(f"{int(c)} {t.name.lower()}" for t, c in zip(ObjectType, counts) if c)
    kind = scenario.metadata.get("kind")
    return (
        f"scenario {scenario.scenario_id!r} ({scenario.source}{f', {kind}' if kind else ''}): "
        f"{scenario.num_tracks} tracks ({agents or 'none valid'}), {scenario.num_steps} steps at "
        f"{scenario.dt:g} s (current {scenario.current_index}), sdc {scenario.sdc_index}, "
        f"{len(scenario.tracks_to_predict)} to predict, {scenario.num_polylines} polylines / "
        f"{scenario.num_map_points} map points"
    )


def pick_scenario(store: ScenarioStore, scenario: str | None) -> Scenario:
    """The scenario named by id, else by index when `scenario` is an integer, else the first."""
    if len(store) == 0:
        raise KeyError(f"{store.path}: the store has no scenarios")
    if scenario is None:
        return store[0]
    if scenario in store.ids:
        return store.get(scenario)
    if scenario.lstrip("-").isdigit() and -len(store) <= int(scenario) < len(store):
        return store[int(scenario)]
    shown = ", ".join(store.ids[:5]) + (", ..." if len(store) > 5 else "")
    raise KeyError(f"{store.path}: no scenario {scenario!r} (ids: {shown})")


def make_env(data: str = "default") -> tuple[Any | None, str]:
    """MPPReplay-v0 with rgb_array rendering, or None and the reason it cannot be made yet."""
    try:
        import gymnasium

        import mpp_env.envs  # noqa: F401  (registers MPPReplay-v0)
    except Exception as e:  # not written yet, or broken: the demo replays the log and says why
        return None, f"environment not available ({type(e).__name__}: {e})"
    kwargs: dict[str, Any] = {"render_mode": "rgb_array"}
    if data != "default":
        kwargs["data"] = data
    try:
        return gymnasium.make(ENV_ID, **kwargs), ""
    except Exception as e:  # any failure means: try without forecasts, then fall back to the log replay
        first = f"gymnasium.make({ENV_ID!r}) failed: {type(e).__name__}: {e}"
    try:
        env = gymnasium.make(ENV_ID, predictor=None, **kwargs)
    except Exception as e:  # say why; the demo still writes the replay
        return None, f"{first}; with predictor=None: {type(e).__name__}: {e}"
    print(f"{first}: running without forecasts (predictor=None)")
    return env, ""


def _episode_metrics(info: dict[str, Any]) -> dict[str, Any] | None:
    for key in _METRIC_KEYS:
        value = info.get(key)
        if isinstance(value, dict) and value:
            return value
    return None


def run_env_episode(env: Any, scenario_id: str, seed: int = 0) -> dict[str, Any]:
    """One episode driven by the expert action from info (zero action when absent); frames from env.render()."""
    obs, info = env.reset(seed=seed, options={"scenario": scenario_id})
    zero = np.zeros(env.action_space.shape, env.action_space.dtype) if env.action_space.shape else None
    has_prediction = isinstance(obs, dict) and "prediction" in obs
    frames = []
    total_reward, steps = 0.0, 0
    frame = env.render()
    if isinstance(frame, np.ndarray):
        frames.append(frame)
    terminated = truncated = False
    while not (terminated or truncated) and steps < MAX_EPISODE_STEPS:
        action = info.get("expert_action", zero)
        if action is None:
            action = env.action_space.sample()
        obs, reward, terminated, truncated, info = env.step(action)
        total_reward += float(reward)
        steps += 1
        frame = env.render()
        if isinstance(frame, np.ndarray):
            frames.append(frame)
    return {
        "frames": frames,
        "steps": steps,
        "reward": total_reward,
        "metrics": _episode_metrics(info),
        "prediction": has_prediction,
        "terminated": bool(terminated),
        "controller": "expert_action" if "expert_action" in info else "zero action",
    }


def _format_metrics(metrics: dict[str, Any]) -> str:
    parts = []
    for k, v in metrics.items():
        if isinstance(v, (bool, np.bool_)):
            parts.append(f"{k}={bool(v)}")
        elif isinstance(v, (int, float, np.number)) or (isinstance(v, np.ndarray) and v.size == 1):
            parts.append(f"{k}={float(v):.3g}")
        else:
            parts.append(f"{k}={v}")
    return ", ".join(parts)


def run_demo(
    out_dir: str | os.PathLike[str] = "mpp_demo",
    scenario: str | None = None,
    data: str = "default",
    use_env: bool = True,
    size: int = 512,
) -> dict[str, Any]:
    """Run the demo into `out_dir`; returns what it wrote ({'picture', 'video', 'mode', 'timings', ...})."""
    from mpp_env.visualization.render import log_replay_frames
    from mpp_env.visualization.video import mp4_available, save_picture, write_video

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    out = Path(out_dir)
    store = ScenarioStore(data)
    scene = pick_scenario(store, scenario)
    timings["load"] = time.perf_counter() - t0
    print(scene_summary(scene))

    result: dict[str, Any] = {"scenario_id": scene.scenario_id, "mode": "log replay"}
    frames: list[np.ndarray] = []
    if use_env:
        t = time.perf_counter()
        env, why = make_env(data)
        if env is None:
            print(f"{why}: replaying the log instead")
        else:
            try:
                episode = run_env_episode(env, scene.scenario_id)
            except Exception as e:  # the demo still writes the replay; the error is shown
                print(f"{ENV_ID} episode failed: {type(e).__name__}: {e}: replaying the log instead")
                result["env_error"] = f"{type(e).__name__}: {e}"
            else:
                frames = episode.pop("frames")
                result.update(mode=f"{ENV_ID} episode", episode=episode)
                print(f"{ENV_ID}: {episode['steps']} steps, {episode['controller']}, reward "
                      f"{episode['reward']:.3f}, forecasts in observation: {episode['prediction']}")
                if episode["metrics"]:
                    print(f"episode metrics: {_format_metrics(episode['metrics'])}")
                if not frames:
                    print(f"{ENV_ID} render() gave no frames: the video shows the log replay")
            finally:
                env.close()
        timings["episode"] = time.perf_counter() - t

    t = time.perf_counter()
    if not frames:
        frames = list(log_replay_frames(scene, width=size, height=size))
        picture_frame = frames[min(scene.current_index, len(frames) - 1)]
    else:
        picture_frame = frames[0]
    timings["render"] = time.perf_counter() - t

    t = time.perf_counter()
    stem = f"{scene.scenario_id}".replace(os.sep, "_")
    written = [save_picture(picture_frame, out / f"{stem}.png"), write_video(frames, out / f"{stem}.gif", fps=10)]
    if mp4_available():
        written.append(write_video(frames, out / f"{stem}.mp4", fps=10))
    timings["write"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    result.update(picture=written[0], video=written[1], files=written, frames=len(frames), timings=timings)
    for path in written:
        print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KiB)")
    print(f"{result['mode']}: {len(frames)} frames; " + ", ".join(f"{k} {v:.2f} s" for k, v in timings.items()))
    return result
