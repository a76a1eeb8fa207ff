"""Recipe: rerun stored episodes of the main table on this machine, compare them one by one.

The episodes are ``dense`` and ``ac2`` on Lift and Stack, seeds 10000-10004, stored in
``results/tables/main/episodes/`` by an AMD EPYC. Each line compares, per method and task,
success (equal or not), the lengths here and stored, and the per-episode FLOPs (equal or not).

What it produced: ``results/tables/cross_machine/output.txt`` (a 2-core Intel Xeon, 95 s; the
script that ran then is listed in ``experiments/README.md``)::

    python experiments/cross_machine_check.py

The new episodes go to ``--out`` (resumable; a temporary folder by default).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import ac2vla_rl
from ac2vla_rl.cli import parse_options, run_cli
from ac2vla_rl.eval.suite import Setting, run_settings


@dataclass
class CrossMachineOptions:
    """Options of ``experiments/cross_machine_check.py``."""

    stored: str = field(
        default="results/tables/main/episodes",
        metadata={"help": "the stored episodes (a suite's out/main/episodes folder)"},
    )
    tasks: list[str] = field(default_factory=lambda: ["Lift", "Stack"], metadata={"help": "tasks"})
    episodes: int = field(default=5, metadata={"help": "episodes per task (the first stored)"})
    seed: int = field(default=10_000, metadata={"help": "first seed (of the stored block)"})
    out: str = field(default="/tmp/cross_machine_check", metadata={"help": "new episodes"})
    workers: int = field(default=2, metadata={"help": "episode worker processes"})
    max_steps: int | None = field(
        default=None, metadata={"help": "episode step limit (none: the task's horizon)"}
    )


def _stored_block(folder: Path, task: str, seed: int) -> dict:
    """The stored block of ``task`` that starts at ``seed``."""
    found = sorted(folder.glob(f"{task}_{seed}_*.json"))
    if not found:
        raise FileNotFoundError(f"no stored block {task}_{seed}_<n>.json in {folder}")
    return json.loads(found[0].read_text())


def main(argv: list[str] | None = None) -> list[str]:
    opts = parse_options(CrossMachineOptions, argv, description=__doc__.splitlines()[0])
    settings = [Setting("dense", dense=True), Setting("ac2", router="default")]
    here = run_settings(
        settings,
        opts.tasks,
        opts.episodes,
        opts.seed,
        teacher=str(ac2vla_rl.DEFAULT_TEACHER),
        out=opts.out,
        block=opts.episodes,
        workers=opts.workers,
        max_steps=opts.max_steps,
    )
    n, lines = opts.episodes, []
    for s in settings:
        for task in opts.tasks:
            old = _stored_block(Path(opts.stored) / s.name, task, opts.seed)
            new = here[s.name][task]
            flops = [round(x["flops_per_step"]) for x in new["stats"]]
            old_flops = [round(x["flops_per_step"]) for x in old["stats"][:n]]
            lines.append(
                f"{s.name} {task} success {new['success'] == old['success'][:n]} "
                f"lengths {new['lengths']} {old['lengths'][:n]} flops {flops == old_flops}"
            )
            print(lines[-1], flush=True)
    return lines


if __name__ == "__main__":
    run_cli(main)
