"""An append-only log of finished evaluation episodes, so that an interrupted evaluation resumes
where it stopped instead of starting over.

The log is a JSON-lines file. Its first line is a header, ``{"format": 1, "key": {...}}``,
where ``key`` says which evaluation wrote it (task, seeds, image size, policy checkpoint
digests, routing options, ...); each later line is one finished episode,
``{"index": i, "success": bool, "length": int, "stats": {...}}``, appended (one unbuffered
write) and ``fsync``-ed as soon as the episode ends. A process killed at any point leaves at
most a partial last line, which :class:`EpisodeLog` ignores when it reopens the file. A log
whose key differs from the run's (another checkpoint, other options) is from another
evaluation: it is discarded with a warning, and the run starts over (as a rerun of a finished
evaluation does, which overwrites its summary).

Examples:
    >>> import tempfile, pathlib
    >>> from ac2vla_rl.eval.episode_log import EpisodeLog
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "Lift.episodes.jsonl"
    >>> log = EpisodeLog(path, {"task": "Lift", "seed": 0})
    >>> log.add(0, (True, 42, {"flops_per_step": 1e6}))
    >>> log.close()
    >>> EpisodeLog(path, {"task": "Lift", "seed": 0}).done
    {0: (True, 42, {'flops_per_step': 1000000.0})}
    >>> EpisodeLog(path, {"task": "Lift", "seed": 1}).done  # another run's log: discarded
    {}
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["EpisodeLog", "EpisodeResult", "file_digest", "pool_episode_stats"]

log = logging.getLogger(__name__)

#: one episode's result: (success, length, per-episode sums of the route keys)
EpisodeResult = tuple[bool, int, dict[str, float]]


def pool_episode_stats(
    stats: Sequence[Mapping[str, float]],
    lengths: Sequence[int],
    names: Iterable[str] | None = None,
) -> dict[str, float]:
    """Per-step means over episodes of their per-episode sums (an :data:`EpisodeResult`'s
    stats): for each stat, its sums over the episodes that have it divided by those episodes'
    steps (``lengths``; at least 1). What every summary of episodes reports (an evaluation, a
    row of the tables suite, a distillation report pooling its tasks: a group of episodes, its
    sums and steps, pools as one).

    Args:
        stats: each episode's ``{stat: sum over its steps}``.
        lengths: each episode's steps.
        names: the stats to pool, in this order (those no episode has are left out); None:
            every stat an episode has, sorted, but ``perturbed_steps``.

    Returns:
        ``{stat: mean per step}``, then ``"perturbed_episodes"`` (the episodes with a positive
        ``perturbed_steps``: their object was displaced) when an episode has ``perturbed_steps``.

    Examples:
        >>> from ac2vla_rl.eval.episode_log import pool_episode_stats
        >>> stats = [{"flops_per_step": 30.0, "perturbed_steps": 0.0},
        ...          {"flops_per_step": 10.0, "tokens_kept": 8.0, "perturbed_steps": 1.0}]
        >>> pool_episode_stats(stats, [3, 1])
        {'flops_per_step': 10.0, 'tokens_kept': 8.0, 'perturbed_episodes': 1}
        >>> pool_episode_stats(stats, [3, 1], names=["tokens_kept", "layers_run"])
        {'tokens_kept': 8.0, 'perturbed_episodes': 1}
    """
    if names is None:
        names = sorted(set().union(*stats) - {"perturbed_steps"})
    out: dict[str, float] = {}
    for name in names:
        have = [(st[name], n) for st, n in zip(stats, lengths, strict=True) if name in st]
        if have:
            out[name] = sum(v for v, _ in have) / max(sum(n for _, n in have), 1)
    if any("perturbed_steps" in st for st in stats):  # episodes whose object was displaced
        out["perturbed_episodes"] = sum(st.get("perturbed_steps", 0.0) > 0 for st in stats)
    return out


_DIGESTS: dict[tuple[str, float, int], str] = {}


def file_digest(path: str | os.PathLike | None) -> str | None:
    """SHA-256 (16 hex digits) of a file's bytes, memoised on its path, mtime and size
    (``None`` for ``None``): what identifies a checkpoint in a resume key (an evaluation's
    episode log, a stored block of the tables suite), so that a retrained checkpoint at the
    same path does not resume an old run.

    Examples:
        >>> import tempfile
        >>> from ac2vla_rl.eval.episode_log import file_digest
        >>> with tempfile.NamedTemporaryFile() as f:
        ...     _ = f.write(b"abc"); f.flush()
        ...     file_digest(f.name)
        'ba7816bf8f01cfea'
    """
    if path is None:
        return None
    p = Path(path)
    st = p.stat()
    key = (str(p.resolve()), st.st_mtime, st.st_size)
    if key not in _DIGESTS:
        _DIGESTS[key] = hashlib.sha256(p.read_bytes()).hexdigest()[:16]
    return _DIGESTS[key]


class EpisodeLog:
    """The finished episodes of one evaluation, kept in ``path`` (JSON lines) as they end.

    Args:
        path: the log file; it is created with the first :meth:`add`.
        key: what identifies the evaluation (JSON-serialisable; other values count by their
            ``repr``). An existing log with the same key is resumed; one with another key, or
            one that cannot be read, is discarded with a warning.

    Attributes:
        done: ``{episode index: (success, length, stats)}`` read back from the log.
    """

    FORMAT = 1

    def __init__(self, path: str | os.PathLike, key: Mapping[str, Any]):
        self.path = Path(path)
        self.key = json.loads(json.dumps(dict(key), sort_keys=True, default=repr))  # as read back
        self.done: dict[int, EpisodeResult] = {}
        self._fd: int | None = None
        if self.path.exists():
            self._read()

    def _read(self) -> None:
        lines = self.path.read_text(errors="replace").split("\n")
        try:
            header = json.loads(lines[0])
            if not isinstance(header, dict):
                raise ValueError("not a header")
        except ValueError:  # killed while writing the header, or not an episode log
            log.warning("%s has no readable header; starting over", self.path)
            self.path.unlink()
            return
        old = header.get("key")
        if header.get("format") != self.FORMAT or old != self.key:
            old = old if isinstance(old, dict) else {}
            differs = sorted(k for k in set(self.key) | set(old) if old.get(k) != self.key.get(k))
            log.warning(
                "%s is the episode log of another evaluation (differs in: %s); starting over",
                self.path,
                ", ".join(differs) or "format",
            )
            self.path.unlink()
            return
        for line in lines[1:]:
            try:
                rec = json.loads(line)
                self.done[int(rec["index"])] = (
                    bool(rec["success"]),
                    int(rec["length"]),
                    {str(k): float(v) for k, v in rec["stats"].items()},
                )
            except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError):
                continue  # the partial last line of a killed writer (or an empty one)
        self._rewrite()  # drop a partial last line, so the next append starts a line

    def _rewrite(self) -> None:
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        with open(tmp, "w") as f:
            f.write(self._header())
            for i in sorted(self.done):
                f.write(self._line(i, self.done[i]))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)

    def _header(self) -> str:
        return json.dumps({"format": self.FORMAT, "key": self.key}, sort_keys=True) + "\n"

    @staticmethod
    def _line(index: int, result: EpisodeResult) -> str:
        success, length, stats = result
        rec = {"index": index, "success": bool(success), "length": int(length), "stats": stats}
        return json.dumps(rec, sort_keys=True) + "\n"

    def add(self, index: int, result: EpisodeResult) -> None:
        """Record episode ``index``'s result, durably (one unbuffered append, ``fsync``-ed). On
        a full disk this raises ``OSError`` and the episodes logged before stay readable."""
        if self._fd is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fresh = not self.path.exists()
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            if fresh:
                self._write(self._header())
        self._write(self._line(index, result))
        os.fsync(self._fd)
        self.done[index] = result

    def _write(self, text: str) -> None:
        data = text.encode()
        while data:  # a short write is followed by the error that cut it
            data = data[os.write(self._fd, data) :]

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def remove(self) -> None:
        """Delete the log (the evaluation finished and wrote its summary)."""
        self.close()
        self.path.unlink(missing_ok=True)
