"""Disk space: fail with ``OSError(ENOSPC)`` before writing, never with ``SIGBUS`` while writing.

Memory-mapped files (demo storage, the distillation trainer's stored rounds and replay buffer)
are sparse: creating one of any size succeeds on a nearly full disk, and the first write into a
page the disk has no room for kills the process with ``SIGBUS``, leaving no error message. The
two functions here turn that into a plain ``OSError`` raised before anything is written:

- :func:`reserve_space`: allocate the blocks of every ``*.memmap`` file under a folder
  (``posix_fallocate``) right after creating them;
- :func:`check_free_space`: refuse a write of ``nbytes`` into ``folder`` when its disk has less
  free space than that (for writers that create and fill files in one call, such as
  ``TensorDict.memmap``).

Examples:
    >>> import tempfile
    >>> from ac2vla_rl.diskspace import check_free_space
    >>> check_free_space(tempfile.gettempdir(), 1)
    >>> check_free_space(tempfile.gettempdir(), 1 << 60)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    OSError: [Errno 28] no space for ... MiB ...
"""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

__all__ = ["check_free_space", "reserve_space"]


def reserve_space(folder: str | os.PathLike) -> None:
    """Allocate the blocks of every ``*.memmap`` file under ``folder`` now.

    Raises:
        OSError: ``ENOSPC`` (or ``EFBIG``, ``EDQUOT``) naming the file that did not fit.
    """
    for file in Path(folder).rglob("*.memmap"):
        size = file.stat().st_size
        if not size:
            continue
        fd = os.open(file, os.O_RDWR)
        try:
            os.posix_fallocate(fd, 0, size)
        except OSError as err:
            raise OSError(err.errno, err.strerror, str(file)) from err
        finally:
            os.close(fd)


def check_free_space(folder: str | os.PathLike, nbytes: int, *, what: str = "data") -> None:
    """Raise ``OSError(ENOSPC)`` when the disk of ``folder`` (or of its nearest existing parent)
    has fewer than ``nbytes`` bytes free."""
    path = Path(folder)
    while not path.exists() and path != path.parent:
        path = path.parent
    free = shutil.disk_usage(path).free
    if free < nbytes:
        raise OSError(
            errno.ENOSPC,
            f"no space for {nbytes / 2**20:.1f} MiB of {what}: {free / 2**20:.1f} MiB free",
            str(folder),
        )
