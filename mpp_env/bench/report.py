"""The agents benchmark's report: JSON summary, markdown table, bar charts with intervals, aware-vs-blind
scatter and paired differences, and videos of the scenarios where the two differ most."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from mpp_env.bench.runner import METRICS, BenchResult, render_episode
from mpp_env.bench.stats import paired_difference, summarize

# Higher is better for these; lower for the rest (used to state which agent a difference favours).
HIGHER_IS_BETTER = {"progress_ratio", "goal_rate", "return"}
AWARE, BLIND = "policy", "policy_blind"


def summary(result: BenchResult, seed: int = 0) -> dict[str, Any]:
    """`{"agents": {NAME: {METRIC: {"mean", "ci"}}}, "scenarios", "seeds"}`, plus `missing` and the paired
    aware-minus-blind differences (`paired`) when both policies ran."""
    out: dict[str, Any] = {
        "agents": {name: summarize(r.per_scenario(), seed=seed) for name, r in result.agents.items()},
        "scenarios": len(result.scenario_ids),
        "seeds": int(result.config.seeds),
    }
    if result.missing:
        out["missing"] = dict(result.missing)
    pair = aware_blind_pair(result)
    if pair is not None:
        a, b = (result.agents[n].per_scenario() for n in pair)
        out["paired"] = {f"{pair[0]}-{pair[1]}": {m: paired_difference(a[m], b[m], seed=seed) for m in METRICS}}
    return out


def aware_blind_pair(result: BenchResult, aware: str = AWARE, blind: str = BLIND) -> tuple[str, str] | None:
    """(aware, blind) agent names when both were evaluated."""
    return (aware, blind) if aware in result.agents and blind in result.agents else None


def markdown_table(stats: dict[str, Any]) -> str:
    """Agents x metrics, each `mean [lo, hi]` (95% bootstrap over scenarios)."""
    names = list(stats["agents"])
    header = "| agent | " + " | ".join(METRICS) + " |\n|---|" + "---|" * len(METRICS) + "\n"
    rows = []
    for name in names:
        cells = [f"{m['mean']:.3f} [{m['ci'][0]:.3f}, {m['ci'][1]:.3f}]" for m in
                 (stats["agents"][name][k] for k in METRICS)]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return header + "\n".join(rows) + "\n"


def paired_table(stats: dict[str, Any]) -> str:
    """Paired aware-minus-blind differences, with intervals and win/loss counts ('' without the pair)."""
    if "paired" not in stats:
        return ""
    (label, diffs), = stats["paired"].items()
    lines = [f"| metric | {label} | P(>0) | wins/losses/ties |", "|---|---|---|---|"]
    for k, d in diffs.items():
        lines.append(f"| {k} | {d['mean']:+.3f} [{d['ci'][0]:+.3f}, {d['ci'][1]:+.3f}] | {d['p_greater']:.2f} | "
                     f"{d['wins']}/{d['losses']}/{d['ties']} |")
    return "\n".join(lines) + "\n"


def verdict(stats: dict[str, Any]) -> str:
    """One paragraph: does the prediction-aware policy drive better than its blind twin, with intervals."""
    if "paired" not in stats:
        missing = ", ".join(f"`{k}`" for k in (AWARE, BLIND) if k in stats.get("missing", {}))
        return (f"Aware vs blind: not measured: {missing or 'the policy pair'} could not be evaluated "
                "(see Missing).")
    (label, diffs), = stats["paired"].items()
    parts = []
    for k in ("collision_rate", "offroad_rate", "progress_ratio", "goal_rate", "return"):
        d = diffs[k]
        lo, hi = d["ci"]
        if lo > 0 or hi < 0:
            better = (d["mean"] > 0) == (k in HIGHER_IS_BETTER)
            word = "better" if better else "worse"
            parts.append(f"{k}: aware {word} by {abs(d['mean']):.3f} (95% CI of aware - blind [{lo:+.3f}, {hi:+.3f}])")
        else:
            parts.append(f"{k}: no significant difference ({d['mean']:+.3f}, 95% CI [{lo:+.3f}, {hi:+.3f}])")
    return f"Aware vs blind ({label}, paired over {stats['scenarios']} scenarios): " + "; ".join(parts) + "."


def bar_charts(stats: dict[str, Any], path: Path, title: str = "") -> Path:
    """One panel per metric: each agent's mean with its 95% interval as error bars (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(stats["agents"])
    metrics = list(METRICS)
    cols = 4
    rows = int(np.ceil(len(metrics) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.2 * rows), squeeze=False)
    for ax, metric in zip(axes.flat, metrics):
        means = np.array([stats["agents"][n][metric]["mean"] for n in names])
        ci = np.array([stats["agents"][n][metric]["ci"] for n in names]).reshape(len(names), 2)
        err = np.stack([means - ci[:, 0], ci[:, 1] - means])
        ax.bar(range(len(names)), means, yerr=np.maximum(err, 0.0), capsize=4, color=f"C{metrics.index(metric)}")
        ax.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
        ax.set_title(metric, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    for ax in list(axes.flat)[len(metrics):]:
        ax.axis("off")
    fig.suptitle(title or f"closed loop, {stats['scenarios']} scenarios x {stats['seeds']} seeds (95% bootstrap CI)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def scatter(result: BenchResult, pair: tuple[str, str], path: Path) -> Path:
    """Per-scenario value of the aware (y) against the blind (x) policy, one panel per metric (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a, b = (result.agents[n].per_scenario() for n in pair)
    metrics = list(METRICS)
    cols = 4
    rows = int(np.ceil(len(metrics) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.4 * rows), squeeze=False)
    rng = np.random.default_rng(0)
    for ax, metric in zip(axes.flat, metrics):
        x, y = b[metric], a[metric]
        # Binary metrics pile up on the corners: a little jitter shows how many scenarios sit there.
        jitter = 0.02 if np.isin(np.concatenate([x, y]), (0.0, 1.0)).all() else 0.0
        ax.scatter(x + rng.normal(0, jitter, x.shape), y + rng.normal(0, jitter, y.shape), s=14, alpha=0.7)
        lo, hi = float(min(x.min(), y.min())), float(max(x.max(), y.max()))
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
        ax.set_xlabel(pair[1], fontsize=8)
        ax.set_ylabel(pair[0], fontsize=8)
        ax.set_title(metric, fontsize=10)
    for ax in list(axes.flat)[len(metrics):]:
        ax.axis("off")
    fig.suptitle(f"per scenario: {pair[0]} vs {pair[1]}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def most_different(result: BenchResult, pair: tuple[str, str], count: int = 2, metric: str = "return") -> list[int]:
    """Indices of the `count` scenarios where the pair's per-scenario `metric` differs most."""
    a, b = (result.agents[n].per_scenario()[metric] for n in pair)
    return [int(i) for i in np.argsort(-np.abs(a - b), kind="stable")[:count]]


def side_by_side_video(result: BenchResult, pair: tuple[str, str], index: int, path: Path,
                       specs: dict[str, Any]) -> Path:
    """A video of scenario `index` driven by both agents of `pair`, left and right (seed 0)."""
    from mpp_env.envs.config import ScenarioSource
    from mpp_env.visualization.video import write_video

    scenario = ScenarioSource(result.config.data).get(result.scenario_ids[index])
    clips = [render_episode(result.config, specs[name], scenario, seed=0) for name in pair]
    length = max(len(c) for c in clips)
    clips = [c + [c[-1]] * (length - len(c)) for c in clips]  # an episode that ended early holds its last frame
    frames = [np.concatenate([left, np.zeros((left.shape[0], 8, 3), np.uint8), right], 1)
              for left, right in zip(*clips)]
    return write_video(frames, path, fps=10.0)


def write_report(result: BenchResult, out: str | Path, specs: dict[str, Any] | None = None, videos: int = 2,
                 command: str = "", seed: int = 0) -> dict[str, Any]:
    """Write summary.json, per_scenario.json, report.md, bars.png (+ scatter.png and videos with the pair)
    under `out`; returns the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stats = summary(result, seed)
    (out / "summary.json").write_text(json.dumps(stats, indent=2))
    per = {"scenario_ids": result.scenario_ids,
           "agents": {n: {k: v.tolist() for k, v in r.values.items()} for n, r in result.agents.items()}}
    (out / "per_scenario.json").write_text(json.dumps(per))
    files = []
    if result.agents:
        files.append(bar_charts(stats, out / "bars.png"))
    pair = aware_blind_pair(result)
    video_files: list[Path] = []
    if pair is not None:
        files.append(scatter(result, pair, out / "scatter_aware_vs_blind.png"))
        if specs is not None and videos > 0:
            for i in most_different(result, pair, videos):
                name = f"diff_{i:03d}_{result.scenario_ids[i]}.gif".replace("/", "_")
                video_files.append(side_by_side_video(result, pair, i, out / name, specs))
    cfg = result.config
    lines = [
        "# Agents benchmark", "",
        f"Data `{cfg.data if isinstance(cfg.data, str) else '<in memory>'}`, {len(result.scenario_ids)} held-out "
        f"scenarios x {cfg.seeds} seeds, sim agents `{cfg.sim_agents}`, episodes end at "
        f"{', '.join(cfg.terminate_on) or 'the log end'} or the log's end. Means over scenarios with 95% "
        f"percentile-bootstrap intervals (scenarios resampled, seed {seed}); wall time {result.wall_s:.1f} s.", "",
    ]
    if command:
        lines += [f"Reproduce: `{command}`", ""]
    if result.agents:
        walls = ", ".join(f"{n} {r.wall_s:.1f} s" for n, r in result.agents.items())
        lines += [markdown_table(stats), f"Evaluation wall time per agent: {walls}.", "", "![bars](bars.png)", ""]
    lines += [verdict(stats), ""]
    if pair is not None:
        lines += [paired_table(stats), "![scatter](scatter_aware_vs_blind.png)", ""]
        lines += [f"- `{p.name}`: left {pair[0]}, right {pair[1]}" for p in video_files] + [""]
    if result.missing:
        lines += ["## Missing", ""] + [f"- `{k}`: {v}" for k, v in result.missing.items()] + [""]
    lines += ["Scenarios: " + ", ".join(f"`{s}`" for s in result.scenario_ids), ""]
    (out / "report.md").write_text("\n".join(lines))
    return stats
