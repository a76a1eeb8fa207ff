"""The suite's figures: the Pareto plot of the report (:func:`pareto_plot`) and the paper's
Figure 4 for one episode (:func:`figure4`, phase ``figure``).

:func:`figure4` records its episode through the rollout recorder
(:func:`ac2vla_rl.viz.record.record_episode`) and the Rerun logger (:mod:`ac2vla_rl.viz.rerun`),
which sit above :mod:`ac2vla_rl.eval`: they are imported when the figure is drawn.

Examples:
    >>> from ac2vla_rl.eval.suite.figures import pareto_front
    >>> pareto_front([(1.0, 0.9), (1.5, 0.8), (1.4, 0.7), (2.0, 0.5)])
    [0, 1, 3]
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from ac2vla_rl.eval.suite.settings import Setting
from ac2vla_rl.keys import CACHE_HIT, LAYER_MASK, TOKEN_MASK

__all__ = ["figure4", "pareto_front", "pareto_plot"]


def pareto_front(points: Sequence[tuple[float, float]], higher_x_better: bool = True) -> list[int]:
    """Indices of the points ``(x, success)`` that no other point beats on both (higher success,
    and higher ``x`` when ``higher_x_better``, else lower), sorted by ``x``."""
    sign = 1.0 if higher_x_better else -1.0
    front = []
    for i, (x, y) in enumerate(points):
        dominated = any(
            (sign * x2 >= sign * x and y2 >= y) and (sign * x2 > sign * x or y2 > y)
            for j, (x2, y2) in enumerate(points)
            if j != i
        )
        if not dominated:
            front.append(i)
    return sorted(front, key=lambda i: points[i][0])


def _stride_curve(rows: Sequence[Mapping[str, Any]], key: str) -> list[tuple[float, float, str]]:
    """(x, success, label) of the chunk-stride sweep's rows that have ``key``."""
    return [(r[key], r["success"], f"K{r['value']:g}") for r in rows if r.get(key) is not None]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save_png(fig: Any, path: Path) -> None:
    """Write the figure to ``path`` atomically and close it."""
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    _pyplot().close(fig)
    os.replace(tmp, path)


def _grid_points(ax: Any, grid: Sequence[Mapping[str, Any]], key: str, better: bool) -> None:
    """The Pareto grid's points and their frontier."""
    pts = [(g.get(key), g["success"]) for g in grid if g.get(key) is not None]
    lab = [f"k{g['keep_ratio']:g}/L{g['layer_count']}" for g in grid if g.get(key) is not None]
    if not pts:
        return
    ax.scatter([p[0] for p in pts], [100 * p[1] for p in pts], s=14, color="0.6")
    for (x, y), t in zip(pts, lab, strict=True):
        ax.annotate(t, (x, 100 * y), fontsize=5, xytext=(2, 2), textcoords="offset points")
    front = pareto_front(pts, better)
    ax.plot(
        [pts[i][0] for i in front],
        [100 * pts[i][1] for i in front],
        "-o",
        color="tab:red",
        ms=3,
        label="ac2 grid: Pareto frontier",
    )


def _stride_line(
    ax: Any, sweeps: Mapping[str, Any], methods: Mapping[str, Mapping[str, Any]], key: str
) -> None:
    """The chunk-stride curve: the stride sweep's rows, or the main table's chunk-stride rows
    while the sweep is not stored."""
    curve = _stride_curve(sweeps.get("stride", []), key)
    if not curve:  # no stride sweep stored: the main table's chunk-stride rows
        rows = [
            {**m, "value": int(n.rsplit("-", 1)[1])}
            for n, m in methods.items()
            if n.startswith("chunk-stride-")
        ]
        curve = _stride_curve(sorted(rows, key=lambda r: r["value"]), key)
    if not curve:
        return
    ax.plot(
        [c[0] for c in curve],
        [100 * c[1] for c in curve],
        "-^",
        color="tab:green",
        ms=5,
        label="chunk-stride (K)",
    )
    for x, y, t in curve:
        ax.annotate(t, (x, 100 * y), fontsize=6, xytext=(2, -8), textcoords="offset points")


#: the methods drawn with their own marker (and named in the legend)
_MARKS = {"dense": "ks", "ac2": "b*"}


def _method_points(ax: Any, methods: Mapping[str, Mapping[str, Any]], key: str) -> None:
    """The main table's methods but chunk-stride (drawn as a curve)."""
    for name, m in methods.items():
        if m.get(key) is None or name.startswith("chunk-stride"):
            continue
        ax.plot(
            m[key],
            100 * m["success"],
            _MARKS.get(name, "o"),
            ms=8 if name in _MARKS else 4,
            label=name if name in _MARKS else None,
            color=None if name in _MARKS else "tab:purple",
        )
        if name not in _MARKS:
            ax.annotate(
                name,
                (m[key], 100 * m["success"]),
                fontsize=5,
                xytext=(2, 2),
                textcoords="offset points",
            )


def pareto_plot(results: Mapping[str, Any], path: str | os.PathLike) -> Path | None:
    """Success against speed-up and against FLOPs share on the standard suite (the Pareto grid
    with its frontier, the main table's methods, the chunk-stride curve), and against FLOPs
    share on the perturbed suite (its methods and chunk-stride curve). None when there is
    nothing to plot."""
    grid = results.get("grid") or []
    pert = results.get("perturbed") or {}
    if not grid and not results.get("methods") and not pert:
        return None
    plt = _pyplot()
    panels = [
        ("speedup", True, "speed-up against dense (x)", "standard"),
        ("flops_share", False, "FLOPs share of dense", "standard"),
    ]
    if pert:
        panels.append(("flops_share", False, "FLOPs share of dense", "perturbed"))
    fig, axes = plt.subplots(1, len(panels), figsize=(5.4 * len(panels), 4.4), dpi=110)
    for ax, (key, better, label, suite) in zip(axes, panels, strict=True):
        methods = results.get("methods", {}) if suite == "standard" else pert
        sweeps = results.get("sweeps" if suite == "standard" else "perturbed_sweeps") or {}
        if suite == "standard" and grid:
            _grid_points(ax, grid, key, better)
        _stride_line(ax, sweeps, methods, key)
        _method_points(ax, methods, key)
        ax.set_xlabel(label)
        ax.set_ylabel("success (%)")
        ax.set_title(f"{suite} suite", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.tight_layout()
    path = Path(path)
    _save_png(fig, path)
    return path


def _record_figure_episode(
    setting: Setting,
    task: str,
    seed: int,
    teacher: str | os.PathLike,
    rrd: str | os.PathLike | None,
    max_steps: int | None,
) -> dict[str, Any]:
    """The figure's episode (:func:`~ac2vla_rl.viz.record.record_episode`, its rollout kept),
    also recorded into ``rrd`` when given."""
    from ac2vla_rl.viz.record import make_record_env, record_episode
    from ac2vla_rl.viz.rerun import RerunLogger, close_recording, open_recording

    policy = setting.build(teacher)
    env = make_record_env(task, policy, max_steps=max_steps)
    rec = logger = None
    if rrd is not None:
        rec = open_recording(rrd)
        logger = RerunLogger(rec)
    try:
        res = record_episode(env, policy, logger, seed=seed, keep=True)
        if logger is not None:
            logger.close()
    finally:
        env.close()
        if rec is not None:
            close_recording(rec)
    return res


def _draw_frames(fig: Any, grid: Any, td: Any, at: Sequence[int], hits: torch.Tensor) -> None:
    """The top row: the camera frame at each step of ``at``."""
    for j, t in enumerate(at):
        ax = fig.add_subplot(grid[0, j])
        ax.imshow(td["pixels"][t].permute(1, 2, 0).cpu().numpy())
        ax.set_title(f"step {t}" + (" (hit)" if hits[t] > 0 else ""), fontsize=8)
        ax.axis("off")


def _draw_gates(
    fig: Any,
    grid: Any,
    T: int,
    at: Sequence[int],
    layer: torch.Tensor | None,
    hits: torch.Tensor,
    tokens: torch.Tensor | None,
) -> None:
    """The layer gates over time, then the cache hits and the tokens kept."""
    ax = fig.add_subplot(grid[1, :])
    if layer is not None:
        ax.imshow(
            layer.T.numpy(),
            aspect="auto",
            cmap="Greens",
            vmin=0,
            vmax=1,
            interpolation="nearest",
            origin="lower",
        )
    ax.set_ylabel("layer run")
    ax.set_xlim(-0.5, T - 0.5)
    for t in at:
        ax.axvline(t, color="k", lw=0.5, ls=":")
    ax2 = fig.add_subplot(grid[2, :], sharex=ax)
    ax2.bar(range(T), hits.numpy(), width=1.0, color="tab:orange", label="cache hit")
    if tokens is not None:
        ax3 = ax2.twinx()
        ax3.plot(range(T), tokens.numpy(), color="tab:blue", lw=0.8, label="tokens kept")
        ax3.set_ylabel("tokens kept", fontsize=8)
    ax2.set_yticks([])
    ax2.set_ylabel("cache hit")
    ax2.set_xlabel("control step")


def figure4(
    setting: Setting,
    task: str,
    seed: int,
    *,
    teacher: str | os.PathLike,
    png: str | os.PathLike,
    rrd: str | os.PathLike | None = None,
    frames: int = 5,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """The paper's Figure 4 for one episode of ``setting``: camera frames at ``frames`` evenly
    spaced steps, the layer gates (layers run per step; none on a cache hit) and the cache hits
    over time, and the vision tokens kept, as a PNG; the same episode as a Rerun recording
    (``rrd``; ``rerun <rrd>`` opens it)."""
    plt = _pyplot()
    res = _record_figure_episode(setting, task, seed, teacher, rrd, max_steps)
    td = res["rollout"]
    T = td.shape[0]
    layer = td[LAYER_MASK].reshape(T, -1).float() if LAYER_MASK in td.keys(True) else None
    hits = td[CACHE_HIT].reshape(T).float() if CACHE_HIT in td.keys(True) else torch.zeros(T)
    tokens = td[TOKEN_MASK].reshape(T, -1).float().sum(-1) if TOKEN_MASK in td.keys(True) else None
    at = sorted({round(i * (T - 1) / max(frames - 1, 1)) for i in range(frames)})
    fig = plt.figure(figsize=(2.2 * len(at), 6.2), dpi=110)
    grid = fig.add_gridspec(3, len(at), height_ratios=[1.2, 1.0, 0.6])
    _draw_frames(fig, grid, td, at, hits)
    _draw_gates(fig, grid, T, at, layer, hits, tokens)
    outcome = "success" if res["success"] else "failure"
    fig.suptitle(
        f"{setting.name} on {task}, seed {seed} ({outcome}, {T} steps): layer gates, cache hits, "
        f"{100 * float(hits.mean()):.0f}% hits",
        fontsize=9,
    )
    fig.tight_layout()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    _save_png(fig, png)
    return {
        "success": res["success"],
        "length": T,
        "hit_rate": float(hits.mean()),
        "png": str(png),
        "rrd": None if rrd is None else str(rrd),
    }
