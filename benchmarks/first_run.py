"""First-run time of `mpp demo` on a fresh clone (empty numba cache) and of the run after it, for this checkout
and optionally a reference commit, in alternating rounds so that the machine's load drifts out of the ratios.

    python benchmarks/first_run.py [--rounds 2] [--ref c91ebc0]

Each checkout is a `git clone` of this repository into a temporary folder, run with PYTHONPATH pointing at it (the
installed virtual environment's packages, the clone's sources). Before each cold run its numba cache files
(`__pycache__/*.nbi|*.nbc`, the `*.sources` digests) are deleted; the warm run follows at once. Wall time is the
command's; CPU is user + system of the command and the processes it waited for (the demo's first-run kernel
helper included), from getrusage(RUSAGE_CHILDREN). On a loaded machine the wall time mostly measures the load;
the CPU time is what the run would take on an idle core (for one process; the demo's two processes share it).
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


def timed_demo(checkout: Path, work: Path) -> tuple[float, float, int]:
    """(wall s, CPU s of the command and its waited-for children, return code) of `mpp demo` from `checkout`."""
    env = {**os.environ, "PYTHONPATH": str(checkout), "SDL_VIDEODRIVER": "dummy"}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    code = "import sys; from mpp_env.cli import main; sys.exit(main(['demo', '--out', 'mpp_demo']))"
    rc = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL).returncode
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, rc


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
        print(f"{'round':>5} {'checkout':<10} {'load':>5} {'cold wall':>9} {'cold CPU':>8} {'warm wall':>9} "
              f"{'warm CPU':>8}")
        rows: dict[str, list[tuple[float, float, float, float]]] = {k: [] for k in checkouts}
        for r in range(args.rounds):
            names = list(checkouts) if r % 2 == 0 else list(checkouts)[::-1]
            for name in names:
                root = checkouts[name]
                clear_numba_cache(root)
                load = os.getloadavg()[0]
                cold = timed_demo(root, tmp_path)
                warm = timed_demo(root, tmp_path)
                rows[name].append((cold[0], cold[1], warm[0], warm[1]))
                bad = "" if cold[2] == warm[2] == 0 else f"  (rc {cold[2]}, {warm[2]})"
                print(f"{r:>5} {name:<10} {load:>5.2f} {cold[0]:>8.1f}s {cold[1]:>7.1f}s {warm[0]:>8.1f}s "
                      f"{warm[1]:>7.1f}s{bad}", flush=True)
        if args.ref:
            for i, label in enumerate(("cold wall", "cold CPU", "warm wall", "warm CPU")):
                ratios = [h[i] / f[i] for h, f in zip(rows["HEAD"], rows[args.ref])]
                print(f"HEAD / {args.ref} {label}: " + ", ".join(f"{x:.2f}" for x in ratios))


if __name__ == "__main__":
    main()
