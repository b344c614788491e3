"""The agents benchmark's report: JSON summary, markdown tables (agents, paired differences, forecast arms,
strata), bar charts with intervals, aware-vs-blind scatter, and videos of the scenarios where the two differ most.

Summary JSON (`summary`): `agents[NAME][METRIC]` = {mean, ci} (forecast arms as `NAME[ARM]`) with
`agents[NAME]["n"]` = {scenes, seeds, training_seeds}; `paired["A-B"][METRIC]` = the paired difference
A - B (mean, ci, p_greater, wins, losses, ties) with its `n`, for the aware-blind pair and every
`NAME-NAME[ARM]`; `forecast_use[NAME][ARM]` = {action_delta, action_delta_per_dim, states};
`strata[STRATUM]` = {"scenes": count, NAME: {METRIC: {mean, ci}, "n": ...}, "paired": {...}} for
strata `kind=K` and `interactive=yes|no`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from mpp_env.bench.forecast_arms import arm_name
from mpp_env.bench.runner import METRICS, AgentResult, BenchResult, render_episode, resolve_data
from mpp_env.bench.stats import paired_difference, summarize

# Higher is better for these; lower for the rest (used to state which agent a difference favours).
HIGHER_IS_BETTER = {"progress_ratio", "goal_rate", "return"}
AWARE, BLIND = "policy", "policy_blind"


def _n(result: BenchResult, rows: list[int] | None, *agents: AgentResult) -> dict[str, Any]:
    """How many scenes x seeds x training seeds a figure rests on (training seeds [a, b] when a pair differs)."""
    counts = [r.training_seeds for r in agents]
    return {"scenes": len(result.scenario_ids) if rows is None else len(rows), "seeds": int(result.config.seeds),
            "training_seeds": counts[0] if len(set(counts)) == 1 else counts}


def _values(r: AgentResult, rows: list[int] | None) -> dict[str, np.ndarray]:
    """Per-scenario values [S] (a single checkpoint) or [training_seeds, S] (a group), of `rows` only if given."""
    per = r.per_training_seed() if r.grouped else r.per_scenario()
    return per if rows is None else {k: v[..., rows] for k, v in per.items()}


def _agent_block(result: BenchResult, name: str, rows: list[int] | None, seed: int) -> dict[str, Any]:
    r = result.agents[name]
    return {**summarize(_values(r, rows), seed=seed), "n": _n(result, rows, r)}


def _paired_block(result: BenchResult, pair: tuple[str, str], rows: list[int] | None, seed: int) -> dict[str, Any]:
    ra, rb = (result.agents[n] for n in pair)
    a, b = _values(ra, rows), _values(rb, rows)
    return {**{m: paired_difference(a[m], b[m], seed=seed) for m in METRICS}, "n": _n(result, rows, ra, rb)}


def pairs(result: BenchResult) -> list[tuple[str, str]]:
    """The paired comparisons reported: aware vs blind, then each agent vs each of its forecast arms."""
    out = [p] if (p := aware_blind_pair(result)) is not None else []
    for name, r in result.agents.items():
        if r.arm != "intact" and r.base in result.agents:
            out.append((r.base, name))
    return out


def summary(result: BenchResult, seed: int = 0) -> dict[str, Any]:
    """`{"agents": {NAME: {METRIC: {"mean", "ci"}, "n"}}, "scenarios", "seeds"}`, plus `missing`, the paired
    differences (`paired`), `forecast_use` and `strata` (see the module docstring)."""
    out: dict[str, Any] = {
        "agents": {name: _agent_block(result, name, None, seed) for name in result.agents},
        "scenarios": len(result.scenario_ids),
        "seeds": int(result.config.seeds),
    }
    if result.missing:
        out["missing"] = dict(result.missing)
    compared = pairs(result)
    if compared:
        out["paired"] = {f"{a}-{b}": _paired_block(result, (a, b), None, seed) for a, b in compared}
    if result.forecast_use:
        out["forecast_use"] = result.forecast_use
    if result.strata and result.agents:
        strata: dict[str, Any] = {}
        for stratum, rows in result.strata.items():
            block: dict[str, Any] = {"scenes": len(rows)}
            block.update({name: _agent_block(result, name, rows, seed) for name in result.agents})
            if compared:
                block["paired"] = {f"{a}-{b}": _paired_block(result, (a, b), rows, seed) for a, b in compared}
            strata[stratum] = block
        out["strata"] = strata
        out["interactive_scenes"] = len(result.strata.get("interactive=yes", []))
    return out


def aware_blind_pair(result: BenchResult, aware: str = AWARE, blind: str = BLIND) -> tuple[str, str] | None:
    """(aware, blind) agent names when both were evaluated."""
    return (aware, blind) if aware in result.agents and blind in result.agents else None


def _cell(m: dict[str, Any], signed: bool = False) -> str:
    f = "+.3f" if signed else ".3f"
    return f"{m['mean']:{f}} [{m['ci'][0]:{f}}, {m['ci'][1]:{f}}]"


def _n_text(n: dict[str, Any]) -> str:
    t = n["training_seeds"]
    return f"{n['scenes']}x{n['seeds']}x{'/'.join(map(str, t)) if isinstance(t, list) else t}"


def markdown_table(stats: dict[str, Any]) -> str:
    """Agents x metrics, each `mean [lo, hi]` (95% bootstrap over scenarios, and training seeds for a group),
    and n = scenes x seeds x training seeds."""
    names = list(stats["agents"])
    header = "| agent | " + " | ".join(METRICS) + " | n |\n|---|" + "---|" * (len(METRICS) + 1) + "\n"
    rows = []
    for name in names:
        block = stats["agents"][name]
        cells = [_cell(block[k]) for k in METRICS]
        rows.append(f"| {name} | " + " | ".join(cells) + f" | {_n_text(block['n'])} |")
    return header + "\n".join(rows) + "\n"


def _aware_blind_label(stats: dict[str, Any]) -> str | None:
    label = f"{AWARE}-{BLIND}"
    return label if label in stats.get("paired", {}) else None


def paired_table(stats: dict[str, Any], label: str | None = None) -> str:
    """One paired difference (default aware-minus-blind) per metric, with intervals and win/loss counts
    ('' without it)."""
    label = label or _aware_blind_label(stats)
    if label is None or label not in stats.get("paired", {}):
        return ""
    diffs = stats["paired"][label]
    lines = [f"| metric | {label} | P(>0) | wins/losses/ties |", "|---|---|---|---|"]
    for k in METRICS:
        d = diffs[k]
        lines.append(f"| {k} | {_cell(d, True)} | {d['p_greater']:.2f} | {d['wins']}/{d['losses']}/{d['ties']} |")
    return "\n".join(lines) + f"\n\nn (scenes x seeds x training seeds): {_n_text(diffs['n'])}\n"


ARM_METRICS = ("collision_rate", "offroad_rate", "progress_ratio", "return")


def forecast_arms_table(stats: dict[str, Any]) -> str:
    """Per forecast agent and arm: open-loop action change vs intact, and closed-loop intact - arm ('' if none)."""
    use = stats.get("forecast_use", {})
    if not use:
        return ""
    lines = ["| agent | arm | action delta (mean; per dim) | " + " | ".join(f"{m}: intact - arm" for m in ARM_METRICS)
             + " | n |", "|---|---|---|" + "---|" * (len(ARM_METRICS) + 1)]
    for name, arms in use.items():
        for arm, u in arms.items():
            diffs = stats.get("paired", {}).get(f"{name}-{arm_name(name, arm)}")
            cells = [_cell(diffs[m], True) for m in ARM_METRICS] if diffs else ["-"] * len(ARM_METRICS)
            dims = ", ".join(f"{v:.4f}" for v in u["action_delta_per_dim"])
            n = _n_text(diffs["n"]) if diffs else "-"
            lines.append(f"| {name} | {arm} | {u['action_delta']:.4f} ({dims}) | " + " | ".join(cells) + f" | {n} |")
    return "\n".join(lines) + "\n"


def strata_table(stats: dict[str, Any]) -> str:
    """Per stratum (scene kind, interactive) and agent: each metric's mean [95% CI] ('' without strata)."""
    strata = stats.get("strata", {})
    if not strata:
        return ""
    lines = ["| stratum | scenes | agent | " + " | ".join(METRICS) + " |", "|---|---|---|" + "---|" * len(METRICS)]
    for stratum, block in strata.items():
        for name in stats["agents"]:
            cells = [_cell(block[name][k]) for k in METRICS]
            lines.append(f"| {stratum} | {block['scenes']} | {name} | " + " | ".join(cells) + " |")
    label = _aware_blind_label(stats)
    if label is not None:
        lines += ["", "| stratum | scenes | " + " | ".join(f"{m}: {label}" for m in ARM_METRICS) + " |",
                  "|---|---|" + "---|" * len(ARM_METRICS)]
        for stratum, block in strata.items():
            d = block["paired"][label]
            lines.append(f"| {stratum} | {block['scenes']} | " + " | ".join(_cell(d[m], True) for m in ARM_METRICS)
                         + " |")
    return "\n".join(lines) + "\n"


def verdict(stats: dict[str, Any]) -> str:
    """One paragraph: does the prediction-aware policy drive better than its blind twin, with intervals."""
    label = _aware_blind_label(stats)
    if label is None:
        missing = ", ".join(f"`{k}`" for k in (AWARE, BLIND) if k in stats.get("missing", {}))
        return (f"Aware vs blind: not measured: {missing or 'the policy pair'} could not be evaluated "
                "(see Missing).")
    diffs = stats["paired"][label]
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
    n = diffs["n"]
    return (f"Aware vs blind ({label}, paired over {stats['scenarios']} scenarios; scenes x seeds x training seeds "
            f"{_n_text(n)}): " + "; ".join(parts) + ".")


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

    scenario = ScenarioSource(resolve_data(result.config.data)).get(result.scenario_ids[index])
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
    per = {"scenario_ids": result.scenario_ids, "tags": result.tags, "strata": result.strata,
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
        f"percentile-bootstrap intervals (scenarios resampled, seed {seed}; for an agent that is a group of "
        f"training-seed checkpoints, training seeds resampled too); n = scenes x seeds x training seeds; wall time "
        f"{result.wall_s:.1f} s.", "",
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
    if stats.get("forecast_use"):
        lines += ["## Forecast arms", "",
                  "Each forecast-reading agent driven with its prediction observation replaced (`zeros`: none; `cv`: "
                  "constant-velocity paths; `shuffled`: forecasts permuted between agent slots; `oracle`: the logged "
                  "future, one certain mode; see mpp_env.bench.forecast_arms). Action delta: mean |a_arm - a_intact| "
                  "over both action dims on the intact episodes' states (open loop); the other columns are closed "
                  "loop, intact minus arm.", "", forecast_arms_table(stats)]
    if stats.get("strata"):
        lines += ["## Strata", "",
                  f"Scene kind and `interactive` ({stats.get('interactive_scenes', 0)} of {stats['scenarios']} "
                  "scenes: a neighbour within 30 m departs from constant velocity by > 2 m at 3 s, or its "
                  "time-to-collision with the sdc drops below 3 s; mpp_env.metrics.interaction).", "",
                  strata_table(stats)]
    if result.missing:
        lines += ["## Missing", ""] + [f"- `{k}`: {v}" for k, v in result.missing.items()] + [""]
    lines += ["Scenarios: " + ", ".join(f"`{s}`" for s in result.scenario_ids), ""]
    (out / "report.md").write_text("\n".join(lines))
    return stats
