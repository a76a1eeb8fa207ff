"""What a distillation run reports: dense against routed in closed loop on the same seeds.

- :func:`compare_closed_loop`: the teacher and the routed student on the same seeded episodes
  per task (:func:`~ac2vla_rl.eval.evaluate_success` with :class:`~ac2vla_rl.eval.TimedPolicy`),
  summarised per method: success with a Wilson 95% interval, mean per-step policy latency, counted
  FLOPs per step, cache hits per step, tokens kept and layers run, per task and pooled;
- :func:`write_report`: ``metrics.json`` (``{"methods": {"dense": ..., "routed": ...},
  "speedup", "flops_share", "options", "wall_s"}``), ``summary.md`` (returned, to print) and
  ``loss.png`` (:func:`loss_plot`);
- :func:`record_episodes`: one Rerun recording with one episode per method.

Examples:
    >>> from ac2vla_rl.distill.report import summary_table
    >>> m = {"methods": {"dense": {"success": 0.8, "success_ci": [0.5, 0.9], "episodes": 10,
    ...      "latency_ms": 10.0, "flops": 7e8, "cache_hit_rate": 0.0, "tokens_kept": 100,
    ...      "layers_run": 6, "per_task": {}}}, "speedup": 1.0, "flops_share": 1.0}
    >>> print(summary_table(m).splitlines()[2])
    | dense | 80% (50-90%) | 10 | 10.00 | 700.0 | 0% | 100.0 | 6.00 |
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ac2vla_rl.eval import TimedPolicy, evaluate_success, wilson_interval
from ac2vla_rl.eval.episode_log import pool_episode_stats

__all__ = [
    "compare_closed_loop",
    "loss_plot",
    "record_episodes",
    "summary_table",
    "write_report",
]

_STATS = ("latency_ms", "flops_per_step", "cache_hit_rate", "tokens_kept", "layers_run")


def _pool(per_task: Mapping[str, dict[str, Any]]) -> dict[str, Any]:
    """Pooled over tasks: success over all episodes, the per-step stats weighted by steps."""
    k = sum(r["successes"] for r in per_task.values())
    n = sum(r["episodes"] for r in per_task.values())
    out: dict[str, Any] = {
        "success": k / n,
        "success_ci": list(wilson_interval(k, n)),
        "episodes": n,
    }
    names = [s for s in _STATS if all(s in r for r in per_task.values())]
    pooled = pool_episode_stats(  # a task's episodes pool as one: their sums and steps
        [{s: r[s] * sum(r["lengths"]) for s in names} for r in per_task.values()],
        [sum(r["lengths"]) for r in per_task.values()],
        names,
    )
    for name in names:
        out["flops" if name == "flops_per_step" else name] = pooled[name]
    out.setdefault("cache_hit_rate", 0.0)
    out["per_task"] = {
        task: {
            "success": r["success_rate"],
            "success_ci": r["ci95"],
            "episodes": r["episodes"],
            "episode_success": r["episode_success"],
            **{("flops" if s == "flops_per_step" else s): r[s] for s in _STATS if s in r},
        }
        for task, r in per_task.items()
    }
    return out


def compare_closed_loop(
    policies: Mapping[str, Any],
    tasks: Sequence[str],
    episodes: int,
    seed: int,
    *,
    workers: int = 1,
    progress: bool = True,
    image_size: int = 84,
) -> dict[str, dict[str, Any]]:
    """Each policy (method name -> policy) on the same ``episodes`` seeded episodes of each task
    (episode ``i``: seed ``seed + i``); methods run one after another. Returns method ->
    pooled summary (module docstring)."""
    methods = {}
    for name, policy in policies.items():
        per_task = {}
        for task in tasks:
            per_task[task] = evaluate_success(
                TimedPolicy(policy),
                task,
                episodes=episodes,
                seed=seed,
                image_size=image_size,
                workers=workers,
                progress=f"eval {name} {task}" if progress else False,
            )
        methods[name] = _pool(per_task)
    return methods


def summary_table(metrics: Mapping[str, Any]) -> str:
    """The Markdown table of a ``metrics.json``'s methods."""
    lines = [
        "| method | success (95% CI) | episodes | ms/step | MFLOP/step | cache hits | tokens "
        "| layers |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, m in metrics["methods"].items():
        lo, hi = m["success_ci"]
        lines.append(
            f"| {name} | {100 * m['success']:.0f}% ({100 * lo:.0f}-{100 * hi:.0f}%) | "
            f"{m['episodes']} | {m.get('latency_ms', float('nan')):.2f} | "
            f"{m.get('flops', float('nan')) / 1e6:.1f} | {100 * m.get('cache_hit_rate', 0):.0f}% | "
            f"{m.get('tokens_kept', float('nan')):.1f} | {m.get('layers_run', float('nan')):.2f} |"
        )
    return "\n".join(lines)


def loss_plot(
    history: Sequence[Mapping[str, float]],
    path: str | os.PathLike,
    title: str = "router distillation",
) -> Path:
    """The loss terms against the step, as a PNG (log scale), titled ``title``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    names = [
        k
        for k in ("loss", "eps", "z", "tokens", "layers", "reuse", "temp", "full")
        if history and k in history[0]
    ]
    steps = [h["step"] for h in history]
    for name in names:
        ax.plot(steps, [max(h.get(name, float("nan")), 1e-8) for h in history], label=name)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss term")
    ax.set_title(title)
    ax.legend(fontsize=8, ncol=4)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def write_report(
    out: str | os.PathLike,
    methods: Mapping[str, dict[str, Any]],
    history: Sequence[Mapping[str, float]],
    options: Mapping[str, Any],
    wall_s: float,
) -> tuple[dict[str, Any], str]:
    """Write ``metrics.json``, ``summary.md`` and ``loss.png`` into ``out``; returns the metrics
    and the summary text."""
    out = Path(out)
    dense, routed = methods.get("dense"), methods.get("routed")
    metrics: dict[str, Any] = {"methods": dict(methods)}
    if dense is not None and routed is not None:
        metrics["speedup"] = dense["latency_ms"] / routed["latency_ms"]
        metrics["flops_share"] = routed["flops"] / dense["flops"]
    metrics["options"] = dict(options)
    metrics["wall_s"] = wall_s
    if history:
        last = history[-1]
        metrics["final_losses"] = {k: v for k, v in last.items() if k not in ("step", "round")}
    tmp = out / ".metrics.json.tmp"
    tmp.write_text(json.dumps(metrics, indent=2))
    os.replace(tmp, out / "metrics.json")
    text = ["# Router distillation", "", summary_table(metrics), ""]
    if "speedup" in metrics:
        text.append(
            f"Speed-up (ratio of mean policy step times): {metrics['speedup']:.2f}x; "
            f"FLOPs share: {100 * metrics['flops_share']:.1f}%; wall time {wall_s:.0f} s."
        )
    summary = "\n".join(text) + "\n"
    (out / "summary.md").write_text(summary)
    if history:
        loss_plot(history, out / "loss.png")
    return metrics, summary


def record_episodes(
    out: str | os.PathLike, task: str, policies: Mapping[str, Any], seed: int
) -> Path:
    """One Rerun recording (``out``) with one episode per method, same seed."""
    from ac2vla_rl.viz.record import record

    record(task, dict(policies), episodes=1, seed=seed, out=out)
    return Path(out)
