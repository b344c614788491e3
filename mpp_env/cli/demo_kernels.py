"""The numba kernels a demo episode calls from Python, with their argument types, compiled ahead of the episode by
two processes at once (the demo and its helper) so that a fresh clone's first run compiles on both cores.

numba compiles a kernel at its first call, from the types of the arguments, so a process can only compile what
it calls, in the order it calls it: one process running the env compiles the env's kernels one after another.
With the argument types known in advance, `dispatcher.compile(signature)` compiles (and caches) any of them in
any process, in any order. `demo_kernel_list.KERNELS` lists them (module, name, argument types, the CPU seconds
its compile took when the list was recorded), costliest first; `compile_kernels` has each process take the next
entry nobody has claimed (an O_EXCL file per entry in a folder the two share), so the work splits evenly over
the cores and no kernel compiles twice. The episode then loads every kernel from numba's cache.

The list is generated, never edited by hand: `python -m mpp_env.cli.demo_kernels` records a cold demo episode
(empty cache in a temporary NUMBA_CACHE_DIR) and rewrites demo_kernel_list.py; tests/test_demo_warmup.py fails
when it no longer matches what the episode calls. A stale entry costs time, never correctness: a kernel or type
that no longer exists is skipped, and what the list misses compiles at its first call as before.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

# A type as plain data: a dtype name ("float64", "bool"), ["array", dtype, ndim, layout, mutable, aligned],
# ["tuple", [items]] or ["named", "module:Class", [items]] (a NamedTuple class).
TypeSpec = Any
Kernel = tuple[str, str, list[TypeSpec], float]  # (module, name, argument types, compile CPU s when recorded)


def encode_type(t: Any) -> TypeSpec:
    """A numba argument type (what a Python value passed to a kernel types as) as plain data (see TypeSpec)."""
    from numba.core import types

    if isinstance(t, types.Array):
        return ["array", str(t.dtype), t.ndim, t.layout, bool(t.mutable), bool(t.aligned)]
    if isinstance(t, types.BaseNamedTuple):
        cls = t.instance_class
        return ["named", f"{cls.__module__}:{cls.__qualname__}", [encode_type(x) for x in t.types]]
    if isinstance(t, types.BaseTuple):
        return ["tuple", [encode_type(x) for x in t.types]]
    if isinstance(t, (types.Boolean, types.Integer, types.Float)):
        return str(t)
    raise ValueError(f"cannot record the argument type {t!r}")


def decode_type(spec: TypeSpec) -> Any:
    """The numba type of `encode_type`'s plain data."""
    import numpy as np
    from numba.core import types
    from numba.np.numpy_support import from_dtype

    if isinstance(spec, str):
        return from_dtype(np.dtype(spec))
    kind = spec[0]
    if kind == "array":
        _, dtype, ndim, layout, mutable, aligned = spec
        return types.Array(from_dtype(np.dtype(dtype)), ndim, layout, readonly=not mutable, aligned=aligned)
    if kind == "named":
        module, name = spec[1].split(":")
        cls = getattr(importlib.import_module(module), name)
        return types.BaseTuple.from_types([decode_type(x) for x in spec[2]], cls)
    if kind == "tuple":
        return types.BaseTuple.from_types([decode_type(x) for x in spec[1]])
    raise ValueError(f"unknown type spec {spec!r}")


@contextlib.contextmanager
def record_kernel_calls(prefix: str = "mpp_env.") -> Iterator[list[Kernel]]:
    """Within the block, every first call from Python of a cached numba kernel defined under `prefix` with new
    argument types is appended (module, name, types, CPU s of its compile or cache load) in call order."""
    from numba.core.dispatcher import Dispatcher

    calls: list[Kernel] = []
    seen: set[tuple[str, str, str]] = set()
    original = Dispatcher._compile_for_args

    def recording(self: Any, *args: Any, **kws: Any) -> Any:
        start = time.process_time()
        result = original(self, *args, **kws)
        func = self.py_func
        if func.__module__.startswith(prefix) and getattr(self, "_cache", None) is not None and not kws:
            spec = [encode_type(self.typeof_pyval(a)) for a in args]
            key = (func.__module__, func.__qualname__, json.dumps(spec))
            if key not in seen:
                seen.add(key)
                calls.append((func.__module__, func.__qualname__, spec, time.process_time() - start))
        return result

    Dispatcher._compile_for_args = recording
    try:
        yield calls
    finally:
        Dispatcher._compile_for_args = original


def _claim(claims: Path | None, index: int) -> bool:
    """Whether this process takes entry `index` (first to create its claim file; always without a folder)."""
    if claims is None:
        return True
    try:
        os.close(os.open(claims / f"{index}.claim", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    except OSError:  # the folder is gone (the demo ended): nothing left to share
        return False
    return True


def compile_kernels(claims: str | os.PathLike[str] | None = None, kernels: list[Kernel] | None = None) -> int:
    """Compile (into numba's cache) each listed kernel that no other process sharing the folder `claims` took
    first, costliest first; returns how many this process compiled or loaded. Entries that no longer resolve
    (a renamed kernel, a changed type) are skipped: the episode then compiles what it needs at its first call."""
    from numba.core.dispatcher import Dispatcher

    if kernels is None:
        from mpp_env.cli.demo_kernel_list import KERNELS as kernels
    folder = Path(claims) if claims is not None else None
    done = 0
    for i, (module, name, spec, _) in enumerate(kernels):
        if not _claim(folder, i):
            continue
        try:
            kernel = getattr(importlib.import_module(module), name)
            if isinstance(kernel, Dispatcher):
                kernel.compile(tuple(decode_type(t) for t in spec))
                done += 1
        except Exception:  # a stale entry (see the docstring): never fail the demo over a warm-up
            continue
    return done


def write_kernel_list(path: Path | None = None) -> Path:
    """Record a cold demo episode in a subprocess with an empty NUMBA_CACHE_DIR and write demo_kernel_list.py."""
    path = path or Path(__file__).with_name("demo_kernel_list.py")
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache, "SDL_VIDEODRIVER": "dummy"}
        code = ("import json; from mpp_env.cli.demo_job import record_demo_kernels; "
                "print(json.dumps(record_demo_kernels()))")
        out = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True)
    kernels = json.loads(out.stdout.strip().splitlines()[-1])
    lines = [f"    ({m!r}, {n!r}, {s!r}, {c:.1f})," for m, n, s, c in kernels]
    path.write_text(
        '"""Generated by `python -m mpp_env.cli.demo_kernels` (see demo_kernels.py): the numba kernels a demo episode\n'
        'calls, with their argument types and the CPU seconds each compile took when recorded, costliest first."""\n'
        "\n# fmt: off\n# ruff: noqa: E501\n"
        "KERNELS: list[tuple[str, str, list, float]] = [\n" + "\n".join(lines) + "\n]\n"
    )
    return path


if __name__ == "__main__":
    print(f"wrote {write_kernel_list()}")
