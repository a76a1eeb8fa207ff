"""Reading stored TensorDicts without executing code.

Every file this project reads back holds tensors, plain numbers and strings only, so no loading
path needs ``pickle``, which can run arbitrary code. Checkpoints go through
``torch.load(weights_only=True)`` (:mod:`ac2vla_rl.models.checkpoint`); memmapped TensorDict
folders (demo stores, the distillation trainer's stored rounds, stored rollouts for the viewer)
and ``torch.save``'d TensorDict files go through the two functions here:

- :func:`load_tensordict_folder`: ``TensorDict.load_memmap(..., allow_pickle=False)``. TensorDict
  pickles non-tensor values it cannot write as JSON into an ``other.pickle`` file; such a folder
  is refused, since nothing the project writes has one.
- :func:`load_tensordict_file`: ``torch.load(weights_only=True)``, which rebuilds TensorDicts
  from an allowlist of TensorDict's own classes and nothing else.

Both raise ``ValueError`` naming the path and the problem.

Examples:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> from ac2vla_rl.safe_load import load_tensordict_file, load_tensordict_folder
    >>> folder = tempfile.mkdtemp()
    >>> _ = TensorDict({"x": torch.arange(3)}, [3]).memmap(folder)
    >>> load_tensordict_folder(folder)["x"].tolist()
    [0, 1, 2]
    >>> path = folder + "/td.pt"
    >>> torch.save(TensorDict({"y": torch.ones(2)}, [2]), path)
    >>> load_tensordict_file(path)["y"].tolist()
    [1.0, 1.0]
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["PICKLE_FILE", "load_tensordict_file", "load_tensordict_folder"]

#: the file TensorDict's ``memmap`` pickles non-JSON non-tensor values into
PICKLE_FILE = "other.pickle"


def _pickle_files(folder: Path) -> list[Path]:
    return sorted(folder.rglob(PICKLE_FILE))


def load_tensordict_folder(
    folder: str | os.PathLike, *, mode: str | None = None, what: str = "stored TensorDict"
) -> TensorDictBase:
    """Open a memmapped TensorDict folder (``td.memmap(folder)``) without unpickling anything.

    Args:
        folder: the folder ``td.memmap`` wrote (it holds a ``meta.json``).
        mode: passed to ``TensorDict.load_memmap`` (``"r"``: copy-on-write, read-only files).
        what: what the folder is, for the error message (e.g. ``"demo store"``).

    Raises:
        ValueError: the folder holds pickled data (an ``other.pickle`` anywhere inside, which
            ``allow_pickle=False`` would also refuse, as a ``RuntimeError``).
    """
    folder = Path(folder)
    pickled = _pickle_files(folder)
    if pickled:
        raise ValueError(
            f"the {what} in {str(folder)!r} holds pickled data ({str(pickled[0])!r}); refused, "
            "since unpickling can execute code. This project stores tensors, numbers and "
            "strings only: rewrite the folder from its tensors, or delete it"
        )
    return TensorDict.load_memmap(folder, mode=mode, allow_pickle=False)


def load_tensordict_file(
    path: str | os.PathLike, *, what: str = "TensorDict file"
) -> TensorDictBase:
    """Read a ``torch.save``'d TensorDict with ``torch.load(weights_only=True)``.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: the file is not a torch file, holds objects outside TensorDict's allowlist
            (a pickle payload among them), or is not a TensorDict.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no {what} at {str(path)!r}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means a refused file
        raise ValueError(
            f"{str(path)!r} is not a readable {what}: torch.load(weights_only=True) refused it "
            f"(corrupt, truncated, or objects other than tensors and TensorDicts): "
            f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"
        ) from err
    if not isinstance(data, TensorDictBase):
        raise ValueError(f"{str(path)!r} holds a {type(data).__name__}, not a TensorDict")
    return data
