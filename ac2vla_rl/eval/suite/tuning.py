"""Phase ``tune``: each baseline's own knob, chosen on the *selection* seeds.

:func:`tune_baselines` runs each baseline's candidate knobs (FastV's keep ratio and layer, the
visual cache's hash bits, the static drop's layers;
:func:`~ac2vla_rl.eval.suite.settings.tuning_grids`) on the selection seeds, beside ``dense``
and ``ac2`` there. :func:`choose_setting` keeps the best selection success among the candidates
whose FLOPs share is within ``share_tolerance`` of ``ac2``'s; when none is that cheap, among
those within ``share_tolerance`` of the cheapest candidate. Ties go to the lower FLOPs share.

Examples:
    >>> from ac2vla_rl.eval.suite.tuning import choose_setting
    >>> cands = {"a": {"success": 0.5, "flops_share": 0.30},
    ...          "b": {"success": 0.7, "flops_share": 0.60},
    ...          "c": {"success": 0.6, "flops_share": 0.35}}
    >>> choose_setting(cands, ac2_share=0.25, share_tolerance=0.15)
    'c'
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ac2vla_rl.eval.suite.runner import _atomic_json, run_settings
from ac2vla_rl.eval.suite.settings import (
    Setting,
    SuiteOptions,
    _n_layers,
    baseline_setting,
    tuning_grids,
)
from ac2vla_rl.eval.suite.stats import _method_summary

__all__ = ["choose_setting", "tune_baselines"]


def choose_setting(
    candidates: Mapping[str, Mapping[str, float]], ac2_share: float, share_tolerance: float = 0.15
) -> str:
    """The tuned knob (module docstring): the best ``success`` among the candidates whose
    ``flops_share`` is at most ``ac2_share + share_tolerance``; when there is none, among those
    within ``share_tolerance`` of the cheapest candidate; ties go to the lower FLOPs share."""
    if not candidates:
        raise ValueError("choose_setting needs at least one candidate")
    eligible = {
        n: c for n, c in candidates.items() if c["flops_share"] <= ac2_share + share_tolerance
    }
    if not eligible:
        cheapest = min(c["flops_share"] for c in candidates.values())
        eligible = {
            n: c for n, c in candidates.items() if c["flops_share"] <= cheapest + share_tolerance
        }
    return max(eligible, key=lambda n: (eligible[n]["success"], -eligible[n]["flops_share"]))


def tune_baselines(opts: SuiteOptions) -> dict[str, Any]:
    """Phase ``tune``: every candidate of :func:`tuning_grids`, ``dense`` and ``ac2`` on the
    selection seeds; the chosen knobs (:func:`choose_setting`) are written to
    ``out/tuning.json`` and returned with every candidate's summary."""
    grids = tuning_grids(_n_layers(opts.teacher_path))
    cands = {m: [baseline_setting(m, k) for k in grid] for m, grid in grids.items()}
    settings = [Setting("dense", dense=True), Setting("ac2", router=opts.router)]
    settings += [s for ss in cands.values() for s in ss]
    runs = run_settings(
        settings,
        opts.tasks,
        opts.tune_episodes,
        opts.selection_seed,
        teacher=opts.teacher_path,
        out=Path(opts.out) / "tune",
        block=opts.block,
        workers=opts.workers,
        max_steps=opts.max_steps,
        progress="tune (selection seeds)" if opts.progress else None,
    )
    summary = {n: _method_summary(r, runs["dense"]) for n, r in runs.items()}
    ac2_share = summary["ac2"]["flops_share"]
    chosen = {}
    for m, ss in cands.items():
        table = {s.name: summary[s.name] for s in ss}
        best = choose_setting(table, ac2_share, opts.share_tolerance)
        chosen[m] = next(s.routing for s in ss if s.name == best)
    result = {
        "rule": (
            f"best success on the selection seeds ({opts.selection_seed}..."
            f"{opts.selection_seed + opts.tune_episodes - 1}, {opts.tune_episodes} per task) among "
            f"the candidates whose FLOPs share is at most ac2's + {opts.share_tolerance:g} "
            f"(else within {opts.share_tolerance:g} of the cheapest candidate); ties: lower share"
        ),
        "ac2_flops_share": ac2_share,
        "chosen": {m: {k: v for k, v in r.items() if k != "method"} for m, r in chosen.items()},
        "candidates": {
            n: {k: s[k] for k in ("success", "successes", "episodes", "flops_share")}
            for n, s in summary.items()
        },
    }
    _atomic_json(result, Path(opts.out) / "tuning.json")
    return result
