"""How the expert and the IDM sim agents fare together: collision and offroad rates over a dataset.

The controlled vehicle (the sdc) replays the expert actions (inverse dynamics of its log) while the
other agents are `idm` sim agents; every scene runs once from current_index to the end of its log.
Printed per scene kind and overall:
  expert collision   fraction of episodes in which the controlled vehicle overlaps any agent
  expert offroad     fraction of episodes in which the controlled vehicle is flagged offroad
  sim-sim collision  fraction of episodes in which two agents other than the controlled one overlap
                     (at least one of them an IDM agent)
  sim agents crashed fraction of IDM agents that overlap another (non-controlled) agent at some step
  log crosses edge   fraction of scenes whose logged sdc track crosses a road edge anywhere (no lane-distance
                     tolerance: what a map with edges drawn across entries, exits or merges flags)
  tracks cross edge  fraction of all logged tracks that cross a road edge

    python benchmarks/sim_agents.py [--data default] [--scenes 240] [--batch 60] [--sim-agents idm] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from mpp_env.envs.batch import SceneBatch, choose_controlled
from mpp_env.envs.config import EnvConfig, ScenarioSource
from mpp_env.metrics import closed_loop as cl


def run_batch(engine: SceneBatch, scenarios: list) -> dict[str, np.ndarray]:
    """One expert-driven episode of every scene in `scenarios` (len == engine.B); per-scene outcomes."""
    rng = np.random.default_rng(0)
    engine.load(list(range(len(scenarios))), scenarios, [choose_controlled(sc, "sdc", rng) for sc in scenarios])
    st = engine.state
    n = st.num_agents
    sim_sim = np.zeros(engine.B, bool)
    crashed = np.zeros((engine.B, n), bool)
    while not st.done.all():
        engine.step(engine.expert_action(), scenes=~st.done)
        xy, heading, valid = st.at("xy"), st.at("heading"), st.at("valid")
        others = valid & ~st.controlled
        _, overlap = cl.collisions(xy, heading, st.size, np.broadcast_to(np.arange(n), (engine.B, n)),
                                   xy, heading, st.size, others)
        overlap &= others[..., None] & (st.simulated[..., None] | st.simulated[:, None, :])
        sim_sim |= overlap.any((1, 2))
        crashed |= overlap.any(-1) & st.simulated
    result = engine.metrics.result()
    return {"collision": result["collision"][:, 0], "offroad": result["offroad"][:, 0], "sim_sim": sim_sim,
            "crashed": crashed.sum(1), "simulated": st.simulated.sum(1)}


def log_edge_crossings(sc) -> tuple[bool, int, int]:
    """(the sdc's logged track crosses a road edge, tracks that cross one, tracks) of one scenario."""
    from mpp_env.data.enums import IS_ROAD_EDGE

    pts = sc.points[:, :2].astype(np.float64)
    edges = [(pts[s : s + n - 1], pts[s + 1 : s + n]) for t, s, n in
             zip(sc.polyline_type, sc.polyline_start, sc.polyline_length) if IS_ROAD_EDGE[t] and n > 1]
    if not edges:
        return False, 0, sc.num_tracks
    a, b = np.concatenate([e[0] for e in edges]), np.concatenate([e[1] for e in edges])
    both = sc.valid[:, 1:] & sc.valid[:, :-1]
    ti, si = np.nonzero(both)
    hit = cl.segments_intersect(sc.xy[ti, si][:, None], sc.xy[ti, si + 1][:, None], a[None], b[None]).any(-1)
    crossed = np.zeros(sc.num_tracks, bool)
    crossed[ti[hit]] = True
    return bool(crossed[sc.sdc_index]), int(crossed.sum()), sc.num_tracks


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="default")
    ap.add_argument("--scenes", type=int, default=240)
    ap.add_argument("--batch", type=int, default=60, help="scenes stepped together")
    ap.add_argument("--sim-agents", default="idm", choices=["idm", "log", "constant_velocity"])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    source = ScenarioSource(args.data)
    count = min(args.scenes, len(source))
    scenarios = [source[i] for i in range(count)]
    cfg = EnvConfig(data=args.data, predictor=None, sim_agents=args.sim_agents, terminate_on=())
    start = time.perf_counter()
    parts: list[dict[str, np.ndarray]] = []
    for lo in range(0, count, args.batch):
        chunk = scenarios[lo : lo + args.batch]
        parts.append(run_batch(SceneBatch(cfg, len(chunk)), chunk))
    seconds = time.perf_counter() - start
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    kinds = np.array([str(sc.metadata.get("kind", sc.source)) for sc in scenarios])
    crossings = np.array([log_edge_crossings(sc) for sc in scenarios])  # [S, 3]
    report: dict[str, dict[str, float]] = {}
    for kind in [*dict.fromkeys(kinds), "all"]:
        rows = np.ones(count, bool) if kind == "all" else kinds == kind
        report[kind] = {
            "scenes": int(rows.sum()),
            "expert_collision": float(out["collision"][rows].mean()),
            "expert_offroad": float(out["offroad"][rows].mean()),
            "sim_sim_collision": float(out["sim_sim"][rows].mean()),
            "sim_agents_crashed": float(out["crashed"][rows].sum() / max(out["simulated"][rows].sum(), 1)),
            "log_sdc_crosses_edge": float(crossings[rows, 0].mean()),
            "log_tracks_cross_edge": float(crossings[rows, 1].sum() / max(crossings[rows, 2].sum(), 1)),
        }
    if args.json:
        print(json.dumps({"sim_agents": args.sim_agents, "data": args.data, "seconds": seconds, "kinds": report}))
        return
    print(f"{count} scenes of {args.data}, expert-driven sdc, sim agents {args.sim_agents} ({seconds:.1f} s)")
    print(f"{'kind':<14}{'scenes':>7}{'expert coll':>13}{'expert offroad':>16}{'sim-sim coll':>14}"
          f"{'sim crashed':>13}{'log crosses edge':>18}{'tracks cross edge':>19}")
    for kind, r in report.items():
        print(f"{kind:<14}{r['scenes']:>7}{r['expert_collision']:>13.3f}{r['expert_offroad']:>16.3f}"
              f"{r['sim_sim_collision']:>14.3f}{r['sim_agents_crashed']:>13.3f}{r['log_sdc_crosses_edge']:>18.3f}"
              f"{r['log_tracks_cross_edge']:>19.3f}")


if __name__ == "__main__":
    main()
