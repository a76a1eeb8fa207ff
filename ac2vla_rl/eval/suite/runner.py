"""Running the suite's episodes in blocks, and storing them.

Episodes run in blocks (``block`` seeds of one setting and task), by a pool of ``workers``
spawned processes that keep their policies loaded. A block's result is written atomically to
``out/episodes/<setting>/<task>_<first seed>_<n>.json`` with the setting's spec (teacher and
router file hashes, routing options), so a killed run loses at most the blocks in flight, and a
changed setting is run again rather than mixed up with the old one. Blocks are ordered block,
then task, then setting, so the methods and tasks advance together: the progress bar's running
success per method compares like with like, and a run cut off after its first k blocks already
holds a balanced table of ``k * block`` episodes per method and task (``--episodes`` of that
count with ``--phases report`` reports it from the stored blocks).

Examples:
    >>> from ac2vla_rl.eval.suite.runner import block_path
    >>> block_path("out", "fastv-style[keep_ratio=0.2]", "Lift", 10_000, 10).as_posix()
    'out/episodes/fastv-style_keep_ratio=0.2_/Lift_10000_10.json'
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import torch

from ac2vla_rl.eval.success import _run_episodes
from ac2vla_rl.eval.suite.settings import Setting, perturbation_spec

__all__ = ["NotStored", "block_path", "run_settings"]


class NotStored(Exception):
    """Raised by ``stored_only`` calls when a result is not stored yet."""


_WORKER_POLICIES: dict[str, Any] = {}


def _worker_block(
    setting: Setting,
    teacher: str,
    task: str,
    indices: list[int],
    seed: int,
    env_options: dict[str, Any],
    threads: int,
) -> list[tuple[bool, int, dict[str, float]]]:
    """One block of episodes in a worker, its policies kept loaded (a few at a time)."""
    torch.set_num_threads(threads)
    key = json.dumps(asdict(setting), sort_keys=True)
    if key not in _WORKER_POLICIES:
        if len(_WORKER_POLICIES) >= 16:
            _WORKER_POLICIES.pop(next(iter(_WORKER_POLICIES)))
        _WORKER_POLICIES[key] = setting.build(teacher)
    policy = _WORKER_POLICIES[key]
    env_options = dict(env_options, image_size=policy.config.image_size)
    return _run_episodes(policy, task, indices, seed, env_options)


def _atomic_json(obj: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, path)


def _read_json(path: Path) -> Any | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_.=," else "_" for c in name)


class _Progress:
    """One bar over a phase's episodes, its postfix the running success of each setting."""

    def __init__(self, label: str | None, total: int, names: Sequence[str]):
        self.bar = None
        self.done = {n: [0, 0] for n in names}
        if label:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, desc=label)

    def add(self, name: str, successes: Sequence[bool]) -> None:
        self.done[name][0] += sum(bool(s) for s in successes)
        self.done[name][1] += len(successes)
        if self.bar is not None:
            self.bar.update(len(successes))
            self.bar.set_postfix_str(
                " ".join(f"{n} {k}/{m}" for n, (k, m) in self.done.items() if m), refresh=True
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def block_path(out: str | os.PathLike, name: str, task: str, first_seed: int, n: int) -> Path:
    """Where the block of ``n`` episodes of setting ``name`` on ``task`` from seed ``first_seed``
    is stored under ``out``."""
    return Path(out) / "episodes" / _slug(name) / f"{task}_{first_seed}_{n}.json"


#: one block to run: (setting, task, episode indices, its file, its spec)
_Block = tuple[Setting, str, list[int], Path, dict[str, Any]]
#: the blocks' results: (setting name, task, first index) -> stored unit
_Units = dict[tuple[str, str, int], dict[str, Any]]


def _plan_blocks(
    settings: Sequence[Setting],
    tasks: Sequence[str],
    blocks: Sequence[list[int]],
    seed: int,
    teacher: str,
    out: str | os.PathLike,
    env_options: Mapping[str, Any],
    units: _Units,
    reuse: Sequence[Path] = (),
    write_reused: bool = True,
) -> list[_Block]:
    """The blocks to run, in order (block, task, setting); the stored ones with the same spec
    go into ``units`` instead, and so do the same episodes stored under another setting's name
    in a folder of ``reuse`` (written to this setting's file too, with ``write_reused``)."""
    specs = {s.name: s.spec(teacher) for s in settings}
    todo = []
    for b in blocks:
        for task in tasks:
            for s in settings:
                path = block_path(out, s.name, task, seed + b[0], len(b))
                spec = {
                    **specs[s.name],
                    "task": task,
                    "seeds": [seed + i for i in b],
                    **env_options,
                }
                if "perturb" in env_options:  # what the spec names for this task, resolved
                    spec["perturb"] = perturbation_spec(task, env_options["perturb"])
                old = _read_json(path)
                if old is not None and old.get("spec") == spec:
                    units[(s.name, task, b[0])] = old
                elif (same := _same_block(reuse, path, spec)) is not None:
                    units[(s.name, task, b[0])] = same
                    if write_reused:
                        _atomic_json(same, path)
                else:
                    todo.append((s, task, b, path, spec))
    return todo


def _same_block(folders: Sequence[Path], path: Path, spec: Mapping[str, Any]) -> dict | None:
    """A block stored under one of ``folders`` (``<folder>/episodes/<setting>/<file>``) whose
    spec equals ``spec`` but for the setting's name (the same episodes of the same settings: a
    main-table row that a sweep repeats, e.g. ``chunk-stride-8`` and ``sweep-stride=8``), as a
    unit of ``spec`` that names where it came from (``reused_from``); None if there is none."""
    bare = {k: v for k, v in spec.items() if k != "name"}
    for folder in folders:
        for other in sorted(Path(folder).glob(f"episodes/*/{path.name}")):
            unit = _read_json(other)
            if unit is None or "spec" not in unit or "reused_from" in unit:
                continue
            if {k: v for k, v in unit["spec"].items() if k != "name"} == bare:
                return {**unit, "spec": dict(spec), "reused_from": other.as_posix()}
    return None


def _run_blocks(
    todo: Sequence[_Block],
    teacher: str,
    seed: int,
    env_options: dict[str, Any],
    workers: int,
    finish: Callable[..., None],
) -> None:
    """Run the blocks, in this process or in ``workers`` spawned ones (submitted lazily, so they
    finish about in order); ``finish(*block, results)`` as each one ends."""
    if workers == 1:
        for s, task, b, path, spec in todo:
            finish(s, task, b, path, spec, _worker_block(s, teacher, task, b, seed, env_options, 1))
    elif todo:
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
            pending, queue = {}, list(todo)
            while queue or pending:
                while queue and len(pending) < 2 * workers:  # keep the order: submit lazily
                    u = queue.pop(0)
                    args = (u[0], teacher, u[1], u[2], seed, env_options, 1)
                    pending[pool.submit(_worker_block, *args)] = u
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    finish(*pending.pop(fut), fut.result())


def _gather(
    settings: Sequence[Setting],
    tasks: Sequence[str],
    blocks: Sequence[list[int]],
    seed: int,
    units: _Units,
) -> dict[str, dict[str, dict[str, Any]]]:
    """The blocks' units joined per setting and task, episodes in seed order."""
    results: dict[str, dict[str, dict[str, Any]]] = {}
    for s in settings:
        results[s.name] = {}
        for task in tasks:
            parts = [units[(s.name, task, b[0])] for b in blocks]
            results[s.name][task] = {
                "seeds": [seed + i for b in blocks for i in b],
                "success": [x for p in parts for x in p["success"]],
                "lengths": [x for p in parts for x in p["lengths"]],
                "stats": [x for p in parts for x in p["stats"]],
            }
    return results


def run_settings(
    settings: Sequence[Setting],
    tasks: Sequence[str],
    episodes: int,
    seed: int,
    *,
    teacher: str | os.PathLike,
    out: str | os.PathLike,
    block: int = 10,
    workers: int = 1,
    max_steps: int | None = None,
    progress: str | None = None,
    stored_only: bool = False,
    env_kwargs: Mapping[str, Any] | None = None,
    reuse: Sequence[str | os.PathLike] = (),
) -> dict[str, dict[str, dict[str, Any]]]:
    """Every setting on episodes ``seed .. seed + episodes - 1`` of every task (module docstring:
    blocks, resuming, order). With ``stored_only``, nothing runs: :class:`NotStored` is raised
    when a block is not stored. ``env_kwargs`` go to every env (``{"perturb": "default"}``: the
    perturbed suite) and into every block's spec. A block stored under another folder of
    ``reuse`` (another phase's ``out``) with the same spec but the setting's name is not run
    again: the episodes are deterministic under their spec, so its results are this block's
    (copied to this block's file with ``reused_from`` naming the source).

    Returns:
        setting name -> task -> ``{"seeds", "success": [bool], "lengths": [int], "stats":
        [{stat: sum over the episode's steps}]}``, episodes in seed order.
    """
    if episodes < 1 or block < 1 or workers < 1:
        raise ValueError(
            f"episodes, block and workers must be >= 1, got {episodes}, {block}, {workers}"
        )
    names = [s.name for s in settings]
    if len(set(names)) != len(names):
        raise ValueError(f"setting names must be unique, got {names}")
    teacher = str(teacher)
    env_options = {"pixels": True, "max_steps": max_steps, **(env_kwargs or {})}
    blocks = [list(range(b, min(b + block, episodes))) for b in range(0, episodes, block)]
    units: _Units = {}
    todo = _plan_blocks(
        settings,
        tasks,
        blocks,
        seed,
        teacher,
        out,
        env_options,
        units,
        reuse=[Path(r) for r in reuse],
        write_reused=not stored_only,
    )
    if stored_only and todo:
        raise NotStored(f"{len(todo)} blocks of episodes are not stored under {out}")
    bar = _Progress(progress, sum(len(u[2]) for u in todo), names)

    def finish(s, task, b, path, spec, res):
        unit = {
            "spec": spec,
            "success": [r[0] for r in res],
            "lengths": [r[1] for r in res],
            "stats": [r[2] for r in res],
        }
        _atomic_json(unit, path)
        units[(s.name, task, b[0])] = unit
        bar.add(s.name, unit["success"])

    try:
        _run_blocks(todo, teacher, seed, env_options, workers, finish)
    finally:
        bar.close()
    return _gather(settings, tasks, blocks, seed, units)
