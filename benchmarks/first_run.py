"""First-run time of `mpp demo` on a fresh clone (empty numba cache) and of the run after it, for this checkout
and optionally a reference commit, in alternating rounds so that the machine's load drifts out of the ratios.

    python benchmarks/first_run.py [--rounds 2] [--ref c91ebc0]

Each checkout is a `git clone` of this repository into a temporary folder, run with PYTHONPATH pointing at it (the
installed virtual environment's packages, the clone's sources). Before each cold run its numba cache files
(`__pycache__/*.nbi|*.nbc`, the `*.sources` digests) are deleted; the warm run follows at once. Wall time is the
command's; CPU is user + system of the command and the processes it waited for (the demo's first-run kernel
helper included), from getrusage(RUSAGE_CHILDREN); `demo` is the demo process's own CPU (getrusage(RUSAGE_SELF)
at its exit), `helper` the rest (the helper's, and ffmpeg's for the .mp4). On a loaded machine the wall time mostly
measures the load; the larger of the two shares is a lower bound of the cold wall time on two idle cores (each
process on its own core; a process that waits for the other takes longer than its CPU).
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def clone(rev: str | None, into: Path) -> Path:
    """A fresh clone of this repository at `rev` (HEAD when None) in `into`."""
    subprocess.run(["git", "clone", "-q", str(REPO), str(into)], check=True)
    if rev:
        subprocess.run(["git", "-C", str(into), "checkout", "-q", rev], check=True)
    return into


def clear_numba_cache(root: Path) -> int:
    """Delete the checkout's numba cache files; returns how many."""
    files = [p for pattern in ("*.nbi", "*.nbc", "*.sources") for p in root.rglob(f"__pycache__/{pattern}")]
    for p in files:
        p.unlink()
    return len(files)


# The demo's command, printing its own CPU seconds (user + system) on stderr's last line at exit.
_DEMO = ("import atexit, resource, sys\n"
         "def own():\n"
         "    r = resource.getrusage(resource.RUSAGE_SELF)\n"
         "    print(f'demo-cpu {r.ru_utime + r.ru_stime:.3f}', file=sys.stderr)\n"
         "atexit.register(own)\n"
         "from mpp_env.cli import main\n"
         "sys.exit(main(['demo', '--out', 'mpp_demo']))\n")


def timed_demo(checkout: Path, work: Path) -> tuple[float, float, float, int]:
    """(wall s, CPU s of the command and its waited-for children, the demo process's own CPU s, return code) of
    `mpp demo` from `checkout`."""
    env = {**os.environ, "PYTHONPATH": str(checkout), "SDL_VIDEODRIVER": "dummy"}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    run = subprocess.run([sys.executable, "-c", _DEMO], cwd=work, env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    lines = [line for line in run.stderr.splitlines() if line.startswith("demo-cpu ")]
    own = float(lines[-1].split()[1]) if lines else float("nan")
    return wall, cpu, own, run.returncode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--ref", default=None, help="a reference commit measured alternately (e.g. c91ebc0)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        checkouts = {"HEAD": clone(None, tmp_path / "head")}
        if args.ref:
            checkouts[args.ref] = clone(args.ref, tmp_path / "ref")
        print(f"{'round':>5} {'checkout':<10} {'load':>5} {'cold wall':>9} {'cold CPU':>8} {'demo':>6} {'helper':>6} "
              f"{'warm wall':>9} {'warm CPU':>8}")
        rows: dict[str, list[tuple[float, ...]]] = {k: [] for k in checkouts}
        for r in range(args.rounds):
            names = list(checkouts) if r % 2 == 0 else list(checkouts)[::-1]
            for name in names:
                root = checkouts[name]
                clear_numba_cache(root)
                load = os.getloadavg()[0]
                cold = timed_demo(root, tmp_path)
                warm = timed_demo(root, tmp_path)
                critical = max(cold[2], cold[1] - cold[2])  # the larger process's CPU: see the docstring
                rows[name].append((cold[0], cold[1], critical, warm[0], warm[1]))
                bad = "" if cold[3] == warm[3] == 0 else f"  (rc {cold[3]}, {warm[3]})"
                print(f"{r:>5} {name:<10} {load:>5.2f} {cold[0]:>8.1f}s {cold[1]:>7.1f}s {cold[2]:>5.1f}s "
                      f"{cold[1] - cold[2]:>5.1f}s {warm[0]:>8.1f}s {warm[1]:>7.1f}s{bad}", flush=True)
        if args.ref:
            for i, label in enumerate(("cold wall", "cold CPU", "cold max(demo, helper) CPU", "warm wall",
                                       "warm CPU")):
                ratios = [h[i] / f[i] for h, f in zip(rows["HEAD"], rows[args.ref])]
                print(f"HEAD / {args.ref} {label}: " + ", ".join(f"{x:.2f}" for x in ratios))


if __name__ == "__main__":
    main()
