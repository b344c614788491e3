"""`mpp bench agents|all`: the closed-loop agents benchmark, and one report of every benchmark figure.

    mpp bench agents --data default --scenarios 20 --json
    mpp bench agents --data bench --agents policy policy_blind --forecasts intact,cv,oracle --scenarios 0 --json
    mpp bench all --out bench_out        # agents benchmark + benchmarks/*.py -> bench_out/BENCHMARKS.md
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SIM_AGENTS = ("log", "idm", "predictor", "constant_velocity")


def register(sub: argparse._SubParsersAction) -> None:
    from mpp_env.bench.agents import DEFAULT_AGENTS

    bench = sub.add_parser("bench", help="closed-loop agents benchmark (aware vs blind) and the full benchmark report")
    bench_sub = bench.add_subparsers(dest="bench_command", metavar="BENCH", required=True)
    p = bench_sub.add_parser(
        "agents", help="evaluate agents in closed loop on the same held-out scenarios and seeds",
        description="Each agent drives the same held-out scenarios (the first N of the store's last 20% of ids, "
        "the split train/ holds out; all of `--data bench`) under the same seeds (seed 0: the sdc; seed k: a "
        "tracks_to_predict vehicle drawn with k). Metrics per agent with 95% bootstrap intervals over scenarios "
        "(and training seeds), overall and per stratum (scene kind, interactive). Agents: expert, "
        "constant_velocity, idm, policy, policy_blind, NAME=BUILTIN, NAME=PATH (a policies checkpoint) or "
        "NAME=PATH1,PATH2,... (checkpoints of one recipe trained with different seeds). "
        "Progress goes to stderr; --json prints one JSON object on stdout.",
    )
    p.add_argument("--data", default="default",
                   help="store path or dataset name (default: the embedded set; `bench`: the 512-scene benchmark "
                   "set, generated into $MPP_CACHE_DIR/bench_v1 or ~/.cache/mpp_env/bench_v1 on first use)")
    p.add_argument("--agents", nargs="+", default=list(DEFAULT_AGENTS), metavar="NAME=SPEC",
                   help=f"agents to evaluate (default: {' '.join(DEFAULT_AGENTS)})")
    p.add_argument("--scenarios", type=int, default=0,
                   help="the first N held-out scenarios (default 0: all of them, whatever the store's size; more than "
                   "the data holds out: an error)")
    p.add_argument("--seeds", type=int, default=1, help="seeds per scenario (default 1)")
    p.add_argument("--sim-agents", default="log", choices=SIM_AGENTS, help="the other agents (default log replay)")
    p.add_argument("--holdout-fraction", type=float, default=None,
                   help="share of the store's ids, from the end, held out (0: evaluate all; default 0.2, "
                   "0 for --data bench)")
    p.add_argument("--forecasts", default="intact", metavar="ARMS",
                   help="comma-separated forecast arms for agents that read forecasts: intact,zeros,cv,shuffled,"
                   "oracle (default intact; intact always runs; reported as NAME[ARM])")
    p.add_argument("--predictor", default="default", help="predictor checkpoint for agents that read forecasts")
    p.add_argument("--num-envs", type=int, default=32, help="scenes stepped together (default 32)")
    p.add_argument("--out", default=None, help="write report.md, summary.json, charts and videos here")
    p.add_argument("--videos", type=int, default=2, help="aware-vs-blind videos of the most different scenarios")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    p.set_defaults(func=run_agents)
    a = bench_sub.add_parser(
        "all", help="run the agents benchmark and every script in benchmarks/, write OUT/BENCHMARKS.md",
        description="Runs `mpp bench agents` (log and idm sim agents) and benchmarks/{store,convert,env_throughput,"
        "predictor_throughput,predictor,render,train_throughput}.py (those present) as subprocesses with modest "
        "arguments, and writes OUT/BENCHMARKS.md with their output, the machine and the commands.",
    )
    a.add_argument("--out", required=True, help="output folder")
    a.add_argument("--data", default="default", help="store of the agents benchmark")
    a.add_argument("--scenarios", type=int, default=20, help="held-out scenarios of the agents benchmark")
    a.add_argument("--timeout", type=float, default=1200.0, help="seconds allowed per script (default 1200)")
    a.add_argument("--skip", nargs="*", default=[], help="scripts to skip (e.g. predictor convert)")
    a.set_defaults(func=run_all)


def run_agents(args: argparse.Namespace) -> int:
    from mpp_env.bench.agents import parse_agent
    from mpp_env.bench.forecast_arms import parse_arms
    from mpp_env.bench.report import summary, write_report
    from mpp_env.bench.runner import BenchConfig, run_benchmark
    from mpp_env.data.store import StoreError

    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    if args.scenarios < 0 or args.seeds < 1 or args.num_envs < 1:
        print("mpp bench agents: --scenarios must be >= 0, --seeds and --num-envs >= 1", file=sys.stderr)
        return 2
    try:
        specs = [parse_agent(text) for text in args.agents]
        arms = parse_arms(args.forecasts)
    except ValueError as e:
        print(f"mpp bench agents: {e}", file=sys.stderr)
        return 2
    cfg = BenchConfig(data=args.data, scenarios=args.scenarios, seeds=args.seeds, sim_agents=args.sim_agents,
                      holdout_fraction=args.holdout_fraction, predictor=args.predictor, num_envs=args.num_envs,
                      forecasts=arms)
    command = "mpp bench agents " + " ".join(shlex.quote(a) for a in sys.argv[3:]) if sys.argv[1:3] == [
        "bench", "agents"] else ""
    # Anything a library prints (pygame's banner, trainers' notes) goes to stderr: stdout is the JSON alone.
    with contextlib.redirect_stdout(sys.stderr):
        try:
            result = run_benchmark(cfg, specs)
        except (ValueError, KeyError, OSError, StoreError) as e:  # bad data or split: say what, no traceback
            print(f"mpp bench agents: {e}", file=sys.stderr)
            return 2
        if args.out:
            stats = write_report(result, args.out, {s.name: s for s in specs}, args.videos, command)
            print(f"mpp bench agents: wrote {args.out}/report.md", file=sys.stderr)
        else:
            stats = summary(result)
    if args.json:
        print(json.dumps(stats))
    else:
        from mpp_env.bench.report import forecast_arms_table, markdown_table, strata_table, verdict

        print(markdown_table(stats) if stats["agents"] else "no agent could be evaluated")
        print(verdict(stats))
        for table in (forecast_arms_table(stats), strata_table(stats)):
            if table:
                print(table)
        for name, why in result.missing.items():
            print(f"missing {name}: {why}")
    return 0


# ---- mpp bench all -----------------------------------------------------------------------------
def machine_info() -> dict[str, str]:
    """CPU model, cores, RAM, OS and library versions of this machine."""
    import numpy
    import torch

    cpu = platform.processor() or "unknown"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    ram = "unknown"
    with contextlib.suppress(OSError, ValueError, IndexError):
        kb = int(Path("/proc/meminfo").read_text().split("MemTotal:")[1].split()[0])
        ram = f"{kb / 1024**2:.1f} GiB"
    return {"cpu": cpu, "cores": str(os.cpu_count()), "ram": ram, "os": platform.platform(),
            "python": platform.python_version(), "torch": torch.__version__, "numpy": numpy.__version__}


def script_commands(out: Path, data: str, scenarios: int) -> list[tuple[str, list[str]]]:
    """(name, argv) of every benchmark to run, modest arguments, those whose script exists."""
    py = sys.executable
    predictor = "default" if (REPO / "mpp_env" / "predictor" / "checkpoints" / "default.pt").is_file() else "random"
    agents = [py, "-m", "mpp_env", "bench", "agents", "--data", data, "--scenarios", str(scenarios), "--json"]
    runs = [
        ("agents_log", agents + ["--sim-agents", "log", "--out", str(out / "agents_log")]),
        ("agents_idm", agents + ["--sim-agents", "idm", "--out", str(out / "agents_idm")]),
    ]
    scripts = {
        "store": ["--scenarios", "50", "--reads", "300"],
        "convert": ["--womd", "20", "--gpudrive", "10", "--scenarionet", "6", "--workers", "0,1"],
        "env_throughput": ["--seconds", "2", "--predictor", predictor],
        # the shipped checkpoint on the benchmark's data (random weights and dense random maps give lower figures)
        "predictor_throughput": ["--threads", "2"] + (["--checkpoint", "default", "--data", data]
                                                      if predictor == "default" else []),
        "predictor": ["--interaction-minutes", "2"],
        "render": ["--frames", "91"],
        "train_throughput": [],
    }
    for name, extra in scripts.items():
        path = REPO / "benchmarks" / f"{name}.py"
        if path.is_file():
            runs.append((name, [py, str(path.relative_to(REPO))] + extra))
    return runs


def run_all(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "PYGAME_HIDE_SUPPORT_PROMPT": "1"}
    sections = []
    for name, argv in script_commands(out.resolve(), args.data, args.scenarios):
        if name in args.skip:
            continue
        shown = " ".join(shlex.quote(a) for a in (["mpp"] + argv[3:] if argv[1:3] == ["-m", "mpp_env"] else
                                                   ["python"] + argv[1:]))
        print(f"mpp bench all: {name}: {shown}", file=sys.stderr, flush=True)
        start = time.perf_counter()
        try:
            proc = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=args.timeout)
            rc, stdout, stderr = proc.returncode, proc.stdout, proc.stderr
        except subprocess.TimeoutExpired as e:
            rc = "timeout"
            stdout = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
            stderr = e.stderr.decode() if isinstance(e.stderr, bytes) else (e.stderr or "")
        wall = time.perf_counter() - start
        (out / f"{name}.log").write_text(f"$ {shown}\n--- stdout\n{stdout}\n--- stderr\n{stderr}")
        print(f"mpp bench all: {name}: rc {rc}, {wall:.0f} s", file=sys.stderr, flush=True)
        sections.append(_section(name, shown, rc, wall, stdout, stderr, out))
    info = machine_info()
    lines = ["# mpp-env benchmarks", "",
             f"Written by `{_invocation()}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; each section "
             "names the command that reproduces it (run from the repository root).",
             "", "## Machine", ""] + [f"- {k}: {v}" for k, v in info.items()] + [""] + sections
    (out / "BENCHMARKS.md").write_text("\n".join(lines))
    print(f"mpp bench all: wrote {out / 'BENCHMARKS.md'}", file=sys.stderr)
    return 0


def _invocation() -> str:
    if sys.argv[1:3] == ["bench", "all"]:
        return "mpp " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    return "mpp bench all"


def _section(name: str, command: str, rc: int | str, wall: float, stdout: str, stderr: str, out: Path) -> str:
    """One benchmark's part of BENCHMARKS.md: its command, status, figures (or the agents' tables)."""
    lines = [f"## {name}", "", f"Reproduce: `{command}` (rc {rc}, {wall:.0f} s wall)", ""]
    report = out / name / "report.md"
    if name.startswith("agents") and report.is_file():
        body = report.read_text().split("\n", 2)[-1].replace("\n## ", "\n### ").replace("](", f"]({name}/")
        lines += [line for line in body.splitlines() if not line.startswith("Reproduce:")] + [""]
    else:
        text = stdout.strip() or "(no output)"
        lines += ["```", text[-12000:], "```", ""]
    if rc != 0:
        lines += ["stderr (tail):", "```", stderr.strip()[-3000:], "```", ""]
    return "\n".join(lines)
