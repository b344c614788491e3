"""The `mpp` console command. Each module named in COMMANDS defines `register(subparsers)` and adds that
top-level subcommand; other modules here are the jobs behind them (demo_job.py); heavy imports stay lazy.

Bad input never ends in a traceback: `main` turns the project's input errors (and OSError) into one
line on stderr, `mpp <command>: <path>: <reason>`, and exit status 2; `--debug` or MPP_DEBUG=1 re-raises.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# The subcommands, one module each, in the order of `mpp --help`.
COMMANDS = ("demo", "data", "predictor", "render", "train", "bench")

EXIT_OK = 0
EXIT_SOME_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130

EXIT_STATUS_HELP = """exit status (every command):
  0    done
  1    done, but some input records failed: each is printed on stderr (and listed in the command's report)
  2    bad input or usage: one line on stderr names the path and the reason
  130  interrupted (Ctrl-C)
--debug (or MPP_DEBUG=1) shows the traceback instead of the one-line message."""

# Errors that mean bad input rather than a bug, besides ValueError and OSError: (module, class). A class
# is only looked up when its module is already imported (an error of it cannot exist otherwise).
_INPUT_ERROR_CLASSES = (
    ("mpp_env.data.store", "StoreError"),
    ("mpp_env.envs.prediction", "PredictorUnavailableError"),
    ("mpp_env.visualization.video", "VideoBackendError"),
)


def _name_commands(parser: argparse.ArgumentParser) -> None:
    """Give every (sub)parser a default `mpp_command` = its prog ("mpp data convert"); the innermost wins."""
    parser.set_defaults(mpp_command=parser.prog)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _name_commands(child)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mpp",
        description="mpp-env: logged-driving replay environments with MultiPath++ forecast observations.",
        epilog=EXIT_STATUS_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error (also MPP_DEBUG=1)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        importlib.import_module(f"mpp_env.cli.{name}").register(sub)
    _name_commands(parser)
    return parser


def input_error_types() -> tuple[type[BaseException], ...]:
    """The exception classes `main` reports as bad input (one line, exit 2)."""
    found: list[type[BaseException]] = [ValueError, OSError]
    for module_name, class_name in _INPUT_ERROR_CLASSES:
        cls = getattr(sys.modules.get(module_name), class_name, None)
        if isinstance(cls, type) and issubclass(cls, BaseException):
            found.append(cls)
    return tuple(found)


def error_line(error: BaseException) -> str:
    """One line for an error: an OSError as `path: reason`, others as their message (which names the path)."""
    if isinstance(error, OSError) and error.strerror:
        paths = [str(p) for p in (error.filename, error.filename2) if p is not None]
        text = ": ".join([*paths, error.strerror])
    else:
        text = str(error)
    return " ".join(text.split()) or type(error).__name__


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    debug = args.debug or os.environ.get("MPP_DEBUG", "") not in ("", "0")
    command = getattr(args, "mpp_command", "mpp")
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as e:
        if debug or not isinstance(e, input_error_types()):
            raise
        print(f"{command}: {error_line(e)}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
