"""Closed-loop success rate of a policy on a registered task, with explicit per-episode seeds.

Episodes are gathered by a TorchRL :class:`~torchrl.collectors.Collector` yielding complete
trajectories (one per worker process). Episode ``i`` runs with the env seeded ``seed + i`` (and,
for policies with ``reset_noise``, the policy's noise reseeded ``seed + i``), so every episode
is reproducible on its own: the same ``seed`` gives the same result whatever the number of
``workers``.

With ``json_path`` and ``resume_key`` (what ``train/evaluate.py`` passes), every finished
episode is also appended to an episode log beside the summary
(:class:`~ac2vla_rl.eval.episode_log.EpisodeLog`), so that a rerun of an interrupted
evaluation (a crash, a kill) runs only the episodes that had not finished, and gives the
summary an uninterrupted run gives (wall time and latency aside). The log is removed once the
summary is written.

Examples:
    >>> import torch
    >>> from ac2vla_rl.eval import evaluate_success
    >>> def still(td):
    ...     td["action"] = torch.zeros(7)
    ...     return td
    >>> res = evaluate_success(still, "Lift", episodes=2, seed=0, pixels=False, max_steps=3)
    >>> res["episodes"], res["success_rate"], res["lengths"]
    (2, 0.0, [3, 3])
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from ac2vla_rl.eval.episode_log import EpisodeLog, EpisodeResult, pool_episode_stats
from ac2vla_rl.keys import (
    CACHE_HIT,
    CACHE_REQUEST,
    FLOPS,
    LAYER_MASK,
    POLICY_MS,
    REFERENCE_MS,
    TOKEN_MASK,
)

__all__ = ["episode_log_path", "evaluate_success", "make_eval_env", "wilson_interval"]


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for the default ``z``).

    Examples:
        >>> from ac2vla_rl.eval import wilson_interval
        >>> lo, hi = wilson_interval(5, 10)
        >>> round(lo, 3), round(hi, 3)
        (0.237, 0.763)
        >>> wilson_interval(0, 0)
        (0.0, 1.0)
    """
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def make_eval_env(
    task: str | int,
    *,
    image_size: int = 84,
    pixels: bool = True,
    max_steps: int | None = None,
    **env_kwargs: Any,
) -> EnvBase:
    """``RobosuiteEnv`` with ``StepCounter``, :class:`ActionContextTransform` and ``InitTracker``
    (``step_count``, the action context and ``is_init``: what a routed policy reads and TorchRL
    collectors expect; a dense policy ignores them)."""
    from ac2vla_rl.envs import RobosuiteEnv
    from ac2vla_rl.transforms import ActionContextTransform

    env = RobosuiteEnv(task, image_size=image_size, pixels=pixels, horizon=max_steps, **env_kwargs)
    env = TransformedEnv(env)
    env.append_transform(ActionContextTransform.with_step_counter(env))
    env.append_transform(InitTracker())
    return env


def _route_stats(td: TensorDictBase) -> dict[str, float]:
    """Per-episode sums over steps of the route keys a (dense or routed) policy wrote."""
    stats = {}
    keys = td.keys(include_nested=True)
    if FLOPS in keys:
        stats["flops_per_step"] = float(td[FLOPS].double().sum())
    if CACHE_HIT in keys:
        stats["cache_hit_rate"] = float(td[CACHE_HIT].float().sum())
        stats["cache_request_rate"] = float(td[CACHE_REQUEST].float().sum())
    if TOKEN_MASK in keys:
        stats["tokens_kept"] = float(td[TOKEN_MASK].float().sum())
    if LAYER_MASK in keys:
        stats["layers_run"] = float(td[LAYER_MASK].float().sum())
    if POLICY_MS in keys:
        stats["latency_ms"] = float(td[POLICY_MS].double().sum())
    if REFERENCE_MS in keys:
        stats["reference_latency_ms"] = float(td[REFERENCE_MS].double().sum())
    if ("next", "perturbed") in keys:  # the perturbed suite: steps the object was displaced on
        stats["perturbed_steps"] = float(td["next", "perturbed"].sum())
    return stats


class _ProgressBar:
    """A tqdm bar of episodes with the running success rate (a no-op when off)."""

    def __init__(self, progress: bool | str, total: int):
        self.bar = None
        if progress:
            from tqdm.auto import tqdm

            label = progress if isinstance(progress, str) else "episodes"
            self.bar = tqdm(total=total, desc=label)
        self.done = self.successes = 0

    def add(self, result: EpisodeResult) -> None:
        self.done += 1
        self.successes += bool(result[0])
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(success=f"{self.successes}/{self.done}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _run_episodes(
    policy: Callable[[TensorDictBase], TensorDictBase],
    task: str | int,
    indices: Sequence[int],
    seed: int,
    env_options: dict[str, Any],
    threads: int | None = None,
    on_episode: Callable[[int, EpisodeResult], None] | None = None,
) -> list[EpisodeResult]:
    """Episodes ``seed + i`` for ``i`` in ``indices``, gathered by one TorchRL ``Collector``
    (``on_episode(i, result)`` is called as each one ends).

    The collector yields one complete trajectory per iteration (``trajs_per_batch=1``, polled
    a step at a time so nothing runs past the episode's end); before each one the env is
    reseeded and reset and the policy's noise reseeded, so episode ``i`` depends on
    ``seed + i`` alone.
    """
    from torchrl.collectors import Collector

    if threads is not None:
        torch.set_num_threads(threads)
    env = make_eval_env(task, **env_options)
    if getattr(policy, "needs_cache", False):  # a routed policy reusing cognition features
        env.append_transform(policy.cache_transform())
    collector = Collector(
        env,
        policy,
        frames_per_batch=1,
        trajs_per_batch=1,
        traj_format="cat",
        total_frames=-1,
        track_traj_ids=True,
    )
    out = []
    try:
        batches = iter(collector)
        for i in indices:
            collector.set_seed(seed + i)
            if hasattr(policy, "reset_noise"):
                policy.reset_noise(seed + i)
            collector.reset()  # the episode starts from the state ``seed + i`` gives
            td = next(batches)
            success = bool(td["next", "success"].any())
            out.append((success, int(td.shape[0]), _route_stats(td)))
            if on_episode is not None:
                on_episode(i, out[-1])
    finally:
        collector.shutdown()
        if not env.is_closed:
            env.close()
    return out


def episode_log_path(json_path: str | os.PathLike) -> Path:
    """The episode log an evaluation writing ``json_path`` keeps while it runs
    (``Lift_sighted.json`` -> ``Lift_sighted.episodes.jsonl``)."""
    path = Path(json_path)
    return path.with_name(f"{path.stem}.episodes.jsonl")


def evaluate_success(
    policy: Callable[[TensorDictBase], TensorDictBase],
    task: str | int,
    episodes: int,
    seed: int,
    image_size: int = 84,
    max_steps: int | None = None,
    workers: int = 1,
    json_path: str | os.PathLike | None = None,
    *,
    pixels: bool = True,
    env_kwargs: dict[str, Any] | None = None,
    progress: bool | str = False,
    resume_key: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Run ``episodes`` closed-loop episodes of ``task`` and summarise their success.

    Args:
        policy: a TensorDict policy (``DenseVLAPolicy``, any ``TensorDictModule`` or a function
            writing ``action``); episode ``i`` is seeded ``seed + i``.
        task: registered task name or id.
        episodes: number of episodes.
        seed: base seed.
        image_size: rendered image size.
        max_steps: episode step limit (the task's horizon when None).
        workers: processes running episodes in parallel (spawned; the policy must be
            picklable); per-episode results do not depend on it.
        json_path: also write the summary there as JSON (atomically).

    Keyword Args:
        pixels: render images (``False`` for policies that do not look, e.g. in tests).
        env_kwargs: more ``RobosuiteEnv`` keyword arguments (``placement``, ...).
        progress: a progress bar with the running success rate (a string labels it).
        resume_key: with ``json_path``, what identifies the policy (checkpoint digests, its
            options; JSON-serialisable): finished episodes are logged beside the summary
            (:func:`episode_log_path`), and a rerun with the same key and arguments runs only
            the episodes missing from the log (module docstring). None: no log, every
            episode runs.

    Returns:
        ``{"task", "episodes", "seed", "successes", "success_rate", "ci95": [lo, hi]`` (Wilson)
        ``, "episode_seeds", "episode_success": [bool], "lengths": [int], "mean_length",
        "image_size", "max_steps", "wall_s", "resumed_episodes"}`` (``wall_s``: this call's
        time; ``resumed_episodes``: the episodes read back from the log), plus, for the route
        keys the policy wrote, their means per step over all episodes' steps (sums over the
        steps, divided by the number of steps):

        - ``flops_per_step``: ``("route", "flops")``, the FLOPs the policy counted for a step;
        - ``cache_hit_rate``: ``("route", "cache_hit")``, cache hits *per step*, i.e. the share
          of steps that reused the cached features (not hits per request, which is what
          :func:`ac2vla_rl.transforms.cache_hit_rate` computes: divide by
          ``cache_request_rate`` for that);
        - ``cache_request_rate``: ``("route", "cache_request")``, the share of steps whose
          router requested reuse;
        - ``tokens_kept``: vision tokens kept per step (``("route", "token_mask")`` set
          entries; 0 on a cache hit);
        - ``latency_ms``: the policy's wall time per step in ms (``("timing", "policy_ms")``,
          written by :class:`~ac2vla_rl.eval.TimedPolicy`), a mean: cache-hit steps are short;
        - ``layers_run``: backbone layers executed per step (``("route", "layer_mask")`` set
          entries; 0 on a cache hit);
        - ``reference_latency_ms`` and ``speedup``: with a
          :class:`~ac2vla_rl.eval.PairedTimedPolicy`, the reference's mean wall time per step on
          the same observations, and its ratio to ``latency_ms``;
        - ``perturbed_episodes``: on a perturbed env (``env_kwargs={"perturb": ...}``), the
          episodes whose object was displaced (an episode that ends or grasps first is not).

        A policy with ``needs_cache`` True gets its ``cache_transform()`` appended to each env.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    env_options = dict(image_size=image_size, pixels=pixels, max_steps=max_steps)
    env_options.update(env_kwargs or {})
    from ac2vla_rl.envs import get_task

    name = get_task(task).name
    start = time.perf_counter()
    log = None
    if resume_key is not None and json_path is not None:
        key = {"task": name, "seed": seed, "env": env_options, "policy": dict(resume_key)}
        log = EpisodeLog(episode_log_path(json_path), key)
    done = {i: r for i, r in (log.done if log is not None else {}).items() if i < episodes}
    indices = list(range(episodes))
    todo = [i for i in indices if i not in done]
    bar = _ProgressBar(progress, episodes)
    for i in sorted(done):
        bar.add(done[i])

    def finished(i: int, result: EpisodeResult) -> None:
        bar.add(result)
        if log is not None:
            log.add(i, result)

    by_index = dict(done)
    try:
        if todo and workers == 1:
            got = _run_episodes(policy, task, todo, seed, env_options, on_episode=finished)
            by_index.update(zip(todo, got, strict=True))
        elif todo:  # in workers (1 thread each), as an uninterrupted run does
            # blocks of a few episodes, so the bar moves while the workers run
            size = max(1, math.ceil(len(todo) / (4 * workers)))
            blocks = [todo[k : k + size] for k in range(0, len(todo), size)]
            with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
                futures = {
                    pool.submit(_run_episodes, policy, task, b, seed, env_options, 1): b
                    for b in blocks
                }
                for fut in as_completed(futures):
                    res = fut.result()
                    for i, r in zip(futures[fut], res, strict=True):
                        by_index[i] = r
                        finished(i, r)
    finally:
        if log is not None:
            log.close()
    results = [by_index[i] for i in indices]
    bar.close()
    successes = [r[0] for r in results]
    lengths = [r[1] for r in results]
    stats = [r[2] for r in results]
    k = sum(successes)
    summary = {
        "task": name,
        "episodes": episodes,
        "seed": seed,
        "successes": k,
        "success_rate": k / episodes,
        "ci95": list(wilson_interval(k, episodes)),
        "episode_seeds": [seed + i for i in indices],
        "episode_success": successes,
        "lengths": lengths,
        "mean_length": sum(lengths) / episodes,
        "image_size": image_size,
        "max_steps": max_steps,
        "wall_s": time.perf_counter() - start,
        "resumed_episodes": len(done),
    }
    summary.update(pool_episode_stats(stats, lengths))  # per step, over all steps
    if "reference_latency_ms" in summary and summary.get("latency_ms"):
        summary["speedup"] = summary["reference_latency_ms"] / summary["latency_ms"]
    if json_path is not None:
        path = Path(json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(summary, indent=2))
        os.replace(tmp, path)
    if log is not None:
        log.remove()  # the summary holds it all now; a rerun evaluates again
    return summary
