"""Recipe: a routed policy against the dense teacher in closed loop, and the table of the two.

What it produced (50 seeded episodes per task on the teacher's reported seeds 10000-10049, the
dense teacher and the routed policy alternating task by task, 2 worker processes; run from the
repository root, each folder gets the evaluation command's per-task JSONs and ``summary.json``,
and the Markdown table of ``checkpoints/ROUTER.md`` and the README is printed):

- ``results/router_eval_stored/``, the shipped router at its saved options (the README's
  headline table)::

      python experiments/router_eval.py --out-dir results/router_eval_stored

- ``results/router_eval/``, the shipped router before its options were re-saved with
  ``hit_chunk="stored"`` (``experiments/reship_router.py``)::

      python experiments/router_eval.py --out-dir results/router_eval -- --hit-chunk decode

- ``results/router_eval_ensemble/``, CogACT ensembling for both, the router with
  ``cache_max_age`` 1 (chosen on the selection seeds 40000-40019)::

      python experiments/router_eval.py --out-dir results/router_eval_ensemble --ensemble \\
          -- --cache-max-age 1

- ``results/router_eval_budget/``, the router with the token budget gate
  (``experiments/budget_router.py`` makes it)::

      python experiments/router_eval.py --out-dir results/router_eval_budget \\
          -- --router results/router_budget/router.pt

Flags after ``--`` go to the routed evaluation only (any flag of ``python -m
ac2vla_rl.eval.evaluate``). Both evaluations resume from their episode logs when rerun.
``--summarize-only`` rebuilds ``summary.json`` and the table from the JSONs in ``--out-dir``.

The table, per task and pooled over tasks (success over all episodes; per-step stats weighted
by steps): success with its Wilson 95% interval, the paired difference in points (same seeds),
the FLOPs share (mean routed FLOPs per step over mean dense FLOPs per step), cache hits, tokens
kept and layers run per step, the mean policy step in ms and the speed-up (ratio of mean steps).

The scripts that ran then are listed in ``experiments/README.md``.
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

STATS = ("flops_per_step", "latency_ms", "cache_hit_rate", "tokens_kept", "layers_run")


@dataclass
class RouterEvalOptions:
    """Options of ``experiments/router_eval.py`` (flags after ``--``: the routed run's)."""

    out_dir: str = field(default="runs/router_eval", metadata={"help": "folder of the JSONs"})
    tasks: list[str] = field(
        default_factory=lambda: ["Lift", "Stack", "PickPlaceCan", "Door"],
        metadata={"help": "tasks, evaluated in this order"},
    )
    episodes: int = field(default=50, metadata={"help": "episodes per task and policy"})
    seed: int = field(default=10_000, metadata={"help": "base seed (the teacher's reported)"})
    workers: int = field(default=2, metadata={"help": "episode worker processes"})
    max_steps: int | None = field(
        default=None, metadata={"help": "episode step limit (none: each task's horizon)"}
    )
    teacher: str = field(
        default=str(ac2vla_rl.DEFAULT_TEACHER), metadata={"help": "dense teacher checkpoint"}
    )
    ensemble: bool = field(
        default=False, metadata={"help": "CogACT adaptive ensembling, for both policies"}
    )
    summarize_only: bool = field(
        default=False, metadata={"help": "only rebuild summary.json and the table"}
    )


def split_argv(argv: list[str]) -> tuple[list[str], list[str]]:
    """The recipe's own flags, and those after ``--``."""
    if "--" in argv:
        i = argv.index("--")
        return argv[:i], argv[i + 1 :]
    return argv, []


def pool(runs: list[dict]) -> dict:
    """Runs of several tasks as one: success over all episodes, per-step stats by steps."""
    k = sum(r["successes"] for r in runs)
    n = sum(r["episodes"] for r in runs)
    steps = [sum(r["lengths"]) for r in runs]
    out = {
        "successes": k,
        "episodes": n,
        "success_rate": k / n,
        "ci95": list(wilson_interval(k, n)),
    }
    for s in STATS:
        out[s] = sum(r.get(s, 0.0) * w for r, w in zip(runs, steps, strict=True)) / sum(steps)
    out["mean_length"] = sum(steps) / n
    out["episode_success"] = [e for r in runs for e in r["episode_success"]]
    return out


def _routed_json(here: Path, task: str, sfx: str) -> Path:
    """The routed run's summary of ``task`` (its name carries the method and the mode)."""
    prefix = f"{task}_sighted{sfx}_"
    found = sorted(
        p
        for p in here.glob(f"{prefix}*.json")
        if not p.name[len(prefix) :].startswith("ensemble") and "_perturbed" not in p.name
    )
    if len(found) != 1:
        raise FileNotFoundError(
            f"expected one routed summary {task}_sighted{sfx}_<method>_<mode>.json in {here}, "
            f"found {[p.name for p in found]}"
        )
    return found[0]


def summarize(here: Path, tasks: list[str], sfx: str = "") -> str:
    """Write ``here/summary.json`` from the dense and routed JSONs there; the Markdown table."""
    rows, summary = {}, {"tasks": {}}
    for task in tasks:
        dense = json.loads((here / f"{task}_sighted{sfx}.json").read_text())
        routed = json.loads(_routed_json(here, task, sfx).read_text())
        rows[task] = (dense, routed)
    rows["all"] = (pool([d for d, _ in rows.values()]), pool([r for _, r in rows.values()]))
    lines = [
        "| task | dense teacher | routed (shipped router) | paired diff. (points) | FLOPs share "
        "| cache hits | tokens kept | layers run | ms/step dense / routed | speed-up |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def cell(x):
        lo, hi = x["ci95"]
        return (
            f"{x['successes']}/{x['episodes']} = {100 * x['success_rate']:.0f}% "
            f"({100 * lo:.0f}-{100 * hi:.0f}%)"
        )

    for task, (d, r) in rows.items():
        if d["episode_success"] is None or len(d["episode_success"]) != len(r["episode_success"]):
            raise ValueError(f"{task}: dense and routed must run the same episodes")
        diff = 100 * (r["success_rate"] - d["success_rate"])
        share = r["flops_per_step"] / d["flops_per_step"]
        speed = d["latency_ms"] / r["latency_ms"]
        summary["tasks"][task] = {
            "dense": {k: d[k] for k in ("successes", "episodes", "success_rate", "ci95", *STATS)},
            "routed": {k: r[k] for k in ("successes", "episodes", "success_rate", "ci95", *STATS)},
            "paired_difference": diff / 100,
            "flops_share": share,
            "speedup": speed,
        }
        lines.append(
            f"| {task} | {cell(d)} | {cell(r)} | {diff:+.0f} | {100 * share:.1f}% | "
            f"{100 * r['cache_hit_rate']:.0f}% | {r['tokens_kept']:.1f} | {r['layers_run']:.2f} | "
            f"{d['latency_ms']:.2f} / {r['latency_ms']:.2f} | {speed:.2f}x |"
        )
    (here / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    own, routed_flags = split_argv(sys.argv[1:] if argv is None else argv)
    opts = parse_options(RouterEvalOptions, own, description=__doc__.splitlines()[0])
    sfx = "_ensemble" if opts.ensemble else ""
    if not opts.summarize_only:
        common = ["--checkpoint", opts.teacher, "--episodes", str(opts.episodes)]
        common += ["--seed", str(opts.seed), "--workers", str(opts.workers)]
        common += ["--out-dir", opts.out_dir, "--max-steps", str(opts.max_steps)]
        common += ["--ensemble"] if opts.ensemble else []
        for task in opts.tasks:  # the two alternate task by task
            evaluate(["--mode", "dense", "--tasks", task, *common])
            evaluate(["--mode", "routed", "--tasks", task, *common, *routed_flags])
    table = summarize(Path(opts.out_dir), opts.tasks, sfx)
    print(table, flush=True)
    return table


if __name__ == "__main__":
    run_cli(main, out_flag="--out-dir")
