"""Command-line flags from a documented options dataclass (the ``train/*.py`` scripts).

Each dataclass field becomes ``--field-name``; its help text is ``field(metadata={"help": ...})``.
``bool`` fields get ``--flag/--no-flag``, ``list[T]`` fields take one or more values and
``T | None`` fields accept ``none``.

Examples:
    >>> from dataclasses import dataclass, field
    >>> from ac2vla_rl.cli import parse_options
    >>> @dataclass
    ... class Options:
    ...     steps: int = field(default=10, metadata={"help": "training steps"})
    ...     tasks: list[str] = field(default_factory=lambda: ["Lift"], metadata={"help": "tasks"})
    ...     threads: int | None = field(default=None, metadata={"help": "torch threads"})
    ...     progress: bool = field(default=True, metadata={"help": "progress bar"})
    >>> parse_options(Options, ["--steps", "5", "--tasks", "Lift", "Door", "--no-progress"])
    Options(steps=5, tasks=['Lift', 'Door'], threads=None, progress=False)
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


def options_parser(cls: type, description: str | None = None) -> argparse.ArgumentParser:
    """An ``argparse`` parser with one flag per field of the dataclass ``cls``."""
    parser = argparse.ArgumentParser(
        description=description or (cls.__doc__ or "").strip().splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        help_text = f.metadata.get("help")
        kind = hints[f.name]
        origin, args = typing.get_origin(kind), typing.get_args(kind)
        if kind is bool:
            parser.add_argument(
                flag, action=argparse.BooleanOptionalAction, default=default, help=help_text
            )
        elif origin is list:
            parser.add_argument(flag, nargs="+", type=args[0], default=default, help=help_text)
        elif origin in (typing.Union, types.UnionType) and type(None) in args:
            (inner,) = [a for a in args if a is not type(None)]
            if typing.get_origin(inner) is list:
                (item,) = typing.get_args(inner)
                parser.add_argument(flag, nargs="+", type=item, default=default, help=help_text)
            else:
                parser.add_argument(flag, type=_optional(inner), default=default, help=help_text)
        else:
            parser.add_argument(flag, type=kind, default=default, help=help_text)
    return parser


def parse_options(cls: type[T], argv: list[str] | None = None, description: str | None = None) -> T:
    """Parse ``argv`` (``sys.argv[1:]`` when ``None``) into an instance of the dataclass ``cls``."""
    return cls(**vars(options_parser(cls, description).parse_args(argv)))
