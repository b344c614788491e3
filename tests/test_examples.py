"""The examples run (each with its --quick flag, in a subprocess, outputs in a temporary folder) and the commands of
examples/bring_your_own_data.md parse with the options the console command really has."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run_example(name: str, cwd: Path, *args: str) -> str:
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "PYTHONPATH": str(EXAMPLES.parent)}
    done = subprocess.run([sys.executable, str(EXAMPLES / name), "--quick", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"{name} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done.stdout


def test_quickstart(tmp_path) -> None:
    printed = run_example("quickstart.py", tmp_path)
    assert "policy set_aware.pt (BC, use_prediction=True): 10 steps" in printed
    assert re.search(r"episode metrics: collision=(True|False), offroad=(True|False)", printed)
    assert "progress_ratio=" in printed and "log_divergence=" in printed
    videos = list((tmp_path / "quickstart_out").glob("quickstart_aware.*"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0


def test_multi_agent(tmp_path) -> None:
    printed = run_example("multi_agent.py", tmp_path)
    assert "4 vehicles controlled" in printed and "8 steps, 4 vehicles driven by set_aware.pt" in printed
    assert len(re.findall(r"vehicle_\d \(track \d+\): return", printed)) == 4
    assert "mean over vehicles: collision" in printed
    assert len(list((tmp_path / "multi_agent_out").glob("multi_agent.*"))) == 1


def test_train_ppo_small(tmp_path) -> None:
    printed = run_example("train_ppo_small.py", tmp_path, "--out", "ppo")
    assert "ppo: initialised from" in printed and "set_aware.pt" in printed
    assert "1 iterations, 16 frames" in printed
    for row in ("constant_velocity", "before", "after"):
        assert re.search(rf"^\s+{row}\s+-?\d", printed, re.M), row
    assert (tmp_path / "ppo" / "policy.pt").is_file() and (tmp_path / "ppo" / "curves.png").is_file()


def byod_commands() -> list[list[str]]:
    """The `mpp ...` commands of the bash blocks of bring_your_own_data.md (continuation lines joined)."""
    text = (EXAMPLES / "bring_your_own_data.md").read_text()
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].strip()
            if line.startswith("mpp "):
                commands.append(shlex.split(line)[1:])
    return commands


@pytest.mark.parametrize("argv", byod_commands(), ids=lambda a: " ".join(a[:2]))
def test_bring_your_own_data_commands_parse(argv: list[str]) -> None:
    from mpp_env.cli import build_parser

    if argv[0] == "train":  # `mpp train T ARGS` forwards ARGS to train.T's own parser
        import importlib

        from train.config import parse_config

        parse_config(importlib.import_module(f"train.{argv[1]}").Config, argv[2:])
    else:
        build_parser().parse_args(argv)


def test_bring_your_own_data_covers_every_step() -> None:
    steps = {tuple(a[:2]) for a in byod_commands()}
    wanted = {("data", "convert"), ("predictor", "train"), ("train", "bc"), ("train", "ppo"), ("bench", "agents")}
    assert wanted <= steps
