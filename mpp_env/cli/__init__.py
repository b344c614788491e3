"""The `mpp` console command. Each concern registers its own subcommands; heavy imports are lazy."""

from __future__ import annotations

import argparse
import importlib
import sys

# Modules that define `register(subparsers)`; each owns one top-level subcommand.
SUBCOMMAND_MODULES = ("data", "demo")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mpp",
        description="mpp-env: logged-driving replay environments with MultiPath++ forecast observations.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(f"mpp_env.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    result = args.func(args)
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
