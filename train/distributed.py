"""Distributed collection: TorchRL's `DistributedCollector` (torch.distributed, gloo) over MPPTorchEnv
workers, launched on this machine ("mp") or on a cluster ("submitit"), plus a smoke run that prints frames/s.

    python -m train.distributed --workers 2 --iters 3
    python -m train.distributed --workers 2 --launcher submitit_delayed --port 29600     # trainer, node A
    python -m train.distributed --workers 2 --worker-rank 1 --master-addr A --port 29600  # on each other node

The trainer is rank 0 of a process group of its own; each worker (rank 1..N) runs a TorchRL `Collector`
over its env and sends its batch to rank 0, which receives policy weights with `update_policy_weights_()`.
See examples/distributed.md for the multi-node commands (collection and predictor training under torchrun).
"""

from __future__ import annotations

import functools
import os
import socket
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.collectors.distributed import DistributedCollector
from torchrl.envs import EnvBase

ENDLESS = sys.maxsize  # DistributedCollector's loop is `while frames < total_frames`: -1 would yield nothing


def free_tcp_port(host: str = "localhost") -> int:
    """A TCP port free on `host` now, with the next one free too (the collector's store uses port + 1)."""
    for _ in range(50):
        with socket.socket() as s:
            s.bind((host, 0))
            port = s.getsockname()[1]
        if port < 65535 and _port_is_free(host, port + 1):
            return port
    raise RuntimeError(f"no pair of free TCP ports found on {host}")


def _port_is_free(host: str, port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def seeded_env(create_env_fn: Callable[[], EnvBase], seed: int | None, threads: int | None) -> EnvBase:
    """`create_env_fn()` with its scenes and the process's torch sampling seeded by `seed` (workers must not all
    draw the same scenes and action noise), `threads` torch threads; module level, so a partial of it pickles."""
    if threads is not None:
        torch.set_num_threads(threads)
    env = create_env_fn()
    if seed is not None:
        env.set_seed(seed)
        torch.manual_seed(seed)
    return env


def make_mpp_env(num_envs: int = 4, seed: int | None = None, data: Any = "default", predictor: Any = "default",
                 use_prediction: bool = True, forecast_every: int = 1,
                 terminate_on: Sequence[str] = ("collision",)) -> EnvBase:
    """An MPPTorchEnv as train.ppo builds it (keyword arguments only, so a `functools.partial` of it is a
    spawn-safe env factory: a store path or "default" as `data` pickles small, a list of Scenarios does too)."""
    from train.torchrl_env import MPPTorchEnv

    predictor = predictor if use_prediction and str(predictor).lower() != "none" else None
    return MPPTorchEnv(num_envs, seed=seed, data=data, predictor=predictor,
                       observation={"prediction": bool(use_prediction)}, forecast_every=forecast_every,
                       terminate_on=tuple(terminate_on))


class MPPDistributedCollector(DistributedCollector):
    """DistributedCollector with: endless collection for total_frames=-1, batches merged to
    [num_workers * num_envs, time] (the layout of one Collector over all scenes; sync mode),
    a clear error when a worker has died, and a shutdown that leaves no worker process behind."""

    def __init__(self, *args: Any, total_frames: int = -1, **kwargs: Any):
        # TorchRL runs a dummy local collector (one batch) to shape its receive buffers: it calls the env factory
        # here too, so restore what `seeded_env` sets.
        threads, rng = torch.get_num_threads(), torch.get_rng_state()
        try:
            super().__init__(*args, total_frames=ENDLESS if total_frames < 0 else total_frames, **kwargs)
        finally:
            torch.set_num_threads(threads)
            torch.set_rng_state(rng)

    def _check_workers(self) -> None:
        for rank, job in enumerate(getattr(self, "jobs", ()), start=1):
            exitcode = getattr(job, "exitcode", None)
            if exitcode is not None and not getattr(self, "_shutdown", False):
                raise RuntimeError(f"distributed collector: worker rank {rank} exited with code {exitcode}"
                                   " (see its traceback above); the collector cannot continue")

    def iterator(self) -> Iterator[TensorDictBase]:
        inner = super().iterator()
        while True:
            self._check_workers()
            try:
                data = next(inner)
            except StopIteration:
                return
            yield merge_worker_dim(data) if self._sync else data

    def shutdown(self, timeout: float | None = None) -> None:
        try:
            super().shutdown(timeout)
        finally:
            for job in getattr(self, "jobs", ()):
                if hasattr(job, "is_alive") and job.is_alive():
                    job.join(timeout=10)
                    if job.is_alive():
                        job.terminate()
                        job.join(timeout=5)
            if torch.distributed.is_initialized():  # left when a worker had died and shutdown raised
                torch.distributed.destroy_process_group()


def merge_worker_dim(data: TensorDictBase) -> TensorDictBase:
    """A sync batch [workers, *env_batch, time] as a dense [workers * env_batch[0], *env_batch[1:], time].

    ("collector", "traj_ids") made unique across workers: TorchRL offsets worker i's ids by the previous
    worker's maximum, so worker i's first trajectory shares worker i-1's last id; shifting worker i by i more
    separates them."""
    parts = [p.contiguous() for p in data.unbind(0)]
    key = ("collector", "traj_ids")
    if key in data.keys(include_nested=True):
        for i, part in enumerate(parts):
            part.set(key, part.get(key) + i)
    if data.ndim <= 2:  # unbatched envs: keep [workers, time]
        return torch.stack(parts, 0)
    return torch.cat(parts, 0)


def make_distributed_collector(
    create_env_fn: Callable[[], EnvBase] | Sequence[Callable[[], EnvBase]],
    policy: torch.nn.Module,
    frames_per_batch: int,
    num_workers: int,
    device: str = "cpu",
    backend: str = "gloo",
    launcher: str = "mp",
    sync: bool = True,
    tcp_port: int | None = None,
    *,
    total_frames: int = -1,
    seed: int | None = 0,
    worker_threads: int | None = 1,
    slurm_kwargs: dict[str, Any] | None = None,
) -> MPPDistributedCollector:
    """A collector whose `num_workers` processes each run `create_env_fn` (worker i seeded `seed + i`).

    Sync: each batch holds `frames_per_batch` frames, an equal share from every worker, as
    [num_workers * num_envs, time]. Async (`sync=False`): each batch is one worker's `frames_per_batch`
    frames, first ready first served. `create_env_fn` must pickle (a module-level function or a
    `functools.partial` of one, e.g. of `make_mpp_env`); a list gives one factory per worker.
    Iterate it, call `update_policy_weights_()` after each optimiser step, and `shutdown()` at the end.
    """
    if num_workers < 1:
        raise ValueError(f"num_workers must be >= 1, got {num_workers}")
    if sync and frames_per_batch % num_workers:
        raise ValueError(f"sync collection splits frames_per_batch={frames_per_batch} evenly over"
                         f" {num_workers} workers: make it a multiple of {num_workers}")
    if launcher not in ("mp", "submitit", "submitit_delayed"):
        raise ValueError(f"launcher must be mp, submitit or submitit_delayed, got {launcher!r}")
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        raise RuntimeError("the distributed collector makes its own process group (this process is rank 0):"
                           " create it in a process that is not already in one (e.g. not under torchrun)")
    factories = list(create_env_fn) if isinstance(create_env_fn, Sequence) else [create_env_fn] * num_workers
    if len(factories) != num_workers:
        raise ValueError(f"{len(factories)} env factories for {num_workers} workers")
    factories = [functools.partial(seeded_env, fn, None if seed is None else seed + i, worker_threads)
                 for i, fn in enumerate(factories)]
    if tcp_port is None:
        tcp_port = int(os.environ["TCP_PORT"]) if "TCP_PORT" in os.environ else free_tcp_port()
    return MPPDistributedCollector(
        factories, policy, frames_per_batch=frames_per_batch, total_frames=total_frames, device=device,
        collector_kwargs={"auto_register_policy_transforms": False}, sync=sync, backend=backend,
        launcher=launcher, tcp_port=tcp_port, slurm_kwargs=slurm_kwargs,
    )


def serve_worker(rank: int, num_workers: int, master_addr: str, tcp_port: int, backend: str = "gloo",
                 threads: int | None = 1, exit_process: bool = True) -> None:
    """Be collection worker `rank` (1..num_workers) of a trainer on `master_addr` whose collector was made with
    launcher="submitit_delayed": receive its env factory and policy, collect until it shuts down.
    (How workers join on machines the trainer cannot spawn processes on: any cluster, no SLURM needed.)

    `exit_process`: end the process with os._exit(0) as multiprocessing workers do: TorchRL's weight receiver
    thread stays blocked on the trainer's store, and a normal interpreter exit then aborts (SIGABRT)."""
    from torchrl.collectors.distributed.generic import _distributed_init_delayed

    if not 1 <= rank <= num_workers:
        raise ValueError(f"worker rank must be in 1..{num_workers}, got {rank}")
    if threads is not None:
        torch.set_num_threads(threads)
    _distributed_init_delayed(rank, backend, master_addr, tcp_port, num_workers + 1)
    print(f"distributed: worker {rank} shut down by the trainer", flush=True)
    if exit_process:
        sys.stderr.flush()
        os._exit(0)
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


@dataclass
class Config:
    """Smoke run and throughput of distributed collection with the shipped prediction-aware policy."""

    workers: int = 2  # collector processes
    iters: int = 3  # batches collected (the workers' weights are updated after each)
    envs_per_worker: int = 4  # scenes each worker steps together
    steps: int = 32  # steps per env per batch: a batch is workers (async: 1) x envs_per_worker x steps frames
    policy: str = "policies/checkpoints/set_aware.pt"  # policy checkpoint the workers run
    data: str = "default"  # scenario store folder, or `default`
    predictor: str = "default"  # predictor checkpoint for the workers' forecasts ("none": no predictor)
    sync: bool = True  # synchronous collection (false: asynchronous, one worker's batch at a time)
    launcher: str = "mp"  # how workers start: mp (local processes) | submitit | submitit_delayed
    port: int = 0  # 0: a free port (or $TCP_PORT); give it for submitit_delayed, the workers need it
    seed: int = 0  # seeds the trainer and, offset by rank, each worker
    worker_rank: int = 0  # > 0: serve as that worker of a submitit_delayed trainer at --master-addr --port
    master_addr: str = "localhost"  # the trainer's host, for workers started elsewhere (submitit_delayed)


def run(cfg: Config) -> dict[str, float]:
    """Collect `cfg.iters` batches, updating the workers' weights after each; returns the figures printed."""
    from policies import load_policy

    if cfg.worker_rank > 0:
        if not cfg.port:
            raise ValueError("--worker-rank needs the trainer's --port")
        serve_worker(cfg.worker_rank, cfg.workers, cfg.master_addr, cfg.port)  # exits the process when done
        return {}
    if cfg.launcher == "submitit_delayed" and not cfg.port:
        raise ValueError("--launcher submitit_delayed needs a --port that the workers are given too")
    torch.set_num_threads(1)
    actor, _, _ = load_policy(cfg.policy)
    use_prediction = actor.policy_config.use_prediction
    env_fn = functools.partial(make_mpp_env, cfg.envs_per_worker, data=cfg.data, predictor=cfg.predictor,
                               use_prediction=use_prediction)
    frames_per_batch = (cfg.workers if cfg.sync else 1) * cfg.envs_per_worker * cfg.steps
    start = time.perf_counter()
    if cfg.launcher == "submitit_delayed":
        print(f"distributed: waiting for {cfg.workers} workers: python -m train.distributed --workers {cfg.workers}"
              f" --worker-rank R --master-addr {socket.gethostbyname(socket.gethostname())} --port {cfg.port}",
              flush=True)
    collector = make_distributed_collector(env_fn, actor, frames_per_batch, cfg.workers, sync=cfg.sync,
                                           launcher=cfg.launcher, tcp_port=cfg.port or None, seed=cfg.seed)
    startup = time.perf_counter() - start
    print(f"distributed: {cfg.workers} workers x {cfg.envs_per_worker} envs (prediction={use_prediction}),"
          f" started in {startup:.1f} s", flush=True)
    frames, t0 = 0, time.perf_counter()
    try:
        for it, data in enumerate(collector, start=1):
            frames += data.numel()
            elapsed = time.perf_counter() - t0
            print(f"distributed: iter {it} batch {tuple(data.shape)} frames {frames}"
                  f" reward {float(data['next', 'reward'].mean()):.3f} fps {frames / elapsed:.1f}", flush=True)
            collector.update_policy_weights_()
            if it >= cfg.iters:
                break
        elapsed = time.perf_counter() - t0
    finally:
        collector.shutdown()
    result = {"workers": cfg.workers, "frames": frames, "seconds": elapsed, "fps": frames / elapsed,
              "startup_s": startup}
    print(f"distributed: {frames} frames in {elapsed:.1f} s = {frames / elapsed:.1f} frames/s"
          f" ({cfg.workers} workers, weights updated every batch; start-up {startup:.1f} s not counted)", flush=True)
    return result


def main(argv: Sequence[str] | None = None) -> int:
    from train.config import parse_config

    run(parse_config(Config, argv, prog="python -m train.distributed"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
