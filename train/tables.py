"""The paper's tables on our suite: methods, ablations, sweeps, Pareto grid and Figure 4.

Thin: a documented options dataclass (``ac2vla_rl.eval.suite.SuiteOptions``), then
``ac2vla_rl.eval.suite.run_suite``.

    python train/tables.py                          # everything, into runs/tables (resumable)
    python train/tables.py --phases report          # rebuild results.json / table.md from storage
    python train/tables.py --out runs/small --tasks Lift --episodes 10 --phases tune main report

Phases (``--phases``, all by default): ``tune`` (each baseline's knob on the selection seeds
40000+), ``main`` (dense, ac2, its ablations, the tuned baselines and visual-only on the
reported seeds 10000+, 50 episodes per task), ``sweeps`` (keep ratio, layers run, tau_cache;
one axis on), ``grid`` (keep ratio x layers run, all axes on), ``latency`` (every setting in
this process, interleaved, after a warm-up round), ``figure`` (the paper's Figure 4 and the same
episode's Rerun recording) and ``report`` (``results.json``, ``table.md``, ``pareto.png``).
Every block of episodes is stored as it finishes: rerun the same command after a crash or a
stop and it goes on from there. The visual-only row runs the shipped visual-only router
(``ac2vla_rl.DEFAULT_VISUAL_ONLY_ROUTER``; ``python experiments/distill_router.py --method
visual-only`` distils it with the shipped router's recipe; ``--visual-only-router`` picks another).
"""

from __future__ import annotations

import shlex
import sys

from ac2vla_rl.cli import parse_options, run_cli
from ac2vla_rl.eval.suite import SuiteOptions, results_markdown, run_suite


def main(argv: list[str] | None = None) -> dict:
    opts = parse_options(SuiteOptions, argv, description=__doc__.splitlines()[0])
    args = sys.argv[1:] if argv is None else argv
    command = shlex.join(["python", "train/tables.py", *args])
    results = run_suite(opts, command=command)
    print(results_markdown(results), flush=True)
    return results


if __name__ == "__main__":
    run_cli(main)
