"""The paper's tables on our suite: every method in closed loop on the same seeded episodes.

What ``python train/tables.py`` runs (:func:`run_suite`), phase by phase; each phase stores its
results under ``out/`` as it goes, and a rerun of the same command skips what is stored:

1. ``tune`` (:func:`tune_baselines`): each baseline's own knob (FastV's keep ratio and layer, the
   visual cache's hash bits, the static drop's layers; :func:`tuning_grids`) on the *selection*
   seeds, beside ``dense`` and ``ac2`` there. :func:`choose_setting` keeps the best selection
   success among the candidates whose FLOPs share is within ``share_tolerance`` of ``ac2``'s;
   when none is that cheap, among those within ``share_tolerance`` of the cheapest candidate.
   Ties go to the lower FLOPs share.
2. ``main`` (:func:`main_settings`): ``dense``, ``ac2`` (the shipped router, all three axes),
   the ablations ``ac2-no-cache`` (tau_cache 1.0), ``ac2-no-layers`` and ``ac2-no-tokens``, the
   tuned baselines and ``visual-only`` (a router without action-context inputs, distilled with
   the same recipe: ``experiments/distill_router.py --method visual-only``) on the *reported*
   seeds.
3. ``sweeps`` (:func:`sweep_settings`): one axis at a time with the other two off (the paper's
   Table 5): keep ratio, layers run, tau_cache.
4. ``grid`` (:func:`grid_settings`): the full method over a keep-ratio x layers-run grid, for the
   Pareto frontier.
5. ``latency`` (:func:`measure_latency`): per-step policy latency of every setting above in one
   process, after a warm-up round, with the settings interleaved (round-robin, the order rotated
   each round): mean and p90 per step; the speed-up is the ratio of mean step times to dense's.
6. ``figure`` (:func:`figure4`): the paper's Figure 4 for one ``ac2`` episode (layer gates and
   cache hits over time, camera frames at a few steps) as a PNG, and the Rerun recording of the
   same episode.
7. ``report`` (:func:`build_results`, :func:`results_markdown`, :func:`pareto_plot`):
   ``results.json``, ``table.md`` and ``pareto.png`` from whatever is stored.

Episodes run in blocks of seeds, stored as they finish and resumed by a rerun
(:mod:`ac2vla_rl.eval.suite.runner`). The modules, one concept each:

- :mod:`~ac2vla_rl.eval.suite.settings`: :class:`Setting` (a row, its spec), the rows of each
  table (:func:`main_settings`, :func:`tuning_grids`, :func:`sweep_settings`,
  :func:`grid_settings`) and :class:`SuiteOptions`;
- :mod:`~ac2vla_rl.eval.suite.runner`: blocks of episodes, stored and read back
  (:func:`run_settings`, :class:`NotStored`);
- :mod:`~ac2vla_rl.eval.suite.stats`: the summaries of episodes (pooled stats, Wilson
  intervals, paired differences);
- :mod:`~ac2vla_rl.eval.suite.tuning`: the baselines' tuning rule and phase;
- :mod:`~ac2vla_rl.eval.suite.latency`: :func:`measure_latency`;
- :mod:`~ac2vla_rl.eval.suite.tables`: ``results.json``, ``table.md`` and the README table;
- :mod:`~ac2vla_rl.eval.suite.figures`: :func:`pareto_plot` and :func:`figure4`;
- :mod:`~ac2vla_rl.eval.suite.run`: :func:`run_suite`.

Examples:
    >>> from ac2vla_rl.eval.suite import choose_setting, main_settings, paired_difference
    >>> [s.name for s in main_settings({})][:5]
    ['dense', 'ac2', 'ac2-no-cache', 'ac2-no-layers', 'ac2-no-tokens']
    >>> cands = {"a": {"success": 0.5, "flops_share": 0.30},
    ...          "b": {"success": 0.7, "flops_share": 0.60},
    ...          "c": {"success": 0.6, "flops_share": 0.35}}
    >>> choose_setting(cands, ac2_share=0.25, share_tolerance=0.15)
    'c'
    >>> d = paired_difference([True, True, False, False], [True, False, False, True])
    >>> d["diff"], d["episodes"]
    (0.0, 4)
"""

from ac2vla_rl.eval.suite.figures import figure4, pareto_front, pareto_plot
from ac2vla_rl.eval.suite.latency import machine_info, measure_latency
from ac2vla_rl.eval.suite.run import run_suite
from ac2vla_rl.eval.suite.runner import NotStored, block_path, run_settings
from ac2vla_rl.eval.suite.settings import (
    BASELINES,
    MAIN_STRIDES,
    PERTURBED_SWEEPS,
    PHASES,
    SUITES,
    SWEEPS,
    Setting,
    SuiteOptions,
    all_settings,
    baseline_setting,
    chunk_stride_setting,
    grid_settings,
    main_settings,
    perturbation_spec,
    sweep_settings,
    tuning_grids,
)
from ac2vla_rl.eval.suite.stats import STEP_STATS, paired_difference
from ac2vla_rl.eval.suite.tables import (
    README_MARKERS,
    both_suites_lines,
    build_results,
    readme_table,
    results_markdown,
    write_readme_table,
)
from ac2vla_rl.eval.suite.tuning import choose_setting, tune_baselines

__all__ = [
    "BASELINES",
    "MAIN_STRIDES",
    "PERTURBED_SWEEPS",
    "PHASES",
    "README_MARKERS",
    "STEP_STATS",
    "SUITES",
    "SWEEPS",
    "NotStored",
    "Setting",
    "SuiteOptions",
    "all_settings",
    "baseline_setting",
    "block_path",
    "both_suites_lines",
    "build_results",
    "choose_setting",
    "chunk_stride_setting",
    "figure4",
    "grid_settings",
    "machine_info",
    "main_settings",
    "measure_latency",
    "paired_difference",
    "pareto_front",
    "pareto_plot",
    "perturbation_spec",
    "readme_table",
    "results_markdown",
    "run_settings",
    "run_suite",
    "sweep_settings",
    "tune_baselines",
    "tuning_grids",
    "write_readme_table",
]
