"""The whole suite: :func:`run_suite` runs the phases asked for, in order, and writes the report
from everything stored (:mod:`ac2vla_rl.eval.suite` describes the phases)."""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ac2vla_rl.eval.suite.figures import figure4, pareto_plot
from ac2vla_rl.eval.suite.latency import latency_machines, measure_latency
from ac2vla_rl.eval.suite.runner import NotStored, _atomic_json, _read_json, run_settings
from ac2vla_rl.eval.suite.settings import (
    PERTURBED_SWEEPS,
    Setting,
    SuiteOptions,
    _router_missing,
    all_settings,
)
from ac2vla_rl.eval.suite.tables import build_results, results_markdown, write_readme_table
from ac2vla_rl.eval.suite.tuning import tune_baselines

__all__ = ["run_suite"]


def _phase_runs(
    phase: str,
    settings: Sequence[Setting],
    episodes: int,
    opts: SuiteOptions,
    suite: str = "standard",
    missing: list[str] | None = None,
) -> dict[str, Any] | None:
    """A table phase's runs on a suite: run (and stored) when the phase and the suite are asked
    for, else what is stored. A phase that is only read and not completely stored keeps the
    settings whose blocks are all stored (the others' names are appended to ``missing``);
    None when ``dense`` is not stored. The perturbed suite's blocks are stored under
    ``out/perturbed/<phase>``."""
    perturbed = suite == "perturbed"
    stored_only = phase not in opts.phases or suite not in opts.suites

    root = Path(opts.out) / "perturbed" if perturbed else Path(opts.out)
    # the same episodes stored by another phase of this suite (a sweep repeating a main row)
    reuse = [root / other for other in ("main", "sweeps") if other != phase]

    def run(rows: Sequence[Setting]) -> dict[str, Any]:
        return run_settings(
            rows,
            opts.tasks,
            episodes,
            opts.seed,
            teacher=opts.teacher_path,
            out=root / phase,
            block=opts.block,
            workers=opts.workers,
            max_steps=opts.max_steps,
            progress=(f"{phase} ({suite})" if perturbed else phase) if opts.progress else None,
            stored_only=stored_only,
            env_kwargs={"perturb": opts.perturb} if perturbed else None,
            reuse=reuse,
        )

    try:
        return run(settings)
    except NotStored:
        pass
    found: dict[str, Any] = {}
    for s in settings:  # what is stored, setting by setting
        try:
            found.update(run([s]))
        except NotStored:
            if missing is not None:
                missing.append(s.name)
    return found if "dense" in found else None


def _tuning(opts: SuiteOptions, out: Path) -> dict[str, Any] | None:
    """Phase ``tune`` when asked for, else what it stored (the main table needs it)."""
    tuning = tune_baselines(opts) if "tune" in opts.phases else _read_json(out / "tuning.json")
    if tuning is None and "main" in opts.phases:
        raise FileNotFoundError(
            f"{out / 'tuning.json'} is missing: the main table needs the tuned baselines; run "
            "the 'tune' phase first (it is in the default --phases)"
        )
    return tuning


def _table_settings(
    opts: SuiteOptions, tuning: Mapping[str, Any] | None
) -> tuple[dict[str, Any], list[str]]:
    """The settings of each table phase (:func:`~ac2vla_rl.eval.suite.settings.all_settings`),
    the main table's rows kept to ``opts.methods`` and to those whose router files are there;
    and the names of the rows left out for a missing router file (with a warning)."""
    settings = all_settings(opts, tuning["chosen"] if tuning else {})
    if opts.methods:
        known = [s.name for s in settings["main"]]
        bad = [m for m in opts.methods if m not in known]
        if bad or "dense" not in opts.methods:
            raise ValueError(
                f"methods must include dense (the reference of every row) and name rows of the "
                f"main table; got {opts.methods}, accepted: {', '.join(known)}"
            )
        settings["main"] = [s for s in settings["main"] if s.name in opts.methods]
    absent = [s.name for s in settings["main"] if _router_missing(s)]
    if absent:
        warnings.warn(
            "left out of the main table, their router files are missing: "
            + ", ".join(f"{s.name} ({s.router})" for s in settings["main"] if _router_missing(s))
            + "; experiments/distill_router.py --method visual-only distils the visual-only "
            "router",
            stacklevel=3,
        )
        settings["main"] = [s for s in settings["main"] if not _router_missing(s)]
    return settings, absent


def _sweep_runs(found: Mapping[str, Any], axes: Mapping[str, Sequence]) -> dict[str, list]:
    """Axis -> ``(value, name, runs)`` of the sweep's settings that ``found`` holds."""
    return {
        axis: [(v, s.name, found[s.name]) for v, s in rows if s.name in found]
        for axis, rows in axes.items()
        if any(s.name in found for _, s in rows)
    }


def _table_runs(
    opts: SuiteOptions,
    settings: Mapping[str, Any],
    tuning: Mapping[str, Any] | None,
    gaps: dict[str, list[str]],
) -> dict[str, Any]:
    """The table phases' runs (main, sweeps and grid; the main table and :data:`PERTURBED_SWEEPS`
    on the perturbed suite too), as :func:`~ac2vla_rl.eval.suite.tables.build_results` reads
    them. ``gaps``: phase -> the rows of a phase read, not run, and not all stored."""
    dense = Setting("dense", dense=True)
    runs: dict[str, Any] = {}

    def phase_runs(phase, rows, episodes, suite="standard"):
        gap = gaps.setdefault(phase if suite == "standard" else f"perturbed {phase}", [])
        return _phase_runs(phase, rows, episodes, opts, suite, gap)

    main = phase_runs("main", settings["main"], opts.episodes) if tuning else None
    if main is not None:
        runs["main"] = main
    flat = [dense] + [s for rows in settings["sweeps"].values() for _, s in rows]
    sweeps = phase_runs("sweeps", flat, opts.sweep_episodes)
    if sweeps is not None:
        runs["sweep_dense"] = sweeps["dense"]
        runs["sweeps"] = _sweep_runs(sweeps, settings["sweeps"])
    # the perturbed suite: the main table and the sweeps of PERTURBED_SWEEPS
    perturbed = {}
    p_episodes = opts.perturbed_episodes or opts.episodes
    p_main = phase_runs("main", settings["main"], p_episodes, "perturbed") if tuning else None
    if p_main is not None:
        perturbed["main"] = p_main
    p_rows = {a: rows for a, rows in settings["sweeps"].items() if a in PERTURBED_SWEEPS}
    p_flat = [dense] + [s for rows in p_rows.values() for _, s in rows]
    p_sweeps = phase_runs("sweeps", p_flat, opts.sweep_episodes, "perturbed")
    if p_sweeps is not None:
        perturbed["sweep_dense"] = p_sweeps["dense"]
        perturbed["sweeps"] = _sweep_runs(p_sweeps, p_rows)
    runs["perturbed"] = perturbed
    grid = phase_runs("grid", [dense] + [s for _, _, s in settings["grid"]], opts.grid_episodes)
    if grid is not None:
        runs["grid_dense"] = grid["dense"]
        runs["grid"] = [
            (k, n, s.name, grid[s.name]) for k, n, s in settings["grid"] if s.name in grid
        ]
    return runs


def _latency_groups(settings: Mapping[str, Any]) -> tuple[list[Setting], list[Setting]]:
    """The router methods and baselines in one interleaved group (as stored), the chunk-stride
    rows with dense in a second one (``out/frontier``), each speed-up against the dense of its
    own group."""
    dense = Setting("dense", dense=True)
    stride_names = {s.name for s in settings["main"] if s.routing.get("method") == "chunk-stride"}
    stride_names |= {s.name for _, s in settings["sweeps"].get("stride", [])}
    lat_settings = [s for s in settings["main"] if s.name not in stride_names]
    lat_settings += [s for a, rows in settings["sweeps"].items() if a != "stride" for _, s in rows]
    lat_settings += [s for _, _, s in settings["grid"]]
    frontier_settings = [dense] + [s for s in settings["main"] if s.name in stride_names]
    frontier_settings += [s for _, s in settings["sweeps"].get("stride", [])]
    return lat_settings, frontier_settings


def _latencies(
    opts: SuiteOptions, settings: Mapping[str, Any], out: Path
) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """Phase ``latency`` when asked for, else what it stored: the two groups'
    (:func:`_latency_groups`) measurements, None where not stored."""
    measured = []
    for group, where in zip(_latency_groups(settings), (out, out / "frontier"), strict=True):
        try:
            measured.append(
                measure_latency(
                    group,
                    opts.tasks,
                    teacher=opts.teacher_path,
                    rounds=opts.latency_rounds,
                    steps=opts.latency_steps,
                    seed=opts.seed,
                    threads=opts.latency_threads,
                    compile=opts.latency_compile,
                    out=where,
                    progress=opts.progress,
                    stored_only="latency" not in opts.phases,
                )
            )
        except NotStored:
            measured.append(None)
    return measured[0], measured[1]


def _figure(opts: SuiteOptions, settings: Mapping[str, Any], out: Path) -> dict[str, Any] | None:
    """Phase ``figure`` (an ``ac2`` episode) when asked for, else what it stored."""
    figure = _read_json(out / "figure4.json")
    if "figure" in opts.phases:
        ac2 = next((s for s in settings["main"] if s.name == "ac2"), None)
        if ac2 is None:
            raise ValueError("the figure phase records an ac2 episode: add ac2 to --methods")
        figure = figure4(
            ac2,
            opts.figure_task,
            opts.seed,
            teacher=opts.teacher_path,
            png=out / "fig4.png",
            rrd=out / "fig4.rrd",
            max_steps=opts.max_steps,
        )
        figure.update(seed=opts.seed, task=opts.figure_task, setting="ac2")
        _atomic_json(figure, out / "figure4.json")
    return figure


def run_suite(opts: SuiteOptions, command: str = "") -> dict[str, Any]:
    """Run the phases ``opts.phases`` (:mod:`ac2vla_rl.eval.suite`) and write ``results.json``,
    ``table.md`` and ``pareto.png`` into ``opts.out`` from everything stored there (a phase not
    asked for contributes what is stored of it). Returns the results."""
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    tuning = _tuning(opts, out)
    settings, absent = _table_settings(opts, tuning)
    gaps: dict[str, list[str]] = {}  # rows of a phase that is read, not run, and not all stored
    runs = _table_runs(opts, settings, tuning, gaps)
    latency, frontier = _latencies(opts, settings, out)
    figure = _figure(opts, settings, out)
    results = build_results(opts, runs, latency, tuning, figure, command, frontier=frontier)
    results["latency_machines"] = latency_machines(out, opts.tasks)
    results["missing"] += [f"{n} (router file missing)" for n in absent]
    results["missing"] += [f"{phase}: {', '.join(names)}" for phase, names in gaps.items() if names]
    _atomic_json(results, out / "results.json")
    (out / "table.md").write_text(results_markdown(results))
    pareto_plot(results, out / "pareto.png")
    if opts.readme:
        write_readme_table(opts.readme, results)
    return results
