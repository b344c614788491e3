"""The `mpp` console command. Each module of this package that defines `register(subparsers)`
adds one top-level subcommand (data, demo, predictor, render, ...); heavy imports stay lazy."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

# Order of the subcommands in `mpp --help`; modules not listed come after, alphabetically.
_ORDER = ("demo", "data", "predictor", "render", "train", "bench")


def _subcommand_modules() -> list[str]:
    names = [m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_")]
    return sorted(names, key=lambda n: (_ORDER.index(n) if n in _ORDER else len(_ORDER), n))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mpp",
        description="mpp-env: logged-driving replay environments with MultiPath++ forecast observations.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in _subcommand_modules():
        importlib.import_module(f"mpp_env.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
