"""How noisy is the self-play trainer's training collision rate? Collects `mpp train mappo`'s batches (default data, 8
scenes x 32 slots, 32 steps per iteration) with a FROZEN policy and prints the windowed collision rate the trainer
logs (`train/collision_rate`: collided / finished vehicles over the last 5 iterations) at every iteration: any
drift in it is scene-draw noise, not learning.

    python benchmarks/selfplay_metric_noise.py --iters 30

With `--heldout K` it measures instead the held-out figure the trainer reads (every held-out scene, deterministic
actions, `train.mappo.evaluate_batched`): the policy, then K copies whose every weight tensor has Gaussian noise of
`--perturb` x its own standard deviation added. No copy learnt anything, so their spread is how far the held-out
collision rate wanders between nearby policies (the closed loop is chaotic: a small change of one vehicle's
actions changes who meets whom), the yardstick for a training curve's fall.

    python benchmarks/selfplay_metric_noise.py --init runs/bc_mlp_blind/policy.pt --heldout 8 --perturb 0.01

With `--by-uncontrolled` it prints the held-out collision rate of the policy at `--init` (deterministic, every
vehicle) split by how many of the scene's tracks are not controlled (not eligible: they replay their log and do not
react to the controlled vehicles).

With `--by-kind` it prints the held-out collision rate by scene kind and, for each collision, whom it is with (the
nearest valid agent: a controlled vehicle, an uncontrolled one, a late entrant); `--init expert` drives every vehicle
with the expert action toward its log (the floor the log itself sets).

With `--compare LABEL=RUN_DIR ...` it draws the held-out collision rate of finished `train.mappo` runs over minutes,
one line each, with each run's fitted trend (`train.mappo.eval_trend`) in the legend, into `--png`.
"""

from __future__ import annotations

import argparse
import functools

import numpy as np
import torch


def main() -> None:
    """Print the frozen policy's windowed training collision rate per iteration, then its range."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--init", default="policies/checkpoints/set_blind.pt")
    parser.add_argument("--log-std", type=float, default=-1.5, help="the exploration noise the trainer samples with")
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--heldout", type=int, default=0, help="> 0: the held-out figure of this many perturbed copies")
    parser.add_argument("--perturb", type=float, default=0.01, help="weight noise, x each tensor's std (--heldout)")
    parser.add_argument("--compare", nargs="+", default=[], metavar="LABEL=RUN_DIR", help="plot these runs' curves")
    parser.add_argument("--png", default="runs/selfplay_heldout.png", help="where --compare writes its figure")
    parser.add_argument("--by-uncontrolled", action="store_true", help="collision rate by uncontrolled tracks")
    parser.add_argument("--by-kind", action="store_true",
                        help="collision rate by scene kind and whom each collision is with (--init expert: the log)")
    parser.add_argument("--sim-agents", default="log", help="what drives the uncontrolled tracks (--by-uncontrolled)")
    parser.add_argument("--late-entrants", default="replay", choices=("replay", "remove"),
                        help="tracks entering after the first step (--by-uncontrolled, --heldout)")
    args = parser.parse_args()
    if args.by_kind:
        collisions_by_kind(args.init, args.late_entrants)
        return
    if args.by_uncontrolled:
        collisions_by_uncontrolled(args.init, args.sim_agents, args.late_entrants)
        return
    if args.compare:
        compare_runs(dict(item.split("=", 1) for item in args.compare), args.png)
        return
    if args.heldout > 0:
        heldout_spread(args.init, args.heldout, args.perturb, args.seed, args.late_entrants)
        return

    from mpp_env.data.store import ScenarioStore
    from policies import load_policy
    from train.common import seed_everything, split_store
    from train.mappo import (
        CollisionRate,
        Config,
        SharedGroupActor,
        env_kwargs,
        episode_stats,
        make_group_collector,
        make_train_env,
    )

    torch.set_num_threads(1)
    seed_everything(args.seed)
    cfg = Config(predictor="none", num_scenes=8, max_controlled=32, rollout_steps=32, seed=args.seed)
    store = ScenarioStore(cfg.data)
    train_ids, _ = split_store(store, cfg.holdout_fraction)
    actor, _, _ = load_policy(args.init)
    with torch.no_grad():
        for name, param in actor.named_parameters():
            if name.endswith("log_std"):
                param.fill_(args.log_std)
    kwargs = env_kwargs(cfg, actor.policy_config.use_prediction)

    def env_fn(worker: int):
        return functools.partial(make_train_env, str(store.path), tuple(train_ids), cfg.num_scenes, cfg.seed, "cpu",
                                 kwargs)

    collector = make_group_collector(cfg, env_fn, SharedGroupActor(actor), cfg.num_scenes * cfg.rollout_steps)
    window = CollisionRate(-(-160 // cfg.rollout_steps))  # the trainer's window
    rates = []
    for it, data in enumerate(collector, 1):
        stats = episode_stats(data)
        rate = window.update(stats)
        rates.append(rate)
        print(f"iter {it}: finished {stats['train/vehicles_finished']:.0f} collided "
              f"{stats['train/vehicles_collided']:.0f} windowed collision rate {rate:.3f}", flush=True)
        if it >= args.iters:
            break
    collector.shutdown()
    valid = np.array([r for r in rates if np.isfinite(r)])
    print(f"frozen policy: windowed training collision rate {valid.min():.3f} .. {valid.max():.3f} "
          f"(mean {valid.mean():.3f}) over {len(valid)} iterations")


def collisions_by_uncontrolled(init: str, sim_agents: str = "log", late_entrants: str = "replay") -> None:
    """Held-out collision rate per vehicle of the policy at `init`, by the number of uncontrolled tracks of a scene
    (those replay their log, or follow the env's `sim_agents` model: idm reacts to the vehicle ahead; a track that
    enters after the first step always replays its log, or with `late_entrants="remove"` never exists)."""
    from mpp_env.data.store import ScenarioStore
    from policies import load_policy
    from train.common import observation_to_td, split_store
    from train.mappo import Config, actor_controller, env_kwargs, evaluation_env

    torch.set_num_threads(1)
    cfg = Config(predictor="none", late_entrants=late_entrants)
    store = ScenarioStore(cfg.data)
    _, eval_ids = split_store(store, cfg.holdout_fraction)
    scenes = [store.get(i) for i in eval_ids]
    actor, _, _ = load_policy(init)
    env = evaluation_env(scenes, **env_kwargs(cfg, actor.policy_config.use_prediction), sim_agents=sim_agents)
    act = actor_controller(actor)
    obs, info = env.reset(options={"scenarios": list(eval_ids)})
    vehicles, collided = info["mask"].copy(), np.zeros(info["mask"].shape, bool)
    while env.mask.any():
        live = env.mask.copy()
        actions = np.zeros(env.action_space.shape, np.float32)
        actions[live] = act(observation_to_td(obs, live.shape)[torch.from_numpy(live)])
        obs, _, _, _, info = env.step(actions)
        collided |= live & (info["metric_collision"] > 0)
    uncontrolled = np.array([len(sc.object_type) for sc in scenes]) - vehicles.sum(1)
    for label, sel in (("0", uncontrolled == 0), ("1-4", (uncontrolled > 0) & (uncontrolled <= 4)),
                       ("5 or more", uncontrolled > 4)):
        v = vehicles[sel]
        rate = collided[sel][v].mean() if v.any() else float("nan")
        print(f"scenes with {label} uncontrolled tracks ({sim_agents}): {sel.sum()} scenes, {v.sum()} vehicles, "
              f"collision {rate:.3f}")
    print(f"all: {vehicles.sum()} vehicles, collision {collided[vehicles].mean():.3f}")


def collisions_by_kind(init: str, late_entrants: str = "replay") -> None:
    """Held-out collision rate per vehicle by scene kind (the default data's ids name it), and for each new collision
    its nearest valid agent at that step: another controlled vehicle, an uncontrolled one valid at the start, or a
    late entrant (none valid: the other party left the scene in the same step). `init="expert"` drives every
    vehicle with the env's expert action toward its own log instead of a policy."""
    import collections

    from mpp_env.data.store import ScenarioStore
    from train.common import observation_to_td, split_store
    from train.mappo import Config, actor_controller, env_kwargs, evaluation_env

    torch.set_num_threads(1)
    cfg = Config(predictor="none", late_entrants=late_entrants)
    store = ScenarioStore(cfg.data)
    _, eval_ids = split_store(store, cfg.holdout_fraction)
    scenes = [store.get(i) for i in eval_ids]
    expert = init == "expert"
    if expert:
        act, use_prediction = None, False
    else:
        from policies import load_policy

        actor, _, _ = load_policy(init)
        act, use_prediction = actor_controller(actor), actor.policy_config.use_prediction
    env = evaluation_env(scenes, **env_kwargs(cfg, use_prediction), expert_actions=expert)
    obs, info = env.reset(options={"scenarios": list(eval_ids)})
    vehicles, collided = info["mask"].copy(), np.zeros(info["mask"].shape, bool)
    partners: collections.Counter = collections.Counter()
    e = env.engine
    while env.mask.any():
        live = env.mask.copy()
        actions = np.zeros(env.action_space.shape, np.float32)
        if expert:
            actions[live] = info["expert_action"][live]
        else:
            actions[live] = act(observation_to_td(obs, live.shape)[torch.from_numpy(live)])
        obs, _, _, _, info = env.step(actions)
        new = live & (info["metric_collision"] > 0) & ~collided
        collided |= new
        st = e.state
        for b, a in zip(*np.nonzero(new)):  # few rows: the collisions of this step
            t, me, sc = st.step[b], e.ctrl[b, a], scenes[b]
            dist = np.linalg.norm(st.xy[b, :, t] - st.xy[b, me, t], axis=-1)
            dist[~st.valid[b, :, t]] = np.inf
            dist[me] = np.inf
            j = int(np.argmin(dist))
            partners["none valid" if not np.isfinite(dist[j]) else "controlled" if j in e.ctrl[b] else
                     "uncontrolled, valid at the start" if sc.valid[j, sc.current_index] else "late entrant"] += 1
    kinds = np.array([sid.split("-")[2] if sid.startswith("highway-env-") else "other" for sid in eval_ids])
    label = "expert (every vehicle toward its log)" if expert else init
    for kind in dict.fromkeys(kinds):
        v = vehicles[kinds == kind]
        print(f"{label}, late_entrants={late_entrants}, {kind}: {v.sum()} vehicles, collision "
              f"{collided[kinds == kind][v].mean():.3f}")
    print(f"all: {vehicles.sum()} vehicles, collision {collided[vehicles].mean():.3f}; each collision's nearest "
          f"valid agent: {dict(partners)}")


def compare_runs(runs: dict[str, str], png: str) -> None:
    """Held-out collision (left) and goal rate (right) over minutes of each run in `runs` (label -> run folder)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from train.mappo import eval_trend, read_scalars

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    for label, folder in runs.items():
        rows = read_scalars(folder)
        for ax, key in zip(axes, ("eval/collision", "eval/goal_reached")):
            pts = [(r["time"] / 60, r[key]) for r in rows if key in r]
            trend = eval_trend(rows, key)
            ax.plot(*zip(*pts), "o-", markersize=3,
                    label=f"{label}: {trend['slope']:+.3f} ± {trend['stderr']:.3f} / 15 min")
    for ax, title in zip(axes, ("held-out collision rate per vehicle", "held-out goal rate per vehicle")):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("minutes")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=70)
    plt.close(fig)
    print(f"wrote {png}")


def heldout_spread(init: str, copies: int, perturb: float, seed: int, late_entrants: str = "replay") -> None:
    """Print the held-out metrics of the policy at `init` and of `copies` weight-perturbed copies, then their spread."""
    import copy
    import os

    from mpp_env.data.store import ScenarioStore
    from policies import load_policy
    from train.common import split_store
    from train.mappo import Config, actor_controller, env_kwargs, evaluate_batched, evaluation_env

    torch.set_num_threads(1)
    cfg = Config(predictor="none", late_entrants=late_entrants)
    store = ScenarioStore(cfg.data)
    _, eval_ids = split_store(store, cfg.holdout_fraction)
    actor, _, _ = load_policy(init)
    env = evaluation_env([store.get(i) for i in eval_ids], **env_kwargs(cfg, actor.policy_config.use_prediction))
    keys = ("collision", "offroad", "goal_reached", "progress_ratio")
    gen = torch.Generator().manual_seed(seed)
    rows = []
    for k in range(copies + 1):
        policy = copy.deepcopy(actor)
        if k:
            with torch.no_grad():
                for param in policy.parameters():
                    if param.numel() > 1:
                        param.add_(torch.randn(param.shape, generator=gen) * perturb * param.std())
        m = evaluate_batched(env, actor_controller(policy), eval_ids)
        rows.append([m[key] for key in keys])
        print(f"{'policy' if k == 0 else f'copy {k}'}: " + "  ".join(f"{key} {m[key]:.3f}" for key in keys)
              + f"  ({m['vehicles']:.0f} vehicles, load average {os.getloadavg()[0]:.1f})", flush=True)
    spread = np.array(rows[1:])
    print(f"{copies} copies, weight noise {perturb} x std: " + "  ".join(
        f"{key} {spread[:, i].mean():.3f} ± {spread[:, i].std(ddof=1):.3f} (range {spread[:, i].min():.3f} .. "
        f"{spread[:, i].max():.3f})" for i, key in enumerate(keys)))


if __name__ == "__main__":
    main()
