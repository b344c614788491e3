"""Trainer configs as dataclasses, and their command lines: every field is a flag `--field-name`, its help the
field's trailing comment (or `metadata["help"]`), so the Config class reads as the trainer's documentation.

Light on purpose (no torch): `mpp --help` builds the predictor trainer's flags from it.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import io
import tokenize
import types
import typing
from collections.abc import Sequence
from typing import Any, TypeVar

C = TypeVar("C")

__all__ = ["add_config_arguments", "config_from_namespace", "field_help", "parse_config"]


def field_help(cls: type) -> dict[str, str]:
    """Each field's help: `metadata["help"]`, else the comment after its definition in the class (or a base)."""
    comments: dict[str, str] = {}
    for klass in reversed(cls.__mro__):  # a subclass's comment wins over its base's
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            source = inspect.getsource(klass)
        except (OSError, TypeError):
            continue
        comments.update(_trailing_comments(source))
    out = {}
    for f in dataclasses.fields(cls):
        text = f.metadata.get("help") or comments.get(f.name, "")
        out[f.name] = text
    return out


def _trailing_comments(source: str) -> dict[str, str]:
    """`name: type = value  # comment` lines of a class body -> {name: comment}."""
    found: dict[str, str] = {}
    name, line = None, -1
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.NAME and tok.start[1] == 4 and tok.start[0] != line:  # a field at class-body indent
            name, line = tok.string, tok.start[0]
        elif tok.type == tokenize.COMMENT and name is not None and tok.start[0] == line:
            found[name] = tok.string.lstrip("#").strip()
    return found


def add_config_arguments(parser: argparse.ArgumentParser, cls: type) -> None:
    """One flag per field of the dataclass `cls`. Types come from the annotations: `X | None` takes an X, `list[X]`
    one or more, `Literal[...]` one of its values, bools `--flag [BOOL]` or `--no-flag`; a field with
    `metadata["required"]` must be given."""
    hints = typing.get_type_hints(cls)
    helps = field_help(cls)
    for f in dataclasses.fields(cls):
        default = _default(f)
        flag = "--" + f.name.replace("_", "-")
        kind, many, choices = _flag_type(hints[f.name])
        text = helps[f.name]
        required = bool(f.metadata.get("required"))
        shown = "" if required or default in (None, [], "") else f"(default: {default})"
        help_text = " ".join(t for t in (text, shown) if t).replace("%", "%%")
        if kind is bool:
            parser.add_argument(flag, type=_bool, nargs="?", const=True, default=default, metavar="BOOL",
                                help=help_text or None)
            parser.add_argument("--no-" + f.name.replace("_", "-"), dest=f.name, action="store_false",
                                help=argparse.SUPPRESS)
            continue
        kwargs: dict[str, Any] = {"type": kind, "default": default, "help": help_text or None}
        if many:
            kwargs["nargs"] = "+"
        if choices:
            kwargs["choices"] = choices
        if required:
            kwargs["required"] = True
            kwargs.pop("default")
        if f.metadata.get("metavar"):
            kwargs["metavar"] = f.metadata["metavar"]
        parser.add_argument(flag, **kwargs)


def config_from_namespace(cls: type[C], ns: argparse.Namespace) -> C:
    """The dataclass from parsed flags (names the dataclass does not have are ignored)."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in vars(ns).items() if k in names})


def parse_config(cls: type[C], argv: Sequence[str] | None = None, prog: str | None = None) -> C:
    """The dataclass `cls` with every field settable as `--field-name VALUE` (see `add_config_arguments`)."""
    parser = argparse.ArgumentParser(prog=prog, description=(cls.__doc__ or "").strip())
    add_config_arguments(parser, cls)
    return config_from_namespace(cls, parser.parse_args(argv))


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return None


def _flag_type(hint: Any) -> tuple[Any, bool, tuple | None]:
    """(element type, takes several values, allowed values) of an annotation."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        return _flag_type(rest[0]) if len(rest) == 1 else (str, False, None)
    if origin in (list, Sequence, tuple):
        return _flag_type(args[0])[0] if args else str, True, None
    if origin is typing.Literal:
        return type(args[0]), False, tuple(args)
    return (hint if hint in (int, float, str, bool) else str), False, None


def _bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")
