"""Phase ``latency``: per-step policy latency of the settings, interleaved in one process.

:func:`measure_latency` runs every setting, after a warm-up round, with the settings
interleaved (round-robin, the order rotated each round), and reports the mean and p90 per
step; the speed-up is the ratio of mean step times to dense's. The episodes run through the
rollout recorder (:func:`ac2vla_rl.viz.record.record_episode`, which sits above
:mod:`ac2vla_rl.eval`: it is imported when a measurement runs). :func:`machine_info` says
which machine measured.
"""

from __future__ import annotations

import math
import os
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from ac2vla_rl.eval.suite.runner import NotStored, _atomic_json, _read_json
from ac2vla_rl.eval.suite.settings import Setting
from ac2vla_rl.eval.timing import TimedPolicy
from ac2vla_rl.keys import POLICY_MS

__all__ = ["latency_machines", "machine_info", "measure_latency"]


def measure_latency(
    settings: Sequence[Setting],
    tasks: Sequence[str],
    *,
    teacher: str | os.PathLike,
    rounds: int = 3,
    steps: int = 50,
    seed: int = 10_000,
    threads: int = 1,
    compile: bool = False,
    out: str | os.PathLike | None = None,
    progress: bool = True,
    stored_only: bool = False,
) -> dict[str, dict[str, Any]]:
    """Per-step policy latency of each setting in closed loop, in this process: for each task,
    ``rounds`` rounds of one ``steps``-step episode per setting (seed ``seed + round``), the
    settings interleaved and their order rotated each round; round 0 is a warm-up and is not
    counted (with ``compile``, the policies run compiled and the warm-up round builds their
    graphs). With ``out``, each task's result is stored as ``out/latency/<task>.json`` and
    reused when its spec matches (with ``stored_only``, :class:`NotStored` is raised instead of
    measuring).

    Returns:
        setting name -> ``{"mean_ms", "p90_ms", "steps", "per_task": {task: {"mean_ms",
        "p90_ms", "steps"}}}``.
    """
    torch.set_num_threads(threads)
    teacher = str(teacher)
    per_task: dict[str, dict[str, list[float]]] = {}
    for task in tasks:
        spec = {
            "settings": [s.spec(teacher) for s in settings],
            "rounds": rounds,
            "steps": steps,
            "seed": seed,
            "threads": threads,
            "compile": compile,
        }
        path = None if out is None else Path(out) / "latency" / f"{task}.json"
        old = None if path is None else _read_json(path)
        if old is not None and old.get("spec") == spec:
            per_task[task] = old["ms"]
            continue
        if stored_only:
            raise NotStored(f"the latency of {task} is not stored under {out}")
        ms = _measure_task(task, settings, teacher, rounds, steps, seed, compile, progress)
        per_task[task] = ms
        if path is not None:
            _atomic_json({"spec": spec, "ms": ms, "machine": machine_info()}, path)
    return {
        s.name: {
            **_step_stats([x for t in tasks for x in per_task[t][s.name]]),
            "per_task": {t: _step_stats(per_task[t][s.name]) for t in tasks},
        }
        for s in settings
    }


def latency_machines(out: str | os.PathLike, tasks: Sequence[str]) -> dict[str, list[dict]]:
    """The machines that measured the stored latency of each group: ``"methods"`` (the router
    methods and baselines, ``out/latency``) and ``"chunk-stride"`` (``out/frontier/latency``),
    each a list of the distinct :func:`machine_info` records of its tasks' files (empty when
    nothing is stored). Speed-ups are ratios within a group, so each holds on its machine."""
    out = Path(out)
    groups = {"methods": out / "latency", "chunk-stride": out / "frontier" / "latency"}
    found: dict[str, list[dict]] = {}
    for group, folder in groups.items():
        seen: list[dict] = []
        for task in tasks:
            data = _read_json(folder / f"{task}.json")
            m = None if data is None else data.get("machine")
            if m is not None and m not in seen:
                seen.append(m)
        found[group] = seen
    return found


def _measure_task(
    task: str,
    settings: Sequence[Setting],
    teacher: str,
    rounds: int,
    steps: int,
    seed: int,
    compile: bool,
    progress: bool,
) -> dict[str, list[float]]:
    """One task's interleaved rounds: setting name -> the policy's ms per step, the warm-up
    round left out."""
    from ac2vla_rl.viz.record import make_record_env, record_episode

    policies = {s.name: TimedPolicy(s.build(teacher, compile=compile)) for s in settings}
    # one env per kind of cache state (an episode starts with a reset, which empties it)
    shared: dict[tuple, Any] = {}
    envs = {}
    for n, p in policies.items():
        kind = (p.needs_cache, getattr(getattr(p.policy, "model", None), "cache_slots", None))
        if kind not in shared:
            shared[kind] = make_record_env(task, p, max_steps=steps)
        envs[n] = shared[kind]
    ms: dict[str, list[float]] = {n: [] for n in policies}
    names = list(policies)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=rounds * len(names), desc=f"latency {task}")
    try:
        for r in range(rounds):
            shift = r % len(names)
            for name in names[shift:] + names[:shift]:
                res = record_episode(envs[name], policies[name], None, seed=seed + r, keep=True)
                if r > 0:
                    ms[name] += res["rollout"][POLICY_MS].reshape(-1).tolist()
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        for env in shared.values():
            env.close()
    return ms


def _step_stats(values: list[float]) -> dict[str, Any]:
    """Mean and p90 of per-step times, and their number."""
    v = sorted(values)
    p90 = v[min(len(v) - 1, math.ceil(0.9 * len(v)) - 1)] if v else float("nan")
    return {"mean_ms": sum(v) / len(v) if v else float("nan"), "p90_ms": p90, "steps": len(v)}


def machine_info() -> dict[str, Any]:
    """The machine the figures came from."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
    }
