"""The predictor trainer: splits, windows, a single-process run with resume, and 2-process DDP (gloo)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mpp_env.data.random_scenario import random_scenario
from mpp_env.data.store import write_store
from mpp_env.predictor import MultiPathPP
from mpp_env.predictor.config import DEFAULT_PRESET
from mpp_env.predictor.evaluate import prediction_windows
from train.predictor import MIN_DEFAULT_STEPS, Args, budget_fraction, lr_at, split_scenes, step_budget, train

REPO = Path(__file__).resolve().parent.parent


def tiny_scenes(n: int = 6, steps: int = 50) -> list:
    return [random_scenario(seed=s, num_tracks=10, num_steps=steps, num_map_points=300, num_polylines=12,
                            num_signals=2) for s in range(n)]


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("store") / "tiny"
    write_store(path, tiny_scenes())
    return path


def test_the_default_preset_is_what_builds_and_ships():
    """`MultiPathPP()` and the shipped checkpoint are one architecture, DEFAULT_PRESET (which `mpp predictor train`
    trains without --config: test_two_process_ddp_on_cpu)."""
    from mpp_env.predictor.config import PredictorConfig

    assert MultiPathPP().cfg == PredictorConfig.preset(DEFAULT_PRESET)
    shipped = MultiPathPP.from_pretrained("default").cfg
    assert shipped.replace(name=DEFAULT_PRESET) == PredictorConfig.preset(DEFAULT_PRESET)


def test_sliding_windows_cover_long_logs():
    sc = tiny_scenes(1, steps=91)[0]
    steps = [w.step for w in prediction_windows([sc], horizon=30, stride=10)]
    assert steps == [10, 20, 30, 40, 50, 60]
    assert [w.step for w in prediction_windows([sc], horizon=30)] == [10]
    for w in prediction_windows([sc], horizon=30, stride=10):
        assert sc.valid[w.agents, w.step].all() and set(w.agents) <= set(sc.tracks_to_predict)


def test_time_split_trains_on_earlier_scenes_without_overlap():
    scenes = [s.replace(metadata={"first_frame": 10 * i}) for i, s in enumerate(tiny_scenes(10, steps=41))]
    train_idx, val_idx = split_scenes(scenes, 0.2, "time", seed=0)
    assert val_idx == [8, 9]
    # Scenes 4..7 span frames that reach into the validation period (first frame 80).
    assert train_idx == [0, 1, 2, 3]
    r_train, r_val = split_scenes(scenes, 0.2, "random", seed=0)
    assert len(r_val) == 2 and sorted(r_train + r_val) == list(range(10))


def test_lr_halves_every_two_epochs():
    args = Args(lr=1e-3, lr_halve_epochs=2)
    assert [lr_at(args, 0, e, 0.0) for e in (0, 1.9, 2.0, 4.5)] == [1e-3, 1e-3, 5e-4, 2.5e-4]


def test_default_schedule_is_warm_up_then_cosine_over_the_budget_whatever_the_store_size():
    args = Args(lr=1e-3, warmup_steps=10)
    assert lr_at(args, 0, 0.0, 0.0) == pytest.approx(1e-4) and lr_at(args, 9, 0.0, 0.0) == pytest.approx(1e-3)
    assert lr_at(args, 500, 50.0, 0.5) == pytest.approx(0.5 * (1e-3 + 1e-5))
    assert lr_at(args, 1000, 100.0, 1.0) == pytest.approx(1e-5)
    # The epoch count (store size) does not move it: 600 samples or 5 million, the same budget fraction.
    assert lr_at(args, 300, 3000.0, 0.3) == lr_at(args, 300, 0.001, 0.3)
    assert budget_fraction(50, 0.0, 100, None) == 0.5
    assert budget_fraction(10, 240.0, 100, 8.0) == 0.5  # time runs out first
    assert budget_fraction(10**6, 0.0, 100, None) == 1.0


def test_single_process_training_writes_a_loadable_checkpoint_and_resumes(tiny_store, tmp_path):
    out = tmp_path / "model.pt"
    args = Args(data=[str(tiny_store)], out=str(out), config="small", max_steps=3, batch_size=16, eval_every=0,
                checkpoint_every=0, quiet=True, threads=1)
    summary = train(args)
    assert summary["steps"] == 3 and out.exists() and Path(str(out) + ".state.pt").exists()
    assert any(Path(str(out) + ".tb").iterdir())  # TensorBoard event file
    model = MultiPathPP.from_pretrained(out)
    assert bool(model.normalization_fitted)
    state = torch.load(str(out) + ".state.pt", weights_only=True)
    assert state["step"] == 3 and "optimizer" in state
    again = train(Args(**{**args.__dict__, "max_steps": 5}))
    assert again["steps"] == 5  # resumed at 3, two more steps
    assert np.isfinite(again["val"]["minADE6"])


def test_two_process_ddp_on_cpu(tiny_store, tmp_path):
    out = tmp_path / "ddp.pt"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
           "-m", "train.predictor", "--data", str(tiny_store), "--out", str(out), "--max-steps", "3",
           "--batch-size", "16", "--eval-every", "0", "--checkpoint-every", "0", "--quiet", "--threads", "1"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads([line for line in proc.stdout.splitlines() if line.startswith("{")][-1])
    assert summary["world_size"] == 2 and summary["steps"] == 3
    assert MultiPathPP.from_pretrained(out).cfg.name == DEFAULT_PRESET  # no --config: the default preset


def test_training_records_input_ranges_and_init_widens_them_to_the_new_data(tiny_store, tmp_path):
    """A fresh run clips to the range of its whole training cache; fine-tuning with --init on a store whose vehicles
    are longer widens the ranges, so the new sizes reach the network instead of being clipped to the old ones."""
    base = tmp_path / "base.pt"
    train(Args(data=[str(tiny_store)], out=str(base), config="small", max_steps=1, batch_size=16, eval_every=0,
               checkpoint_every=0, quiet=True, threads=1, val_fraction=0.0))
    first = MultiPathPP.from_pretrained(base)
    length = first.norm_history_high[6].item()
    assert np.isfinite(length) and first.norm_history_low[6].item() <= length
    buses = tmp_path / "buses"
    write_store(buses, [sc.replace(size=sc.size * np.float32(3.0)) for sc in tiny_scenes(3)])
    tuned = tmp_path / "tuned.pt"
    train(Args(data=[str(buses)], out=str(tuned), init=str(base), max_steps=1, batch_size=16, eval_every=0,
               checkpoint_every=0, quiet=True, threads=1, val_fraction=0.0))
    second = MultiPathPP.from_pretrained(tuned)
    assert second.norm_history_high[6].item() > 2.0 * length  # widened to the buses
    assert second.norm_history_low[6].item() == pytest.approx(first.norm_history_low[6].item())  # kept the old low


def test_the_plain_command_trains_a_small_store_for_at_least_the_default_steps():
    """No budget flag: 10 epochs, at least MIN_DEFAULT_STEPS steps (a 600-sample store's 10 epochs are ~90 steps);
    a budget the user gives is kept as given."""
    assert step_budget(Args(), steps_per_epoch=9) == MIN_DEFAULT_STEPS
    assert step_budget(Args(), steps_per_epoch=10_000) == 100_000  # a large store: 10 epochs
    assert step_budget(Args(epochs=2), steps_per_epoch=9) == 18
    assert step_budget(Args(max_steps=50), steps_per_epoch=9) == 50
    assert step_budget(Args(max_steps=50, epochs=2), steps_per_epoch=9) == 18
    assert step_budget(Args(max_minutes=8.0), steps_per_epoch=9) is None  # time alone
