"""Command-line flags from a documented options dataclass (the ``train/*.py`` scripts).

Each dataclass field becomes ``--field-name``; its help text is ``field(metadata={"help": ...})``.
``bool`` fields get ``--flag/--no-flag``, ``list[T]`` fields take one or more values and
``T | None`` fields accept ``none``. A field whose type is itself a dataclass (a script embedding
:class:`~ac2vla_rl.models.routing.RoutingConfig` or :class:`~ac2vla_rl.bc.BCOptions`) contributes
its own fields' flags, under their own names, defaulting to the embedded default's values; the
parsed values are put back into an instance of that dataclass. Two fields of one name are refused.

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
import types
import typing
from collections.abc import Callable
from typing import Any, TypeVar

__all__ = ["options_parser", "parse_options"]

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


def _fields(cls: type, default: Any = None) -> list[tuple[str, Any, Any, Any, str | None]]:
    """``(name, type, default, help, group)`` of every flag of ``cls``, nested ones flattened."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        value = getattr(default, f.name) if default is not None else _default(f)
        kind = hints[f.name]
        if dataclasses.is_dataclass(kind):
            for name, k, d, h, _ in _fields(kind, value):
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


def _build(cls: type, values: dict[str, Any]) -> Any:
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        kwargs[f.name] = _build(kind, values) if dataclasses.is_dataclass(kind) else values[f.name]
    return cls(**kwargs)


def parse_options(cls: type[T], argv: list[str] | None = None, description: str | None = None) -> T:
    """Parse ``argv`` (``sys.argv[1:]`` when ``None``) into an instance of the dataclass ``cls``."""
    return _build(cls, vars(options_parser(cls, description).parse_args(argv)))
