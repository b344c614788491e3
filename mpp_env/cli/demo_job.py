"""The job behind `mpp demo` (cli/demo.py is its command line): one episode of MPPReplay-v0 on a default
scenario driven by the shipped prediction-aware policy (or its prediction-blind twin, or the logged expert action)
when the environment can be made, else a replay of the logged scenario; prints the episode metrics, writes a
top-down picture and a video, prints timings.

Layering: `mpp_env` never imports `policies` or `train` at module import time (they build on it). The demo is
the top of the stack, so `load_controller` imports `policies` lazily, inside the function, and falls back to the
expert action (saying why) when the policy cannot be loaded.

First run: most of a fresh clone's first demo is numba compiling the kernels into its cache. When any kernel's
cache is missing, a helper process starts at once and compiles the kernels of demo_kernel_list.py (every kernel
the episode calls, with its argument types: cli/demo_kernels.py) while this process imports torch and loads the
policy; then this process compiles from the same list, each taking the costliest entry the other has not claimed,
so the work splits over both cores. The episode starts when both are done and loads every kernel from the cache.
Later runs find the cache and start no helper.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpp_env.data.enums import ObjectType
from mpp_env.data.scenario import Scenario
from mpp_env.data.store import ScenarioStore

ENV_ID = "MPPReplay-v0"
MAX_EPISODE_STEPS = 300
_METRIC_KEYS = ("episode_metrics", "metrics", "episode")
# --controller name -> shipped checkpoint file in policies/checkpoints/ (None: the logged expert action): the
# behaviour-cloned prediction-aware policy and its blind twin (observation version 2).
CONTROLLERS: dict[str, str | None] = {"policy": "set_aware.pt", "policy_blind": "set_blind.pt", "expert": None}
Controller = Callable[[Any, dict[str, Any]], np.ndarray]  # (observation, info) -> action


def expert_action(env: Any) -> Controller:
    """The inverse-dynamics expert action from info (zero action when absent, a random one without a shape)."""
    zero = np.zeros(env.action_space.shape, env.action_space.dtype) if env.action_space.shape else None

    def act(obs: Any, info: dict[str, Any]) -> np.ndarray:
        action = info.get("expert_action", zero)
        return env.action_space.sample() if action is None else action

    return act


def shipped_checkpoint(name: str) -> Path:
    """Path of a shipped policy checkpoint (`set_aware.pt`, `set_blind.pt`) beside the `policies` package."""
    import importlib.util

    spec = importlib.util.find_spec("policies")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("the `policies` package is not installed")
    return Path(next(iter(spec.submodule_search_locations))) / "checkpoints" / name


def policy_action(actor: Any) -> Controller:
    """A single gym observation dict -> the actor's deterministic action (`policies.InferenceActor`: plain PyTorch,
    no TorchRL import; a batch of one, keys nested as the observation nests them)."""
    import torch

    def to_tensor(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: to_tensor(v) for k, v in value.items()}
        t = torch.as_tensor(np.asarray(value))[None]
        return t.to(torch.float32) if t.dtype == torch.float64 else t

    def act(obs: Any, info: dict[str, Any]) -> np.ndarray:
        return actor(to_tensor(obs))[0].numpy()

    return act


def with_expert_fallback(controller: Controller, env: Any) -> Controller:
    """`controller`, switching for good to the expert action (printing why) the first time it raises."""
    expert = expert_action(env)
    failed: list[str] = []

    def act(obs: Any, info: dict[str, Any]) -> np.ndarray:
        if not failed:
            try:
                return controller(obs, info)
            except Exception as e:  # an observation the policy cannot read (other layout, no forecasts, ...)
                failed.append(f"{type(e).__name__}: {e}")
                print(f"the policy cannot drive this env ({failed[0]}): driving the logged expert action instead")
        return expert(obs, info)

    act.failed = failed  # type: ignore[attr-defined]
    return act


def load_controller(name: str = "policy") -> tuple[Any | None, str]:
    """(actor, description) of the shipped policy `name` (see CONTROLLERS), or (None, why it cannot be loaded).

    `expert` gives (None, ""): the caller drives the logged expert action.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; expected one of {sorted(CONTROLLERS)}")
    file = CONTROLLERS[name]
    if file is None:
        return None, ""
    try:
        # Lazy: mpp_env must not import policies at module import time. The inference actor gives the TorchRL
        # actor's deterministic actions (tests/test_policies_inference.py) without importing TorchRL (~3 s).
        from policies import load_inference_actor

        actor = load_inference_actor(shipped_checkpoint(file))
    except Exception as e:  # no torch policy stack, missing or unreadable file: the demo still runs
        return None, f"shipped policy {file} cannot be loaded ({type(e).__name__}: {e})"
    return actor, f"{name} ({file})"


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


def make_env(data: str = "default", use_prediction: bool = True, options: dict[str, Any] | None = None
             ) -> tuple[Any | None, str]:
    """MPPReplay-v0 with rgb_array rendering (forecasts off for a prediction-blind policy; `options`, such as the
    forecast_every the policy is served with, passed on), or None and why not."""
    try:
        import gymnasium

        import mpp_env.envs  # noqa: F401  (registers MPPReplay-v0)
    except Exception as e:  # not written yet, or broken: the demo replays the log and says why
        return None, f"environment not available ({type(e).__name__}: {e})"
    kwargs: dict[str, Any] = {"render_mode": "rgb_array", **(options or {})}
    if data != "default":
        kwargs["data"] = data
    if not use_prediction:
        kwargs.update(predictor=None, observation={"prediction": False})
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


# Modules whose numba kernels a demo episode compiles (their cache decides whether a helper warms them).
KERNEL_MODULES = ("mpp_env.envs.kernels", "mpp_env.sim.dynamics", "mpp_env.sim.agents", "mpp_env.metrics.closed_loop",
                  "mpp_env.predictor.road_kernels", "mpp_env.predictor.aggregation_kernel",
                  "mpp_env.predictor.fused_kernels")


def no_kernel_cache_at_all() -> bool:
    """Whether the kernel modules' folders hold no numba cache index at all (a fresh clone), known without
    importing them (which imports torch): the helper can then start before this process's imports."""
    if os.environ.get("NUMBA_CACHE_DIR"):  # numba caches elsewhere: ask the kernels (kernel_cache_missing)
        return False
    package = Path(__file__).resolve().parents[1]
    folders = {package.joinpath(*name.split(".")[1:-1], "__pycache__") for name in KERNEL_MODULES}
    return not any(next(folder.glob("*.nbi"), None) for folder in folders if folder.is_dir())


def kernel_cache_missing() -> bool:
    """Whether some kernel of KERNEL_MODULES has no numba cache index on disk yet (a first run)."""
    import importlib

    from numba.core.registry import CPUDispatcher

    try:
        for name in KERNEL_MODULES:
            module = importlib.import_module(name)
            for kernel in vars(module).values():
                if isinstance(kernel, CPUDispatcher) and kernel.py_func.__module__ == name:
                    if not os.path.exists(kernel._cache._cache_file._index_path):
                        return True
    except Exception:  # another numba layout: never start a helper on a guess
        return False
    return False


@dataclass
class KernelWarmup:
    """The first run's helper process and the folder where it and the demo claim kernels to compile."""

    process: subprocess.Popen
    claims: Path
    prediction: bool = True


def start_kernel_warmup(prediction: bool = True) -> KernelWarmup | None:
    """A quiet helper process compiling demo_kernel_list's kernels (the predictor's too when `prediction`) when
    the kernel cache is missing, else None. On a fresh clone it starts before this process imports anything heavy.
    """
    if not no_kernel_cache_at_all():
        import mpp_env.envs  # noqa: F401  (the exact check below imports the kernel modules anyway)

        if not kernel_cache_missing():
            return None
    claims = Path(tempfile.mkdtemp(prefix="mpp-demo-kernels-"))
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}
    code = f"from mpp_env.cli.demo_job import warm_kernels; warm_kernels({str(claims)!r}, {prediction!r})"
    try:
        process = subprocess.Popen([sys.executable, "-c", code], env=env, stdin=subprocess.DEVNULL,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    except OSError:  # no process to spare: this process compiles everything itself
        shutil.rmtree(claims, ignore_errors=True)
        return None
    return KernelWarmup(process, claims, prediction)


def warm_kernels(claims: str | None = None, prediction: bool = True) -> int:
    """Compile the demo's kernels (demo_kernel_list.py) not claimed by another process sharing `claims`;
    the predictor's only when `prediction`. Returns how many this process compiled or loaded."""
    from mpp_env.cli.demo_kernel_list import KERNELS
    from mpp_env.cli.demo_kernels import compile_kernels

    kernels = KERNELS if prediction else [k for k in KERNELS if not k[0].startswith("mpp_env.predictor.")]
    return compile_kernels(claims, kernels)


def wait_for_kernel_warmup(helper: KernelWarmup | None, timeout: float = 600.0) -> None:
    """Compile this process's share of the kernels, then wait (up to `timeout` s) for the helper to finish its
    last one: compiling that one here too would only duplicate the work."""
    if helper is not None:
        warm_kernels(str(helper.claims), helper.prediction)
        try:
            helper.process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:  # stuck or starved: the episode compiles the rest here
            pass


def stop_kernel_warmup(helper: KernelWarmup | None) -> None:
    """End the helper if it is still running (its finished kernels stay cached) and remove the claims."""
    if helper is None:
        return
    process = helper.process
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    shutil.rmtree(helper.claims, ignore_errors=True)


def _episode_metrics(info: dict[str, Any]) -> dict[str, Any] | None:
    for key in _METRIC_KEYS:
        value = info.get(key)
        if isinstance(value, dict) and value:
            return value
    return None


def run_env_episode(
    env: Any, scenario_id: str, seed: int = 0, controller: Controller | None = None, controller_name: str = ""
) -> dict[str, Any]:
    """One episode driven by `controller` (default: the expert action from info); frames from env.render()."""
    obs, info = env.reset(seed=seed, options={"scenario": scenario_id})
    act = controller or expert_action(env)
    has_prediction = isinstance(obs, dict) and "prediction" in obs
    frames = []
    total_reward, steps = 0.0, 0
    frame = env.render()
    if isinstance(frame, np.ndarray):
        frames.append(frame)
    terminated = truncated = False
    while not (terminated or truncated) and steps < MAX_EPISODE_STEPS:
        action = act(obs, info)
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
        "controller": controller_name or ("expert_action" if "expert_action" in info else "zero action"),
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


def _run_env_part(result: dict[str, Any], frames: list[np.ndarray], timings: dict[str, float], data: str,
                  scene: Scenario, controller: str, helper: KernelWarmup | None = None) -> None:
    """The env episode of run_demo: fills result, frames and timings['episode'] in place. With a kernel warm-up
    `helper`, this process loads the policy, compiles its share of the kernels and waits for the helper's before
    it makes the env (whose predictor calls its kernels at once)."""
    t = time.perf_counter()
    actor, described = load_controller(controller)
    if actor is None and controller != "expert":
        print(f"{described}: driving the logged expert action instead")
    use_prediction = actor is None or bool(getattr(actor.policy_config, "use_prediction", True))
    wait_for_kernel_warmup(helper)
    env, why = make_env(data, use_prediction, getattr(actor, "env_options", None))
    if env is None:
        print(f"{why}: replaying the log instead")
    else:
        try:
            act = with_expert_fallback(policy_action(actor), env) if actor is not None else None
            episode = run_env_episode(env, scene.scenario_id, controller=act,
                                      controller_name=described if actor is not None else "")
            if act is not None and act.failed:  # type: ignore[attr-defined]
                episode["controller"] = f"expert_action (the policy failed: {act.failed[0]})"  # type: ignore
                episode["policy_error"] = act.failed[0]  # type: ignore[attr-defined]
        except Exception as e:  # the demo still writes the replay; the error is shown
            print(f"{ENV_ID} episode failed: {type(e).__name__}: {e}: replaying the log instead")
            result["env_error"] = f"{type(e).__name__}: {e}"
        else:
            frames.extend(episode.pop("frames"))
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


def run_demo(
    out_dir: str | os.PathLike[str] = "mpp_demo",
    scenario: str | None = None,
    data: str = "default",
    use_env: bool = True,
    size: int = 512,
    controller: str = "policy",
    warm_up: bool = True,
) -> dict[str, Any]:
    """Run the demo into `out_dir`; returns what it wrote ({'picture', 'video', 'mode', 'timings', ...}).

    `controller`: `policy` (shipped prediction-aware policy), `policy_blind` (its twin) or `expert`.
    `warm_up`: on a cold kernel cache, compile the kernels on two cores first (see the module docstring).
    """
    from mpp_env.visualization.render import log_replay_frames
    from mpp_env.visualization.video import mp4_available, save_picture, write_video

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    # first, so that on a fresh clone the helper starts before this process imports torch
    helper = start_kernel_warmup(prediction=controller != "policy_blind") if use_env and warm_up else None
    out = Path(out_dir)
    store = ScenarioStore(data)
    scene = pick_scenario(store, scenario)
    timings["load"] = time.perf_counter() - t0
    print(scene_summary(scene))

    result: dict[str, Any] = {"scenario_id": scene.scenario_id, "mode": "log replay"}
    frames: list[np.ndarray] = []
    try:
        if use_env:
            _run_env_part(result, frames, timings, data, scene, controller, helper)
    finally:
        stop_kernel_warmup(helper)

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


def record_demo_kernels() -> list[Any]:
    """The kernels a demo episode calls, recorded from a cold run of it in this process, costliest first (what
    `python -m mpp_env.cli.demo_kernels` writes into demo_kernel_list.py; run it with an empty NUMBA_CACHE_DIR)."""
    import tempfile

    from mpp_env.cli.demo_kernels import record_kernel_calls

    with tempfile.TemporaryDirectory() as out, record_kernel_calls() as calls:
        run_demo(out, use_env=True, controller="policy", warm_up=False)
    return sorted(calls, key=lambda k: -k[3])
