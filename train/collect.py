"""Collect scripted-expert demonstrations into a replay-buffer folder (resumable).

Every option is a field of :class:`CollectOptions` and a ``--flag`` (``--image-size`` for
``image_size``); the work is done by :func:`ac2vla_rl.demos.collect_demos`.

Examples::

    # 50 successful demonstrations of each task, 84 px images, two env processes
    python train/collect.py --out demos --episodes 50 --workers 2
    # run it again (or after a crash / Ctrl-C): it tops the store up to 50 per task
    python train/collect.py --out demos --episodes 50 --workers 2
    # the expert's success rate, 50 episodes per task, no images, nothing stored
    python train/collect.py --dry-run --episodes 50
    # the same on the perturbed suite (a seeded mid-episode object displacement)
    python train/collect.py --dry-run --episodes 50 --perturb default

Load the result for training with :func:`ac2vla_rl.demos.load_demos`.
"""

from __future__ import annotations

import json
import logging
import sys
from dataclasses import dataclass, field

import torch

from ac2vla_rl.cli import parse_options as parse_options_of
from ac2vla_rl.cli import run_cli
from ac2vla_rl.demos import collect_demos
from ac2vla_rl.envs.perturbation import PERTURB_HELP, resolve_perturbation
from ac2vla_rl.envs.tasks import task_names

__all__ = ["CollectOptions", "main", "parse_options"]


@dataclass
class CollectOptions:
    """Options of ``train/collect.py``; each field is a command-line flag."""

    out: str = field(
        default="demos",
        metadata={"help": "output folder of the demonstration store (created or resumed)"},
    )
    tasks: list[str] = field(
        default_factory=task_names,
        metadata={"help": "registered tasks to collect"},
    )
    episodes: int = field(
        default=50, metadata={"help": "successful episodes wanted per task, over all runs"}
    )
    image_size: int = field(default=84, metadata={"help": "camera image size in pixels"})
    workers: int = field(
        default=1, metadata={"help": "env processes (a MultiSyncCollector when > 1)"}
    )
    seed: int = field(default=0, metadata={"help": "base seed of placements and expert noise"})
    noise: float = field(
        default=0.5, metadata={"help": "expert noise scale (0: the deterministic expert)"}
    )
    dry_run: bool = field(
        default=False,
        metadata={
            "help": "run the expert without images and without storing; report success per task"
        },
    )
    perturb: str = field(default="none", metadata={"help": PERTURB_HELP})
    progress: bool = field(default=True, metadata={"help": "show a progress bar"})


def parse_options(argv: list[str] | None = None) -> CollectOptions:
    """Parse command-line flags into :class:`CollectOptions`.

    Examples:
        >>> parse_options(["--tasks", "Lift", "Door", "--episodes", "5", "--dry-run"]).tasks
        ['Lift', 'Door']
    """
    return parse_options_of(CollectOptions, argv, description=__doc__.split("\n\n")[0])


def main(argv: list[str] | None = None) -> dict:
    """Run the collection described by ``argv``; print and return its summary."""
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # keep stdout for the summary
    opts = parse_options(argv)
    for task in opts.tasks:
        resolve_perturbation(task, opts.perturb)  # a bad --perturb fails before any env starts
    perturbed = opts.perturb.strip().lower() != "none"
    summary = collect_demos(
        None if opts.dry_run else opts.out,
        tasks=opts.tasks,
        episodes_per_task=opts.episodes,
        image_size=opts.image_size,
        workers=opts.workers,
        seed=opts.seed,
        noise=opts.noise,
        dry_run=opts.dry_run,
        progress=opts.progress,
        env_kwargs={"perturb": opts.perturb} if perturbed else None,
    )
    json.dump(summary, sys.stdout, indent=1)
    sys.stdout.write("\n")
    return summary


if __name__ == "__main__":
    run_cli(main)
