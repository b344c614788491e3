"""Distributed collection: 2 local workers over torch.distributed (gloo), batches, frames, weight updates
reaching the workers, per-worker seeds, clean shutdown; the smoke command in async mode."""

from __future__ import annotations

import functools
import os
import socket
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from tensordict import LazyStackedTensorDict, TensorDict

from mpp_env.data import write_store
from mpp_env.data.random_scenario import random_scenario
from policies import make_actor_critic, save_policy
from train.distributed import (
    MPPDistributedCollector,
    free_tcp_port,
    main,
    make_distributed_collector,
    make_mpp_env,
    merge_worker_dim,
    serve_worker,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see tests/conftest.py

REPO = Path(__file__).resolve().parents[1]
ENVS, STEPS = 2, 4  # per worker


def tiny_scenarios(n: int = 6):
    return [random_scenario(i, num_tracks=6, num_steps=20, num_map_points=300, num_polylines=12, num_signals=2)
            for i in range(n)]


@pytest.fixture(scope="module")
def env_fn():
    return functools.partial(make_mpp_env, ENVS, data=tiny_scenarios(), predictor=None, use_prediction=False)


def tiny_policy(env_fn):
    env = env_fn()
    actor, critic = make_actor_critic(env.observation_spec, env.action_spec, kind="mlp", use_prediction=False,
                                      hidden=[16])
    return actor, critic


def saturate(actor) -> None:
    """Make the actor output ~(+1, -1) whatever it sees: loc = (+6, -6), tiny scale."""
    with torch.no_grad():
        for name, p in actor.named_parameters():
            if name.endswith("loc.weight"):
                p.zero_()
            elif name.endswith("loc.bias"):
                p.copy_(torch.tensor([6.0, -6.0]))
            elif name.endswith("log_std"):
                p.fill_(-5.0)


def test_two_workers_collect_update_and_shut_down(env_fn):
    actor, _ = tiny_policy(env_fn)
    frames_per_batch = 2 * ENVS * STEPS
    collector = make_distributed_collector(env_fn, actor, frames_per_batch, num_workers=2, seed=3)
    batches = []
    try:
        for it, data in enumerate(collector, start=1):
            batches.append(data)
            if it == 1:
                saturate(actor)
                collector.update_policy_weights_()
            if it == 3:
                break
    finally:
        collector.shutdown()

    assert len(batches) == 3
    for data in batches:
        assert data.batch_size == (2 * ENVS, STEPS)  # [workers x envs, time]
        assert data.numel() == frames_per_batch
        assert data["action"].shape == (2 * ENVS, STEPS, 2)
        assert data["next", "reward"].shape == (2 * ENVS, STEPS, 1)
        assert ("next", "ego") in data.keys(include_nested=True)
    assert sum(d.numel() for d in batches) == 3 * frames_per_batch
    first, later = batches[0]["action"], torch.cat([b["action"] for b in batches[1:]])
    assert not (first[..., 0] > 0.99).all()  # the initial policy samples spread actions
    assert (later[..., 0] > 0.99).all() and (later[..., 1] < -0.99).all()  # the new weights reached both workers
    # seeded seed+i: the two workers sample different noise and scenes
    assert not torch.allclose(first[:ENVS], first[ENVS:])
    ids = batches[0]["collector", "traj_ids"]
    assert not set(ids[:ENVS].unique().tolist()) & set(ids[ENVS:].unique().tolist())  # trajectory ids per worker
    # clean shutdown: worker processes exited normally, no process group left in this process
    assert len(collector.jobs) == 2
    assert all(not job.is_alive() and job.exitcode == 0 for job in collector.jobs)
    assert not torch.distributed.is_initialized()


def test_smoke_command_async_with_workers_joining_by_command(env_fn, tmp_path, capsys):
    """The multi-node path on one host: the trainer waits (launcher submitit_delayed), each worker is its own
    `python -m train.distributed --worker-rank R` process; async batches, one worker's at a time."""
    actor, critic = tiny_policy(env_fn)
    save_policy(tmp_path / "tiny.pt", actor, critic)
    store = write_store(tmp_path / "store", tiny_scenarios())
    port = free_tcp_port()
    host = socket.gethostbyname(socket.gethostname())  # where the trainer listens
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    workers = [subprocess.Popen([sys.executable, "-m", "train.distributed", "--workers", "2", "--worker-rank", str(r),
                                 "--master-addr", host, "--port", str(port)], cwd=REPO, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for r in (1, 2)]
    try:
        argv = ["--workers", "2", "--iters", "2", "--envs-per-worker", "2", "--steps", "3", "--sync", "false",
                "--launcher", "submitit_delayed", "--port", str(port),
                "--policy", str(tmp_path / "tiny.pt"), "--data", str(store.path), "--predictor", "none"]
        assert main(argv) == 0
        outputs = [w.communicate(timeout=60) for w in workers]
    finally:
        for w in workers:
            if w.poll() is None:
                w.kill()
    out = capsys.readouterr().out
    assert "iter 1 batch (2, 3) frames 6" in out and "iter 2 batch (2, 3) frames 12" in out
    assert "frames/s" in out
    for r, (w, (stdout, stderr)) in enumerate(zip(workers, outputs), start=1):
        assert w.returncode == 0, stderr[-2000:]
        assert f"worker {r} shut down by the trainer" in stdout
    assert not torch.distributed.is_initialized()


def test_merge_worker_dim():
    # as the sync collector receives them: TorchRL has offset worker 1's trajectory ids by worker 0's max (2)
    ids = [torch.tensor([[0] * 5, [1] * 5, [2] * 5]), torch.tensor([[2] * 5, [3] * 5, [4] * 5])]
    parts = [TensorDict({"x": torch.full((3, 5), float(w)), "collector": {"traj_ids": ids[w]}}, [3, 5])
             for w in range(2)]
    merged = merge_worker_dim(LazyStackedTensorDict.lazy_stack(parts, 0))
    assert merged.batch_size == (6, 5)
    assert (merged["x"][:3] == 0).all() and (merged["x"][3:] == 1).all()
    assert merged["collector", "traj_ids"][:, 0].tolist() == [0, 1, 2, 3, 4, 5]  # no id shared
    unbatched = merge_worker_dim(TensorDict({"x": torch.zeros(2, 5)}, [2, 5]))
    assert unbatched.batch_size == (2, 5)


def test_free_tcp_port_is_bindable():
    port = free_tcp_port()
    for p in (port, port + 1):
        with socket.socket() as s:
            s.bind(("localhost", p))


def test_bad_arguments_are_named(env_fn):
    actor = torch.nn.Linear(1, 1)
    with pytest.raises(ValueError, match="multiple of 2"):
        make_distributed_collector(env_fn, actor, 7, num_workers=2)
    with pytest.raises(ValueError, match="launcher"):
        make_distributed_collector(env_fn, actor, 8, num_workers=2, launcher="ray")
    with pytest.raises(ValueError, match="3 env factories for 2 workers"):
        make_distributed_collector([env_fn] * 3, actor, 8, num_workers=2)
    with pytest.raises(ValueError, match="num_workers"):
        make_distributed_collector(env_fn, actor, 8, num_workers=0)


def test_a_dead_worker_is_named():
    collector = MPPDistributedCollector.__new__(MPPDistributedCollector)  # no processes: only the check
    collector.jobs = [SimpleNamespace(exitcode=None), SimpleNamespace(exitcode=1)]
    with pytest.raises(RuntimeError, match="worker rank 2 exited with code 1"):
        collector._check_workers()
    with pytest.raises(ValueError, match=r"rank must be in 1\.\.2"):
        serve_worker(3, 2, "localhost", 1)
