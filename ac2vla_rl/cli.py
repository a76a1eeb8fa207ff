"""Command-line flags from a documented options dataclass (the ``train/*.py`` scripts).

Each dataclass field becomes ``--field-name``; its help text is ``field(metadata={"help": ...})``.
``bool`` fields get ``--flag/--no-flag``, ``list[T]`` fields take one or more values and
``T | None`` fields accept ``none``. A field whose type is itself a dataclass (a script embedding
:class:`~ac2vla_rl.models.routing.RoutingConfig` or :class:`~ac2vla_rl.bc.BCOptions`) contributes
its own fields' flags, under their own names, defaulting to the embedded default's values; the
parsed values are put back into an instance of that dataclass (``metadata={"skip": [...]}``
leaves some of its fields out of the flags, at their default). Two flags of one name are refused.

Examples:
    >>> from dataclasses import dataclass, field
    >>> from ac2vla_rl.cli import parse_options
    >>> @dataclass
    ... class Inner:
    ...     lr: float = field(default=1e-3, metadata={"help": "learning rate"})
    >>> @dataclass
    ... class Options:
    ...     steps: int = field(default=10, metadata={"help": "training steps"})
    ...     tasks: list[str] = field(default_factory=lambda: ["Lift"], metadata={"help": "tasks"})
    ...     threads: int | None = field(default=None, metadata={"help": "torch threads"})
    ...     progress: bool = field(default=True, metadata={"help": "progress bar"})
    ...     inner: Inner = field(default_factory=Inner, metadata={"help": "training options"})
    >>> parse_options(Options, ["--steps", "5", "--tasks", "Lift", "Door", "--no-progress",
    ...                         "--lr", "0.01"])
    Options(steps=5, tasks=['Lift', 'Door'], threads=None, progress=False, inner=Inner(lr=0.01))
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import os
import sys
import types
import typing
from collections.abc import Callable
from typing import Any, TypeVar

__all__ = [
    "BAD_INPUT_ERRORS",
    "error_line",
    "explicit_options",
    "options_given",
    "options_parser",
    "parse_options",
    "run_cli",
]

#: exceptions that mean a bad input or a bad environment (not a bug): a script reports them as
#: one line and exits 2
BAD_INPUT_ERRORS: tuple[type[BaseException], ...] = (ValueError, KeyError, OSError)
#: set to 1 to see the traceback of a bad-input error
TRACEBACK_ENV = "AC2VLA_TRACEBACK"

T = TypeVar("T")


def _optional(kind: Callable[[str], Any]) -> Callable[[str], Any]:
    def parse(value: str) -> Any:
        return None if value.lower() == "none" else kind(value)

    parse.__name__ = getattr(kind, "__name__", "value")
    return parse


def _default(f: dataclasses.Field) -> Any:
    return f.default if f.default is not dataclasses.MISSING else f.default_factory()


def _add_flag(parser: argparse.ArgumentParser, name: str, kind: Any, default: Any, help_text):
    flag = "--" + name.replace("_", "-")
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if kind is bool:
        parser.add_argument(
            flag, action=argparse.BooleanOptionalAction, default=default, help=help_text
        )
        return
    if origin is list:
        parser.add_argument(flag, nargs="+", type=args[0], default=default, help=help_text)
        return
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        parse: Callable[[str], Any]
        if len(inner) == 1 and typing.get_origin(inner[0]) is list:
            (item,) = typing.get_args(inner[0])
            parser.add_argument(flag, nargs="+", type=item, default=default, help=help_text)
            return
        elif len(inner) == 1:
            parse = inner[0]
        else:
            raise TypeError(f"option {name!r}: unsupported type {kind}")
        if type(None) in args:
            parse = _optional(parse)
        parser.add_argument(flag, type=parse, default=default, help=help_text)
        return
    parser.add_argument(flag, type=kind, default=default, help=help_text)


def _hints(cls: type) -> dict[str, Any]:
    """The field types of ``cls``; an embedded dataclass is also resolved by its default's type
    (a class defined where ``cls``'s module cannot see it)."""
    local = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
            value = _default(f)
            if dataclasses.is_dataclass(value) and not isinstance(value, type):
                local[type(value).__name__] = type(value)
    return typing.get_type_hints(cls, localns=local)


def _fields(cls: type, default: Any = None) -> list[tuple[str, Any, Any, Any, str | None]]:
    """``(name, type, default, help, group)`` of every flag of ``cls``, nested ones flattened."""
    hints = _hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        value = getattr(default, f.name) if default is not None else _default(f)
        kind = hints[f.name]
        if dataclasses.is_dataclass(kind):
            skip = set(f.metadata.get("skip", ()))
            for name, k, d, h, _ in _fields(kind, value):
                if name not in skip:
                    out.append((name, k, d, h, f.name))
        else:
            out.append((f.name, kind, value, f.metadata.get("help"), None))
    return out


def options_parser(cls: type, description: str | None = None) -> argparse.ArgumentParser:
    """An ``argparse`` parser with one flag per field of the dataclass ``cls`` (nested dataclass
    fields flattened)."""
    parser = argparse.ArgumentParser(
        description=description or (cls.__doc__ or "").strip().splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    seen: dict[str, str | None] = {}
    for name, kind, default, help_text, group in _fields(cls):
        if name in seen:
            raise TypeError(
                f"{cls.__name__}: option {name!r} is defined twice "
                f"({seen[name] or cls.__name__} and {group or cls.__name__})"
            )
        seen[name] = group
        _add_flag(parser, name, kind, default, help_text)
    return parser


def _build(cls: type, values: dict[str, Any], default: Any = None) -> Any:
    """An instance of ``cls`` from the flat parsed ``values``; fields without a value (left out
    of the flags) keep ``default``'s (or the field's) value."""
    hints = _hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        value = getattr(default, f.name) if default is not None else _default(f)
        kind = hints[f.name]
        if dataclasses.is_dataclass(kind):
            skip = set(f.metadata.get("skip", ()))
            kwargs[f.name] = _build(kind, {k: v for k, v in values.items() if k not in skip}, value)
        else:
            kwargs[f.name] = values.get(f.name, value)
    return cls(**kwargs)


def parse_options(cls: type[T], argv: list[str] | None = None, description: str | None = None) -> T:
    """Parse ``argv`` (``sys.argv[1:]`` when ``None``) into an instance of the dataclass ``cls``."""
    return _build(cls, vars(options_parser(cls, description).parse_args(argv)))


def options_given(cls: type, argv: list[str] | None = None) -> set[str]:
    """The names of the fields of ``cls`` (nested ones included) whose flags ``argv`` sets
    explicitly.

    Examples:
        >>> from dataclasses import dataclass, field
        >>> from ac2vla_rl.cli import options_given
        >>> @dataclass
        ... class Options:
        ...     steps: int = field(default=10, metadata={"help": "training steps"})
        ...     lr: float = field(default=0.1, metadata={"help": "learning rate"})
        >>> options_given(Options, ["--lr", "0.1"])
        {'lr'}
    """
    parser = options_parser(cls)
    for action in parser._actions:
        if action.dest != "help":
            action.default = argparse.SUPPRESS
    return set(vars(parser.parse_args(argv)))


def explicit_options(cls: type, argv: list[str] | None, part: Any) -> dict[str, Any]:
    """The fields of ``part`` (an embedded options dataclass of ``cls``'s, as parsed) whose flags
    ``argv`` sets explicitly, with their values: the overrides of options saved elsewhere (a
    router checkpoint's routing options). Fields of ``part`` left out of the flags (``skip``)
    are never among them."""
    given = options_given(cls, argv)
    groups = {f.name for f in dataclasses.fields(cls) if _hints(cls)[f.name] is type(part)}
    mine = {name for name, *_, group in _fields(cls) if group in groups}
    return {name: getattr(part, name) for name in sorted(given & mine)}


def error_line(err: BaseException, out_flag: str = "--out") -> str:
    """The one-line message a script prints for ``err``: its text (a ``KeyError``'s without the
    quotes ``str`` adds), and for a full disk or a read-only folder what to do about it
    (``out_flag``: the script's output-folder flag).

    Examples:
        >>> from ac2vla_rl.cli import error_line
        >>> error_line(KeyError("unknown task 'Lfit'; registered tasks: Lift"))
        "error: unknown task 'Lfit'; registered tasks: Lift"
    """
    if isinstance(err, KeyError) and len(err.args) == 1 and isinstance(err.args[0], str):
        text = err.args[0]
    else:
        text = str(err) or type(err).__name__
    if isinstance(err, OSError):
        where = f" ({err.filename})" if err.filename else ""
        if err.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
            text = (
                f"no space left on the output folder's disk{where}: free space or pick another "
                f"{out_flag}, then rerun the same command (what was written before is kept)"
            )
        elif err.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
            text = (
                f"cannot write{where}: the folder is read-only or not yours ({err.strerror}); "
                f"pick another {out_flag}"
            )
    return "error: " + " ".join(text.split())


def run_cli(main: Callable[..., Any], *args: Any, out_flag: str = "--out") -> Any:
    """Run a script's ``main(*args)``; a bad input (:data:`BAD_INPUT_ERRORS`) prints
    :func:`error_line` on stderr and exits with status 2, like a bad flag does (set
    ``AC2VLA_TRACEBACK=1`` for the traceback; ``out_flag``: the script's output-folder flag,
    which the advice for a full or read-only folder names). Other exceptions (bugs) propagate
    unchanged.

    Examples:
        >>> from ac2vla_rl.cli import run_cli
        >>> def main():
        ...     raise ValueError("keep_ratio must be in (0, 1], got 2.0")
        >>> try:
        ...     run_cli(main)
        ... except SystemExit as stop:
        ...     print(stop.code)
        2
    """
    try:
        return main(*args)
    except BAD_INPUT_ERRORS as err:
        if os.environ.get(TRACEBACK_ENV, "") not in ("", "0"):
            raise
        print(error_line(err, out_flag), file=sys.stderr, flush=True)
        raise SystemExit(2) from None
