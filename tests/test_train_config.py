"""Trainer configs -> command lines (train/config.py): types from annotations, per-field help from comments,
bools with and without a value, required fields; every trainer's flags documented."""

from __future__ import annotations

import argparse
import dataclasses
import importlib
from typing import Literal

import pytest

from train.config import add_config_arguments, config_from_namespace, field_help, parse_config


@dataclasses.dataclass
class Base:
    """A base config."""

    seed: int = 0  # the run's seed
    out: str = "runs/x"  # where it writes


@dataclasses.dataclass
class Example(Base):
    """An example config."""

    stores: list[str] = dataclasses.field(default_factory=list, metadata={"required": True, "help": "stores"})
    steps: int | None = None  # stop after this many steps
    rate: float = 1e-3  # learning rate
    split: Literal["random", "time"] = "random"  # how to split
    resume: bool = True  # continue from a saved state
    quiet: bool = False
    seed: int = 7  # overridden seed


def test_types_defaults_and_values():
    cfg = parse_config(Example, ["--stores", "a", "b", "--steps", "5", "--rate", "0.5", "--split", "time"])
    assert cfg == Example(seed=7, out="runs/x", stores=["a", "b"], steps=5, rate=0.5, split="time")
    assert parse_config(Example, ["--stores", "a"]).steps is None


def test_bools_with_a_value_alone_or_negated():
    assert parse_config(Example, ["--stores", "a", "--quiet"]).quiet is True
    assert parse_config(Example, ["--stores", "a", "--quiet", "false"]).quiet is False
    assert parse_config(Example, ["--stores", "a", "--no-resume"]).resume is False
    assert parse_config(Example, ["--stores", "a", "--resume", "no"]).resume is False
    with pytest.raises(SystemExit):
        parse_config(Example, ["--stores", "a", "--quiet", "maybe"])


def test_required_and_choices_are_enforced():
    with pytest.raises(SystemExit):
        parse_config(Example, [])
    with pytest.raises(SystemExit):
        parse_config(Example, ["--stores", "a", "--split", "sideways"])


def test_help_comes_from_comments_metadata_and_the_subclass(capsys):
    helps = field_help(Example)
    assert helps["steps"] == "stop after this many steps" and helps["stores"] == "stores"
    assert helps["seed"] == "overridden seed" and helps["out"] == "where it writes" and helps["quiet"] == ""
    parser = argparse.ArgumentParser()
    add_config_arguments(parser, Example)
    parser.print_help()
    text = capsys.readouterr().out
    assert "learning rate (default: 0.001)" in text and "{random,time}" in text
    assert config_from_namespace(Example, argparse.Namespace(stores=["s"], other=1)) == Example(stores=["s"])


@pytest.mark.parametrize("module,name", [("train.predictor", "Args"), ("train.bc", "Config"), ("train.sac", "Config"),
                                         ("train.joint", "Config"), ("train.distributed", "Config"),
                                         ("train.ppo", "Config"), ("train.mappo", "Config")])
def test_every_trainer_flag_has_help(module, name):
    cls = getattr(importlib.import_module(module), name)
    missing = [f for f, text in field_help(cls).items() if not text]
    assert not missing, f"{module}.{name}: fields without a help comment: {missing}"
