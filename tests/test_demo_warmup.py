"""The demo's first-run helper: started only when a kernel cache is missing (at once on a fresh clone), stopped
with the demo; it and the demo share the list of kernels the episode calls (demo_kernel_list.py, which must be
what the episode calls), each compiling what the other has not claimed."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys

import pytest

from mpp_env.cli import demo_job as demo
from mpp_env.cli import demo_kernels as dk
from mpp_env.cli.demo_kernel_list import KERNELS
from mpp_env.cli.demo_kernels import decode_type, encode_type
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
    monkeypatch.setattr(demo, "no_kernel_cache_at_all", lambda: False)
    monkeypatch.setattr(demo, "kernel_cache_missing", lambda: False)
    assert demo.start_kernel_warmup() is None and not started
    monkeypatch.setattr(demo, "kernel_cache_missing", lambda: True)
    helper = demo.start_kernel_warmup(prediction=False)
    assert started == [helper.process] and helper.process.args[0] == sys.executable
    assert f"warm_kernels({str(helper.claims)!r}, False)" in helper.process.args[-1]
    assert helper.claims.is_dir() and not helper.prediction
    kwargs = helper.process.kwargs
    assert kwargs["stdout"] is subprocess.DEVNULL and kwargs["stderr"] is subprocess.DEVNULL
    demo.stop_kernel_warmup(helper)
    assert helper.process.terminated and not helper.claims.exists()
    demo.stop_kernel_warmup(None)  # nothing started: nothing to do


def test_a_fresh_clone_starts_the_helper_before_importing_the_kernels(monkeypatch, tmp_path) -> None:
    """No cache index anywhere: the helper starts without the exact check (which imports torch)."""
    monkeypatch.setattr(demo.subprocess, "Popen", _FakeProcess)
    monkeypatch.setattr(demo, "kernel_cache_missing", lambda: pytest.fail("the exact check ran"))
    monkeypatch.setattr(demo, "no_kernel_cache_at_all", lambda: True)
    helper = demo.start_kernel_warmup()
    assert helper is not None and helper.prediction
    demo.stop_kernel_warmup(helper)


def test_the_quick_check_looks_for_any_cache_index(monkeypatch, tmp_path) -> None:
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setattr(demo, "__file__", str(tmp_path / "mpp_env" / "cli" / "demo_job.py"))
    assert demo.no_kernel_cache_at_all()  # no __pycache__ at all
    (tmp_path / "mpp_env" / "sim" / "__pycache__").mkdir(parents=True)
    (tmp_path / "mpp_env" / "sim" / "__pycache__" / "arrays.cpython-311.pyc").write_bytes(b"")
    assert demo.no_kernel_cache_at_all()  # bytecode is no kernel cache
    (tmp_path / "mpp_env" / "sim" / "__pycache__" / "dynamics._bicycle_step-10.py311.nbi").write_bytes(b"")
    assert not demo.no_kernel_cache_at_all()
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    (tmp_path / "mpp_env" / "sim" / "__pycache__" / "dynamics._bicycle_step-10.py311.nbi").unlink()
    assert not demo.no_kernel_cache_at_all()  # caches elsewhere: leave it to the exact check


def test_the_kernel_list_resolves() -> None:
    """Every listed kernel exists, is a cached numba dispatcher, and its types round-trip through the plain data."""
    from numba.core.dispatcher import Dispatcher

    assert len(KERNELS) >= 15
    assert [k[3] for k in KERNELS] == sorted((k[3] for k in KERNELS), reverse=True)  # costliest first
    for module, name, spec, _ in KERNELS:
        kernel = getattr(importlib.import_module(module), name)
        assert isinstance(kernel, Dispatcher) and kernel._cache is not None, (module, name)
        argtypes = [decode_type(t) for t in spec]
        assert [encode_type(t) for t in argtypes] == spec


def test_the_cache_check_covers_every_module_of_the_kernel_list() -> None:
    """A listed kernel in a module that KERNEL_MODULES leaves out would never make the cache look cold, so a
    checkout with the other kernels cached would compile it inside the demo instead of in the helper."""
    assert {module for module, _, _, _ in KERNELS} <= set(demo.KERNEL_MODULES)


def test_processes_sharing_claims_compile_each_kernel_once(tmp_path) -> None:
    """compile_kernels takes only unclaimed entries; stale ones (gone, or the wrong types) are skipped."""
    from mpp_env.sim import arrays

    kernels = [("mpp_env.sim.arrays", "clip_float", ["float32", "float64", "float64"], 1.0),
               ("mpp_env.sim.arrays", "no_such_kernel", ["float64"], 0.5),
               ("mpp_env.sim.arrays", "clip_float", [["array", "float64", 1, "C", True, True]], 0.1)]
    assert dk.compile_kernels(tmp_path, kernels) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["0.claim", "1.claim", "2.claim"]
    assert any(str(s[0]) == "float32" for s in arrays.clip_float.signatures)
    assert dk.compile_kernels(tmp_path, kernels) == 0  # all claimed by the first "process"


_RECORD = """
import json
from mpp_env.cli.demo_job import record_demo_kernels
print(json.dumps(record_demo_kernels()))
"""


def test_the_kernel_list_is_what_the_demo_episode_calls() -> None:
    """In a fresh process: the kernels a demo episode calls from Python, with their types, are those listed (when
    this fails, regenerate the list: `python -m mpp_env.cli.demo_kernels`)."""
    out = subprocess.run([sys.executable, "-c", _RECORD], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    called = {(m, n, json.dumps(s)) for m, n, s, _ in json.loads(out.stdout.strip().splitlines()[-1])}
    assert called == {(m, n, json.dumps(s)) for m, n, s, _ in KERNELS}


def test_wait_compiles_this_process_share_then_waits_for_the_helper(monkeypatch, tmp_path) -> None:
    shares = []
    monkeypatch.setattr(demo, "warm_kernels", lambda claims, prediction: shares.append((claims, prediction)))
    demo.wait_for_kernel_warmup(None)  # no helper: no wait
    assert shares == []
    done = demo.KernelWarmup(subprocess.Popen([sys.executable, "-c", "pass"]), tmp_path, False)
    demo.wait_for_kernel_warmup(done, timeout=60)
    assert done.process.poll() == 0 and shares == [(str(tmp_path), False)]
    slow = demo.KernelWarmup(subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"]), tmp_path)
    try:
        demo.wait_for_kernel_warmup(slow, timeout=0.2)  # gives up without raising
        assert slow.process.poll() is None
    finally:
        demo.stop_kernel_warmup(slow)
    assert slow.process.poll() is not None and not tmp_path.exists()


@pytest.fixture()
def small_store(tmp_path):
    from mpp_env.data.store import write_store

    return write_store(tmp_path / "store", [random_scenario(i, num_tracks=8, num_steps=15, num_map_points=600,
                                                            num_polylines=30) for i in range(2)])


def test_the_episode_waits_for_the_helper(small_store, tmp_path, monkeypatch) -> None:
    """run_demo hands its helper to the episode, which waits for it before stepping."""
    waited = []
    monkeypatch.setattr(demo, "start_kernel_warmup", lambda prediction=True: "helper")
    monkeypatch.setattr(demo, "wait_for_kernel_warmup", lambda helper, timeout=600.0: waited.append(helper))
    monkeypatch.setattr(demo, "stop_kernel_warmup", lambda helper: waited.append(("stopped", helper)))
    demo.run_demo(tmp_path / "d", scenario="random-1", data=str(small_store.path), controller="expert", size=32)
    assert waited == ["helper", ("stopped", "helper")]
