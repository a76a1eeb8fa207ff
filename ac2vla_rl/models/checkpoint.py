"""Checkpoint files: atomic writes and loads with clear errors (``weights_only=True`` safe).

A checkpoint is a plain dict ``{"format", "version", "config", "state_dict", "metadata", ...}``:
strings, numbers, dicts, lists and tensors only, so ``torch.load(path, weights_only=True)`` reads
it. One pair writes and reads every kind the project keeps (:data:`KINDS`): the dense teacher,
a router, and a trainer's resumable state (a trainer checkpoint of behaviour cloning is also a
teacher checkpoint: same format, plus a ``"trainer"`` entry).

- :func:`save_checkpoint` builds the dict (config as a plain dict, weights detached on the CPU)
  and writes it with :func:`atomic_save`;
- :func:`load_checkpoint` reads it back with :func:`read_checkpoint` (format, version and
  required entries checked; every failure is a ``ValueError`` naming the file and the problem).

Examples:
    >>> import tempfile, os, torch
    >>> from ac2vla_rl.models.checkpoint import load_checkpoint, save_checkpoint
    >>> path = os.path.join(tempfile.mkdtemp(), "x.pt")
    >>> save_checkpoint(path, "teacher", config={"d_model": 2},
    ...                 state_dict={"w": torch.ones(2)}, metadata={"steps": 3})
    >>> data = load_checkpoint(path, "teacher")
    >>> data["state_dict"]["w"].tolist(), data["metadata"]["steps"]
    ([1.0, 1.0], 3)
    >>> load_checkpoint(path, "router")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: '...x.pt' has format 'ac2vla_rl.dense_vla'; expected 'ac2vla_rl.router'
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

__all__ = ["KINDS", "atomic_save", "load_checkpoint", "read_checkpoint", "save_checkpoint"]

#: checkpoint kinds: ``(format, version, entries required beyond config and state_dict)``
KINDS: dict[str, tuple[str, int, tuple[str, ...]]] = {
    "teacher": ("ac2vla_rl.dense_vla", 1, ()),
    "router": ("ac2vla_rl.router", 1, ("teacher",)),
    "bc_trainer": ("ac2vla_rl.dense_vla", 1, ("trainer", "metadata")),
    "distill_trainer": ("ac2vla_rl.distill_trainer", 1, ("trainer", "metadata")),
}


def _kind(kind: str) -> tuple[str, int, tuple[str, ...]]:
    if kind not in KINDS:
        raise ValueError(f"unknown checkpoint kind {kind!r}; accepted: {', '.join(KINDS)}")
    return KINDS[kind]


def save_checkpoint(
    path: str | os.PathLike,
    kind: str,
    *,
    config: dict[str, Any],
    state_dict: dict[str, torch.Tensor],
    metadata: dict[str, Any] | None = None,
    **entries: Any,
) -> None:
    """Write a checkpoint of ``kind`` (:data:`KINDS`) atomically: format, version, ``config`` (a
    plain dict), ``state_dict`` (detached, on the CPU), ``metadata`` and any further ``entries``
    (plain data and tensors only)."""
    fmt, version, required = _kind(kind)
    missing = [k for k in required if k != "metadata" and k not in entries]
    if missing:
        raise ValueError(f"a {kind} checkpoint needs the entries: {', '.join(missing)}")
    data = {
        "format": fmt,
        "version": version,
        "config": dict(config),
        "state_dict": {k: v.detach().cpu() for k, v in state_dict.items()},
        "metadata": dict(metadata or {}),
        **entries,
    }
    atomic_save(data, path)


def load_checkpoint(
    path: str | os.PathLike,
    kind: str,
    map_location: str | torch.device | None = "cpu",
) -> dict[str, Any]:
    """Read a checkpoint of ``kind`` written by :func:`save_checkpoint` (see
    :func:`read_checkpoint` for the errors)."""
    fmt, version, required = _kind(kind)
    return read_checkpoint(
        path, fmt, version, ("config", "state_dict", *required), map_location=map_location
    )


def atomic_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` to a temporary file in the same folder, then ``os.replace`` it onto ``path``.

    A reader never sees a half-written file, and an interrupted save leaves the old one intact.
    A full disk raises ``OSError`` (``ENOSPC``/``EFBIG``) with the old file intact and no
    temporary file left; temporary files that a killed writer left beside ``path`` are removed
    by the next save.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        blob = io.BytesIO()  # serialised first: a full disk then fails as a plain OSError
        torch.save(obj, blob)
        with os.fdopen(fd, "wb") as f:
            f.write(blob.getbuffer())
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would make checkpoints private
        os.replace(tmp, path)
        for stale in path.parent.glob(f".{path.name}.*.tmp"):  # left by a killed writer
            with contextlib.suppress(FileNotFoundError):
                stale.unlink()
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _first_line(err: BaseException, limit: int = 160) -> str:
    text = (str(err).strip().splitlines() or [""])[0]
    return text if len(text) <= limit else text[: limit - 3] + "..."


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
        raise FileNotFoundError(
            f"no checkpoint file at {str(path)!r} (accepted: a file written by "
            "train/pretrain.py or train/distill.py)"
        )
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means a bad file
        raise ValueError(
            f"{str(path)!r} is not a readable torch checkpoint (corrupt or truncated?): "
            f"{type(err).__name__}: {_first_line(err)}"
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
