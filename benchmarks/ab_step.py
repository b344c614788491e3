"""A/B of a vector-env step: `make_vec(16)` built from this checkout and from another commit (a git worktree), stepped
with the same random actions in alternating short rounds (one side at a time), so that load drift and the machine's
speed cancel out of the ratio. Prints thread-CPU per step of each side, per round and as the median ratio (this
checkout / the reference: below 1 is faster), and checks that both sides gave the same rewards.

    python benchmarks/ab_step.py --ref f304953 [--rounds 16] [--steps 400] [--prediction off|every|every5]

Each side lives in its own process, kept warm between rounds: two copies of the package in one process share numba's
fast dispatch of namedtuple arguments, and whichever env is built second falls off it (5x slower per step, measured).
The reference's package is its worktree's, copied under another name (`reference_package`); it compiles its own numba
cache on first use, so the first run of a new reference takes a while.
"""

from __future__ import annotations

import argparse
import importlib
import multiprocessing
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
sys.path.insert(0, str(Path(__file__).resolve().parent))
from env_throughput import RandomActions, load_every_scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PREDICTION = {"off": {"predictor": None}, "every": {}, "every5": {"forecast_every": 5}}


def worktree(ref: str, parent: Path | None = None) -> Path:
    """A detached worktree of `ref` in `parent` (default: the temp dir), made once per commit and reused after."""
    sha = subprocess.run(["git", "rev-parse", "--short", ref], cwd=ROOT, check=True, capture_output=True,
                         text=True).stdout.strip()
    path = Path(parent or tempfile.gettempdir()) / f"mpp_ab_{sha}"
    if not (path / "mpp_env").is_dir():
        subprocess.run(["git", "worktree", "add", "--detach", "--force", str(path), sha], cwd=ROOT, check=True,
                       capture_output=True)
    return path


def reference_package(ref: str, parent: Path | None = None) -> tuple[str, str]:
    """The package of `ref`, importable beside this checkout's: its worktree's `mpp_env` copied as `mpp_ref_<sha>`
    with every `mpp_env` name in its sources renamed (two trees under one module name would share numba's type
    identities). Returns the package's name and the folder to import it from."""
    tree = worktree(ref, parent)
    name = f"mpp_ref_{tree.name.rsplit('_', 1)[1]}"
    dest = tree.parent / f"{tree.name}_pkg" / name
    if not dest.is_dir():
        shutil.copytree(tree / "mpp_env", dest, ignore=shutil.ignore_patterns("__pycache__"))
        for src in dest.rglob("*.py"):
            src.write_text(re.sub(r"\bmpp_env\b", name, src.read_text()))
    return name, str(dest.parent)


class Side:
    """One tree's make_vec, stepped with seeded random actions (the same draws on both sides)."""

    def __init__(self, package: str, scenes: int, options: dict[str, Any], warmup: int):
        self.env = importlib.import_module(package).make_vec(scenes, **options)
        load_every_scenario(self.env)
        self.env.reset(seed=0)
        self.action = RandomActions(self.env.action_space)
        for _ in range(warmup):  # a step count, not seconds: both sides start their rounds in the same state
            self.env.step(self.action())

    def round(self, steps: int) -> tuple[float, float]:
        """(thread-CPU seconds per step, the rewards' sum) over `steps` steps."""
        env, action = self.env, self.action
        total = 0.0
        start = time.thread_time()
        for _ in range(steps):
            _, reward, _, _, _ = env.step(action())
            total += float(reward.sum())
        return (time.thread_time() - start) / steps, total


def serve(conn: Any, package: str, path: str | None, scenes: int, options: dict[str, Any], warmup: int) -> None:
    """A side's process: build it, then run a round of the steps it is sent until it is sent 0."""
    if path is not None:
        sys.path.insert(0, path)
    side = Side(package, scenes, options, warmup)
    conn.send("ready")
    while steps := conn.recv():
        conn.send(side.round(steps))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ref", required=True, help="the commit to compare against")
    parser.add_argument("--rounds", type=int, default=16)
    parser.add_argument("--steps", type=int, default=400, help="steps per round and side")
    parser.add_argument("--scenes", type=int, default=16)
    parser.add_argument("--prediction", choices=sorted(PREDICTION), default="off")
    parser.add_argument("--warmup", type=int, default=1000, help="steps per side first")
    args = parser.parse_args()

    options = PREDICTION[args.prediction]
    ctx = multiprocessing.get_context("spawn")
    sides = {}
    for name, (package, path) in {f"ref {args.ref}": reference_package(args.ref), "this checkout": ("mpp_env", None)
                                  }.items():
        mine, theirs = ctx.Pipe()
        proc = ctx.Process(target=serve, args=(theirs, package, path, args.scenes, options, args.warmup), daemon=True)
        proc.start()
        mine.recv()  # one side warms up at a time
        sides[name] = mine
    ref, new = sides
    rewards: dict[str, list[float]] = {name: [] for name in sides}
    ratios = []
    print(f"make_vec({args.scenes}, {options}), default data, random actions, {args.steps} steps a round; "
          f"thread CPU per step")
    for r in range(args.rounds):
        cpu = {}
        for name in (new, ref) if r % 2 else (ref, new):
            sides[name].send(args.steps)
            cpu[name], total = sides[name].recv()
            rewards[name].append(total)
        ratio = cpu[new] / cpu[ref]
        ratios.append(ratio)
        print(f"  round {r + 1:2d}: this {1e6 * cpu[new]:7.1f} us, ref {1e6 * cpu[ref]:7.1f} us, "
              f"ratio {ratio:.3f}  (load {os.getloadavg()[0]:.2f})", flush=True)
    for conn in sides.values():
        conn.send(0)
    same = rewards[new] == rewards[ref]
    print(f"median ratio this / ref: {statistics.median(ratios):.3f} (quartiles "
          f"{statistics.quantiles(ratios, n=4)[0]:.3f}-{statistics.quantiles(ratios, n=4)[2]:.3f}, {args.rounds} "
          f"rounds); rewards of every round equal: {same}")
    if not same:
        sys.exit("the two sides' rewards differ: the change is not bit for bit")


if __name__ == "__main__":
    main()
