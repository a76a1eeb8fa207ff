"""The suite's summaries of episodes: success with its Wilson interval, the per-step means of
the episodes' stats (:func:`~ac2vla_rl.eval.episode_log.pool_episode_stats`), the FLOPs share
and paired differences against ``dense`` (and ``ac2``) on the same episodes.

Examples:
    >>> from ac2vla_rl.eval.suite.stats import paired_difference
    >>> d = paired_difference([True, True, True, False], [False, True, False, False])
    >>> d["diff"], d["episodes"]
    (0.5, 4)
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from ac2vla_rl.eval.episode_log import pool_episode_stats
from ac2vla_rl.eval.success import wilson_interval

__all__ = ["STEP_STATS", "paired_difference"]


#: per-step statistics pooled over steps (the keys ``_run_episodes`` sums per episode)
STEP_STATS = ("flops_per_step", "cache_hit_rate", "tokens_kept", "layers_run", "latency_ms")


def paired_difference(a: Sequence[bool], b: Sequence[bool], z: float = 1.959964) -> dict[str, Any]:
    """``a`` minus ``b`` on the same episodes: the mean of the per-episode differences and its
    normal-approximation 95% interval (from the differences' standard deviation)."""
    if len(a) != len(b):
        raise ValueError(f"paired episodes differ in number: {len(a)} and {len(b)}")
    d = [float(x) - float(y) for x, y in zip(a, b, strict=True)]
    n = len(d)
    mean = sum(d) / n if n else 0.0
    sd = statistics.stdev(d) if n > 1 else 0.0
    half = z * sd / math.sqrt(n) if n else 0.0
    return {"diff": mean, "ci95": [mean - half, mean + half], "episodes": n}


def _summarise(runs: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Success (Wilson interval) and the per-step means of the stats over all steps."""
    success = [x for r in runs for x in r["success"]]
    lengths = [x for r in runs for x in r["lengths"]]
    stats = [x for r in runs for x in r["stats"]]
    k, n = sum(success), len(success)
    out: dict[str, Any] = {
        "successes": k,
        "episodes": n,
        "success": k / n if n else float("nan"),
        "success_ci": list(wilson_interval(k, n)),
        "mean_length": sum(lengths) / n if n else float("nan"),
    }
    steps = sum(lengths)
    pooled = pool_episode_stats(stats, lengths, STEP_STATS)
    for name in STEP_STATS:
        key = "flops" if name == "flops_per_step" else name
        if name == "latency_ms":
            key = "closed_loop_latency_ms"  # in the workers, not interleaved: for reference
        if name in pooled:
            out[key] = pooled[name]
        elif name in ("cache_hit_rate",):
            out[key] = 0.0
    out["steps"] = steps
    if "perturbed_episodes" in pooled:  # episodes whose object was displaced
        out["perturbed_episodes"] = pooled["perturbed_episodes"]
    return out


def _method_summary(
    runs: Mapping[str, Mapping[str, Any]],
    dense: Mapping[str, Mapping[str, Any]] | None,
    ref: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, Any]:
    """Pooled and per-task summary of one setting's runs (task -> run), with the FLOPs share
    and the paired difference against ``dense`` (and against ``ref``, e.g. ``ac2``)."""

    def one(rs: list, ds: list | None, fs: list | None) -> dict[str, Any]:
        out = _summarise(rs)
        out["episode_success"] = [x for r in rs for x in r["success"]]
        if ds is not None:
            d = _summarise(ds)
            out["flops_share"] = out["flops"] / d["flops"] if "flops" in out else float("nan")
            out["paired_vs_dense"] = paired_difference(
                out["episode_success"], [x for r in ds for x in r["success"]]
            )
        if fs is not None:
            out["paired_vs_ac2"] = paired_difference(
                out["episode_success"], [x for r in fs for x in r["success"]]
            )
        return out

    tasks = list(runs)
    pooled = one(
        [runs[t] for t in tasks],
        None if dense is None else [dense[t] for t in tasks],
        None if ref is None else [ref[t] for t in tasks],
    )
    pooled["per_task"] = {
        t: one(
            [runs[t]],
            None if dense is None else [dense[t]],
            None if ref is None else [ref[t]],
        )
        for t in tasks
    }
    return pooled
