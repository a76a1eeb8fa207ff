"""Checkpoint files: atomic writes and loads with clear errors (``weights_only=True`` safe).

A checkpoint is a plain dict ``{"format", "version", "config", "state_dict", ...}``: strings,
numbers, dicts, lists and tensors only, so ``torch.load(path, weights_only=True)`` reads it.

Examples:
    >>> import tempfile, os, torch
    >>> from ac2vla_rl.models.checkpoint import atomic_save, read_checkpoint
    >>> path = os.path.join(tempfile.mkdtemp(), "x.pt")
    >>> atomic_save({"format": "demo", "version": 1, "w": torch.ones(2)}, path)
    >>> read_checkpoint(path, "demo", 1, required=("w",))["w"].tolist()
    [1.0, 1.0]
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

__all__ = ["atomic_save", "read_checkpoint"]


def atomic_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` to a temporary file in the same folder, then ``os.replace`` it onto ``path``.

    A reader never sees a half-written file, and an interrupted save leaves the old one intact.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def read_checkpoint(
    path: str | os.PathLike,
    fmt: str,
    version: int,
    required: Iterable[str] = ("config", "state_dict"),
    map_location: str | torch.device | None = "cpu",
) -> dict[str, Any]:
    """Load a checkpoint dict with ``weights_only=True`` and check its format and keys.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: not a torch file (corrupt, truncated), not a dict, another format or
            version, or a required key missing; the message names the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint file at {str(path)!r}")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means a bad file
        raise ValueError(
            f"{str(path)!r} is not a readable torch checkpoint (corrupt or truncated?): "
            f"{type(err).__name__}: {err}"
        ) from err
    if not isinstance(data, dict):
        raise ValueError(f"{str(path)!r} holds a {type(data).__name__}, not a checkpoint dict")
    if data.get("format") != fmt:
        raise ValueError(f"{str(path)!r} has format {data.get('format')!r}; expected {fmt!r}")
    if data.get("version") != version:
        raise ValueError(
            f"{str(path)!r} has format version {data.get('version')!r}; this code reads "
            f"version {version}"
        )
    missing = [k for k in required if k not in data]
    if missing:
        raise ValueError(f"{str(path)!r} is missing checkpoint keys: {', '.join(missing)}")
    return data
