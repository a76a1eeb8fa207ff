"""Phase ``report``: ``results.json`` (:func:`build_results`), ``table.md``
(:func:`results_markdown`, the paper's layout) and the README's headline table
(:func:`readme_table`, written between the README's markers by :func:`write_readme_table`).

Examples:
    >>> from ac2vla_rl.eval.suite.tables import both_suites_lines
    >>> row = {"success": 0.8, "flops_share": 0.125, "speedup": 5.0}
    >>> both_suites_lines({"methods": {"dense": row}, "perturbed": {"dense": row}})[2]
    '| dense | 80% / 80% | - / - | 12.5% | 5.00x |'
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ac2vla_rl.eval.suite.latency import machine_info
from ac2vla_rl.eval.suite.settings import SuiteOptions, _knob_name, perturbation_spec
from ac2vla_rl.eval.suite.stats import _method_summary

__all__ = [
    "README_MARKERS",
    "README_ROWS",
    "both_suites_lines",
    "simplest_winner",
    "build_results",
    "readme_table",
    "results_markdown",
    "write_readme_table",
]


_ROW_KEYS = (
    "success",
    "success_ci",
    "successes",
    "episodes",
    "flops",
    "flops_share",
    "cache_hit_rate",
    "tokens_kept",
    "layers_run",
    "mean_length",
    "closed_loop_latency_ms",
    "perturbed_episodes",
    "paired_vs_dense",
    "paired_vs_ac2",
)


def _row(summary: Mapping[str, Any], latency: Mapping[str, Any] | None, dense_lat) -> dict:
    out = {k: summary[k] for k in _ROW_KEYS if k in summary}
    out["latency_ms"] = latency["mean_ms"] if latency else None
    out["latency_p90_ms"] = latency["p90_ms"] if latency else None
    out["speedup"] = dense_lat["mean_ms"] / latency["mean_ms"] if latency and dense_lat else None
    out["per_task"] = {}
    for t, s in summary.get("per_task", {}).items():
        lt = latency["per_task"].get(t) if latency else None
        dt = dense_lat["per_task"].get(t) if dense_lat else None
        row = {k: s[k] for k in _ROW_KEYS if k in s}
        row["latency_ms"] = lt["mean_ms"] if lt else None
        row["latency_p90_ms"] = lt["p90_ms"] if lt else None
        row["speedup"] = dt["mean_ms"] / lt["mean_ms"] if lt and dt else None
        out["per_task"][t] = row
    return out


#: a latency result: setting name -> ``{"mean_ms", "p90_ms", "steps", "per_task"}``
_Latency = Mapping[str, Any]


def _timing(lat: _Latency, front: _Latency, name: str) -> tuple[Any, Any]:
    """A row's latency and its dense's: the chunk-stride rows' from ``front`` (measured beside
    their own dense run), the others' from ``lat``."""
    if name in front and name != "dense":
        return front.get(name), front.get("dense")
    return lat.get(name), lat.get("dense")


def _table(main: Mapping[str, Any], lat: _Latency, front: _Latency) -> dict[str, Any]:
    """A suite's main table: each method against dense (and the others against ac2)."""
    dense, ac2 = main.get("dense"), main.get("ac2")
    out = {}
    for name, r in main.items():
        ref = ac2 if name not in ("dense", "ac2") and ac2 is not None else None
        out[name] = _row(_method_summary(r, dense, ref), *_timing(lat, front, name))
    return out


def _sweep_rows(
    sweep_runs: Mapping[str, Any], dense: Mapping[str, Any], lat: _Latency, front: _Latency
) -> dict[str, list]:
    """Axis -> the sweep's rows, each against dense."""
    return {
        axis: [
            {"value": v, **_row(_method_summary(r, dense), *_timing(lat, front, name))}
            for v, name, r in rows
        ]
        for axis, rows in sweep_runs.items()
    }


def _grid_rows(runs: Mapping[str, Any], lat: _Latency, front: _Latency) -> list[dict[str, Any]]:
    """The Pareto grid's rows, each against the grid's dense run."""
    grid = []
    for k, n, name, r in runs.get("grid") or []:
        row = _row(_method_summary(r, runs["grid_dense"]), *_timing(lat, front, name))
        grid.append({**row, "keep_ratio": k, "layer_count": n})
    return grid


def _protocol(opts: SuiteOptions) -> dict[str, Any]:
    """The seeds of each table and the latency protocol."""
    return {
        "episodes": {
            "main": [opts.seed, opts.seed + opts.episodes - 1],
            "perturbed": [opts.seed, opts.seed + (opts.perturbed_episodes or opts.episodes) - 1],
            "sweeps": [opts.seed, opts.seed + opts.sweep_episodes - 1],
            "grid": [opts.seed, opts.seed + opts.grid_episodes - 1],
            "selection": [opts.selection_seed, opts.selection_seed + opts.tune_episodes - 1],
            "tasks": list(opts.tasks),
        },
        "latency": {
            "rounds": opts.latency_rounds,
            "warmup_rounds": 1,
            "steps": opts.latency_steps,
            "threads": opts.latency_threads,
            "compile": opts.latency_compile,
            "seeds": [opts.seed, opts.seed + opts.latency_rounds - 1],
        },
    }


def build_results(
    opts: SuiteOptions,
    runs: Mapping[str, Any],
    latency: Mapping[str, Any] | None,
    tuning: Mapping[str, Any] | None,
    figure: Mapping[str, Any] | None,
    command: str,
    *,
    frontier: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """``results.json``'s content from the phases' results (what is missing is listed under
    ``"missing"``). ``"methods"`` and ``"sweeps"`` are the standard suite's; ``"perturbed"``
    holds the perturbed suite's main table in the same per-method shape, and
    ``"perturbed_sweeps"`` its sweeps. ``frontier``: the latency of the chunk-stride rows,
    measured beside their own dense run."""
    lat, front = latency or {}, frontier or {}
    missing = []
    main = runs.get("main")
    methods = _table(main, lat, front) if main else {}
    if not main:
        missing.append("main")
    sweeps = _sweep_rows(runs.get("sweeps") or {}, runs.get("sweep_dense"), lat, front)
    if not sweeps:
        missing.append("sweeps")
    pert = runs.get("perturbed") or {}
    perturbed = _table(pert["main"], lat, front) if pert.get("main") else {}
    if not perturbed:
        missing.append("perturbed main")
    perturbed_sweeps = _sweep_rows(pert.get("sweeps") or {}, pert.get("sweep_dense"), lat, front)
    if not perturbed_sweeps:
        missing.append("perturbed sweeps")
    grid = _grid_rows(runs, lat, front)
    if not grid:
        missing.append("grid")
    if not lat:
        missing.append("latency")
    if not front:
        missing.append("chunk-stride latency")
    if figure is None:
        missing.append("figure")
    return {
        "methods": methods,
        "sweeps": sweeps,
        "perturbed": perturbed,
        "perturbed_sweeps": perturbed_sweeps,
        "perturbation": {t: perturbation_spec(t, opts.perturb) for t in opts.tasks},
        "grid": grid,
        "tuning": tuning,
        "figure4": figure,
        **_protocol(opts),
        "machine": machine_info(),
        "command": command,
        "options": asdict(opts),
        "missing": missing,
    }


def _pct(x: float | None, digits: int = 0) -> str:
    return (
        "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.{digits}f}%"
    )


def _num(x: float | None, fmt: str) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def _speedup(x: float | None) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}x"


def _diff(d: Mapping[str, Any] | None) -> str:
    if not d:
        return "-"
    lo, hi = d["ci95"]
    return f"{100 * d['diff']:+.0f} ({100 * lo:+.0f} to {100 * hi:+.0f})"


def _methods_lines(title: str, methods: Mapping[str, Any], tasks: Sequence[str]) -> list[str]:
    """One suite's methods side by side (Table 3's layout)."""
    lines = [
        title,
        "",
        "| method | " + " | ".join(tasks) + " | all (95% CI) | vs dense, points (95% CI) "
        "| speed-up | FLOPs share | ms/step mean / p90 | cache hits | tokens kept | layers run |",
        "|---|" + "---|" * len(tasks) + "---|---|---|---|---|---|---|---|",
    ]
    for name, m in methods.items():
        per = [_pct(m["per_task"][t]["success"]) for t in tasks]
        lo, hi = m["success_ci"]
        lines.append(
            f"| {name} | " + " | ".join(per) + f" | {_pct(m['success'])} ({100 * lo:.0f}-"
            f"{100 * hi:.0f}%) | {_diff(m.get('paired_vs_dense')) if name != 'dense' else '-'} "
            f"| {_speedup(m.get('speedup'))} | {_pct(m.get('flops_share'), 1)} | "
            f"{_num(m.get('latency_ms'), '.2f')} / {_num(m.get('latency_p90_ms'), '.2f')} | "
            f"{_pct(m.get('cache_hit_rate'))} | {_num(m.get('tokens_kept'), '.1f')} | "
            f"{_num(m.get('layers_run'), '.2f')} |"
        )
    return lines


def _sweep_lines(title: str, axis: str, rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """One sweep (Table 5's layout)."""
    lines = [
        "",
        title,
        "",
        f"| {axis} | success (95% CI) | vs dense, points | speed-up | FLOPs share | cache hits "
        "| tokens kept | layers run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lo, hi = r["success_ci"]
        lines.append(
            f"| {r['value']:g} | {_pct(r['success'])} ({100 * lo:.0f}-{100 * hi:.0f}%) | "
            f"{_diff(r.get('paired_vs_dense'))} | {_speedup(r.get('speedup'))} | "
            f"{_pct(r.get('flops_share'), 1)} | {_pct(r.get('cache_hit_rate'))} | "
            f"{_num(r.get('tokens_kept'), '.1f')} | {_num(r.get('layers_run'), '.2f')} |"
        )
    return lines


#: the README's headline rows: dense, the shipped router and the strongest simple baselines
#: (every row is in ``table.md``)
README_ROWS = ("dense", "ac2", "visual-similarity-cache", "chunk-stride-4", "chunk-stride-8")


def both_suites_lines(results: Mapping[str, Any], rows: Sequence[str] | None = None) -> list[str]:
    """The methods on both suites side by side: success standard / perturbed (each against
    dense on the same episodes), FLOPs share and speed-up (standard suite's); ``rows``: the
    methods to show, in the results' order (None: all)."""
    methods, pert = results.get("methods", {}), results.get("perturbed", {})
    if not methods or not pert:
        return []
    if rows is not None:
        methods = {k: v for k, v in methods.items() if k in rows}
    lines = [
        "| method | success standard / perturbed | vs dense, points: standard / perturbed "
        "| FLOPs share | speed-up |",
        "|---|---|---|---|---|",
    ]
    for name, m in methods.items():
        p = pert.get(name)
        ps = _pct(p["success"]) if p else "-"
        pd = _diff(p.get("paired_vs_dense")) if p and name != "dense" else "-"
        sd = _diff(m.get("paired_vs_dense")) if name != "dense" else "-"
        lines.append(
            f"| {name} | {_pct(m['success'])} / {ps} | {sd} / {pd} | "
            f"{_pct(m.get('flops_share'), 1)} | {_speedup(m.get('speedup'))} |"
        )
    return lines


def _main_lines(results: Mapping[str, Any], tasks: Sequence[str]) -> list[str]:
    """The standard suite's methods (Table 3 and the ablations of Table 4), the baselines'
    knobs and the paired differences against ``ac2``."""
    methods = results.get("methods", {})
    if not methods:
        return []
    main = results.get("episodes", {}).get("main", [0, -1])
    lines = _methods_lines(
        f"### Methods side by side (seeds {main[0]}-{main[1]}, "
        f"{main[1] - main[0] + 1} episodes per task)",
        methods,
        tasks,
    )
    lines += [
        "",
        "Tokens kept and layers run are means per step, a cache hit counting 0 of each (it "
        "runs no backbone); the FLOPs share is the counted FLOPs per step over dense's on the "
        "same episodes. `chunk-stride-K`: the dense teacher re-plans every K steps and its "
        "chunk runs open loop in between (a step that does not plan counts as a cache hit).",
    ]
    tuned = (results.get("tuning") or {}).get("chosen") or {}
    if tuned:
        lines += [
            "Baselines' knobs (tuned on the selection seeds, below): "
            + "; ".join(
                f"`{m}` " + ", ".join(f"{k}={v}" for k, v in knobs.items())
                for m, knobs in tuned.items()
            )
            + "."
        ]
    vs = [(n, m["paired_vs_ac2"]) for n, m in methods.items() if m.get("paired_vs_ac2") is not None]
    if vs:
        lines += [
            "",
            "Paired difference against `ac2` on the same episodes (points, 95% CI): "
            + "; ".join(f"`{n}` {_diff(d)}" for n, d in vs)
            + ".",
        ]
    return lines


def _perturbed_lines(results: Mapping[str, Any], tasks: Sequence[str]) -> list[str]:
    """Both suites side by side, the perturbed suite's methods and its disturbances."""
    pert = results.get("perturbed") or {}
    if not pert:
        return []
    ep = results.get("episodes", {})
    main = ep.get("perturbed", ep.get("main", [0, -1]))
    std = ep.get("main", [0, -1])
    lines = []
    both = both_suites_lines(results)
    if both:
        lines += [
            "",
            f"### Both suites (standard: seeds {std[0]}-{std[1]}; perturbed: seeds "
            f"{main[0]}-{main[1]})",
            "",
            *both,
        ]
    lines += [""] + _methods_lines(
        f"### Perturbed suite (seeds {main[0]}-{main[1]}, the same initial scenes; "
        "the task object displaced once per episode)",
        pert,
        tasks,
    )
    lines += per_task_lines(
        pert, tasks, [n for n in pert if n == "dense" or n.startswith("chunk-stride")]
    )
    disturb = results.get("perturbation") or {}
    if disturb:
        lines += [
            "",
            "Disturbances: "
            + "; ".join(
                f"{t} steps {d['window'][0]}-{d['window'][1]}, "
                f"{100 * d['distance'][0]:g}-{100 * d['distance'][1]:g} cm"
                for t, d in disturb.items()
                if d
            )
            + ".",
        ]
    return lines


def per_task_lines(
    methods: Mapping[str, Any], tasks: Sequence[str], rows: Sequence[str]
) -> list[str]:
    """Per task, for the methods ``rows``: success with its Wilson 95% interval and the paired
    difference against dense on the same episodes (points, 95% CI); [] when none is stored.

    Examples:
        >>> from ac2vla_rl.eval.suite.tables import per_task_lines
        >>> task = {"success": 0.5, "success_ci": [0.3, 0.7],
        ...         "paired_vs_dense": {"diff": -0.1, "ci95": [-0.2, 0.0]}}
        >>> per_task_lines({"cs": {"per_task": {"Lift": task}}}, ["Lift"], ["cs"])[-1]
        '| cs | 50% (30-70%), -10 (-20 to +0) |'
    """
    rows = [r for r in rows if r in methods]
    if not rows:
        return []
    lines = [
        "",
        "Per task (success, 95% CI, and the paired difference against dense in points, 95% CI):",
        "",
        "| method | " + " | ".join(tasks) + " |",
        "|---|" + "---|" * len(tasks),
    ]
    for name in rows:
        cells = []
        for t in tasks:
            m = methods[name]["per_task"][t]
            lo, hi = m["success_ci"]
            cell = f"{_pct(m['success'])} ({100 * lo:.0f}-{100 * hi:.0f}%)"
            if name != "dense":
                cell += f", {_diff(m.get('paired_vs_dense'))}"
            cells.append(cell)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _sweeps_lines(results: Mapping[str, Any]) -> list[str]:
    """The sweeps of both suites (Table 5)."""
    ep = results.get("episodes", {})
    lines = []
    for axis, rows in (results.get("sweeps") or {}).items():
        sw = ep.get("sweeps", [0, -1])
        what = "chunk-stride, no router" if axis == "stride" else "the other two axes off"
        lines += _sweep_lines(f"### Sweep of {axis} ({what}; seeds {sw[0]}-{sw[1]})", axis, rows)
    for axis, rows in (results.get("perturbed_sweeps") or {}).items():
        sw = ep.get("sweeps", [0, -1])
        lines += _sweep_lines(
            f"### Sweep of {axis} on the perturbed suite (seeds {sw[0]}-{sw[1]})", axis, rows
        )
        if rows and all("per_task" in r for r in rows):
            named = {f"{axis}={r['value']}": r for r in rows}
            tasks = list(rows[0]["per_task"])
            lines += per_task_lines(named, tasks, list(named))
    return lines


def _grid_lines(results: Mapping[str, Any]) -> list[str]:
    """The keep ratio x layers run grid."""
    grid = results.get("grid") or []
    if not grid:
        return []
    g = results.get("episodes", {}).get("grid", [0, -1])
    lines = [
        "",
        f"### Keep ratio x layers run (all axes on; seeds {g[0]}-{g[1]})",
        "",
        "| keep ratio | layers run on a miss | success | speed-up | FLOPs share | cache hits |",
        "|---|---|---|---|---|---|",
    ]
    for r in grid:
        lines.append(
            f"| {r['keep_ratio']:g} | {r['layer_count']} | {_pct(r['success'])} | "
            f"{_speedup(r.get('speedup'))} | {_pct(r.get('flops_share'), 1)} | "
            f"{_pct(r.get('cache_hit_rate'))} |"
        )
    return lines


def _tuning_lines(tuning: Mapping[str, Any] | None) -> list[str]:
    """The baselines' candidates on the selection seeds, the chosen ones marked."""
    if not tuning:
        return []
    lines = [
        "",
        "### Baseline tuning (selection seeds)",
        "",
        f"Rule: {tuning['rule']}.",
        "",
        "| candidate | success | FLOPs share | chosen |",
        "|---|---|---|---|",
    ]
    chosen = {_knob_name(m, {**k}) for m, k in tuning["chosen"].items()}
    for n, c in tuning["candidates"].items():
        lines.append(
            f"| {n} | {c['successes']}/{c['episodes']} | {_pct(c['flops_share'], 1)} | "
            f"{'yes' if n in chosen else ''} |"
        )
    return lines


def results_markdown(results: Mapping[str, Any]) -> str:
    """The tables in the paper's layout: both suites side by side, methods (Table 3) on each
    suite, ablations (Table 4), sweeps (Table 5), the Pareto grid, and the tuning of the
    baselines."""
    tasks = results.get("episodes", {}).get("tasks", [])
    lines = _main_lines(results, tasks)
    lines += _perturbed_lines(results, tasks)
    lines += _sweeps_lines(results)
    lines += _grid_lines(results)
    lines += _tuning_lines(results.get("tuning"))
    if results.get("missing"):
        lines += ["", f"Not yet measured: {', '.join(results['missing'])}."]
    return "\n".join(lines) + "\n"


#: the README markers :func:`write_readme_table` writes between
README_MARKERS = ("<!-- tables:begin -->", "<!-- tables:end -->")


def readme_table(results: Mapping[str, Any]) -> str:
    """The README's headline table, from ``results``: every method on both suites side by side
    (:func:`both_suites_lines`; the standard suite alone while the perturbed one is not
    stored), with the protocol and the machine in one line each."""
    ep = results.get("episodes", {})
    first, last = ep.get("main", [0, -1])
    p_first, p_last = ep.get("perturbed", [first, last])
    lines = [
        f"Made by `{results.get('command', '')}` from the stored blocks: seeds {first}-{last}, "
        f"{last - first + 1} episodes per task and method on {', '.join(ep.get('tasks', []))}; "
        f"the perturbed suite on seeds {p_first}-{p_last} ({p_last - p_first + 1} per task), "
        "the same initial scenes with the task object displaced once mid-episode; success "
        "against dense is paired per episode (95% CI); "
        "speed-up is the ratio of mean policy step times, interleaved in one process "
        f"(`results/tables/results.json`). {_machines_line(results)}",
        "",
    ]
    both = both_suites_lines(results, README_ROWS)
    if both:
        lines += both
    elif results.get("methods"):
        lines += _methods_lines("", results["methods"], ep.get("tasks", []))[2:]
    verdict = simplest_winner(results)
    if verdict:
        lines += ["", verdict]
    n = len(results.get("methods", {}))
    lines += ["", f"All {n} methods, the sweeps and the grid: `results/tables/table.md`."]
    if results.get("missing"):
        lines += ["Not yet measured: " + ", ".join(results["missing"]) + "."]
    return "\n".join(lines)


def _machine_text(m: Mapping[str, Any]) -> str:
    return f"{m.get('cpu', '?')}, {m.get('cores')} cores, torch {m.get('torch')}"


def _machines_line(results: Mapping[str, Any]) -> str:
    """Where the speed-ups were measured: each latency group's machines (the report's own
    machine when none is recorded)."""
    groups = results.get("latency_machines") or {}
    parts = [
        f"{'; '.join(_machine_text(m) for m in ms)} ({name})"
        for name, ms in (
            ("router methods and baselines", groups.get("methods") or []),
            ("chunk-stride, beside its own dense run", groups.get("chunk-stride") or []),
        )
        if ms
    ]
    if not parts:
        return f"Machine: {_machine_text(results.get('machine', {}))}."
    every = [m for ms in groups.values() for m in (ms or [])]
    if len(parts) > 1 and all(m == every[0] for m in every):  # one machine timed every group
        return f"Speed-ups measured on {_machine_text(every[0])} (every method)."
    return "Speed-ups measured on " + " and ".join(parts) + "."


def simplest_winner(results: Mapping[str, Any], method: str = "ac2") -> str:
    """One generated sentence: per suite, ``method`` against the most successful other method
    (not one of its ablations, ``<method>-...``) at no more than its FLOPs share (the standard suite's shares), on the point estimates, and
    whether a simpler one wins ("" when ``method`` is not stored).

    Examples:
        >>> from ac2vla_rl.eval.suite.tables import simplest_winner
        >>> rows = {"ac2": {"success": 0.7, "flops_share": 0.25},
        ...         "chunk-stride-8": {"success": 0.77, "flops_share": 0.13}}
        >>> simplest_winner({"methods": rows, "perturbed": {**rows, "ac2": {"success": 0.77}}})
        "At no more than ac2's FLOPs share (25.0%): chunk-stride-8 beats ac2 on the standard suite (77% against 70%); ac2 and chunk-stride-8 are level on the perturbed suite (77%). A simpler method wins."
    """
    methods = results.get("methods", {})
    if method not in methods:
        return ""
    share = methods[method].get("flops_share") or 0.0
    parts, wins = [], False
    for suite, rows in (("standard", methods), ("perturbed", results.get("perturbed", {}))):
        if method not in rows:
            continue
        cheap = [
            k
            for k in rows
            if k != method
            and not k.startswith(f"{method}-")  # its own ablations are not other methods
            and (methods.get(k, {}).get("flops_share") or 1.0) <= share + 1e-9
        ]
        ours = rows[method]["success"]
        if not cheap:
            parts.append(f"{method} has no rival on the {suite} suite")
            continue
        best = max(cheap, key=lambda k: rows[k]["success"])
        theirs = rows[best]["success"]
        if round(theirs, 6) > round(ours, 6):
            wins = True
            parts.append(
                f"{best} beats {method} on the {suite} suite ({_pct(theirs)} against {_pct(ours)})"
            )
        elif round(theirs, 6) == round(ours, 6):
            parts.append(f"{method} and {best} are level on the {suite} suite ({_pct(ours)})")
        else:
            parts.append(
                f"{method} leads on the {suite} suite ({_pct(ours)}; the best other, {best}, "
                f"{_pct(theirs)})"
            )
    verdict = "A simpler method wins." if wins else f"No simpler method beats {method}."
    return (
        f"At no more than {method}'s FLOPs share ({_pct(share, 1)}): {'; '.join(parts)}. {verdict}"
    )


def write_readme_table(path: str | os.PathLike, results: Mapping[str, Any]) -> None:
    """Replace what lies between the :data:`README_MARKERS` of the file ``path`` with
    :func:`readme_table` (atomically). ValueError when the markers are missing."""
    path = Path(path)
    text = path.read_text()
    begin, end = README_MARKERS
    i, j = text.find(begin), text.find(end)
    if i < 0 or j < i:
        raise ValueError(f"{str(path)!r} has no {begin} ... {end} section to write the table into")
    new = text[: i + len(begin)] + "\n" + readme_table(results) + "\n" + text[j:]
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(new)
    os.replace(tmp, path)
