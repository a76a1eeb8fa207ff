"""Closed-loop success of a policy checkpoint on registered tasks (thin: the package's command).

    python train/evaluate.py                                   # the shipped teacher, all tasks
    python train/evaluate.py --tasks Lift --episodes 50 --blind  # the blind check (pixels zeroed)
    python train/evaluate.py --method chunk-stride --stride 8 --tasks Lift --episodes 20
    python train/evaluate.py --perturb default                 # the perturbed suite

The same command as ``python -m ac2vla_rl.eval.evaluate`` and ``ac2vla-evaluate`` (installed
with the package): the flags, the JSON summaries and the printed table are
:mod:`ac2vla_rl.eval.evaluate`'s (``--help`` lists the flags).
"""

from __future__ import annotations

from ac2vla_rl.cli import run_cli
from ac2vla_rl.eval.evaluate import EvaluateOptions, main

__all__ = ["EvaluateOptions", "main"]

if __name__ == "__main__":
    run_cli(main, out_flag="--out-dir")
