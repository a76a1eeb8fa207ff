"""Scripted-expert demonstrations: collection, a crash-safe store, and loading for training.

A demonstration store is a folder:

- ``demos.json``: the metadata, the source of truth (format version, frame keys with shapes and
  dtypes, committed frame count, one record per episode, per-task counts and failures). It is
  rewritten atomically (temporary file, ``fsync``, :func:`os.replace`) after every episode.
- ``storage/`` (or ``storage-<n>/`` after the capacity grew): the frames, memory-mapped, in the
  layout a :class:`~torchrl.data.LazyMemmapStorage` dumps (read through a
  :class:`~torchrl.data.TensorStorage`), one row per environment step:

  ========================  ===========================  ======================================
  key                       dtype, shape                 meaning
  ========================  ===========================  ======================================
  ``pixels``                uint8 ``[3, H, W]``          camera image (when collected)
  ``proprio``               float32 ``[9]``              see :class:`~ac2vla_rl.envs.RobosuiteEnv`
  ``action``                float32 ``[7]``              the expert's action
  ``task_id``               int64 ``[1]``                the task
  ``expert_phase``          int64 ``[1]``                :class:`~ac2vla_rl.envs.experts.Phase`
  ``episode``               int64 ``[]``                 episode index in the store (traj key)
  ``step``                  int64 ``[]``                 step index in the episode
  ``("next", "reward")``    float32 ``[1]``              robosuite's reward
  ``("next", "success")``   bool ``[1]``                 the step reached the task's goal
  ``("next", "done")``      bool ``[1]``                 last step of the episode
  ``("next", "terminated")``bool ``[1]``                 ended by success
  ``("next", "truncated")`` bool ``[1]``                 ended by the horizon (never, see below)
  ========================  ===========================  ======================================

Only successful episodes are stored: failed ones are counted in the metadata and dropped.
Episodes are written whole; frames past the committed count (an episode in flight when the
process died) are discarded when the store is reopened.

Examples:
    >>> import tempfile
    >>> from ac2vla_rl.demos import collect_demos, load_demos
    >>> out = tempfile.mkdtemp()
    >>> summary = collect_demos(out, tasks=["Lift"], episodes_per_task=2, image_size=32,
    ...     progress=False)
    >>> summary["tasks"]["Lift"]["episodes"]
    2
    >>> rb = load_demos(out, batch_size=8, slice_len=4)
    >>> rb.sample()["pixels"].shape
    torch.Size([8, 3, 32, 32])
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import itertools
import json
import logging
import math
import os
import re
import shutil
import time
from collections.abc import Callable, Iterable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer, SliceSampler, TensorStorage
from torchrl.data.replay_buffers.writers import ImmutableDatasetWriter

from ac2vla_rl.diskspace import reserve_space
from ac2vla_rl.envs.tasks import get_task, task_names
from ac2vla_rl.safe_load import load_tensordict_folder

__all__ = [
    "FORMAT_VERSION",
    "FRAME_KEYS",
    "METADATA_FILE",
    "OPTIONAL_FRAME_KEYS",
    "DemoStore",
    "collect_demos",
    "load_demos",
    "read_metadata",
]

logger = logging.getLogger(__name__)

#: Version of the store layout; :func:`load_demos` refuses other versions.
FORMAT_VERSION = 1
#: Name of the metadata file in a store folder.
METADATA_FILE = "demos.json"
#: Keys of every stored frame (``pixels`` too when collected with images).
FRAME_KEYS: tuple = (
    "proprio",
    "action",
    "task_id",
    "expert_phase",
    "episode",
    "step",
    ("next", "reward"),
    ("next", "success"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
)
#: Keys stored when the collected episodes carry them, for every episode of the store (the
#: first episode decides): ``("next", "perturbed")``, the env's displacement flag (collections
#: with ``--perturb``; behaviour cloning reads it, :func:`ac2vla_rl.bc.foreshadowing`).
OPTIONAL_FRAME_KEYS: tuple = (("next", "perturbed"),)
_FORMAT_NAME = "ac2vla_rl.demos"
_CHUNK = 2048  # frames copied at a time when the storage grows


def _key_name(key: str | tuple) -> str:
    return ".".join(key) if isinstance(key, tuple) else key


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system lets a folder be fsync'ed
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _write_json_atomic(path: Path, data: dict) -> None:
    """Write ``data`` to ``path`` so that a crash leaves either the old or the new file."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _storage_over(rows: TensorDictBase, length: int) -> TensorStorage:
    """A :class:`~torchrl.data.TensorStorage` over every row of a storage folder (``rows``,
    memory-mapped) that holds its first ``length`` rows: what it reads, samples and dumps.

    TorchRL has no length setter: ``load_state_dict`` restores ``initialized`` and the length,
    and its empty ``_storage`` entry copies no tensor (the rows stay memory-mapped).
    """
    storage = TensorStorage(rows)
    storage.load_state_dict({"_storage": {}, "initialized": True, "_len": int(length)})
    return storage


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The metadata (``demos.json``) of a demonstration store, checked for the format version.

    Raises:
        FileNotFoundError: ``path`` is not a folder or holds no ``demos.json``.
        ValueError: the file is not a demonstration store's metadata, or has another format
            version.

    Examples:
        >>> import tempfile
        >>> from ac2vla_rl.demos import read_metadata
        >>> read_metadata(tempfile.mkdtemp())
        Traceback (most recent call last):
        ...
        FileNotFoundError: ...
    """
    root = Path(path)
    if not root.is_dir():
        raise FileNotFoundError(
            f"no demonstration store at {str(root)!r}: expected a folder written by "
            f"train/collect.py holding {METADATA_FILE}"
        )
    file = root / METADATA_FILE
    if not file.is_file():
        raise FileNotFoundError(
            f"{str(root)!r} holds no {METADATA_FILE}: expected a demonstration store written by "
            "train/collect.py (an interrupted first run may have committed no episode yet)"
        )
    try:
        meta = json.loads(file.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{file} is not valid JSON: {err}") from err
    if not isinstance(meta, dict) or meta.get("format") != _FORMAT_NAME:
        raise ValueError(
            f"{file} is not a demonstration store's metadata (format {_FORMAT_NAME!r})"
        )
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{file} has format_version {meta.get('format_version')!r}; this version of "
            f"ac2vla_rl reads format_version {FORMAT_VERSION} (re-collect the demonstrations)"
        )
    return meta


class DemoStore:
    """An append-only, crash-safe store of whole demonstration episodes.

    Opening an existing store reloads it (and discards frames of an episode that was being
    written when a previous process died); opening a folder without ``demos.json`` starts an
    empty one. Each :meth:`append` writes an episode's frames to the memory-mapped storage,
    then commits the metadata atomically: a crash loses at most the episode being written.

    Args:
        path: the store folder (created if missing).
        pixels_shape: shape of the ``pixels`` frames (``(3, H, W)``), ``None`` to store none.
            An existing store must match.
        readonly: open an existing store for reading only.

    Raises:
        FileNotFoundError: ``readonly`` and no store at ``path``.
        ValueError: an existing store with another format version or ``pixels_shape``.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from ac2vla_rl.demos import DemoStore
        >>> store = DemoStore(tempfile.mkdtemp(), pixels_shape=None)
        >>> T = 3
        >>> episode = TensorDict({
        ...     "proprio": torch.zeros(T, 9), "action": torch.zeros(T, 7),
        ...     "task_id": torch.zeros(T, 1, dtype=torch.int64),
        ...     "expert_phase": torch.zeros(T, 1, dtype=torch.int64),
        ...     ("next", "reward"): torch.zeros(T, 1),
        ...     ("next", "success"): torch.tensor([[False], [False], [True]]),
        ...     ("next", "done"): torch.tensor([[False], [False], [True]]),
        ...     ("next", "terminated"): torch.tensor([[False], [False], [True]]),
        ...     ("next", "truncated"): torch.zeros(T, 1, dtype=torch.bool)}, [T])
        >>> store.append(episode, task="Lift", capacity_hint=100)
        0
        >>> store.frames, store.task_counts()["Lift"]["episodes"]
        (3, 1)
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        pixels_shape: Sequence[int] | None = None,
        readonly: bool = False,
    ):
        self.path = Path(path)
        self.readonly = bool(readonly)
        self.discarded_frames = 0
        self._rows: TensorDictBase | None = None
        self._storage: TensorStorage | None = None
        if (self.path / METADATA_FILE).is_file() or readonly:
            self.meta = read_metadata(self.path)
            stored = self.meta["pixels_shape"]
            if not readonly and (None if stored is None else list(stored)) != (
                None if pixels_shape is None else list(pixels_shape)
            ):
                raise ValueError(
                    f"the store at {str(self.path)!r} holds pixels of shape {stored}; this run "
                    f"would write {None if pixels_shape is None else list(pixels_shape)} "
                    "(use the same --image-size, or another output folder)"
                )
            self._open_storage()
        else:
            if readonly:  # pragma: no cover - read_metadata raised already
                raise FileNotFoundError(self.path)
            self.path.mkdir(parents=True, exist_ok=True)
            foreign = sorted(
                c.name
                for c in self.path.iterdir()
                if not c.name.startswith("storage")
                and c.name not in (METADATA_FILE + ".tmp", "summary.json")
            )
            if foreign:
                raise ValueError(
                    f"{str(self.path)!r} holds no {METADATA_FILE} but is not empty ({foreign[:5]}):"
                    " refusing to start a demonstration store in it; pick a new or empty folder"
                )
            self._remove_stray_storages(keep=None)  # leftovers of a crash before a first commit
            self.meta = {
                "format": _FORMAT_NAME,
                "format_version": FORMAT_VERSION,
                "pixels_shape": None if pixels_shape is None else [int(s) for s in pixels_shape],
                "keys": {},
                "storage_dir": None,
                "capacity": 0,
                "frames": 0,
                "episodes": [],
                "tasks": {},
                "runs": [],
            }

    # -- state ------------------------------------------------------------------------------
    @property
    def frames(self) -> int:
        """Committed frames."""
        return int(self.meta["frames"])

    @property
    def num_episodes(self) -> int:
        """Committed episodes."""
        return len(self.meta["episodes"])

    @property
    def frame_keys(self) -> list:
        """The keys of a stored frame (:data:`OPTIONAL_FRAME_KEYS` too where the store has them)."""
        keys = (["pixels"] if self.meta["pixels_shape"] is not None else []) + list(FRAME_KEYS)
        return keys + [k for k in OPTIONAL_FRAME_KEYS if _key_name(k) in self.meta["keys"]]

    def _keys_for(self, episode: TensorDictBase) -> list:
        """The keys to store of ``episode``: :attr:`frame_keys`, and in an empty store also the
        :data:`OPTIONAL_FRAME_KEYS` the first episode has."""
        keys = self.frame_keys
        if self._storage is None:
            present = episode.keys(include_nested=True)
            keys = keys + [k for k in OPTIONAL_FRAME_KEYS if k in present and k not in keys]
        return keys

    def task_counts(self) -> dict[str, dict[str, int]]:
        """Per task: committed ``episodes`` and ``frames``, expert ``attempts`` and ``failures``."""
        return {name: dict(counts) for name, counts in self.meta["tasks"].items()}

    def _task_entry(self, task: str) -> dict[str, int]:
        return self.meta["tasks"].setdefault(
            task, {"episodes": 0, "frames": 0, "attempts": 0, "failures": 0}
        )

    @property
    def storage(self) -> TensorStorage | None:
        """The committed frames: a :class:`~torchrl.data.TensorStorage` over :attr:`rows` whose
        length is :attr:`frames` (``None`` while empty)."""
        return self._storage

    @property
    def rows(self) -> TensorDictBase | None:
        """Every row of the storage folder, committed or not: a memory-mapped ``TensorDict`` of
        ``capacity`` rows (``None`` while empty). Rows past :attr:`frames` have ``episode == -1``
        (in a read-only store, until a writable open discards a partial episode)."""
        return self._rows

    # -- storage files ----------------------------------------------------------------------
    def _storage_path(self, name: str) -> Path:
        return self.path / name

    def _remove_stray_storages(self, keep: str | None) -> None:
        """Delete storage folders the metadata does not point to (left by a crash)."""
        for child in self.path.iterdir():
            if child.is_dir() and child.name.startswith("storage") and child.name != keep:
                shutil.rmtree(child, ignore_errors=True)
        with contextlib.suppress(FileNotFoundError):
            (self.path / (METADATA_FILE + ".tmp")).unlink()

    def _open_storage(self) -> None:
        name = self.meta["storage_dir"]
        if not self.readonly:
            self._remove_stray_storages(keep=name)
        if name is None:
            return
        folder = self._storage_path(name)
        if not folder.is_dir():
            raise ValueError(
                f"{METADATA_FILE} in {str(self.path)!r} names the storage folder {name!r}, "
                "which is missing"
            )
        # read-only: copy-on-write mappings, which work on read-only files and never carry a
        # stray write to the disk
        rows = load_tensordict_folder(
            folder, mode="r" if self.readonly else None, what="demo storage"
        )
        missing = [_key_name(k) for k in self.frame_keys if k not in rows.keys(include_nested=True)]
        if missing:
            raise ValueError(
                f"the storage in {str(folder)!r} lacks the keys {missing} its metadata lists"
            )
        # The committed count is the metadata's, not torchrl's checkpoint's; anything written
        # past it is an episode that was in flight when a previous process died.
        frames = self.frames
        partial_frames = int((rows["episode"][frames:] >= 0).sum())
        if partial_frames:
            self.discarded_frames = partial_frames
            logger.warning(
                "discarding %d frames of an uncommitted episode in %s", partial_frames, folder
            )
            if not self.readonly:
                rows["episode"][frames:] = -1
        self._rows, self._storage = rows, _storage_over(rows, frames)

    def _new_storage(self, capacity: int, example: TensorDictBase) -> tuple[str, TensorDictBase]:
        """A new storage folder of ``capacity`` rows laid out like ``example``'s frames: its name
        and its rows, every one marked unwritten (``episode == -1``)."""
        index = 0
        while self._storage_path("storage" if index == 0 else f"storage-{index}").exists():
            index += 1
        name = "storage" if index == 0 else f"storage-{index}"
        # every key laid out for `capacity` frames, as a LazyMemmapStorage allocates itself
        try:
            rows = (
                example[0]
                .clone()
                .expand(capacity)
                .memmap_like(prefix=self._storage_path(name), existsok=False)
            )
            reserve_space(self._storage_path(name))
        except RuntimeError as err:  # tensordict reports a full disk as a RuntimeError
            shutil.rmtree(self._storage_path(name), ignore_errors=True)
            found = re.search(r"\((\d+)\)\s*$", str(err))
            code = int(found.group(1)) if found else errno.ENOSPC
            if code not in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT):
                raise
            raise OSError(
                code,
                f"no space for a demo storage of {capacity} frames: {err}",
                str(self._storage_path(name)),
            ) from err
        except OSError:
            shutil.rmtree(self._storage_path(name), ignore_errors=True)
            raise
        rows["episode"].fill_(-1)  # marks unwritten rows (partial-tail detection)
        return name, rows

    def _ensure_capacity(
        self, needed: int, example: TensorDictBase, keys: Sequence | None = None
    ) -> None:
        if self._storage is not None and needed <= self.meta["capacity"]:
            return
        capacity = max(int(needed), 2 * int(self.meta["capacity"]))
        name, rows = self._new_storage(capacity, example)
        storage = _storage_over(rows, 0)
        old = self._storage
        for start in range(0, self.frames, _CHUNK):
            stop = min(start + _CHUNK, self.frames)
            storage.set(torch.arange(start, stop), old.get(torch.arange(start, stop)))
        storage.dumps(self._storage_path(name))
        previous = self.meta["storage_dir"]
        self.meta.update(storage_dir=name, capacity=capacity)
        self.meta["keys"] = {
            _key_name(k): {"shape": list(example[0][k].shape), "dtype": str(example[k].dtype)}
            for k in (self.frame_keys if keys is None else keys)
        }
        _write_json_atomic(self.path / METADATA_FILE, self.meta)
        self._rows, self._storage = rows, storage
        if previous is not None:
            shutil.rmtree(self._storage_path(previous), ignore_errors=True)

    # -- writing ----------------------------------------------------------------------------
    def _check_writable(self) -> None:
        if self.readonly:
            raise RuntimeError(f"the store at {str(self.path)!r} was opened read-only")

    def append(
        self,
        episode: TensorDictBase,
        *,
        task: str,
        capacity_hint: int = 0,
        info: dict[str, Any] | None = None,
    ) -> int:
        """Store one whole episode (a ``[T]`` tensordict with :data:`FRAME_KEYS`); commit.

        ``episode`` and ``step`` are filled in here. ``capacity_hint`` is the number of frames
        the storage should have room for (it grows when full). Returns the episode index.
        """
        self._check_writable()
        length = int(episode.shape[0])
        if episode.ndim != 1 or length == 0:
            raise ValueError(f"an episode is a non-empty [T] tensordict, got {episode.shape}")
        index = self.num_episodes
        keys = self._keys_for(episode)
        frames = episode.select(*[k for k in keys if k not in ("episode", "step")], strict=False)
        frames = frames.clone(False)
        frames.set("episode", torch.full((length,), index, dtype=torch.int64))
        frames.set("step", torch.arange(length, dtype=torch.int64))
        missing = [_key_name(k) for k in keys if k not in frames.keys(True)]
        if missing:
            raise ValueError(f"the episode lacks the keys {missing}")
        start = self.frames
        self._ensure_capacity(max(start + length, int(capacity_hint)), frames, keys)
        self._storage.set(torch.arange(start, start + length), frames)
        # commit: data first (memmap pages reach the file), then the metadata atomically
        self._storage.dumps(self._storage_path(self.meta["storage_dir"]))
        record = {"episode": index, "task": task, "start": start, "length": length}
        record.update(info or {})
        self.meta["episodes"].append(record)
        self.meta["frames"] = start + length
        entry = self._task_entry(task)
        entry["episodes"] += 1
        entry["frames"] += length
        entry["attempts"] += 1
        _write_json_atomic(self.path / METADATA_FILE, self.meta)
        return index

    def record_failure(self, task: str) -> None:
        """Count a failed (dropped) expert episode of ``task``; commit the count."""
        self._check_writable()
        entry = self._task_entry(task)
        entry["attempts"] += 1
        entry["failures"] += 1
        _write_json_atomic(self.path / METADATA_FILE, self.meta)

    def record_run(self, run: dict[str, Any]) -> None:
        """Append a run summary to the metadata's ``runs``; commit."""
        self._check_writable()
        self.meta["runs"].append(run)
        _write_json_atomic(self.path / METADATA_FILE, self.meta)

    # -- reading ----------------------------------------------------------------------------
    def replay_buffer(
        self,
        *,
        batch_size: int | None = None,
        slice_len: int | None = None,
        num_slices: int | None = None,
        strict_length: bool = False,
        **kwargs: Any,
    ) -> ReplayBuffer:
        """A read-only :class:`~torchrl.data.ReplayBuffer` over the committed frames.

        Its :class:`~torchrl.data.SliceSampler` draws sub-trajectories of ``slice_len`` frames
        (or ``num_slices`` per batch) that never cross an episode boundary (``traj_key`` is
        ``"episode"``); ``strict_length=False`` lets episodes shorter than ``slice_len`` give
        shorter slices. ``kwargs`` go to the ``ReplayBuffer``.
        """
        if self._storage is None or self.frames == 0:
            raise ValueError(f"the store at {str(self.path)!r} holds no episode yet")
        if (slice_len is None) == (num_slices is None):
            slice_len = 1 if num_slices is None else None
        sampler = SliceSampler(
            slice_len=slice_len,
            num_slices=num_slices,
            traj_key="episode",
            strict_length=strict_length,
            truncated_key=None,
            cache_values=True,
        )
        return ReplayBuffer(
            storage=self._storage,
            sampler=sampler,
            writer=ImmutableDatasetWriter(),
            batch_size=batch_size,
            **kwargs,
        )


def load_demos(
    path: str | os.PathLike,
    *,
    batch_size: int | None = None,
    slice_len: int | None = None,
    num_slices: int | None = None,
    strict_length: bool = False,
    required_keys: Iterable[str | tuple] = ("pixels",),
    **kwargs: Any,
) -> ReplayBuffer:
    """Open a demonstration store for training: a read-only, slice-sampling replay buffer.

    Args:
        path: the store folder (``--out`` of ``train/collect.py``).
        batch_size: frames per :meth:`~torchrl.data.ReplayBuffer.sample`.
        slice_len: frames per sub-trajectory (``batch_size`` must be a multiple of it).
        num_slices: or, sub-trajectories per batch.
        strict_length: drop episodes shorter than ``slice_len`` instead of sampling shorter
            slices from them.
        required_keys: frame keys training needs beyond :data:`FRAME_KEYS` (``pixels`` by
            default; pass ``()`` for a store collected without images).
        kwargs: more :class:`~torchrl.data.ReplayBuffer` arguments (``prefetch``, ...).

    Raises:
        FileNotFoundError: no folder, or no ``demos.json`` in it.
        ValueError: another format version, a key missing, or no episode stored.

    Examples:
        >>> from ac2vla_rl.demos import load_demos
        >>> load_demos("/nonexistent/folder")
        Traceback (most recent call last):
        ...
        FileNotFoundError: no demonstration store at '/nonexistent/folder': ...
    """
    store = DemoStore(path, readonly=True)
    keys = {_key_name(k) for k in store.frame_keys}
    missing = [_key_name(k) for k in required_keys if _key_name(k) not in keys]
    if missing:
        raise ValueError(
            f"the store at {str(path)!r} has no {missing} (it holds {sorted(keys)}); "
            "collect with images (no --dry-run) or pass required_keys=()"
        )
    rb = store.replay_buffer(
        batch_size=batch_size,
        slice_len=slice_len,
        num_slices=num_slices,
        strict_length=strict_length,
        **kwargs,
    )
    rb.metadata = store.meta  # type: ignore[attr-defined]
    return rb


# ------------------------------------------------------------------------------------------
# collection
# ------------------------------------------------------------------------------------------
def _expert_env(
    task: str, image_size: int, pixels: bool, noise_seed: int, env_kwargs: dict[str, Any]
):
    """Env factory run in each collector worker (module level, so spawn can pickle it)."""
    torch.set_num_threads(1)
    from ac2vla_rl.envs.experts import make_expert_env

    return make_expert_env(
        task, seed=noise_seed, image_size=image_size, pixels=pixels, **env_kwargs
    )


def _run_seed(seed: int, task: str, attempts: int) -> int:
    """Env seed of episode attempt number ``attempts`` of ``task`` (one process), or of a
    multi-worker run starting there: a function of the seed, the task and the attempt count
    alone, so a resumed collection draws the episodes an uninterrupted one would have."""
    digest = hashlib.blake2b(f"{seed}/{task}/{attempts}".encode(), digest_size=4).digest()
    return int.from_bytes(digest, "little") & 0x7FFFFFFF


def _episodes(
    task: str,
    *,
    image_size: int,
    pixels: bool,
    workers: int,
    seed: int,
    noise: float,
    first_attempt: int,
    env_kwargs: dict[str, Any],
) -> Iterable[TensorDictBase]:
    """Complete expert trajectories of ``task`` from a TorchRL collector, one at a time.

    With one worker, attempt ``first_attempt + i`` starts from a reset seeded
    ``_run_seed(seed, task, first_attempt + i)`` (the expert's noise follows from the reset
    state): episode ``k`` of a task is the same whether the collection ran through or was
    killed and resumed. With several workers the envs are seeded once, from ``first_attempt``,
    and then reset themselves, so a resumed run draws fresh episodes.
    """
    from torchrl.collectors import Collector, MultiSyncCollector

    from ac2vla_rl.envs.experts import ScriptedExpert

    env_fn = partial(_expert_env, task, image_size, pixels, seed, env_kwargs)
    policy = ScriptedExpert(task, noise=noise, seed=seed)
    common = dict(
        total_frames=-1,
        trajs_per_batch=1,
        traj_format="cat",
        auto_register_policy_transforms=False,
    )
    if workers == 1:
        # polled a step at a time, so that nothing runs past an episode's end before the next
        # one's seeded reset
        collector = Collector(env_fn, policy, frames_per_batch=1, **common)
    else:
        from torchrl.weight_update import SharedMemWeightSyncScheme

        collector = MultiSyncCollector(
            [env_fn] * workers,
            policy,
            frames_per_batch=32 * workers,
            # the expert has no weights to update; atomic=True is torchrl 0.16's default and
            # silences 0.15's FutureWarning
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            **common,
        )
    try:
        batches = iter(collector)
        for attempt in itertools.count(first_attempt):
            if workers == 1 or attempt == first_attempt:
                collector.set_seed(_run_seed(seed, task, attempt))
                collector.reset()  # the collector reset its env before it was seeded
            yield next(batches).reshape(-1)
    finally:
        collector.shutdown()


def _frames_of(trajectory: TensorDictBase, pixels: bool) -> TensorDictBase:
    keys = [k for k in FRAME_KEYS if k not in ("episode", "step")]
    present = trajectory.keys(include_nested=True)
    keys += [k for k in OPTIONAL_FRAME_KEYS if k in present]
    if pixels:
        keys.append("pixels")
    return trajectory.select(*keys)


def collect_demos(
    out_dir: str | os.PathLike | None,
    *,
    tasks: Sequence[str | int] | None = None,
    episodes_per_task: int = 50,
    image_size: int = 84,
    workers: int = 1,
    seed: int = 0,
    noise: float = 0.5,
    dry_run: bool = False,
    progress: bool = True,
    env_kwargs: dict[str, Any] | None = None,
    on_commit: Callable[[str, int], None] | None = None,
) -> dict[str, Any]:
    """Collect ``episodes_per_task`` successful expert demonstrations per task into a store.

    Runs :class:`~ac2vla_rl.envs.experts.ScriptedExpert` in a TorchRL collector
    (:class:`~torchrl.collectors.Collector`, or a
    :class:`~torchrl.collectors.MultiSyncCollector` of ``workers`` env processes), drops and
    counts failed episodes, and appends successful ones to the :class:`DemoStore` at
    ``out_dir``. Resumable: tasks already holding enough episodes are skipped, the others are
    topped up (with fresh env seeds). Writes ``summary.json`` in ``out_dir``.

    Args:
        out_dir: the store folder (ignored by a dry run).
        tasks: registered task names (or ids); all of them by default.
        episodes_per_task: successful episodes wanted per task (in total, over resumed runs).
        image_size: camera image size in pixels.
        workers: env processes (``1``: the env runs in this process).
        seed: base seed of the env placements and of the expert noise.
        noise: expert noise scale (see :class:`~ac2vla_rl.envs.experts.ScriptedExpert`).
        dry_run: run ``episodes_per_task`` expert episodes per task without images and without
            storing anything; report the expert's success rate.
        progress: show a tqdm progress bar.
        env_kwargs: more :class:`~ac2vla_rl.envs.RobosuiteEnv` arguments (``placement``,
            ``horizon``, ...).
        on_commit: called as ``on_commit(task, episode_index)`` after each committed episode
            (tests use it to simulate interruptions).

    Returns:
        The summary of this run: ``episodes`` and ``frames`` stored (a dry run: run),
        ``env_frames`` simulated (failed episodes too), ``wall_time_s``, ``frames_per_s``
        (simulated frames per second, env start-up included), ``steady_frames_per_s`` (the
        same once every worker delivered its first episode: start-up excluded, slightly
        optimistic for several workers) and, per task in ``tasks``,
        ``episodes``/``frames``/``attempts``/``failures``/``success_rate`` (the store's totals
        over all runs; a dry run's own counts).

    Raises:
        KeyError: an unknown task.
        ValueError: bad counts, or an existing store with another image size.

    Examples:
        >>> from ac2vla_rl.demos import collect_demos
        >>> s = collect_demos(None, tasks=["Door"], episodes_per_task=2, dry_run=True,
        ...     progress=False)
        >>> s["tasks"]["Door"]["success_rate"]
        1.0
    """
    tasks = list(  # registered names (ids accepted), each once, in the given order
        dict.fromkeys(get_task(t).name for t in (task_names() if tasks is None else tasks))
    )
    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if not dry_run and out_dir is None:
        raise ValueError("collect_demos needs an out_dir (or dry_run=True)")
    sink: _DryRun | _Storing
    if dry_run:
        sink = _DryRun(tasks, episodes_per_task)
    else:
        store = DemoStore(out_dir, pixels_shape=(3, image_size, image_size))
        sink = _Storing(store, tasks, episodes_per_task, on_commit=on_commit)
    run = _Run(workers)
    with _progress_bar(progress, total=sum(sink.todo.values())) as bar:
        for task in tasks:
            if sink.todo[task]:
                trajectories = _episodes(
                    task,
                    image_size=image_size,
                    pixels=sink.pixels,
                    workers=workers,
                    seed=seed,
                    noise=noise,
                    first_attempt=sink.counts(task)["attempts"],
                    env_kwargs=dict(env_kwargs or {}),
                )
                _collect_task(task, trajectories, sink, run, bar)
    summary = _summary(
        run,
        {t: sink.counts(t) for t in tasks},
        dry_run=dry_run,
        image_size=image_size if sink.pixels else None,
        seed=seed,
        noise=noise,
    )
    sink.finish(summary)
    return summary


def _no_counts() -> dict[str, int]:
    return {"episodes": 0, "frames": 0, "attempts": 0, "failures": 0}


class _DryRun:
    """Where a dry run's episodes go: counted per task (``episodes`` are the successes), never
    stored; every episode counts toward the task's ``episodes_per_task``."""

    pixels = False

    def __init__(self, tasks: Sequence[str], episodes_per_task: int):
        self.todo = dict.fromkeys(tasks, episodes_per_task)
        self._counts = {t: _no_counts() for t in tasks}

    def counts(self, task: str) -> dict[str, int]:
        return self._counts[task]

    def add(self, task: str, trajectory: TensorDictBase, success: bool) -> bool:
        c = self._counts[task]
        c["attempts"] += 1
        c["frames"] += int(trajectory.shape[0])
        c["episodes" if success else "failures"] += 1
        return True

    def finish(self, summary: dict[str, Any]) -> None:
        pass


class _Storing:
    """Where a collection's episodes go: successful ones appended to ``store`` (and counted
    toward the task's ``episodes_per_task``), failed ones counted in its metadata."""

    pixels = True

    def __init__(
        self,
        store: DemoStore,
        tasks: Sequence[str],
        episodes_per_task: int,
        *,
        on_commit: Callable[[str, int], None] | None = None,
    ):
        if store.discarded_frames:
            logger.warning("discarded %d frames of a partial episode", store.discarded_frames)
        self.store = store
        self.on_commit = on_commit
        # episodes still wanted: tasks already holding enough are skipped, others topped up
        self.todo = {t: max(0, episodes_per_task - self.counts(t)["episodes"]) for t in tasks}

    def counts(self, task: str) -> dict[str, int]:
        """The store's totals for ``task`` over every run."""
        return self.store.task_counts().get(task, _no_counts())

    def add(self, task: str, trajectory: TensorDictBase, success: bool) -> bool:
        if not success:
            self.store.record_failure(task)
            return False
        # room for every episode still wanted at its task's horizon
        hint = self.store.frames + sum(n * get_task(t).horizon for t, n in self.todo.items())
        index = self.store.append(
            _frames_of(trajectory, self.pixels), task=task, capacity_hint=hint
        )
        self.todo[task] -= 1
        if self.on_commit is not None:
            self.on_commit(task, index)
        return True

    def finish(self, summary: dict[str, Any]) -> None:
        """Add the store's totals to ``summary``; record the run and write ``summary.json``."""
        store = self.store
        summary["store"] = {
            "path": str(store.path),
            "episodes": store.num_episodes,
            "frames": store.frames,
            "discarded_frames": store.discarded_frames,
        }
        store.record_run({k: v for k, v in summary.items() if k != "store"})
        _write_json_atomic(store.path / "summary.json", summary)


class _Run:
    """Frame counts and timing of one collection run."""

    def __init__(self, workers: int):
        self.workers = workers
        self.started = time.perf_counter()
        self.env_frames = 0  # simulated, failed episodes too
        self.episodes = self.frames = 0  # kept (stored; a dry run: every episode)
        self.steady_frames, self.steady_time = 0, 0.0
        self._arrivals, self._last_arrival = 0, 0.0

    def new_task(self) -> None:
        """A task's collector starts (its workers pay the env start-up again)."""
        self._arrivals, self._last_arrival = 0, 0.0

    def arrived(self, length: int) -> None:
        """An episode of ``length`` frames arrived. The first one of each worker pays the env
        start-up: steady frames and time count from the arrival of the last of those on."""
        self.env_frames += length
        now = time.perf_counter()
        self._arrivals += 1
        if self._arrivals > self.workers:
            self.steady_frames += length
            self.steady_time += now - self._last_arrival
        self._last_arrival = now

    def kept(self, length: int) -> None:
        self.episodes += 1
        self.frames += length

    def frames_per_s(self) -> float:
        return self.env_frames / (time.perf_counter() - self.started)


def _collect_task(
    task: str,
    trajectories: Iterable[TensorDictBase],
    sink: _DryRun | _Storing,
    run: _Run,
    bar: Any,
) -> None:
    """Hand ``task``'s trajectories to ``sink`` until it kept the episodes it wanted."""
    wanted, kept = sink.todo[task], 0
    run.new_task()
    with contextlib.closing(trajectories):  # shuts the collector down on any exit
        for trajectory in trajectories:
            length = int(trajectory.shape[0])
            success = bool(trajectory["next", "success"].any())
            run.arrived(length)
            counted = sink.add(task, trajectory, success)
            if counted:
                run.kept(length)
                kept += 1
            if bar is not None:
                _show_progress(bar, task, sink.counts(task), run, counted)
            if kept >= wanted:
                break


@contextlib.contextmanager
def _progress_bar(enabled: bool, total: int):
    """A tqdm bar of ``total`` episodes (``None`` when not ``enabled``), closed on any exit."""
    if not enabled:
        yield None
        return
    from tqdm.auto import tqdm

    bar = tqdm(total=total, unit="ep", desc="demos", dynamic_ncols=True)
    try:
        yield bar
    finally:
        bar.close()


def _show_progress(bar: Any, task: str, counts: dict[str, int], run: _Run, counted: bool) -> None:
    rate = counts["attempts"] and (counts["attempts"] - counts["failures"]) / counts["attempts"]
    bar.set_postfix(task=task, ok=f"{rate:.0%}", fps=f"{run.frames_per_s():.0f}")
    bar.update(1 if counted else 0)


def _summary(
    run: _Run,
    per_task: dict[str, dict[str, int]],
    *,
    dry_run: bool,
    image_size: int | None,
    seed: int,
    noise: float,
) -> dict[str, Any]:
    """:func:`collect_demos`'s summary (without the store's totals)."""
    wall = time.perf_counter() - run.started
    return {
        "dry_run": bool(dry_run),
        "episodes": run.episodes,
        "frames": run.frames,
        "env_frames": run.env_frames,
        "wall_time_s": round(wall, 3),
        "frames_per_s": round(run.env_frames / wall, 2) if wall > 0 else math.nan,
        "steady_frames_per_s": round(run.steady_frames / run.steady_time, 2)
        if run.steady_time
        else None,
        "workers": run.workers,
        "image_size": image_size,
        "seed": seed,
        "noise": noise,
        "tasks": {
            t: {
                **c,
                "success_rate": round((c["attempts"] - c["failures"]) / c["attempts"], 4)
                if c["attempts"]
                else None,
            }
            for t, c in per_task.items()
        },
    }
