"""The benchmark set (`--data bench`): BENCH_SCENES held-out synthetic scenes from seeds no training store uses.

Scene i is `generate_dataset`'s scene i from BENCH_SEED (kind KINDS[i % 4], seed BENCH_SEED + i): 128 of
each of highway, merge, roundabout and intersection. The embedded default set uses seeds 0-239 and
training stores made with `mpp data generate` use small seeds, so none of these scenes is trained on; the
whole set is held out. Not shipped: generated reproducibly on first use (about 6 min on 2 cores; resumed
when interrupted) into `$MPP_CACHE_DIR/bench_v1`, else `~/.cache/mpp_env/bench_v1`. The call is exactly
`mpp data generate --scenes 512 --out <folder> --seed 100000` (the output does not depend on --workers).
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from mpp_env.data.store import ScenarioStore, StoreError

BENCH_NAME = "bench"  # the dataset name `--data` accepts
BENCH_VERSION = "bench_v1"  # the cache folder's name: a new set gets a new name, never a changed one
BENCH_SEED = 100_000
BENCH_SCENES = 512
STALE_AFTER_S = 600.0  # an incomplete store unchanged this long is not being written: resume it
POLL_S = 30.0


class BenchSetMissingError(StoreError):
    """The benchmark set is not (completely) in its cache folder and generation was not asked for."""


def cache_dir() -> Path:
    """The package's cache folder: $MPP_CACHE_DIR, else ~/.cache/mpp_env."""
    env = os.environ.get("MPP_CACHE_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "mpp_env"


def bench_path() -> Path:
    """Where the benchmark set lives (or will)."""
    return cache_dir() / BENCH_VERSION


def bench_ids(num_scenes: int | None = None, seed: int | None = None) -> list[str]:
    """The set's scenario ids in generation order (default BENCH_SCENES from BENCH_SEED)."""
    from mpp_env.data.synthetic import KINDS, scenario_id, scene_plan

    num_scenes = BENCH_SCENES if num_scenes is None else num_scenes
    seed = BENCH_SEED if seed is None else seed
    return [scenario_id(kind, s) for kind, s in scene_plan(num_scenes, seed, KINDS)]


def _stored_ids(path: Path) -> set[str]:
    """Ids listed in the store at `path` (empty when there is none yet)."""
    if not (path / "store.json").is_file():
        return set()
    try:
        return set(ScenarioStore(path).ids)
    except (StoreError, OSError, ValueError, KeyError):
        return set()


def _last_change(path: Path) -> float:
    """Seconds since anything in `path` (the folder or a file in it) last changed."""
    stamps = [path.stat().st_mtime] + [p.stat().st_mtime for p in path.iterdir() if p.is_file()]
    return time.time() - max(stamps)


@contextlib.contextmanager
def _generation_lock(path: Path, say: Callable[[str], None]) -> Iterator[None]:
    """An exclusive lock (a sibling `<folder>.lock`, not inside the store) held while one process generates."""
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.parent / f"{path.name}.lock", "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            say(f"bench set: another process is generating {path}; waiting for it")
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def bench_store(generate: bool = False, path: str | os.PathLike[str] | None = None, num_scenes: int | None = None,
                seed: int | None = None, workers: int | None = None, log: Callable[[str], None] | None = None,
                stale_after_s: float = STALE_AFTER_S, poll_s: float = POLL_S) -> ScenarioStore:
    """The benchmark set's ScenarioStore; with `generate`, made (or resumed) first when missing or incomplete.

    BenchSetMissingError when it is incomplete and `generate` is off. An incomplete store that changed in
    the last `stale_after_s` seconds is taken to be written by another process (e.g. a running
    `mpp data generate` into the same folder): this waits for it (polling every `poll_s`) instead of
    writing beside it, and resumes it only once it stops changing. `path`, `num_scenes` and `seed` exist
    for tests; the benchmark uses the defaults.
    """
    say = log or (lambda text: print(text, file=sys.stderr, flush=True))
    num_scenes = BENCH_SCENES if num_scenes is None else num_scenes
    seed = BENCH_SEED if seed is None else seed
    root = Path(path).expanduser() if path is not None else bench_path()
    want = bench_ids(num_scenes, seed)
    missing = len(set(want) - _stored_ids(root))
    if not missing:
        return ScenarioStore(root)
    if not generate:
        raise BenchSetMissingError(f"benchmark set {root}: {missing} of {num_scenes} scenes missing; generate it with "
                                   f"`mpp data generate --scenes {num_scenes} --out {root} --seed {seed}`")
    with _generation_lock(root, say):
        while root.is_dir() and (missing := len(set(want) - _stored_ids(root))) and _last_change(root) < stale_after_s:
            say(f"bench set: {root} has {num_scenes - missing}/{num_scenes} scenes and is being written by another "
                f"process (changed {_last_change(root):.0f} s ago); waiting")
            time.sleep(poll_s)
        if len(set(want) - _stored_ids(root)):
            from mpp_env.data.synthetic import generate_dataset

            say(f"bench set: generating {num_scenes} synthetic scenes (seeds {seed}-{seed + num_scenes - 1}, 4 kinds) "
                f"into {root}; about 6 min on 2 cores, resumed if interrupted")
            generate_dataset(num_scenes, root, seed=seed, workers=workers)
    store = ScenarioStore(root)
    left = len(set(want) - set(store.ids))
    if left:
        raise BenchSetMissingError(f"benchmark set {root}: {left} of {num_scenes} scenes missing after generation")
    return store
