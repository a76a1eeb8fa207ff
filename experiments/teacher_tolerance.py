"""Recipe: how much of its success a dense teacher keeps when it loses tokens or layers.

The tolerance table of the routable-teacher work (issue 31): each teacher is run dense and with
a fixed loss of compute that no router chose (an untrained router, ``--router none``), on the
selection seeds 40000-40019 (20 episodes per task; never the reported seeds), 2 worker
processes. Run from the repository root::

    python experiments/teacher_tolerance.py --out-dir results/teacher_tolerance \\
        --teachers shipped=ac2vla_rl/checkpoints/dense_teacher.pt \\
                   v2=ac2vla_rl/checkpoints/dense_teacher_v2.pt

Settings (``--settings`` picks some; the flags each passes to ``python -m
ac2vla_rl.eval.evaluate``; every one but ``dense`` passes ``--router none``, so that no
teacher's shipped router brings its routing options and all run at the defaults):

- ``dense``: the teacher as it is;
- ``tokens-0.4``: 40% of the vision tokens kept on every step (``--mode tokens --keep-ratio 0.4
  --router none``: the untrained router's top-k, hard compaction, RoPE-aligned positions; the
  untrained router is the one distillation starts from, whose per-position logits keep tokens
  spread over the image, modulated by content);
- ``tokens-0.4-cells``: the same with proportional attention (``--token-weighting cells``: each
  kept token counts for the dropped patches nearest to it, as token-dropout training runs it by
  default);
- ``layers-2``: 2 of the 6 backbone layers skipped on every step (``--mode layers
  --num-layers-skipped 2 --router none``);
- ``fastv-0.4``: FastV-style pruning to 40% after the first 2 layers (``--method fastv-style
  --keep-ratio 0.4``);
- ``static-3-4``: layers 3 and 4 never run (``--method static-layer-drop --static-drop 3 4``);
- ``chunk-stride-8`` (only when named): re-plan every 8 steps and execute the chunk open-loop
  between (``--method chunk-stride --stride 8``), the baseline that reacting must beat on the
  perturbed suite.

The teacher's acceptance on the reported seeds runs the same recipe with ``--seed 10000
--episodes 50`` (dense on both suites, ``chunk-stride-8`` on the perturbed one).

Each teacher and setting gets a folder ``<out-dir>/<teacher>/<setting>/`` of the evaluation's
per-task JSONs (reruns resume from their episode logs), ``summary.json`` in ``--out-dir`` holds
every cell, and the Markdown table (success per task and pooled, and the change in points
against the teacher's own dense run on the same seeds) is printed and written to
``<out-dir>/table.md``. ``--perturb default`` runs the perturbed suite instead.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import ac2vla_rl
from ac2vla_rl.cli import parse_options, run_cli
from ac2vla_rl.eval import wilson_interval
from ac2vla_rl.eval.evaluate import main as evaluate

SETTINGS: dict[str, list[str]] = {
    "dense": ["--mode", "dense"],
    "tokens-0.4": ["--mode", "tokens", "--keep-ratio", "0.4", "--router", "none"],
    "tokens-0.4-cells": ["--mode", "tokens", "--keep-ratio", "0.4", "--router", "none"]
    + ["--token-weighting", "cells"],
    "layers-2": ["--mode", "layers", "--num-layers-skipped", "2", "--router", "none"],
    "fastv-0.4": ["--method", "fastv-style", "--mode", "tokens", "--keep-ratio", "0.4"]
    + ["--router", "none"],
    "static-3-4": ["--method", "static-layer-drop", "--mode", "layers", "--static-drop", "3", "4"]
    + ["--router", "none"],
    "chunk-stride-8": ["--method", "chunk-stride", "--stride", "8"],
}
#: the settings run when ``--settings`` is not given (the tolerance table's)
TOLERANCE_SETTINGS: list[str] = [s for s in SETTINGS if s != "chunk-stride-8"]


@dataclass
class ToleranceOptions:
    """Options of ``experiments/teacher_tolerance.py``."""

    out_dir: str = field(default="runs/teacher_tolerance", metadata={"help": "output folder"})
    teachers: list[str] = field(
        default_factory=lambda: [f"shipped={ac2vla_rl.DEFAULT_TEACHER}"],
        metadata={"help": "teachers as name=checkpoint (the name labels the table's columns)"},
    )
    settings: list[str] = field(
        default_factory=lambda: list(TOLERANCE_SETTINGS),
        metadata={"help": f"settings to run, of {list(SETTINGS)}"},
    )
    tasks: list[str] = field(
        default_factory=lambda: ["Lift", "Stack", "PickPlaceCan", "Door"],
        metadata={"help": "tasks"},
    )
    episodes: int = field(default=20, metadata={"help": "episodes per task"})
    seed: int = field(default=40_000, metadata={"help": "base seed (the selection seeds)"})
    workers: int = field(default=2, metadata={"help": "episode worker processes"})
    perturb: str = field(default="none", metadata={"help": "none, or the perturbed suite"})
    max_steps: int | None = field(
        default=None, metadata={"help": "episode step limit (none: each task's horizon)"}
    )
    summarize_only: bool = field(
        default=False, metadata={"help": "only rebuild summary.json and the table"}
    )


def parse_teachers(specs: list[str]) -> dict[str, str]:
    """``name=path`` pairs, in order; a bare path is named after its file."""
    out: dict[str, str] = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep:
            name, path = Path(spec).stem, spec
        if not name or not path or name in out:
            raise ValueError(f"--teachers takes distinct name=checkpoint pairs, got {spec!r}")
        out[name] = path
    return out


def _cell(folder: Path, tasks: list[str]) -> dict | None:
    """Success per task and pooled over the tasks with one summary in ``folder``; ``missing``
    lists the tasks without one (a stopped run); None when no task has one."""
    per_task, missing = {}, []
    for task in tasks:
        found = sorted(folder.glob(f"{task}_*.json"))
        if len(found) != 1:
            missing.append(task)
            continue
        r = json.loads(found[0].read_text())
        per_task[task] = {"successes": r["successes"], "episodes": r["episodes"]}
    if not per_task:
        return None
    k = sum(v["successes"] for v in per_task.values())
    n = sum(v["episodes"] for v in per_task.values())
    cell = {"tasks": per_task, "successes": k, "episodes": n, "ci95": list(wilson_interval(k, n))}
    return {**cell, "missing": missing} if missing else cell


def _cell_text(c: dict, d: dict | None, tasks: list[str], setting: str) -> str:
    """``"16 / 13 / 9 / 13 (51/80 = 64%, -3)"``: a task not run is ``-`` and the pooled figure
    covers only the tasks run (``partial``); the difference to dense only when both cover the
    same tasks."""
    per = " / ".join(
        str(c["tasks"][task]["successes"]) if task in c["tasks"] else "-" for task in tasks
    )
    text = f"{per} ({c['successes']}/{c['episodes']} = {100 * c['successes'] / c['episodes']:.0f}%"
    if "missing" in c:
        return text + f", partial: {len(c['tasks'])} of {len(tasks)} tasks)"
    if d is not None and setting != "dense" and "missing" not in d:
        text += f", {100 * (c['successes'] / c['episodes'] - d['successes'] / d['episodes']):+.0f}"
    return text + ")"


def summarize(out: Path, teachers: list[str], settings: list[str], tasks: list[str]) -> str:
    """``summary.json`` and the Markdown table from the folders under ``out``."""
    cells = {t: {s: _cell(out / t / s, tasks) for s in settings} for t in teachers}
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(cells, indent=2) + "\n")
    head = "| setting | " + " | ".join(f"{t}: {' / '.join(tasks)} (all)" for t in teachers)
    lines = [head + " |", "|---|" + "---|" * len(teachers)]
    for s in settings:
        row = [s]
        for t in teachers:
            c = cells[t][s]
            row.append("not run" if c is None else _cell_text(c, cells[t].get("dense"), tasks, s))
        lines.append("| " + " | ".join(row) + " |")
    table = "\n".join(lines)
    (out / "table.md").write_text(table + "\n")
    return table


def main(argv: list[str] | None = None) -> str:
    opts = parse_options(
        ToleranceOptions,
        sys.argv[1:] if argv is None else argv,
        description=__doc__.splitlines()[0],
    )
    unknown = [s for s in opts.settings if s not in SETTINGS]
    if unknown:
        raise ValueError(f"unknown settings {unknown}; known: {list(SETTINGS)}")
    teachers = parse_teachers(opts.teachers)
    out = Path(opts.out_dir)
    if not opts.summarize_only:
        for name, path in teachers.items():
            for s in opts.settings:
                evaluate(
                    [*SETTINGS[s], "--checkpoint", path, "--tasks", *opts.tasks]
                    + ["--episodes", str(opts.episodes), "--seed", str(opts.seed)]
                    + ["--workers", str(opts.workers), "--perturb", opts.perturb]
                    + ["--max-steps", str(opts.max_steps)]
                    + ["--no-time-dense", "--out-dir", str(out / name / s)]
                )
    table = summarize(out, list(teachers), opts.settings, opts.tasks)
    print(table, flush=True)
    return table


if __name__ == "__main__":
    run_cli(main, out_flag="--out-dir")
