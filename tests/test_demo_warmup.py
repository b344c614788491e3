"""The demo's first-run helper: started only when a kernel cache is missing, stopped with the demo, and its
workload (the env without forecasts) compiles every env kernel signature the forecasting episode uses."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from mpp_env.cli import demo_job as demo
from mpp_env.data.random_scenario import random_scenario


def test_cache_check_sees_a_missing_index(monkeypatch) -> None:
    monkeypatch.setattr(demo.os.path, "exists", lambda path: True)
    assert not demo.kernel_cache_missing()
    monkeypatch.setattr(demo.os.path, "exists", lambda path: not path.endswith(".nbi"))
    assert demo.kernel_cache_missing()


class _FakeProcess:
    def __init__(self, args, **kwargs):
        self.args, self.kwargs, self.terminated = args, kwargs, False
        started.append(self)

    def poll(self):
        return 0 if self.terminated else None

    def terminate(self):
        self.terminated = True

    def wait(self, timeout=None):
        return 0


started: list[_FakeProcess] = []


def test_helper_starts_only_on_a_cold_cache_and_is_stopped(monkeypatch) -> None:
    started.clear()
    monkeypatch.setattr(demo.subprocess, "Popen", _FakeProcess)
    monkeypatch.setattr(demo, "kernel_cache_missing", lambda: False)
    assert demo.start_kernel_warmup("default", "scene-0") is None and not started
    monkeypatch.setattr(demo, "kernel_cache_missing", lambda: True)
    helper = demo.start_kernel_warmup("some/store", "scene-0")
    assert started == [helper] and helper.args[0] == sys.executable
    assert "warm_env_kernels('some/store', 'scene-0')" in helper.args[-1]
    assert helper.kwargs["stdout"] is subprocess.DEVNULL and helper.kwargs["stderr"] is subprocess.DEVNULL
    demo.stop_kernel_warmup(helper)
    assert helper.terminated
    demo.stop_kernel_warmup(None)  # nothing started: nothing to do


_SIGNATURES = """
import json, sys
import numpy as np
from numba.core.registry import CPUDispatcher
import importlib
from mpp_env.cli import demo_job as demo
mods = [importlib.import_module(m) for m in demo.KERNEL_MODULES[:4]]  # the env's (not the predictor's)
def sigs():
    return {f"{m.__name__}.{k}": sorted(map(str, d.signatures)) for m in mods for k, d in vars(m).items()
            if isinstance(d, CPUDispatcher) and d.py_func.__module__ == m.__name__}
demo.warm_env_kernels("default", None)
warm = sigs()
import gymnasium
env = gymnasium.make("MPPReplay-v0")  # the shipped predictor: forecasts in the observation
obs, info = env.reset(seed=0)
for _ in range(3):
    obs, *_, info = env.step(info["expert_action"])
after = sigs()
print(json.dumps({k: sorted(set(v) - set(warm[k])) for k, v in after.items() if set(v) - set(warm[k])}))
print(json.dumps(sorted(k for k, v in warm.items() if v)))
"""


def test_warm_workload_compiles_what_the_forecasting_episode_uses() -> None:
    """In a fresh process: after warm_env_kernels, an episode with forecasts compiles no new env kernel type."""
    out = subprocess.run([sys.executable, "-c", _SIGNATURES], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    new, warmed = (json.loads(line) for line in out.stdout.strip().splitlines()[-2:])
    assert new == {}
    assert len(warmed) >= 15  # the step's kernels really ran


def test_wait_for_the_helper_returns_on_its_end_or_the_timeout() -> None:
    demo.wait_for_kernel_warmup(None)  # no helper: no wait
    done = subprocess.Popen([sys.executable, "-c", "pass"])
    demo.wait_for_kernel_warmup(done, timeout=60)
    assert done.poll() == 0
    slow = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        demo.wait_for_kernel_warmup(slow, timeout=0.2)  # gives up without raising
        assert slow.poll() is None
    finally:
        demo.stop_kernel_warmup(slow)
    assert slow.poll() is not None


@pytest.fixture()
def small_store(tmp_path):
    from mpp_env.data.store import write_store

    return write_store(tmp_path / "store", [random_scenario(i, num_tracks=8, num_steps=15, num_map_points=600,
                                                            num_polylines=30) for i in range(2)])


def test_the_episode_waits_for_the_helper(small_store, tmp_path, monkeypatch) -> None:
    """run_demo hands its helper to the episode, which waits for it before stepping."""
    waited = []
    monkeypatch.setattr(demo, "start_kernel_warmup", lambda data, scene: "helper")
    monkeypatch.setattr(demo, "wait_for_kernel_warmup", lambda helper, timeout=600.0: waited.append(helper))
    monkeypatch.setattr(demo, "stop_kernel_warmup", lambda helper: waited.append(("stopped", helper)))
    demo.run_demo(tmp_path / "d", scenario="random-1", data=str(small_store.path), controller="expert", size=32)
    assert waited == ["helper", ("stopped", "helper")]
