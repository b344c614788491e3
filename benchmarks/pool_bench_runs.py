"""Pool `mpp bench agents --out DIR` runs of one recipe's training seeds (one run per seed, e.g. on separate cores)
into the aware / blind / paired table over [training seeds, scenes], with the hierarchical intervals of
`mpp_env.bench.stats`: what `--agents policy=A0,A1,A2 policy_blind=B0,B1,B2` reports in one process.

    python benchmarks/pool_bench_runs.py DIR0 DIR1 DIR2 [--aware policy --blind policy_blind]
    python benchmarks/pool_bench_runs.py NEW0,OLD0 NEW1,OLD1 NEW2,OLD2 --aware policy_e2 --blind policy_blind

Each DIR's per_scenario.json holds every metric per scene and seed; the runs must cover the same scenes. A
comma-joined group of DIRs is one training seed whose agents were evaluated in separate runs (a new arm beside
an earlier run's twins): their agents are merged, and an agent in two of them is refused.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from mpp_env.bench.stats import hierarchical_ci, paired_difference

METRICS = ("collision_rate", "offroad_rate", "progress_ratio", "goal_rate", "return")


def pooled(runs: list[dict], agent: str, metric: str) -> np.ndarray:
    """[training seeds, scenes]: each run's per-scene value of `metric`, averaged over its seeds."""
    return np.array([np.mean(r["agents"][agent][metric], -1) for r in runs], np.float64)


def load_seed(group: str) -> dict:
    """One training seed's per_scenario.json: those of the comma-joined run folders of `group`, agents merged."""
    dirs = [d for d in group.split(",") if d]
    if not dirs:
        raise SystemExit(f"{group!r}: no run folder")
    files = [Path(d) / "per_scenario.json" for d in dirs]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise SystemExit(f"{', '.join(missing)}: no such file (an `mpp bench agents --out DIR` run writes it)")
    runs = [json.loads(f.read_text()) for f in files]
    merged = {**runs[0], "agents": dict(runs[0]["agents"])}
    for d, r in zip(dirs[1:], runs[1:]):
        if r["scenario_ids"] != merged["scenario_ids"]:
            raise SystemExit(f"{d}: its scenes differ from {dirs[0]}'s")
        both = sorted(set(r["agents"]) & set(merged["agents"]))
        if both:
            raise SystemExit(f"{d}: agents {both} are also in another run of {group!r}")
        merged["agents"].update(r["agents"])
    return merged


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dirs", nargs="+", help="`mpp bench agents --out` folders, one per training seed (or a "
                        "comma-joined group of folders per seed, their agents merged)")
    parser.add_argument("--aware", default="policy")
    parser.add_argument("--blind", default="policy_blind")
    args = parser.parse_args()
    runs = [load_seed(d) for d in args.dirs]
    ids = runs[0]["scenario_ids"]
    for d, r in zip(args.dirs, runs):
        if r["scenario_ids"] != ids:
            raise SystemExit(f"{d}: its scenes differ from {args.dirs[0]}'s")
    print(f"{len(runs)} training seeds x {len(ids)} scenes")
    print("| metric | aware | blind | aware - blind | per training seed |\n|---|---|---|---|---|")
    for m in METRICS:
        a, b = pooled(runs, args.aware, m), pooled(runs, args.blind, m)
        (ma, la, ha), (mb, lb, hb), d = hierarchical_ci(a), hierarchical_ci(b), paired_difference(a, b)
        seeds = (f"aware {' / '.join(f'{x:.3f}' for x in a.mean(1))}, "
                 f"blind {' / '.join(f'{x:.3f}' for x in b.mean(1))}")
        print(f"| {m} | {ma:.3f} [{la:.3f}, {ha:.3f}] | {mb:.3f} [{lb:.3f}, {hb:.3f}] | "
              f"{d['mean']:+.3f} [{d['ci'][0]:+.3f}, {d['ci'][1]:+.3f}] | {seeds} |")


if __name__ == "__main__":
    main()
